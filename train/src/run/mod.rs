//! The run machinery both stages share: settings ([`config`]), the loop, its update, metrics
//! and checkpoints (`driver`), the run folder's files ([`files`]), a step cut across the CPU's
//! threads (`split`) and data-parallel replicas (`replicas`). Depends on no stage: [`crate::pose`] and [`crate::motion`] bring their model,
//! batch and step to it.

pub mod config;
pub(crate) mod driver;
pub mod files;
pub(crate) mod replicas;
pub(crate) mod split;

pub use config::{EmaSchedule, TrainConfig};
pub use driver::{Job, StepLog, TrainSummary};
