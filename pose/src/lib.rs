//! The pose frame every part of tpp shares: 135 floats per pose — the 6D rotations of the SMPL
//! root and body joints 1–21 (SMPL joint order), then the translation x, y, z — with named
//! ranges for its parts, the rotation maths ([`rotation`]), the SMPL skeleton ([`skeleton`]:
//! parents, neutral rest offsets, forward kinematics) and the body frames ([`frame`]: the
//! training frame, each source's conversion into it, mirroring, motion normalisation) and the
//! BVH text of a motion ([`bvh`]).
//!
//! `pose` has no dependencies and does no I/O: plain functions over arrays. It knows nothing of
//! models, files or tensors; the crates that read or write poses (`pose_lift`, `dataset`,
//! `train`, `report`) take the layout from here instead of spelling out indices.

pub mod bvh;
pub mod frame;
pub mod rotation;
pub mod skeleton;

use std::ops::Range;

/// Body joints kept in a pose frame (SMPL joints 1–21; SMPL's two hand joints are dropped).
pub const BODY_JOINTS: usize = 21;
/// Joints whose rotations a frame holds: the root and the 21 body joints.
pub const JOINTS: usize = 1 + BODY_JOINTS;
/// Floats in one pose frame: 6D root + 21 × 6D body joints + 3 translation.
pub const POSE_DIM: usize = 6 * JOINTS + 3;
/// The root's 6D rotation.
pub const ROOT: Range<usize> = 0..6;
/// The body joints' 6D rotations (joints 1–21, six floats each).
pub const BODY: Range<usize> = 6..6 * JOINTS;
/// Every joint's 6D rotation (root, then body).
pub const ROTATIONS: Range<usize> = 0..6 * JOINTS;
/// The translation x, y, z.
pub const TRANSLATION: Range<usize> = 6 * JOINTS..POSE_DIM;
/// Floats of SMPL's axis-angle `body_pose` for joints 1–21.
pub const BODY_AXIS_ANGLE: usize = 3 * BODY_JOINTS;

/// One pose frame.
pub type Pose = [f32; POSE_DIM];

/// The six floats of joint `j`'s 6D rotation (0 = root).
pub const fn joint(j: usize) -> Range<usize> {
    6 * j..6 * j + 6
}

/// The 6D rotation of joint `j` (0 = root) of a frame.
pub fn joint_6d(pose: &Pose, j: usize) -> [f32; 6] {
    let mut out = [0f32; 6];
    out.copy_from_slice(&pose[joint(j)]);
    out
}

/// The largest translation component a pose may have, metres: a person is never 10 km from the
/// origin of its own capture (or of the camera that saw it).
pub const MAX_TRANSLATION_M: f32 = 1.0e4;

/// What makes `pose` unusable for training, if anything: a value that is not finite, a joint
/// whose 6D rotation is not orthonormal or not a proper rotation (within
/// [`rotation::ROTATION_TOLERANCE`], the rule of `tpp inspect --verify`), or a translation
/// beyond [`MAX_TRANSLATION_M`].
pub fn pose_problem(pose: &Pose) -> Option<String> {
    if let Some(k) = pose.iter().position(|v| !v.is_finite()) {
        return Some(format!("channel {k} is {}", pose[k]));
    }
    for j in 0..JOINTS {
        if let Some(why) = rotation::sixd_problem(&joint_6d(pose, j)) {
            return Some(format!("joint {j}: {why}"));
        }
    }
    let t = &pose[TRANSLATION];
    if t.iter().any(|v| v.abs() > MAX_TRANSLATION_M) {
        return Some(format!(
            "translation {t:?} is more than {MAX_TRANSLATION_M} m from the origin"
        ));
    }
    None
}

/// A frame's translation.
pub fn translation(pose: &Pose) -> [f32; 3] {
    [
        pose[TRANSLATION.start],
        pose[TRANSLATION.start + 1],
        pose[TRANSLATION.start + 2],
    ]
}

/// SMPL's axis-angle layout of a frame: `global_orient` [3], `body_pose` [63] (joints 1–21),
/// `transl` [3]; `None` if a 6D pair is degenerate.
pub fn to_smpl_axis_angle(pose: &Pose) -> Option<([f32; 3], [f32; BODY_AXIS_ANGLE], [f32; 3])> {
    let aa = |j: usize| {
        rotation::sixd_to_matrix(&joint_6d(pose, j)).map(|m| rotation::matrix_to_axis_angle(&m))
    };
    let root = aa(0)?;
    let mut body = [0f32; BODY_AXIS_ANGLE];
    for j in 1..JOINTS {
        body[3 * (j - 1)..3 * j].copy_from_slice(&aa(j)?);
    }
    Some((root, body, translation(pose)))
}

