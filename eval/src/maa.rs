//! Make-An-Animation's protocol's real motions: "both the samples and the ground truth are
//! brought to 196 frames, and the ground-truth SMPL data and the samples go through the same
//! conversion to the 263-d representation". The ground truth is the split's SMPL motions as
//! `tpp motion import` writes them (keyed by HumanML3D name; `<id>@<from>-<to>` for a caption's
//! sub-range, the range as its text line writes it), matched here to the loader's examples,
//! brought to [`FRAMES`] frames and converted through [`crate::smpl`] and [`crate::features`].
//!
//! How the paper brings a shorter clip to 196 frames is not published; tpp holds its last
//! pose (a longer clip, 197 to 199 frames, keeps its first 197): the clip's own motion is
//! unchanged, at its own speed, and the rest of the window stands still. It reads no file.

use std::collections::HashMap;

use pose::Pose;
use pose::frame::Frame;

use crate::humanml3d::Example;
use crate::{FEATURES, features, smpl};

/// Frames every motion is brought to: 197 frames give the 196 feature rows the paper compares.
pub const FRAMES: usize = crate::MAX_MOTION_LEN + 1;

/// `poses` brought to `frames`: the first `frames`, or all of them and the last held.
pub fn held(poses: &[Pose], frames: usize) -> Vec<Pose> {
    let mut out: Vec<Pose> = poses.iter().take(frames).copied().collect();
    if let Some(&last) = out.last() {
        out.resize(frames, last);
    }
    out
}

/// A range's bits, so that `0.5` in a key and `0.5` in a text line are one key.
type Range = (u64, u64);

/// The examples by the import's keys.
#[derive(Debug, Default)]
pub struct Keys(HashMap<(String, Option<Range>), usize>);

/// `from-to` as two numbers (`0.5-4.0`), trying every `-` so that an exponent's sign is not
/// taken for the separator.
fn range(s: &str) -> Option<Range> {
    s.match_indices('-').find_map(|(i, _)| {
        let a: f64 = s[..i].trim().parse().ok()?;
        let b: f64 = s[i + 1..].trim().parse().ok()?;
        Some((a.to_bits(), b.to_bits()))
    })
}

impl Keys {
    /// The keys of `examples`: a whole clip's id, or its id and its caption's range.
    pub fn of(examples: &[Example]) -> Self {
        let mut m = HashMap::new();
        for (i, e) in examples.iter().enumerate() {
            let r = e
                .line
                .and_then(|_| e.texts.first())
                .map(|t| (t.from.to_bits(), t.to.to_bits()));
            m.insert((e.id.clone(), r), i);
        }
        Keys(m)
    }

    /// The example a motion import's key names, if any.
    pub fn example(&self, key: &str) -> Option<usize> {
        let k = match key.split_once('@') {
            None => (key.to_string(), None),
            Some((id, r)) => (id.to_string(), Some(range(r)?)),
        };
        self.0.get(&k).copied()
    }
}

/// One real motion's features: `poses` (in `from`, at 20 fps) brought to [`FRAMES`] frames,
/// then HumanML3D's conversion with the `target` skeleton's offsets
/// ([`crate::humanml3d::target_skeleton`]): `[196, 263]`.
pub fn truth(poses: &[Pose], from: Frame, target: &features::Frame) -> Result<Vec<f32>, String> {
    if poses.is_empty() {
        return Err("no frames".into());
    }
    let joints = smpl::joints(&held(poses, FRAMES), from)?;
    let f = features::features(&joints, target, features::FEET_THRESHOLD)?;
    debug_assert_eq!(f.rows.len(), (FRAMES - 1) * FEATURES);
    Ok(f.rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::humanml3d::TextLine;

    fn example(id: &str, line: Option<usize>, from: f64, to: f64) -> Example {
        Example {
            id: id.into(),
            line,
            clip: Vec::new().into(),
            frames: 0..0,
            len: 0,
            texts: vec![TextLine {
                line: line.unwrap_or(0),
                caption: "c".into(),
                tokens: Vec::new(),
                from,
                to,
            }],
        }
    }

    #[test]
    fn import_keys_name_whole_clips_and_sub_ranges_as_their_text_lines_write_them() {
        let ex = [
            example("000001", None, 0.0, 0.0),
            example("000001", Some(2), 0.5, 4.0),
            example("M000002", None, 0.0, 0.0),
            example("000003", Some(0), 1e-5, 3.25),
        ];
        let k = Keys::of(&ex);
        assert_eq!(k.example("000001"), Some(0));
        assert_eq!(k.example("000001@0.5-4.0"), Some(1));
        assert_eq!(k.example("000001@0.50-4"), Some(1), "the same numbers");
        assert_eq!(k.example("M000002"), Some(2), "HumanML3D's mirrored clips");
        assert_eq!(
            k.example("000003@1e-5-3.25"),
            Some(3),
            "an exponent's minus"
        );
        assert_eq!(k.example("000001@0.5-3.0"), None, "another range");
        assert_eq!(k.example("000002"), None);
        assert_eq!(k.example("000001@x"), None);
    }

    #[test]
    fn a_short_clip_holds_its_last_pose_and_a_long_one_keeps_its_first_frames() {
        let frames: Vec<Pose> = (0..5)
            .map(|i| {
                let mut p = pose::skeleton::rest_pose();
                p[pose::TRANSLATION.start] = i as f32;
                p
            })
            .collect();
        let h = held(&frames, 8);
        assert_eq!(h.len(), 8);
        assert_eq!(&h[..5], &frames[..]);
        assert!(h[5..].iter().all(|p| *p == frames[4]));
        assert_eq!(held(&frames, 3), frames[..3].to_vec());
        assert!(held(&[], 3).is_empty());
    }

    #[test]
    fn the_truth_is_196_rows_whose_held_tail_stands_still() {
        // A walk of 60 frames along +z with a swinging knee.
        let poses: Vec<Pose> = (0..60)
            .map(|i| {
                let mut p = pose::skeleton::rest_pose();
                p[pose::TRANSLATION.start + 2] = 0.05 * i as f32;
                let a = 0.6 * (i as f32 * 0.3).sin();
                let knee = pose::joint(4).start; // the left knee, about x
                p[knee + 4] = a.cos();
                p[knee + 5] = a.sin();
                p
            })
            .collect();
        let rest = smpl::joints(&[pose::skeleton::rest_pose()], Frame::Training).expect("fk");
        let target = features::offsets(&rest[0]);
        let rows = truth(&poses, Frame::Training, &target).expect("truth");
        assert_eq!(rows.len(), 196 * FEATURES);
        let row = |t: usize| &rows[t * FEATURES..(t + 1) * FEATURES];
        // Root linear velocity (columns 1, 2): moving in the clip, still once it is held.
        let speed = |t: usize| row(t)[1].hypot(row(t)[2]);
        assert!(speed(10) > 0.01, "{}", speed(10));
        assert!(speed(120) < 1e-6, "{}", speed(120));
        assert!(truth(&[], Frame::Training, &target).is_err());
    }
}
