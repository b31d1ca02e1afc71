//! The YOLO-pose detector: preparation (letterbox + normalisation), batched inference, decoding.

use opencv::core::{self as cv, Mat};
use opencv::imgproc;
use opencv::prelude::*;
use runtime::{Declared, Dim, Environment, Model, SessionOptions};

use crate::letterbox::Letterbox;
use crate::manifest::DetectorManifest;
use crate::nms::nms;
use crate::{Detection, NUM_KEYPOINTS};

/// Rows of a YOLO-pose output: 4 box values, 1 score, 17 × 3 keypoint values.
const ROWS: usize = 5 + 3 * NUM_KEYPOINTS;

/// Errors of the detector; each names the operation.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The manifest itself is inconsistent.
    #[error("invalid detector manifest: {0}")]
    Manifest(String),
    /// Loading, checking or running the model failed.
    #[error(transparent)]
    Runtime(#[from] runtime::Error),
    /// OpenCV failed while letterboxing an image.
    #[error("failed to letterbox a {width}x{height} image")]
    Letterbox {
        /// Image width.
        width: i32,
        /// Image height.
        height: i32,
        /// OpenCV's error.
        #[source]
        source: opencv::Error,
    },
}

/// One image ready for the detector: its input tensor and how to map results back.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// `3 × H × W` floats, normalised.
    pub tensor: Vec<f32>,
    /// The letterbox geometry.
    pub letterbox: Letterbox,
    /// Original width and height.
    pub size: (u32, u32),
}

/// A loaded YOLO-pose model.
#[derive(Debug)]
pub struct Detector {
    model: Model,
    manifest: DetectorManifest,
}

impl Detector {
    /// Loads the model from `bytes` and checks its tensors against `manifest`.
    pub fn new(
        env: &Environment,
        name: &str,
        bytes: &[u8],
        manifest: DetectorManifest,
        opts: SessionOptions,
    ) -> Result<Self, Error> {
        manifest.validate().map_err(Error::Manifest)?;
        let mut model = Model::load(env, name, bytes, opts)?;
        let (w, h) = (manifest.input.width as i64, manifest.input.height as i64);
        model.check_input(
            &manifest.input.name,
            &Declared(vec![Dim::Any, Dim::Fixed(3), Dim::Fixed(h), Dim::Fixed(w)]),
        )?;
        model.check_output(
            &manifest.output.name,
            &Declared(vec![Dim::Any, Dim::Fixed(ROWS as i64), Dim::Any]),
        )?;
        Ok(Self { model, manifest })
    }

    /// The manifest the model was checked against.
    pub fn manifest(&self) -> &DetectorManifest {
        &self.manifest
    }

    /// Letterboxes a decoded 8-bit BGR image into the model's input tensor.
    /// Pure CPU work with no shared state: call it from many threads at once.
    pub fn prepare(manifest: &DetectorManifest, bgr: &Mat) -> Result<Prepared, Error> {
        let (width, height) = (bgr.cols(), bgr.rows());
        let err = |source| Error::Letterbox {
            width,
            height,
            source,
        };
        let (dw, dh) = (manifest.input.width, manifest.input.height);
        let lb = Letterbox::new(width as u32, height as u32, dw, dh);
        // INTER_LINEAR as Ultralytics' LetterBox does.
        let mut resized = Mat::default();
        imgproc::resize(
            bgr,
            &mut resized,
            cv::Size::new(lb.resized.0 as i32, lb.resized.1 as i32),
            0.0,
            0.0,
            imgproc::INTER_LINEAR,
        )
        .map_err(err)?;
        let stride = resized.step1(0).map_err(err)?;
        let bytes = resized.data_bytes().map_err(err)?;
        let norm = manifest.normalize();
        let (dw, dh) = (dw as usize, dh as usize);
        let pad = runtime::normalised_level(manifest.input.pad, &norm);
        let mut tensor = Vec::with_capacity(3 * dw * dh);
        for p in pad {
            tensor.extend(std::iter::repeat_n(p, dw * dh));
        }
        let (rw, rh) = (lb.resized.0 as usize, lb.resized.1 as usize);
        runtime::pack_chw_into(
            bytes,
            rw,
            rh,
            stride,
            &norm,
            &mut tensor,
            dw,
            dh,
            lb.left as usize,
            lb.top as usize,
        );
        Ok(Prepared {
            tensor,
            letterbox: lb,
            size: (width as u32, height as u32),
        })
    }

