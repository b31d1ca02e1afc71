//! `tpp build`: the pipeline from a captions CSV and an images folder to shards.
//!
//! Two threads: a reader streams the CSV, checks each row and decodes and letterboxes images in
//! parallel (rayon), one chunk of `batch_size` rows at a time; the main thread runs the detector
//! and the lifter on each chunk and writes rows in CSV order. A bounded channel between them
//! keeps at most a few chunks in memory, whatever the size of the CSV.
//!
//! Every finished shard is a checkpoint ([`crate::state`]): a killed build, run again with the
//! same command, skips the records its checkpoint covers and produces the same bytes as an
//! uninterrupted run.

use std::collections::{BTreeMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use dataset::{
    BuildManifest, Counts, FileInfo, Part, PoseRecord, Reason, RejectRecord, RejectWriter,
    ShardConfig, ShardWriter, ToolInfo,
};
use detect::{
    Detection, Detector, DetectorManifest, FilterConfig, Prepared, Rejection, Verdict, judge,
};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use opencv::core::Mat;
use pose_lift::{Lifter, LifterManifest};
use rayon::prelude::*;
use runtime::SessionOptions;
use sha2::{Digest, Sha256};

use crate::UserError;
use crate::captions::{Captions, Columns, Row};
use crate::decode::{DecodeProblem, decode};
use crate::models::{load_detector, load_lifter};
use crate::paths::{PathProblem, resolve};
use crate::state::{self, STATE_DIR, State};

/// Everything `tpp build` needs to know. Defaults are the named constants below.
#[derive(Debug, Clone)]
pub struct BuildConfig {
    /// Folder the CSV's image paths are relative to.
    pub images: PathBuf,
    /// The captions CSV.
    pub captions: PathBuf,
    /// Output folder.
    pub out: PathBuf,
    /// Detector manifest.
    pub detector: PathBuf,
    /// Lifter manifest.
    pub lifter: PathBuf,
    /// CSV column names.
    pub columns: Columns,
    /// Single-person filter thresholds.
    pub filter: FilterConfig,
    /// Largest image, in pixels, that is decoded.
    pub max_pixels: u64,
    /// How shards are cut and encoded.
    pub shard: ShardConfig,
    /// Which part of the rows to build.
    pub part: Part,
    /// Images per detector batch (and rows per pipeline chunk).
    pub batch_size: usize,
    /// Worker threads (decoding, and ONNX Runtime's intra-op pool); 0 = all cores.
    pub threads: usize,
    /// ONNX Runtime library, when not found automatically.
    pub ort_lib: Option<PathBuf>,
    /// Replace an existing output (even one with other settings) instead of resuming it.
    pub overwrite: bool,
    /// Draw a progress bar on stderr.
    pub progress: bool,
}

impl BuildConfig {
    /// Default images per batch.
    pub const BATCH_SIZE: usize = 16;
    /// Default pixel limit (100 megapixels).
    pub const MAX_PIXELS: u64 = 100_000_000;
    /// Chunks that may wait between the reader and the models.
    pub const QUEUE_CHUNKS: usize = 2;
    /// Rejected rows held in memory before they are checkpointed on their own.
    pub const REJECT_PART_ROWS: usize = 50_000;

    /// The settings that shape the output (recorded in the manifest and every shard).
    pub fn output_settings(&self) -> serde_json::Value {
        serde_json::json!({
            "filter": self.filter,
            "max_pixels": self.max_pixels,
            "shard": self.shard,
            "columns": self.columns,
        })
    }
}

/// What a build did, printed at the end (`--json` on stdout).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    /// The output folder.
    pub out: PathBuf,
    /// The part built (`0/1` when not split).
    pub part: Part,
    /// CSV records of this part read.
    pub rows_read: u64,
    /// CSV records left to other parts.
    pub rows_in_other_parts: u64,
    /// Rows that became samples.
    pub accepted: u64,
    /// Rows that did not.
    pub rejected: u64,
    /// Rejections by reason code.
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// Shards written.
    pub shards: usize,
    /// The CSV record this run started from (1 for a fresh build, more when resuming).
    pub resumed_at_record: u64,
    /// The output was already complete: nothing was done.
    pub already_complete: bool,
    /// Wall time in seconds.
    pub elapsed_s: f64,
    /// Records per second (all parts' records, as they are all read).
    pub rows_per_s: f64,
    /// Peak resident memory of this process, in MiB (Linux; 0 where unknown).
    pub peak_rss_mib: f64,
}

