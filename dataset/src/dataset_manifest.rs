//! `dataset.json`: a dataset merged from the parts of a partitioned build. It references (or, after
//! `--move`, holds) every part's shards; and [`resolve`] turns any dataset path — one shard, a
//! build output folder or a merged dataset — into the list of its shard files.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::Error;
use crate::manifest::{
    BuildManifest, Counts, FileInfo, Part, ToolInfo, read_json, read_manifest, write_json,
};

/// Version of the `dataset.json` layout.
pub const DATASET_FORMAT_VERSION: u32 = 1;

/// One part of a merged dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartEntry {
    /// Which part.
    pub part: Part,
    /// The part's output folder, relative to the dataset folder.
    pub path: String,
    /// The part's counts.
    pub counts: Counts,
}

/// The merged dataset's manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetManifest {
    /// [`DATASET_FORMAT_VERSION`].
    pub format_version: u32,
    /// Shard schema version.
    pub schema_version: u32,
    /// The tool.
    pub tool: ToolInfo,
    /// The parts' common fingerprint (without the part index).
    pub fingerprint: serde_json::Value,
    /// The models and settings (from part 0; all parts agree, as their fingerprints do).
    pub models: serde_json::Value,
    /// The settings.
    pub config: serde_json::Value,
    /// The parts, in index order.
    pub parts: Vec<PartEntry>,
    /// Summed counts.
    pub counts: Counts,
    /// Every shard, part by part; paths relative to the dataset folder.
    pub shards: Vec<FileInfo>,
    /// Every part's rejected rows; paths relative to the dataset folder.
    pub rejected: Vec<FileInfo>,
}

/// Writes `dataset.json` into `out` atomically.
pub fn write_dataset_manifest(out: &Path, m: &DatasetManifest) -> Result<(), Error> {
    write_json(&out.join("dataset.json"), m, "dataset manifest")
}

/// Reads `dataset.json` from `out`.
pub fn read_dataset_manifest(out: &Path) -> Result<DatasetManifest, Error> {
    let path = out.join("dataset.json");
    let m: DatasetManifest = read_json(&path, "dataset manifest")?;
    let listed = m.shards.iter().chain(&m.rejected).map(|f| f.path.as_str());
    crate::manifest::check_listed(out, &path, listed, crate::manifest::Listed::Relative)?;
    Ok(m)
}

/// What a dataset path turned out to be.
#[derive(Debug, Clone, PartialEq)]
pub enum Dataset {
    /// A single shard file, without a manifest.
    Shard(PathBuf),
    /// A `tpp build` output folder.
    Build(PathBuf, Box<BuildManifest>),
    /// A merged dataset folder.
    Merged(PathBuf, Box<DatasetManifest>),
    /// Parquet files as people keep them: a plain folder of `.parquet` files (no manifest), or
    /// a glob pattern; what was given, and the files in name order.
    Files(PathBuf, Vec<PathBuf>),
}

impl Dataset {
    /// The shard files with what the manifest says of them (`None` for a bare shard).
    pub fn shards(&self) -> Vec<(PathBuf, Option<FileInfo>)> {
        match self {
            Dataset::Shard(p) => vec![(p.clone(), None)],
            Dataset::Files(_, files) => files.iter().map(|p| (p.clone(), None)).collect(),
            Dataset::Build(dir, m) => m
                .shards
                .iter()
                .map(|s| (dir.join(&s.path), Some(s.clone())))
                .collect(),
            Dataset::Merged(dir, m) => m
                .shards
                .iter()
                .map(|s| (dir.join(&s.path), Some(s.clone())))
                .collect(),
        }
    }

    /// The rejected-rows files with their manifest entries.
    pub fn rejected(&self) -> Vec<(PathBuf, FileInfo)> {
        match self {
            Dataset::Shard(_) | Dataset::Files(..) => vec![],
            Dataset::Build(dir, m) => vec![(dir.join(&m.rejected.path), m.rejected.clone())],
            Dataset::Merged(dir, m) => m
                .rejected
                .iter()
                .map(|r| (dir.join(&r.path), r.clone()))
                .collect(),
        }
    }
}

impl Dataset {
    /// Whether it was made with a synthetic demo model (its manifest says so, or a model
    /// manifest it records is marked `synthetic`); unknown for a lone shard (false).
    pub fn demo_models(&self) -> bool {
        let synthetic = |models: &serde_json::Value| {
            ["detector", "lifter"]
                .iter()
                .any(|m| models[m]["manifest"]["synthetic"] == true)
        };
        match self {
            Dataset::Shard(_) | Dataset::Files(..) => false,
            Dataset::Build(_, m) => m.demo_models || synthetic(&m.models),
            Dataset::Merged(_, m) => synthetic(&m.models),
        }
    }
}

