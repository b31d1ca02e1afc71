//! The manifest of a motion import (`tpp motion import --out`'s `manifest.json`), typed as the
//! build's manifest is: what wrote it, from which inputs and settings, what it counted, and
//! every file with its size and sha256. Read and written here only; the import fills it,
//! `report` and the trainers read it. Does no import and reads no shard.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{Error, FileInfo, ToolInfo, read_json, write_json};

/// `format_version` of the motion manifest.
pub const MOTION_MANIFEST_FORMAT_VERSION: u32 = 1;

/// `kind` of a motion import's manifest (a build's has none).
pub const MOTIONS_KIND: &str = "motions";

/// What an import counted (its `--json` summary holds the same).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MotionCounts {
    /// `index.csv` records.
    pub index_rows: u64,
    /// Records that gave at least one example (with its mirror).
    pub rows_imported: u64,
    /// Records that gave none (each in `rejected.parquet` with its reason).
    pub rows_rejected: u64,
    /// Examples written, mirrored ones and GTA-Human included.
    pub examples: u64,
    /// Of which mirrored.
    pub mirrored: u64,
    /// Of which from GTA-Human (no captions).
    pub unconditional: u64,
    /// Examples per split (`train`, `val`, `test`, `none`).
    pub by_split: BTreeMap<String, u64>,
    /// Frames in all examples.
    pub frames: u64,
    /// Hours of motion in all examples.
    pub hours: f64,
    /// Entries of `rejected.parquet` by reason (rows, examples and text lines).
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// GTA-Human files read.
    pub gta_files: u64,
}

/// The folders an import read, absolute, and the hash of the index it followed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionInputs {
    /// The AMASS root.
    pub amass: PathBuf,
    /// The HumanML3D folder.
    pub humanml3d: PathBuf,
    /// sha256 of its `index.csv`.
    pub index_sha256: String,
    /// The GTA-Human folder, when one was given.
    pub gta: Option<PathBuf>,
}

/// The settings an import ran with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionSettings {
    /// Frames per second of every example.
    pub fps: f64,
    /// How source frames were picked (words, for people).
    pub stride: String,
    /// Shortest example kept, frames.
    pub min_frames: usize,
    /// Longest example kept, frames.
    pub max_frames: usize,
    /// GTA-Human's source rate.
    pub gta_fps: f64,
    /// Examples per shard.
    pub shard_rows: usize,
    /// zstd level of the shards.
    pub zstd_level: i32,
}

/// How the import ran.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionRunStats {
    /// Wall time, seconds.
    pub elapsed_s: f64,
    /// Peak resident memory, MiB (Linux; 0 where unknown).
    pub peak_rss_mib: f64,
}

/// A motion import's `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionManifest {
    /// [`MOTION_MANIFEST_FORMAT_VERSION`].
    pub format_version: u32,
    /// Always [`MOTIONS_KIND`].
    pub kind: String,
    /// The tool.
    pub tool: ToolInfo,
    /// The body frame of the shards' poses (`pose::frame::Frame::name`).
    pub frame: String,
    /// [`crate::motion::MOTION_SCHEMA_VERSION`] of the shards.
    pub motion_schema_version: u32,
    /// What was read.
    pub inputs: MotionInputs,
    /// The settings.
    pub settings: MotionSettings,
    /// What was counted.
    pub counts: MotionCounts,
    /// The shards, in order, paths relative to the folder.
    pub shards: Vec<FileInfo>,
    /// `rejected.parquet`.
    pub rejected: FileInfo,
    /// How the import ran.
    pub run: MotionRunStats,
}

impl MotionManifest {
    /// The manifest's file in import folder `dir`.
    pub fn path_in(dir: &Path) -> PathBuf {
        dir.join("manifest.json")
    }

    /// The shard file name of the `n`-th shard, relative to the folder.
    pub fn shard_name(n: usize) -> String {
        format!("shards/motions-{n:05}.parquet")
    }

