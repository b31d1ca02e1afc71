//! Stage-2 training: the stage-1 run's EMA weights inside a [`MotionUNet`] (temporal layers
//! fresh, so that it starts as stage 1 on every frame), fine-tuned on motion shards
//! (text-conditional: one of an example's captions at random each time, dropped to the null
//! text at `cond_drop`) and, in the same batches, on an unconditional motion set such as
//! GTA-Human (always the null text). Each example is a random window of at most
//! [`MotionTrainConfig::frames`] frames, moved to start above the origin, its ground
//! translation given as the step from the frame before ([`MotionTrainConfig::ground`]); a
//! batch is padded to its longest window and padded frames are masked (see
//! [`crate::motion::model`]) and left out of the loss, which is stage 1's hybrid loss over
//! every real frame. All frames are denoised at once.
//!
//! Everything else is stage 1's: AdamW with warm-up and cosine decay, EMA, NaN steps skipped
//! and counted, checkpoints with optimiser state from which a resumed run ends bit-identical
//! (the data order replays from the seed), the metrics log, skipped rows with their reasons.
//!
//! Run folder, beside stage 1's files: `config.json` is a [`MotionUNetConfig`], `motion.json`
//! the [`MotionRunRecord`] (the stage-1 run it started from, with the sha256 of its weights, the
//! window length and the unconditional share). Normalisation: the stage-1 run's means for the
//! rotation channels (the network's input space stays the one it was trained on), each std
//! widened to the motions' RMS distance from that mean where it is larger; the translation
//! channels' own, from the
//! motions' windows (stage 1's are image-space camera translations, which say nothing about a walk's
//! metres).

use std::ops::Range;
use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::tensor::TensorData;
use pose::POSE_DIM;
use serde::{Deserialize, Serialize};

use crate::collective::World;
use crate::data::Normalization;
use crate::diffusion::{Schedule, default_vb_weight, hybrid_loss};
use crate::error::TrainError;
use crate::motion::data::{
    Draw, GroundTranslation, MotionBatch, MotionData, MotionRow, scan_motions,
};
use crate::motion::model::{FrameMask, MotionUNet, MotionUNetConfig};
use crate::params;
use crate::pose::model::PoseUNetConfig;
use crate::rng::Rng;
use crate::run::config::TrainConfig;
use crate::run::driver::{
    Advanced, Job, Losses, RunState, StepEnv, TextCache, TrainSummary, agree, check_encoder,
    check_resumed_config, drive, load_optimizer, optimizer, share_split, share_state, update,
};
use crate::run::files::{
    Checkpoint, SkippedLog, TextEncoderRecord, is_motion_run, load_checkpoint_weights, read_json,
    recorded_ema_sha256, write_json,
};
use crate::run::split::{self, Part};
use crate::text::{TextBatch, TextEncoder};

/// Stage-2 settings beside [`TrainConfig`]; recorded in `motion.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionTrainConfig {
    /// The longest window of an example (frames at 20 fps).
    pub frames: usize,
    /// Share of each batch drawn from the unconditional set, when there is one.
    pub unconditional_share: f64,
    /// How the ground translation reaches the network: a new run's is
    /// [`GroundTranslation::Velocity`]; a run recorded without it used positions, and resumes
    /// and samples with them.
    #[serde(default = "GroundTranslation::recorded_before")]
    pub ground: GroundTranslation,
}

impl MotionTrainConfig {
    /// HumanML3D's `max_motion_length` (9.8 s at 20 fps): its longest clips fit whole.
    pub const FRAMES: usize = 196;
    /// A quarter of each batch unconditional: enough to keep the model's unconditional branch
    /// (which guidance subtracts) trained on the larger motion variety, while three quarters
    /// of the gradient stays text-conditional.
    pub const UNCONDITIONAL_SHARE: f64 = 0.25;

    /// Checks the settings against the model's limit.
    pub fn validate(&self, max_frames: usize) -> Result<(), TrainError> {
        if self.frames == 0 || self.frames > max_frames {
            return Err(TrainError::Config(format!(
                "frames = {}: must be in 1..={max_frames} (the model's max_frames)",
                self.frames
            )));
        }
        if !(0.0..1.0).contains(&self.unconditional_share) {
            return Err(TrainError::Config(format!(
                "unconditional_share = {}: must be in [0, 1)",
                self.unconditional_share
            )));
        }
        Ok(())
    }
}