/// A row after reading, checking and decoding.
enum Item {
    Rejected(RejectRecord),
    Decoded {
        row: Row,
        image: Mat,
        prepared: Prepared,
    },
    /// A record of another part: counted, not processed.
    Skipped(u64),
}

fn reject(row: &Row, reason: Reason, detail: impl Into<String>) -> RejectRecord {
    RejectRecord {
        row: row.record as i64,
        key: row.key.clone(),
        image: row.image.clone(),
        caption: row.caption.clone(),
        reason,
        detail: detail.into(),
    }
}

/// Checks the cheap things about a row; on success returns the resolved image path.
fn check_row(row: &Row, root: &Path, seen: &mut HashSet<u128>) -> Result<PathBuf, RejectRecord> {
    if !seen.insert(dataset::key_hash(&row.key)) {
        return Err(reject(
            row,
            Reason::DuplicateKey,
            format!("key `{}` appeared on an earlier row", row.key),
        ));
    }
    if row.caption.trim().is_empty() {
        return Err(reject(
            row,
            Reason::EmptyCaption,
            "caption is empty or whitespace",
        ));
    }
    resolve(root, &row.image).map_err(|p| match p {
        PathProblem::Invalid(d) => reject(row, Reason::InvalidPath, d),
        PathProblem::Missing(d) => reject(row, Reason::MissingImage, d),
    })
}

fn decode_row(row: Row, path: &Path, max_pixels: u64, det: &DetectorManifest) -> Item {
    match decode(path, max_pixels) {
        Ok(image) => match Detector::prepare(det, &image) {
            Ok(prepared) => Item::Decoded {
                row,
                image,
                prepared,
            },
            Err(e) => Item::Rejected(reject(&row, Reason::DecodeError, e.to_string())),
        },
        Err(DecodeProblem::TooLarge(d)) => Item::Rejected(reject(&row, Reason::ImageTooLarge, d)),
        Err(DecodeProblem::Undecodable(d)) => Item::Rejected(reject(&row, Reason::DecodeError, d)),
    }
}

/// What the reader needs besides the CSV.
struct ReadPlan<'a> {
    root: PathBuf,
    cfg: &'a BuildConfig,
    det: &'a DetectorManifest,
    /// Records before this one are covered by the checkpoint: only their keys are replayed.
    start_record: u64,
}

/// The reader thread: rows → checked → decoded chunks.
fn produce(
    mut captions: Captions,
    plan: ReadPlan<'_>,
    pool: &rayon::ThreadPool,
    tx: SyncSender<Vec<Item>>,
) -> Result<()> {
    let mut seen = HashSet::new();
    let chunk = plan.cfg.batch_size.max(1);
    let part = plan.cfg.part;
    loop {
        let mut todo: Vec<Result<(Row, PathBuf), Item>> = Vec::with_capacity(chunk);
        let mut decodes = 0;
        while decodes < chunk {
            let Some(next) = captions.next_row().map_err(UserError)? else {
                break;
            };
            let (record, key) = match &next {
                Ok(row) => (row.record, row.key.as_str()),
                Err(bad) => (bad.record, bad.key.as_str()),
            };
            if !part.contains(key) {
                if record >= plan.start_record {
                    todo.push(Err(Item::Skipped(record)));
                }
                continue;
            }
            if record < plan.start_record {
                // Already written: rebuild the duplicate-key index only.
                if let Ok(row) = &next {
                    seen.insert(dataset::key_hash(&row.key));
                }
                continue;
            }
            match next {
                Ok(row) => match check_row(&row, &plan.root, &mut seen) {
                    Ok(path) => {
                        decodes += 1;
                        todo.push(Ok((row, path)));
                    }
                    Err(r) => todo.push(Err(Item::Rejected(r))),
                },
                Err(bad) => todo.push(Err(Item::Rejected(RejectRecord {
                    row: bad.record as i64,
                    key: bad.key,
                    image: bad.image,
                    caption: bad.caption,
                    reason: Reason::BadRow,
                    detail: bad.detail,
                }))),
            }
            // Bound a chunk of cheap rejections too, so progress and checkpoints keep flowing.
            if todo.len() >= 64 * chunk {
                break;
            }
        }
        if todo.is_empty() {
            return Ok(());
        }
        let items: Vec<Item> = pool.install(|| {
            todo.into_par_iter()
                .map(|t| match t {
                    Ok((row, path)) => decode_row(row, &path, plan.cfg.max_pixels, plan.det),
                    Err(item) => item,
                })
                .collect()
        });
        if tx.send(items).is_err() {
            // The model thread stopped; its error is the one to report.
            return Ok(());
        }
    }
}

