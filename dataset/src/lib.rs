//! The on-disk formats of tpp: the Parquet shard schema, a shard writer that never leaves a
//! half-written file under a final name, the rejected-rows file, the build and dataset
//! manifests, readers, atomic JSON files, and `.npy`/`.npz` writing ([`npz`]).
//!
//! `dataset` knows nothing of ONNX, images or models: it stores plain records and whatever JSON
//! the caller hands it as provenance.

mod dataset_manifest;
mod manifest;
pub mod motion;
mod motion_manifest;
pub mod npz;
pub mod own;
pub mod paths;
mod reader;
pub mod rng;
mod schema;
mod writer;

pub use dataset_manifest::{
    DATASET_FORMAT_VERSION, Dataset, DatasetManifest, PartEntry, is_pattern, read_dataset_manifest,
    resolve, write_dataset_manifest,
};
pub use manifest::{
    BuildManifest, Counts, FileInfo, MANIFEST_FORMAT_VERSION, MAX_JSON_BYTES, Part, ToolInfo,
    json_value, key_hash, part_of, read_json, read_manifest, read_own, read_own_json, read_regular,
    tidy_floats, write_json, write_manifest,
};
pub use motion_manifest::{
    MOTION_MANIFEST_FORMAT_VERSION, MOTIONS_KIND, MotionCounts, MotionInputs, MotionManifest,
    MotionRunStats, MotionSettings,
};
pub use reader::{
    FRAME_KEY, MAX_CAPTION_BYTES, MAX_ROW_GROUP_BYTES, RowProblem, guarded, read_rejected,
    read_shard, read_shard_rows, shard_frame,
};
pub use schema::{
    POSE_DIM, PoseRecord, Reason, RejectRecord, SCHEMA_VERSION, rejected_schema, schema_doc,
    shard_schema,
};
pub use writer::{
    RejectWriter, ShardConfig, ShardWriter, check_file, create_temporary, encode_shard, folder_of,
    hash_file, hex, not_a_folder, number, peak_rss_mib, sha256_hex, write_atomically,
};

use std::path::PathBuf;

/// A xorshift64 generator from `state` (non-zero): the fuzz tests' fixed, dependency-free
/// stream of mutations.
#[cfg(test)]
pub(crate) fn xorshift(mut state: u64) -> impl FnMut() -> u64 {
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    }
}

impl Error {
    /// Whether the error is in a file the user gave (a schema, a manifest or a JSON file that is
    /// not what tpp writes, or a file to read that does not exist), as opposed to a failure
    /// while reading or writing (a full disk, a permission, a device error).
    pub fn is_bad_input(&self) -> bool {
        match self {
            Error::Invalid { .. }
            | Error::Busy { .. }
            | Error::Json {
                op: JsonOp::Parse, ..
            } => true,
            Error::Io {
                op: "read", source, ..
            } => source.kind() == std::io::ErrorKind::NotFound,
            _ => false,
        }
    }
}

/// An error and its causes on one line, `a: b: c` (for messages that must fit one line, such
/// as a rejected row's detail or a `--verify` problem).
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        s.push_str(": ");
        s.push_str(&c.to_string());
        src = c.source();
    }
    s
}

/// What was being done to a JSON file when it failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JsonOp {
    /// Reading it into a typed value: the file is not what tpp writes (the user's to fix).
    Parse,
    /// Writing a value out (a bug or a value JSON cannot hold).
    Serialise,
}

impl std::fmt::Display for JsonOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            JsonOp::Parse => "parse",
            JsonOp::Serialise => "serialise",
        })
    }
}

/// Errors of this crate; each names the operation and the file.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file-system operation failed.
    #[error("failed to {op} {path}")]
    Io {
        /// What was being done ("create", "rename", ...).
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Parquet encoding or decoding failed.
    #[error("failed to {op} Parquet file {path}")]
    Parquet {
        /// What was being done.
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The Parquet error.
        #[source]
        source: parquet::errors::ParquetError,
    },
    /// Building Arrow arrays failed.
    #[error("failed to build Arrow columns for {path}")]
    Arrow {
        /// The file.
        path: PathBuf,
        /// The Arrow error.
        #[source]
        source: arrow::error::ArrowError,
    },
    /// The file's schema or contents are not what tpp writes.
    #[error("{path}: {detail}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the column or row.
        detail: String,
    },
    /// A JSON file (manifest, checkpoint, run file) could not be (de)serialised.
    #[error("failed to {op} {what} {path}")]
    Json {
        /// Parsing or serialising.
        op: JsonOp,
        /// What the file is ("manifest", "checkpoint", "run file").
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// The JSON error.
        #[source]
        source: serde_json::Error,
    },
    /// Another process holds the output folder's lock.
    #[error(
        "another {who} is writing to {folder} (it holds {lock}); wait for it to finish or stop it"
    )]
    Busy {
        /// The command that takes the lock ("tpp train").
        who: &'static str,
        /// The output folder.
        folder: PathBuf,
        /// The lock file.
        lock: PathBuf,
    },
}
