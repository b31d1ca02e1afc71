//! Pictures, drawn with OpenCV: `tpp inspect --render` (one sample: the image with its box and
//! keypoints, beside front and side views of the 3D stick figure), `tpp inspect --plot`
//! (histograms of detection scores, box sizes and per-joint rotation angles), `tpp sample pose
//! --png` (a sheet of stick figures, one row per prompt) and a training run's `loss.png`.
//!
//! The layouts are fixed and public ([`RenderLayout`], [`PlotLayout`], [`SheetLayout`],
//! [`CurveLayout`]) so that tests can check what was drawn where. Nothing here reads files.

use opencv::core::{self as cv, Mat, Point, Rect, Scalar, Vector};
use opencv::imgcodecs;
use opencv::imgproc;
use opencv::prelude::*;
use pose_lift::POSE_DIM;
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

    /// The front view (`side = false`) or the side view (`side = true`).
    pub fn view(&self, side: bool) -> View {
        View {
            x0: self.image_width + if side { self.panel } else { 0 },
            y0: self.header,
            size: self.panel,
            metre: self.metre,
            side,
        }
    }

    /// Where a root-relative joint lands in the front or side view (see [`View::point`]).
    pub fn view_point(&self, p: [f32; 3], side: bool) -> (i32, i32) {
        self.view(side).point(p)
    }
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
pub fn root_relative_joints(pose: &[f32; POSE_DIM]) -> Option<[[f32; 3]; JOINTS]> {
    let joints = forward_kinematics(pose)?;
    let root = joints[0];
    Some(joints.map(|j| [j[0] - root[0], j[1] - root[1], j[2] - root[2]]))
}

/// Draws the panel frame, its title and the figure's bones and joints.
fn figure(canvas: &mut Mat, rel: &[[f32; 3]; JOINTS], v: View, title: &str) -> opencv::Result<()> {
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

    if let Some(rel) = root_relative_joints(&row.pose) {
        figure(&mut canvas, &rel, lay.view(false), "front (camera view)")?;
        figure(&mut canvas, &rel, lay.view(true), "side (z right, y down)")?;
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

/// Geometry of a `tpp sample pose --png` sheet: one row per prompt, one cell per sample, each
/// cell a front and a side view under a caption strip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SheetLayout {
    /// Rows (prompts).
    pub rows: usize,
    /// Cells per row (samples per prompt).
    pub columns: usize,
}

impl SheetLayout {
    /// Width and height of one view.
    pub const VIEW: i32 = 240;
    /// Height of the caption strip above each row.
    pub const HEADER: i32 = 28;
    /// Pixels per metre.
    pub const METRE: f64 = Self::VIEW as f64 * 0.4;

    /// Picture size.
    pub fn size(&self) -> (i32, i32) {
        (
            self.columns as i32 * 2 * Self::VIEW,
            self.rows as i32 * (Self::HEADER + Self::VIEW),
        )
    }

    /// The front or side view of sample `column` of prompt `row`.
    pub fn view(&self, row: usize, column: usize, side: bool) -> View {
        View {
            x0: (2 * column as i32 + side as i32) * Self::VIEW,
            y0: row as i32 * (Self::HEADER + Self::VIEW) + Self::HEADER,
            size: Self::VIEW,
            metre: Self::METRE,
            side,
        }
    }
}

/// Draws sampled poses, `per_prompt` consecutive poses for each prompt. A pose whose rotations
/// do not decode leaves its cell empty but for a note.
pub fn sample_sheet(
    prompts: &[&str],
    poses: &[[f32; POSE_DIM]],
    per_prompt: usize,
) -> opencv::Result<(Mat, SheetLayout)> {
    let lay = SheetLayout {
        rows: prompts.len(),
        columns: per_prompt.max(1),
    };
    let (w, h) = lay.size();
    let mut canvas = Mat::new_rows_cols_with_default(h, w, cv::CV_8UC3, sc(colors::BACKGROUND))?;
    for (r, prompt) in prompts.iter().enumerate() {
        let y = r as i32 * (SheetLayout::HEADER + SheetLayout::VIEW);
        imgproc::rectangle(
            &mut canvas,
            Rect::new(0, y, w, SheetLayout::HEADER),
            sc(colors::HEADER),
            -1,
            imgproc::LINE_8,
            0,
        )?;
        let caption: String = prompt
            .replace(['\n', '\r'], " ")
            .chars()
            .take(150)
            .collect();
        text(&mut canvas, &caption, 8, y + 19, 0.5)?;
        for c in 0..lay.columns {
            let Some(pose) = poses.get(r * per_prompt + c) else {
                continue;
            };
            match root_relative_joints(pose) {
                Some(rel) => {
                    figure(
                        &mut canvas,
                        &rel,
                        lay.view(r, c, false),
                        &format!("#{c} front"),
                    )?;
                    figure(
                        &mut canvas,
                        &rel,
                        lay.view(r, c, true),
                        &format!("#{c} side"),
                    )?;
                }
                None => {
                    let v = lay.view(r, c, false);
                    text(
                        &mut canvas,
                        "rotation does not decode",
                        v.x0 + 8,
                        v.y0 + 40,
                        0.45,
                    )?;
                }
            }
        }
    }
    Ok((canvas, lay))
}

/// Geometry of a loss-curve picture: steps on x (linear), values on y (log10).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurveLayout {
    /// First and last step shown.
    pub steps: (f64, f64),
    /// log10 of the lowest and highest value shown.
    pub log_range: (f64, f64),
}

