//! The output folder of an import: claimed (new, empty, an earlier import, or a killed one)
//! under a lock, written shard by shard. Only files named as an import names them are ever
//! deleted, and only those its own state vouches for.

use super::*;

/// The file that marks an import in progress in its `--out` and holds its lock: created when
/// the folder is claimed, removed after the manifest is written. An `--out` holding it without
/// a lock is an import that was killed; the next one starts it over.
pub const IMPORT_MARKER: &str = ".tpp-import";
/// Test hook: `TPP_FAULT_IMPORT_AFTER_SHARDS=N` aborts an import after its N-th shard, as a
/// kill would.
pub const FAULT_ENV: &str = "TPP_FAULT_IMPORT_AFTER_SHARDS";

/// The held import lock (on [`IMPORT_MARKER`]); released on drop or when the process ends.
#[derive(Debug)]
pub struct ImportLock {
    pub(crate) _file: std::fs::File,
}

/// Removes `rel` in `out` and its `.tmp`, if there.
pub(crate) fn remove_own(out: &Path, rel: &str) -> Result<()> {
    for p in [out.join(rel), out.join(format!("{rel}.tmp"))] {
        if let Err(e) = std::fs::remove_file(&p)
            && e.kind() != std::io::ErrorKind::NotFound
        {
            return Err(io("remove", &p)(e));
        }
    }
    Ok(())
}

/// Claims `out` for an import and takes its lock: a new or empty folder, an earlier import's
/// (whose listed files go), or an import that was killed (whose files, named as an import
/// names them, go). Anything else is refused before a file is written; a file of another name
/// is never deleted, and one named like a shard that no import of this folder wrote is refused.
pub(crate) fn claim(out: &Path) -> Result<ImportLock> {
    let names = listed_or_created(out)?;
    // tpp's own names hold what an import puts there, or it is refused before it removes or
    // writes anything through them (a `shards` link to another dataset, a FIFO as the marker).
    for (name, folder) in [
        ("shards", true),
        ("manifest.json", false),
        ("rejected.parquet", false),
        (IMPORT_MARKER, false),
    ] {
        dataset::own::expect_kind(&out.join(name), folder)?;
    }
    let killed = names.iter().any(|n| n == IMPORT_MARKER);
    // A killed import's files go by their names, whatever its manifest (if any) says.
    let manifest = match names.is_empty() || killed {
        true => None,
        false => Some(MotionManifest::read_unlisted(out).map_err(|_| {
            Error::User(format!(
                "--out {} is not empty and is not a tpp motion import; use a new or empty folder",
                out.display()
            ))
        })?),
    };
    let lock = lock(out)?;
    let own_in_shards = || -> Vec<String> {
        std::fs::read_dir(out.join("shards"))
            .map(|entries| {
                entries
                    .flatten()
                    .map(|e| format!("shards/{}", e.file_name().to_string_lossy()))
                    .filter(|rel| {
                        MotionManifest::is_own_file(rel.strip_suffix(".tmp").unwrap_or(rel))
                    })
                    .collect()
            })
            .unwrap_or_default()
    };
    if killed {
        // Every file named as an import names them was written by the killed import: the
        // folder was claimed (empty, or an import's with its files removed) before it wrote.
        for rel in own_in_shards() {
            remove_own(out, rel.strip_suffix(".tmp").unwrap_or(&rel))?;
        }
        remove_own(out, "rejected.parquet")?;
        remove_own(out, "manifest.json")?;
        return Ok(lock);
    }
    let Some(m) = manifest else {
        return Ok(lock);
    };
    // A file named like a shard this import may write, that the earlier import does not list,
    // is someone else's: refused, never overwritten.
    let listed: std::collections::HashSet<&str> = m
        .shards
        .iter()
        .chain(std::iter::once(&m.rejected))
        .map(|f| f.path.as_str())
        .collect();
    for rel in own_in_shards() {
        if !rel.ends_with(".tmp") && !listed.contains(rel.as_str()) {
            drop(lock);
            let _ = std::fs::remove_file(out.join(IMPORT_MARKER));
            return Err(Error::User(format!(
                "--out {}: {rel} is not one of the files its manifest lists, and an import \
                 would write over it; move it away or use a new folder",
                out.display()
            )));
        }
    }
    // Only what the earlier import lists and an import names so (never a path out of the
    // folder, whatever the manifest says), then its manifest.
    for rel in listed {
        if MotionManifest::is_own_file(rel) {
            remove_own(out, rel)?;
        }
    }
    remove_own(out, "manifest.json")?;
    Ok(lock)
}

