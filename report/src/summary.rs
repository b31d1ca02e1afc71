//! The summary of a shard, a build output or a merged dataset: rows, files, counts, score and
//! box distributions, per-joint rotation angles, and the models and settings that made it.

use std::collections::BTreeMap;
use std::path::Path;

use dataset::{Dataset, PoseRecord};

use serde::Serialize;

use crate::stats::{Distributions, Stats};
use crate::{Error, Result};

fn kind(d: &Dataset) -> &'static str {
    match d {
        Dataset::Shard(_) => "shard",
        Dataset::Build(..) => "build",
        Dataset::Merged(..) => "merged",
        Dataset::Files(..) => "files",
    }
}

/// Opens a dataset path, as a user error when it is not one.
pub fn open(path: &Path) -> Result<Dataset> {
    dataset::resolve(path).map_err(|e| Error::User(dataset::error_chain(&e)))
}

/// Reads one shard, naming it on failure.
pub(crate) fn read(path: &Path) -> Result<Vec<PoseRecord>> {
    dataset::read_shard(path).map_err(|e| Error::User(dataset::error_chain(&e)))
}

/// A shard's key-value metadata (without Arrow's own schema entry).
pub(crate) fn shard_metadata(path: &Path) -> Result<BTreeMap<String, String>> {
    dataset::guarded(path, || metadata_of(path))
}

fn metadata_of(path: &Path) -> Result<BTreeMap<String, String>> {
    let f = std::fs::File::open(path).map_err(|source| dataset::Error::Io {
        op: "open",
        path: path.to_path_buf(),
        source,
    })?;
    let b =
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| {
            Error::User(format!(
                "{}: not a readable Parquet file ({e})",
                path.display()
            ))
        })?;
    Ok(b.metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|kv| {
            kv.iter()
                .filter(|k| k.key != "ARROW:schema")
                .map(|k| (k.key.clone(), k.value.clone().unwrap_or_default()))
                .collect()
        })
        .unwrap_or_default())
}

/// The summary of a dataset: what `tpp inspect` prints (as text, or as JSON with `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// `shard`, `build`, `merged` or `files`.
    pub kind: &'static str,
    /// Whether the synthetic demo models made it.
    pub demo_models: bool,
    /// Rows in the shards.
    pub rows: u64,
    /// Shard files.
    pub shards: usize,
    /// Bytes of the shards.
    pub bytes: u64,
    /// The shard schema's columns.
    pub schema: Vec<Column>,
    /// The manifest's counts (`null` without a manifest).
    pub counts: Option<dataset::Counts>,
    /// accepted / rows read, when rows were read.
    pub acceptance_rate: Option<f64>,
    /// Person scores.
    pub det_score: Stats,
    /// Shorter side of the person box, pixels.
    pub box_short_side: Stats,
    /// Longer side of the person box, pixels.
    pub box_long_side: Stats,
    /// Each joint's local rotation angle (radians), by joint name.
    pub joint_angle_rad: BTreeMap<&'static str, JointAngle>,
    /// The models that made the data, as the manifest (or the shard's metadata) records them.
    pub models: serde_json::Value,
    /// The build's settings, as recorded.
    pub config: serde_json::Value,
}

/// One column of the shard schema.
#[derive(Debug, Clone, Serialize)]
pub struct Column {
    /// Its name.
    pub name: String,
    /// Its Arrow type.
    #[serde(rename = "type")]
    pub data_type: String,
}

/// A joint's rotation angles (radians; bin resolution).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct JointAngle {
    /// Median, when any row was read.
    pub p50: Option<f32>,
    /// 95th percentile, when any row was read.
    pub p95: Option<f32>,
    /// Largest (0 when no row was read).
    pub max: f32,
}

/// The summary of a dataset.
pub fn summary(d: &Dataset) -> Result<Summary> {
    let mut dist = Distributions::default();
    let mut rows = 0u64;
    let mut bytes = 0u64;
    let shards = d.shards();
    for (p, _) in &shards {
        bytes += std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
        for r in read(p)? {
            rows += 1;
            dist.add(&r);
        }
    }
    let (counts, models, config) = match d {
        Dataset::Shard(p) => {
            let meta = shard_metadata(p)?;
            let build: serde_json::Value = meta
                .get("tpp.build")
                .and_then(|s| serde_json::from_str(s).ok())
                .unwrap_or_default();
            let settings = build["settings"].clone();
            (None, build, settings)
        }
        Dataset::Build(_, m) => (Some(m.counts.clone()), m.models.clone(), m.config.clone()),
        Dataset::Merged(_, m) => (Some(m.counts.clone()), m.models.clone(), m.config.clone()),
        // Files from other tools: no manifest, provenance unknown.
        Dataset::Files(..) => (None, serde_json::Value::Null, serde_json::Value::Null),
    };
    let acceptance_rate = counts
        .as_ref()
        .filter(|c| c.rows_read > 0)
        .map(|c| c.accepted as f64 / c.rows_read as f64);
    let joint_angle_rad = pose::skeleton::NAMES
        .iter()
        .zip(&dist.joint_angle)
        .map(|(n, h)| {
            let q = |p: f64| h.quantile(p).map(|v| v as f32);
            let max = if h.n > 0 { h.max as f32 } else { 0.0 };
            (
                *n,
                JointAngle {
                    p50: q(0.5),
                    p95: q(0.95),
                    max,
                },
            )
        })
        .collect();
    Ok(Summary {
        kind: kind(d),
        demo_models: d.demo_models(),
        rows,
        shards: shards.len(),
        bytes,
        schema: dataset::shard_schema()
            .fields()
            .iter()
            .map(|f| Column {
                name: f.name().clone(),
                data_type: f.data_type().to_string(),
            })
            .collect(),
        counts,
        acceptance_rate,
        det_score: dist.det_score.summary(),
        box_short_side: dist.box_short_side.summary(),
        box_long_side: dist.box_long_side.summary(),
        joint_angle_rad,
        models,
        config,
    })
}
