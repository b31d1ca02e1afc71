//! Stage-1 training, at its seams (open or resume a run → draw a batch → step → log →
//! checkpoint): shards → normalised pose batches with their captions' text embeddings (a
//! caption dropped to the null text for classifier-free guidance at a set rate) → v-prediction
//! hybrid loss, through the shared loop of [`crate::run`].
//!
//! Run folder: `config.json` (the U-Net), `train.json` (this config), `normalization.json`,
//! `text_encoder.json` (which encoder, with checksums of its config and tokenizer),
//! `checkpoints/step-NNNNNNNN/{model,ema}.safetensors` + `optimizer.bin` (the latest
//! checkpoint), `checkpoint.json` (written after them: the step and the folder a resumed run
//! loads; older step folders are deleted only after it), `model.safetensors` and
//! `ema.safetensors` (copies of the latest, for sampling), `metrics.jsonl`, and
//! `skipped_rows.jsonl` (shard rows left out, each with its reason: a caption that tokenises
//! to nothing, a non-finite pose). The data stream is [`crate::data`], the run folder's other
//! files [`crate::run::files`].

use std::ops::Range;
use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::tensor::TensorData;
use pose::POSE_DIM;

use crate::data::{Normalization, PoseRow, ShardStream};
use crate::diffusion::{Schedule, default_vb_weight, hybrid_loss};
use crate::error::TrainError;
use crate::params;
use crate::pose::model::{PoseUNet, PoseUNetConfig};
use crate::rng::Rng;
use crate::run::config::{TrainConfig, salt};
use crate::run::driver::{
    Job, Losses, RunState, StepEnv, TextCache, TrainSummary, agree, check_encoder,
    check_resumed_config, drive, load_optimizer, optimizer, share_split, share_state, update,
};
use crate::run::files::{Checkpoint, SkippedLog, TextEncoderRecord, read_json, write_json};
use crate::run::split::{self, Part};
use crate::text::{TextBatch, TextEncoder};
use crate::validation::{Split, Validation};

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
) -> Result<(RunState<PoseUNet>, Held), TrainError> {
    let text_record = TextEncoderRecord::of(text_dir, encoder)?;
    let text_path = run.join(crate::run::files::TEXT_ENCODER);
    if text_path.exists() {
        read_json::<TextEncoderRecord>(&text_path)?.check(&text_record, run)?;
    } else {
        write_json(&text_path, &text_record)?;
    }
    if !run.join(crate::run::files::CHECKPOINT).exists() {
        return open_fresh(run, shards, model_cfg, cfg, encoder, device);
    }
    if crate::run::files::is_motion_run(run) {
        return Err(TrainError::Config(format!(
            "{} is a stage-2 (motion) run: resume it with `tpp train motion`, or use another --out",
            run.display()
        )));
    }
    open_resumed(run, shards, model_cfg, cfg, encoder, device)
}

/// A new run: the data scanned (normalisation, validation split), its record files, seeded
/// initial weights.
fn open_fresh(
    run: &Path,
    shards: &[PathBuf],
    model_cfg: &PoseUNetConfig,
    cfg: &TrainConfig,
    encoder: &TextEncoder,
    device: &Device,
) -> Result<(RunState<PoseUNet>, Held), TrainError> {
    // New runs train in the training frame (y up, facing +z), as stage 2 does.
    let frame = pose::frame::Frame::Training;
    let scan = crate::data::scan_poses(shards, encoder, frame, cfg.val_share)?;
    write_json(&run.join(crate::run::files::NORMALIZATION), &scan.norm)?;
    write_json(&run.join(crate::run::files::CONFIG), model_cfg)?;
    write_json(&run.join(crate::run::files::TRAIN), cfg)?;
    crate::run::files::DataRecord::write(run, shards, &scan.split)?;
    // The initial weights come from the seed too, drawn on the host whatever the device.
    let model = params::name_ids(params::init_on_host(cfg.seed, device, |d| {
        model_cfg.init(d)
    })?);
    let ema = model.clone();
    let st = RunState {
        norm: scan.norm,
        model,
        ema,
        optim: optimizer(cfg),
        rng: Rng(cfg.seed),
        start: 0,
        skipped: 0,
    };
    Ok((st, (scan.split, scan.held_out)))
}