/// The names in `out`, a folder (created, empty, when it is not there); a file or device as
/// `--out` is the user's mistake.
fn listed_or_created(out: &Path) -> Result<Vec<String>> {
    if let Some(why) = dataset::not_a_folder(out) {
        return Err(Error::User(why));
    }
    match std::fs::read_dir(out) {
        Ok(entries) => Ok(entries
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect()),
        Err(_) => {
            std::fs::create_dir_all(out).map_err(io("create", out))?;
            Ok(Vec::new())
        }
    }
}

/// Creates (or opens) `out`'s [`IMPORT_MARKER`] and locks it, or says another import holds it.
pub(crate) fn lock(out: &Path) -> Result<ImportLock> {
    let file = dataset::own::lock_file(&out.join(IMPORT_MARKER), out, "tpp motion import")?;
    Ok(ImportLock { _file: file })
}

/// Writes examples into shards of `shard_rows`.
pub(crate) struct Shards<'a> {
    pub(crate) out: &'a Path,
    pub(crate) cfg: &'a ImportConfig,
    pub(crate) metadata: Vec<(String, String)>,
    pub(crate) buf: Vec<MotionRecord>,
    pub(crate) written: Vec<FileInfo>,
}

impl<'a> Shards<'a> {
    /// The writer of an import into `cfg.out`, its shards' metadata naming the `index.csv` they
    /// come from and their body frame.
    pub(crate) fn new(cfg: &'a ImportConfig, index_sha256: &str) -> Self {
        let provenance = serde_json::json!({
            "index_sha256": index_sha256,
            "frame": Frame::Training.name(),
        });
        Shards {
            out: &cfg.out,
            cfg,
            metadata: vec![("tpp.motion_import".into(), provenance.to_string())],
            buf: Vec::new(),
            written: Vec::new(),
        }
    }

    pub(crate) fn push(&mut self, r: MotionRecord) -> Result<()> {
        self.buf.push(r);
        if self.buf.len() >= self.cfg.shard_rows {
            self.flush()?;
        }
        Ok(())
    }

    pub(crate) fn flush(&mut self) -> Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let rel = MotionManifest::shard_name(self.written.len());
        let bytes = encode_motion_shard(&self.buf, self.cfg.zstd_level, &self.metadata)?;
        let path = self.out.join(&rel);
        dataset::write_atomically(&path, &bytes)?;
        self.written
            .push(FileInfo::of(rel, self.buf.len() as u64, &bytes));
        self.buf.clear();
        if std::env::var(FAULT_ENV).is_ok_and(|n| n == self.written.len().to_string()) {
            std::process::abort();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .expect("ls")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn a_folder_is_claimed_new_or_empty_refused_with_others_files_and_locked_once() {
        let dir = tempfile::tempdir().expect("tmp");
        let out = dir.path().join("new");
        let lock = claim(&out).expect("a new folder");
        assert_eq!(names(&out), vec![IMPORT_MARKER.to_string()]);
        let e = claim(&out).expect_err("held");
        assert!(e.to_string().contains("another tpp motion import"), "{e}");
        drop(lock);
        let theirs = dir.path().join("theirs");
        std::fs::create_dir_all(&theirs).expect("mkdir");
        std::fs::write(theirs.join("a.txt"), b"x").expect("write");
        let e = claim(&theirs).expect_err("not an import");
        assert!(
            e.is_user() && e.to_string().contains("not a tpp motion import"),
            "{e}"
        );
        assert_eq!(names(&theirs), vec!["a.txt".to_string()], "nothing added");
    }

    #[test]
    fn a_killed_import_loses_only_its_import_named_files() {
        let dir = tempfile::tempdir().expect("tmp");
        let out = dir.path();
        std::fs::create_dir_all(out.join("shards")).expect("mkdir");
        for f in [
            IMPORT_MARKER,
            "shards/motions-00000.parquet",
            "shards/motions-00001.parquet.tmp",
            "rejected.parquet",
            "shards/mine.parquet",
            "notes.txt",
        ] {
            std::fs::write(out.join(f), b"x").expect("write");
        }
        let _lock = claim(out).expect("a killed import is started over");
        assert_eq!(names(&out.join("shards")), vec!["mine.parquet".to_string()]);
        assert_eq!(
            names(out),
            vec![
                IMPORT_MARKER.to_string(),
                "notes.txt".to_string(),
                "shards".to_string()
            ]
        );
    }
}