/// Whether a path is meant as a glob pattern (as [`resolve`] takes it).
pub fn is_pattern(path: &Path) -> bool {
    path.to_string_lossy().contains(['*', '?', '['])
}

/// Opens a shard, a build folder (`manifest.json`), a merged dataset (`dataset.json`), a plain
/// folder of `.parquet` files, or a glob pattern of files (`shards/*.parquet`).
pub fn resolve(path: &Path) -> Result<Dataset, Error> {
    let invalid = |detail: String| Error::Invalid {
        path: path.to_path_buf(),
        detail,
    };
    if std::fs::symlink_metadata(path).is_err() && is_pattern(path) {
        let files = expand_pattern(path).map_err(invalid)?;
        if files.is_empty() {
            return Err(invalid("the pattern matches no file".into()));
        }
        return Ok(Dataset::Files(path.to_path_buf(), files));
    }
    if std::fs::symlink_metadata(path).is_err() {
        return Err(invalid("no such file or folder".into()));
    }
    // Motion data where pose data is expected: said so, not a parse error of its manifest.
    let motions = || {
        invalid(
            "is motion data (a `tpp motion import` output or motion shard), which trains stage 2 \
             (`tpp train motion --data MOTIONS --init RUN`); stage 1 takes pose shards (`tpp build`)"
                .into(),
        )
    };
    if crate::motion::is_motion_data(path) {
        return Err(motions());
    }
    if path.is_file() {
        return Ok(Dataset::Shard(path.to_path_buf()));
    }
    if path.join("dataset.json").is_file() {
        return Ok(Dataset::Merged(
            path.to_path_buf(),
            Box::new(read_dataset_manifest(path)?),
        ));
    }
    if path.join("manifest.json").is_file() {
        return Ok(Dataset::Build(
            path.to_path_buf(),
            Box::new(read_manifest(path)?),
        ));
    }
    let mut files = Vec::new();
    parquet_files(path, 0, &mut files).map_err(|e| invalid(format!("cannot list {e}")))?;
    if files.is_empty() {
        return Err(invalid(
            "not a shard, a build output (manifest.json), a merged dataset (dataset.json) or a folder of .parquet files"
                .into(),
        ));
    }
    Ok(Dataset::Files(path.to_path_buf(), files))
}

/// How deep [`parquet_files`] (and a `**` pattern) looks below the folder it is given.
const MAX_DEPTH: usize = 16;

/// The files a glob pattern matches, sorted. The walk starts at the pattern's literal
/// folder, goes only as deep as the pattern does (16 levels for `**`) and does not follow
/// links to folders, so that a link loop cannot make it run for ever (the glob crate's own
/// walk follows them: two links to `..` took minutes); links to files match as files.
fn expand_pattern(path: &Path) -> Result<Vec<PathBuf>, String> {
    let text = path.to_string_lossy();
    let pattern =
        glob::Pattern::new(&text).map_err(|e| format!("not a valid glob pattern ({e})"))?;
    let parts: Vec<&std::ffi::OsStr> = path.iter().collect();
    let literal = parts
        .iter()
        .take_while(|c| !is_pattern(Path::new(c)))
        .count();
    // Empty for a pattern of bare names: read as `.`, joined as the pattern spells them.
    let base: PathBuf = parts[..literal].iter().collect();
    let deep = parts[literal..]
        .iter()
        .any(|c| c.to_string_lossy().contains("**"));
    let levels = if deep {
        MAX_DEPTH
    } else {
        parts.len() - literal
    };
    let options = glob::MatchOptions {
        require_literal_separator: true,
        ..glob::MatchOptions::new()
    };
    let mut files = Vec::new();
    let mut stack = vec![(base, 1)];
    while let Some((dir, level)) = stack.pop() {
        let listed = match dir.as_os_str().is_empty() {
            true => std::fs::read_dir("."),
            false => std::fs::read_dir(&dir),
        };
        let Ok(entries) = listed else {
            continue;
        };
        for e in entries.filter_map(Result::ok) {
            let p = dir.join(e.file_name());
            let is_dir = e.file_type().is_ok_and(|t| t.is_dir());
            if is_dir && level < levels {
                stack.push((p, level + 1));
            } else if !is_dir && p.is_file() && pattern.matches_path_with(&p, options) {
                files.push(p);
            }
        }
    }
    files.sort();
    Ok(files)
}

