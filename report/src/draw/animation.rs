//! An animated GIF of a motion (`tpp sample motion --gif`): one GIF frame per pose at the
//! motion's rate, the stick figure from the front (a viewer at +z) beside the side view, under
//! the title and the time. Figures are root-relative; the side view's floor carries marks fixed
//! to the ground, which scroll back as the figure travels, and the header gives the root's
//! distance travelled on the floor. Looping forever. Encoded with the
//! `image` crate's GIF codec; nothing here writes files.

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame as GifFrame, RgbaImage};
use opencv::core::{self as cv, Mat, Rect};
use opencv::imgproc;
use opencv::prelude::*;

use super::canvas::{Ground, View, colors, figure, sc, text, viewed_joints};

/// Geometry of an animation frame: a header over a front view and a side view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnimationLayout;

impl AnimationLayout {
    /// Width and height of one view.
    pub(crate) const VIEW: i32 = 240;
    /// Height of the header.
    pub(crate) const HEADER: i32 = 40;
    /// Pixels per metre.
    pub(crate) const METRE: f64 = Self::VIEW as f64 * 0.42;

    /// Frame size.
    pub fn size() -> (i32, i32) {
        (2 * Self::VIEW, Self::HEADER + Self::VIEW)
    }

    /// The front (`side` false) or side view.
    pub fn view(side: bool) -> View {
        View {
            x0: side as i32 * Self::VIEW,
            y0: Self::HEADER,
            size: Self::VIEW,
            metre: Self::METRE,
            side,
        }
    }
}

