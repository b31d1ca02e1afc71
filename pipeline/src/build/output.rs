//! Planning the output folder: a finished build of the same fingerprint (nothing to do), an
//! unfinished one to resume, or a fresh start — and the clean-up each needs. A build claims
//! only a new, empty or tpp folder that does not overlap its images, and removes only files
//! its own state names (shards by their dense numbers, the top-level files, `.tpp/`).

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use dataset::{BuildManifest, ShardWriter};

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

/// The files a build writes at the top of the output folder (besides `shards/` and the state).
const TOP_FILES: [&str; 4] = [
    "manifest.json",
    "manifest.json.tmp",
    "rejected.parquet",
    "rejected.parquet.tmp",
];

/// The names a build keeps at the top of its output, and whether each is a folder.
const OWN_NAMES: [(&str, bool); 4] = [
    ("shards", true),
    (STATE_DIR, true),
    ("manifest.json", false),
    ("rejected.parquet", false),
];

fn remove(p: &Path) -> Result<()> {
    match std::fs::remove_file(p) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(Error::io("remove", p)(e)),
        _ => Ok(()),
    }
}

/// Shard `i` and its half-written `.tmp`.
fn shard_files(out: &Path, i: usize) -> [PathBuf; 2] {
    let p = out.join(ShardWriter::shard_name(i));
    let mut tmp = p.clone().into_os_string();
    tmp.push(".tmp");
    [p, PathBuf::from(tmp)]
}

/// Whether `out` already is a tpp build folder (its state folder, or a manifest).
fn is_ours(out: &Path) -> bool {
    out.join(STATE_DIR).is_dir() || dataset::read_manifest(out).is_ok()
}

/// Refuses an output folder the build must not write into, before anything is created there:
/// one that overlaps the images folder, a file, or a non-empty folder that is not a tpp build
/// (unless `allow_non_empty`, and then only if none of the names tpp writes are taken).
pub(super) fn claim(out: &Path, images: &Path, allow_non_empty: bool) -> Result<()> {
    let real = dataset::paths::as_created(out);
    if real.starts_with(images) || images.starts_with(&real) {
        return Err(Error::User(format!(
            "--out {} and --images {} overlap; a build never writes among its input images: \
             choose an output folder outside the images folder (and not above it)",
            out.display(),
            images.display()
        )));
    }
    match std::fs::symlink_metadata(out) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(Error::io("inspect", out)(e)),
        Ok(_) => {}
    };
    if let Some(why) = dataset::not_a_folder(out) {
        return Err(Error::User(why));
    }
    // tpp's own names hold what tpp puts there, or the build is refused before it removes or
    // writes anything through them (a `shards` link to another dataset, a FIFO as the manifest).
    for (name, folder) in OWN_NAMES {
        dataset::own::expect_kind(&out.join(name), folder)?;
    }
    if is_ours(out) {
        return Ok(());
    }
    let mut entries: Vec<String> = std::fs::read_dir(out)
        .map_err(Error::io("list", out))?
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    if entries.is_empty() {
        return Ok(());
    }
    entries.sort();
    if !allow_non_empty {
        let shown: Vec<&str> = entries.iter().take(5).map(String::as_str).collect();
        let more = entries.len().saturating_sub(shown.len());
        let more = if more > 0 {
            format!(" and {more} more")
        } else {
            String::new()
        };
        return Err(Error::User(format!(
            "--out {} is not empty and is not a tpp build (it holds {}{more}); tpp does not \
             write among files it did not make\nhint: use a new or empty folder, or pass \
             --allow-non-empty to add the build beside them",
            out.display(),
            shown.join(", ")
        )));
    }
    for name in TOP_FILES.iter().copied().chain(["shards"]) {
        if out.join(name).exists() {
            return Err(Error::User(format!(
                "{} exists and is not tpp's; a build writes that name: move it away first",
                out.join(name).display()
            )));
        }
    }
    Ok(())
}

/// Shards a finished or unfinished build lists, counted from 0 (they are numbered densely).
fn listed_shards(out: &Path) -> usize {
    let from_manifest = dataset::read_manifest(out).map_or(0, |m| m.shards.len());
    let from_state = state::read_state(out)
        .ok()
        .flatten()
        .map_or(0, |st| st.shards.len());
    from_manifest.max(from_state)
}

/// Removes what builds of ours left (listed shards, the one a killed run may have written past
/// its checkpoint, the top-level files, the state), except the lock. A file tpp did not name is
/// never touched, even in `shards/`.
pub(super) fn clear(out: &Path) -> Result<()> {
    let listed = listed_shards(out);
    let mut i = 0;
    // Dense numbering: past the listed ones, only consecutive leftovers can be ours.
    while i <= listed || shard_files(out, i).iter().any(|p| p.exists()) {
        for p in shard_files(out, i) {
            remove(&p)?;
        }
        i += 1;
    }
    for n in TOP_FILES {
        remove(&out.join(n))?;
    }
    // Only if empty: a file someone else put there stays, with its folder.
    let _ = std::fs::remove_dir(out.join("shards"));
    clear_state(out)
}

/// Removes the checkpoint and the rejected segments (not the lock). `.tpp/` is tpp's alone.
pub(super) fn clear_state(out: &Path) -> Result<()> {
    let dir = out.join(STATE_DIR);
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for e in entries.flatten() {
            let p = e.path();
            if e.file_name() == "lock" {
                continue;
            }
            if p.is_dir() {
                std::fs::remove_dir_all(&p).map_err(Error::io("remove", &p))?;
            } else {
                remove(&p)?;
            }
        }
    }
    Ok(())
}

/// Deletes what a killed run wrote past its checkpoint (the next shard, unlisted segments, the
/// top-level files), and refuses a listed file whose size is not the one recorded.
fn clear_unlisted(out: &Path, st: &State) -> Result<()> {
    for p in shard_files(out, st.shards.len()) {
        remove(&p)?;
    }
    let keep: HashSet<PathBuf> = st
        .rejected_segments
        .iter()
        .map(|f| out.join(&f.path))
        .collect();
    if let Ok(entries) = std::fs::read_dir(out.join(STATE_DIR)) {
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
    for n in TOP_FILES.iter().skip(1) {
        remove(&out.join(n))?;
    }
    Ok(())
}

/// Whether a stored fingerprint is `new` (read as tidied: earlier versions wrote f32 noise).
fn same(old: &serde_json::Value, new: &serde_json::Value) -> bool {
    let mut old = old.clone();
    dataset::tidy_floats(&mut old);
    &old == new
}

fn refuse(out: &Path, what: &str, old: &serde_json::Value, new: &serde_json::Value) -> Error {
    let mut old = old.clone();
    dataset::tidy_floats(&mut old);
    let old = &old;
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
        if !same(&m.fingerprint, fingerprint) {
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
        Some(st) if !same(&st.fingerprint, fingerprint) => Err(refuse(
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
