//! Paths that an input names (an image in the captions CSV, a source or text file in
//! HumanML3D's `index.csv`, a file found under `--gta`): never absolute, never outside their
//! folder, symlinks included; opened so that what is read is what was checked, and read with a
//! bound. Every command that reads a file an input names goes through here. Messages name the
//! folder as the caller calls it (`what`: "images folder", "--amass folder", ...).

use std::fs::File;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Component, Path, PathBuf};

/// Why a path was not accepted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PathProblem {
    /// Absolute, empty, or escaping its folder.
    Invalid(String),
    /// No such file (inside the folder).
    Absent,
    /// Inside the folder, but not a regular file, larger than its bound, or it cannot be
    /// opened or read.
    Unusable(String),
}

impl PathProblem {
    /// What is wrong, in words.
    pub fn detail(&self) -> &str {
        match self {
            PathProblem::Invalid(d) | PathProblem::Unusable(d) => d,
            PathProblem::Absent => "no such file",
        }
    }
}

/// `p` made absolute with its symlinks resolved, even where its last components do not exist
/// yet (the nearest existing ancestor is canonicalised, the rest resolved by name): where an
/// output folder given as `p` will be once it is created, for overlap checks.
pub fn as_created(p: &Path) -> PathBuf {
    let abs = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let parts: Vec<Component> = abs.components().collect();
    // The longest prefix that exists, with its links resolved; what follows does not exist yet
    // and is created as plain folders, so its `..` and `.` are resolved by name
    // (`A/../IMAGES/out` with `A` missing is inside IMAGES).
    for k in (1..=parts.len()).rev() {
        let prefix: PathBuf = parts[..k].iter().collect();
        if let Ok(mut real) = prefix.canonicalize() {
            for c in &parts[k..] {
                match c {
                    Component::ParentDir => {
                        real.pop();
                    }
                    Component::Normal(name) => real.push(name),
                    _ => {}
                }
            }
            return real;
        }
    }
    abs
}

