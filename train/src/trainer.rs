//! The stage-1 training loop: shards → normalised pose batches with their captions' text
//! embeddings (a caption dropped to the null text for classifier-free guidance at a set rate) →
//! v-prediction hybrid loss → AdamW with warm-up, cosine decay and gradient clipping, an EMA of
//! the weights, checkpoints that a restarted run resumes from, and a metrics log.
//!
//! Run folder: `config.json` (the U-Net), `train.json` (this config), `normalization.json`,
//! `text_encoder.json` (which encoder, with checksums of its config and tokenizer),
//! `checkpoints/step-NNNNNNNN/{model,ema}.safetensors` + `optimizer.bin` (the latest
//! checkpoint), `checkpoint.json` (written after them: the step and the folder a resumed run
//! loads; older step folders are deleted only after it), `model.safetensors` and
//! `ema.safetensors` (copies of the latest, for sampling), `metrics.jsonl`, and `skipped_rows.jsonl` (shard rows left out,
//! each with its reason: a caption that tokenises to nothing, a non-finite pose).

use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::TensorData;
use serde::{Deserialize, Serialize};

use crate::POSE_DIM;
use crate::diffusion::{Schedule, default_vb_weight, hybrid_loss};
use crate::params;
use crate::text::{TextBatch, TextEncoder};
use crate::unet::PoseUNetConfig;

/// Errors of training; each names what it was doing and the file.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The dataset has no shards or a shard is unreadable or of another schema.
    #[error("dataset {path}: {detail}")]
    Data {
        /// The dataset or shard.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// The settings do not fit together or with the data.
    #[error("invalid training config: {0}")]
    Config(String),
    /// The text encoder failed.
    #[error(transparent)]
    Text(#[from] crate::text::TextError),
    /// A parameter file failed.
    #[error(transparent)]
    Params(#[from] params::ParamsError),
    /// A JSON file of the run could not be read, parsed or written.
    #[error(transparent)]
    RunFile(#[from] dataset::Error),
    /// A run file could not be read or written.
    #[error("failed to {op} {path}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> TrainError + 'a {
    move |source| TrainError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// Training settings, with named defaults; saved as `train.json` in the run folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimiser steps in all.
    pub steps: usize,
    /// Poses per step.
    pub batch_size: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up steps.
    pub warmup: usize,
    /// AdamW weight decay.
    pub weight_decay: f32,
    /// Gradient norm clipping.
    pub grad_clip: f32,
    /// EMA decay per step.
    pub ema_decay: f32,
    /// Fraction of captions replaced by the null text (classifier-free guidance).
    pub cond_drop: f64,
    /// Diffusion steps T.
    pub diffusion_steps: usize,
    /// Weight of the variational-bound term (default: T/1000, Improved DDPM's RESCALED_MSE).
    pub vb_weight: Option<f64>,
    /// Seed of every random choice (shard order, batches, noise, timesteps, dropping).
    pub seed: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: usize,
    /// Steps between metrics lines.
    pub log_every: usize,
    /// Rows held for shuffling.
    pub shuffle_buffer: usize,
    /// Captions whose text embeddings are kept (0 = no cache).
    pub text_cache: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 10_000,
            batch_size: 256,
            lr: 1e-4,
            warmup: 500,
            weight_decay: 0.0,
            grad_clip: 1.0,
            ema_decay: 0.999,
            cond_drop: 0.1,
            diffusion_steps: Schedule::STEPS,
            vb_weight: None,
            seed: 1,
            checkpoint_every: 1000,
            log_every: 10,
            shuffle_buffer: 10_000,
            text_cache: 100_000,
        }
    }
}

impl TrainConfig {
    /// The learning rate at `step`: linear warm-up, then cosine decay to 0.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let span = (self.steps - self.warmup).max(1) as f64;
        let p = ((step - self.warmup) as f64 / span).min(1.0);
        self.lr * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

/// A small, seedable generator (SplitMix64): the same seed gives the same run on any backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rng(pub u64);

impl Rng {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in 0..n.
    pub fn below(&mut self, n: usize) -> usize {
        (self.uniform() * n as f64) as usize % n.max(1)
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }
}

/// Per-channel mean and standard deviation of the training poses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Mean per channel.
    pub mean: Vec<f32>,
    /// Standard deviation per channel (1 where a channel is constant, e.g. translation).
    pub std: Vec<f32>,
}

impl Normalization {
    /// Computed in one streaming pass (f64 sums) over the shards.
    /// Rows [`read`] leaves out are left out here too.
    pub fn compute(shards: &[PathBuf], enc: &TextEncoder) -> Result<Self, TrainError> {
        let mut sum = vec![0f64; POSE_DIM];
        let mut sq = vec![0f64; POSE_DIM];
        let mut n = 0f64;
        for s in shards {
            for r in read(s, enc)?.0 {
                for (k, v) in r.1.iter().enumerate() {
                    sum[k] += *v as f64;
                    sq[k] += (*v as f64) * (*v as f64);
                }
                n += 1.0;
            }
        }
        if n == 0.0 {
            return Err(TrainError::Data {
                path: shards.first().cloned().unwrap_or_default(),
                detail: "no rows".into(),
            });
        }
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std = sum
            .iter()
            .zip(&sq)
            .map(|(s, q)| {
                let var = (q / n - (s / n) * (s / n)).max(0.0);
                if var.sqrt() < 1e-6 {
                    1.0
                } else {
                    var.sqrt() as f32
                }
            })
            .collect();
        Ok(Self { mean, std })
    }

    /// Normalises one frame.
    pub fn apply(&self, pose: &[f32; POSE_DIM]) -> [f32; POSE_DIM] {
        std::array::from_fn(|k| (pose[k] - self.mean[k]) / self.std[k])
    }

    /// Undoes [`Normalization::apply`].
    pub fn invert(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(k, v)| v * self.std[k % POSE_DIM] + self.mean[k % POSE_DIM])
            .collect()
    }
}