impl CurveLayout {
    /// Picture size.
    pub const SIZE: (i32, i32) = (960, 540);
    /// The plot area inside the picture (room for tick labels and the legend around it).
    pub const AREA: (i32, i32, i32, i32) = (80, 40, 860, 440);

    /// Where `(step, value)` lands (`value` > 0).
    pub fn point(&self, step: f64, value: f64) -> (i32, i32) {
        let (x, y, w, h) = Self::AREA;
        let fx = (step - self.steps.0) / (self.steps.1 - self.steps.0).max(1e-12);
        let fy = (value.log10() - self.log_range.0) / (self.log_range.1 - self.log_range.0);
        (
            x + (fx * w as f64).round() as i32,
            y + h - (fy * h as f64).round() as i32,
        )
    }
}

/// Curves of a loss plot: name, colour, and `(step, value)` points.
pub type Curve<'a> = (&'a str, (u8, u8, u8), Vec<(f64, f64)>);

/// Draws loss curves on a log scale; values ≤ 0 or not finite are left out. `None` when no
/// curve has a point to draw.
pub fn loss_curve(title: &str, curves: &[Curve]) -> opencv::Result<Option<(Mat, CurveLayout)>> {
    let pts = || {
        curves
            .iter()
            .flat_map(|c| c.2.iter())
            .filter(|p| p.1 > 0.0 && p.1.is_finite())
    };
    let Some(first) = pts().next() else {
        return Ok(None);
    };
    let (mut s0, mut s1, mut lo, mut hi) = (first.0, first.0, first.1, first.1);
    for p in pts() {
        s0 = s0.min(p.0);
        s1 = s1.max(p.0);
        lo = lo.min(p.1);
        hi = hi.max(p.1);
    }
    if s1 <= s0 {
        s1 = s0 + 1.0;
    }
    let (mut l0, mut l1) = (lo.log10(), hi.log10());
    let pad = ((l1 - l0) * 0.05).max(0.05);
    l0 -= pad;
    l1 += pad;
    let lay = CurveLayout {
        steps: (s0, s1),
        log_range: (l0, l1),
    };
    let (w, h) = CurveLayout::SIZE;
    let (ax, ay, aw, ah) = CurveLayout::AREA;
    let mut canvas = Mat::new_rows_cols_with_default(h, w, cv::CV_8UC3, sc(colors::BACKGROUND))?;
    text(&mut canvas, title, ax, 26, 0.55)?;
    // Ticks: five steps, and every power of ten (or five log-spaced values in a narrow range).
    for i in 0..=4 {
        let step = s0 + (s1 - s0) * i as f64 / 4.0;
        let (x, _) = lay.point(step, 1.0);
        imgproc::line(
            &mut canvas,
            Point::new(x, ay),
            Point::new(x, ay + ah),
            sc((235, 235, 235)),
            1,
            imgproc::LINE_8,
            0,
        )?;
        text(
            &mut canvas,
            &format!("{step:.0}"),
            x - 12,
            ay + ah + 20,
            0.42,
        )?;
    }
    let decades: Vec<f64> = (l0.ceil() as i32..=l1.floor() as i32)
        .map(|e| e as f64)
        .collect();
    let ticks: Vec<f64> = if decades.len() >= 2 {
        decades
    } else {
        (0..=4)
            .map(|i| l0 + (l1 - l0) * (i as f64 + 0.5) / 5.0)
            .collect()
    };
    for e in ticks {
        let v = 10f64.powf(e);
        let (_, y) = lay.point(s0, v);
        imgproc::line(
            &mut canvas,
            Point::new(ax, y),
            Point::new(ax + aw, y),
            sc((235, 235, 235)),
            1,
            imgproc::LINE_8,
            0,
        )?;
        text(&mut canvas, &format!("{v:.3}"), 8, y + 5, 0.42)?;
    }
    imgproc::rectangle(
        &mut canvas,
        Rect::new(ax, ay, aw, ah),
        sc((0, 0, 0)),
        1,
        imgproc::LINE_8,
        0,
    )?;
    text(&mut canvas, "step", ax + aw / 2 - 16, h - 12, 0.45)?;
    for (k, (name, colour, points)) in curves.iter().enumerate() {
        let ok: Vec<Point> = points
            .iter()
            .filter(|p| p.1 > 0.0 && p.1.is_finite())
            .map(|p| {
                let (x, y) = lay.point(p.0, p.1);
                Point::new(x, y)
            })
            .collect();
        for pair in ok.windows(2) {
            imgproc::line(
                &mut canvas,
                pair[0],
                pair[1],
                sc(*colour),
                2,
                imgproc::LINE_AA,
                0,
            )?;
        }
        if let [only] = ok.as_slice() {
            imgproc::circle(&mut canvas, *only, 3, sc(*colour), -1, imgproc::LINE_AA, 0)?;
        }
        let lx = ax + aw - 200 + 100 * (k as i32 % 2);
        let ly = 14 + 14 * (k as i32 / 2);
        imgproc::line(
            &mut canvas,
            Point::new(lx, ly),
            Point::new(lx + 20, ly),
            sc(*colour),
            2,
            imgproc::LINE_8,
            0,
        )?;
        text(&mut canvas, name, lx + 24, ly + 4, 0.4)?;
    }
    Ok(Some((canvas, lay)))
}

