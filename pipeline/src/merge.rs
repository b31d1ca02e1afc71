//! `merge`: checks that the parts of a partitioned build are all there, finished and intact,
//! and writes one `dataset.json` that lists every shard. Shards are referenced (or moved with
//! `--move`), never re-encoded.
//!
//! [`run_merge`] reads as its seams: check the parts → check their integrity → place the files
//! → write `dataset.json`. With `--move`, the whole plan (every move and the dataset manifest)
//! is written to a journal in the dataset folder before the first file moves; a merge killed at
//! any point is finished by running it again (the journal, not the half-moved parts, says what
//! to do), and `dataset.json` is written only after the last move. Files move by rename, or by
//! copy, fsync and delete across filesystems. Nothing in the dataset folder is overwritten.

use std::collections::HashMap;
use std::path::{Component, Path, PathBuf};

use arrow::array::AsArray;
use dataset::{BuildManifest, Counts, DatasetManifest, FileInfo, PartEntry, PoseRecord, ToolInfo};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};

use crate::build::Fingerprint;
use crate::{Error, Result};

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
    dataset::check_file(path, info).map_err(|e| Error::User(crate::error_chain(&e)))
}

fn parquet_error<'a>(
    op: &'static str,
    path: &'a Path,
) -> impl FnOnce(parquet::errors::ParquetError) -> Error + 'a {
    move |source| {
        Error::Dataset(dataset::Error::Parquet {
            op,
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Rows of a Parquet file from its footer.
fn parquet_rows(path: &Path) -> Result<u64> {
    dataset::guarded(path, || {
        let f = std::fs::File::open(path).map_err(Error::io("open", path))?;
        let b = ParquetRecordBatchReaderBuilder::try_new(f)
            .map_err(parquet_error("read the footer of", path))?;
        Ok(b.metadata().file_metadata().num_rows() as u64)
    })
}

/// Streams the `key` column of a shard.
fn keys(path: &Path, mut each: impl FnMut(&str) -> Result<()>) -> Result<()> {
    dataset::guarded(path, || keys_of(path, &mut each))
}

fn keys_of(path: &Path, each: &mut dyn FnMut(&str) -> Result<()>) -> Result<()> {
    let f = std::fs::File::open(path).map_err(Error::io("open", path))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f).map_err(parquet_error("read", path))?;
    let mask = ProjectionMask::roots(b.parquet_schema(), [0]);
    let reader = b
        .with_projection(mask)
        .build()
        .map_err(parquet_error("read", path))?;
    for batch in reader {
        let batch = batch.map_err(|source| {
            Error::Dataset(dataset::Error::Arrow {
                path: path.to_path_buf(),
                source,
            })
        })?;
        let Some(keys) = batch.column(0).as_string_opt::<i32>() else {
            return Err(Error::Dataset(dataset::Error::Invalid {
                path: path.to_path_buf(),
                detail: format!(
                    "column 0 is {}, not the string key",
                    batch.column(0).data_type()
                ),
            }));
        };
        for k in keys.iter().flatten() {
            each(k)?;
        }
    }
    Ok(())
}

/// The journal of a `--move` merge, in the dataset folder until `dataset.json` is written.
pub const JOURNAL: &str = ".tpp-merge.json";
/// The lock a merge holds on its folder while it writes (an OS file lock).
pub const LOCK: &str = ".tpp-merge.lock";
/// Test hook: `TPP_FAULT_MERGE_AFTER_MOVES=N` aborts a `--move` merge after N moves.
pub const FAULT_ENV: &str = "TPP_FAULT_MERGE_AFTER_MOVES";
/// Version of the journal's layout.
const JOURNAL_VERSION: u32 = 1;

/// A finished part: its folder (canonical), manifest and fingerprint.
struct PartDir {
    dir: PathBuf,
    manifest: BuildManifest,
    fingerprint: Fingerprint,
}

/// One file to move into the dataset folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Move {
    /// Where it is (absolute).
    from: PathBuf,
    /// Where it goes (absolute).
    to: PathBuf,
    /// Its size, as its part's manifest records it.
    bytes: u64,
}

/// Everything a `--move` merge will do, written before the first move.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Journal {
    version: u32,
    /// The parts' folders (canonical), in the order given.
    parts: Vec<PathBuf>,
    /// The moves, in order.
    moves: Vec<Move>,
    /// The `dataset.json` to write after the last move.
    manifest: DatasetManifest,
}

