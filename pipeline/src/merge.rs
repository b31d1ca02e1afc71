//! `tpp merge`: checks that the parts of a partitioned build are all there, finished and intact,
//! and writes one `dataset.json` that lists every shard. Shards are referenced (or moved with
//! `--move`), never re-encoded.

use std::collections::HashMap;
use std::path::{Component, Path, PathBuf};

use anyhow::{Context, Result};
use arrow::array::AsArray;
use dataset::{BuildManifest, Counts, DatasetManifest, FileInfo, PartEntry, PoseRecord, ToolInfo};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::UserError;

/// What `tpp merge` did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MergeSummary {
    /// The dataset folder.
    pub out: PathBuf,
    /// Parts merged.
    pub parts: u32,
    /// Shards listed.
    pub shards: usize,
    /// Accepted rows in all.
    pub accepted: u64,
    /// Rejected rows in all.
    pub rejected: u64,
    /// Whether shards were moved into the dataset folder.
    pub moved: bool,
}

/// `to` relative to `from` (both absolute, canonical).
fn relative(from: &Path, to: &Path) -> PathBuf {
    let f: Vec<Component> = from.components().collect();
    let t: Vec<Component> = to.components().collect();
    let common = f.iter().zip(&t).take_while(|(a, b)| a == b).count();
    let mut out = PathBuf::new();
    for _ in common..f.len() {
        out.push("..");
    }
    for c in &t[common..] {
        out.push(c.as_os_str());
    }
    out
}

/// Checks a file against its manifest entry, as the user's problem when it differs.
fn check_file(path: &Path, info: &FileInfo) -> Result<()> {
    dataset::check_file(path, info).map_err(|e| UserError(e.to_string()).into())
}

/// Rows of a Parquet file from its footer.
fn parquet_rows(path: &Path) -> Result<u64> {
    let f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f)
        .with_context(|| format!("reading the footer of {}", path.display()))?;
    Ok(b.metadata().file_metadata().num_rows() as u64)
}

/// Streams the `key` column of a shard.
fn keys(path: &Path, mut each: impl FnMut(&str) -> Result<()>) -> Result<()> {
    let f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f)
        .with_context(|| format!("reading {}", path.display()))?;
    let mask = ProjectionMask::roots(b.parquet_schema(), [0]);
    for batch in b.with_projection(mask).build()? {
        let batch = batch.with_context(|| format!("reading keys of {}", path.display()))?;
        for k in batch.column(0).as_string::<i32>().iter().flatten() {
            each(k)?;
        }
    }
    Ok(())
}

fn without_part(fp: &serde_json::Value) -> serde_json::Value {
    let mut v = fp.clone();
    if let Some(o) = v.as_object_mut() {
        o.remove("part");
    }
    v
}

