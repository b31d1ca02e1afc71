//! Pictures of a dataset, drawn with OpenCV: `--render` (one sample: the image with its box and
//! keypoints, beside front and side views of the 3D stick figure) and `--plot` (histograms of
//! detection scores, box sizes and per-joint rotation angles).
//!
//! The layouts are fixed and public ([`RenderLayout`], [`PlotLayout`]) so that tests can check
//! what was drawn where.

use opencv::core::{self as cv, Mat, Point, Rect, Scalar, Vector};
use opencv::imgcodecs;
use opencv::imgproc;
use opencv::prelude::*;
use pose_lift::skeleton::{JOINTS, NAMES, PARENTS, forward_kinematics};

use crate::inspect::Histogram;

/// BGR colours used in the pictures.
pub mod colors {
    /// Page background.
    pub const BACKGROUND: (u8, u8, u8) = (255, 255, 255);
    /// Header strip.
    pub const HEADER: (u8, u8, u8) = (235, 235, 235);
    /// Person box.
    pub const BOX: (u8, u8, u8) = (0, 200, 0);
    /// Visible keypoints.
    pub const KEYPOINT: (u8, u8, u8) = (0, 0, 255);
    /// Keypoints below the visibility score.
    pub const KEYPOINT_LOW: (u8, u8, u8) = (150, 150, 150);
    /// Bones of the body's left side.
    pub const LEFT: (u8, u8, u8) = (255, 80, 0);
    /// Bones of the body's right side.
    pub const RIGHT: (u8, u8, u8) = (0, 60, 255);
    /// Bones of the spine and head.
    pub const CENTER: (u8, u8, u8) = (40, 40, 40);
    /// Histogram bars.
    pub const BAR: (u8, u8, u8) = (180, 110, 30);
}

fn sc(c: (u8, u8, u8)) -> Scalar {
    Scalar::new(c.0 as f64, c.1 as f64, c.2 as f64, 0.0)
}

/// COCO keypoint pairs joined in the 2D overlay.
const COCO_EDGES: [(usize, usize); 16] = [
    (5, 7),
    (7, 9),
    (6, 8),
    (8, 10),
    (5, 6),
    (5, 11),
    (6, 12),
    (11, 12),
    (11, 13),
    (13, 15),
    (12, 14),
    (14, 16),
    (0, 1),
    (0, 2),
    (1, 3),
    (2, 4),
];

/// Geometry of a `--render` picture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderLayout {
    /// Height of the header strip (key and caption).
    pub header: i32,
    /// Height of the image and of each 3D view, and the width of each view.
    pub panel: i32,
    /// Width of the scaled image.
    pub image_width: i32,
    /// Scale from original image pixels to picture pixels.
    pub image_scale: f64,
    /// Pixels per metre in the 3D views.
    pub metre: f64,
}

impl RenderLayout {
    /// Panel height in pixels.
    pub const PANEL: i32 = 480;
    /// Header height in pixels.
    pub const HEADER: i32 = 40;

    /// The layout for an image of `width × height`.
    pub fn new(width: i32, height: i32) -> Self {
        let image_scale = Self::PANEL as f64 / height.max(1) as f64;
        Self {
            header: Self::HEADER,
            panel: Self::PANEL,
            image_width: ((width as f64 * image_scale).round() as i32).max(1),
            image_scale,
            metre: Self::PANEL as f64 * 0.4,
        }
    }

    /// Total picture size.
    pub fn size(&self) -> (i32, i32) {
        (self.image_width + 2 * self.panel, self.header + self.panel)
    }

    /// Where an original-image point lands.
    pub fn image_point(&self, x: f32, y: f32) -> (i32, i32) {
        (
            (x as f64 * self.image_scale).round() as i32,
            (y as f64 * self.image_scale).round() as i32 + self.header,
        )
    }