/// A shard row the trainer leaves out, and why; a line of `skipped_rows.jsonl`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SkippedRow {
    /// The shard.
    pub shard: PathBuf,
    /// Row in the shard (0-based).
    pub row: usize,
    /// The row's key.
    pub key: String,
    /// `caption_without_tokens` or `non_finite_pose`.
    pub reason: String,
}

/// A shard's trainable rows (caption, pose) and the rows it leaves out.
type ShardRows = (Vec<(String, [f32; POSE_DIM])>, Vec<SkippedRow>);

fn read(path: &Path, enc: &TextEncoder) -> Result<ShardRows, TrainError> {
    let rows = dataset::read_shard(path).map_err(|e| TrainError::Data {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })?;
    let captions: Vec<&str> = rows.iter().map(|r| r.caption.as_str()).collect();
    let content = enc.content_tokens(&captions)?;
    let (mut keep, mut skipped) = (Vec::with_capacity(rows.len()), Vec::new());
    for (i, (r, n)) in rows.into_iter().zip(content).enumerate() {
        let reason = if n == 0 {
            "caption_without_tokens"
        } else if r.pose.iter().any(|v| !v.is_finite()) {
            "non_finite_pose"
        } else {
            keep.push((r.caption, r.pose));
            continue;
        };
        skipped.push(SkippedRow {
            shard: path.to_path_buf(),
            row: i,
            key: r.key,
            reason: reason.into(),
        });
    }
    Ok((keep, skipped))
}

/// Rows from the shards, in a seeded shuffled order: shards in a shuffled order per epoch, rows
/// drawn at random from a buffer of `capacity` rows.
pub struct ShardStream {
    shards: Vec<PathBuf>,
    order: Vec<usize>,
    next: usize,
    buffer: Vec<(String, [f32; POSE_DIM])>,
    capacity: usize,
    rng: Rng,
    /// Rows left out of the shards read so far (again each epoch), for the caller to record.
    pub skipped: Vec<SkippedRow>,
}

impl ShardStream {
    /// A stream over `shards`.
    pub fn new(shards: Vec<PathBuf>, capacity: usize, rng: Rng) -> Self {
        Self {
            order: Vec::new(),
            next: 0,
            shards,
            buffer: Vec::new(),
            capacity: capacity.max(1),
            rng,
            skipped: Vec::new(),
        }
    }

