//! What the pictures share: colours, the stick-figure panel ([`View`]) and its drawing, text,
//! and PNG encoding.

use opencv::core::{Mat, Point, Rect, Scalar};
use opencv::imgproc;
use opencv::prelude::*;
use pose::skeleton::{JOINTS, NAMES, PARENTS, forward_kinematics};

/// BGR colours used in the pictures.
pub mod colors {
    /// Page background.
    pub const BACKGROUND: (u8, u8, u8) = (255, 255, 255);
    /// Header strip.
    pub(crate) const HEADER: (u8, u8, u8) = (235, 235, 235);
    /// Person box.
    pub const BOX: (u8, u8, u8) = (0, 200, 0);
    /// Visible keypoints.
    pub const KEYPOINT: (u8, u8, u8) = (0, 0, 255);
    /// Keypoints below the visibility score.
    pub(crate) const KEYPOINT_LOW: (u8, u8, u8) = (150, 150, 150);
    /// Bones of the body's left side.
    pub(crate) const LEFT: (u8, u8, u8) = (255, 80, 0);
    /// Bones of the body's right side.
    pub(crate) const RIGHT: (u8, u8, u8) = (0, 60, 255);
    /// Bones of the spine and head.
    pub const CENTER: (u8, u8, u8) = (40, 40, 40);
    /// Histogram bars.
    pub const BAR: (u8, u8, u8) = (180, 110, 30);
}

pub(crate) fn sc(c: (u8, u8, u8)) -> Scalar {
    Scalar::new(c.0 as f64, c.1 as f64, c.2 as f64, 0.0)
}

/// A square panel showing a stick figure from the front or the side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Left edge.
    pub x0: i32,
    /// Top edge.
    pub y0: i32,
    /// Width and height.
    pub size: i32,
    /// Pixels per metre.
    pub metre: f64,
    /// Side view (z to the right) rather than front view (x to the right).
    pub side: bool,
}

impl View {
    /// Where a joint (camera frame: x right, y down, z forward; metres, root-relative) lands:
    /// the root at the panel's centre.
    pub fn point(&self, p: [f32; 3]) -> (i32, i32) {
        let (cx, cy) = (
            self.x0 as f64 + self.size as f64 / 2.0,
            self.y0 as f64 + self.size as f64 / 2.0,
        );
        let h = if self.side { p[2] } else { p[0] } as f64;
        (
            (cx + h * self.metre).round() as i32,
            (cy + p[1] as f64 * self.metre).round() as i32,
        )
    }
}

/// Root-relative joint positions of a pose by forward kinematics (`None`: a rotation that does
/// not decode).
pub fn root_relative_joints(pose: &pose::Pose) -> Option<[[f32; 3]; JOINTS]> {
    let joints = forward_kinematics(pose)?;
    let root = joints[0];
    Some(joints.map(|j| [j[0] - root[0], j[1] - root[1], j[2] - root[2]]))
}

/// Root-relative joint positions of a pose given in `frame`, in the camera coordinates the
/// views draw (x right, y down): a training-frame pose (y up, facing +z) is seen by a viewer at
/// +z. `None`: a rotation that does not decode.
pub fn viewed_joints(pose: &pose::Pose, frame: pose::frame::Frame) -> Option<[[f32; 3]; JOINTS]> {
    root_relative_joints(&pose::frame::convert(
        pose,
        frame,
        pose::frame::Frame::Camera,
    ))
}

/// The floor under a motion's root-centred figures, for its side views: each frame's root in
/// the camera coordinates the views draw, and the lowest point a joint reaches over the
/// motion. Marks fixed to the floor every [`Ground::MARK`] metres scroll back as the figure
/// moves forward, so that a walk is seen to travel and a walk on the spot to stand.
pub(crate) struct Ground {
    roots: Vec<Option<[f32; 3]>>,
    floor: f32,
}

impl Ground {
    /// Metres between floor marks.
    pub(crate) const MARK: f32 = 0.5;
    const COLOR: (u8, u8, u8) = (150, 150, 150);

    /// The floor of `frames` (given in `frame`); `None` when no frame decodes.
    pub(crate) fn of(frames: &[pose::Pose], frame: pose::frame::Frame) -> Option<Ground> {
        let t = pose::TRANSLATION.start;
        let mut floor = f32::NEG_INFINITY;
        let roots = frames
            .iter()
            .map(|p| {
                let cam = pose::frame::convert(p, frame, pose::frame::Frame::Camera);
                let rel = root_relative_joints(&cam)?;
                let root = [cam[t], cam[t + 1], cam[t + 2]];
                // Camera y points down: the lowest point is the largest y.
                floor = rel.iter().map(|j| j[1] + root[1]).fold(floor, f32::max);
                Some(root)
            })
            .collect();
        floor.is_finite().then_some(Ground { roots, floor })
    }