    /// Where a joint (camera frame: x right, y down, z forward; metres, root-relative) lands in
    /// the front view (`side = false`) or the side view (`side = true`, z to the right).
    pub fn view_point(&self, p: [f32; 3], side: bool) -> (i32, i32) {
        let x0 = self.image_width + if side { self.panel } else { 0 };
        let (cx, cy) = (
            x0 as f64 + self.panel as f64 / 2.0,
            self.header as f64 + self.panel as f64 / 2.0,
        );
        let h = if side { p[2] } else { p[0] } as f64;
        (
            (cx + h * self.metre).round() as i32,
            (cy + p[1] as f64 * self.metre).round() as i32,
        )
    }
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

fn text(img: &mut Mat, s: &str, x: i32, y: i32, scale: f64) -> opencv::Result<()> {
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

/// Draws one sample. `image` is the decoded upright image of the row.
pub fn render(
    row: &dataset::PoseRecord,
    image: &Mat,
    keypoint_score: f32,
) -> opencv::Result<(Mat, RenderLayout)> {
    let lay = RenderLayout::new(image.cols(), image.rows());
    let (w, h) = lay.size();
    let mut canvas = Mat::new_rows_cols_with_default(h, w, cv::CV_8UC3, sc(colors::BACKGROUND))?;
    imgproc::rectangle(
        &mut canvas,
        Rect::new(0, 0, w, lay.header),
        sc(colors::HEADER),
        -1,
        imgproc::LINE_8,
        0,
    )?;
    let caption: String = row
        .caption
        .replace(['\n', '\r'], " ")
        .chars()
        .take(110)
        .collect();
    text(
        &mut canvas,
        &format!("{}  (score {:.2})", row.key, row.det_score),
        8,
        16,
        0.45,
    )?;
    text(&mut canvas, &caption, 8, 34, 0.45)?;

    let mut scaled = Mat::default();
    imgproc::resize(
        image,
        &mut scaled,
        cv::Size::new(lay.image_width, lay.panel),
        0.0,
        0.0,
        imgproc::INTER_AREA,
    )?;
    {
        let mut roi = Mat::roi_mut(
            &mut canvas,
            Rect::new(0, lay.header, lay.image_width, lay.panel),
        )?;
        scaled.copy_to(&mut roi)?;
    }
    let p = |x: f32, y: f32| {
        let (a, b) = lay.image_point(x, y);
        Point::new(a, b)
    };
    let kp = |k: usize| {
        (
            row.keypoints[3 * k],
            row.keypoints[3 * k + 1],
            row.keypoints[3 * k + 2],
        )
    };
    for (a, b) in COCO_EDGES {
        let (ka, kb) = (kp(a), kp(b));
        if ka.2 >= keypoint_score && kb.2 >= keypoint_score {
            imgproc::line(
                &mut canvas,
                p(ka.0, ka.1),
                p(kb.0, kb.1),
                sc((0, 220, 220)),
                2,
                imgproc::LINE_AA,
                0,
            )?;
        }
    }
    let (x1, y1) = lay.image_point(row.bbox[0], row.bbox[1]);
    let (x2, y2) = lay.image_point(row.bbox[2], row.bbox[3]);
    imgproc::rectangle(
        &mut canvas,
        Rect::new(x1, y1, (x2 - x1).max(1), (y2 - y1).max(1)),
        sc(colors::BOX),
        2,
        imgproc::LINE_8,
        0,
    )?;
    for k in 0..17 {
        let (x, y, s) = kp(k);
        let c = if s >= keypoint_score {
            colors::KEYPOINT
        } else {
            colors::KEYPOINT_LOW
        };
        imgproc::circle(&mut canvas, p(x, y), 4, sc(c), -1, imgproc::LINE_AA, 0)?;
    }

    if let Some(joints) = forward_kinematics(&row.pose) {
        let root = joints[0];
        let rel: Vec<[f32; 3]> = joints
            .iter()
            .map(|j| [j[0] - root[0], j[1] - root[1], j[2] - root[2]])
            .collect();
        for side in [false, true] {
            let x0 = lay.image_width + if side { lay.panel } else { 0 };
            imgproc::rectangle(
                &mut canvas,
                Rect::new(x0, lay.header, lay.panel, lay.panel),
                sc((200, 200, 200)),
                1,
                imgproc::LINE_8,
                0,
            )?;
            text(
                &mut canvas,
                if side {
                    "side (z right, y down)"
                } else {
                    "front (camera view)"
                },
                x0 + 8,
                lay.header + 18,
                0.45,
            )?;
            let q = |j: usize| {
                let (a, b) = lay.view_point(rel[j], side);
                Point::new(a, b)
            };
            for (j, parent) in PARENTS.iter().enumerate() {
                if let Some(par) = *parent {
                    imgproc::line(
                        &mut canvas,
                        q(par),
                        q(j),
                        sc(side_of(j)),
                        3,
                        imgproc::LINE_AA,
                        0,
                    )?;
                }
            }
            for j in 0..JOINTS {
                imgproc::circle(
                    &mut canvas,
                    q(j),
                    4,
                    sc(colors::CENTER),
                    -1,
                    imgproc::LINE_AA,
                    0,
                )?;
            }
        }
    }
    Ok((canvas, lay))
}

/// Geometry of a `--plot` picture: a row of two histograms, then one per joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlotLayout;

impl PlotLayout {
    /// Picture width.
    pub const WIDTH: i32 = 1200;
    /// Height of the top row.
    pub const TOP: i32 = 300;
    /// Columns of joint panels.
    pub const JOINT_COLUMNS: i32 = 6;
    /// Size of one joint panel.
    pub const JOINT_PANEL: (i32, i32) = (200, 150);
    /// Bins of the score and box histograms.
    pub const BINS: usize = 20;

    /// Picture size.
    pub fn size() -> (i32, i32) {
        let rows = (JOINTS as i32 + Self::JOINT_COLUMNS - 1) / Self::JOINT_COLUMNS;
        (Self::WIDTH, Self::TOP + rows * Self::JOINT_PANEL.1)
    }

    /// Panel of the detection scores, box sizes, or joint `j`.
    pub fn panel(which: Panel) -> Rect {
        match which {
            Panel::Score => Rect::new(0, 0, Self::WIDTH / 2, Self::TOP),
            Panel::Box => Rect::new(Self::WIDTH / 2, 0, Self::WIDTH / 2, Self::TOP),
            Panel::Joint(j) => {
                let (c, r) = (
                    j as i32 % Self::JOINT_COLUMNS,
                    j as i32 / Self::JOINT_COLUMNS,
                );
                Rect::new(
                    c * Self::JOINT_PANEL.0,
                    Self::TOP + r * Self::JOINT_PANEL.1,
                    Self::JOINT_PANEL.0,
                    Self::JOINT_PANEL.1,
                )
            }
        }
    }

    /// The area inside a panel where bars stand (their bottoms on its lower edge).
    pub fn bars(panel: Rect) -> Rect {
        let (l, t, r, b) = (12, 26, 12, 22);
        Rect::new(
            panel.x + l,
            panel.y + t,
            panel.width - l - r,
            panel.height - t - b,
        )
    }

    /// The horizontal span `[x0, x1)` of bin `i` of `n` in a bar area.
    pub fn bin_span(area: Rect, i: usize, n: usize) -> (i32, i32) {
        let w = area.width as f64 / n as f64;
        (
            area.x + (i as f64 * w).round() as i32,
            area.x + ((i + 1) as f64 * w).round() as i32,
        )
    }
}

/// The panels of a plot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Panel {
    /// Detection scores.
    Score,
    /// Shorter side of the person boxes.
    Box,
    /// Rotation angle of joint `j`.
    Joint(usize),
}

fn histogram(
    canvas: &mut Mat,
    panel: Rect,
    title: &str,
    h: &Histogram,
    axis: (&str, &str),
) -> opencv::Result<()> {
    imgproc::rectangle(canvas, panel, sc((210, 210, 210)), 1, imgproc::LINE_8, 0)?;
    text(canvas, title, panel.x + 8, panel.y + 17, 0.42)?;
    let area = PlotLayout::bars(panel);
    let top = h.bins.iter().copied().max().unwrap_or(0).max(1);
    for (i, &c) in h.bins.iter().enumerate() {
        if c == 0 {
            continue;
        }
        let (x0, x1) = PlotLayout::bin_span(area, i, h.bins.len());
        let bh = ((c as f64 / top as f64) * area.height as f64)
            .round()
            .max(1.0) as i32;
        let r = Rect::new(x0 + 1, area.y + area.height - bh, (x1 - x0 - 2).max(1), bh);
        imgproc::rectangle(canvas, r, sc(colors::BAR), -1, imgproc::LINE_8, 0)?;
    }
    let base = area.y + area.height;
    imgproc::line(
        canvas,
        Point::new(area.x, base),
        Point::new(area.x + area.width, base),
        sc((0, 0, 0)),
        1,
        imgproc::LINE_8,
        0,
    )?;
    text(canvas, axis.0, area.x, base + 16, 0.38)?;
    text(
        canvas,
        axis.1,
        area.x + area.width - 8 * axis.1.len() as i32,
        base + 16,
        0.38,
    )?;
    Ok(())
}

/// The data a plot shows.
#[derive(Debug, Clone)]
pub struct PlotData {
    /// Detection scores over [0, 1].
    pub score: Histogram,
    /// Box shorter sides over [0, max].
    pub box_short: Histogram,
    /// Joint angles over [0, π].
    pub angles: Vec<Histogram>,
}

impl PlotData {
    /// Bins the values: scores, box shorter sides and the per-joint angles of every row.
    pub fn new(scores: &[f32], shorts: &[f32], angles: Vec<Histogram>) -> Self {
        let mut score = Histogram::new(0.0, 1.0, PlotLayout::BINS);
        scores.iter().for_each(|v| score.add(*v as f64));
        let hi = shorts.iter().copied().fold(1.0f32, f32::max) as f64 * 1.0001;
        let mut box_short = Histogram::new(0.0, hi, PlotLayout::BINS);
        shorts.iter().for_each(|v| box_short.add(*v as f64));
        Self {
            score,
            box_short,
            angles,
        }
    }
}

/// Draws the histograms.
pub fn plot(d: &PlotData, rows: u64) -> opencv::Result<Mat> {
    let (w, h) = PlotLayout::size();
    let mut canvas = Mat::new_rows_cols_with_default(h, w, cv::CV_8UC3, sc(colors::BACKGROUND))?;
    histogram(
        &mut canvas,
        PlotLayout::panel(Panel::Score),
        &format!("detection score ({rows} rows)"),
        &d.score,
        ("0", "1"),
    )?;
    let hi = format!("{:.0} px", d.box_short.hi);
    histogram(
        &mut canvas,
        PlotLayout::panel(Panel::Box),
        "person box, shorter side",
        &d.box_short,
        ("0", &hi),
    )?;
    for (j, a) in d.angles.iter().enumerate() {
        histogram(
            &mut canvas,
            PlotLayout::panel(Panel::Joint(j)),
            &format!("{j} {} angle", NAMES[j]),
            a,
            ("0", "pi"),
        )?;
    }
    Ok(canvas)
}

/// Encodes a picture as PNG bytes.
pub fn png(img: &Mat) -> opencv::Result<Vec<u8>> {
    let mut buf = Vector::<u8>::new();
    imgcodecs::imencode(".png", img, &mut buf, &Vector::new())?;
    Ok(buf.to_vec())
}
