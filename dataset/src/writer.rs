//! Writers. Every file is written under a temporary name, fsynced, then renamed, so a file under
//! its final name is always complete; and nothing time- or run-dependent goes inside a Parquet
//! file, so the same rows give the same bytes.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, FixedSizeListArray, Float32Array, Int32Array, Int64Array, RecordBatch, StringArray,
};
use arrow::datatypes::{DataType, Field};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use sha2::{Digest, Sha256};

use crate::manifest::FileInfo;
use crate::schema::{PoseRecord, RejectRecord, rejected_schema, schema_doc, shard_schema};
use crate::{Error, SCHEMA_VERSION};

/// How shards are cut and encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ShardConfig {
    /// Rows per shard (the last one may hold fewer).
    pub rows_per_shard: usize,
    /// zstd compression level.
    pub zstd_level: i32,
}

impl ShardConfig {
    /// Default rows per shard.
    pub const ROWS_PER_SHARD: usize = 10_000;
    /// Default zstd level.
    pub const ZSTD_LEVEL: i32 = 3;
}

impl Default for ShardConfig {
    fn default() -> Self {
        Self {
            rows_per_shard: Self::ROWS_PER_SHARD,
            zstd_level: Self::ZSTD_LEVEL,
        }
    }
}

/// Rows buffered before `rejected.parquet` gets another record batch.
const REJECT_BATCH: usize = 8192;

fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

fn tmp_name(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

/// Creates the temporary file `tmp` for writing, exclusively: whatever already sits at that
/// name (a stale one of tpp's from a killed run, or a link or FIFO put there) is unlinked, not
/// followed or waited on, and the new file is created with `O_EXCL | O_NOFOLLOW`, so that the
/// bytes written go into a file this call made. A folder there is an error.
pub fn create_temporary(tmp: &Path) -> Result<File, Error> {
    use std::os::unix::fs::OpenOptionsExt;
    match fs::symlink_metadata(tmp) {
        Ok(m) if m.is_dir() => {
            return Err(Error::Invalid {
                path: tmp.to_path_buf(),
                detail: "a folder sits at the temporary file's name".into(),
            });
        }
        Ok(_) => fs::remove_file(tmp).map_err(io("remove the stale", tmp))?,
        Err(_) => {}
    }
    fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .open(tmp)
        .map_err(io("create", tmp))
}

/// The folder a file is in; `.` for a bare file name (whose `parent()` is the empty path).
pub fn folder_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Why `out`, given as an output folder (`--out` of build, import or training), cannot be
/// one, in the words every command says it in: it is there and is a file, or not a folder (a
/// device, a FIFO, a socket). `None` when it is a folder or is not there (the command creates
/// it). Every command asks this before it writes, so that such an `--out` is a user error
/// (exit 1), never an I/O failure.
pub fn not_a_folder(out: &Path) -> Option<String> {
    let kind = match fs::metadata(out) {
        Ok(m) if m.is_file() => "a file",
        Ok(m) if !m.is_dir() => "not a folder",
        _ => return None,
    };
    Some(format!(
        "--out {} is {kind}; give a folder (it is created if missing)",
        out.display()
    ))
}

/// Makes a rename in `dir` durable.
fn sync_dir(dir: &Path) -> Result<(), Error> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io("fsync directory", dir))
}

/// Writes `bytes` to `path` through a temporary file: write, fsync, rename, fsync the folder.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    let tmp = tmp_name(path);
    let mut f = create_temporary(&tmp)?;
    f.write_all(bytes).map_err(io("write", &tmp))?;
    f.sync_all().map_err(io("fsync", &tmp))?;
    drop(f);
    fs::rename(&tmp, path).map_err(io("rename into place", path))?;
    sync_dir(folder_of(path))
}

fn properties(
    level: i32,
    metadata: &[(String, String)],
) -> Result<WriterProperties, parquet::errors::ParquetError> {
    let mut kv = vec![
        KeyValue::new("tpp.schema_version".to_string(), SCHEMA_VERSION.to_string()),
        KeyValue::new("tpp.schema".to_string(), schema_doc()),
    ];
    kv.extend(
        metadata
            .iter()
            .map(|(k, v)| KeyValue::new(k.clone(), v.clone())),
    );
    Ok(WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(level)?))
        .set_key_value_metadata(Some(kv))
        .build())
}

