//! Image paths from the CSV: never absolute, never outside the images folder, symlinks included.

use std::path::{Component, Path, PathBuf};

/// Why a path was not accepted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PathProblem {
    /// Absolute, empty, or escaping the images folder.
    Invalid(String),
    /// Inside the folder, but no such file.
    Missing(String),
}

/// Resolves `rel` under `root` (already canonical). The file is not opened.
pub fn resolve(root: &Path, rel: &str) -> Result<PathBuf, PathProblem> {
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
                    return Err(PathProblem::Invalid(
                        "path escapes the images folder".into(),
                    ));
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
                Err(PathProblem::Missing("not a regular file".into()))
            }
        }
        Ok(real) => Err(PathProblem::Invalid(format!(
            "resolves outside the images folder (to {})",
            real.display()
        ))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            Err(PathProblem::Missing("no such file".into()))
        }
        Err(e) => Err(PathProblem::Missing(format!("cannot resolve: {e}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_inside_outside_and_missing() {
        let dir = tempfile::tempdir().expect("tmp");
        let root = dir.path().join("images");
        std::fs::create_dir_all(root.join("sub")).expect("mkdir");
        std::fs::write(root.join("sub/a.jpg"), b"x").expect("write");
        std::fs::write(dir.path().join("secret.jpg"), b"x").expect("write");
        let root = root.canonicalize().expect("canon");
        assert!(resolve(&root, "sub/a.jpg").is_ok());
        assert!(resolve(&root, "./sub/../sub/a.jpg").is_ok());
        assert!(matches!(
            resolve(&root, "/etc/passwd"),
            Err(PathProblem::Invalid(_))
        ));
        assert!(matches!(
            resolve(&root, "../secret.jpg"),
            Err(PathProblem::Invalid(_))
        ));
        assert!(matches!(
            resolve(&root, "sub/../../nothere.jpg"),
            Err(PathProblem::Invalid(_))
        ));
        assert!(matches!(
            resolve(&root, "nothere.jpg"),
            Err(PathProblem::Missing(_))
        ));
        assert!(matches!(
            resolve(&root, "sub"),
            Err(PathProblem::Missing(_))
        ));
        assert!(matches!(resolve(&root, ""), Err(PathProblem::Invalid(_))));
        std::os::unix::fs::symlink(dir.path().join("secret.jpg"), root.join("link.jpg"))
            .expect("symlink");
        assert!(matches!(
            resolve(&root, "link.jpg"),
            Err(PathProblem::Invalid(_))
        ));
        std::os::unix::fs::symlink(root.join("sub/a.jpg"), root.join("inside.jpg"))
            .expect("symlink");
        assert!(resolve(&root, "inside.jpg").is_ok());
    }
}
