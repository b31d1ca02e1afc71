//! The files and folders tpp names inside its own output folders (a run's `metrics.jsonl` and
//! `checkpoints/`, a build's `shards/` and `.tpp/`, an import's marker, the locks): trusted by
//! kind, never by name. An output folder is resolved once ([`OwnFolder::claim`]), locked for
//! the whole command with an OS file lock (the kernel releases it when the process dies,
//! SIGKILL included), and checked to be the same folder before each write
//! ([`OwnFolder::check_same`]), so a folder swapped for a link mid-run is refused, not written
//! through. Under it, what tpp opens by its own names is opened without following a link and
//! without blocking on a FIFO, and checked to be a regular file ([`append`],
//! [`crate::read_own`]) or a folder ([`subfolder`]); anything else at one of tpp's names is
//! refused, naming it.
//!
//! This module decides no names: each command passes the names it owns.

use std::fs::File;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

use crate::Error;

fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

fn invalid(path: &Path, detail: impl Into<String>) -> Error {
    Error::Invalid {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

/// What sits at `path`, in words, when it is not a regular file or a folder (`None` when it is
/// one of those, or nothing is there).
fn odd_kind(path: &Path) -> Option<&'static str> {
    use std::os::unix::fs::FileTypeExt;
    let t = std::fs::symlink_metadata(path).ok()?.file_type();
    if t.is_file() || t.is_dir() {
        None
    } else if t.is_symlink() {
        Some("a symbolic link")
    } else if t.is_fifo() {
        Some("a FIFO")
    } else if t.is_block_device() || t.is_char_device() {
        Some("a device")
    } else {
        Some("a socket")
    }
}

/// Refuses whatever sits at `path` (one of tpp's names) unless it is nothing, or a regular file
/// (`want_folder` false) or a folder (`want_folder` true), named in the error.
pub fn expect_kind(path: &Path, want_folder: bool) -> Result<(), Error> {
    let what = if want_folder {
        "a folder"
    } else {
        "a regular file"
    };
    if let Some(kind) = odd_kind(path) {
        return Err(invalid(
            path,
            format!("is {kind} where tpp keeps {what}; it is not followed (remove it)"),
        ));
    }
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() != want_folder => Err(invalid(
            path,
            format!(
                "is {} where tpp keeps {what} (remove it)",
                if m.is_dir() { "a folder" } else { "a file" }
            ),
        )),
        _ => Ok(()),
    }
}

/// An output folder, resolved once and held locked.
#[derive(Debug)]
pub struct OwnFolder {
    real: PathBuf,
    dev: u64,
    ino: u64,
    _lock: File,
}

impl OwnFolder {
    /// Takes `dir` (an existing folder) for `who` ("tpp train"): its real path (links on the way
    /// resolved, once), and the lock on its file `lock` (created if missing; a link, FIFO or
    /// folder there is refused). A second writer gets [`Error::Busy`].
    pub fn claim(dir: &Path, lock: &str, who: &'static str) -> Result<Self, Error> {
        let real = dir.canonicalize().map_err(io("resolve", dir))?;
        let meta = std::fs::metadata(&real).map_err(io("stat", &real))?;
        if !meta.is_dir() {
            return Err(invalid(dir, "is not a folder"));
        }
        let file = lock_file(&real.join(lock), dir, who)?;
        Ok(Self {
            dev: meta.dev(),
            ino: meta.ino(),
            real,
            _lock: file,
        })
    }

    /// The folder's real path, as resolved when it was claimed.
    pub fn path(&self) -> &Path {
        &self.real
    }

    /// Refuses to go on when the folder at [`OwnFolder::path`] is no longer the one claimed (it
    /// was moved, or swapped for a link or another folder): nothing is written through it.
    pub fn check_same(&self) -> Result<(), Error> {
        match std::fs::symlink_metadata(&self.real) {
            Ok(m) if m.is_dir() && m.dev() == self.dev && m.ino() == self.ino => Ok(()),
            _ => Err(invalid(
                &self.real,
                "is no longer the folder this command started in (moved, or replaced by a link \
                 or another folder): nothing more is written there",
            )),
        }
    }
}

/// Creates (or opens) the lock file `path` of the output folder `folder` and takes its OS lock
/// for `who`: a link, FIFO or folder there is refused without being followed or waited on; a
/// second writer gets [`Error::Busy`]. The lock lasts as long as the returned file.
pub fn lock_file(path: &Path, folder: &Path, who: &'static str) -> Result<File, Error> {
    expect_kind(path, false)?;
    let mut options = std::fs::OpenOptions::new();
    options.create(true).truncate(false).write(true);
    let file = open_own(path, &mut options, "open the lock file")?
        .ok_or_else(|| io("open the lock file", path)(std::io::ErrorKind::NotFound.into()))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(Error::Busy {
            who,
            folder: folder.to_path_buf(),
            lock: path.to_path_buf(),
        }),
        Err(std::fs::TryLockError::Error(e)) => Err(io("lock", path)(e)),
    }
}

/// The folder `name` under `parent` (one of tpp's names): created if missing; a link, file or
/// FIFO there is refused, not followed.
pub fn subfolder(parent: &Path, name: &str) -> Result<PathBuf, Error> {
    let path = parent.join(name);
    expect_kind(&path, true)?;
    // The output folder itself is the caller's to name; made here when it is not there yet.
    if std::fs::symlink_metadata(parent).is_err() {
        std::fs::create_dir_all(parent).map_err(io("create", parent))?;
    }
    match std::fs::create_dir(&path) {
        Ok(()) => Ok(path),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            // Whatever won a race since the check is checked again.
            expect_kind(&path, true)?;
            Ok(path)
        }
        Err(e) => Err(io("create", &path)(e)),
    }
}

