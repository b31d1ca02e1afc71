//! `manifest.json`: what a build produced, from what, with which settings. Written last, through
//! a temporary name: its presence marks the output complete.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::Error;
use crate::writer::write_atomically;

/// Version of the manifest layout.
pub const MANIFEST_FORMAT_VERSION: u32 = 1;

/// A file the build wrote.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileInfo {
    /// Path relative to the output folder.
    pub path: String,
    /// Rows in the file.
    pub rows: u64,
    /// Size in bytes.
    pub bytes: u64,
    /// sha256 of the bytes, lower-case hex.
    pub sha256: String,
}

impl FileInfo {
    /// What a manifest records of `bytes`, written at `path` with `rows` rows.
    pub fn of(path: String, rows: u64, bytes: &[u8]) -> Self {
        use sha2::{Digest, Sha256};
        Self {
            path,
            rows,
            bytes: bytes.len() as u64,
            sha256: crate::writer::hex(&Sha256::digest(bytes)),
        }
    }
}

/// Row counts of a build.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    /// CSV records read (the header not counted).
    pub rows_read: u64,
    /// Rows that became samples.
    pub accepted: u64,
    /// Rows that did not.
    pub rejected: u64,
    /// Rejected rows by reason code.
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// CSV records that belong to other parts of a partitioned build (not processed here).
    #[serde(default)]
    pub rows_in_other_parts: u64,
}

/// One part of a build split across nodes: rows whose key hashes to `index` (of `count`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Part {
    /// 0-based part index.
    pub index: u32,
    /// Number of parts.
    pub count: u32,
}

impl Part {
    /// The whole build, not split.
    pub const WHOLE: Part = Part { index: 0, count: 1 };

    /// Whether `key` belongs to this part: the first 8 bytes of sha256(key), read as a
    /// big-endian integer, modulo `count`.
    pub fn contains(&self, key: &str) -> bool {
        self.count <= 1 || part_of(key, self.count) == self.index
    }
}

/// The part (of `count`) that `key` belongs to; see [`Part::contains`].
pub fn part_of(key: &str, count: u32) -> u32 {
    use sha2::{Digest, Sha256};
    let d = Sha256::digest(key.as_bytes());
    let mut b = [0u8; 8];
    b.copy_from_slice(&d[..8]);
    (u64::from_be_bytes(b) % count.max(1) as u64) as u32
}

impl std::fmt::Display for Part {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// The tool that wrote the output.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ToolInfo {
    /// Always "tpp".
    pub name: String,
    /// The crate version.
    pub version: String,
}

/// The whole manifest. `models`, `config` and `inputs` are opaque JSON to this crate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BuildManifest {
    /// [`MANIFEST_FORMAT_VERSION`].
    pub format_version: u32,
    /// Shard schema version.
    pub schema_version: u32,
    /// The tool.
    pub tool: ToolInfo,
    /// Everything that determines the output (inputs' hashes, models' hashes, settings, part):
    /// a re-run with a different fingerprint on the same folder is refused.
    pub fingerprint: serde_json::Value,
    /// Which part of a partitioned build this is (`index` of `count`); 0 of 1 when not split.
    pub part: Part,
    /// Where the rows came from.
    pub inputs: serde_json::Value,
    /// The models (paths, hashes, manifests).
    pub models: serde_json::Value,
    /// Every setting that shapes the output (thresholds, sizes).
    pub config: serde_json::Value,
    /// Row counts.
    pub counts: Counts,
    /// The shards, in row order.
    pub shards: Vec<FileInfo>,
    /// The rejected-rows file.
    pub rejected: FileInfo,
    /// Facts of this run only (start, end, host, threads, throughput): never inside the shards.
    pub run: serde_json::Value,
    /// Made with a synthetic demo model (it detects red regions, not people): not a dataset.
    #[serde(default)]
    pub demo_models: bool,
}

/// Writes `value` as pretty JSON to `path` atomically; `what` names the file in errors
/// ("manifest", "checkpoint", "run file").
pub fn write_json<T: Serialize>(path: &Path, value: &T, what: &'static str) -> Result<(), Error> {
    let mut text = serde_json::to_vec_pretty(value).map_err(|source| Error::Json {
        op: crate::JsonOp::Serialise,
        what,
        path: path.to_path_buf(),
        source,
    })?;
    text.push(b'\n');
    write_atomically(path, &text)
}