/// Encodes a picture as PNG bytes.
pub fn png(img: &Mat) -> opencv::Result<Vec<u8>> {
    let mut buf = Vector::<u8>::new();
    imgcodecs::imencode(".png", img, &mut buf, &Vector::new())?;
    Ok(buf.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(m: &Mat, (x, y): (i32, i32)) -> (u8, u8, u8) {
        let p = m.at_2d::<cv::Vec3b>(y, x).expect("inside");
        (p[0], p[1], p[2])
    }

    #[test]
    fn loss_curves_pass_through_their_points_on_a_log_scale() {
        let loss: Vec<(f64, f64)> = (1..=10)
            .map(|i| (i as f64 * 100.0, 1.0 / i as f64))
            .collect();
        let vb: Vec<(f64, f64)> = vec![(100.0, 0.01), (1000.0, 0.001), (500.0, -1.0)];
        let curves = [
            ("loss", (140, 60, 0), loss.clone()),
            ("vb", (0, 160, 0), vb),
        ];
        let (img, lay) = loss_curve("t", &curves).expect("draws").expect("points");
        assert_eq!((img.cols(), img.rows()), CurveLayout::SIZE);
        assert_eq!(lay.steps, (100.0, 1000.0));
        // The range spans the lowest (0.001) and highest (1) values, padded.
        assert!(lay.log_range.0 < -3.0 && lay.log_range.1 > 0.0, "{lay:?}");
        for &(step, v) in &loss {
            assert_eq!(
                at(&img, lay.point(step, v)),
                (140, 60, 0),
                "loss at step {step}"
            );
        }
        assert_eq!(at(&img, lay.point(100.0, 0.01)), (0, 160, 0));
        // Log scale: a tenfold drop moves by the same height anywhere.
        let (a, b, c) = (
            lay.point(100.0, 1.0).1,
            lay.point(100.0, 0.1).1,
            lay.point(100.0, 0.01).1,
        );
        assert!(((b - a) - (c - b)).abs() <= 1, "{a} {b} {c}");
        // Off the curve: background.
        assert_eq!(at(&img, lay.point(500.0, 0.9)), colors::BACKGROUND);
        assert!(
            loss_curve("t", &[("x", (0, 0, 0), vec![(1.0, 0.0)])])
                .expect("runs")
                .is_none()
        );
    }
}
