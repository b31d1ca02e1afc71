//! tpp's models, in burn: the stage-1 text-conditioned pose diffusion model, the stage-2
//! motion model built on it, their training, validation and sampling.
//!
//! One module per stage ([`pose`], [`motion`]: model, trainer, validation, sampler) on the
//! run machinery both share ([`run`]: settings, the loop, its update, metrics, checkpoints,
//! the run folder's files, data-parallel replicas), which knows no model. Beside them, what
//! both use: the diffusion maths ([`diffusion`]: cosine schedule, v-prediction, learned-range
//! variances, the hybrid loss, classifier-free guidance, DDPM/DDIM steps), the frozen text
//! encoders ([`text`]), named parameter files and the EMA ([`params`]), the data streams
//! ([`data`]), the held-out split and its metrics ([`validation`]), the denoising loop
//! ([`sampling`]) and MPI ([`collective`]).
//!
//! `train` reads only shards (through `dataset`), the text encoder's folder and its run folder;
//! it knows nothing of ONNX, images or pictures, and no library code names a backend: it comes
//! from the device it is given, so the same code runs on burn's CPU `flex` backend and on GPUs.

pub mod collective;
pub mod data;
pub mod diffusion;
pub mod error;
pub mod motion;
pub mod params;
pub mod pose;
pub mod rng;
pub mod run;
pub mod sampling;
pub mod text;
pub mod validation;

pub use error::{OptimizerOp, TrainError};