/// Reads each part's manifest; an unfinished or unreadable part is named.
fn read_parts(inputs: &[PathBuf]) -> Result<Vec<PartDir>> {
    let mut parts = Vec::new();
    for p in inputs {
        if !p.join("manifest.json").is_file() {
            let hint = if p.join(".tpp/state.json").exists() {
                " (it has a checkpoint: run its tpp build again to finish it)"
            } else {
                ""
            };
            return Err(Error::User(format!(
                "{}: not a finished build, no manifest.json{hint}",
                p.display()
            )));
        }
        let manifest = dataset::read_manifest(p)
            .map_err(|e| Error::User(format!("{}: {}", p.display(), crate::error_chain(&e))))?;
        let fingerprint: Fingerprint = serde_json::from_value(manifest.fingerprint.clone())
            .map_err(|e| {
                Error::User(format!(
                    "{}: its manifest's fingerprint is not one this tpp writes ({e})",
                    p.display()
                ))
            })?;
        let dir = p.canonicalize().map_err(Error::io("resolve", p))?;
        parts.push(PartDir {
            dir,
            manifest,
            fingerprint,
        });
    }
    Ok(parts)
}

/// Checks that the parts are all `N` parts of one build, once each; sorts them by index and
/// returns the fingerprint they share.
fn check_parts(parts: &mut [PartDir]) -> Result<Fingerprint> {
    let first = &parts[0];
    let count = first.manifest.part.count;
    let common = first.fingerprint.without_part();
    let common_json = common.to_json();
    let mut by_index: HashMap<u32, &Path> = HashMap::new();
    for p in parts.iter() {
        if p.manifest.part.count != count {
            return Err(Error::User(format!(
                "{} is part {} but {} is of {count} parts",
                p.dir.display(),
                p.manifest.part,
                first.dir.display()
            )));
        }
        if let Some(prev) = by_index.insert(p.manifest.part.index, &p.dir) {
            return Err(Error::User(format!(
                "part {} given twice: {} and {}",
                p.manifest.part,
                prev.display(),
                p.dir.display()
            )));
        }
        let diffs = crate::state::diff(&common_json, &p.fingerprint.without_part().to_json());
        if !diffs.is_empty() {
            return Err(Error::User(format!(
                "{} was built from other inputs, models or settings than {}:\n  {}",
                p.dir.display(),
                first.dir.display(),
                diffs.join("\n  ")
            )));
        }
    }
    let missing: Vec<String> = (0..count)
        .filter(|i| !by_index.contains_key(i))
        .map(|i| format!("part {i}/{count} is missing"))
        .collect();
    if !missing.is_empty() {
        return Err(Error::User(missing.join("; ")));
    }
    parts.sort_by_key(|p| p.manifest.part.index);
    Ok(common)
}

/// Every file as its manifest says, counts that add up, keys unique across parts.
fn check_integrity(parts: &[PartDir]) -> Result<()> {
    let mut seen: HashMap<u128, PathBuf> = HashMap::new();
    for p in parts {
        let mut rows = 0;
        for s in &p.manifest.shards {
            let path = p.dir.join(&s.path);
            check_file(&path, s)?;
            let n = parquet_rows(&path)?;
            if n != s.rows {
                return Err(Error::User(format!(
                    "{}: {n} rows, its manifest says {}",
                    path.display(),
                    s.rows
                )));
            }
            rows += n;
            keys(&path, |k| {
                match seen.insert(dataset::key_hash(k), path.clone()) {
                    Some(prev) => Err(Error::User(format!(
                        "key `{k}` appears in {} and in {}",
                        prev.display(),
                        path.display()
                    ))),
                    None => Ok(()),
                }
            })?;
        }
        if rows != p.manifest.counts.accepted {
            return Err(Error::User(format!(
                "{}: its shards hold {rows} rows, its counts say {} accepted",
                p.dir.display(),
                p.manifest.counts.accepted
            )));
        }
        check_file(&p.dir.join(&p.manifest.rejected.path), &p.manifest.rejected)?;
    }
    Ok(())
}

