//! Stage 2: the motion U-Net (the stage-1 network on every frame plus temporal convolutions
//! and attention, [`model`]), its fine-tuning on motion shards ([`trainer`]), validation on
//! held-out clips (`validate`) and sampling ([`sampler`]).

pub mod model;
pub mod sampler;
pub mod trainer;
pub(crate) mod validate;

pub use model::{MotionUNet, MotionUNetConfig};
pub use sampler::MotionRun;
pub use trainer::{MotionData, MotionTrainConfig, train_motion};
