//! The loop both stages share, at its seams: a step's update (AdamW at the step's learning
//! rate, the EMA, skipping non-finite losses), the metrics log, checkpoints that a restarted
//! run resumes from bit-exactly, and what data-parallel ranks must agree on. It knows no
//! model: each stage brings its state, batch and step ([`crate::pose::trainer`],
//! [`crate::motion::trainer`]).

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::TensorData;
use serde::{Deserialize, Serialize};

use crate::collective::World;
use crate::data::Normalization;
use crate::diffusion::Schedule;
use crate::error::{TrainError, io};
use crate::params;
use crate::rng::Rng;
use crate::run::config::*;
use crate::run::files;
use crate::run::files::{Checkpoint, SkippedLog, truncate_metrics, write_checkpoint, write_json};
use crate::run::replicas::{self, Share, SyncTime};
use crate::text::{TextBatch, TextEncoder};
use crate::validation::{Split, Validation};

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
    /// The threads each step's batch was cut across in this process ([`Job::threads`]).
    pub threads: usize,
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
pub(crate) struct RunState<M> {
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

/// The most an optimiser state may weigh, in multiples of its model's weights file.
pub(crate) const MAX_OPTIMIZER_RATIO: u64 = 4;

/// The AdamW of every run: decoupled weight decay, clipping by the global gradient norm.
pub(crate) fn optimizer(cfg: &TrainConfig) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_weight_decay(cfg.weight_decay)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(cfg.grad_clip)))
        .init()
}

/// Loads the optimiser state saved in checkpoint folder `dir`, checked first: a regular file
/// (a link or FIFO is refused, not read), at most [`MAX_OPTIMIZER_RATIO`] times the size of the
/// step's model weights (AdamW keeps two moments a weight), and of the sha256 the checkpoint
/// records (`sha256`; `None` for runs written before it was recorded).
pub(crate) fn load_optimizer(
    optim: ModuleOptimizer,
    dir: &Path,
    sha256: Option<&str>,
) -> Result<ModuleOptimizer, TrainError> {
    let opt_path = dir.join(files::OPTIMIZER);
    let bad = |detail: String| TrainError::Optimizer {
        op: crate::error::OptimizerOp::Load,
        path: opt_path.clone(),
        detail,
    };
    let file = dataset::own::open_read(&opt_path)?
        .ok_or_else(|| bad("it is missing from its checkpoint folder".into()))?;
    let bytes = file.metadata().map_err(io("stat", &opt_path))?.len();
    let weights = std::fs::metadata(dir.join(files::MODEL)).map_or(0, |m| m.len());
    let most = weights
        .saturating_mul(MAX_OPTIMIZER_RATIO)
        .saturating_add(1 << 20);
    if bytes > most {
        return Err(bad(format!(
            "it is {bytes} bytes, more than the {most} an optimiser state of these weights              can take ({MAX_OPTIMIZER_RATIO}× model.safetensors + 1 MiB)"
        )));
    }
    if let Some(want) = sha256 {
        let (_, got) = dataset::hash_file(&opt_path)?;
        if got != want {
            return Err(bad(format!(
                "its sha256 is {got}, but checkpoint.json records {want}: the file changed                  after the run wrote it"
            )));
        }
    }
    drop(file);
    optim.load(&opt_path).map_err(|e| TrainError::Optimizer {
        op: crate::error::OptimizerOp::Load,
        path: opt_path.clone(),
        detail: e.to_string(),
    })
}

/// Checks that the text encoder gives the width the model expects.
pub(crate) fn check_encoder(
    text_dim: usize,
    encoder: &TextEncoder,
    text_dir: &Path,
) -> Result<(), TrainError> {
    if encoder.width() != text_dim {
        return Err(TrainError::Config(format!(
            "the model's text_dim is {}, the text encoder in {} gives {}",
            text_dim,
            text_dir.display(),
            encoder.width()
        )));
    }
    Ok(())
}

/// Refuses to resume `run` with settings that would change what it replays (see
/// [`TrainConfig::resume_differences`]), naming each; the others are recorded in `train.json`.
pub(crate) fn check_resumed_config(run: &Path, cfg: &TrainConfig) -> Result<(), TrainError> {
    let path = run.join(files::TRAIN);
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
             data, text encoder or --out): every rank must run the same command",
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
    /// The threads this rank's share is cut across ([`Job::threads`]).
    pub(crate) threads: usize,
    /// The last step's gradient exchange (data-parallel runs).
    pub(crate) sync: std::cell::Cell<SyncTime>,
}

impl<'a> StepEnv<'a> {
    /// The environment of `world`'s rank, its share cut across `threads`.
    pub(crate) fn new(
        schedule: &'a Schedule,
        cfg: &'a TrainConfig,
        device: &'a Device,
        world: &'a World,
        threads: usize,
    ) -> Self {
        StepEnv {
            schedule,
            cfg,
            device,
            world,
            part: cfg.share(world),
            threads: threads.max(1),
            sync: Default::default(),
        }
    }
}

/// One step's loss terms, read back to the host: means over the step's rows (over all ranks'
/// rows in a data-parallel world).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Losses {
    /// The hybrid loss (`mse + vb_weight · vb`).
    pub(crate) loss: f64,
    /// The v-prediction MSE.
    pub(crate) mse: f64,
    /// The variational bound term (nats per dimension).
    pub(crate) vb: f64,
}