/// The largest JSON file read (a manifest of 35M rows in 10k-row shards is under 2 MB).
pub const MAX_JSON_BYTES: u64 = 256 << 20;

/// Reads a whole regular file of at most `max_bytes`. A FIFO or device is refused without
/// blocking (`O_NONBLOCK` on open) and without reading it; a larger file, before reading it.
pub fn read_regular(path: &Path, max_bytes: u64) -> Result<Vec<u8>, Error> {
    read_opened(path, max_bytes, libc::O_NONBLOCK | libc::O_CLOEXEC)
}

/// [`read_regular`] for a file tpp wrote under its own name inside its own output (a run's
/// `metrics.jsonl`, a build's checkpoint): a symbolic link there is refused, not followed.
pub fn read_own(path: &Path, max_bytes: u64) -> Result<Vec<u8>, Error> {
    read_opened(
        path,
        max_bytes,
        libc::O_NONBLOCK | libc::O_CLOEXEC | libc::O_NOFOLLOW,
    )
}

fn read_opened(path: &Path, max_bytes: u64, flags: i32) -> Result<Vec<u8>, Error> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let io = |op| {
        move |source| Error::Io {
            op,
            path: path.to_path_buf(),
            source,
        }
    };
    let mut f = match std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(flags)
        .open(path)
    {
        Ok(f) => f,
        Err(e) if e.raw_os_error() == Some(libc::ELOOP) => {
            return Err(Error::Invalid {
                path: path.to_path_buf(),
                detail: "is a symbolic link where tpp wrote a regular file; it is not followed"
                    .into(),
            });
        }
        Err(e) => return Err(io("read")(e)),
    };
    let meta = f.metadata().map_err(io("read"))?;
    let invalid = |detail: String| Error::Invalid {
        path: path.to_path_buf(),
        detail,
    };
    if !meta.is_file() {
        let kind = if meta.is_dir() {
            "a folder"
        } else {
            "a pipe, socket or device"
        };
        return Err(invalid(format!("is {kind}, not a regular file")));
    }
    if meta.len() > max_bytes {
        return Err(invalid(format!(
            "is {} bytes, more than the {max_bytes} this file may have",
            meta.len()
        )));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    f.by_ref()
        .take(max_bytes + 1)
        .read_to_end(&mut bytes)
        .map_err(io("read"))?;
    if bytes.len() as u64 > max_bytes {
        return Err(invalid(format!(
            "grew past {max_bytes} bytes while it was read"
        )));
    }
    Ok(bytes)
}

/// `v` as a JSON value with every f32 written as its shortest decimal: serde_json's `to_value`
/// widens an f32 to the nearest f64 (0.6 becomes 0.6000000238418579), its `to_string` does not.
pub fn json_value<T: serde::Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_string(v)
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(serde_json::Value::Null)
}

/// Rewrites every number that is exactly an f32 as that f32's shortest decimal, so that values
/// written through `to_value` (by earlier versions) compare equal to [`json_value`]'s.
pub fn tidy_floats(v: &mut serde_json::Value) {
    use serde_json::Value;
    match v {
        Value::Number(n) if n.is_f64() => {
            if let Some(x) = n.as_f64() {
                let f = x as f32;
                if f.is_finite()
                    && f as f64 == x
                    && let Ok(short) = f.to_string().parse::<f64>()
                    && let Some(m) = serde_json::Number::from_f64(short)
                {
                    *n = m;
                }
            }
        }
        Value::Array(a) => a.iter_mut().for_each(tidy_floats),
        Value::Object(o) => o.values_mut().for_each(tidy_floats),
        _ => {}
    }
}

/// Reads JSON from `path`; `what` names the file in errors.
pub fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    what: &'static str,
) -> Result<T, Error> {
    parse_json(path, what, &read_regular(path, MAX_JSON_BYTES)?)
}

/// [`read_json`] for a JSON file tpp wrote under its own name in its own output
/// ([`read_own`]: a symbolic link there is refused, not followed).
pub fn read_own_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    what: &'static str,
) -> Result<T, Error> {
    parse_json(path, what, &read_own(path, MAX_JSON_BYTES)?)
}

fn parse_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    what: &'static str,
    text: &[u8],
) -> Result<T, Error> {
    serde_json::from_slice(text).map_err(|source| Error::Json {
        op: crate::JsonOp::Parse,
        what,
        path: path.to_path_buf(),
        source,
    })
}

