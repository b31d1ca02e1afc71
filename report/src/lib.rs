//! Inspection of tpp data, for people who must trust it before they train on it: the typed
//! summary ([`summary`]), `--verify` ([`verify`]), row selection ([`rows`]), the streaming
//! statistics behind them ([`stats`]), and every picture tpp draws ([`draw`]: a rendered sample,
//! histograms, sample sheets, loss curves, motion filmstrips), and the same for motion data
//! ([`motions`]).
//!
//! `report` reads shards and manifests through `dataset` and never modifies them; it decodes no
//! images (the caller hands it decoded pixels) and writes no files (pictures come back as images
//! or PNG bytes). It knows nothing of ONNX, training or the command line.

pub mod draw;
pub mod motions;
pub mod rows;
pub mod stats;
pub mod summary;
pub mod verify;

pub use rows::{for_each_row, images_dir, row_json, select};
pub use stats::{Distributions, Histogram, Stats};
pub use summary::{Column, JointAngle, Summary, open, summary};
pub use verify::{Problem, ROTATION_TOLERANCE, verify};

/// Errors of inspection.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A problem for the user to fix (not a dataset, no such key, no images folder).
    #[error("{0}")]
    User(String),
    /// Reading a shard or manifest failed.
    #[error(transparent)]
    Dataset(#[from] dataset::Error),
    /// Drawing or encoding a picture failed.
    #[error("failed to draw {what}")]
    Draw {
        /// The picture.
        what: &'static str,
        /// OpenCV's error.
        #[source]
        source: opencv::Error,
    },
}

impl Error {
    /// Whether the user can fix it (exit code 1) rather than a failure while running (2).
    pub fn is_user(&self) -> bool {
        match self {
            Error::User(_) => true,
            Error::Dataset(e) => e.is_bad_input(),
            Error::Draw { .. } => false,
        }
    }
}

/// Results of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