fn fixed_list<const N: usize>(
    rows: impl Iterator<Item = [f32; N]>,
) -> Result<ArrayRef, arrow::error::ArrowError> {
    let values: Vec<f32> = rows.flatten().collect();
    let field = Arc::new(Field::new("item", DataType::Float32, false));
    Ok(Arc::new(FixedSizeListArray::try_new(
        field,
        N as i32,
        Arc::new(Float32Array::from(values)),
        None,
    )?))
}

/// The record batch of a shard.
pub(crate) fn shard_batch(rows: &[PoseRecord]) -> Result<RecordBatch, arrow::error::ArrowError> {
    let s = |f: fn(&PoseRecord) -> &str| {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f))) as ArrayRef
    };
    let columns: Vec<ArrayRef> = vec![
        s(|r| &r.key),
        s(|r| &r.caption),
        s(|r| &r.image),
        fixed_list(rows.iter().map(|r| r.pose))?,
        fixed_list(rows.iter().map(|r| r.betas))?,
        fixed_list(rows.iter().map(|r| r.camera))?,
        fixed_list(rows.iter().map(|r| r.bbox))?,
        fixed_list(rows.iter().map(|r| r.keypoints))?,
        Arc::new(Float32Array::from_iter_values(
            rows.iter().map(|r| r.det_score),
        )),
        Arc::new(Int32Array::from_iter_values(rows.iter().map(|r| r.width))),
        Arc::new(Int32Array::from_iter_values(rows.iter().map(|r| r.height))),
    ];
    RecordBatch::try_new(Arc::new(shard_schema()), columns)
}

/// Encodes rows as one complete Parquet shard in memory.
pub fn encode_shard(
    rows: &[PoseRecord],
    level: i32,
    metadata: &[(String, String)],
) -> Result<Vec<u8>, Error> {
    let path = PathBuf::from("<shard>");
    let pq = |op| {
        let path = path.clone();
        move |source| Error::Parquet { op, path, source }
    };
    let batch = shard_batch(rows).map_err(|source| Error::Arrow {
        path: path.clone(),
        source,
    })?;
    let mut buf = Vec::new();
    let props = properties(level, metadata).map_err(pq("configure"))?;
    let mut w = ArrowWriter::try_new(&mut buf, batch.schema(), Some(props)).map_err(pq("start"))?;
    w.write(&batch).map_err(pq("encode"))?;
    w.close().map_err(pq("finish"))?;
    Ok(buf)
}

/// Cuts accepted rows into shards `shard-00000.parquet`, ... in `dir`, in the order pushed.
#[derive(Debug)]
pub struct ShardWriter {
    dir: PathBuf,
    prefix: PathBuf,
    cfg: ShardConfig,
    metadata: Vec<(String, String)>,
    buf: Vec<PoseRecord>,
    next: usize,
    written: Vec<FileInfo>,
}

impl ShardWriter {
    /// A writer into `out/shards`; file paths in the returned infos are relative to `out`.
    /// `metadata` goes into every shard's key-value metadata; keep it free of timestamps.
    pub fn new(
        out: &Path,
        cfg: ShardConfig,
        metadata: Vec<(String, String)>,
    ) -> Result<Self, Error> {
        Self::resume(out, cfg, metadata, Vec::new())
    }

    /// A writer that continues after the shards in `written` (from a checkpoint).
    pub fn resume(
        out: &Path,
        cfg: ShardConfig,
        metadata: Vec<(String, String)>,
        written: Vec<FileInfo>,
    ) -> Result<Self, Error> {
        // `shards` is tpp's name: a link or file planted there is refused, not written through.
        let dir = crate::own::subfolder(out, "shards")?;
        Ok(Self {
            dir,
            prefix: PathBuf::from("shards"),
            cfg,
            metadata,
            buf: Vec::new(),
            next: written.len(),
            written,
        })
    }

    /// The final path of shard `index`, relative to the output folder.
    pub fn shard_name(index: usize) -> String {
        format!("shards/shard-{index:05}.parquet")
    }

    /// Adds a row; writes a shard when it is full and returns its info.
    pub fn push(&mut self, rec: PoseRecord) -> Result<Option<FileInfo>, Error> {
        self.buf.push(rec);
        if self.buf.len() >= self.cfg.rows_per_shard.max(1) {
            self.flush().map(Some)
        } else {
            Ok(None)
        }
    }

