//! The run machinery both stages share: settings ([`config`]), the loop, its update, metrics
//! and checkpoints (`driver`), the run folder's files ([`files`]) and data-parallel replicas
//! (`replicas`). Depends on no stage: [`crate::pose`] and [`crate::motion`] bring their model,
//! batch and step to it.

pub mod config;
pub(crate) mod driver;
pub mod files;
pub(crate) mod replicas;

pub use config::{EmaSchedule, TrainConfig};
pub use driver::{Job, StepLog, TrainSummary};
