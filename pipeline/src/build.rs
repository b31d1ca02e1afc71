//! `tpp build`: the pipeline from a captions CSV and an images folder to shards.
//!
//! Two threads: a reader streams the CSV, checks each row and decodes and letterboxes images in
//! parallel (rayon), one chunk of `batch_size` rows at a time; the main thread runs the detector
//! and the lifter on each chunk and writes rows in CSV order. A bounded channel between them
//! keeps at most a few chunks in memory, whatever the size of the CSV.

use std::collections::{BTreeMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use dataset::{
    BuildManifest, Counts, PoseRecord, Reason, RejectRecord, RejectWriter, ShardConfig,
    ShardWriter, ToolInfo,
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
    /// Images per detector batch (and rows per pipeline chunk).
    pub batch_size: usize,
    /// Worker threads (decoding, and ONNX Runtime's intra-op pool); 0 = all cores.
    pub threads: usize,
    /// ONNX Runtime library, when not found automatically.
    pub ort_lib: Option<PathBuf>,
    /// Replace an existing output.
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
    /// CSV records read.
    pub rows_read: u64,
    /// Rows that became samples.
    pub accepted: u64,
    /// Rows that did not.
    pub rejected: u64,
    /// Rejections by reason code.
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// Shards written.
    pub shards: usize,
    /// Wall time in seconds.
    pub elapsed_s: f64,
    /// Rows per second.
    pub rows_per_s: f64,
}

/// A row after reading, checking and decoding.
enum Item {
    Rejected(RejectRecord),
    Decoded {
        row: Row,
        image: Mat,
        prepared: Prepared,
    },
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

fn key_hash(key: &str) -> u128 {
    let d = Sha256::digest(key.as_bytes());
    u128::from_le_bytes(d[..16].try_into().unwrap_or([0; 16]))
}

/// Checks the cheap things about a row; on success returns the resolved image path.
fn check_row(row: &Row, root: &Path, seen: &mut HashSet<u128>) -> Result<PathBuf, RejectRecord> {
    if !seen.insert(key_hash(&row.key)) {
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

/// The reader thread: rows → checked → decoded chunks.
fn produce(
    mut captions: Captions,
    root: PathBuf,
    cfg: &BuildConfig,
    det: &DetectorManifest,
    pool: &rayon::ThreadPool,
    tx: SyncSender<Vec<Item>>,
) -> Result<()> {
    let mut seen = HashSet::new();
    let chunk = cfg.batch_size.max(1);
    loop {
        let mut todo: Vec<Result<(Row, PathBuf), RejectRecord>> = Vec::with_capacity(chunk);
        while todo.len() < chunk {
            match captions.next_row().map_err(UserError)? {
                None => break,
                Some(Ok(row)) => todo.push(check_row(&row, &root, &mut seen).map(|p| (row, p))),
                Some(Err(bad)) => todo.push(Err(RejectRecord {
                    row: bad.record as i64,
                    key: bad.key,
                    image: bad.image,
                    caption: bad.caption,
                    reason: Reason::BadRow,
                    detail: bad.detail,
                })),
            }
        }
        if todo.is_empty() {
            return Ok(());
        }
        let items: Vec<Item> = pool.install(|| {
            todo.into_par_iter()
                .map(|t| match t {
                    Ok((row, path)) => decode_row(row, &path, cfg.max_pixels, det),
                    Err(r) => Item::Rejected(r),
                })
                .collect()
        });
        if tx.send(items).is_err() {
            // The model thread stopped; its error is the one to report.
            return Ok(());
        }
    }
}

/// Counts records and hashes the captions file in the background, for the progress bar's
/// length and the manifest.
fn survey(
    path: PathBuf,
    pb: ProgressBar,
) -> std::thread::JoinHandle<Result<(u64, String), String>> {
    std::thread::spawn(move || {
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
        let f = std::fs::File::open(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut tee = Tee {
            inner: std::io::BufReader::with_capacity(1 << 20, f),
            hash: Sha256::new(),
        };
        let mut n = 0u64;
        {
            let mut r = csv::ReaderBuilder::new()
                .flexible(true)
                .from_reader(&mut tee);
            let mut rec = csv::ByteRecord::new();
            loop {
                match r.read_byte_record(&mut rec) {
                    Ok(true) => n += 1,
                    Ok(false) => break,
                    Err(e) if matches!(e.kind(), csv::ErrorKind::Io(_)) => {
                        return Err(e.to_string());
                    }
                    Err(_) => n += 1,
                }
            }
        }
        std::io::copy(&mut tee, &mut std::io::sink()).map_err(|e| e.to_string())?;
        pb.set_length(n);
        Ok((
            n,
            tee.hash
                .finalize()
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect(),
        ))
    })
}

fn progress_bar(enabled: bool) -> ProgressBar {
    let target = if enabled {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let pb = ProgressBar::with_draw_target(None, target);
    pb.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} rows · {per_sec} · ETA {eta} · {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb
}

/// Refuses to write over an earlier build unless told to, then clears what `--overwrite` replaces.
fn prepare_out(out: &Path, overwrite: bool) -> Result<()> {
    let ours = ["manifest.json", "shards", "rejected.parquet"];
    let present: Vec<&str> = ours
        .iter()
        .copied()
        .filter(|n| out.join(n).exists())
        .collect();
    if !present.is_empty() {
        if !overwrite {
            return Err(UserError(format!(
                "{} already holds a build ({}); pass --overwrite to replace it",
                out.display(),
                present.join(", ")
            ))
            .into());
        }
        for n in present {
            let p = out.join(n);
            let r = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
            r.with_context(|| format!("removing {}", p.display()))?;
        }
    }
    std::fs::create_dir_all(out)
        .with_context(|| format!("creating output folder {}", out.display()))
}

/// Runs a whole build.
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
            models_chain(&e),
            lib.source
        ))
    })?;
    let opts = SessionOptions {
        intra_threads: threads,
        spin: false,
    };
    let (mut detector, det_info) = load_detector(&env, &cfg.detector, opts)?;
    let (mut lifter, lift_info) = load_lifter(&env, &cfg.lifter, opts)?;
    prepare_out(&cfg.out, cfg.overwrite)?;

    let provenance = serde_json::json!({
        "detector_sha256": det_info.sha256,
        "lifter_sha256": lift_info.sha256,
        "settings": cfg.output_settings(),
    });
    let kv = vec![("tpp.build".to_string(), provenance.to_string())];
    let mut shards = ShardWriter::new(&cfg.out, cfg.shard, kv.clone())?;
    let mut rejected = RejectWriter::new(&cfg.out, cfg.shard.zstd_level, &kv)?;

    let pb = progress_bar(cfg.progress);
    let survey = survey(cfg.captions.clone(), pb.clone());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("tpp-decode-{i}"))
        .build()
        .context("starting the decoding threads")?;
    let det_manifest = detector.manifest().clone();
    let lift_manifest = lifter.manifest().clone();
    let mut counts = Counts::default();

    let (tx, rx) = sync_channel::<Vec<Item>>(BuildConfig::QUEUE_CHUNKS);
    std::thread::scope(|s| -> Result<()> {
        let reader = s.spawn(|| produce(captions, root.clone(), cfg, &det_manifest, &pool, tx));
        let consumed = consume(
            rx,
            &mut detector,
            &mut lifter,
            &lift_manifest,
            cfg,
            &pool,
            &mut shards,
            &mut rejected,
            &mut counts,
            &pb,
        );
        let produced = reader
            .join()
            .map_err(|_| anyhow::anyhow!("the reader thread panicked"))?;
        consumed?;
        produced
    })?;
    pb.finish_and_clear();

    let shard_infos = shards.finish()?;
    let rejected_info = rejected.finish()?;
    let (csv_records, captions_sha256) = survey
        .join()
        .map_err(|_| anyhow::anyhow!("the captions survey thread panicked"))?
        .map_err(|e| anyhow::anyhow!("hashing the captions file: {e}"))?;
    let elapsed = started.elapsed().as_secs_f64();
    debug_assert_eq!(csv_records, counts.rows_read);

    let manifest = BuildManifest {
        format_version: dataset::MANIFEST_FORMAT_VERSION,
        schema_version: dataset::SCHEMA_VERSION,
        tool: ToolInfo {
            name: "tpp".into(),
            version: env!("CARGO_PKG_VERSION").into(),
        },
        inputs: serde_json::json!({
            "images": root,
            "captions": cfg.captions.canonicalize().unwrap_or(cfg.captions.clone()),
            "captions_sha256": captions_sha256,
        }),
        models: serde_json::json!({ "detector": det_info, "lifter": lift_info }),
        config: cfg.output_settings(),
        counts: counts.clone(),
        shards: shard_infos.clone(),
        rejected: rejected_info,
        run: serde_json::json!({
            "started_unix": started_unix,
            "elapsed_s": elapsed,
            "host": host(),
            "threads": threads,
            "batch_size": cfg.batch_size,
            "ort_library": lib.path,
        }),
    };
    dataset::write_manifest(&cfg.out, &manifest)?;
    Ok(Summary {
        out: cfg.out.clone(),
        rows_read: counts.rows_read,
        accepted: counts.accepted,
        rejected: counts.rejected,
        rejected_by_reason: counts.rejected_by_reason,
        shards: shard_infos.len(),
        elapsed_s: elapsed,
        rows_per_s: if elapsed > 0.0 {
            counts.rows_read as f64 / elapsed
        } else {
            0.0
        },
    })
}

