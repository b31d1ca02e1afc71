//! The stage-1 training loop, at its seams (open or resume a run → draw a batch → step → log →
//! checkpoint): shards → normalised pose batches with their captions' text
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
//! The data stream is [`crate::data`], the run folder's other files [`crate::run_files`].

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::TensorData;
use pose::POSE_DIM;
use serde::{Deserialize, Serialize};

use crate::collective::World;
use crate::data::{Normalization, PoseRow, ShardStream};
use crate::diffusion::{Schedule, default_vb_weight, hybrid_loss};
use crate::error::{TrainError, io};
use crate::params;
use crate::replicas::{self, Share, SyncTime};
use crate::rng::Rng;
use crate::run_files::{
    Checkpoint, SkippedLog, TextEncoderRecord, read_json, truncate_metrics, write_checkpoint,
    write_json,
};
use crate::text::{TextBatch, TextEncoder};
use crate::unet::{PoseUNet, PoseUNetConfig};
use crate::validation::{Split, Validation};

/// How the EMA's decay moves over a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EmaSchedule {
    /// `ema_decay` from the first update (runs recorded before the warm-up rule): after n
    /// updates the EMA still holds `ema_decay^n` of the initial weights (0.999^600 ≈ 55 %).
    Constant,
    /// The decay at update n (0-based) is `min(ema_decay, (1 + n) / (10 + n))`, Improved
    /// DDPM's / ADM's rule (diffusers' `EMAModel` without `use_ema_warmup`; TensorFlow's
    /// `ExponentialMovingAverage(num_updates=…)`): early on the EMA tracks the model, and it
    /// averages over a window of about n / 9 updates that grows with the run until it reaches
    /// `1 / (1 − ema_decay)`. The initial weights keep `9! · n! / (n + 9)!` of the EMA (below
    /// 1e-13 after 600 updates). Chosen over the inverse-gamma form
    /// (`1 − (1 + n / γ)^−p`, diffusers' `use_ema_warmup`) because it has no extra settings to
    /// choose and forgets the initialisation as fast at every run length.
    Warmup,
}

/// Training settings, with named defaults; saved as `train.json` in the run folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimiser steps in all.
    pub steps: usize,
    /// Poses per step.
    pub batch_size: usize,
    /// Peak learning rate; unset: the model's ([`PoseUNetConfig::default_lr`], by its widest
    /// level), which a run records in `train.json` when it starts.
    pub lr: Option<f64>,
    /// Linear warm-up steps; unset (`null`): [`TrainConfig::WARMUP_SHARE`] of `steps`, at most
    /// [`TrainConfig::WARMUP_MAX`].
    pub warmup: Option<usize>,
    /// AdamW weight decay.
    pub weight_decay: f32,
    /// Gradient norm clipping.
    pub grad_clip: f32,
    /// EMA decay per step (its ceiling under the `warmup` schedule).
    pub ema_decay: f32,
    /// How the EMA decay moves over the run.
    pub ema_schedule: EmaSchedule,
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
    /// Share of the rows (stage 1) or clips (stage 2) held out for validation, by key hash;
    /// at least [`crate::validation::MIN_HELD_OUT`] and at most
    /// [`crate::validation::MAX_HELD_OUT`]. 0: no validation set.
    pub val_share: f64,
    /// Steps between validations (and at the last step); unset: 10 per run, at least every
    /// [`TrainConfig::EVAL_EVERY_MAX`] steps.
    pub eval_every: Option<usize>,
    /// Validation captions sampled for retrieval at each validation; unset: 256 for stage 1,
    /// 64 for stage 2 (a motion costs its frames). 0: no retrieval.
    pub eval_captions: Option<usize>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 10_000,
            batch_size: 256,
            lr: None,
            warmup: None,
            weight_decay: 0.0,
            grad_clip: 1.0,
            ema_decay: 0.999,
            ema_schedule: EmaSchedule::Warmup,
            cond_drop: 0.1,
            diffusion_steps: Schedule::STEPS,
            vb_weight: None,
            seed: 1,
            checkpoint_every: 1000,
            log_every: 10,
            shuffle_buffer: 10_000,
            text_cache: 100_000,
            val_share: 0.01,
            eval_every: None,
            eval_captions: None,
        }
    }
}

impl TrainConfig {
    /// The largest learning rate accepted (AdamW diverges long before).
    pub const MAX_LR: f64 = 1.0;
    /// The default warm-up's share of the run.
    pub const WARMUP_SHARE: f64 = 0.05;
    /// The longest default warm-up (the old fixed default, which suits long runs).
    pub const WARMUP_MAX: usize = 500;
    /// Validations per run when `eval_every` is unset.
    pub const EVALS_PER_RUN: usize = 10;
    /// The most steps between validations when `eval_every` is unset.
    pub const EVAL_EVERY_MAX: usize = 1000;

    /// The warm-up of this run: `warmup` as given, else [`TrainConfig::WARMUP_SHARE`] of the
    /// steps (rounded down), at most [`TrainConfig::WARMUP_MAX`].
    pub fn warmup_steps(&self) -> usize {
        self.warmup.unwrap_or_else(|| {
            ((self.steps as f64 * Self::WARMUP_SHARE) as usize).min(Self::WARMUP_MAX)
        })
    }

    /// Steps between validations: `eval_every` as given, else a tenth of the run (rounded
    /// up), at most [`TrainConfig::EVAL_EVERY_MAX`].
    pub fn eval_interval(&self) -> usize {
        self.eval_every.unwrap_or_else(|| {
            self.steps
                .div_ceil(Self::EVALS_PER_RUN)
                .clamp(1, Self::EVAL_EVERY_MAX)
        })
    }

    /// The EMA decay of update `n` (0-based: the update after step `n + 1`'s optimiser step).
    pub fn ema_decay_at(&self, n: usize) -> f32 {
        match self.ema_schedule {
            EmaSchedule::Constant => self.ema_decay,
            EmaSchedule::Warmup => {
                let warm = (1.0 + n as f64) / (10.0 + n as f64);
                (warm as f32).min(self.ema_decay)
            }
        }
    }

    /// A run's `train.json` as recorded: a record from before [`EmaSchedule`] existed
    /// trained with [`EmaSchedule::Constant`], and keeps it (a missing key elsewhere takes
    /// today's default). The second value says whether the record predates the schedule.
    pub fn from_record(text: &str, path: &Path) -> Result<(Self, bool), TrainError> {
        let bad = |detail: String| TrainError::Data {
            path: path.to_path_buf(),
            detail,
        };
        let mut v: serde_json::Value =
            serde_json::from_str(text).map_err(|e| bad(format!("not JSON: {e}")))?;
        let obj = v
            .as_object_mut()
            .ok_or_else(|| bad("not a JSON object".into()))?;
        let legacy = !obj.contains_key("ema_schedule");
        if legacy {
            obj.insert("ema_schedule".into(), serde_json::json!("constant"));
        }
        let cfg =
            serde_json::from_value(v).map_err(|e| bad(format!("not a training config: {e}")))?;
        Ok((cfg, legacy))
    }