    /// Frame `i`'s floor in the side view `v`: its row, and the columns of the marks inside the
    /// panel (`None`: the frame does not decode, or the floor is outside the panel).
    pub(crate) fn marks(&self, v: View, i: usize) -> Option<(i32, Vec<i32>)> {
        let root = self.roots.get(i).copied().flatten()?;
        let (_, y) = v.point([0.0, self.floor - root[1], 0.0]);
        if y <= v.y0 || y >= v.y0 + v.size {
            return None;
        }
        let half = v.size as f32 / 2.0 / v.metre as f32;
        let first = ((root[2] - half) / Self::MARK).ceil() as i64;
        let last = ((root[2] + half) / Self::MARK).floor() as i64;
        let cols = (first..=last)
            .map(|k| v.point([0.0, 0.0, k as f32 * Self::MARK - root[2]]).0)
            .filter(|&x| x > v.x0 && x < v.x0 + v.size)
            .collect();
        Some((y, cols))
    }

    /// Draws frame `i`'s floor line and marks into the side view `v` (nothing where
    /// [`Ground::marks`] has none).
    pub(crate) fn draw(&self, canvas: &mut Mat, v: View, i: usize) -> opencv::Result<()> {
        let Some((y, cols)) = self.marks(v, i) else {
            return Ok(());
        };
        let c = sc(Self::COLOR);
        let (a, b) = (Point::new(v.x0 + 1, y), Point::new(v.x0 + v.size - 2, y));
        imgproc::line(canvas, a, b, c, 1, imgproc::LINE_8, 0)?;
        for x in cols {
            let (top, bottom) = (
                Point::new(x, y),
                Point::new(x, (y + 8).min(v.y0 + v.size - 2)),
            );
            imgproc::line(canvas, top, bottom, c, 2, imgproc::LINE_8, 0)?;
        }
        Ok(())
    }
}

/// Draws the panel frame, its title and the figure's bones and joints.
pub(crate) fn figure(
    canvas: &mut Mat,
    rel: &[[f32; 3]; JOINTS],
    v: View,
    title: &str,
) -> opencv::Result<()> {
    imgproc::rectangle(
        canvas,
        Rect::new(v.x0, v.y0, v.size, v.size),
        sc((200, 200, 200)),
        1,
        imgproc::LINE_8,
        0,
    )?;
    text(canvas, title, v.x0 + 8, v.y0 + 18, 0.45)?;
    let q = |j: usize| {
        let (a, b) = v.point(rel[j]);
        Point::new(a, b)
    };
    for (j, parent) in PARENTS.iter().enumerate() {
        if let Some(par) = *parent {
            imgproc::line(canvas, q(par), q(j), sc(side_of(j)), 3, imgproc::LINE_AA, 0)?;
        }
    }
    for j in 0..JOINTS {
        imgproc::circle(canvas, q(j), 4, sc(colors::CENTER), -1, imgproc::LINE_AA, 0)?;
    }
    Ok(())
}

fn side_of(j: usize) -> (u8, u8, u8) {
    let n = NAMES[j];
    if n.starts_with("left") {
        colors::LEFT
    } else if n.starts_with("right") {
        colors::RIGHT
    } else {
        colors::CENTER
    }
}

pub(crate) fn text(img: &mut Mat, s: &str, x: i32, y: i32, scale: f64) -> opencv::Result<()> {
    // Hershey fonts are ASCII: show other characters as '?'.
    let ascii: String = s
        .chars()
        .map(|c| {
            if c.is_ascii() && !c.is_ascii_control() {
                c
            } else {
                '?'
            }
        })
        .collect();
    imgproc::put_text(
        img,
        &ascii,
        Point::new(x, y),
        imgproc::FONT_HERSHEY_SIMPLEX,
        scale,
        sc((0, 0, 0)),
        1,
        imgproc::LINE_AA,
        false,
    )
}

/// Why a picture could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum PngError {
    /// The picture is not 8-bit BGR.
    #[error("the picture is not 8-bit BGR (OpenCV type {0})")]
    Type(i32),
    /// Its pixels could not be read.
    #[error("reading the picture's pixels")]
    Read(#[source] opencv::Error),
    /// The encoder failed.
    #[error("encoding the PNG")]
    Encode(#[source] image::ImageError),
}

/// Encodes a picture (8-bit BGR) as PNG bytes, with the `image` crate: tpp links no image
/// codec of OpenCV's (loading them costs every command a tenth of a second).
pub fn png(img: &Mat) -> Result<Vec<u8>, PngError> {
    if img.typ() != opencv::core::CV_8UC3 {
        return Err(PngError::Type(img.typ()));
    }
    let (w, h) = (img.cols() as u32, img.rows() as u32);
    let mut rgb = Vec::with_capacity(3 * (w * h) as usize);
    for y in 0..img.rows() {
        let row = img.row(y).map_err(PngError::Read)?;
        for px in row.data_bytes().map_err(PngError::Read)?.chunks_exact(3) {
            rgb.extend_from_slice(&[px[2], px[1], px[0]]);
        }
    }
    let mut out = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut out),
        &rgb,
        w,
        h,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(PngError::Encode)?;
    Ok(out)
}