/// Counts the records of the captions file and hashes it (one streaming pass).
fn survey(path: &Path) -> Result<(u64, String)> {
    struct Tee<R> {
        inner: R,
        hash: Sha256,
    }
    impl<R: Read> Read for Tee<R> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = self.inner.read(buf)?;
            self.hash.update(&buf[..n]);
            Ok(n)
        }
    }
    let f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut tee = Tee {
        inner: std::io::BufReader::with_capacity(1 << 20, f),
        hash: Sha256::new(),
    };
    let mut n = 0u64;
    {
        let mut r = crate::captions::csv_builder().from_reader(&mut tee);
        let mut rec = csv::ByteRecord::new();
        loop {
            match r.read_byte_record(&mut rec) {
                Ok(true) => n += 1,
                Ok(false) => break,
                Err(e) if matches!(e.kind(), csv::ErrorKind::Io(_)) => {
                    return Err(
                        anyhow::Error::new(e).context(format!("reading {}", path.display()))
                    );
                }
                Err(_) => n += 1,
            }
        }
    }
    std::io::copy(&mut tee, &mut std::io::sink())
        .with_context(|| format!("reading {}", path.display()))?;
    Ok((
        n,
        tee.hash
            .finalize()
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect(),
    ))
}

fn progress_bar(enabled: bool, total: u64) -> ProgressBar {
    let target = if enabled {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let pb = ProgressBar::with_draw_target(Some(total), target);
    pb.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} rows · {per_sec} · ETA {eta} · {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb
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
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(e).with_context(|| format!("removing {}", p.display()))
        }
        _ => Ok(()),
    }
}

/// Removes everything a build of ours left, except the lock.
fn clear(out: &Path) -> Result<()> {
    for n in OUTPUTS {
        remove(&out.join(n))?;
    }
    clear_state(out)
}

fn clear_state(out: &Path) -> Result<()> {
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

/// Deletes files a killed run left behind that the checkpoint does not list (they are rewritten).
fn clear_unlisted(out: &Path, st: &State) -> Result<()> {
    let keep: HashSet<PathBuf> = st
        .shards
        .iter()
        .chain(&st.rejected_parts)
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
    for f in st.shards.iter().chain(&st.rejected_parts) {
        let p = out.join(&f.path);
        let len = std::fs::metadata(&p).map(|m| m.len()).ok();
        if len != Some(f.bytes) {
            return Err(UserError(format!(
                "{} is missing or has another size than its checkpoint says ({:?} vs {} bytes); pass --overwrite to start over",
                p.display(),
                len,
                f.bytes
            ))
            .into());
        }
    }
    remove(&out.join("rejected.parquet"))?;
    remove(&out.join("rejected.parquet.tmp"))?;
    remove(&out.join("manifest.json.tmp"))
}

/// Where the rows go: shards, rejected segments, and a checkpoint after each shard.
struct Sink<'a> {
    out: &'a Path,
    fingerprint: &'a serde_json::Value,
    level: i32,
    kv: &'a [(String, String)],
    shards: ShardWriter,
    rejected: Vec<RejectRecord>,
    parts: Vec<FileInfo>,
    counts: Counts,
    next_record: u64,
}

