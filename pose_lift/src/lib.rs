//! SMPL regression for tpp: crop a detected person, run an HMR 2.0 / PyMAF-X style regressor,
//! and turn its rotations (matrices or axis-angle, SMPL or SMPL-X body) into the 135-float pose
//! frame of the shards: 6D rotations of the root and body joints 1–21, then translation.
//!
//! `pose_lift` does no file I/O and knows nothing of Parquet or captions. The rotation maths in
//! [`rotation`] is plain functions over arrays, shared by everything that reads poses.

mod crop;
mod lifter;
mod manifest;
pub mod rotation;
pub mod skeleton;

pub use crop::{CropBox, crop_box, warp_crop};
pub use lifter::{Error, Lifter, SmplParams};
pub use manifest::{
    BodyModel, LifterFormat, LifterInput, LifterManifest, LifterOutputs, RotationFormat,
};

/// Body joints kept in a pose frame (SMPL joints 1–21; SMPL's two hand joints are dropped).
pub const BODY_JOINTS: usize = 21;
/// Floats in one pose frame: 6D root + 21 × 6D body joints + 3 translation.
pub const POSE_DIM: usize = 6 * (1 + BODY_JOINTS) + 3;