/// Opens `path` (a log tpp appends to under its own name) for appending, created if missing:
/// a link there is refused (`O_NOFOLLOW`), a FIFO or device neither blocks the open
/// (`O_NONBLOCK`) nor is written (it must be a regular file).
pub fn append(path: &Path) -> Result<File, Error> {
    let opened = open_own(
        path,
        std::fs::OpenOptions::new().create(true).append(true),
        "open",
    )?;
    opened.ok_or_else(|| io("open", path)(std::io::ErrorKind::NotFound.into()))
}

/// Opens `path` (a file tpp wrote under its own name) for reading, `None` when it is not there:
/// a link is refused (`O_NOFOLLOW`), a FIFO or device neither blocks the open nor is read.
pub fn open_read(path: &Path) -> Result<Option<File>, Error> {
    open_own(path, std::fs::OpenOptions::new().read(true), "open")
}

/// Opens `path` with `options`, never following a link there nor blocking on a FIFO, and
/// checks that what it opened is a regular file; `None` when nothing is there.
fn open_own(
    path: &Path,
    options: &mut std::fs::OpenOptions,
    op: &'static str,
) -> Result<Option<File>, Error> {
    let file = match options
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
    {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) if e.raw_os_error() == Some(libc::ELOOP) => {
            return Err(invalid(
                path,
                "is a symbolic link where tpp keeps a regular file; it is not followed (remove it)",
            ));
        }
        // A FIFO with no reader: ENXIO on a non-blocking open for writing.
        Err(e) if e.raw_os_error() == Some(libc::ENXIO) => {
            return Err(invalid(path, "is a FIFO where tpp keeps a regular file"));
        }
        Err(e) => return Err(io(op, path)(e)),
    };
    if !file.metadata().map_err(io("stat", path))?.is_file() {
        return Err(invalid(
            path,
            "is not a regular file where tpp keeps one (a FIFO, device or folder)",
        ));
    }
    Ok(Some(file))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn own_names_are_refused_as_links_fifos_and_the_wrong_kind() {
        let dir = tempfile::tempdir().expect("tmp");
        let d = dir.path();
        let other = d.join("other");
        std::fs::create_dir(&other).expect("mkdir");
        std::fs::write(other.join("log"), b"theirs").expect("write");
        // A link at a log's name: not appended through.
        std::os::unix::fs::symlink(other.join("log"), d.join("log")).expect("ln");
        let e = append(&d.join("log")).expect_err("a link").to_string();
        assert!(e.contains("symbolic link"), "{e}");
        assert_eq!(std::fs::read(other.join("log")).expect("read"), b"theirs");
        // A FIFO: refused at once, not waited on.
        let fifo = d.join("fifo");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        assert!(made.expect("mkfifo").success());
        assert!(append(&fifo).is_err());
        assert!(open_read(&fifo).is_err());
        assert!(
            open_read(&d.join("absent"))
                .expect("absent is fine")
                .is_none()
        );
        assert!(crate::read_own(&fifo, 100).is_err());
        let e = subfolder(d, "fifo").expect_err("a fifo").to_string();
        assert!(e.contains("a FIFO"), "{e}");
        // A link at a folder's name: refused; a new one is made; a file is the wrong kind.
        std::os::unix::fs::symlink(&other, d.join("shards")).expect("ln");
        let e = subfolder(d, "shards").expect_err("a link").to_string();
        assert!(e.contains("symbolic link"), "{e}");
        assert!(subfolder(d, "new").expect("made").is_dir());
        std::fs::write(d.join("plain"), b"x").expect("write");
        assert!(subfolder(d, "plain").is_err());
        // read_own refuses a link; a regular file reads.
        assert!(crate::read_own(&d.join("log"), 100).is_err());
        assert_eq!(
            crate::read_own(&other.join("log"), 100).expect("read"),
            b"theirs"
        );
        let mut f = append(&d.join("new-log")).expect("a new log");
        std::io::Write::write_all(&mut f, b"a\n").expect("write");
    }

    #[test]
    fn a_claimed_folder_is_locked_and_a_swap_is_refused() {
        let dir = tempfile::tempdir().expect("tmp");
        let run = dir.path().join("run");
        std::fs::create_dir(&run).expect("mkdir");
        let held = OwnFolder::claim(&run, ".tpp-lock", "tpp train").expect("claimed");
        let e = OwnFolder::claim(&run, ".tpp-lock", "tpp train").expect_err("busy");
        assert!(matches!(e, Error::Busy { .. }), "{e}");
        assert!(
            e.to_string().contains("another tpp train is writing to"),
            "{e}"
        );
        held.check_same().expect("the same folder");
        // Moved away and replaced by a link to another folder: refused.
        let other = dir.path().join("other");
        std::fs::create_dir(&other).expect("mkdir");
        std::fs::rename(&run, dir.path().join("moved")).expect("mv");
        std::os::unix::fs::symlink(&other, &run).expect("ln");
        let e = held.check_same().expect_err("swapped").to_string();
        assert!(e.contains("no longer the folder"), "{e}");
        drop(held);
        // The lock goes with the holder; a link as the lock file is refused.
        let again = dir.path().join("moved");
        OwnFolder::claim(&again, ".tpp-lock", "tpp train").expect("free again");
        std::os::unix::fs::symlink(other.join("x"), other.join(".tpp-lock")).expect("ln");
        let e = OwnFolder::claim(&other, ".tpp-lock", "tpp train").expect_err("a link");
        assert!(e.to_string().contains("symbolic link"), "{e}");
        assert!(
            !other.join("x").exists(),
            "nothing created through the link"
        );
    }
}