/// A run with a checkpoint, refused unless it was started with the same model, settings and
/// data: the checkpoint's weights, optimiser and generator, and the held-out rows again.
fn open_resumed(
    run: &Path,
    shards: &[PathBuf],
    model_cfg: &PoseUNetConfig,
    cfg: &TrainConfig,
    encoder: &TextEncoder,
    device: &Device,
) -> Result<(RunState<PoseUNet>, Held), TrainError> {
    let split = crate::run::files::DataRecord::check(run, shards)?;
    check_resumed_config(run, cfg)?;
    let ck: Checkpoint = crate::run::files::read_checkpoint(run)?;
    let saved: PoseUNetConfig = read_json(&run.join(crate::run::files::CONFIG))?;
    if &saved != model_cfg {
        return Err(TrainError::Config(format!(
            "{} was started with another model config; use another --out",
            run.display()
        )));
    }
    let norm = read_json::<Normalization>(&run.join(crate::run::files::NORMALIZATION))?;
    // The held-out rows again (the same by construction: the data is the recorded data).
    let held = match split.absent {
        Some(_) => (split, Vec::new()),
        None => {
            let scan = crate::data::scan_poses(shards, encoder, norm.frame()?, split.share)?;
            if scan.split.keys != split.keys {
                return Err(TrainError::Config(format!(
                    "{}: the data no longer gives the validation split its data.json records; \
                     resume it with the same data, or use another --out",
                    run.display()
                )));
            }
            (split, scan.held_out)
        }
    };
    let net = model_cfg.init(device)?;
    let dir = run.join(&ck.dir);
    let (model, ema) = crate::run::files::load_checkpoint_weights(net, run, &ck, device)?;
    let optim = load_optimizer(optimizer(cfg), &dir, ck.optimizer_sha256())?;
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

/// One batch: normalised poses `[b × 135]` and captions (dropped to the null text at
/// `cond_drop`).
fn draw_batch(
    stream: &mut ShardStream,
    encoder: &TextEncoder,
    st: &mut RunState<PoseUNet>,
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
/// any size trains on what one process would) and sliced. The share is cut across
/// `env.threads` ([`crate::run::split`]).
fn step(
    mut st: RunState<PoseUNet>,
    env: &StepEnv<'_>,
    batch: (Vec<f32>, TextBatch),
    done: usize,
) -> Result<(RunState<PoseUNet>, Option<Losses>), TrainError> {
    let (schedule, cfg, device) = (env.schedule, env.cfg, env.device);
    let (poses, text) = batch;
    let g = cfg.batch_size;
    let t: Vec<usize> = (0..g).map(|_| st.rng.below(cfg.diffusion_steps)).collect();
    let noise: Vec<f32> = (0..g * POSE_DIM).map(|_| st.rng.normal()).collect();
    let part = env.part.clone();
    let t = &t[part.clone()];
    let noise = &noise[part.start * POSE_DIM..part.end * POSE_DIM];
    let vb_weight = cfg
        .vb_weight
        .unwrap_or_else(|| default_vb_weight(cfg.diffusion_steps));
    let rows = |v: &[f32], r: &Range<usize>| {
        let v = v[r.start * POSE_DIM..r.end * POSE_DIM].to_vec();
        Tensor::<2>::from_data(TensorData::new(v, [r.len(), POSE_DIM]), device)
    };
    let loss_of = |model: &PoseUNet, r: Range<usize>| {
        let (x0, noise) = (rows(&poses, &r), rows(noise, &r));
        let t = &t[r.clone()];
        let text = text.rows(r.clone());
        let xt = schedule.q_sample(x0.clone(), t, noise.clone());
        let out = model.forward(xt.clone(), t, text.tokens, text.mask, text.pooled);
        Part {
            terms: hybrid_loss(schedule, out, x0, xt, noise, t, vb_weight),
            rows: r.len(),
        }
    };
    let ranges = split::parts(part.len(), 1, env.threads);
    let local = split::gradients(&st.model, &ranges, &loss_of)?;
    update(st, local, done, env)
}

/// The stream of training rows (the held-out ones left out), advanced past what the steps
/// before `st.start` drew: the data order replays from the seed, so a resumed run draws the
/// batches it would have.
fn pose_stream(
    shards: Vec<PathBuf>,
    cfg: &TrainConfig,
    st: &RunState<PoseUNet>,
    split: &Split,
    encoder: &TextEncoder,
) -> Result<ShardStream, TrainError> {
    let mut stream = ShardStream::new(
        shards,
        cfg.shuffle_buffer,
        Rng(cfg.seed ^ salt::POSE_STREAM),
        st.norm.frame()?,
    )
    .holding_out(std::sync::Arc::new(split.key_set()));
    for _ in 0..st.start * cfg.batch_size {
        stream.next_row(encoder)?;
    }
    Ok(stream)
}

/// Trains (or resumes) a run in `run` on `shards` with the text encoder in `text_dir`.
/// `on_log` sees every metrics line (for a progress bar); returning `Break` stops the run after
/// a checkpoint (e.g. on Ctrl-C), and the next call resumes it.
///
/// In a data-parallel `world` every rank calls this with the same arguments; `cfg.batch_size`
/// is the global batch. Only rank 0 reads or writes `run`; a stop on any rank stops all of
/// them at the same step. An error on one rank leaves the others waiting in a collective: the
/// caller ends the job ([`crate::collective::World::abort`]).
pub fn train(
    shards: Vec<PathBuf>,
    run: &Path,
    model_cfg: &PoseUNetConfig,
    cfg: &TrainConfig,
    text_dir: &Path,
    job: Job<'_>,
) -> Result<TrainSummary, TrainError> {
    let Job {
        device,
        world,
        threads,
        on_log,
    } = job;
    let cfg = &cfg.with_default_lr(model_cfg.default_lr());
    check_inputs(&shards, cfg, run)?;
    cfg.check_world(world)?;
    agree(world, &(cfg, model_cfg, &shards, text_dir, run))?;
    let encoder = TextEncoder::load(text_dir, device)?;
    check_encoder(model_cfg.text_dim, &encoder, text_dir)?;
    // Rank 0 alone writes the run: it claims the folder (locked, resolved once) for the run.
    let own = match world.is_root() {
        true => Some(crate::run::files::claim_run(run)?),
        false => None,
    };
    let run = own.as_ref().map_or(run, |o| o.path());
    let (root, held) = match world.is_root() {
        true => {
            let (st, held) = open_run(run, &shards, model_cfg, cfg, &encoder, text_dir, device)?;
            (Some(st), Some(held))
        }
        false => (None, None),
    };
    let st = share_state(world, root, cfg, || {
        Ok(params::name_ids(model_cfg.init(device)?))
    })?;
    let split = share_split(world, held.as_ref().map(|h| &h.0))?;
    let schedule = Schedule::cosine(cfg.diffusion_steps);
    let mut stream = pose_stream(shards, cfg, &st, &split, &encoder)?;
    let mut cache = TextCache::new(cfg.text_cache);
    let skipped_rows = SkippedLog::for_rank(&run.join(crate::run::files::SKIPPED_ROWS), world)?;
    let env = StepEnv::new(&schedule, cfg, device, world, threads);
    let mut validate = match held {
        Some((split, rows)) if split.absent.is_none() => Some(
            crate::pose::validate::PoseValidation::new(rows, &st.norm, &encoder, cfg, device)?
                .with_threads(env.threads),
        ),
        _ => None,
    };
    let sched = &schedule;
    let mut evaluate = validate
        .as_mut()
        .map(|v| move |st: &RunState<PoseUNet>| v.run(&st.model, &st.ema, sched));
    let advance = |st: &mut Option<RunState<PoseUNet>>, done: usize| {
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
        .map(|e| e as &mut dyn FnMut(&RunState<PoseUNet>) -> Result<Validation, TrainError>);
    let summary = drive(
        own.as_ref(),
        cfg,
        st,
        skipped_rows,
        world,
        advance,
        evaluator,
        &split,
        on_log,
    )?;
    Ok(TrainSummary {
        threads: env.threads,
        ..summary
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collective::World;
    use burn::optim::AdamWConfig;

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
        let env = StepEnv::new(&schedule, &cfg, &device, &world, 1);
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
}
