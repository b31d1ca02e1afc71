//! What makes a build restartable: the lock on the output folder, the checkpoint written after
//! every shard, and the fingerprint that says whether an existing output came from the same
//! inputs, models and settings.
//!
//! Layout inside `OUT/.tpp/`: `lock` (held with an OS file lock while a build runs; the OS
//! releases it when the process dies, SIGKILL included), `state.json` (the checkpoint), and
//! `rejected-NNNNN.parquet` (rejected rows of each checkpointed segment, merged into
//! `OUT/rejected.parquet` at the end).

use std::fs::File;
use std::path::{Path, PathBuf};

use dataset::{Counts, FileInfo};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The folder of build state inside the output folder.
pub(crate) const STATE_DIR: &str = ".tpp";
/// Version of `state.json`.
pub(crate) const STATE_VERSION: u32 = 1;

/// The checkpoint: everything before `next_record` is in `shards` and `rejected_parts`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct State {
    /// [`STATE_VERSION`].
    pub version: u32,
    /// The fingerprint of the build that wrote it.
    pub fingerprint: serde_json::Value,
    /// The first CSV record not yet covered.
    pub next_record: u64,
    /// Finished shards.
    pub shards: Vec<FileInfo>,
    /// Finished rejected-row segments (paths relative to the output folder).
    #[serde(alias = "rejected_parts")]
    pub rejected_segments: Vec<FileInfo>,
    /// Counts up to `next_record`.
    pub counts: Counts,
    /// Every record is covered; only the final merge and manifest remain.
    pub done: bool,
}

/// The held lock; released on drop or when the process ends.
#[derive(Debug)]
pub struct Lock {
    _file: File,
}

/// Takes the output folder's lock, or explains who has it. `.tpp` and its `lock` are tpp's
/// names: a link, FIFO or file of the wrong kind there is refused, never followed or waited on.
pub fn lock(out: &Path) -> Result<Lock> {
    let dir = dataset::own::subfolder(out, STATE_DIR)?;
    let file = dataset::own::lock_file(&dir.join("lock"), out, "tpp build")?;
    Ok(Lock { _file: file })
}

/// The checkpoint file.
pub(crate) fn state_path(out: &Path) -> PathBuf {
    out.join(STATE_DIR).join("state.json")
}

/// Reads the checkpoint, if there is one.
pub(crate) fn read_state(out: &Path) -> Result<Option<State>> {
    let path = state_path(out);
    // tpp's own file: a link, FIFO or device there is refused, not followed or waited on.
    match dataset::read_own(&path, dataset::MAX_JSON_BYTES) {
        Ok(bytes) => {
            let s: State = serde_json::from_slice(&bytes).map_err(|e| {
                Error::User(format!(
                    "{} is not a tpp checkpoint ({e}); pass --overwrite to start over",
                    path.display()
                ))
            })?;
            Ok(Some(s))
        }
        Err(dataset::Error::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            Ok(None)
        }
        Err(e) => Err(e.into()),
    }
}

/// Writes the checkpoint atomically.
pub(crate) fn write_state(out: &Path, s: &State) -> Result<()> {
    Ok(dataset::write_json(&state_path(out), s, "checkpoint")?)
}

/// The differences between two fingerprints, one line per leaf: `path: old → new`.
pub fn diff(old: &serde_json::Value, new: &serde_json::Value) -> Vec<String> {
    let mut out = Vec::new();
    walk("", old, new, &mut out);
    out
}

fn walk(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                walk(
                    &p,
                    x.get(k).unwrap_or(&Value::Null),
                    y.get(k).unwrap_or(&Value::Null),
                    out,
                );
            }
        }
        _ if a != b => out.push(format!("{path}: {} → {}", short(a), short(b))),
        _ => {}
    }
}

fn short(v: &serde_json::Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 80 {
        format!("{}…", s.chars().take(80).collect::<String>())
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn diff_names_each_changed_leaf() {
        let a = json!({"settings": {"filter": {"person_score": 0.5, "nms_iou": 0.6}}, "captions_sha256": "aa"});
        let b = json!({"settings": {"filter": {"person_score": 0.6, "nms_iou": 0.6}}, "captions_sha256": "bb", "x": 1});
        assert_eq!(
            diff(&a, &b),
            vec![
                "captions_sha256: \"aa\" → \"bb\"",
                "settings.filter.person_score: 0.5 → 0.6",
                "x: null → 1"
            ]
        );
        assert!(diff(&a, &a).is_empty());
    }

    #[test]
    fn a_second_lock_is_refused_while_the_first_is_held() {
        let dir = tempfile::tempdir().expect("tmp");
        let first = lock(dir.path()).expect("first");
        let err = lock(dir.path()).expect_err("second must fail");
        assert!(err.to_string().contains("another tpp build"), "{err}");
        drop(first);
        lock(dir.path()).expect("free again");
    }
}