impl Default for MotionTrainConfig {
    fn default() -> Self {
        Self {
            frames: Self::FRAMES,
            unconditional_share: Self::UNCONDITIONAL_SHARE,
            ground: GroundTranslation::Velocity,
        }
    }
}

/// `motion.json` of a stage-2 run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct MotionRunRecord {
    /// The stage-1 run the weights came from.
    pub init: PathBuf,
    /// sha256 of its `ema.safetensors` when this run started.
    pub init_ema_sha256: String,
    /// The stage-2 settings.
    pub config: MotionTrainConfig,
    /// Whether an unconditional set was given.
    pub unconditional: bool,
}

/// The stage-2 settings a run in `run` was started with, when it has a checkpoint to resume
/// from (`None`: a new run). A resumed run keeps what its flags do not set (its
/// [`MotionTrainConfig::ground`]).
pub fn recorded_config(run: &Path) -> Result<Option<MotionTrainConfig>, TrainError> {
    if !(run.join(crate::run::files::CHECKPOINT).is_file() && is_motion_run(run)) {
        return Ok(None);
    }
    let r: MotionRunRecord = read_json(&run.join(crate::run::files::MOTION))?;
    Ok(Some(r.config))
}

/// The files of a stage-1 run that stage 2 starts from, checked to be there.
fn check_init(init: &Path) -> Result<(), TrainError> {
    if !init.is_dir() {
        return Err(TrainError::Config(format!(
            "--init {}: no such run folder (a `tpp train pose` output)",
            init.display()
        )));
    }
    if is_motion_run(init) {
        return Err(TrainError::Config(format!(
            "--init {} is a stage-2 (motion) run; stage 2 starts from a stage-1 `tpp train pose` run",
            init.display()
        )));
    }
    for f in [
        crate::run::files::CONFIG,
        crate::run::files::NORMALIZATION,
        crate::run::files::TEXT_ENCODER,
        crate::run::files::CHECKPOINT,
        crate::run::files::EMA,
    ] {
        if !init.join(f).is_file() {
            return Err(TrainError::Config(format!(
                "--init {} is not a complete stage-1 run: it has no {f} (did its training write a checkpoint?)",
                init.display()
            )));
        }
    }
    Ok(())
}

/// Checks everything that can be checked before the run folder is touched.
fn check_inputs(
    data: &MotionData,
    init: &Path,
    cfg: &TrainConfig,
    mcfg: &MotionTrainConfig,
) -> Result<(), TrainError> {
    cfg.validate()?;
    mcfg.validate(MotionUNetConfig::MAX_FRAMES)?;
    if data.shards.is_empty() {
        return Err(TrainError::Config("no motion shards to train on".into()));
    }
    for s in data.shards.iter().chain(&data.unconditional) {
        if !dataset::motion::is_motion_shard(s) {
            return Err(TrainError::Data {
                path: s.clone(),
                detail: "not a motion shard (no tpp motion schema; pose shards train stage 1, with `tpp train pose`)".into(),
            });
        }
    }
    check_init(init)
}

/// What opening a stage-2 run needs besides the run folder.
struct Opening<'a> {
    init: &'a Path,
    data: &'a MotionData,
    cfg: &'a TrainConfig,
    mcfg: &'a MotionTrainConfig,
    encoder: &'a TextEncoder,
    device: &'a Device,
    /// The model the stage-1 run gives.
    model_cfg: MotionUNetConfig,
    text_record: TextEncoderRecord,
    record: MotionRunRecord,
    /// The stage-1 run's normalisation.
    stage1: Normalization,
    /// Every shard, conditional first.
    all: Vec<PathBuf>,
}

impl Opening<'_> {
    /// The validation split and held-out examples of the data (`share` of its clips).
    fn scan(&self, share: f64) -> Result<crate::motion::data::MotionScan, TrainError> {
        let examples = self
            .cfg
            .eval_captions
            .unwrap_or(crate::validation::MOTION_CAPTIONS);
        scan_motions(
            &self.stage1,
            &self.data.shards,
            self.encoder,
            self.stage1.frame()?,
            share,
            examples,
            self.mcfg,
        )
    }
}