    /// Reads `train.json` of `run` ([`TrainConfig::from_record`]).
    pub fn read_record(run: &Path) -> Result<(Self, bool), TrainError> {
        let path = run.join("train.json");
        let text = std::fs::read_to_string(&path).map_err(io("read", &path))?;
        Self::from_record(&text, &path)
    }

    /// Checks every setting; the error names the setting and the value.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |name: &str, v: &dyn std::fmt::Display, want: &str| {
            Err(TrainError::Config(format!("{name} = {v}: {want}")))
        };
        if self.batch_size == 0 {
            return bad("batch_size", &self.batch_size, "must be at least 1");
        }
        if self.steps == 0 {
            return bad("steps", &self.steps, "must be at least 1");
        }
        if self.diffusion_steps < 2 {
            return bad(
                "diffusion_steps",
                &self.diffusion_steps,
                "must be at least 2",
            );
        }
        if !(0.0..=1.0).contains(&self.cond_drop) {
            return bad("cond_drop", &self.cond_drop, "must be in [0, 1]");
        }
        if let Some(lr) = self.lr
            && !(lr.is_finite() && lr > 0.0 && lr <= Self::MAX_LR)
        {
            return bad("lr", &lr, "must be a number in (0, 1]");
        }
        let weight_decay = self.weight_decay as f64;
        if !(weight_decay.is_finite() && (0.0..=1.0).contains(&weight_decay)) {
            return bad(
                "weight_decay",
                &self.weight_decay,
                "must be a number in [0, 1]",
            );
        }
        if !(self.grad_clip.is_finite() && self.grad_clip > 0.0) {
            return bad("grad_clip", &self.grad_clip, "must be a positive number");
        }
        if !(0.0..1.0).contains(&self.ema_decay) {
            return bad("ema_decay", &self.ema_decay, "must be in [0, 1)");
        }
        if let Some(w) = self.vb_weight
            && !(w.is_finite() && (0.0..=f32::MAX as f64).contains(&w))
        {
            return bad("vb_weight", &w, "must be a number >= 0 (and an f32)");
        }
        if !(0.0..0.5).contains(&self.val_share) {
            return bad("val_share", &self.val_share, "must be in [0, 0.5)");
        }
        if self.eval_every == Some(0) {
            return bad("eval_every", &0, "must be at least 1 (or unset)");
        }
        if let Some(n) = self.eval_captions
            && n > crate::validation::MAX_EVAL_CAPTIONS
        {
            return bad(
                "eval_captions",
                &n,
                &format!("must be at most {}", crate::validation::MAX_EVAL_CAPTIONS),
            );
        }
        for (name, v) in [
            ("checkpoint_every", self.checkpoint_every),
            ("log_every", self.log_every),
            ("shuffle_buffer", self.shuffle_buffer),
        ] {
            if v == 0 {
                return bad(name, &v, "must be at least 1");
            }
        }
        Ok(())
    }

    /// Settings a resumed run may change: how long it runs and how often it writes.
    pub const RESUMABLE: [&'static str; 4] =
        ["steps", "checkpoint_every", "log_every", "text_cache"];

    /// The settings (by name, with both values) in which `self` differs from `saved`, other
    /// than the [`TrainConfig::RESUMABLE`] ones: the batch, the seed and the rest fix the data
    /// order and the optimisation, which a resumed run replays.
    pub fn resume_differences(&self, saved: &TrainConfig) -> Vec<String> {
        let map = |c: &TrainConfig| match serde_json::to_value(c) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => serde_json::Map::new(),
        };
        let (now, then) = (map(self), map(saved));
        now.iter()
            .filter(|(k, _)| !Self::RESUMABLE.contains(&k.as_str()))
            .filter_map(|(k, v)| {
                let old = then.get(k).unwrap_or(&serde_json::Value::Null);
                (old != v).then(|| format!("{k} = {v} (the run has {old})"))
            })
            .collect()
    }

    /// Checks that the (global) batch splits evenly over the world's ranks.
    pub fn check_world(&self, world: &World) -> Result<(), TrainError> {
        if !self.batch_size.is_multiple_of(world.size()) {
            return Err(TrainError::Parallel(format!(
                "batch_size = {} (the global batch) does not split evenly over {} processes: \
                 give a multiple of {}",
                self.batch_size,
                world.size(),
                world.size()
            )));
        }
        Ok(())
    }

    /// The rows of each global batch that `world`'s rank trains on: a contiguous, disjoint
    /// share of `batch_size / size` rows.
    pub fn share(&self, world: &World) -> std::ops::Range<usize> {
        let b = self.batch_size / world.size().max(1);
        world.rank() * b..(world.rank() + 1) * b
    }

    /// The settings with what depends on the model filled in: `lr` from
    /// [`PoseUNetConfig::default_lr`] when unset.
    pub fn for_model(&self, model: &PoseUNetConfig) -> Self {
        Self {
            lr: Some(self.lr.unwrap_or_else(|| model.default_lr())),
            ..self.clone()
        }
    }

    /// Stage 2's settings for a motion network built on `spatial`: `lr` unset is a third of
    /// stage 1's for that network (fine-tuning: at stage 1's 3e-3 the demo's tiny stage-2 run
    /// collapsed within 300 steps to an output that no longer depended on the timestep or the
    /// text; at 1e-3 it learns, and the stage-2 test's retrieval is R@1 1.0).
    pub fn for_motion_model(&self, spatial: &PoseUNetConfig) -> Self {
        Self {
            lr: Some(self.lr.unwrap_or_else(|| spatial.default_lr() / 3.0)),
            ..self.clone()
        }
    }

    /// The peak learning rate ([`TrainConfig::for_model`] sets it; unset, the tiny preset's).
    pub fn peak_lr(&self) -> f64 {
        self.lr.unwrap_or(PoseUNetConfig::LR_NARROW)
    }

    /// The learning rate at `step`: linear warm-up, then cosine decay to 0.
    pub fn lr_at(&self, step: usize) -> f64 {
        let (lr, warmup) = (self.peak_lr(), self.warmup_steps());
        if step < warmup {
            return lr * (step + 1) as f64 / warmup as f64;
        }
        let span = self.steps.saturating_sub(warmup).max(1) as f64;
        let p = ((step - warmup) as f64 / span).min(1.0);
        lr * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }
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
    /// Data-parallel runs: mean milliseconds per step of the gradient exchange (to the host,
    /// all-reduce, back), and of the MPI all-reduce alone; 0 for one process.
    #[serde(default)]
    pub sync_ms: f64,
    /// See `sync_ms`.
    #[serde(default)]
    pub allreduce_ms: f64,
    /// What the validation of this step measured (every `eval_every` steps and at the last).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation: Option<Validation>,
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
    /// Processes that trained (data-parallel ranks; 1 for one process).
    pub world_size: usize,
    /// Checkpoints at which a rank's weights had drifted from rank 0's and were reset to them
    /// (0 in a healthy run: every rank applies the same update to the same weights).
    pub replica_resyncs: usize,
    /// The warm-up steps of the learning rate.
    pub warmup: usize,
    /// How the EMA decay moved.
    pub ema_schedule: EmaSchedule,
    /// Rows (stage 2: clips) held out for validation.
    pub held_out: usize,
    /// The last validation of this invocation.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub validation: Option<Validation>,
    /// Why there is no validation, when there is none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub validation_absent: Option<String>,
}