    fn refill(&mut self, enc: &TextEncoder) -> Result<(), TrainError> {
        while self.buffer.len() < self.capacity {
            if self.next >= self.order.len() {
                if !self.buffer.is_empty() {
                    return Ok(()); // drain before the next epoch begins
                }
                self.order = (0..self.shards.len()).collect();
                for i in (1..self.order.len()).rev() {
                    let j = self.rng.below(i + 1);
                    self.order.swap(i, j);
                }
                self.next = 0;
            }
            let (rows, skipped) = read(&self.shards[self.order[self.next]], enc)?;
            self.next += 1;
            self.buffer.extend(rows);
            self.skipped.extend(skipped);
            if self.next == self.order.len() && self.buffer.is_empty() {
                return Err(TrainError::Data {
                    path: self.shards.first().cloned().unwrap_or_default(),
                    detail: "the shards hold no trainable rows (see skipped_rows.jsonl)".into(),
                });
            }
        }
        Ok(())
    }

    /// The next row; `enc` decides which captions can be trained on.
    pub fn next_row(&mut self, enc: &TextEncoder) -> Result<(String, [f32; POSE_DIM]), TrainError> {
        self.refill(enc)?;
        if self.buffer.is_empty() {
            return Err(TrainError::Data {
                path: self.shards.first().cloned().unwrap_or_default(),
                detail: "the shards hold no rows".into(),
            });
        }
        let i = self.rng.below(self.buffer.len());
        Ok(self.buffer.swap_remove(i))
    }
}

/// Text embeddings per caption, kept on the host.
struct TextCache {
    map: HashMap<String, (usize, Vec<f32>, Vec<f32>)>,
    limit: usize,
}

impl TextCache {
    /// The batch's text: token embeddings padded to the longest caption, mask, pooled.
    fn batch(
        &mut self,
        enc: &TextEncoder,
        captions: &[String],
        device: &Device,
    ) -> Result<TextBatch, TrainError> {
        let d = enc.width();
        let missing: Vec<&str> = {
            let mut m: Vec<&str> = captions
                .iter()
                .map(String::as_str)
                .filter(|c| !self.map.contains_key(*c))
                .collect();
            m.sort_unstable();
            m.dedup();
            m
        };
        let mut fresh: HashMap<String, (usize, Vec<f32>, Vec<f32>)> = HashMap::new();
        // One caption at a time: an embedding must not depend on the batch it was computed in
        // (padding changes the float sums), or a resumed run would drift from an unbroken one.
        for c in &missing {
            let ids = enc.tokenize(&[c])?;
            let n = ids[0].len();
            let tb = enc.forward_ids(&ids, device);
            let tokens = tb
                .tokens
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .unwrap_or_default();
            let pooled = tb
                .pooled
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .unwrap_or_default();
            fresh.insert(c.to_string(), (n, tokens[..n * d].to_vec(), pooled));
        }
        let get = |c: &str| fresh.get(c).or_else(|| self.map.get(c));
        let l = captions
            .iter()
            .filter_map(|c| get(c).map(|e| e.0))
            .max()
            .unwrap_or(1);
        let b = captions.len();
        let mut tokens = vec![0f32; b * l * d];
        let mut pad = vec![true; b * l];
        let mut pooled = vec![0f32; b * d];
        for (i, c) in captions.iter().enumerate() {
            if let Some((n, tok, pool)) = get(c) {
                tokens[i * l * d..i * l * d + n * d].copy_from_slice(tok);
                pad[i * l..i * l + n].iter_mut().for_each(|p| *p = false);
                pooled[i * d..(i + 1) * d].copy_from_slice(pool);
            }
        }
        for (k, v) in fresh {
            if self.map.len() < self.limit {
                self.map.insert(k, v);
            }
        }
        Ok(TextBatch {
            tokens: Tensor::from_data(TensorData::new(tokens, [b, l, d]), device),
            mask: Tensor::from_data(TensorData::new(pad, [b, l]), device),
            pooled: Tensor::from_data(TensorData::new(pooled, [b, d]), device),
        })
    }
}