/// The dataset manifest, and the moves that `--move` needs (none without it).
fn place_files(
    parts: &[PartDir],
    out_abs: &Path,
    move_files: bool,
    common: Fingerprint,
) -> (DatasetManifest, Vec<Move>) {
    let mut moves = Vec::new();
    let mut place = |dir: &Path, info: &FileInfo, moved_name: String| -> FileInfo {
        let from = dir.join(&info.path);
        let rel = if move_files {
            moves.push(Move {
                from,
                to: out_abs.join(&moved_name),
                bytes: info.bytes,
            });
            PathBuf::from(moved_name)
        } else {
            relative(out_abs, &from)
        };
        FileInfo {
            path: rel.to_string_lossy().into_owned(),
            ..info.clone()
        }
    };
    let (mut shards, mut rejected, mut entries) = (Vec::new(), Vec::new(), Vec::new());
    let mut counts = Counts::default();
    for p in parts {
        let m = &p.manifest;
        let tag = format!("part-{:05}", m.part.index);
        for s in &m.shards {
            let file = Path::new(&s.path)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            shards.push(place(&p.dir, s, format!("shards/{tag}-{file}")));
        }
        rejected.push(place(
            &p.dir,
            &m.rejected,
            format!("rejected/{tag}.parquet"),
        ));
        entries.push(PartEntry {
            part: m.part,
            path: relative(out_abs, &p.dir).to_string_lossy().into_owned(),
            counts: m.counts.clone(),
        });
        counts.rows_read += m.counts.rows_read;
        counts.accepted += m.counts.accepted;
        counts.rejected += m.counts.rejected;
        for (k, v) in &m.counts.rejected_by_reason {
            *counts.rejected_by_reason.entry(k.clone()).or_default() += v;
        }
    }
    let first = &parts[0].manifest;
    let manifest = DatasetManifest {
        format_version: dataset::DATASET_FORMAT_VERSION,
        schema_version: dataset::SCHEMA_VERSION,
        tool: ToolInfo {
            name: "tpp".into(),
            version: env!("CARGO_PKG_VERSION").into(),
        },
        fingerprint: common.to_json(),
        models: first.models.clone(),
        config: first.config.clone(),
        parts: entries,
        counts,
        shards,
        rejected,
    };
    (manifest, moves)
}

/// Moves one file; a move that a killed merge already made (or half made, across
/// filesystems) is recognised and finished.
fn move_file(m: &Move) -> Result<()> {
    let size = |p: &Path| std::fs::metadata(p).map(|md| md.len()).ok();
    match (size(&m.from), size(&m.to)) {
        (None, Some(n)) if n == m.bytes => return Ok(()),
        (Some(_), Some(n)) if n == m.bytes => {
            // Copied across filesystems, not yet deleted.
            return std::fs::remove_file(&m.from).map_err(Error::io("remove", &m.from));
        }
        (None, _) => {
            return Err(Error::User(format!(
                "{} is gone and {} is not complete: the merge cannot be finished",
                m.from.display(),
                m.to.display()
            )));
        }
        _ => {}
    }
    if let Some(parent) = m.to.parent() {
        std::fs::create_dir_all(parent).map_err(Error::io("create", parent))?;
    }
    match std::fs::rename(&m.from, &m.to) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::CrossesDevices => {
            let tmp = m.to.with_extension("parquet.tmp");
            let mut out = dataset::create_temporary(&tmp)?;
            std::fs::File::open(&m.from)
                .and_then(|mut from| std::io::copy(&mut from, &mut out))
                .and_then(|_| out.sync_all())
                .map_err(Error::io("copy", &m.from))?;
            drop(out);
            std::fs::rename(&tmp, &m.to).map_err(Error::io("rename", &tmp))?;
            std::fs::remove_file(&m.from).map_err(Error::io("remove", &m.from))
        }
        Err(e) => Err(Error::io("move", &m.from)(e)),
    }
}

/// Carries out a journal: every move, then `dataset.json`, then the journal goes.
fn finish_journal(out: &Path, j: &Journal) -> Result<()> {
    // Fault injection for the crash tests: abort (no clean-up, like SIGKILL) before move N.
    let abort_before = std::env::var(FAULT_ENV)
        .ok()
        .and_then(|v| v.parse::<usize>().ok());
    for (i, m) in j.moves.iter().enumerate() {
        if abort_before == Some(i) {
            std::process::abort();
        }
        move_file(m)?;
    }
    if abort_before == Some(j.moves.len()) {
        std::process::abort();
    }
    dataset::write_dataset_manifest(out, &j.manifest)?;
    let path = out.join(JOURNAL);
    std::fs::remove_file(&path).map_err(Error::io("remove", &path))
}

