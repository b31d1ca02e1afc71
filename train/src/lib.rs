//! tpp's models, in burn: the stage-1 text-conditioned pose diffusion model and its training.
//!
//! The diffusion maths ([`diffusion`]: cosine schedule, v-prediction, learned-range variances,
//! the hybrid loss, classifier-free guidance, DDPM/DDIM steps), the pose U-Net ([`unet`]: 1×1
//! convolutions, timestep and pooled-text conditioning, cross-attention to text tokens), the
//! frozen text encoders ([`text`]), named parameter files and the EMA ([`params`]), the
//! training loop ([`trainer`], over [`data`] and [`run_files`]; data-parallel over MPI through
//! [`collective`] and `replicas`), validation on a held-out split ([`validation`]: per-bucket
//! losses and pose-space retrieval at every `eval_every` steps) and sampling ([`sampler`]).
//!
//! `train` reads only shards (through `dataset`), the text encoder's folder and its run folder;
//! it knows nothing of ONNX, images or pictures, and no library code names a backend: it comes
//! from the device it is given, so the same code runs on burn's CPU `flex` backend and on GPUs.

pub mod collective;
pub mod data;
pub mod diffusion;
pub mod error;
pub mod motion_sampler;
pub mod motion_trainer;
pub mod params;
mod replicas;
pub mod rng;
pub mod run_files;
pub mod sampler;
pub mod temporal;
pub mod text;
pub mod trainer;
pub mod unet;
mod validate_motion;
mod validate_pose;
pub mod validation;

pub use error::TrainError;