/// Where a run stands; `checkpoint.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// Steps done.
    pub step: usize,
    /// The generator after that step.
    pub rng: Rng,
    /// Steps skipped for a non-finite loss.
    pub skipped: usize,
    /// The folder (relative to the run) holding this step's weights, EMA and optimiser state.
    pub dir: PathBuf,
}

/// Writes the checkpoint of step `ck.step`: its own folder first, then `checkpoint.json`
/// pointing at it, then the older folders go and the run's top-level copies are refreshed. A
/// kill at any point leaves a `checkpoint.json` whose folder is complete.
fn write_checkpoint(
    run: &Path,
    ck: &Checkpoint,
    model: &crate::unet::PoseUNet,
    ema: &crate::unet::PoseUNet,
    save_optimizer: impl FnOnce(&Path) -> Result<(), TrainError>,
) -> Result<(), TrainError> {
    let dir = run.join(&ck.dir);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(io("remove", &dir))?;
    }
    std::fs::create_dir_all(&dir).map_err(io("create", &dir))?;
    params::save(model, &dir.join("model.safetensors"))?;
    params::save(ema, &dir.join("ema.safetensors"))?;
    save_optimizer(&dir.join("optimizer.bin"))?;
    write_json(&run.join("checkpoint.json"), ck)?;
    let all = run.join("checkpoints");
    for e in std::fs::read_dir(&all).map_err(io("list", &all))?.flatten() {
        if e.path() != dir {
            std::fs::remove_dir_all(e.path()).map_err(io("remove", &e.path()))?;
        }
    }
    for f in ["model.safetensors", "ema.safetensors"] {
        let bytes = std::fs::read(dir.join(f)).map_err(io("read", &dir.join(f)))?;
        dataset::write_atomically(&run.join(f), &bytes)?;
    }
    Ok(())
}

/// Keeps the metrics lines of steps up to `step` (a resumed run logs the later ones again).
fn truncate_metrics(path: &Path, step: usize) -> Result<(), TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<StepLog>(l)
                .map(|log| log.step <= step)
                .unwrap_or(false)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    Ok(dataset::write_atomically(path, kept.as_bytes())?)
}

/// One metrics line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepLog {
    /// Step (1-based, after the update).
    pub step: usize,
    /// Hybrid loss.
    pub loss: f64,
    /// v MSE.
    pub mse: f64,
    /// Bound term.
    pub vb: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Training samples per second since the last line.
    pub samples_per_s: f64,
    /// Steps skipped so far for a non-finite loss.
    pub skipped: usize,
}

/// What a training run did.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    /// Steps done in all.
    pub steps: usize,
    /// Step this invocation started from.
    pub resumed_at: usize,
    /// Steps skipped for a non-finite loss.
    pub skipped: usize,
    /// Distinct shard rows left out so far (listed in `skipped_rows.jsonl`).
    pub rows_skipped: usize,
    /// Mean loss of the first logged window.
    pub first_loss: Option<f64>,
    /// Mean loss of the last logged window.
    pub last_loss: Option<f64>,
}

/// Which text encoder a run was trained with; `text_encoder.json`. Sampling finds the encoder
/// by it, and a resumed run or a sampler given another encoder folder is refused.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TextEncoderRecord {
    /// The folder (as given to training; may differ on another node).
    pub dir: PathBuf,
    /// `bert` or `t5`.
    pub family: String,
    /// Token embedding width.
    pub width: usize,
    /// sha256 of `config.json`.
    pub config_sha256: String,
    /// sha256 of `tokenizer.json`.
    pub tokenizer_sha256: String,
}

impl TextEncoderRecord {
    /// The record of the encoder `enc` loaded from `dir`.
    pub fn of(dir: &Path, enc: &TextEncoder) -> Result<Self, TrainError> {
        let hash =
            |f: &str| -> Result<String, TrainError> { Ok(dataset::hash_file(&dir.join(f))?.1) };
        Ok(Self {
            dir: std::path::absolute(dir).unwrap_or_else(|_| dir.to_path_buf()),
            family: enc.family().into(),
            width: enc.width(),
            config_sha256: hash("config.json")?,
            tokenizer_sha256: hash("tokenizer.json")?,
        })
    }