impl Sink<'_> {
    fn accept(&mut self, rec: PoseRecord, record: u64) -> Result<()> {
        self.counts.rows_read += 1;
        self.counts.accepted += 1;
        self.next_record = record + 1;
        if self.shards.push(rec)?.is_some() {
            self.checkpoint(false)?;
        }
        Ok(())
    }

    fn reject(&mut self, r: RejectRecord) -> Result<()> {
        self.counts.rows_read += 1;
        self.counts.rejected += 1;
        *self
            .counts
            .rejected_by_reason
            .entry(r.reason.as_str().to_string())
            .or_default() += 1;
        self.next_record = r.row as u64 + 1;
        self.rejected.push(r);
        if self.rejected.len() >= BuildConfig::REJECT_PART_ROWS {
            self.checkpoint(false)?;
        }
        Ok(())
    }

    fn skip(&mut self, record: u64) {
        self.counts.rows_in_other_parts += 1;
        self.next_record = record + 1;
    }

    /// Writes the pending rejected rows as a segment, then the checkpoint.
    fn checkpoint(&mut self, done: bool) -> Result<()> {
        if !self.rejected.is_empty() {
            let rel = format!("{STATE_DIR}/rejected-{:05}.parquet", self.parts.len());
            let mut w = RejectWriter::create(&self.out.join(&rel), &rel, self.level, self.kv)?;
            for r in self.rejected.drain(..) {
                w.push(r)?;
            }
            self.parts.push(w.finish()?);
        }
        state::write_state(
            self.out,
            &State {
                version: state::STATE_VERSION,
                fingerprint: self.fingerprint.clone(),
                next_record: self.next_record,
                shards: self.shards.written().to_vec(),
                rejected_parts: self.parts.clone(),
                counts: self.counts.clone(),
                done,
            },
        )
    }

    /// Writes the last shard and segment and a final checkpoint.
    fn finish(mut self) -> Result<State> {
        let shards = std::mem::replace(
            &mut self.shards,
            ShardWriter::resume(self.out, ShardConfig::default(), vec![], vec![])?,
        );
        let written = shards.finish()?;
        self.shards = ShardWriter::resume(self.out, ShardConfig::default(), vec![], written)?;
        self.checkpoint(true)?;
        state::read_state(self.out)?.context("the final checkpoint vanished")
    }
}

/// Merges the rejected segments into `rejected.parquet`, re-batched so that the bytes do not
/// depend on where checkpoints fell.
fn merge_rejected(
    out: &Path,
    parts: &[FileInfo],
    level: i32,
    kv: &[(String, String)],
) -> Result<FileInfo> {
    let mut w = RejectWriter::new(out, level, kv)?;
    for p in parts {
        for r in dataset::read_rejected(&out.join(&p.path))? {
            w.push(r)?;
        }
    }
    Ok(w.finish()?)
}

/// The peak resident set of this process, from /proc (0 where unavailable).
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