/// Merges finished parts into a dataset at `out`.
pub fn run_merge(inputs: &[PathBuf], out: &Path, move_files: bool) -> Result<MergeSummary> {
    if inputs.is_empty() {
        return Err(UserError("tpp merge needs the parts' output folders".into()).into());
    }
    let mut parts: Vec<(PathBuf, BuildManifest)> = Vec::new();
    for p in inputs {
        if !p.join("manifest.json").is_file() {
            let hint = if p.join(".tpp/state.json").exists() {
                " (it has a checkpoint: run its tpp build again to finish it)"
            } else {
                ""
            };
            return Err(UserError(format!(
                "{}: not a finished build, no manifest.json{hint}",
                p.display()
            ))
            .into());
        }
        let m =
            dataset::read_manifest(p).map_err(|e| UserError(format!("{}: {e}", p.display())))?;
        let dir = p
            .canonicalize()
            .with_context(|| format!("resolving {}", p.display()))?;
        parts.push((dir, m));
    }
    let count = parts[0].1.part.count;
    let common = without_part(&parts[0].1.fingerprint);
    let mut by_index: HashMap<u32, &Path> = HashMap::new();
    for (dir, m) in &parts {
        if m.part.count != count {
            return Err(UserError(format!(
                "{} is part {} but {} is of {count} parts",
                dir.display(),
                m.part,
                parts[0].0.display()
            ))
            .into());
        }
        if let Some(prev) = by_index.insert(m.part.index, dir) {
            return Err(UserError(format!(
                "part {} given twice: {} and {}",
                m.part,
                prev.display(),
                dir.display()
            ))
            .into());
        }
        let diffs = crate::state::diff(&common, &without_part(&m.fingerprint));
        if !diffs.is_empty() {
            return Err(UserError(format!(
                "{} was built from other inputs, models or settings than {}:\n  {}",
                dir.display(),
                parts[0].0.display(),
                diffs.join("\n  ")
            ))
            .into());
        }
    }
    let missing: Vec<String> = (0..count)
        .filter(|i| !by_index.contains_key(i))
        .map(|i| format!("part {i}/{count} is missing"))
        .collect();
    if !missing.is_empty() {
        return Err(UserError(missing.join("; ")).into());
    }
    parts.sort_by_key(|(_, m)| m.part.index);

    // Integrity: every file as its manifest says, counts that add up, keys unique across parts.
    let mut seen: HashMap<u128, PathBuf> = HashMap::new();
    for (dir, m) in &parts {
        let mut rows = 0;
        for s in &m.shards {
            let path = dir.join(&s.path);
            check_file(&path, s)?;
            let n = parquet_rows(&path)?;
            if n != s.rows {
                return Err(UserError(format!(
                    "{}: {n} rows, its manifest says {}",
                    path.display(),
                    s.rows
                ))
                .into());
            }
            rows += n;
            keys(&path, |k| {
                if let Some(prev) = seen.insert(dataset::key_hash(k), path.clone()) {
                    return Err(UserError(format!(
                        "key `{k}` appears in {} and in {}",
                        prev.display(),
                        path.display()
                    ))
                    .into());
                }
                Ok(())
            })?;
        }
        if rows != m.counts.accepted {
            return Err(UserError(format!(
                "{}: its shards hold {rows} rows, its counts say {} accepted",
                dir.display(),
                m.counts.accepted
            ))
            .into());
        }
        check_file(&dir.join(&m.rejected.path), &m.rejected)?;
    }

    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let out_abs = out
        .canonicalize()
        .with_context(|| format!("resolving {}", out.display()))?;
    let mut shards = Vec::new();
    let mut rejected = Vec::new();
    let mut entries = Vec::new();
    let mut counts = Counts::default();
    for (dir, m) in &parts {
        let place = |info: &FileInfo, moved_name: String| -> Result<FileInfo> {
            let src = dir.join(&info.path);
            let rel = if move_files {
                let dst = out_abs.join(&moved_name);
                if let Some(parent) = dst.parent() {
                    std::fs::create_dir_all(parent)
                        .with_context(|| format!("creating {}", parent.display()))?;
                }
                std::fs::rename(&src, &dst)
                    .with_context(|| format!("moving {} to {}", src.display(), dst.display()))?;
                PathBuf::from(moved_name)
            } else {
                relative(&out_abs, &src)
            };
            Ok(FileInfo {
                path: rel.to_string_lossy().into_owned(),
                ..info.clone()
            })
        };
        let tag = format!("part-{:05}", m.part.index);
        for s in &m.shards {
            let file = Path::new(&s.path)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let name = format!("shards/{tag}-{file}");
            shards.push(place(s, name)?);
        }
        rejected.push(place(&m.rejected, format!("rejected/{tag}.parquet"))?);
        entries.push(PartEntry {
            part: m.part,
            path: relative(&out_abs, dir).to_string_lossy().into_owned(),
            counts: m.counts.clone(),
        });
        counts.rows_read += m.counts.rows_read;
        counts.accepted += m.counts.accepted;
        counts.rejected += m.counts.rejected;
        for (k, v) in &m.counts.rejected_by_reason {
            *counts.rejected_by_reason.entry(k.clone()).or_default() += v;
        }
    }
    let first = &parts[0].1;
    let manifest = DatasetManifest {
        format_version: dataset::DATASET_FORMAT_VERSION,
        schema_version: dataset::SCHEMA_VERSION,
        tool: ToolInfo {
            name: "tpp".into(),
            version: env!("CARGO_PKG_VERSION").into(),
        },
        fingerprint: common,
        models: first.models.clone(),
        config: first.config.clone(),
        parts: entries,
        counts: counts.clone(),
        shards: shards.clone(),
        rejected,
    };
    dataset::write_dataset_manifest(out, &manifest)?;
    Ok(MergeSummary {
        out: out.to_path_buf(),
        parts: count,
        shards: shards.len(),
        accepted: counts.accepted,
        rejected: counts.rejected,
        moved: move_files,
    })
}

/// Every row of a dataset path (shard, build folder or merged dataset), in shard order.
pub fn read_dataset_shards(path: &Path) -> Result<Vec<PoseRecord>> {
    let d = dataset::resolve(path)?;
    let mut out = Vec::new();
    for (p, _) in d.shards() {
        out.extend(dataset::read_shard(&p)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_between_folders() {
        assert_eq!(
            relative(
                Path::new("/a/b/merged"),
                Path::new("/a/b/part-0/shards/s.parquet")
            ),
            PathBuf::from("../part-0/shards/s.parquet")
        );
        assert_eq!(
            relative(Path::new("/a"), Path::new("/a/x")),
            PathBuf::from("x")
        );
        assert_eq!(
            relative(Path::new("/a/b/c"), Path::new("/d")),
            PathBuf::from("../../../d")
        );
    }
}