    /// The shards written so far.
    pub fn written(&self) -> &[FileInfo] {
        &self.written
    }

    /// Rows waiting for the next shard.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Writes the rows waiting as a (partial) shard, if there are any; the writer carries on
    /// with the next shard index.
    pub fn flush_pending(&mut self) -> Result<Option<FileInfo>, Error> {
        if self.buf.is_empty() {
            return Ok(None);
        }
        self.flush().map(Some)
    }

    fn flush(&mut self) -> Result<FileInfo, Error> {
        let bytes = encode_shard(&self.buf, self.cfg.zstd_level, &self.metadata)?;
        let name = format!("shard-{:05}.parquet", self.next);
        let path = self.dir.join(&name);
        if path.exists() {
            // The build cleared its own leftovers before it started: this file is someone else's.
            return Err(Error::Invalid {
                path,
                detail:
                    "exists and is not listed by this build's checkpoint; tpp does not replace it"
                        .into(),
            });
        }
        write_atomically(&path, &bytes)?;
        let info = FileInfo::of(
            self.prefix.join(&name).to_string_lossy().into_owned(),
            self.buf.len() as u64,
            &bytes,
        );
        self.buf.clear();
        self.next += 1;
        self.written.push(info.clone());
        Ok(info)
    }

    /// Writes the last, partial shard and returns every shard written.
    pub fn finish(mut self) -> Result<Vec<FileInfo>, Error> {
        self.flush_pending()?;
        Ok(self.written)
    }
}

/// Size and sha256 of a file, streamed (the file may be large).
pub fn hash_file(path: &Path) -> Result<(u64, String), Error> {
    let mut f = File::open(path).map_err(io("open", path))?;
    let mut h = Sha256::new();
    let n = std::io::copy(&mut f, &mut h).map_err(io("read", path))?;
    Ok((n, hex(&h.finalize())))
}

/// Checks a file against what its manifest says of it: size and sha256.
pub fn check_file(path: &Path, info: &FileInfo) -> Result<(), Error> {
    let (bytes, sha) = hash_file(path)?;
    if bytes != info.bytes || sha != info.sha256 {
        return Err(Error::Invalid {
            path: path.to_path_buf(),
            detail: format!(
                "{bytes} bytes, sha256 {sha}; the manifest says {} bytes, sha256 {} (truncated or altered)",
                info.bytes, info.sha256
            ),
        });
    }
    Ok(())
}

/// The sha256 of `bytes`, lower-case hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// A number for a message: as Rust writes it (`30`, `59.94`), or in exponent form where that
/// would run to hundreds of digits (`1e300`, `1e-300`) or is not finite.
pub fn number<T>(v: T) -> String
where
    T: Into<f64> + Copy + std::fmt::Display + std::fmt::LowerExp,
{
    let x: f64 = v.into();
    if x == 0.0 || (x.is_finite() && (1e-6..1e15).contains(&x.abs())) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// Lower-case hex (of a digest, for manifests).
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The peak resident set of this process, MiB, from /proc (0 where unavailable): what every
/// long command records of its run.
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Streams rejected rows into `out/rejected.parquet` (through a temporary name).
pub struct RejectWriter {
    path: PathBuf,
    rel: String,
    tmp: PathBuf,
    writer: ArrowWriter<File>,
    buf: Vec<RejectRecord>,
    rows: u64,
}

impl std::fmt::Debug for RejectWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RejectWriter")
            .field("path", &self.path)
            .field("rows", &self.rows)
            .finish()
    }
}

impl RejectWriter {
    /// Starts `out/rejected.parquet`.
    pub fn new(out: &Path, level: i32, metadata: &[(String, String)]) -> Result<Self, Error> {
        Self::create(
            &out.join("rejected.parquet"),
            "rejected.parquet",
            level,
            metadata,
        )
    }