/// Runs a whole build (or resumes one).
pub fn run_build(cfg: &BuildConfig) -> Result<Summary> {
    let started = Instant::now();
    let started_unix = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    cfg.filter
        .validate()
        .map_err(|e| UserError(format!("invalid filter thresholds: {e}")))?;
    if cfg.shard.rows_per_shard == 0 {
        return Err(UserError("--shard-rows must be at least 1".into()).into());
    }
    let root = cfg
        .images
        .canonicalize()
        .map_err(|e| UserError(format!("images folder {}: {e}", cfg.images.display())))?;
    if !root.is_dir() {
        return Err(UserError(format!(
            "images folder {} is not a folder",
            cfg.images.display()
        ))
        .into());
    }
    let captions = Captions::open(&cfg.captions, &cfg.columns).map_err(UserError)?;

    let threads = if cfg.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        cfg.threads
    };
    let lib = crate::ortlib::find(cfg.ort_lib.as_deref()).map_err(UserError)?;
    let env = runtime::init(&lib.path).map_err(|e| {
        UserError(format!(
            "{} (found through {})\nhint: pass --ort-lib or run scripts/setup.sh",
            crate::models::error_chain(&e),
            lib.source
        ))
    })?;
    let opts = SessionOptions {
        intra_threads: threads,
        spin: false,
    };
    let (mut detector, det_info) = load_detector(&env, &cfg.detector, opts)?;
    let (mut lifter, lift_info) = load_lifter(&env, &cfg.lifter, opts)?;

    std::fs::create_dir_all(&cfg.out)
        .with_context(|| format!("creating output folder {}", cfg.out.display()))?;
    let _lock = state::lock(&cfg.out)?;
    let (total_records, captions_sha256) = survey(&cfg.captions)?;
    let fingerprint = serde_json::json!({
        "schema_version": dataset::SCHEMA_VERSION,
        "captions_sha256": captions_sha256,
        "images": root,
        "detector": { "sha256": det_info.sha256, "manifest": det_info.manifest },
        "lifter": { "sha256": lift_info.sha256, "manifest": lift_info.manifest },
        "settings": cfg.output_settings(),
        "part": cfg.part,
    });
    let refuse = |what: &str, old: &serde_json::Value| -> anyhow::Error {
        let diffs = state::diff(old, &fingerprint);
        UserError(format!(
            "{} holds {what} made with other inputs, models or settings:\n  {}\nhint: use another --out, or pass --overwrite to replace it",
            cfg.out.display(),
            diffs.join("\n  ")
        ))
        .into()
    };

    if cfg.overwrite {
        clear(&cfg.out)?;
    }
    if let Ok(m) = dataset::read_manifest(&cfg.out) {
        if m.fingerprint != fingerprint {
            return Err(refuse("a finished build", &m.fingerprint));
        }
        clear_state(&cfg.out)?;
        return Ok(Summary {
            out: cfg.out.clone(),
            part: m.part,
            rows_read: m.counts.rows_read,
            rows_in_other_parts: m.counts.rows_in_other_parts,
            accepted: m.counts.accepted,
            rejected: m.counts.rejected,
            rejected_by_reason: m.counts.rejected_by_reason,
            shards: m.shards.len(),
            resumed_at_record: total_records + 1,
            already_complete: true,
            elapsed_s: started.elapsed().as_secs_f64(),
            rows_per_s: 0.0,
            peak_rss_mib: peak_rss_mib(),
        });
    } else if cfg.out.join("manifest.json").exists() {
        return Err(UserError(format!(
            "{} has a manifest.json tpp cannot read; pass --overwrite to replace the build",
            cfg.out.display()
        ))
        .into());
    }
    let resumed = match state::read_state(&cfg.out)? {
        Some(st) if st.fingerprint != fingerprint => {
            return Err(refuse("an unfinished build", &st.fingerprint));
        }
        Some(st) => {
            clear_unlisted(&cfg.out, &st)?;
            Some(st)
        }
        None => {
            // No checkpoint: whatever an earlier, killed run wrote before its first one is stale.
            clear(&cfg.out)?;
            None
        }
    };
    let start_record = resumed.as_ref().map_or(1, |s| s.next_record);

    let provenance = serde_json::json!({
        "detector_sha256": det_info.sha256,
        "lifter_sha256": lift_info.sha256,
        "settings": cfg.output_settings(),
        "part": cfg.part,
    });
    let kv = vec![("tpp.build".to_string(), provenance.to_string())];
    let (done_shards, done_parts, counts, done) = match resumed {
        Some(st) => (st.shards, st.rejected_parts, st.counts, st.done),
        None => (Vec::new(), Vec::new(), Counts::default(), false),
    };
    let mut sink = Sink {
        out: &cfg.out,
        fingerprint: &fingerprint,
        level: cfg.shard.zstd_level,
        kv: &kv,
        shards: ShardWriter::resume(&cfg.out, cfg.shard, kv.clone(), done_shards)?,
        rejected: Vec::new(),
        parts: done_parts,
        counts,
        next_record: start_record,
    };

    let final_state = if done {
        sink.finish()?
    } else {
        let pb = progress_bar(cfg.progress, total_records);
        pb.set_position(start_record - 1);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("tpp-decode-{i}"))
            .build()
            .context("starting the decoding threads")?;
        let det_manifest = detector.manifest().clone();
        let lift_manifest = lifter.manifest().clone();
        let (tx, rx) = sync_channel::<Vec<Item>>(BuildConfig::QUEUE_CHUNKS);
        let plan = ReadPlan {
            root: root.clone(),
            cfg,
            det: &det_manifest,
            start_record,
        };
        std::thread::scope(|s| -> Result<()> {
            let reader = s.spawn(|| produce(captions, plan, &pool, tx));
            let models = Models {
                detector: &mut detector,
                lifter: &mut lifter,
                lift_manifest: &lift_manifest,
            };
            let consumed = consume(rx, models, cfg, &pool, &mut sink, &pb);
            let produced = reader
                .join()
                .map_err(|_| anyhow::anyhow!("the reader thread panicked"))?;
            consumed?;
            produced
        })?;
        pb.finish_and_clear();
        sink.finish()?
    };

    let rejected_info = merge_rejected(
        &cfg.out,
        &final_state.rejected_parts,
        cfg.shard.zstd_level,
        &kv,
    )?;
    let elapsed = started.elapsed().as_secs_f64();
    let counts = final_state.counts;
    let peak = peak_rss_mib();
    let manifest = BuildManifest {
        format_version: dataset::MANIFEST_FORMAT_VERSION,
        schema_version: dataset::SCHEMA_VERSION,
        tool: ToolInfo {
            name: "tpp".into(),
            version: env!("CARGO_PKG_VERSION").into(),
        },
        fingerprint: fingerprint.clone(),
        part: cfg.part,
        inputs: serde_json::json!({
            "images": root,
            "captions": cfg.captions.canonicalize().unwrap_or(cfg.captions.clone()),
            "captions_sha256": fingerprint["captions_sha256"],
            "captions_records": total_records,
        }),
        models: serde_json::json!({ "detector": det_info, "lifter": lift_info }),
        config: cfg.output_settings(),
        counts: counts.clone(),
        shards: final_state.shards.clone(),
        rejected: rejected_info,
        run: serde_json::json!({
            "started_unix": started_unix,
            "elapsed_s": elapsed,
            "resumed_at_record": start_record,
            "host": host(),
            "threads": threads,
            "batch_size": cfg.batch_size,
            "ort_library": lib.path,
            "peak_rss_mib": peak,
        }),
    };
    dataset::write_manifest(&cfg.out, &manifest)?;
    clear_state(&cfg.out)?;
    Ok(Summary {
        out: cfg.out.clone(),
        part: cfg.part,
        rows_read: counts.rows_read,
        rows_in_other_parts: counts.rows_in_other_parts,
        accepted: counts.accepted,
        rejected: counts.rejected,
        rejected_by_reason: counts.rejected_by_reason,
        shards: final_state.shards.len(),
        resumed_at_record: start_record,
        already_complete: false,
        elapsed_s: elapsed,
        rows_per_s: if elapsed > 0.0 {
            (total_records + 1 - start_record) as f64 / elapsed
        } else {
            0.0
        },
        peak_rss_mib: peak,
    })
}

