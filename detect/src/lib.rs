//! Person detection for tpp: letterbox an image for a YOLO-pose model, run it, decode its
//! `[B, 56, A]` output into boxes and 17 COCO keypoints, suppress duplicates (NMS), map the
//! result back to the original image, and decide whether the image holds exactly one usable person.
//!
//! `detect` does no file I/O and knows nothing of Parquet or of captions: it takes decoded
//! images and model bytes, and returns plain [`Detection`]s and [`Verdict`]s.

mod detector;
mod filter;
mod letterbox;
mod manifest;
mod nms;

pub use detector::{Detector, Error, Prepared};
pub use filter::{FilterConfig, Rejection, Verdict, judge};
pub use letterbox::Letterbox;
pub use manifest::{DetectorFormat, DetectorInput, DetectorManifest, DetectorOutput};
pub use nms::{iou, nms};

/// Number of COCO keypoints a YOLO-pose model predicts.
pub const NUM_KEYPOINTS: usize = 17;

/// One detected person, in the coordinates of the image given to [`Detector::prepare`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// `x1, y1, x2, y2` in pixels.
    pub bbox: [f32; 4],
    /// Person score in `[0, 1]`.
    pub score: f32,
    /// `x, y, score` for each COCO keypoint, in pixels.
    pub keypoints: [[f32; 3]; NUM_KEYPOINTS],
}

impl Detection {
    /// Width and height of the box.
    pub fn size(&self) -> (f32, f32) {
        (self.bbox[2] - self.bbox[0], self.bbox[3] - self.bbox[1])
    }
}