/// Text embeddings per caption, kept on the host.
pub(crate) struct TextCache {
    map: HashMap<String, (usize, Vec<f32>, Vec<f32>)>,
    limit: usize,
}

impl TextCache {
    /// A cache of at most `limit` captions.
    pub(crate) fn new(limit: usize) -> Self {
        Self {
            map: HashMap::new(),
            limit,
        }
    }

    /// The batch's text: token embeddings padded to the longest caption, mask, pooled.
    pub(crate) fn batch(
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
            let tokens = params::to_host(tb.tokens, "a caption's token embeddings")?;
            let pooled = params::to_host(tb.pooled, "a caption's pooled embedding")?;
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

/// What a run carries from step to step (and what a checkpoint restores).
pub(crate) struct RunState<M = PoseUNet> {
    pub(crate) norm: Normalization,
    pub(crate) model: M,
    pub(crate) ema: M,
    pub(crate) optim: ModuleOptimizer,
    pub(crate) rng: Rng,
    /// The step this invocation started from.
    pub(crate) start: usize,
    /// Steps skipped for a non-finite loss, so far.
    pub(crate) skipped: usize,
}

/// The AdamW of every run: decoupled weight decay, clipping by the global gradient norm.
pub(crate) fn optimizer(cfg: &TrainConfig) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_weight_decay(cfg.weight_decay)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(cfg.grad_clip)))
        .init()
}

/// Loads the optimiser state saved in checkpoint folder `dir`.
pub(crate) fn load_optimizer(
    optim: ModuleOptimizer,
    dir: &Path,
) -> Result<ModuleOptimizer, TrainError> {
    let opt_path = dir.join("optimizer.bin");
    optim.load(&opt_path).map_err(|e| TrainError::Optimizer {
        op: "load",
        path: opt_path.clone(),
        detail: e.to_string(),
    })
}

/// Checks the data and the settings, before anything slow (the text encoder) is loaded.
fn check_inputs(shards: &[PathBuf], cfg: &TrainConfig, run: &Path) -> Result<(), TrainError> {
    if shards.is_empty() {
        return Err(TrainError::Config(format!(
            "no shards to train {} on",
            run.display()
        )));
    }
    cfg.validate()
}

/// Checks that the text encoder gives the width the model expects.
pub(crate) fn check_encoder(
    model_cfg: &PoseUNetConfig,
    encoder: &TextEncoder,
    text_dir: &Path,
) -> Result<(), TrainError> {
    if encoder.width() != model_cfg.text_dim {
        return Err(TrainError::Config(format!(
            "the model's text_dim is {}, the text encoder in {} gives {}",
            model_cfg.text_dim,
            text_dir.display(),
            encoder.width()
        )));
    }
    Ok(())
}

/// Opens the run folder: records (or checks) the text encoder, then resumes from the
/// checkpoint or starts fresh (the data scanned for normalisation and the validation split,
/// config files, seeded initial weights). Returns the state and the held-out rows.
fn open_run(
    run: &Path,
    shards: &[PathBuf],
    model_cfg: &PoseUNetConfig,
    cfg: &TrainConfig,
    encoder: &TextEncoder,
    text_dir: &Path,
    device: &Device,
) -> Result<(RunState, Held), TrainError> {
    std::fs::create_dir_all(run).map_err(io("create", run))?;
    let text_record = TextEncoderRecord::of(text_dir, encoder)?;
    let text_path = run.join("text_encoder.json");
    if text_path.exists() {
        read_json::<TextEncoderRecord>(&text_path)?.check(&text_record, run)?;
    } else {
        write_json(&text_path, &text_record)?;
    }
    let optim = optimizer(cfg);
    let ckpt_path = run.join("checkpoint.json");
    let norm_path = run.join("normalization.json");
    if !ckpt_path.exists() {
        // New runs train in the training frame (y up, facing +z), as stage 2 does.
        let frame = pose::frame::Frame::Training;
        let scan = crate::data::scan_poses(shards, encoder, frame, cfg.val_share)?;
        write_json(&norm_path, &scan.norm)?;
        write_json(&run.join("config.json"), model_cfg)?;
        write_json(&run.join("train.json"), cfg)?;
        crate::run_files::DataRecord::write(run, shards, &scan.split)?;
        // The initial weights come from the seed too.
        device.seed(cfg.seed);
        let model = params::name_ids(model_cfg.init(device).map_err(TrainError::Config)?);
        let ema = model.clone();
        let st = RunState {
            norm: scan.norm,
            model,
            ema,
            optim,
            rng: Rng(cfg.seed),
            start: 0,
            skipped: 0,
        };
        return Ok((st, (scan.split, scan.held_out)));
    }
    if crate::motion_trainer::is_motion_run(run) {
        return Err(TrainError::Config(format!(
            "{} is a stage-2 (motion) run: resume it with `tpp train motion`, or use another --out",
            run.display()
        )));
    }
    let split = crate::run_files::DataRecord::check(run, shards)?;
    check_resumed_config(run, cfg)?;
    let ck: Checkpoint = dataset::read_json(&ckpt_path, "checkpoint")?;
    let saved: PoseUNetConfig = read_json(&run.join("config.json"))?;
    if &saved != model_cfg {
        return Err(TrainError::Config(format!(
            "{} was started with another model config; use another --out",
            run.display()
        )));
    }
    let norm = read_json::<Normalization>(&norm_path)?;
    // The held-out rows again (the same by construction: the data is the recorded data).
    let held = match split.absent {
        Some(_) => (split, Vec::new()),
        None => {
            let scan = crate::data::scan_poses(shards, encoder, norm.frame()?, split.share)?;
            if scan.split.keys != split.keys {
                return Err(TrainError::Config(format!(
                    "{}: the data no longer gives the validation split its data.json records;                      resume it with the same data, or use another --out",
                    run.display()
                )));
            }
            (split, scan.held_out)
        }
    };
    let net = model_cfg.init(device).map_err(TrainError::Config)?;
    let dir = run.join(&ck.dir);
    let model = params::load(net.clone(), &dir.join("model.safetensors"), device)?;
    let ema = params::load(net, &dir.join("ema.safetensors"), device)?;
    let optim = load_optimizer(optim, &dir)?;
    let st = RunState {
        norm,
        model,
        ema,
        optim,
        rng: ck.rng,
        start: ck.step,
        skipped: ck.skipped,
    };
    Ok((st, held))
}

