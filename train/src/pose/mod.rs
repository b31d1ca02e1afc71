//! Stage 1: the text-conditioned pose U-Net ([`model`]), its training on pose shards
//! ([`trainer`]), validation on the held-out rows (`validate`) and sampling ([`sampler`]).

pub mod model;
pub mod sampler;
pub mod trainer;
pub(crate) mod validate;

pub use model::{PoseUNet, PoseUNetConfig};
pub use sampler::Run;
pub use trainer::train;