/// Errors of drawing or encoding an animation.
#[derive(Debug, thiserror::Error)]
pub enum AnimationError {
    /// OpenCV failed to draw a frame.
    #[error("failed to draw frame {frame}")]
    Draw {
        /// The frame.
        frame: usize,
        /// OpenCV's error.
        #[source]
        source: opencv::Error,
    },
    /// The GIF codec failed.
    #[error("failed to encode the GIF")]
    Encode(#[source] image::ImageError),
}

/// One frame, BGR.
fn draw(
    title: &str,
    frames: &[pose::Pose],
    ground: Option<&Ground>,
    i: usize,
    fps: f32,
) -> opencv::Result<Mat> {
    let (w, h) = AnimationLayout::size();
    let mut canvas = Mat::new_rows_cols_with_default(h, w, cv::CV_8UC3, sc(colors::BACKGROUND))?;
    imgproc::rectangle(
        &mut canvas,
        Rect::new(0, 0, w, AnimationLayout::HEADER),
        sc(colors::HEADER),
        -1,
        imgproc::LINE_8,
        0,
    )?;
    let line: String = title.replace(['\n', '\r'], " ").chars().take(70).collect();
    text(&mut canvas, &line, 8, 16, 0.45)?;
    let (p, p0) = (&frames[i], &frames[0]);
    let t = pose::TRANSLATION.start;
    let travelled = ((p[t] - p0[t]).powi(2) + (p[t + 2] - p0[t + 2]).powi(2)).sqrt();
    text(
        &mut canvas,
        &format!(
            "frame {i}/{} ({:.2} s); root {travelled:.2} m from its start",
            frames.len(),
            i as f32 / fps.max(1e-6)
        ),
        8,
        33,
        0.4,
    )?;
    match viewed_joints(p, pose::frame::Frame::Training) {
        Some(cam) => {
            figure(&mut canvas, &cam, AnimationLayout::view(false), "front")?;
            if let Some(g) = ground {
                g.draw(&mut canvas, AnimationLayout::view(true), i)?;
            }
            figure(&mut canvas, &cam, AnimationLayout::view(true), "side")?;
        }
        None => text(
            &mut canvas,
            "does not decode",
            8,
            AnimationLayout::HEADER + 40,
            0.45,
        )?,
    }
    Ok(canvas)
}

/// The GIF of `frames` (training frame) at `fps`, titled `title`. GIF delays are in 1/100 s,
/// so rates that do not divide 100 play at the nearest delay.
pub fn animation(title: &str, frames: &[pose::Pose], fps: f32) -> Result<Vec<u8>, AnimationError> {
    let mut bytes = Vec::new();
    {
        let mut enc = GifEncoder::new_with_speed(&mut bytes, 20);
        enc.set_repeat(Repeat::Infinite)
            .map_err(AnimationError::Encode)?;
        let delay = Delay::from_numer_denom_ms(1000, fps.max(1e-3).round().max(1.0) as u32);
        let ground = Ground::of(frames, pose::frame::Frame::Training);
        for i in 0..frames.len() {
            let bgr = draw(title, frames, ground.as_ref(), i, fps)
                .map_err(|source| AnimationError::Draw { frame: i, source })?;
            let (w, h) = AnimationLayout::size();
            let data = bgr
                .data_bytes()
                .map_err(|source| AnimationError::Draw { frame: i, source })?;
            let rgba: Vec<u8> = data
                .chunks_exact(3)
                .flat_map(|c| [c[2], c[1], c[0], 255])
                .collect();
            let img = RgbaImage::from_raw(w as u32, h as u32, rgba)
                .expect("a buffer of width × height × 4 bytes");
            enc.encode_frame(GifFrame::from_parts(img, 0, 0, delay))
                .map_err(AnimationError::Encode)?;
        }
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::AnimationDecoder;
    use image::codecs::gif::GifDecoder;

    #[test]
    fn one_gif_frame_per_pose_at_the_motion_rate_with_the_figure_drawn() {
        let mut frames = vec![pose::skeleton::rest_pose(); 4];
        frames[3][pose::TRANSLATION.start + 2] = 1.5;
        let gif = animation("a person walks", &frames, 20.0).expect("encodes");
        let dec = GifDecoder::new(std::io::Cursor::new(&gif)).expect("a GIF");
        let decoded: Vec<_> = dec.into_frames().collect::<Result<_, _>>().expect("frames");
        assert_eq!(decoded.len(), 4);
        let (num, den) = decoded[0].delay().numer_denom_ms();
        assert_eq!(num as f64 / den as f64, 50.0);
        let img = decoded[0].buffer();
        let (w, h) = AnimationLayout::size();
        assert_eq!((img.width(), img.height()), (w as u32, h as u32));
        // The head (joint 15) of the front view is drawn in the centre colour.
        let cam = viewed_joints(&frames[0], pose::frame::Frame::Training).expect("fk");
        let (x, y) = AnimationLayout::view(false).point(cam[15]);
        let px = img.get_pixel(x as u32, y as u32);
        let c = colors::CENTER;
        let near = |a: u8, b: u8| (a as i32 - b as i32).abs() < 40;
        assert!(
            near(px[0], c.2) && near(px[1], c.1) && near(px[2], c.0),
            "head pixel {px:?}"
        );
    }

    #[test]
    fn the_side_views_floor_marks_stay_put_on_the_ground_as_the_figure_travels() {
        let t = pose::TRANSLATION.start;
        let frames: Vec<pose::Pose> = (0..3)
            .map(|i| {
                let mut p = pose::skeleton::rest_pose();
                p[t + 1] = 0.9;
                p[t + 2] = 0.3 * i as f32;
                p
            })
            .collect();
        let ground = Ground::of(&frames, pose::frame::Frame::Training).expect("decodes");
        let v = AnimationLayout::view(true);
        // The floor is under the feet: the lowest joint's row.
        let cam = viewed_joints(&frames[0], pose::frame::Frame::Training).expect("fk");
        let lowest = cam.iter().map(|j| v.point(*j).1).max().expect("joints");
        let mut seen = Vec::new();
        for (i, p) in frames.iter().enumerate() {
            let (y, cols) = ground.marks(v, i).expect("the floor is in the panel");
            assert!((y - lowest).abs() <= 1, "floor row {y}, feet at {lowest}");
            assert!(cols.len() >= 3, "{cols:?}");
            // Each mark, put back where the root is, lands on a whole number of spacings:
            // the marks are fixed to the floor, not to the figure.
            let root =
                pose::frame::convert(p, pose::frame::Frame::Training, pose::frame::Frame::Camera)
                    [t + 2];
            let cx = v.x0 as f32 + v.size as f32 / 2.0;
            for &x in &cols {
                let at = (x as f32 - cx) / v.metre as f32 + root;
                let k = at / Ground::MARK;
                assert!((k - k.round()).abs() < 0.03, "frame {i}: mark at {at} m");
            }
            seen.push(cols);
        }
        assert_ne!(seen[0], seen[1], "the marks scroll as the root moves 0.3 m");
        // And they are drawn: a mark's pixel, away from the figure, in the GIF's second frame.
        let gif = animation("a person walks", &frames, 20.0).expect("encodes");
        let dec = GifDecoder::new(std::io::Cursor::new(&gif)).expect("a GIF");
        let decoded: Vec<_> = dec.into_frames().collect::<Result<_, _>>().expect("frames");
        let (y, cols) = ground.marks(v, 1).expect("floor");
        let cx = v.x0 + v.size / 2;
        let x = *cols
            .iter()
            .max_by_key(|&&x| (x - cx).abs())
            .expect("a mark");
        let px = decoded[1].buffer().get_pixel(x as u32, (y + 4) as u32);
        assert!(
            px[0].abs_diff(150) < 30 && px[1].abs_diff(150) < 30,
            "mark pixel {px:?}"
        );
    }
}