/// The mean geodesic angle (radians) between the 21 body joints' rotations of two frames
/// (SMPL joints 1–21; the root and the translation are left out: they say where the body is,
/// not what pose it holds). `None` if a 6D pair of either frame is degenerate.
pub fn body_angle(a: &Pose, b: &Pose) -> Option<f32> {
    let mut sum = 0f32;
    for j in 1..JOINTS {
        let ra = rotation::sixd_to_matrix(&joint_6d(a, j))?;
        let rb = rotation::sixd_to_matrix(&joint_6d(b, j))?;
        sum += rotation::geodesic_angle(&ra, &rb);
    }
    Some(sum / BODY_JOINTS as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pose_that_is_not_one_is_named() {
        let rest = skeleton::rest_pose();
        assert_eq!(pose_problem(&rest), None);
        let mut p = rest;
        p[3] = f32::NAN;
        assert_eq!(pose_problem(&p).as_deref(), Some("channel 3 is NaN"));
        let mut p = rest;
        p[6 * 4..6 * 5].fill(0.0);
        assert!(pose_problem(&p).is_some_and(|w| w.starts_with("joint 4:")));
        let mut p = rest;
        p[TRANSLATION.start + 1] = 1e30;
        assert!(pose_problem(&p).is_some_and(|w| w.contains("from the origin")));
        // Scaled columns are not a rotation, however finite.
        let mut p = rest;
        for v in &mut p[..6] {
            *v *= 1e15;
        }
        assert!(pose_problem(&p).is_some_and(|w| w.starts_with("joint 0:")));
    }

    #[test]
    fn the_ranges_tile_the_frame_in_order() {
        assert_eq!(POSE_DIM, 135);
        assert_eq!(ROOT.end, BODY.start);
        assert_eq!(BODY.end, TRANSLATION.start);
        assert_eq!(TRANSLATION.end, POSE_DIM);
        assert_eq!(joint(21), 126..132);
        assert_eq!(ROTATIONS, 0..132);
    }

    #[test]
    fn body_angle_is_the_mean_over_the_21_body_joints_only() {
        use rotation::{axis_angle_to_matrix, matrix_to_6d};
        let rest = skeleton::rest_pose();
        let mut bent = rest;
        // One body joint by 0.42 rad, the root and the translation by anything: 0.42 / 21.
        bent[joint(4)].copy_from_slice(&matrix_to_6d(&axis_angle_to_matrix([0.42, 0.0, 0.0])));
        bent[joint(0)].copy_from_slice(&matrix_to_6d(&axis_angle_to_matrix([0.0, 2.0, 0.0])));
        bent[TRANSLATION].copy_from_slice(&[5.0, 1.0, -3.0]);
        let a = body_angle(&rest, &bent).expect("decodes");
        assert!((a - 0.42 / 21.0).abs() < 1e-5, "{a}");
        assert_eq!(body_angle(&rest, &rest), Some(0.0));
        bent[joint(7)].fill(0.0);
        assert_eq!(body_angle(&rest, &bent), None);
    }

    #[test]
    fn axis_angle_layout_is_root_then_joints_1_to_21_then_translation() {
        use rotation::{axis_angle_to_matrix, matrix_to_6d};
        let mut pose = skeleton::rest_pose();
        let set = |pose: &mut Pose, j: usize, aa: [f32; 3]| {
            pose[joint(j)].copy_from_slice(&matrix_to_6d(&axis_angle_to_matrix(aa)));
        };
        set(&mut pose, 0, [0.3, 0.0, 0.0]);
        set(&mut pose, 1, [0.0, 0.5, 0.0]);
        set(&mut pose, 21, [0.0, 0.0, -0.7]);
        pose[TRANSLATION].copy_from_slice(&[0.1, 0.2, 3.0]);
        let (o, b, t) = to_smpl_axis_angle(&pose).expect("decodes");
        let close = |a: &[f32], w: &[f32]| a.iter().zip(w).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(close(&o, &[0.3, 0.0, 0.0]), "{o:?}");
        assert!(close(&b[0..3], &[0.0, 0.5, 0.0]), "{:?}", &b[0..3]);
        assert!(close(&b[60..63], &[0.0, 0.0, -0.7]), "{:?}", &b[60..63]);
        assert_eq!(t, [0.1, 0.2, 3.0]);
        pose[joint(5)].fill(0.0);
        assert!(to_smpl_axis_angle(&pose).is_none());
    }
}