/// Opens (fresh or resumed) a stage-2 run.
#[allow(clippy::too_many_arguments)]
fn open_run(
    run: &Path,
    init: &Path,
    data: &MotionData,
    cfg: &TrainConfig,
    mcfg: &MotionTrainConfig,
    encoder: &TextEncoder,
    text_dir: &Path,
    device: &Device,
) -> Result<(RunState<MotionUNet>, HeldMotions), TrainError> {
    let spatial_cfg: PoseUNetConfig = read_json(&init.join(crate::run::files::CONFIG))?;
    let model_cfg = MotionUNetConfig::of(spatial_cfg);
    model_cfg.validate()?;
    check_encoder(model_cfg.spatial.text_dim, encoder, text_dir)?;
    let o = Opening {
        init,
        data,
        cfg,
        mcfg,
        encoder,
        device,
        text_record: TextEncoderRecord::of(text_dir, encoder)?,
        record: MotionRunRecord {
            init: std::path::absolute(init).unwrap_or_else(|_| init.to_path_buf()),
            init_ema_sha256: dataset::hash_file(&init.join(crate::run::files::EMA))?.1,
            config: mcfg.clone(),
            unconditional: !data.unconditional.is_empty(),
        },
        model_cfg,
        stage1: read_json(&init.join(crate::run::files::NORMALIZATION))?,
        all: data
            .shards
            .iter()
            .chain(&data.unconditional)
            .cloned()
            .collect(),
    };
    if run.join(crate::run::files::CHECKPOINT).exists() {
        if !is_motion_run(run) {
            return Err(TrainError::Config(format!(
                "{} is a stage-1 run (it has a checkpoint but no motion.json): use another --out",
                run.display()
            )));
        }
        open_resumed(run, &o)
    } else {
        open_fresh(run, o)
    }
}

/// A new run: its record files, the stage-1 weights inside fresh temporal layers.
fn open_fresh(
    run: &Path,
    o: Opening<'_>,
) -> Result<(RunState<MotionUNet>, HeldMotions), TrainError> {
    let (cfg, device) = (o.cfg, o.device);
    let scan = o.scan(cfg.val_share)?;
    let norm = scan.norm;
    write_json(&run.join(crate::run::files::TEXT_ENCODER), &o.text_record)?;
    write_json(&run.join(crate::run::files::NORMALIZATION), &norm)?;
    write_json(&run.join(crate::run::files::CONFIG), &o.model_cfg)?;
    write_json(&run.join(crate::run::files::TRAIN), cfg)?;
    write_json(&run.join(crate::run::files::MOTION), &o.record)?;
    crate::run::files::DataRecord::write(run, &o.all, &scan.split)?;
    // The temporal layers' initial weights are drawn on the host, whatever the device.
    let ema_sha = recorded_ema_sha256(o.init)?;
    let model = params::init_on_host(cfg.seed, device, |d| {
        let spatial = params::load(
            o.model_cfg.spatial.init(d)?,
            &o.init.join(crate::run::files::EMA),
            ema_sha.as_deref(),
            d,
        )?;
        // Seeded after the load, as runs before the host rule were.
        d.seed(cfg.seed);
        MotionUNet::new(spatial, &o.model_cfg, d)
    })?;
    let model = params::name_ids(model);
    Ok((
        RunState {
            norm,
            ema: model.clone(),
            model,
            optim: optimizer(cfg),
            rng: Rng(cfg.seed),
            start: 0,
            skipped: 0,
        },
        (scan.split, scan.held_out),
    ))
}