fn host() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

fn rejection_reason(r: Rejection) -> Reason {
    match r {
        Rejection::NoPerson => Reason::NoPerson,
        Rejection::MultiplePersons => Reason::MultiplePersons,
        Rejection::PersonTooSmall => Reason::PersonTooSmall,
        Rejection::TooFewKeypoints => Reason::TooFewKeypoints,
    }
}

/// The two models and what preparing crops needs.
struct Models<'a> {
    detector: &'a mut Detector,
    lifter: &'a mut Lifter,
    lift_manifest: &'a LifterManifest,
}

type Lifted = Result<pose_lift::SmplParams, (Reason, String)>;

/// The model thread: detect, filter, lift, write — chunk by chunk, in CSV order.
fn consume(
    rx: Receiver<Vec<Item>>,
    m: Models<'_>,
    cfg: &BuildConfig,
    pool: &rayon::ThreadPool,
    sink: &mut Sink<'_>,
    pb: &ProgressBar,
) -> Result<()> {
    for items in rx {
        let decoded: Vec<(&Row, &Mat, &Prepared)> = items
            .iter()
            .filter_map(|it| match it {
                Item::Decoded {
                    row,
                    image,
                    prepared,
                } => Some((row, image, prepared)),
                _ => None,
            })
            .collect();
        let prepared: Vec<&Prepared> = decoded.iter().map(|d| d.2).collect();
        let dets = if prepared.is_empty() {
            Vec::new()
        } else {
            m.detector
                .detect(&prepared, cfg.filter.candidate_score(), cfg.filter.nms_iou)?
        };
        // One verdict per decoded item, in order.
        let verdicts: Vec<Verdict> = dets.iter().map(|d| judge(d, &cfg.filter)).collect();
        let accepted: Vec<(usize, Detection)> = verdicts
            .iter()
            .enumerate()
            .filter_map(|(i, v)| match v {
                Verdict::Accept(d) => Some((i, *d)),
                Verdict::Reject(..) => None,
            })
            .collect();
        let crops: Vec<Result<Vec<f32>, String>> = pool.install(|| {
            accepted
                .par_iter()
                .map(|(i, d)| {
                    Lifter::prepare(m.lift_manifest, decoded[*i].1, d.bbox)
                        .map_err(|e| crate::models::error_chain(&e))
                })
                .collect()
        });
        let ok_crops: Vec<&[f32]> = crops
            .iter()
            .filter_map(|c| c.as_ref().ok().map(Vec::as_slice))
            .collect();
        let mut lifted = if ok_crops.is_empty() {
            Vec::new()
        } else {
            m.lifter.lift(&ok_crops)?
        }
        .into_iter();
        // Per decoded item: its lift result, if it was accepted.
        let mut lift_of: Vec<Option<Lifted>> = vec![None; decoded.len()];
        for ((i, _), crop) in accepted.iter().zip(&crops) {
            lift_of[*i] = Some(match crop {
                Ok(_) => lifted
                    .next()
                    .ok_or_else(|| anyhow::anyhow!("the lifter returned fewer results than crops"))?
                    .map_err(|d| (Reason::NonFinitePose, d)),
                Err(d) => Err((Reason::DecodeError, format!("crop failed: {d}"))),
            });
        }
        drop(decoded);

        let mut di = 0;
        for it in items {
            match it {
                Item::Skipped(record) => sink.skip(record),
                Item::Rejected(r) => sink.reject(r)?,
                Item::Decoded { row, image, .. } => {
                    let i = di;
                    di += 1;
                    let record_no = row.record;
                    match (&verdicts[i], lift_of[i].take()) {
                        (Verdict::Reject(why, detail), _) => {
                            sink.reject(reject(&row, rejection_reason(*why), detail.clone()))?
                        }
                        (Verdict::Accept(d), Some(Ok(p))) => {
                            sink.accept(record(row, d, p, &image), record_no)?
                        }
                        (Verdict::Accept(_), Some(Err((reason, detail)))) => {
                            sink.reject(reject(&row, reason, detail))?
                        }
                        (Verdict::Accept(_), None) => {
                            anyhow::bail!("internal: accepted row {record_no} has no lift result")
                        }
                    }
                }
            }
        }
        pb.set_position(sink.next_record - 1);
        pb.set_message(format!(
            "accepted {} · rejected {}",
            sink.counts.accepted, sink.counts.rejected
        ));
    }
    Ok(())
}

fn record(row: Row, d: &Detection, p: pose_lift::SmplParams, image: &Mat) -> PoseRecord {
    use opencv::prelude::MatTraitConst;
    let mut keypoints = [0f32; 51];
    for (k, kp) in d.keypoints.iter().enumerate() {
        keypoints[3 * k..3 * k + 3].copy_from_slice(kp);
    }
    PoseRecord {
        key: row.key,
        caption: row.caption,
        image: row.image,
        pose: p.pose,
        betas: p.betas,
        camera: p.camera,
        bbox: d.bbox,
        keypoints,
        det_score: d.score,
        width: image.cols(),
        height: image.rows(),
    }
}
