//! Errors of training and sampling, and which of them are the user's to fix.

use std::path::{Path, PathBuf};

/// Errors of training; each names what it was doing and the file.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The dataset has no shards or a shard is unreadable or of another schema.
    #[error("dataset {path}: {detail}")]
    Data {
        /// The dataset or shard.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// The settings do not fit together or with the data.
    #[error("invalid training config: {0}")]
    Config(String),
    /// The processes of a data-parallel run do not fit together (launcher, build, settings).
    #[error("data-parallel run: {0}")]
    Parallel(String),
    /// A sampling setting is out of range.
    #[error("invalid sampling setting: {0}")]
    Sampling(String),
    /// The tensor backend failed (not the user's input).
    #[error("the tensor backend failed to {0}")]
    Backend(String),
    /// The text encoder failed.
    #[error(transparent)]
    Text(#[from] crate::text::TextError),
    /// A parameter file failed.
    #[error(transparent)]
    Params(#[from] crate::params::ParamsError),
    /// A JSON file of the run (or a checkpoint) could not be read, parsed or written.
    #[error(transparent)]
    RunFile(#[from] dataset::Error),
    /// The optimiser's state could not be saved or loaded.
    #[error("failed to {op} the optimiser state {path}: {detail}")]
    Optimizer {
        /// Saving or loading.
        op: OptimizerOp,
        /// The file.
        path: PathBuf,
        /// burn's error, as text (its record error is not `std::error::Error`).
        detail: String,
    },
    /// A metrics or skipped-rows line could not be serialised.
    #[error("failed to serialise a line of {path}")]
    Serialize {
        /// The file.
        path: PathBuf,
        /// The JSON error.
        #[source]
        source: serde_json::Error,
    },
    /// A run file could not be read or written.
    #[error("failed to {op} {path}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

pub(crate) fn io<'a>(
    op: &'static str,
    path: &'a Path,
) -> impl FnOnce(std::io::Error) -> TrainError + 'a {
    move |source| TrainError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

impl TrainError {
    /// [`TrainError::Config`] with `detail`.
    pub fn config(detail: impl Into<String>) -> Self {
        TrainError::Config(detail.into())
    }

    /// Whether the user can fix it (a dataset, config, text encoder or run folder that is not
    /// what it should be) rather than a failure while running (a full disk, a backend error).
    pub fn is_user(&self) -> bool {
        match self {
            TrainError::Data { .. }
            | TrainError::Config(_)
            | TrainError::Parallel(_)
            | TrainError::Sampling(_) => true,
            TrainError::Backend(_) => false,
            TrainError::Text(e) => e.is_user(),
            TrainError::Params(e) => e.is_user(),
            TrainError::RunFile(e) => e.is_bad_input(),
            TrainError::Optimizer { op, .. } => *op == OptimizerOp::Load,
            TrainError::Serialize { .. } | TrainError::Io { .. } => false,
        }
    }
}

/// What was being done to the optimiser's state when it failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OptimizerOp {
    /// Loading a checkpoint's state: a damaged file is the user's to fix.
    Load,
    /// Saving it.
    Save,
}

impl std::fmt::Display for OptimizerOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            OptimizerOp::Load => "load",
            OptimizerOp::Save => "save",
        })
    }
}