/// A run with a checkpoint: refused unless it was started with the same model, settings,
/// encoder and data; the checkpoint's weights, optimiser and generator.
fn open_resumed(
    run: &Path,
    o: &Opening<'_>,
) -> Result<(RunState<MotionUNet>, HeldMotions), TrainError> {
    let split = crate::run::files::DataRecord::check(run, &o.all)?;
    check_resumed_config(run, o.cfg)?;
    let saved: MotionUNetConfig = read_json(&run.join(crate::run::files::CONFIG))?;
    let saved_record: MotionRunRecord = read_json(&run.join(crate::run::files::MOTION))?;
    read_json::<TextEncoderRecord>(&run.join(crate::run::files::TEXT_ENCODER))?
        .check(&o.text_record, run)?;
    if saved != o.model_cfg || saved_record.config != o.record.config {
        return Err(TrainError::Config(format!(
            "{} was started with another model or stage-2 config (see its config.json and motion.json); use another --out",
            run.display()
        )));
    }
    if saved_record.init_ema_sha256 != o.record.init_ema_sha256 {
        // --init is read at the start only, but its normalisation still shapes the held-out
        // examples: another run here would be used without a word.
        return Err(TrainError::Config(format!(
            "--init {} is not the stage-1 run {} was started from ({}, whose ema.safetensors \
             had sha256 {}; motion.json): resume with that --init, or use another --out",
            o.record.init.display(),
            run.display(),
            saved_record.init.display(),
            saved_record.init_ema_sha256
        )));
    }
    if saved_record.unconditional != o.record.unconditional {
        return Err(TrainError::Config(format!(
            "{} was started {} an unconditional set; resume it the same way",
            run.display(),
            if saved_record.unconditional {
                "with"
            } else {
                "without"
            }
        )));
    }
    let ck: Checkpoint = crate::run::files::read_checkpoint(run)?;
    let net = build(&saved, o.device)?;
    let dir = run.join(&ck.dir);
    let (model, ema) = load_checkpoint_weights(net, run, &ck, o.device)?;
    let held = match split.absent {
        Some(_) => (split, Vec::new()),
        None => {
            // The held-out examples again (the same by construction, on the recorded data).
            let scan = o.scan(split.share)?;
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
    Ok((
        RunState {
            norm: read_json(&run.join(crate::run::files::NORMALIZATION))?,
            model,
            ema,
            optim: load_optimizer(optimizer(o.cfg), &dir, ck.optimizer_sha256())?,
            rng: ck.rng,
            start: ck.step,
            skipped: ck.skipped,
        },
        held,
    ))
}

/// A stage-2 run's validation split and its held-out examples.
type HeldMotions = (crate::validation::Split, Vec<MotionRow>);

/// A motion U-Net of `cfg`'s architecture (weights to be loaded).
pub(crate) fn build(cfg: &MotionUNetConfig, device: &Device) -> Result<MotionUNet, TrainError> {
    let spatial = cfg.spatial.init(device)?;
    Ok(params::name_ids(MotionUNet::new(spatial, cfg, device)?))
}

/// One optimiser step on this rank's share (`env.part`) of a motion batch; `None` when the
/// loss is not finite (no update). Timesteps and noise are drawn for the whole global batch
/// and sliced, as in stage 1. The share is cut across `env.threads` by motions
/// ([`crate::run::split`]), each part padded only to its own longest motion: no real frame's
/// output depends on padding, and the loss sees real frames only.
fn step(
    mut st: RunState<MotionUNet>,
    env: &StepEnv<'_>,
    batch: MotionBatch,
    text: TextBatch,
    done: usize,
) -> Result<(RunState<MotionUNet>, Option<Losses>), TrainError> {
    let (schedule, cfg, device) = (env.schedule, env.cfg, env.device);
    let (b, f, g) = (batch.lengths.len(), batch.frames, cfg.batch_size);
    let t: Vec<usize> = (0..g).map(|_| st.rng.below(cfg.diffusion_steps)).collect();
    let noise: Vec<f32> = (0..g * f * POSE_DIM).map(|_| st.rng.normal()).collect();
    let part = env.part.clone();
    let t = &t[part.clone()];
    let noise = &noise[part.start * f * POSE_DIM..part.end * f * POSE_DIM];
    let vb_weight = cfg
        .vb_weight
        .unwrap_or_else(|| default_vb_weight(cfg.diffusion_steps));
    // The first `pf` frames of each motion in `r`, `[|r|·pf, 135]`.
    let frames_of = |v: &[f32], r: &Range<usize>, pf: usize| {
        let mut out = Vec::with_capacity(r.len() * pf * POSE_DIM);
        for m in r.clone() {
            out.extend_from_slice(&v[m * f * POSE_DIM..(m * f + pf) * POSE_DIM]);
        }
        Tensor::<2>::from_data(TensorData::new(out, [r.len() * pf, POSE_DIM]), device)
    };
    let loss_of = |model: &MotionUNet, r: Range<usize>| {
        let lengths = &batch.lengths[r.clone()];
        let pf = lengths.iter().copied().max().unwrap_or(1).clamp(1, f);
        let t = &t[r.clone()];
        let t_rows: Vec<usize> = t.iter().flat_map(|&s| std::iter::repeat_n(s, pf)).collect();
        let (x0, noise) = (frames_of(&batch.x, &r, pf), frames_of(noise, &r, pf));
        let mask = FrameMask::new(lengths, pf, device);
        let text = text.rows(r.clone());
        let xt = schedule.q_sample(x0.clone(), &t_rows, noise.clone());
        let ctx = model.text_context(text.tokens, text.mask);
        let out = model.forward(xt.clone(), &mask, t, &ctx, text.pooled);
        // The loss sees real frames only.
        let real = FrameMask::real_rows(lengths, pf);
        let real_t: Vec<usize> = real.iter().map(|&r| t_rows[r as usize]).collect();
        let n = real.len();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(real, [n]), device);
        let pick = |x: Tensor<2>| x.select(0, idx.clone());
        Part {
            terms: hybrid_loss(
                schedule,
                pick(out),
                pick(x0),
                pick(xt),
                pick(noise),
                &real_t,
                vb_weight,
            ),
            rows: n,
        }
    };
    let ranges = split::parts(b, f, env.threads);
    let local = split::gradients(&st.model, &ranges, &loss_of)?;
    update(st, local, done, env)
}

/// Everything checked before a run starts, on every rank: the inputs, the settings (stage 2's
/// default lr), that all ranks agree; the stage-1 run's text encoder (from `text_dir` when
/// given) and its folder, and the motion model the stage-1 run's config gives.
#[allow(clippy::too_many_arguments)]
fn prepare(
    data: &MotionData,
    init: &Path,
    run: &Path,
    cfg: &TrainConfig,
    mcfg: &MotionTrainConfig,
    text_dir: Option<&Path>,
    device: &Device,
    world: &World,
) -> Result<(TrainConfig, PathBuf, TextEncoder, MotionUNetConfig), TrainError> {
    check_init(init)?;
    let spatial: PoseUNetConfig = read_json(&init.join(crate::run::files::CONFIG))?;
    // Unset, stage 2's lr is a third of stage 1's for its network (fine-tuning: at stage 1's
    // 3e-3 the demo's tiny stage-2 run collapsed within 300 steps to an output that no longer
    // depended on the timestep or the text; at 1e-3 it learns, and the stage-2 test's
    // retrieval is R@1 1.0).
    let cfg = cfg.with_default_lr(spatial.default_lr() / 3.0);
    check_inputs(data, init, &cfg, mcfg)?;
    cfg.check_world(world)?;
    agree(world, &(&cfg, mcfg, data, init, text_dir, run))?;
    let recorded: TextEncoderRecord = read_json(&init.join(crate::run::files::TEXT_ENCODER))?;
    let text_dir = text_dir.unwrap_or(&recorded.dir).to_path_buf();
    // Loaded as sampling loads a run's encoder: found by the record, refused if it is another.
    let encoder = crate::sampling::load_encoder(init, Some(&text_dir), device)?;
    Ok((cfg, text_dir, encoder, MotionUNetConfig::of(spatial)))
}

/// Trains (or resumes) a stage-2 run in `run`, starting from the stage-1 run `init`, on
/// `data`. The text encoder is the stage-1 run's (from `text_dir` when given: refused if it is
/// another). `on_log` sees every metrics line and may stop the run after a checkpoint.
pub fn train_motion(
    data: &MotionData,
    init: &Path,
    run: &Path,
    cfg: &TrainConfig,
    mcfg: &MotionTrainConfig,
    text_dir: Option<&Path>,
    job: Job<'_>,
) -> Result<TrainSummary, TrainError> {
    let Job {
        device,
        world,
        threads,
        on_log,
    } = job;
    let (cfg, text_dir, encoder, model_cfg) =
        prepare(data, init, run, cfg, mcfg, text_dir, device, world)?;
    let cfg = &cfg;
    // Rank 0 alone writes the run: it claims the folder (locked, resolved once) for the run.
    let own = match world.is_root() {
        true => Some(crate::run::files::claim_run(run)?),
        false => None,
    };
    let run = own.as_ref().map_or(run, |o| o.path());
    let (root, held) = match world.is_root() {
        true => {
            let (st, held) = open_run(run, init, data, cfg, mcfg, &encoder, &text_dir, device)?;
            (Some(st), Some(held))
        }
        false => (None, None),
    };
    let st = share_state(world, root, cfg, || build(&model_cfg, device))?;
    let split = share_split(world, held.as_ref().map(|h| &h.0))?;
    mcfg.validate(model_cfg.max_frames)?;
    let frame = st.norm.frame()?;
    let schedule = Schedule::cosine(cfg.diffusion_steps);
    let mut draw = Draw::new(data, cfg, frame, &split);
    draw.replay(st.start, &encoder, &st.norm, cfg, mcfg)?;
    let mut cache = TextCache::new(cfg.text_cache);
    let skipped_rows = SkippedLog::for_rank(&run.join(crate::run::files::SKIPPED_ROWS), world)?;
    let env = StepEnv::new(&schedule, cfg, device, world, threads);
    let mut validate = match held {
        Some((split, rows)) if split.absent.is_none() => Some(
            crate::motion::validate::MotionValidation::new(
                rows, &st.norm, &encoder, cfg, mcfg, device,
            )?
            .with_threads(env.threads),
        ),
        _ => None,
    };
    let sched = &schedule;
    let mut evaluate = validate
        .as_mut()
        .map(|v| move |st: &RunState<MotionUNet>| v.run(&st.model, &st.ema, sched));
    let advance =
        |slot: &mut Option<RunState<MotionUNet>>, done: usize| -> Result<Advanced, TrainError> {
            let st = slot.take().expect("state is put back after every step");
            // The whole global batch on every rank, then this rank's share of it.
            let batch = draw
                .batch(&encoder, &st.norm, cfg, mcfg)?
                .share(env.part.clone());
            let text = cache.batch(&encoder, &batch.captions, device)?;
            let (next, terms) = step(st, &env, batch, text, done)?;
            *slot = Some(next);
            Ok((terms, draw.take_skipped(), env.sync.take()))
        };
    let evaluator = evaluate.as_mut().map(|e| {
        e as &mut dyn FnMut(
            &RunState<MotionUNet>,
        ) -> Result<crate::validation::Validation, TrainError>
    });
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

    #[test]
    fn frames_and_shares_outside_their_range_are_refused_by_name() {
        let ok = MotionTrainConfig::default();
        assert!(ok.validate(1024).is_ok());
        for (c, want) in [
            (
                MotionTrainConfig {
                    frames: 0,
                    ..ok.clone()
                },
                "frames = 0",
            ),
            (
                MotionTrainConfig {
                    frames: 2000,
                    ..ok.clone()
                },
                "frames = 2000",
            ),
            (
                MotionTrainConfig {
                    unconditional_share: 1.0,
                    ..ok.clone()
                },
                "unconditional_share = 1",
            ),
            (
                MotionTrainConfig {
                    unconditional_share: f64::NAN,
                    ..ok.clone()
                },
                "unconditional_share = NaN",
            ),
        ] {
            let e = c.validate(1024).expect_err(want).to_string();
            assert!(e.contains(want), "{want}: {e}");
        }
    }

    #[test]
    fn a_motion_record_without_the_ground_choice_reads_as_positions_and_a_new_one_is_velocity() {
        let old = r#"{"frames": 24, "unconditional_share": 0.25}"#;
        let c: MotionTrainConfig = serde_json::from_str(old).expect("reads");
        assert_eq!(c.ground, GroundTranslation::Position);
        let new = MotionTrainConfig::default();
        assert_eq!(new.ground, GroundTranslation::Velocity);
        let json = serde_json::to_string(&new).expect("writes");
        assert!(json.contains(r#""ground":"velocity""#), "{json}");
        let back: MotionTrainConfig = serde_json::from_str(&json).expect("reads");
        assert_eq!(back, new);
    }
}