fn summary(out: &Path, m: &DatasetManifest, moved: bool) -> MergeSummary {
    MergeSummary {
        out: out.to_path_buf(),
        parts: m.parts.len() as u32,
        shards: m.shards.len(),
        accepted: m.counts.accepted,
        rejected: m.counts.rejected,
        moved,
    }
}

/// Finishes the `--move` merge a journal in `out` describes, if it is one of these parts.
fn resume_journal(inputs: &[PathBuf], out: &Path) -> Result<Option<MergeSummary>> {
    let path = out.join(JOURNAL);
    if !path.exists() {
        return Ok(None);
    }
    let j: Journal = dataset::read_json(&path, "merge journal")?;
    if j.version != JOURNAL_VERSION || parts_in_given_order(inputs) != j.parts {
        return Err(Error::User(format!(
            "{} holds an unfinished merge of other parts ({}); run it again with those parts to finish it",
            out.display(),
            path.display()
        )));
    }
    // The journal decides nothing by itself: its moves must be the plan these
    // parts' manifests give (the files it moves are theirs, to this folder's names), so a
    // journal placed or edited by someone else cannot make `--move` take any other file.
    let mut parts = read_parts(inputs)?;
    let common = check_parts(&mut parts)?;
    let out_abs = out.canonicalize().map_err(Error::io("resolve", out))?;
    let (manifest, moves) = place_files(&parts, &out_abs, true, common);
    if moves != j.moves {
        return Err(Error::User(format!(
            "{} is not the journal of a merge of these parts (its moves differ from what their \
             manifests give): nothing was moved; remove it if it is not tpp's",
            path.display()
        )));
    }
    // The dataset.json written is the one the parts give, not the journal's copy.
    let j = Journal { manifest, ..j };
    finish_journal(out, &j)?;
    Ok(Some(summary(out, &j.manifest, true)))
}

/// Merges finished parts into a dataset at `out`.
pub fn run_merge(inputs: &[PathBuf], out: &Path, move_files: bool) -> Result<MergeSummary> {
    if inputs.is_empty() {
        return Err(Error::User(
            "tpp merge needs the parts' output folders".into(),
        ));
    }
    // One merge at a time into a folder: the lock is taken as soon as the folder exists (a
    // journal to finish), or when this merge creates it.
    let mut lock = match out.is_dir() {
        true => Some(dataset::own::lock_file(&out.join(LOCK), out, "tpp merge")?),
        false => None,
    };
    if let Some(s) = resume_journal(inputs, out)? {
        return Ok(s);
    }
    if out.join("dataset.json").exists() {
        return Err(Error::User(format!(
            "{} already holds a dataset.json; merge into another folder or remove it",
            out.display()
        )));
    }
    let mut parts = read_parts(inputs)?;
    let common = check_parts(&mut parts)?;
    check_integrity(&parts)?;

    std::fs::create_dir_all(out).map_err(Error::io("create", out))?;
    if lock.is_none() {
        lock = Some(dataset::own::lock_file(&out.join(LOCK), out, "tpp merge")?);
    }
    let _lock = lock;
    let out_abs = out.canonicalize().map_err(Error::io("resolve", out))?;
    let (manifest, moves) = place_files(&parts, &out_abs, move_files, common);
    if !move_files {
        dataset::write_dataset_manifest(out, &manifest)?;
        return Ok(summary(out, &manifest, false));
    }
    if let Some(m) = moves.iter().find(|m| m.to.exists()) {
        return Err(Error::User(format!(
            "{} already exists; tpp merge --move does not overwrite files",
            m.to.display()
        )));
    }
    let journal = Journal {
        version: JOURNAL_VERSION,
        parts: parts_in_given_order(inputs),
        moves,
        manifest,
    };
    dataset::write_json(&out.join(JOURNAL), &journal, "merge journal")?;
    finish_journal(out, &journal)?;
    Ok(summary(out, &journal.manifest, true))
}

fn parts_in_given_order(inputs: &[PathBuf]) -> Vec<PathBuf> {
    inputs
        .iter()
        .map(|p| p.canonicalize().unwrap_or_else(|_| p.clone()))
        .collect()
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