fn models_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        s.push_str(": ");
        s.push_str(&c.to_string());
        src = c.source();
    }
    s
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

/// The model thread: detect, filter, lift, write — chunk by chunk, in CSV order.
#[allow(clippy::too_many_arguments)]
fn consume(
    rx: Receiver<Vec<Item>>,
    detector: &mut Detector,
    lifter: &mut Lifter,
    lift_manifest: &LifterManifest,
    cfg: &BuildConfig,
    pool: &rayon::ThreadPool,
    shards: &mut ShardWriter,
    rejected: &mut RejectWriter,
    counts: &mut Counts,
    pb: &ProgressBar,
) -> Result<()> {
    for items in rx {
        let prepared: Vec<&Prepared> = items
            .iter()
            .filter_map(|it| match it {
                Item::Decoded { prepared, .. } => Some(prepared),
                Item::Rejected(_) => None,
            })
            .collect();
        let dets = if prepared.is_empty() {
            Vec::new()
        } else {
            detector.detect(&prepared, cfg.filter.candidate_score(), cfg.filter.nms_iou)?
        };
        // One verdict per decoded item, in order.
        let verdicts: Vec<Verdict> = dets.iter().map(|d| judge(d, &cfg.filter)).collect();
        let decoded: Vec<(&Row, &Mat)> = items
            .iter()
            .filter_map(|it| match it {
                Item::Decoded { row, image, .. } => Some((row, image)),
                Item::Rejected(_) => None,
            })
            .collect();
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
                    Lifter::prepare(lift_manifest, decoded[*i].1, d.bbox)
                        .map_err(|e| models_chain(&e))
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
            lifter.lift(&ok_crops)?
        }
        .into_iter();
        // Per decoded item: its lift result, if it was accepted.
        let mut lift_of: Vec<Option<Result<pose_lift::SmplParams, (Reason, String)>>> =
            vec![None; decoded.len()];
        for ((i, _), crop) in accepted.iter().zip(&crops) {
            lift_of[*i] = Some(match crop {
                Ok(_) => lifted
                    .next()
                    .ok_or_else(|| anyhow::anyhow!("the lifter returned fewer results than crops"))?
                    .map_err(|d| (Reason::NonFinitePose, d)),
                Err(d) => Err((Reason::DecodeError, format!("crop failed: {d}"))),
            });
        }

        let mut di = 0;
        for it in items {
            counts.rows_read += 1;
            let outcome: Result<PoseRecord, RejectRecord> = match it {
                Item::Rejected(r) => Err(r),
                Item::Decoded { row, image, .. } => {
                    let i = di;
                    di += 1;
                    match (&verdicts[i], lift_of[i].take()) {
                        (Verdict::Reject(why, detail), _) => {
                            Err(reject(&row, rejection_reason(*why), detail.clone()))
                        }
                        (Verdict::Accept(d), Some(Ok(p))) => Ok(record(row, d, p, &image)),
                        (Verdict::Accept(_), Some(Err((reason, detail)))) => {
                            Err(reject(&row, reason, detail))
                        }
                        (Verdict::Accept(_), None) => anyhow::bail!(
                            "internal: accepted row {} has no lift result",
                            row.record
                        ),
                    }
                }
            };
            match outcome {
                Ok(rec) => {
                    counts.accepted += 1;
                    shards.push(rec)?;
                }
                Err(r) => {
                    counts.rejected += 1;
                    *counts
                        .rejected_by_reason
                        .entry(r.reason.as_str().to_string())
                        .or_default() += 1;
                    rejected.push(r)?;
                }
            }
        }
        pb.set_position(counts.rows_read);
        pb.set_message(format!(
            "accepted {} · rejected {}",
            counts.accepted, counts.rejected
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