/// The `.parquet` files under `dir`, as pyarrow's and DuckDB's dataset readers find them:
/// in subfolders too, sorted by path within each folder (files before subfolders), names
/// starting with `.` or `_` ignored (pyarrow's default), symbolic links to folders not
/// followed (no loops). A subfolder that is a build output (`manifest.json`) gives its
/// `shards/` only, not its `rejected.parquet`.
fn parquet_files(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<(), String> {
    let mut entries: Vec<std::fs::DirEntry> = std::fs::read_dir(dir)
        .map_err(|e| format!("{} ({e})", dir.display()))?
        .filter_map(Result::ok)
        .filter(|e| !e.file_name().to_string_lossy().starts_with(['.', '_']))
        .collect();
    entries.sort_by_key(|e| e.file_name());
    let mut folders = Vec::new();
    for e in entries {
        let p = e.path();
        let is_dir = e.file_type().map(|t| t.is_dir()).unwrap_or(false);
        if is_dir {
            folders.push(p);
        } else if p.is_file() && p.extension().is_some_and(|x| x == "parquet") {
            out.push(p);
        }
    }
    if depth >= MAX_DEPTH {
        return Ok(());
    }
    for f in folders {
        if f.join("manifest.json").is_file() {
            let shards = f.join("shards");
            if shards.is_dir() {
                parquet_files(&shards, depth + 2, out)?;
            }
            continue;
        }
        parquet_files(&f, depth + 1, out)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pattern_matches_as_glob_does_without_following_folder_links() {
        let d = tempfile::tempdir().expect("tmp");
        let root = d.path();
        for rel in [
            "a.parquet",
            "x/b.parquet",
            "x/y/c.parquet",
            "x/notes.txt",
            "z/d.parquet",
        ] {
            let p = root.join(rel);
            std::fs::create_dir_all(p.parent().expect("parent")).expect("mkdir");
            std::fs::write(&p, b"x").expect("write");
        }
        // Two links to `..` and one to `.`: glob's walk of `**` took minutes on these.
        for (link, to) in [("x/l1", ".."), ("x/l2", ".."), ("x/y/l3", ".")] {
            std::os::unix::fs::symlink(to, root.join(link)).expect("link");
        }
        std::os::unix::fs::symlink(root.join("z/d.parquet"), root.join("x/e.parquet"))
            .expect("link");
        let names = |pattern: &str| -> Vec<String> {
            expand_pattern(&root.join(pattern))
                .expect("pattern")
                .iter()
                .map(|p| p.strip_prefix(root).expect("inside").display().to_string())
                .collect()
        };
        assert_eq!(
            names("**/*.parquet"),
            [
                "a.parquet",
                "x/b.parquet",
                "x/e.parquet",
                "x/y/c.parquet",
                "z/d.parquet"
            ]
        );
        assert_eq!(
            names("*/*.parquet"),
            ["x/b.parquet", "x/e.parquet", "z/d.parquet"]
        );
        assert_eq!(names("x/*/c.parquet"), ["x/y/c.parquet"]);
        assert!(names("*.txt").is_empty());
        assert!(expand_pattern(Path::new("[")).is_err());
    }

    #[test]
    fn a_plain_folder_gives_its_parquet_files_in_subfolders_as_pyarrow_finds_them() {
        let d = tempfile::tempdir().expect("tmp");
        let root = d.path();
        let touch = |rel: &str| {
            let p = root.join(rel);
            std::fs::create_dir_all(p.parent().expect("parent")).expect("mkdir");
            std::fs::write(&p, b"x").expect("write");
        };
        for rel in [
            "b.parquet",
            "a.parquet",
            "notes.txt",
            ".hidden.parquet",
            "_SUCCESS.parquet",
            "z/inner.parquet",
            "m/deeper/x.parquet",
            ".tpp/lock.parquet",
            "_tmp/part.parquet",
            // A build output copied in: its shards, not its rejected rows.
            "copied/manifest.json",
            "copied/shards/shard-00001.parquet",
            "copied/shards/shard-00000.parquet",
            "copied/rejected.parquet",
        ] {
            touch(rel);
        }
        // A link back up would loop: links to folders are not followed.
        std::os::unix::fs::symlink(root, root.join("loop")).expect("symlink");
        let Dataset::Files(_, files) = resolve(root).expect("resolves") else {
            panic!("a plain folder is a set of files");
        };
        let rel: Vec<String> = files
            .iter()
            .map(|p| {
                p.strip_prefix(root)
                    .expect("under root")
                    .display()
                    .to_string()
            })
            .collect();
        assert_eq!(
            rel,
            [
                "a.parquet",
                "b.parquet",
                "copied/shards/shard-00000.parquet",
                "copied/shards/shard-00001.parquet",
                "m/deeper/x.parquet",
                "z/inner.parquet",
            ]
        );
    }
}