/// A run's validation split and its held-out rows.
type Held = (Split, Vec<PoseRow>);

/// Refuses to resume `run` with settings that would change what it replays (see
/// [`TrainConfig::resume_differences`]), naming each; the others are recorded in `train.json`.
pub(crate) fn check_resumed_config(run: &Path, cfg: &TrainConfig) -> Result<(), TrainError> {
    let path = run.join("train.json");
    let (saved, _) = TrainConfig::read_record(run)?;
    let diff = cfg.resume_differences(&saved);
    if !diff.is_empty() {
        return Err(TrainError::Config(format!(
            "{} was started with other settings, which a resumed run cannot change: {} (only {} \
             may change; use another --out for the others)",
            run.display(),
            diff.join(", "),
            TrainConfig::RESUMABLE.join(", ")
        )));
    }
    if &saved != cfg {
        write_json(&path, cfg)?;
    }
    Ok(())
}

/// Checks that every rank was started with the same settings (`what`, as JSON), naming the
/// ranks that were not: they would train different models under one run folder.
pub(crate) fn agree<T: Serialize>(world: &World, what: &T) -> Result<(), TrainError> {
    if !world.is_parallel() {
        return Ok(());
    }
    // A rank that cannot serialise its settings still takes part (with no bytes, which no
    // serialised settings equal) and then fails.
    let (bytes, failed) = match serde_json::to_vec(what) {
        Ok(b) => (b, None),
        Err(e) => (Vec::new(), Some(e)),
    };
    let differ = world.differing_from_root(&bytes);
    if let Some(e) = failed {
        return Err(TrainError::Parallel(format!(
            "cannot serialise this rank's settings to compare them with rank 0's: {e}"
        )));
    }
    if !differ.is_empty() {
        let ranks: Vec<String> = differ.iter().map(usize::to_string).collect();
        return Err(TrainError::Parallel(format!(
            "rank(s) {} were started with other settings than rank 0 (training config, model, \
             data or text encoder): every rank must run the same command",
            ranks.join(", ")
        )));
    }
    Ok(())
}

/// Gives every rank rank 0's run state (`root`, `Some` on rank 0 only): its normalisation,
/// generator and counters, its optimiser state and its weights. The other ranks build the
/// model with `build`, then take rank 0's weights (equal seeds are not enough: burn
/// initialises parameters lazily). In one process this is `root`.
pub(crate) fn share_state<M: Module>(
    world: &World,
    root: Option<RunState<M>>,
    cfg: &TrainConfig,
    build: impl FnOnce() -> Result<M, TrainError>,
) -> Result<RunState<M>, TrainError> {
    #[derive(Serialize, Deserialize)]
    struct Header {
        norm: Normalization,
        rng: Rng,
        start: usize,
        skipped: usize,
    }
    let failed = |what: &str, e: &dyn std::fmt::Display| {
        TrainError::Parallel(format!("sharing rank 0's {what}: {e}"))
    };
    if !world.is_parallel() {
        return root.ok_or_else(|| failed("state", &"rank 0 has none"));
    }
    let (header, optim) = match &root {
        Some(st) => {
            let h = Header {
                norm: st.norm.clone(),
                rng: st.rng,
                start: st.start,
                skipped: st.skipped,
            };
            let h = serde_json::to_vec(&h).map_err(|e| failed("run state", &e))?;
            let o = st
                .optim
                .into_bytes()
                .map_err(|e| failed("optimiser state", &format!("{e:?}")))?;
            (h, o.to_vec())
        }
        None => (Vec::new(), Vec::new()),
    };
    let header: Header = serde_json::from_slice(&world.broadcast_bytes(header))
        .map_err(|e| failed("run state", &e))?;
    let optim = world.broadcast_bytes(optim);
    let (model, ema, optim) = match root {
        Some(st) => (st.model, st.ema, st.optim),
        None => {
            let m = build()?;
            let o = optimizer(cfg)
                .from_bytes(burn::tensor::Bytes::from_bytes_vec(optim))
                .map_err(|e| failed("optimiser state", &format!("{e:?}")))?;
            (m.clone(), m, o)
        }
    };
    Ok(RunState {
        norm: header.norm,
        model: replicas::broadcast(world, model)?,
        ema,
        optim,
        rng: header.rng,
        start: header.start,
        skipped: header.skipped,
    })
}

/// What a step needs besides the state and the batch.
pub(crate) struct StepEnv<'a> {
    pub(crate) schedule: &'a Schedule,
    pub(crate) cfg: &'a TrainConfig,
    pub(crate) device: &'a Device,
    pub(crate) world: &'a World,
    /// The rows of the global batch this rank trains on ([`TrainConfig::share`]).
    pub(crate) part: std::ops::Range<usize>,
    /// The last step's gradient exchange (data-parallel runs).
    pub(crate) sync: std::cell::Cell<SyncTime>,
}

impl<'a> StepEnv<'a> {
    /// The environment of `world`'s rank.
    pub(crate) fn new(
        schedule: &'a Schedule,
        cfg: &'a TrainConfig,
        device: &'a Device,
        world: &'a World,
    ) -> Self {
        StepEnv {
            schedule,
            cfg,
            device,
            world,
            part: cfg.share(world),
            sync: Default::default(),
        }
    }
}

/// One batch: normalised poses `[b × 135]` and captions (dropped to the null text at
/// `cond_drop`).
fn draw_batch(
    stream: &mut ShardStream,
    encoder: &TextEncoder,
    st: &mut RunState,
    cfg: &TrainConfig,
) -> Result<(Vec<f32>, Vec<String>), TrainError> {
    let b = cfg.batch_size;
    let mut poses = Vec::with_capacity(b * POSE_DIM);
    let mut captions = Vec::with_capacity(b);
    for _ in 0..b {
        let row = stream.next_row(encoder)?;
        poses.extend_from_slice(&st.norm.apply(&row.pose));
        captions.push(if st.rng.uniform() < cfg.cond_drop {
            String::new()
        } else {
            row.caption
        });
    }
    Ok((poses, captions))
}

