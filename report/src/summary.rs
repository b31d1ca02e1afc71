//! The summary of a shard, a build output or a merged dataset: rows, files, counts, score and
//! box distributions, per-joint rotation angles, and the models and settings that made it.

use std::collections::BTreeMap;
use std::path::Path;

use dataset::{Dataset, PoseRecord};

use crate::stats::Distributions;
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

/// The summary of a dataset.
pub fn summary(d: &Dataset) -> Result<serde_json::Value> {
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
    let schema: Vec<serde_json::Value> = dataset::shard_schema()
        .fields()
        .iter()
        .map(|f| serde_json::json!({"name": f.name(), "type": f.data_type().to_string()}))
        .collect();
    let (counts, models, config) = match d {
        Dataset::Shard(p) => {
            let meta = shard_metadata(p)?;
            let build: serde_json::Value = meta
                .get("tpp.build")
                .and_then(|s| serde_json::from_str(s).ok())
                .unwrap_or_default();
            (
                serde_json::Value::Null,
                build.clone(),
                build["settings"].clone(),
            )
        }
        Dataset::Build(_, m) => (
            serde_json::to_value(&m.counts).unwrap_or_default(),
            m.models.clone(),
            m.config.clone(),
        ),
        Dataset::Merged(_, m) => (
            serde_json::to_value(&m.counts).unwrap_or_default(),
            m.models.clone(),
            m.config.clone(),
        ),
        // Files from other tools: no manifest, provenance unknown.
        Dataset::Files(..) => (
            serde_json::Value::Null,
            serde_json::Value::Null,
            serde_json::Value::Null,
        ),
    };
    let acceptance = match (counts["accepted"].as_u64(), counts["rows_read"].as_u64()) {
        (Some(a), Some(n)) if n > 0 => serde_json::json!(a as f64 / n as f64),
        _ => serde_json::Value::Null,
    };
    let angles: BTreeMap<&str, serde_json::Value> = pose::skeleton::NAMES
        .iter()
        .zip(&dist.joint_angle)
        .map(|(n, h)| {
            let f = |v: Option<f64>| v.map(|v| v as f32);
            let max = if h.n > 0 { h.max } else { 0.0 };
            let mut v = serde_json::json!({"p50": f(h.quantile(0.5)), "p95": f(h.quantile(0.95)), "max": max as f32});
            dataset::tidy_floats(&mut v);
            (*n, v)
        })
        .collect();
    Ok(serde_json::json!({
        "kind": kind(d),
        "demo_models": d.demo_models(),
        "rows": rows,
        "shards": shards.len(),
        "bytes": bytes,
        "schema": schema,
        "counts": counts,
        "acceptance_rate": acceptance,
        "det_score": dist.det_score.stats(),
        "box_short_side": dist.box_short_side.stats(),
        "box_long_side": dist.box_long_side.stats(),
        "joint_angle_rad": angles,
        "models": models,
        "config": config,
    }))
}
