//! Stage 2: the motion U-Net (the stage-1 network on every frame plus temporal convolutions
//! and attention, [`model`]), the motion shards as training reads them ([`data`]), its fine-tuning ([`trainer`]), validation on
//! held-out clips (`validate`) and sampling ([`sampler`]).

pub mod data;
pub mod model;
pub mod sampler;
pub mod trainer;
pub(crate) mod validate;

pub use data::{GroundTranslation, MotionData};
pub use model::{MotionUNet, MotionUNetConfig};
pub use sampler::MotionRun;
pub use trainer::{MotionTrainConfig, recorded_config, train_motion};