/// One optimiser step on a batch; `None` when the loss is not finite (no update: a poisoned
/// step changes nothing), else the loss, v MSE and bound term.
/// `batch` holds this rank's share (`env.part`) of the global batch; the timesteps and noise
/// are drawn for the whole global batch (so every rank's generator stays alike, and a world of
/// any size trains on what one process would) and sliced.
fn step(
    mut st: RunState,
    env: &StepEnv<'_>,
    batch: (Vec<f32>, TextBatch),
    done: usize,
) -> Result<(RunState, Option<(f64, f64, f64)>), TrainError> {
    let (schedule, cfg, device) = (env.schedule, env.cfg, env.device);
    let (poses, text) = batch;
    let g = cfg.batch_size;
    let t: Vec<usize> = (0..g).map(|_| st.rng.below(cfg.diffusion_steps)).collect();
    let noise: Vec<f32> = (0..g * POSE_DIM).map(|_| st.rng.normal()).collect();
    let part = env.part.clone();
    let b = part.len();
    let t = t[part.clone()].to_vec();
    let noise = noise[part.start * POSE_DIM..part.end * POSE_DIM].to_vec();
    let x0 = Tensor::<2>::from_data(TensorData::new(poses, [b, POSE_DIM]), device);
    let noise = Tensor::<2>::from_data(TensorData::new(noise, [b, POSE_DIM]), device);
    let xt = schedule.q_sample(x0.clone(), &t, noise.clone());
    let out = st
        .model
        .forward(xt.clone(), &t, text.tokens, text.mask, text.pooled);
    let vb_weight = cfg
        .vb_weight
        .unwrap_or_else(|| default_vb_weight(cfg.diffusion_steps));
    let terms = hybrid_loss(schedule, out, x0, xt, noise, &t, vb_weight);
    update(st, terms, done, env, b)
}

/// The update of step `done` (0-based) from its loss: `None` (and nothing changed) when the
/// loss is not finite, else AdamW on the gradients at the step's learning rate, the EMA at the
/// step's decay, and the loss, v MSE and bound term. In a
/// data-parallel world the gradients and terms are first averaged over the ranks, each
/// weighted by the `rows` its loss is a mean over; a non-finite loss on any rank skips the
/// step on all of them.
pub(crate) fn update<M: Module>(
    mut st: RunState<M>,
    terms: crate::diffusion::LossTerms,
    done: usize,
    env: &StepEnv<'_>,
    rows: usize,
) -> Result<(RunState<M>, Option<(f64, f64, f64)>), TrainError> {
    let cfg = env.cfg;
    let (lr, decay) = (cfg.lr_at(done), cfg.ema_decay_at(done));
    let loss = terms.loss.clone().into_scalar::<f32>() as f64;
    if env.world.is_parallel() {
        let local = if loss.is_finite() {
            let share = Share {
                rows: rows as f64,
                terms: (
                    loss,
                    terms.mse.into_scalar::<f32>() as f64,
                    terms.vb.into_scalar::<f32>() as f64,
                ),
            };
            Some((
                GradientsParams::from_grads(terms.loss.backward(), &st.model),
                share,
            ))
        } else {
            None
        };
        let (reduced, time) = replicas::all_reduce(env.world, &st.model, local);
        env.sync.set(time);
        let Some((grads, terms)) = reduced? else {
            return Ok((st, None));
        };
        st.model = st.optim.step(lr, st.model, grads);
        // Only rank 0 writes the EMA; the others need not keep it.
        if env.world.is_root() {
            st.ema = params::ema_update(st.ema, &st.model, decay);
        }
        return Ok((st, Some(terms)));
    }
    if !loss.is_finite() {
        return Ok((st, None));
    }
    let grads = GradientsParams::from_grads(terms.loss.backward(), &st.model);
    st.model = st.optim.step(lr, st.model, grads);
    st.ema = params::ema_update(st.ema, &st.model, decay);
    let terms = (
        loss,
        terms.mse.into_scalar::<f32>() as f64,
        terms.vb.into_scalar::<f32>() as f64,
    );
    Ok((st, Some(terms)))
}

/// The metrics log: means over the steps since the last line.
pub(crate) struct Metrics {
    path: PathBuf,
    /// `None` on ranks other than 0, which count but do not write.
    file: Option<std::fs::File>,
    window: Vec<(f64, f64, f64)>,
    /// Every step's gradient exchange since the last line.
    sync: Vec<SyncTime>,
    first_loss: Option<f64>,
    last_loss: Option<f64>,
    clock: Instant,
}

impl Metrics {
    /// Opens `metrics.jsonl`, cut back to step `start` (when `write`).
    fn open(run: &Path, start: usize, write: bool) -> Result<Self, TrainError> {
        let path = run.join("metrics.jsonl");
        let file = if write {
            truncate_metrics(&path, start)?;
            let f = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(io("open", &path))?;
            Some(f)
        } else {
            None
        };
        Ok(Self {
            path,
            file,
            window: Vec::new(),
            sync: Vec::new(),
            first_loss: None,
            last_loss: None,
            clock: Instant::now(),
        })
    }

    /// Writes the line of step `done` (with its validation, if any) and starts a new window.
    fn line(
        &mut self,
        done: usize,
        lr: f64,
        batch: usize,
        skipped: usize,
        validation: Option<Validation>,
    ) -> Result<StepLog, TrainError> {
        let n = self.window.len().max(1) as f64;
        let mean = |k: usize| self.window.iter().map(|w| [w.0, w.1, w.2][k]).sum::<f64>() / n;
        let steps = self.sync.len().max(1) as f64;
        let ms = |f: fn(&SyncTime) -> std::time::Duration| {
            self.sync.iter().map(|t| f(t).as_secs_f64()).sum::<f64>() * 1e3 / steps
        };
        let log = StepLog {
            step: done,
            loss: mean(0),
            mse: mean(1),
            vb: mean(2),
            lr,
            samples_per_s: (self.window.len().max(1) * batch) as f64
                / self.clock.elapsed().as_secs_f64().max(1e-9),
            skipped,
            sync_ms: ms(|t| t.total),
            allreduce_ms: ms(|t| t.mpi),
            validation,
        };
        if !self.window.is_empty() {
            self.first_loss.get_or_insert(log.loss);
            self.last_loss = Some(log.loss);
        }
        let text = serde_json::to_string(&log).map_err(|source| TrainError::Serialize {
            path: self.path.clone(),
            source,
        })?;
        if let Some(file) = &mut self.file {
            writeln!(file, "{text}").map_err(io("append to", &self.path))?;
        }
        self.window.clear();
        self.sync.clear();
        self.clock = Instant::now();
        Ok(log)
    }
}