    /// Runs the model on a batch and returns, per image, the detections scoring at least
    /// `min_score` after NMS at `nms_iou`, in original-image pixels, sorted by score.
    pub fn detect(
        &mut self,
        batch: &[&Prepared],
        min_score: f32,
        nms_iou: f32,
    ) -> Result<Vec<Vec<Detection>>, Error> {
        let (w, h) = (
            self.manifest.input.width as usize,
            self.manifest.input.height as usize,
        );
        let per = 3 * w * h;
        let step = self.model.fixed_batch.unwrap_or(batch.len().max(1));
        let mut out = Vec::with_capacity(batch.len());
        let mut input = Vec::new();
        for group in batch.chunks(step) {
            let b = self.model.fixed_batch.unwrap_or(group.len());
            input.clear();
            input.resize(b * per, 0.0);
            for (i, p) in group.iter().enumerate() {
                input[i * per..(i + 1) * per].copy_from_slice(&p.tensor);
            }
            let name = self.manifest.output.name.clone();
            let res = runtime::run(
                &mut self.model,
                &self.manifest.input.name,
                [b, 3, h, w],
                &input,
                &[&name],
            )?;
            let (shape, data) = &res[0];
            if shape.len() != 3 || shape[0] != b || shape[1] != ROWS {
                return Err(runtime::Error::OutputShape {
                    model: self.model.name.clone(),
                    tensor: name,
                    got: shape.clone(),
                    expected: format!("[{b}, {ROWS}, anchors]"),
                }
                .into());
            }
            let anchors = shape[2];
            for (i, p) in group.iter().enumerate() {
                let img = &data[i * ROWS * anchors..(i + 1) * ROWS * anchors];
                out.push(decode(img, anchors, p, min_score, nms_iou));
            }
        }
        Ok(out)
    }
}

/// Decodes one image's `[56, A]` output: candidates at `min_score`, NMS in model space, then
/// the mapping back to the original image (clipped to it).
pub(crate) fn decode(
    out: &[f32],
    anchors: usize,
    p: &Prepared,
    min_score: f32,
    nms_iou: f32,
) -> Vec<Detection> {
    let at = |row: usize, a: usize| out[row * anchors + a];
    let mut cands = Vec::new();
    for a in 0..anchors {
        let score = at(4, a);
        // NaN scores fail this comparison and are skipped.
        if score.is_nan() || score < min_score {
            continue;
        }
        let (cx, cy, bw, bh) = (at(0, a), at(1, a), at(2, a), at(3, a));
        let mut keypoints = [[0f32; 3]; NUM_KEYPOINTS];
        for (k, kp) in keypoints.iter_mut().enumerate() {
            *kp = [at(5 + 3 * k, a), at(6 + 3 * k, a), at(7 + 3 * k, a)];
        }
        cands.push(Detection {
            bbox: [cx - bw / 2.0, cy - bh / 2.0, cx + bw / 2.0, cy + bh / 2.0],
            score,
            keypoints,
        });
    }
    let (iw, ih) = (p.size.0 as f32, p.size.1 as f32);
    let lb = &p.letterbox;
    nms(cands, nms_iou)
        .into_iter()
        .map(|mut d| {
            let (x1, y1) = lb.to_original(d.bbox[0], d.bbox[1]);
            let (x2, y2) = lb.to_original(d.bbox[2], d.bbox[3]);
            d.bbox = [
                x1.clamp(0.0, iw),
                y1.clamp(0.0, ih),
                x2.clamp(0.0, iw),
                y2.clamp(0.0, ih),
            ];
            for k in d.keypoints.iter_mut() {
                let (x, y) = lb.to_original(k[0], k[1]);
                k[0] = x;
                k[1] = y;
            }
            d
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decode_maps_through_the_letterbox_and_suppresses_duplicates() {
        // Three anchors: two overlapping persons (one suppressed), one below the score.
        let anchors = 3;
        let mut out = vec![0f32; ROWS * anchors];
        let mut put = |a: usize, vals: [f32; 5], kp: (f32, f32, f32)| {
            for (r, v) in vals.iter().enumerate() {
                out[r * anchors + a] = *v;
            }
            for k in 0..NUM_KEYPOINTS {
                out[(5 + 3 * k) * anchors + a] = kp.0;
                out[(6 + 3 * k) * anchors + a] = kp.1;
                out[(7 + 3 * k) * anchors + a] = kp.2;
            }
        };
        put(0, [320.0, 320.0, 100.0, 200.0, 0.9], (320.0, 300.0, 0.8));
        put(1, [322.0, 320.0, 100.0, 200.0, 0.8], (0.0, 0.0, 0.8));
        put(2, [100.0, 100.0, 50.0, 50.0, 0.1], (0.0, 0.0, 0.8));
        // 1280x960 original: scale 0.5, top pad 80.
        let p = Prepared {
            tensor: vec![],
            letterbox: Letterbox::new(1280, 960, 640, 640),
            size: (1280, 960),
        };
        let dets = decode(&out, anchors, &p, 0.3, 0.6);
        assert_eq!(dets.len(), 1);
        let d = dets[0];
        assert_eq!(d.score, 0.9);
        assert_eq!(d.bbox, [540.0, 280.0, 740.0, 680.0]);
        assert_eq!((d.keypoints[3][0], d.keypoints[3][1]), (640.0, 440.0));
    }

    #[test]
    fn decode_skips_nan_scores_and_clips_boxes() {
        let anchors = 2;
        let mut out = vec![0f32; ROWS * anchors];
        out[4 * anchors] = f32::NAN;
        out[1] = 630.0; // cx of anchor 1
        out[anchors + 1] = 320.0;
        out[2 * anchors + 1] = 40.0;
        out[3 * anchors + 1] = 40.0;
        out[4 * anchors + 1] = 0.7;
        let p = Prepared {
            tensor: vec![],
            letterbox: Letterbox::new(640, 640, 640, 640),
            size: (640, 640),
        };
        let dets = decode(&out, anchors, &p, 0.3, 0.6);
        assert_eq!(dets.len(), 1);
        assert_eq!(dets[0].bbox, [610.0, 300.0, 640.0, 340.0]);
    }
}
