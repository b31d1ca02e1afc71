//! The curation library of tpp: `build` (captions CSV + images folder → read and check rows →
//! decode → detect → filter → lift → Parquet shards, resumable and partitionable) and `merge`
//! (the parts of a partitioned build → one dataset), with what they need: streaming the CSV,
//! resolving image paths, decoding with limits, loading models from manifests, finding ONNX
//! Runtime, the checkpoint, fingerprint and lock.
//!
//! This crate owns all file I/O of a build; the stages it calls (`detect`, `pose_lift`) are pure,
//! and `dataset` owns the on-disk format. It has no command line, draws no progress bar (it
//! reports progress through a callback) and knows nothing of training: `cli` does those.

pub mod build;
pub mod captions;
pub mod decode;
pub mod jpeg;
pub mod merge;
pub mod models;
pub mod ortlib;
pub mod partition;
pub mod scale;
pub mod state;

use std::path::{Path, PathBuf};

pub use build::{BuildConfig, Progress, Summary, run_build};

/// Errors of a build or a merge. [`Error::is_user`] tells the user's problems (exit code 1 in
/// the CLI) from failures while running (exit code 2).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A problem for the user to fix: arguments, inputs, manifests, an output made with other
    /// settings, a held lock, a missing or damaged part. The message says what and where.
    #[error("{0}")]
    User(String),
    /// A file-system operation failed while running.
    #[error("failed to {op} {path}")]
    Io {
        /// What was being done ("read", "create", "rename", ...).
        op: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Reading the captions CSV failed (an I/O error, not a malformed record).
    #[error("failed to read the captions file {path} at record {record}")]
    Captions {
        /// The captions file.
        path: PathBuf,
        /// The record being read.
        record: u64,
        /// The CSV reader's error.
        #[source]
        source: csv::Error,
    },
    /// Reading or writing the on-disk format failed.
    #[error(transparent)]
    Dataset(#[from] dataset::Error),
    /// The detector failed while running.
    #[error("the detector failed")]
    Detect(#[source] detect::Error),
    /// The lifter failed while running.
    #[error("the lifter failed")]
    Lift(#[source] pose_lift::Error),
    /// Something that should not happen did (a thread panicked, a broken invariant).
    #[error("internal error: {0}")]
    Internal(String),
}

impl Error {
    /// Whether the user can fix it (exit code 1) rather than a failure while running (2).
    pub fn is_user(&self) -> bool {
        match self {
            Error::User(_) => true,
            Error::Dataset(e) => e.is_bad_input(),
            _ => false,
        }
    }

    /// A closure for `map_err` that wraps an OS error with the operation and the path.
    pub fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Error + 'a {
        move |source| Error::Io {
            op,
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Results of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

pub use dataset::error_chain;
