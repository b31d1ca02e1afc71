//! `tpp inspect MOTIONS --render KEY`: a filmstrip of one motion example — stick figures at
//! evenly spaced frames, front views over side views, under the key and first caption. The
//! figures are in the training frame (y up, facing +z), drawn as a viewer at +z sees them.

use opencv::core::{self as cv, Mat, Rect};
use opencv::imgproc;

use super::canvas::{Ground, View, colors, figure, sc, text, viewed_joints};

/// Geometry of a filmstrip: `panels` columns, a front row and a side row under a header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilmstripLayout {
    /// Frames shown.
    pub panels: usize,
}

impl FilmstripLayout {
    /// Width and height of one view.
    pub(crate) const VIEW: i32 = 200;
    /// Height of the header.
    pub(crate) const HEADER: i32 = 44;
    /// Pixels per metre.
    pub(crate) const METRE: f64 = Self::VIEW as f64 * 0.42;
    /// Frames shown at most.
    pub(crate) const PANELS: usize = 8;

    /// Picture size.
    pub fn size(&self) -> (i32, i32) {
        (
            self.panels as i32 * Self::VIEW,
            Self::HEADER + 2 * Self::VIEW,
        )
    }

    /// The view of panel `i`.
    pub fn view(&self, i: usize, side: bool) -> View {
        View {
            x0: i as i32 * Self::VIEW,
            y0: Self::HEADER + side as i32 * Self::VIEW,
            size: Self::VIEW,
            metre: Self::METRE,
            side,
        }
    }

    /// The frames shown for a motion of `n` frames: evenly spaced, first and last included.
    pub fn frames(&self, n: usize) -> Vec<usize> {
        match (self.panels, n) {
            (_, 0) | (0, _) => vec![],
            (1, _) | (_, 1) => vec![0],
            (k, n) => (0..k.min(n))
                .map(|i| i * (n - 1) / (k.min(n) - 1))
                .collect(),
        }
    }
}

/// Draws a filmstrip of `frames` (training frame) at `fps`, titled `title`.
pub fn filmstrip(
    title: &str,
    frames: &[pose::Pose],
    fps: f32,
) -> opencv::Result<(Mat, FilmstripLayout)> {
    let lay = FilmstripLayout {
        panels: FilmstripLayout::PANELS.min(frames.len()).max(1),
    };
    let (w, h) = lay.size();
    let mut canvas = Mat::new_rows_cols_with_default(h, w, cv::CV_8UC3, sc(colors::BACKGROUND))?;
    imgproc::rectangle(
        &mut canvas,
        Rect::new(0, 0, w, FilmstripLayout::HEADER),
        sc(colors::HEADER),
        -1,
        imgproc::LINE_8,
        0,
    )?;
    let line: String = title.replace(['\n', '\r'], " ").chars().take(150).collect();
    text(&mut canvas, &line, 8, 18, 0.5)?;
    text(
        &mut canvas,
        &format!(
            "{} frames at {fps:.1} fps; front (viewer at +z) over side",
            frames.len()
        ),
        8,
        36,
        0.42,
    )?;
    let ground = Ground::of(frames, pose::frame::Frame::Training);
    for (i, &f) in lay.frames(frames.len()).iter().enumerate() {
        let Some(cam) = viewed_joints(&frames[f], pose::frame::Frame::Training) else {
            text(
                &mut canvas,
                "does not decode",
                lay.view(i, false).x0 + 8,
                lay.view(i, false).y0 + 40,
                0.45,
            )?;
            continue;
        };
        let t = f as f32 / fps.max(1e-6);
        figure(
            &mut canvas,
            &cam,
            lay.view(i, false),
            &format!("{f} ({t:.1} s)"),
        )?;
        if let Some(g) = &ground {
            g.draw(&mut canvas, lay.view(i, true), f)?;
        }
        figure(&mut canvas, &cam, lay.view(i, true), "side")?;
    }
    Ok((canvas, lay))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_spread_over_the_motion_first_and_last_included() {
        let lay = FilmstripLayout { panels: 8 };
        assert_eq!(lay.frames(100), vec![0, 14, 28, 42, 56, 70, 84, 99]);
        assert_eq!(lay.frames(3), vec![0, 1, 2]);
        assert_eq!(lay.frames(0), Vec::<usize>::new());
    }

    #[test]
    fn an_upright_figure_stands_head_up_in_the_front_view() {
        let frames = vec![pose::skeleton::rest_pose(); 2];
        let (img, lay) = filmstrip("k", &frames, 20.0).expect("draw");
        assert_eq!((img.cols(), img.rows()), lay.size());
        let v = lay.view(0, false);
        let cam = viewed_joints(&frames[0], pose::frame::Frame::Training).expect("fk");
        // The head (joint 15) is drawn above the root.
        assert!(v.point(cam[15]).1 < v.point(cam[0]).1);
        use opencv::prelude::*;
        let (x, y) = v.point(cam[15]);
        let px = *img.at_2d::<cv::Vec3b>(y, x).expect("px");
        assert_eq!((px[0], px[1], px[2]), colors::CENTER);
    }
}
