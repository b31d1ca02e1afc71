//! The orchestration of tpp: the `tpp build` pipeline (read and check rows → decode → detect →
//! filter → lift → write shards), model loading from manifests, and the helpers the `tpp`
//! binary needs (finding ONNX Runtime, streaming the captions CSV, resolving image paths).
//!
//! This crate owns all file I/O of a build; the stages it calls (`detect`, `pose_lift`) are pure,
//! and `dataset` owns the on-disk format. It does not define the CLI: `main.rs` does.

pub mod build;
pub mod captions;
pub mod decode;
pub mod draw;
pub mod inspect;
pub mod merge;
pub mod models;
pub mod npz;
pub mod ortlib;
pub mod partition;
pub mod paths;
pub mod sample_cli;
pub mod state;
pub mod train_cli;

pub use build::{BuildConfig, Summary, run_build};

/// An error that is the user's to fix (bad arguments, inputs or manifests): exit code 1.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UserError(pub String);
