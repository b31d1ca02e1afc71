//! The rule every command's output files follow, checked before any work is done: an output
//! is a new file, or — with `--overwrite` — a regular file that tpp replaces atomically
//! (`dataset::write_atomically`); never a folder, FIFO, device, socket or symbolic link; never one of the command's inputs or
//! a file inside an input folder; never the same file as another output of the same command.
//! This module checks; it writes nothing.

use std::path::{Path, PathBuf};

use anyhow::Result;

use crate::exit::UserError;

/// `path` as it will be written: its folder's real path (links resolved) and its name; `None`
/// when the folder does not exist.
fn resolved(path: &Path) -> Option<PathBuf> {
    let folder = dataset::folder_of(path).canonicalize().ok()?;
    Some(match path.file_name() {
        Some(name) => folder.join(name),
        None => folder,
    })
}

/// What kind of thing sits at `path`, when it is not a regular file tpp may replace.
fn not_a_file(path: &Path) -> Option<&'static str> {
    use std::os::unix::fs::FileTypeExt;
    let t = std::fs::symlink_metadata(path).ok()?.file_type();
    if t.is_file() {
        None
    } else if t.is_dir() {
        Some("a folder")
    } else if t.is_symlink() {
        Some("a symbolic link (give the file it points to)")
    } else if t.is_fifo() {
        Some("a FIFO")
    } else if t.is_block_device() || t.is_char_device() {
        Some("a device")
    } else {
        Some("not a regular file")
    }
}

/// What an output that already exists as a regular file gets: a file tpp did not write may
/// sit there (`--out my/captions.csv`), so replacing one takes the user's word for it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Existing {
    /// Refused, naming `--overwrite` (the default).
    Refuse,
    /// Replaced atomically (`--overwrite`).
    Replace,
}

impl Existing {
    /// From the command's `--overwrite` flag.
    pub(crate) fn from_flag(overwrite: bool) -> Self {
        if overwrite {
            Existing::Replace
        } else {
            Existing::Refuse
        }
    }
}

/// Checks `outputs` (flag, path) against the rule above, with `inputs` (what, path: a file or
/// folder the command reads); the first problem is a user error naming both paths.
pub(crate) fn check(
    outputs: &[(&str, &Path)],
    inputs: &[(&str, &Path)],
    existing: Existing,
) -> Result<()> {
    let inputs: Vec<(&str, &Path, PathBuf)> = inputs
        .iter()
        .filter_map(|&(what, p)| p.canonicalize().ok().map(|real| (what, p, real)))
        .collect();
    let mut seen: Vec<(&str, PathBuf)> = Vec::new();
    for &(flag, path) in outputs {
        let Some(real) = resolved(path) else {
            return Err(UserError(format!(
                "{flag} {}: folder {} does not exist",
                path.display(),
                dataset::folder_of(path).display()
            ))
            .into());
        };
        if let Some(kind) = not_a_file(path) {
            return Err(UserError(format!(
                "{flag} {} is {kind}: an output is a new or a regular file",
                path.display()
            ))
            .into());
        }
        for (what, given, input) in &inputs {
            if real == *input || real.starts_with(input) {
                return Err(UserError(format!(
                    "{flag} {} would write {} {} ({}): outputs never land on inputs",
                    path.display(),
                    if real == *input { "over" } else { "into" },
                    what,
                    given.display()
                ))
                .into());
            }
        }
        if existing == Existing::Refuse && std::fs::symlink_metadata(path).is_ok() {
            return Err(UserError(format!(
                "{flag} {} already exists: tpp replaces a file only with --overwrite",
                path.display()
            ))
            .into());
        }
        if let Some((other, _)) = seen.iter().find(|(_, p)| *p == real) {
            return Err(UserError(format!(
                "{flag} {} is also {other}: each output needs its own file",
                path.display()
            ))
            .into());
        }
        seen.push((flag, real));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_are_new_or_regular_files_apart_from_inputs_and_each_other() {
        let dir = tempfile::tempdir().expect("tmp");
        let d = dir.path();
        let run = d.join("run");
        std::fs::create_dir_all(&run).expect("mkdir");
        std::fs::write(run.join("ema.safetensors"), b"w").expect("write");
        std::fs::write(d.join("old.npz"), b"x").expect("write");
        let err = |outs: &[(&str, &Path)]| {
            check(outs, &[("the run folder", &run)], Existing::Replace)
                .expect_err("refused")
                .to_string()
        };
        let outs = [("--out", d.join("new.npz")), ("--png", d.join("old.npz"))];
        let outs: Vec<(&str, &Path)> = outs.iter().map(|(f, p)| (*f, p.as_path())).collect();
        assert!(check(&outs, &[], Existing::Replace).is_ok());
        // An existing file (maybe not tpp's) only with --overwrite; a new one either way.
        let e = check(&outs, &[], Existing::Refuse)
            .expect_err("refused")
            .to_string();
        assert!(
            e.contains("--png") && e.contains("already exists") && e.contains("--overwrite"),
            "{e}"
        );
        assert!(check(&outs[..1], &[], Existing::Refuse).is_ok());
        let e = err(&[("--gif", &run.join("ema.safetensors"))]);
        assert!(e.contains("into the run folder"), "{e}");
        let e = err(&[("--out", &run)]);
        assert!(e.contains("a folder"), "{e}");
        let e = err(&[("--out", &d.join("a.npz")), ("--bvh", &d.join("./a.npz"))]);
        assert!(e.contains("--bvh") && e.contains("is also --out"), "{e}");
        let e = err(&[("--out", Path::new("/dev/null"))]);
        assert!(e.contains("a device"), "{e}");
        let e = err(&[("--out", &d.join("no/such/x.npz"))]);
        assert!(e.contains("does not exist"), "{e}");
        std::os::unix::fs::symlink(d.join("old.npz"), d.join("link.npz")).expect("ln");
        let e = err(&[("--out", &d.join("link.npz"))]);
        assert!(e.contains("symbolic link"), "{e}");
        // Through a link to the run folder: still the run folder.
        std::os::unix::fs::symlink(&run, d.join("alias")).expect("ln");
        let e = err(&[("--png", &d.join("alias/loss.png"))]);
        assert!(e.contains("into the run folder"), "{e}");
    }
}