/// Resolves `rel` under `root` (already canonical), the `what`. The file is not opened.
pub fn resolve(root: &Path, rel: &str, what: &str) -> Result<PathBuf, PathProblem> {
    if rel.is_empty() {
        return Err(PathProblem::Invalid("empty path".into()));
    }
    let p = Path::new(rel);
    if p.is_absolute() || rel.starts_with('\\') {
        return Err(PathProblem::Invalid("absolute path".into()));
    }
    // Lexical check first, so `../x` is refused even when it does not exist.
    let mut depth = 0i64;
    for c in p.components() {
        match c {
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
            Component::ParentDir => {
                depth -= 1;
                if depth < 0 {
                    return Err(PathProblem::Invalid(format!("path escapes the {what}")));
                }
            }
            Component::RootDir | Component::Prefix(_) => {
                return Err(PathProblem::Invalid("absolute path".into()));
            }
        }
    }
    let joined = root.join(p);
    match joined.canonicalize() {
        Ok(real) if real.starts_with(root) => {
            if real.is_file() {
                Ok(real)
            } else {
                Err(PathProblem::Unusable("not a regular file".into()))
            }
        }
        Ok(real) => Err(PathProblem::Invalid(format!(
            "resolves outside the {what} (to {})",
            real.display()
        ))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(PathProblem::Absent),
        Err(e) => Err(PathProblem::Unusable(format!("cannot resolve: {e}"))),
    }
}

/// Opens `path` (from [`resolve`]) for reading, so that a file swapped after the check cannot be
/// read instead: the last component is not followed (`O_NOFOLLOW`), a FIFO or device does not
/// block the open (`O_NONBLOCK`), the descriptor must be a regular file, and the file it names
/// must still lie inside `root` (checked through `/proc/self/fd`, which catches a swapped folder
/// on the way too).
pub fn open_checked(root: &Path, path: &Path, what: &str) -> Result<File, PathProblem> {
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .map_err(|e| match e.raw_os_error() {
            Some(libc::ELOOP) => {
                PathProblem::Invalid("became a symbolic link after it was checked".into())
            }
            _ if e.kind() == std::io::ErrorKind::NotFound => PathProblem::Absent,
            _ => PathProblem::Unusable(format!("cannot open: {e}")),
        })?;
    let meta = file
        .metadata()
        .map_err(|e| PathProblem::Unusable(format!("cannot stat: {e}")))?;
    if !meta.is_file() {
        return Err(PathProblem::Unusable("not a regular file".into()));
    }
    let fd = format!("/proc/self/fd/{}", std::os::fd::AsRawFd::as_raw_fd(&file));
    match std::fs::read_link(fd) {
        Ok(real) if !real.starts_with(root) => Err(PathProblem::Invalid(format!(
            "resolves outside the {what} (to {})",
            real.display()
        ))),
        _ => Ok(file),
    }
}

/// Reads `rel` inside `root` (the `what`) through [`resolve`], [`open_checked`] and
/// [`read_bounded`]: what every input a command reads whole (a CSV, a text or split file) goes
/// through.
pub fn read_inside(
    root: &Path,
    rel: &str,
    what: &str,
    max_bytes: u64,
) -> Result<Vec<u8>, PathProblem> {
    let path = resolve(root, rel, what)?;
    read_bounded(open_checked(root, &path, what)?, max_bytes)
}

/// Reads all of `file` (from [`open_checked`]) if it holds at most `max_bytes`, else says so:
/// a file's size decides nothing before it is read, so that a file that grows (or lies in its
/// size) cannot make the reader allocate more than `max_bytes + 1`.
pub fn read_bounded(file: File, max_bytes: u64) -> Result<Vec<u8>, PathProblem> {
    use std::io::Read;
    let mut out = Vec::new();
    file.take(max_bytes + 1)
        .read_to_end(&mut out)
        .map_err(|e| PathProblem::Unusable(format!("cannot read: {e}")))?;
    if out.len() as u64 > max_bytes {
        return Err(PathProblem::Unusable(format!(
            "larger than the {max_bytes} bytes such a file may have"
        )));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_path_is_resolved_as_it_will_be_created() {
        let dir = tempfile::tempdir().expect("tmp");
        let root = dir.path().canonicalize().expect("real");
        std::fs::create_dir(root.join("images")).expect("mkdir");
        let p = root.join("missing/../images/./out");
        assert_eq!(as_created(&p), root.join("images/out"));
        std::os::unix::fs::symlink(root.join("images"), root.join("link")).expect("ln");
        assert_eq!(as_created(&root.join("link/new")), root.join("images/new"));
    }

    #[test]
    fn paths_inside_outside_and_missing() {
        let dir = tempfile::tempdir().expect("tmp");
        let root = dir.path().join("images");
        std::fs::create_dir_all(root.join("sub")).expect("mkdir");
        std::fs::write(root.join("sub/a.jpg"), b"x").expect("write");
        std::fs::write(dir.path().join("secret.jpg"), b"x").expect("write");
        let root = root.canonicalize().expect("canon");
        assert!(resolve(&root, "sub/a.jpg", "images folder").is_ok());
        assert!(resolve(&root, "./sub/../sub/a.jpg", "images folder").is_ok());
        assert!(matches!(
            resolve(&root, "/etc/passwd", "images folder"),
            Err(PathProblem::Invalid(_))
        ));
        assert!(matches!(
            resolve(&root, "../secret.jpg", "images folder"),
            Err(PathProblem::Invalid(_))
        ));
        assert!(matches!(
            resolve(&root, "sub/../../nothere.jpg", "images folder"),
            Err(PathProblem::Invalid(_))
        ));
        assert!(matches!(
            resolve(&root, "nothere.jpg", "images folder"),
            Err(PathProblem::Absent)
        ));
        assert!(matches!(
            resolve(&root, "sub", "images folder"),
            Err(PathProblem::Unusable(_))
        ));
        assert!(matches!(
            resolve(&root, "", "images folder"),
            Err(PathProblem::Invalid(_))
        ));
        std::os::unix::fs::symlink(dir.path().join("secret.jpg"), root.join("link.jpg"))
            .expect("symlink");
        assert!(matches!(
            resolve(&root, "link.jpg", "images folder"),
            Err(PathProblem::Invalid(_))
        ));
        std::os::unix::fs::symlink(root.join("sub/a.jpg"), root.join("inside.jpg"))
            .expect("symlink");
        assert!(resolve(&root, "inside.jpg", "images folder").is_ok());
    }

    #[test]
    fn what_is_opened_is_what_was_checked() {
        let dir = tempfile::tempdir().expect("tmp");
        let root = dir.path().join("images");
        std::fs::create_dir_all(root.join("sub")).expect("mkdir");
        std::fs::write(root.join("sub/a.jpg"), b"inside").expect("write");
        std::fs::write(dir.path().join("secret.jpg"), b"secret").expect("write");
        let root = root.canonicalize().expect("canon");
        let checked = resolve(&root, "sub/a.jpg", "images folder").expect("inside");
        assert!(open_checked(&root, &checked, "images folder").is_ok());
        // The file swapped for a symlink to a file outside, after the check.
        std::fs::remove_file(&checked).expect("rm");
        std::os::unix::fs::symlink(dir.path().join("secret.jpg"), &checked).expect("symlink");
        assert!(matches!(
            open_checked(&root, &checked, "images folder"),
            Err(PathProblem::Invalid(_))
        ));
        // Its folder swapped for a symlink to a folder outside.
        std::fs::remove_file(&checked).expect("rm");
        std::fs::remove_dir(root.join("sub")).expect("rmdir");
        std::fs::create_dir(dir.path().join("elsewhere")).expect("mkdir");
        std::fs::write(dir.path().join("elsewhere/a.jpg"), b"outside").expect("write");
        std::os::unix::fs::symlink(dir.path().join("elsewhere"), root.join("sub")).expect("ln");
        match open_checked(&root, &checked, "images folder") {
            Err(PathProblem::Invalid(d)) => assert!(d.contains("outside"), "{d}"),
            other => panic!("{other:?}"),
        }
        // A FIFO neither blocks nor is read.
        let fifo = root.join("fifo.jpg");
        let made = std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .expect("mkfifo");
        assert!(made.success());
        match open_checked(&root, &fifo, "images folder") {
            Err(PathProblem::Unusable(d)) => assert!(d.contains("not a regular file"), "{d}"),
            other => panic!("{other:?}"),
        }
    }
}