/// The update of step `done` (0-based) from this rank's gradients and loss terms (`local`,
/// from [`crate::run::split::gradients`]; `None` when its loss was not finite): AdamW on the
/// gradients at the step's learning rate, the EMA at the step's decay, and the loss, v MSE and
/// bound term; `None` (and nothing changed) for a skipped step. In a data-parallel world the
/// gradients and terms are first averaged over the ranks, each weighted by the rows its loss
/// is a mean over; a non-finite loss on any rank skips the step on all of them.
pub(crate) fn update<M: Module>(
    mut st: RunState<M>,
    local: Option<(GradientsParams, Share)>,
    done: usize,
    env: &StepEnv<'_>,
) -> Result<(RunState<M>, Option<Losses>), TrainError> {
    let cfg = env.cfg;
    let (lr, decay) = (cfg.lr_at(done), cfg.ema_decay_at(done));
    if env.world.is_parallel() {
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
    let Some((grads, share)) = local else {
        return Ok((st, None));
    };
    st.model = st.optim.step(lr, st.model, grads);
    st.ema = params::ema_update(st.ema, &st.model, decay);
    Ok((st, Some(share.terms)))
}

/// The metrics log: means over the steps since the last line.
pub(crate) struct Metrics {
    path: PathBuf,
    /// `None` on ranks other than 0, which count but do not write.
    file: Option<std::fs::File>,
    window: Vec<Losses>,
    /// Every step's gradient exchange since the last line.
    sync: Vec<SyncTime>,
    first_loss: Option<f64>,
    last_loss: Option<f64>,
    clock: Instant,
}

impl Metrics {
    /// Opens `metrics.jsonl`, cut back to step `start` (when `write`).
    fn open(run: &Path, start: usize, write: bool) -> Result<Self, TrainError> {
        let path = run.join(files::METRICS);
        let file = if write {
            truncate_metrics(&path, start)?;
            Some(dataset::own::append(&path)?)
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

    /// The metrics of a rank other than 0: counted, not written.
    fn counting() -> Self {
        Self {
            path: PathBuf::new(),
            file: None,
            window: Vec::new(),
            sync: Vec::new(),
            first_loss: None,
            last_loss: None,
            clock: Instant::now(),
        }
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
        let mean = |f: fn(&Losses) -> f64| self.window.iter().map(f).sum::<f64>() / n;
        let steps = self.sync.len().max(1) as f64;
        let ms = |f: fn(&SyncTime) -> std::time::Duration| {
            self.sync.iter().map(|t| f(t).as_secs_f64()).sum::<f64>() * 1e3 / steps
        };
        let log = StepLog {
            step: done,
            loss: mean(|w| w.loss),
            mse: mean(|w| w.mse),
            vb: mean(|w| w.vb),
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
    run: &dataset::own::OwnFolder,
    st: &RunState<M>,
    done: usize,
    world_size: usize,
) -> Result<(), TrainError> {
    let ck = Checkpoint {
        step: done,
        rng: st.rng,
        skipped: st.skipped,
        dir: files::step_dir(done),
        world_size,
        sha256: None,
    };
    write_checkpoint(run, &ck, &st.model, &st.ema, |p| {
        st.optim.save(p).map_err(|e| TrainError::Optimizer {
            op: crate::error::OptimizerOp::Save,
            path: p.to_path_buf(),
            detail: e.to_string(),
        })
    })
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
pub(crate) type Advanced = (Option<Losses>, Vec<crate::data::SkippedRow>, SyncTime);

/// Where and how a training run runs, beside what it trains: the device, the data-parallel
/// world, the threads a step is cut across, and the callback that sees every metrics line (and
/// may stop the run after a checkpoint by returning `Break`).
pub struct Job<'a> {
    /// The autodiff device to train on.
    pub device: &'a Device,
    /// This process's place in the data-parallel job (one process: `World::single()`).
    pub world: &'a World,
    /// The threads each step's batch is cut across on the CPU, its parts' forward and backward
    /// passes run at once (`run::split`): the cores this process may use; 1 on a GPU, whose
    /// ops are parallel already. Losses and weights agree with an uncut step's up to float
    /// rounding; a run resumed with the same threads ends bit-identical to an unbroken one.
    pub threads: usize,
    /// Sees every metrics line.
    pub on_log: &'a mut dyn FnMut(&StepLog) -> std::ops::ControlFlow<()>,
}

/// Validation of a run's state, every `eval_every` steps.
pub(crate) type Evaluator<'a, M> =
    &'a mut dyn FnMut(&RunState<M>) -> Result<Validation, TrainError>;

/// The loop every training run shares: from `st.start` to `cfg.steps`, `advance` takes one
/// step (drawing its batch); this records skipped rows and steps, writes metrics lines (seen by
/// `on_log`, which may stop the run) and checkpoints, and returns the summary.
///
/// In a data-parallel world every rank runs it in step: the ranks vote on stopping at each
/// metrics line, check at each checkpoint that their weights still equal rank 0's (resetting
/// any that drifted), and rank 0 alone writes.
#[allow(clippy::too_many_arguments)]
pub(crate) fn drive<M: Module>(
    run: Option<&dataset::own::OwnFolder>,
    cfg: &TrainConfig,
    st: RunState<M>,
    mut skipped_rows: SkippedLog,
    world: &World,
    mut advance: impl FnMut(&mut Option<RunState<M>>, usize) -> Result<Advanced, TrainError>,
    mut evaluate: Option<Evaluator<'_, M>>,
    split: &Split,
    on_log: &mut dyn FnMut(&StepLog) -> std::ops::ControlFlow<()>,
) -> Result<TrainSummary, TrainError> {
    let mut metrics = match run {
        Some(own) => Metrics::open(own.path(), st.start, world.is_root())?,
        None => Metrics::counting(),
    };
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
            if let Some(own) = run {
                checkpoint(own, st, done, world.size())?;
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
        threads: 1,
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

    use crate::pose::PoseUNetConfig;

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
}
