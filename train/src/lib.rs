//! Stage 1 of tpp's models: a text-conditioned pose diffusion model, in burn.
//!
//! So far this crate holds the diffusion maths ([`diffusion`]: cosine schedule, v-prediction,
//! learned-range variances, the hybrid loss, classifier-free guidance) and the pose U-Net
//! ([`unet`]: 1×1 convolutions, timestep and pooled-text conditioning, cross-attention to text
//! tokens). It reads no files and knows nothing of ONNX or images; the backend comes from the
//! device, so the same code runs on burn's CPU `flex` backend and on GPU backends.

pub mod diffusion;
pub mod params;
pub mod sampler;
pub mod text;
pub mod trainer;
pub mod unet;

/// Floats in one pose frame (the shard's `pose` column).
pub const POSE_DIM: usize = 135;