    /// Starts a rejected-rows file at `path`; `rel` is the path its [`FileInfo`] will carry.
    pub fn create(
        path: &Path,
        rel: &str,
        level: i32,
        metadata: &[(String, String)],
    ) -> Result<Self, Error> {
        let path = path.to_path_buf();
        let tmp = tmp_name(&path);
        let file = create_temporary(&tmp)?;
        let pq = |op| {
            let path = tmp.clone();
            move |source| Error::Parquet { op, path, source }
        };
        let props = properties(level, metadata).map_err(pq("configure"))?;
        let writer = ArrowWriter::try_new(file, Arc::new(rejected_schema()), Some(props))
            .map_err(pq("start"))?;
        Ok(Self {
            path,
            rel: rel.to_string(),
            tmp,
            writer,
            buf: Vec::new(),
            rows: 0,
        })
    }

    /// Adds a rejected row.
    pub fn push(&mut self, rec: RejectRecord) -> Result<(), Error> {
        self.buf.push(rec);
        if self.buf.len() >= REJECT_BATCH {
            self.write_batch()
        } else {
            Ok(())
        }
    }

    fn write_batch(&mut self) -> Result<(), Error> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let rows = &self.buf;
        let s = |f: fn(&RejectRecord) -> &str| {
            Arc::new(StringArray::from_iter_values(rows.iter().map(f))) as ArrayRef
        };
        let columns: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.row))),
            s(|r| &r.key),
            s(|r| &r.image),
            s(|r| &r.caption),
            s(|r| r.reason.as_str()),
            s(|r| &r.detail),
        ];
        let batch =
            RecordBatch::try_new(Arc::new(rejected_schema()), columns).map_err(|source| {
                Error::Arrow {
                    path: self.tmp.clone(),
                    source,
                }
            })?;
        self.writer.write(&batch).map_err(|source| Error::Parquet {
            op: "encode",
            path: self.tmp.clone(),
            source,
        })?;
        self.rows += self.buf.len() as u64;
        self.buf.clear();
        Ok(())
    }

    /// Closes the file, fsyncs it and moves it into place. The path in the info is relative to `out`.
    pub fn finish(mut self) -> Result<FileInfo, Error> {
        self.write_batch()?;
        let file = self.writer.into_inner().map_err(|source| Error::Parquet {
            op: "finish",
            path: self.tmp.clone(),
            source,
        })?;
        file.sync_all().map_err(io("fsync", &self.tmp))?;
        drop(file);
        let (bytes, sha256) = hash_file(&self.tmp)?;
        fs::rename(&self.tmp, &self.path).map_err(io("rename into place", &self.path))?;
        sync_dir(folder_of(&self.path))?;
        Ok(FileInfo {
            path: self.rel.clone(),
            rows: self.rows,
            bytes,
            sha256,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_in_messages_stay_short() {
        assert_eq!(number(30f32), "30");
        assert_eq!(number(59.94f32), "59.94");
        assert_eq!(number(1e300f64), "1e300");
        assert_eq!(number(1e-300f64), "1e-300");
        assert_eq!(number(f64::NAN), "NaN");
        assert_eq!(number(0.0f64), "0");
    }

    #[test]
    fn what_sits_at_the_temporary_name_is_neither_followed_nor_waited_on() {
        let dir = tempfile::tempdir().expect("tmp");
        let out = dir.path().join("manifest.json");
        let victim = dir.path().join("victim");
        fs::write(&victim, b"mine").expect("write");
        // A link at the temporary name: the victim keeps its bytes.
        std::os::unix::fs::symlink(&victim, dir.path().join("manifest.json.tmp")).expect("ln");
        write_atomically(&out, b"one").expect("write");
        assert_eq!(fs::read(&victim).expect("read"), b"mine");
        assert_eq!(fs::read(&out).expect("read"), b"one");
        // A FIFO there: no wait (a plain create would block until a reader came).
        let made = std::process::Command::new("mkfifo")
            .arg(dir.path().join("manifest.json.tmp"))
            .status()
            .expect("mkfifo");
        assert!(made.success());
        write_atomically(&out, b"two").expect("write");
        assert_eq!(fs::read(&out).expect("read"), b"two");
        // A folder there is an error naming it, and the file keeps its bytes.
        fs::create_dir(dir.path().join("manifest.json.tmp")).expect("mkdir");
        let e = write_atomically(&out, b"three").expect_err("a folder");
        assert!(e.to_string().contains("manifest.json.tmp"), "{e}");
        assert_eq!(fs::read(&out).expect("read"), b"two");
    }
}
