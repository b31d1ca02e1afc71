//! `manifest.json`: what a build produced, from what, with which settings. Written last, through
//! a temporary name: its presence marks the output complete.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::Error;
use crate::writer::write_atomically;

/// Version of the manifest layout.
pub const MANIFEST_FORMAT_VERSION: u32 = 1;

/// A file the build wrote.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileInfo {
    /// Path relative to the output folder.
    pub path: String,
    /// Rows in the file.
    pub rows: u64,
    /// Size in bytes.
    pub bytes: u64,
    /// sha256 of the bytes, lower-case hex.
    pub sha256: String,
}

/// Row counts of a build.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// CSV records read (the header not counted).
    pub rows_read: u64,
    /// Rows that became samples.
    pub accepted: u64,
    /// Rows that did not.
    pub rejected: u64,
    /// Rejected rows by reason code.
    pub rejected_by_reason: BTreeMap<String, u64>,
}

/// The tool that wrote the output.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ToolInfo {
    /// Always "tpp".
    pub name: String,
    /// The crate version.
    pub version: String,
}

/// The whole manifest. `models`, `config` and `inputs` are opaque JSON to this crate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BuildManifest {
    /// [`MANIFEST_FORMAT_VERSION`].
    pub format_version: u32,
    /// Shard schema version.
    pub schema_version: u32,
    /// The tool.
    pub tool: ToolInfo,
    /// Where the rows came from.
    pub inputs: serde_json::Value,
    /// The models (paths, hashes, manifests).
    pub models: serde_json::Value,
    /// Every setting that shapes the output (thresholds, sizes).
    pub config: serde_json::Value,
    /// Row counts.
    pub counts: Counts,
    /// The shards, in row order.
    pub shards: Vec<FileInfo>,
    /// The rejected-rows file.
    pub rejected: FileInfo,
    /// Facts of this run only (start, end, host, threads, throughput): never inside the shards.
    pub run: serde_json::Value,
}

/// Writes `manifest.json` into `out` atomically.
pub fn write_manifest(out: &Path, m: &BuildManifest) -> Result<(), Error> {
    let path = out.join("manifest.json");
    let mut text = serde_json::to_vec_pretty(m).map_err(|source| Error::Json {
        path: path.clone(),
        source,
    })?;
    text.push(b'\n');
    write_atomically(&path, &text)
}

/// Reads `manifest.json` from `out`.
pub fn read_manifest(out: &Path) -> Result<BuildManifest, Error> {
    let path = out.join("manifest.json");
    let text = std::fs::read(&path).map_err(|source| Error::Io {
        op: "read",
        path: path.clone(),
        source,
    })?;
    serde_json::from_slice(&text).map_err(|source| Error::Json { path, source })
}