/// Writes `manifest.json` into `out` atomically.
pub fn write_manifest(out: &Path, m: &BuildManifest) -> Result<(), Error> {
    write_json(&out.join("manifest.json"), m, "manifest")
}

/// Reads `manifest.json` from `out`.
pub fn read_manifest(out: &Path) -> Result<BuildManifest, Error> {
    let path = out.join("manifest.json");
    let m: BuildManifest = read_json(&path, "manifest")?;
    let listed = m.shards.iter().chain(std::iter::once(&m.rejected));
    check_listed(out, &path, listed.map(|f| f.path.as_str()), Listed::Inside)?;
    Ok(m)
}

/// Where the files a manifest lists may be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Listed {
    /// Inside the manifest's folder (a build's, an import's): relative, no `..` out of it, no
    /// link out of it.
    Inside,
    /// Relative to the manifest's folder, anywhere (a merge without `--move` lists its parts'
    /// files as `../part/shards/...`); never absolute.
    Relative,
}

/// Checks the files a manifest at `manifest` in `dir` lists (`rels`), before any is opened: as
/// `within` allows, and each one that is there a regular file (a FIFO listed as a shard would
/// block its reader). A listed file that is missing is left to the reader to report.
pub(crate) fn check_listed<'a>(
    dir: &Path,
    manifest: &Path,
    rels: impl IntoIterator<Item = &'a str>,
    within: Listed,
) -> Result<(), Error> {
    let bad = |rel: &str, detail: &str| Error::Invalid {
        path: manifest.to_path_buf(),
        detail: format!("lists `{rel}`, which tpp does not read: {detail}"),
    };
    let root = match within {
        Listed::Inside => Some(dir.canonicalize().map_err(|source| Error::Io {
            op: "resolve",
            path: dir.to_path_buf(),
            source,
        })?),
        Listed::Relative => None,
    };
    for rel in rels {
        match &root {
            Some(root) => match crate::paths::resolve(root, rel, "folder of its manifest") {
                Ok(_) | Err(crate::paths::PathProblem::Absent) => {}
                Err(p) => return Err(bad(rel, p.detail())),
            },
            None => {
                if rel.is_empty() || Path::new(rel).is_absolute() {
                    return Err(bad(rel, "an empty or absolute path"));
                }
                if let Ok(m) = std::fs::metadata(dir.join(rel))
                    && !m.is_file()
                {
                    return Err(bad(rel, "not a regular file"));
                }
            }
        }
    }
    Ok(())
}

/// A 128-bit digest of a key (the first half of its sha256), for sets of seen keys.
pub fn key_hash(key: &str) -> u128 {
    use sha2::{Digest, Sha256};
    let d = Sha256::digest(key.as_bytes());
    let mut b = [0u8; 16];
    b.copy_from_slice(&d[..16]);
    u128::from_le_bytes(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The documented hash, against values computed with Python's hashlib:
    /// `int.from_bytes(sha256(key)[:8], "big") % n`.
    #[test]
    fn f32_values_are_written_and_compared_without_float_noise() {
        #[derive(serde::Serialize)]
        struct S {
            score: f32,
            exact: f64,
        }
        let v = json_value(&S {
            score: 0.6,
            exact: 0.1,
        });
        assert_eq!(v.to_string(), r#"{"exact":0.1,"score":0.6}"#);
        let mut old = serde_json::to_value(S {
            score: 0.6,
            exact: 0.1,
        })
        .expect("value");
        assert_eq!(old["score"].to_string(), "0.6000000238418579");
        tidy_floats(&mut old);
        assert_eq!(old, v);
    }

    #[test]
    fn part_hash_is_the_documented_one() {
        let cases: [(&str, [u32; 4]); 4] = [
            ("person-00.png", [0, 1, 2, 102]),
            ("a", [0, 1, 4, 250]),
            ("ünï", [1, 2, 3, 567]),
            ("", [0, 1, 1, 652]),
        ];
        for (key, want) in cases {
            let got: Vec<u32> = [2, 3, 7, 1000].iter().map(|&n| part_of(key, n)).collect();
            assert_eq!(got, want, "{key:?}");
        }
        let n = 5;
        let counts = (0..5000).fold([0u32; 5], |mut c, i| {
            c[part_of(&format!("key-{i}"), n) as usize] += 1;
            c
        });
        assert!(
            counts.iter().all(|&c| (900..1100).contains(&c)),
            "{counts:?}"
        );
        assert!(Part::WHOLE.contains("anything"));
    }
}