    /// Whether `rel` is a name an import gives its files (a shard or `rejected.parquet`): what
    /// a later import may replace, and nothing else (no `..`, no other folder).
    pub fn is_own_file(rel: &str) -> bool {
        if rel == "rejected.parquet" {
            return true;
        }
        rel.strip_prefix("shards/motions-")
            .and_then(|r| r.strip_suffix(".parquet"))
            .is_some_and(|n| n.len() >= 5 && n.bytes().all(|b| b.is_ascii_digit()))
    }

    /// Whether a manifest, as JSON, is a motion import's (its `kind`).
    fn is_motions(value: &serde_json::Value) -> bool {
        value.get("kind").and_then(|k| k.as_str()) == Some(MOTIONS_KIND)
    }

    /// Whether `dir` holds a motion import's manifest (readable JSON of that kind; its other
    /// fields are [`MotionManifest::read`]'s to check).
    pub(crate) fn is_in(dir: &Path) -> bool {
        read_json::<serde_json::Value>(&Self::path_in(dir), "manifest")
            .is_ok_and(|v| Self::is_motions(&v))
    }

    /// Reads `dir`'s manifest; an error when it is missing, unreadable, or not a motion
    /// import's (another kind, or a format this version does not know).
    pub fn read(dir: &Path) -> Result<Self, Error> {
        let m = Self::read_unlisted(dir)?;
        let listed = m.shards.iter().chain(std::iter::once(&m.rejected));
        crate::manifest::check_listed(
            dir,
            &Self::path_in(dir),
            listed.map(|f| f.path.as_str()),
            crate::manifest::Listed::Inside,
        )?;
        Ok(m)
    }

    /// [`MotionManifest::read`] without checking the files it lists: for an import reclaiming
    /// its own folder, which acts only on the names an import gives (`is_own_file`), whatever
    /// the manifest lists. Readers of the data use [`MotionManifest::read`].
    pub fn read_unlisted(dir: &Path) -> Result<Self, Error> {
        let path = Self::path_in(dir);
        let value: serde_json::Value = read_json(&path, "manifest")?;
        if !Self::is_motions(&value) {
            return Err(Error::Invalid {
                path,
                detail: "not a motion import's manifest (no \"kind\": \"motions\")".into(),
            });
        }
        let m: Self = serde_json::from_value(value).map_err(|source| Error::Json {
            op: crate::JsonOp::Parse,
            what: "motion manifest",
            path: path.clone(),
            source,
        })?;
        if m.format_version != MOTION_MANIFEST_FORMAT_VERSION {
            return Err(Error::Invalid {
                path,
                detail: format!(
                    "motion manifest format_version {} (this tpp reads {})",
                    m.format_version, MOTION_MANIFEST_FORMAT_VERSION
                ),
            });
        }
        Ok(m)
    }

    /// Writes the manifest into `dir` atomically. Keys are written sorted at every level, as
    /// every motion manifest since format 1 has been.
    pub fn write(&self, dir: &Path) -> Result<(), Error> {
        let path = Self::path_in(dir);
        let value = serde_json::to_value(self).map_err(|source| Error::Json {
            op: crate::JsonOp::Serialise,
            what: "motion manifest",
            path: path.clone(),
            source,
        })?;
        write_json(&path, &value, "manifest")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_names_an_import_gives_are_its_own() {
        for own in [
            "rejected.parquet",
            "shards/motions-00000.parquet",
            "shards/motions-123456.parquet",
        ] {
            assert!(MotionManifest::is_own_file(own), "{own}");
        }
        assert_eq!(
            MotionManifest::shard_name(7),
            "shards/motions-00007.parquet"
        );
        for other in [
            "shards/motions-/../../etc/passwd.parquet",
            "shards/motions-00000.parquet/../../x.parquet",
            "shards/motions-0001.parquet",
            "shards/motions-0000a.parquet",
            "/shards/motions-00000.parquet",
            "shards/poses-00000.parquet",
            "../rejected.parquet",
            "manifest.json",
            "",
        ] {
            assert!(!MotionManifest::is_own_file(other), "{other}");
        }
    }
}
