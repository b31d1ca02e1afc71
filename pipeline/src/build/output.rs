//! Planning the output folder: a finished build of the same fingerprint (nothing to do), an
//! unfinished one to resume, or a fresh start — and the clean-up each needs. Only files that
//! tpp writes are ever removed.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use dataset::BuildManifest;

use crate::state::{self, STATE_DIR, State};
use crate::{Error, Result};

/// What to do with the output folder.
pub(super) enum Plan {
    /// It holds this build, finished.
    Complete(Box<BuildManifest>),
    /// It holds this build, unfinished: carry on from the checkpoint.
    Resume(State),
    /// Nothing of this build: start from the first record.
    Fresh,
}

/// Our files in the output folder (nothing else there is touched).
const OUTPUTS: [&str; 3] = ["manifest.json", "shards", "rejected.parquet"];

fn remove(p: &Path) -> Result<()> {
    let r = if p.is_dir() {
        std::fs::remove_dir_all(p)
    } else {
        std::fs::remove_file(p)
    };
    match r {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io("remove", p)(e)),
        _ => Ok(()),
    }
}

/// Removes everything a build of ours left, except the lock.
pub(super) fn clear(out: &Path) -> Result<()> {
    for n in OUTPUTS {
        remove(&out.join(n))?;
    }
    clear_state(out)
}

/// Removes the checkpoint and the rejected segments (not the lock).
pub(super) fn clear_state(out: &Path) -> Result<()> {
    let dir = out.join(STATE_DIR);
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for e in entries.flatten() {
            if e.file_name() != "lock" {
                remove(&e.path())?;
            }
        }
    }
    Ok(())
}

/// Deletes files a killed run left behind that the checkpoint does not list (they are rewritten),
/// and refuses a listed file whose size is not the one recorded.
fn clear_unlisted(out: &Path, st: &State) -> Result<()> {
    let keep: HashSet<PathBuf> = st
        .shards
        .iter()
        .chain(&st.rejected_segments)
        .map(|f| out.join(&f.path))
        .collect();
    for dir in [out.join("shards"), out.join(STATE_DIR)] {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            let ours = name.ends_with(".parquet") || name.ends_with(".tmp");
            if ours && !keep.contains(&p) {
                remove(&p)?;
            }
        }
    }
    for f in st.shards.iter().chain(&st.rejected_segments) {
        let p = out.join(&f.path);
        let len = std::fs::metadata(&p).map(|m| m.len()).ok();
        if len != Some(f.bytes) {
            let found = len.map_or("missing".to_string(), |n| format!("{n} bytes"));
            return Err(Error::User(format!(
                "{} is {found}, its checkpoint says {} bytes; pass --overwrite to start over",
                p.display(),
                f.bytes
            )));
        }
    }
    remove(&out.join("rejected.parquet"))?;
    remove(&out.join("rejected.parquet.tmp"))?;
    remove(&out.join("manifest.json.tmp"))
}

fn refuse(out: &Path, what: &str, old: &serde_json::Value, new: &serde_json::Value) -> Error {
    let diffs = state::diff(old, new);
    Error::User(format!(
        "{} holds {what} made with other inputs, models or settings:\n  {}\nhint: use another --out, or pass --overwrite to replace it",
        out.display(),
        diffs.join("\n  ")
    ))
}

/// Decides what to do with `out` for a build of `fingerprint` (the caller holds the lock).
pub(super) fn plan(out: &Path, fingerprint: &serde_json::Value, overwrite: bool) -> Result<Plan> {
    if overwrite {
        clear(out)?;
    }
    if let Ok(m) = dataset::read_manifest(out) {
        if &m.fingerprint != fingerprint {
            return Err(refuse(out, "a finished build", &m.fingerprint, fingerprint));
        }
        clear_state(out)?;
        return Ok(Plan::Complete(Box::new(m)));
    } else if out.join("manifest.json").exists() {
        return Err(Error::User(format!(
            "{} has a manifest.json tpp cannot read; pass --overwrite to replace the build",
            out.display()
        )));
    }
    match state::read_state(out)? {
        Some(st) if &st.fingerprint != fingerprint => Err(refuse(
            out,
            "an unfinished build",
            &st.fingerprint,
            fingerprint,
        )),
        Some(st) => {
            clear_unlisted(out, &st)?;
            Ok(Plan::Resume(st))
        }
        None => {
            // No checkpoint: whatever an earlier, killed run wrote before its first one is stale.
            clear(out)?;
            Ok(Plan::Fresh)
        }
    }
}