    /// Refuses an encoder other than the recorded one (the folder may have moved).
    pub fn check(&self, other: &TextEncoderRecord, run: &Path) -> Result<(), TrainError> {
        let same = (
            &self.family,
            self.width,
            &self.config_sha256,
            &self.tokenizer_sha256,
        ) == (
            &other.family,
            other.width,
            &other.config_sha256,
            &other.tokenizer_sha256,
        );
        if same {
            return Ok(());
        }
        Err(TrainError::Config(format!(
            "{} was trained with the {} text encoder in {} (width {}, config.json sha256 {}); {} holds another ({} width {}, config.json sha256 {})",
            run.display(),
            self.family,
            self.dir.display(),
            self.width,
            &self.config_sha256[..12.min(self.config_sha256.len())],
            other.dir.display(),
            other.family,
            other.width,
            &other.config_sha256[..12.min(other.config_sha256.len())],
        )))
    }
}

/// `skipped_rows.jsonl`: each left-out row once, across epochs and resumed runs.
struct SkippedLog {
    path: PathBuf,
    seen: HashSet<(PathBuf, usize)>,
    file: std::fs::File,
}

impl SkippedLog {
    fn open(path: &Path) -> Result<Self, TrainError> {
        let mut seen = HashSet::new();
        if let Ok(text) = std::fs::read_to_string(path) {
            // A line cut short by a kill is dropped; the row is recorded again when next read.
            for r in text
                .lines()
                .filter_map(|l| serde_json::from_str::<SkippedRow>(l).ok())
            {
                seen.insert((r.shard, r.row));
            }
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io("open", path))?;
        Ok(Self {
            path: path.to_path_buf(),
            seen,
            file,
        })
    }

    fn record(&mut self, rows: Vec<SkippedRow>) -> Result<(), TrainError> {
        for r in rows {
            if self.seen.insert((r.shard.clone(), r.row)) {
                let line =
                    serde_json::to_string(&r).map_err(|e| TrainError::Config(e.to_string()))?;
                writeln!(self.file, "{line}").map_err(io("append to", &self.path))?;
            }
        }
        Ok(())
    }
}

/// A run file, written atomically (`dataset`'s JSON writer).
fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), TrainError> {
    Ok(dataset::write_json(path, v)?)
}

/// A run file, read (`dataset`'s JSON reader; the error names the file).
pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, TrainError> {
    Ok(dataset::read_json(path)?)
}