/// Writes the checkpoint of step `done`, trained by `world_size` processes.
fn checkpoint<M: Module>(
    run: &Path,
    st: &RunState<M>,
    done: usize,
    world_size: usize,
) -> Result<(), TrainError> {
    let ck = Checkpoint {
        step: done,
        rng: st.rng,
        skipped: st.skipped,
        dir: PathBuf::from(format!("checkpoints/step-{done:08}")),
        world_size,
    };
    write_checkpoint(run, &ck, &st.model, &st.ema, |p| {
        st.optim.save(p).map_err(|e| TrainError::Optimizer {
            op: "save",
            path: p.to_path_buf(),
            detail: e.to_string(),
        })
    })
}

/// Trains (or resumes) a run in `run` on `shards` with the text encoder in `text_dir`.
/// `on_log` sees every metrics line (for a progress bar); returning `Break` stops the run after
/// a checkpoint (e.g. on Ctrl-C), and the next call resumes it.
///
/// In a data-parallel `world` every rank calls this with the same arguments; `cfg.batch_size`
/// is the global batch. Only rank 0 reads or writes `run`; a stop on any rank stops all of
/// them at the same step. An error on one rank leaves the others waiting in a collective: the
/// caller ends the job ([`World::abort`]).
#[allow(clippy::too_many_arguments)]
pub fn train(
    shards: Vec<PathBuf>,
    run: &Path,
    model_cfg: &PoseUNetConfig,
    cfg: &TrainConfig,
    text_dir: &Path,
    device: &Device,
    world: &World,
    on_log: &mut dyn FnMut(&StepLog) -> std::ops::ControlFlow<()>,
) -> Result<TrainSummary, TrainError> {
    let cfg = &cfg.for_model(model_cfg);
    check_inputs(&shards, cfg, run)?;
    cfg.check_world(world)?;
    agree(world, &(cfg, model_cfg, &shards, text_dir))?;
    let encoder = TextEncoder::load(text_dir, device)?;
    check_encoder(model_cfg, &encoder, text_dir)?;
    let (root, held) = match world.is_root() {
        true => {
            let (st, held) = open_run(run, &shards, model_cfg, cfg, &encoder, text_dir, device)?;
            (Some(st), Some(held))
        }
        false => (None, None),
    };
    let st = share_state(world, root, cfg, || {
        Ok(params::name_ids(
            model_cfg.init(device).map_err(TrainError::Config)?,
        ))
    })?;
    let split = share_split(world, held.as_ref().map(|h| &h.0))?;
    let schedule = Schedule::cosine(cfg.diffusion_steps);
    // The data order replays from the seed, so a resumed run draws the batches it would have.
    let mut stream = ShardStream::new(
        shards,
        cfg.shuffle_buffer,
        Rng(cfg.seed ^ salt::POSE_STREAM),
        st.norm.frame()?,
    )
    .holding_out(std::sync::Arc::new(split.key_set()));
    let mut cache = TextCache::new(cfg.text_cache);
    for _ in 0..st.start * cfg.batch_size {
        stream.next_row(&encoder)?;
    }
    let skipped_rows = SkippedLog::for_rank(&run.join("skipped_rows.jsonl"), world)?;
    let env = StepEnv::new(&schedule, cfg, device, world);
    let mut validate = match held {
        Some((split, rows)) if split.absent.is_none() => Some(
            crate::validate_pose::PoseValidation::new(rows, &st.norm, &encoder, cfg, device)?,
        ),
        _ => None,
    };
    let sched = &schedule;
    let mut evaluate = validate
        .as_mut()
        .map(|v| move |st: &RunState| v.run(&st.model, &st.ema, sched));
    let advance = |st: &mut Option<RunState>, done: usize| {
        let mut s = st.take().expect("state is put back after every step");
        // Every rank draws the whole global batch (the same rows, in the same order) and
        // keeps its share.
        let (poses, captions) = draw_batch(&mut stream, &encoder, &mut s, cfg)?;
        let p = env.part.clone();
        let poses = poses[p.start * POSE_DIM..p.end * POSE_DIM].to_vec();
        let text = cache.batch(&encoder, &captions[p], device)?;
        let (next, terms) = step(s, &env, (poses, text), done)?;
        *st = Some(next);
        Ok((terms, std::mem::take(&mut stream.skipped), env.sync.take()))
    };
    let evaluator = evaluate
        .as_mut()
        .map(|e| e as &mut dyn FnMut(&RunState) -> Result<Validation, TrainError>);
    drive(
        run,
        cfg,
        st,
        skipped_rows,
        world,
        advance,
        evaluator,
        &split,
        on_log,
    )
}

/// The salts of the run's generators: each draws from `seed ^ salt`, so that the streams of
/// random choices are independent and a new one never shifts another.
pub(crate) mod salt {
    /// Stage 1's shard and row order.
    pub(crate) const POSE_STREAM: u64 = 0x5EED;
    /// Stage 2's conditional motion order.
    pub(crate) const MOTION_STREAM: u64 = 0x5EED;
    /// Stage 2's unconditional motion order.
    pub(crate) const UNCONDITIONAL_STREAM: u64 = 0x0C0D;
    /// Stage 2's data choices (set, window, caption, drop).
    pub(crate) const MOTION_DRAW: u64 = 0xD8A3;
    /// Validation: its timesteps, noise and sampling noise (never the training's).
    pub(crate) const VALIDATION: u64 = crate::validation::SALT;
}

/// Gives every rank rank 0's validation split (`root`, `Some` on rank 0 only): every rank's
/// stream must hold out the same rows.
pub(crate) fn share_split(world: &World, root: Option<&Split>) -> Result<Split, TrainError> {
    if !world.is_parallel() {
        return root
            .cloned()
            .ok_or_else(|| TrainError::Parallel("rank 0 has no validation split".into()));
    }
    let bytes = match root {
        Some(s) => serde_json::to_vec(s)
            .map_err(|e| TrainError::Parallel(format!("sharing the validation split: {e}")))?,
        None => Vec::new(),
    };
    serde_json::from_slice(&world.broadcast_bytes(bytes))
        .map_err(|e| TrainError::Parallel(format!("sharing the validation split: {e}")))
}

/// What one step of [`drive`] did: its loss terms (`None`: skipped for a non-finite loss), the
/// rows its batch left out, and its gradient exchange's time.
pub(crate) type Advanced = (
    Option<(f64, f64, f64)>,
    Vec<crate::data::SkippedRow>,
    SyncTime,
);

/// The loop every training run shares: from `st.start` to `cfg.steps`, `advance` takes one
/// step (drawing its batch); this records skipped rows and steps, writes metrics lines (seen by
/// `on_log`, which may stop the run) and checkpoints, and returns the summary.
///
/// In a data-parallel world every rank runs it in step: the ranks vote on stopping at each
/// metrics line, check at each checkpoint that their weights still equal rank 0's (resetting
/// any that drifted), and rank 0 alone writes.
#[allow(clippy::too_many_arguments)]
pub(crate) fn drive<M: Module>(
    run: &Path,
    cfg: &TrainConfig,
    st: RunState<M>,
    mut skipped_rows: SkippedLog,
    world: &World,
    mut advance: impl FnMut(&mut Option<RunState<M>>, usize) -> Result<Advanced, TrainError>,
    mut evaluate: Option<&mut dyn FnMut(&RunState<M>) -> Result<Validation, TrainError>>,
    split: &Split,
    on_log: &mut dyn FnMut(&StepLog) -> std::ops::ControlFlow<()>,
) -> Result<TrainSummary, TrainError> {
    let mut metrics = Metrics::open(run, st.start, world.is_root())?;
    let mut resyncs = 0;
    let mut last_validation = None;
    let mut done = st.start;
    let mut slot = Some(st);
    while done < cfg.steps {
        let lr = cfg.lr_at(done);
        let (terms, skipped, sync) = advance(&mut slot, done)?;
        metrics.sync.push(sync);
        skipped_rows.record(skipped)?;
        let st = slot.as_mut().expect("advance puts the state back");
        match terms {
            Some(terms) => metrics.window.push(terms),
            None => st.skipped += 1,
        }
        done += 1;
        let mut stop = false;
        // Rank 0 validates (the others hold no EMA); a validation step always gets a line.
        let validation = match &mut evaluate {
            Some(eval) if done.is_multiple_of(cfg.eval_interval()) || done == cfg.steps => {
                Some(eval(st)?)
            }
            _ => None,
        };
        if validation.is_some() {
            last_validation = validation.clone();
        }
        // Every rank writes (or counts) the same lines: the stop vote below is a collective.
        let due = done.is_multiple_of(cfg.eval_interval()) && split.absent.is_none();
        if done.is_multiple_of(cfg.log_every.max(1)) || done == cfg.steps || due {
            let log = metrics.line(done, lr, cfg.batch_size, st.skipped, validation)?;
            // A stop on any rank (a signal reaches one task first) stops all of them here.
            stop = world.any(on_log(&log).is_break());
        }
        if stop || done.is_multiple_of(cfg.checkpoint_every.max(1)) || done == cfg.steps {
            if !replicas::drifted(world, &st.model).is_empty() {
                st.model = replicas::broadcast(world, st.model.clone())?;
                resyncs += 1;
            }
            if world.is_root() {
                checkpoint(run, st, done, world.size())?;
            }
        }
        if stop {
            break;
        }
    }
    let st = slot.expect("state");
    Ok(TrainSummary {
        steps: done,
        resumed_at: st.start,
        skipped: st.skipped,
        rows_skipped: skipped_rows.len(),
        first_loss: metrics.first_loss,
        last_loss: metrics.last_loss,
        world_size: world.size(),
        replica_resyncs: resyncs,
        warmup: cfg.warmup_steps(),
        ema_schedule: cfg.ema_schedule,
        held_out: split.keys.len(),
        validation: last_validation,
        validation_absent: split.absent.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_with_a_non_finite_loss_changes_nothing() {
        let device = Device::flex().autodiff();
        let cfg = TrainConfig {
            batch_size: 4,
            ..TrainConfig::default()
        };
        let model_cfg = PoseUNetConfig::new(vec![32])
            .with_blocks_per_level(1)
            .with_heads(4)
            .with_groups(2)
            .with_text_dim(8);
        device.seed(1);
        let model = params::name_ids(model_cfg.init(&device).expect("model"));
        let st = RunState {
            norm: Normalization {
                mean: vec![0.0; POSE_DIM],
                std: vec![1.0; POSE_DIM],
                constant: Vec::new(),
                frame: pose::frame::Frame::Training.name().into(),
            },
            model: model.clone(),
            ema: model,
            optim: AdamWConfig::new().init(),
            rng: Rng(1),
            start: 0,
            skipped: 0,
        };
        let text = || crate::text::TextBatch {
            tokens: Tensor::zeros([4, 3, 8], &device),
            mask: Tensor::<2, Bool>::from_data(TensorData::new(vec![false; 12], [4, 3]), &device),
            pooled: Tensor::zeros([4, 8], &device),
        };
        let before = params::collect(&st.model).expect("read back");
        let schedule = Schedule::cosine(cfg.diffusion_steps);
        let world = World::single();
        let env = StepEnv::new(&schedule, &cfg, &device, &world);
        let mut poisoned = vec![0.1f32; 4 * POSE_DIM];
        poisoned[7] = f32::NAN;
        let (st, terms) = step(st, &env, (poisoned, text()), 0).expect("steps");
        assert!(terms.is_none(), "a NaN pose gives a non-finite loss");
        assert_eq!(
            params::collect(&st.model).expect("read back"),
            before,
            "the skipped step changed the model"
        );
        assert_eq!(
            params::collect(&st.ema).expect("read back"),
            before,
            "the skipped step changed the EMA"
        );
        // A finite batch does move the weights (so the comparison above can fail).
        let (st, terms) = step(st, &env, (vec![0.1; 4 * POSE_DIM], text()), 0).expect("steps");
        assert!(terms.is_some());
        assert_ne!(params::collect(&st.model).expect("read back"), before);
    }

    #[test]
    fn every_number_that_would_spoil_a_run_is_refused_by_name() {
        assert!(TrainConfig::default().validate().is_ok());
        let d = TrainConfig::default;
        let cases: Vec<(TrainConfig, &str)> = vec![
            (
                TrainConfig {
                    lr: Some(f64::NAN),
                    ..d()
                },
                "lr = NaN",
            ),
            (
                TrainConfig {
                    lr: Some(-1e-4),
                    ..d()
                },
                "lr = -0.0001",
            ),
            (
                TrainConfig {
                    lr: Some(1e6),
                    ..d()
                },
                "lr = 1000000",
            ),
            (
                TrainConfig {
                    ema_decay: 5.0,
                    ..d()
                },
                "ema_decay = 5",
            ),
            (
                TrainConfig {
                    ema_decay: f32::NAN,
                    ..d()
                },
                "ema_decay = NaN",
            ),
            (
                TrainConfig {
                    grad_clip: -1.0,
                    ..d()
                },
                "grad_clip = -1",
            ),
            (
                TrainConfig {
                    grad_clip: f32::INFINITY,
                    ..d()
                },
                "grad_clip = inf",
            ),
            (
                TrainConfig {
                    weight_decay: f32::NAN,
                    ..d()
                },
                "weight_decay = NaN",
            ),
            (
                TrainConfig {
                    cond_drop: f64::NAN,
                    ..d()
                },
                "cond_drop = NaN",
            ),
            (
                TrainConfig {
                    vb_weight: Some(f64::NAN),
                    ..d()
                },
                "vb_weight = NaN",
            ),
            (
                TrainConfig {
                    log_every: 0,
                    ..d()
                },
                "log_every = 0",
            ),
        ];
        for (cfg, want) in cases {
            let e = cfg.validate().expect_err(want).to_string();
            assert!(e.contains(want), "{want}: {e}");
        }
    }

    #[test]
    fn the_ema_decay_warms_up_by_the_improved_ddpm_rule_to_its_ceiling() {
        let c = TrainConfig::default();
        assert_eq!(c.ema_schedule, EmaSchedule::Warmup);
        // min(0.999, (1 + n) / (10 + n)), by hand.
        for (n, want) in [
            (0, 0.1),
            (1, 2.0 / 11.0),
            (8, 0.5),
            (90, 0.91),
            (990, 0.991),
            (9000, 0.999),
            (1_000_000, 0.999),
        ] {
            let got = c.ema_decay_at(n) as f64;
            assert!((got - want).abs() < 1e-6, "update {n}: {got} vs {want}");
        }
        // What the EMA still holds of the initial weights after 600 updates: the product of
        // the decays (9! · 600! / 609!) against 0.999^600 ≈ 55 % under the constant rule.
        let left = |c: &TrainConfig| (0..600).map(|n| c.ema_decay_at(n) as f64).product::<f64>();
        assert!(left(&c) < 1e-13, "{}", left(&c));
        let old = TrainConfig {
            ema_schedule: EmaSchedule::Constant,
            ..TrainConfig::default()
        };
        assert!((left(&old) - 0.999f64.powi(600)).abs() < 1e-4);
        assert!((0..5).all(|n| old.ema_decay_at(n) == 0.999));
    }

    /// The EMA the loop keeps is the sequence of [`params::ema_update`]s at these decays: on a
    /// real module, three updates towards models at 1, 2, 3 give the hand-computed blend.
    #[test]
    fn the_ema_of_a_module_follows_the_warm_up_sequence() {
        let device = Device::flex();
        let cfg = || {
            PoseUNetConfig::new(vec![32])
                .with_blocks_per_level(1)
                .with_heads(4)
                .with_groups(2)
                .with_text_dim(8)
        };
        let base = cfg().init(&device).expect("model");
        let at = |v: f32| params::name_ids(base.clone()).map(&mut Fill(v));
        let c = TrainConfig::default();
        let mut ema = at(0.0);
        for (n, v) in [1.0f32, 2.0, 3.0].into_iter().enumerate() {
            ema = params::ema_update(ema, &at(v), c.ema_decay_at(n));
        }
        // e1 = 0.9·1; e2 = (2/11)·e1 + (9/11)·2; e3 = (3/12)·e2 + (9/12)·3.
        let e1 = 0.9f64;
        let e2 = 2.0 / 11.0 * e1 + 9.0 / 11.0 * 2.0;
        let e3 = 3.0 / 12.0 * e2 + 9.0 / 12.0 * 3.0;
        for (name, _, values) in params::collect(&ema).expect("read back") {
            for v in values {
                assert!((v as f64 - e3).abs() < 1e-5, "{name}: {v} vs {e3}");
            }
        }
    }

    /// Sets every float parameter to one value.
    struct Fill(f32);

    impl burn::module::ModuleMapper for Fill {
        fn map_float<const D: usize>(
            &mut self,
            param: burn::module::Param<Tensor<D>>,
        ) -> burn::module::Param<Tensor<D>> {
            let v = self.0;
            param.map(|t| t.zeros_like() + v)
        }
    }

    #[test]
    fn the_default_warm_up_is_a_twentieth_of_the_run_at_most_500_steps() {
        let at = |steps, warmup| TrainConfig {
            steps,
            warmup,
            ..TrainConfig::default()
        };
        assert_eq!(at(600, None).warmup_steps(), 30);
        assert_eq!(at(300, None).warmup_steps(), 15);
        assert_eq!(at(10_000, None).warmup_steps(), 500);
        assert_eq!(at(1_000_000, None).warmup_steps(), 500);
        assert_eq!(at(600, Some(200)).warmup_steps(), 200, "given: kept");
        // No warm-up at all for a run under 20 steps: full rate at once, then the cosine.
        let short = at(10, None);
        assert_eq!(short.warmup_steps(), 0);
        assert!((short.lr_at(0) - short.peak_lr()).abs() < 1e-12);
        // Validations: ten per run, at most 1000 steps apart.
        assert_eq!(at(600, None).eval_interval(), 60);
        assert_eq!(at(50_000, None).eval_interval(), 1000);
        assert_eq!(at(5, None).eval_interval(), 1);
    }

    #[test]
    fn a_run_recorded_before_the_ema_rule_keeps_the_constant_decay() {
        let path = Path::new("train.json");
        let mut old = serde_json::to_value(TrainConfig::default()).expect("json");
        old.as_object_mut().expect("object").remove("ema_schedule");
        old["warmup"] = serde_json::json!(500);
        let (cfg, legacy) = TrainConfig::from_record(&old.to_string(), path).expect("reads");
        assert!(legacy);
        assert_eq!(cfg.ema_schedule, EmaSchedule::Constant);
        assert_eq!(cfg.warmup, Some(500));
        let now = serde_json::to_string(&TrainConfig::default()).expect("json");
        let (cfg, legacy) = TrainConfig::from_record(&now, path).expect("reads");
        assert!(!legacy);
        assert_eq!(cfg, TrainConfig::default());
        // Resuming it with today's defaults would change its EMA: refused by name.
        let diff = TrainConfig::default().resume_differences(&TrainConfig {
            ema_schedule: EmaSchedule::Constant,
            ..TrainConfig::default()
        });
        assert!(
            diff.iter().any(|d| d.starts_with("ema_schedule")),
            "{diff:?}"
        );
    }

    #[test]
    fn learning_rate_warms_up_then_decays_to_zero() {
        let c = TrainConfig {
            steps: 100,
            warmup: Some(10),
            lr: Some(1.0),
            ..TrainConfig::default()
        };
        assert!((c.lr_at(0) - 0.1).abs() < 1e-12);
        assert!((c.lr_at(9) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(10) - 1.0).abs() < 1e-12);
        assert!((c.lr_at(55) - 0.5).abs() < 1e-12);
        assert!(c.lr_at(100) < 1e-12);
    }
}