/// Trains (or resumes) a run in `run` on the shards of `data` with the text encoder in `text_dir`.
/// `on_log` sees every metrics line (for a progress bar); returning `Break` stops the run after
/// a checkpoint (e.g. on Ctrl-C), and the next call resumes it.
pub fn train(
    shards: Vec<PathBuf>,
    run: &Path,
    model_cfg: &PoseUNetConfig,
    cfg: &TrainConfig,
    text_dir: &Path,
    device: &Device,
    on_log: &mut dyn FnMut(&StepLog) -> std::ops::ControlFlow<()>,
) -> Result<TrainSummary, TrainError> {
    if shards.is_empty() {
        return Err(TrainError::Data {
            path: run.to_path_buf(),
            detail: "no shards to train on".into(),
        });
    }
    if cfg.batch_size == 0 || cfg.steps == 0 || cfg.diffusion_steps < 2 {
        return Err(TrainError::Config(
            "batch_size, steps and diffusion_steps must be positive (T ≥ 2)".into(),
        ));
    }
    if !(0.0..=1.0).contains(&cfg.cond_drop) {
        return Err(TrainError::Config(format!(
            "cond_drop = {} is outside [0, 1]",
            cfg.cond_drop
        )));
    }
    let encoder = TextEncoder::load(text_dir, device)?;
    if encoder.width() != model_cfg.text_dim {
        return Err(TrainError::Config(format!(
            "the model's text_dim is {}, the text encoder in {} gives {}",
            model_cfg.text_dim,
            text_dir.display(),
            encoder.width()
        )));
    }
    std::fs::create_dir_all(run).map_err(io("create", run))?;
    let text_record = TextEncoderRecord::of(text_dir, &encoder)?;
    let text_path = run.join("text_encoder.json");
    if text_path.exists() {
        read_json::<TextEncoderRecord>(&text_path)?.check(&text_record, run)?;
    } else {
        write_json(&text_path, &text_record)?;
    }
    let ckpt_path = run.join("checkpoint.json");
    let resumed: Option<Checkpoint> = if ckpt_path.exists() {
        Some(read_json(&ckpt_path)?)
    } else {
        None
    };
    let norm_path = run.join("normalization.json");
    let (norm, mut model, mut ema, mut rng, start, mut skipped) = match &resumed {
        Some(ck) => {
            let saved: PoseUNetConfig = read_json(&run.join("config.json"))?;
            if &saved != model_cfg {
                return Err(TrainError::Config(format!(
                    "{} was started with another model config; use another --out",
                    run.display()
                )));
            }
            let net = model_cfg.init(device).map_err(TrainError::Config)?;
            let dir = run.join(&ck.dir);
            let model = params::load(net.clone(), &dir.join("model.safetensors"), device)?;
            let ema = params::load(net, &dir.join("ema.safetensors"), device)?;
            (
                read_json::<Normalization>(&norm_path)?,
                model,
                ema,
                ck.rng,
                ck.step,
                ck.skipped,
            )
        }
        None => {
            let norm = Normalization::compute(&shards, &encoder)?;
            write_json(&norm_path, &norm)?;
            write_json(&run.join("config.json"), model_cfg)?;
            write_json(&run.join("train.json"), cfg)?;
            // The initial weights come from the seed too.
            device.seed(cfg.seed);
            let model = params::name_ids(model_cfg.init(device).map_err(TrainError::Config)?);
            let ema = model.clone();
            (norm, model, ema, Rng(cfg.seed), 0, 0)
        }
    };
    let mut optim = AdamWConfig::new()
        .with_weight_decay(cfg.weight_decay)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(cfg.grad_clip)))
        .init();
    if let Some(ck) = &resumed {
        let opt_path = run.join(&ck.dir).join("optimizer.bin");
        optim = optim
            .load(&opt_path)
            .map_err(|e| TrainError::Config(format!("{}: {e:?}", opt_path.display())))?;
    }
    let schedule = Schedule::cosine(cfg.diffusion_steps);
    let vb_weight = cfg
        .vb_weight
        .unwrap_or_else(|| default_vb_weight(cfg.diffusion_steps));
    // The data order replays from the seed, so a resumed run draws the batches it would have.
    let mut stream = ShardStream::new(shards, cfg.shuffle_buffer, Rng(cfg.seed ^ 0x5EED));
    let mut cache = TextCache {
        map: HashMap::new(),
        limit: cfg.text_cache,
    };
    for _ in 0..start * cfg.batch_size {
        stream.next_row(&encoder)?;
    }
    let skipped_path = run.join("skipped_rows.jsonl");
    let mut skipped_rows = SkippedLog::open(&skipped_path)?;
    truncate_metrics(&run.join("metrics.jsonl"), start)?;
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(run.join("metrics.jsonl"))
        .map_err(io("open", &run.join("metrics.jsonl")))?;
    let (mut window, mut first_loss, mut last_loss) = (Vec::new(), None, None);
    let mut clock = Instant::now();
    let mut stop = false;
    let b = cfg.batch_size;
    for step in start..cfg.steps {
        let mut poses = Vec::with_capacity(b * POSE_DIM);
        let mut captions = Vec::with_capacity(b);
        for _ in 0..b {
            let (caption, pose) = stream.next_row(&encoder)?;
            poses.extend_from_slice(&norm.apply(&pose));
            captions.push(if rng.uniform() < cfg.cond_drop {
                String::new()
            } else {
                caption
            });
        }
        skipped_rows.record(std::mem::take(&mut stream.skipped))?;
        let t: Vec<usize> = (0..b).map(|_| rng.below(cfg.diffusion_steps)).collect();
        let noise: Vec<f32> = (0..b * POSE_DIM).map(|_| rng.normal()).collect();
        let x0 = Tensor::<2>::from_data(TensorData::new(poses, [b, POSE_DIM]), device);
        let noise = Tensor::<2>::from_data(TensorData::new(noise, [b, POSE_DIM]), device);
        let text = cache.batch(&encoder, &captions, device)?;
        let xt = schedule.q_sample(x0.clone(), &t, noise.clone());
        let out = model.forward(xt.clone(), &t, text.tokens, text.mask, text.pooled);
        let terms = hybrid_loss(&schedule, out, x0, xt, noise, &t, vb_weight);
        let loss_v = terms.loss.clone().into_scalar::<f32>() as f64;
        let lr = cfg.lr_at(step);
        if !loss_v.is_finite() {
            // A poisoned step changes nothing: no update, counted.
            skipped += 1;
        } else {
            let grads = GradientsParams::from_grads(terms.loss.backward(), &model);
            model = optim.step(lr, model, grads);
            ema = params::ema_update(ema, &model, cfg.ema_decay);
            window.push((
                loss_v,
                terms.mse.into_scalar::<f32>() as f64,
                terms.vb.into_scalar::<f32>() as f64,
            ));
        }
        let done = step + 1;
        if done % cfg.log_every.max(1) == 0 || done == cfg.steps {
            let n = window.len().max(1) as f64;
            let mean = |k: usize| window.iter().map(|w| [w.0, w.1, w.2][k]).sum::<f64>() / n;
            let log = StepLog {
                step: done,
                loss: mean(0),
                mse: mean(1),
                vb: mean(2),
                lr,
                samples_per_s: (window.len().max(1) * b) as f64
                    / clock.elapsed().as_secs_f64().max(1e-9),
                skipped,
            };
            if !window.is_empty() {
                first_loss.get_or_insert(log.loss);
                last_loss = Some(log.loss);
            }
            let line =
                serde_json::to_string(&log).map_err(|e| TrainError::Config(e.to_string()))?;
            writeln!(metrics, "{line}").map_err(io("append to", &run.join("metrics.jsonl")))?;
            stop = on_log(&log).is_break();
            window.clear();
            clock = Instant::now();
        }
        if stop || done % cfg.checkpoint_every.max(1) == 0 || done == cfg.steps {
            let ck = Checkpoint {
                step: done,
                rng,
                skipped,
                dir: PathBuf::from(format!("checkpoints/step-{done:08}")),
            };
            write_checkpoint(run, &ck, &model, &ema, |p| {
                optim
                    .save(p)
                    .map_err(|e| TrainError::Config(format!("{}: {e:?}", p.display())))
            })?;
        }
        if stop {
            return Ok(TrainSummary {
                steps: done,
                resumed_at: start,
                skipped,
                rows_skipped: skipped_rows.seen.len(),
                first_loss,
                last_loss,
            });
        }
    }
    Ok(TrainSummary {
        steps: cfg.steps,
        resumed_at: start,
        skipped,
        rows_skipped: skipped_rows.seen.len(),
        first_loss,
        last_loss,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_rate_warms_up_then_decays_to_zero() {
        let c = TrainConfig {
            steps: 100,
            warmup: 10,
            lr: 1.0,
            ..TrainConfig::default()
        };
        assert!((c.lr_at(0) - 0.1).abs() < 1e-12);
        assert!((c.lr_at(9) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(10) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(55) - 0.5).abs() < 1e-12);
        assert!(c.lr_at(100) < 1e-12);
    }

    #[test]
    fn the_generator_is_seeded_and_roughly_normal() {
        let (mut a, mut b) = (Rng(7), Rng(7));
        assert_eq!(a.next_u64(), b.next_u64());
        let xs: Vec<f32> = (0..20_000).map(|_| a.normal()).collect();
        let mean = xs.iter().sum::<f32>() / xs.len() as f32;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / xs.len() as f32;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
        assert!((0..1000).all(|_| a.below(7) < 7));
    }
}
