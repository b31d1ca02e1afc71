//! Stage-2 training: the stage-1 run's EMA weights inside a [`MotionUNet`] (temporal layers
//! fresh, so that it starts as stage 1 on every frame), fine-tuned on motion shards
//! (text-conditional: one of an example's captions at random each time, dropped to the null
//! text at `cond_drop`) and, in the same batches, on an unconditional motion set such as
//! GTA-Human (always the null text). Each example is a random window of at most
//! [`MotionTrainConfig::frames`] frames, moved to start above the origin; a batch is padded to its longest window and padded
//! frames are masked (see [`crate::motion::model`]) and left out of the loss, which is stage 1's
//! hybrid loss over every real frame. All frames are denoised at once.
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

use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::tensor::TensorData;
use pose::frame::Frame;
use pose::{POSE_DIM, Pose, TRANSLATION};
use serde::{Deserialize, Serialize};

use crate::collective::World;
use crate::data::{Normalization, ShardRows, ShardStream, SkippedRow};
use crate::diffusion::{Schedule, default_vb_weight, hybrid_loss};
use crate::error::TrainError;
use crate::motion::model::{FrameMask, MotionUNet, MotionUNetConfig};
use crate::params;
use crate::pose::model::PoseUNetConfig;
use crate::rng::Rng;
use crate::run::config::{TrainConfig, salt};
use crate::run::driver::{
    Advanced, Losses, RunState, StepEnv, StepLog, TextCache, TrainSummary, agree, check_encoder,
    check_resumed_config, drive, load_optimizer, optimizer, share_split, share_state, update,
};
use crate::run::files::{
    Checkpoint, SkippedLog, TextEncoderRecord, is_motion_run, load_checkpoint_weights, read_json,
    recorded_ema_sha256, write_json,
};
use crate::text::{TextBatch, TextEncoder};

/// Stage-2 settings beside [`TrainConfig`]; recorded in `motion.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionTrainConfig {
    /// The longest window of an example (frames at 20 fps).
    pub frames: usize,
    /// Share of each batch drawn from the unconditional set, when there is one.
    pub unconditional_share: f64,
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
        }
    }
}

/// `motion.json` of a stage-2 run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionRunRecord {
    /// The stage-1 run the weights came from.
    pub init: PathBuf,
    /// sha256 of its `ema.safetensors` when this run started.
    pub init_ema_sha256: String,
    /// The stage-2 settings.
    pub config: MotionTrainConfig,
    /// Whether an unconditional set was given.
    pub unconditional: bool,
}

/// What stage 2 trains on.
#[derive(Debug, Clone, Serialize)]
pub struct MotionData {
    /// Text-conditional motion shards (`tpp motion import`).
    pub shards: Vec<PathBuf>,
    /// Unconditional motion shards (e.g. GTA-Human), possibly none.
    pub unconditional: Vec<PathBuf>,
}

/// A motion example as training uses it.
#[derive(Debug, Clone)]
pub struct MotionRow {
    /// The example's key.
    pub key: String,
    /// The clip it comes from ([`crate::validation::clip_of`]): the validation split holds
    /// out whole clips, their mirror images and sub-ranges with them.
    pub clip: String,
    /// The captions that have tokens (none: the null text).
    pub captions: Vec<String>,
    /// The frames, in the run's frame.
    pub frames: Vec<Pose>,
}

fn read_with(
    path: &Path,
    enc: &TextEncoder,
    frame: Frame,
    conditional: bool,
) -> Result<ShardRows<MotionRow>, TrainError> {
    let records = dataset::motion::read_motion_rows(path).map_err(|e| TrainError::Data {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })?;
    let (mut rows, mut skipped) = (Vec::with_capacity(records.len()), Vec::new());
    for (i, r) in records.into_iter().enumerate() {
        // A row that does not fit the schema (a frame of the wrong length, a null) is left out.
        let r = match r {
            Ok(r) => r,
            Err(p) => {
                skipped.push(SkippedRow {
                    shard: path.to_path_buf(),
                    row: i,
                    key: p.key,
                    reason: "malformed_row".into(),
                });
                continue;
            }
        };
        let mut skip = |reason: &str| {
            skipped.push(SkippedRow {
                shard: path.to_path_buf(),
                row: i,
                key: r.key.clone(),
                reason: reason.into(),
            })
        };
        if r.pose.is_empty() {
            skip("empty_motion");
            continue;
        }
        if r.pose.iter().flatten().any(|v| !v.is_finite()) {
            skip("non_finite_pose");
            continue;
        }
        if r.pose.iter().any(|p| pose::pose_problem(p).is_some()) {
            skip("implausible_pose");
            continue;
        }
        let captions: Vec<String> = if conditional && !r.captions.is_empty() {
            let refs: Vec<&str> = r.captions.iter().map(String::as_str).collect();
            let counts = enc.content_tokens(&refs)?;
            let kept: Vec<String> = r
                .captions
                .iter()
                .zip(counts)
                .filter(|(_, n)| *n > 0)
                .map(|(c, _)| c.clone())
                .collect();
            if kept.is_empty() {
                skip("caption_without_tokens");
                continue;
            }
            kept
        } else {
            Vec::new()
        };
        let frames = r
            .pose
            .iter()
            .map(|p| pose::frame::convert(p, Frame::Training, frame))
            .collect();
        let clip = crate::validation::clip_of(&r.key, r.mirrored).to_string();
        rows.push(MotionRow {
            key: r.key,
            clip,
            captions,
            frames,
        });
    }
    Ok((rows, skipped))
}

/// The conditional reader: captions without tokens are dropped, an example with captions but
/// none usable is skipped (`caption_without_tokens`); one without any captions trains with the
/// null text.
pub fn read_motions(
    path: &Path,
    enc: &TextEncoder,
    frame: Frame,
) -> Result<ShardRows<MotionRow>, TrainError> {
    read_with(path, enc, frame, true)
}

/// The unconditional reader: captions are ignored.
pub fn read_unconditional(
    path: &Path,
    enc: &TextEncoder,
    frame: Frame,
) -> Result<ShardRows<MotionRow>, TrainError> {
    read_with(path, enc, frame, false)
}

impl crate::data::Grouped for MotionRow {
    fn group(&self) -> &str {
        &self.clip
    }
}

/// The motion data scanned before a run: the normalisation of the clips training sees, the
/// validation split (by clip) and one held-out example of each of the first held-out clips
/// (smallest hash first; the example of smallest key), at most `examples`.
pub(crate) struct MotionScan {
    pub(crate) norm: Normalization,
    pub(crate) split: crate::validation::Split,
    pub(crate) held_out: Vec<MotionRow>,
}

/// Two passes over the conditional shards: the clips (for the split), then the normalisation
/// without the held-out clips and their examples.
pub(crate) fn scan_motions(
    stage1: &Normalization,
    shards: &[PathBuf],
    enc: &TextEncoder,
    frame: Frame,
    share: f64,
    examples: usize,
    window_len: usize,
) -> Result<MotionScan, TrainError> {
    let mut clips = std::collections::BTreeSet::new();
    for s in shards {
        clips.extend(read_motions(s, enc, frame)?.0.into_iter().map(|r| r.clip));
    }
    let mut select = crate::validation::Selector::<()>::default();
    clips.iter().for_each(|c| select.offer(c, ()));
    let (split, _) = select.finish(share, "clips");
    let held = split.key_set();
    let rank: std::collections::HashMap<&str, usize> = split
        .keys
        .iter()
        .take(examples)
        .enumerate()
        .map(|(i, k)| (k.as_str(), i))
        .collect();
    let mut chosen: Vec<Option<MotionRow>> = vec![None; rank.len()];
    let norm = motion_normalization(stage1, shards, enc, frame, window_len, |row| {
        if let Some(&i) = rank.get(row.clip.as_str())
            && chosen[i].as_ref().is_none_or(|c| row.key < c.key)
            && !row.captions.is_empty()
        {
            chosen[i] = Some(row.clone());
        }
        held.contains(&row.clip)
    })?;
    Ok(MotionScan {
        norm,
        split,
        held_out: chosen.into_iter().flatten().collect(),
    })
}

/// Frames `start..start + len` of a motion, moved over the ground so that the window starts
/// above the origin (x = z = 0 of the training frame; the height is kept), as HumanML3D's
/// clips do: where a window was cut from a long walk says nothing about its text, and absolute
/// positions metres along would swamp the translation channels.
pub(crate) fn window(frames: &[Pose], start: usize, len: usize) -> Vec<Pose> {
    let (x, z) = (TRANSLATION.start, TRANSLATION.start + 2);
    let Some(first) = frames.get(start).filter(|_| len > 0) else {
        return Vec::new();
    };
    let (x0, z0) = (first[x], first[z]);
    frames[start..start + len]
        .iter()
        .map(|p| {
            let mut p = *p;
            p[x] -= x0;
            p[z] -= z0;
            p
        })
        .collect()
}

/// The stage-1 normalisation adapted to the motions: the translation channels' mean and std
/// taken over every frame of the motions; each rotation channel keeps the stage-1 mean, and its
/// std widens to the motions' RMS distance from that mean where that is larger, so that a
/// channel the stage-1 poses barely varied, or where they sat elsewhere (a small or synthetic
/// pose set), does not blow the motions' values up: they stay within a few units. Rows the
/// reader skips are left out, and so are the clips `held_out` names (the validation set).
fn motion_normalization(
    stage1: &Normalization,
    shards: &[PathBuf],
    enc: &TextEncoder,
    frame: Frame,
    window_len: usize,
    mut held_out: impl FnMut(&MotionRow) -> bool,
) -> Result<Normalization, TrainError> {
    let (mut sum, mut sq, mut n) = (vec![0f64; POSE_DIM], vec![0f64; POSE_DIM], 0f64);
    for s in shards {
        for row in read_motions(s, enc, frame)?.0 {
            if held_out(&row) {
                continue;
            }
            // Windows as training draws them (translation from each window's start), at up
            // to eight evenly spaced starts per clip.
            let len = row.frames.len().min(window_len.max(1));
            let last = row.frames.len() - len;
            let starts = (last + 1).min(8);
            for i in 0..starts {
                let start = if starts == 1 {
                    0
                } else {
                    i * last / (starts - 1)
                };
                for p in window(&row.frames, start, len) {
                    for (k, &v) in p.iter().enumerate() {
                        sum[k] += v as f64;
                        sq[k] += v as f64 * v as f64;
                    }
                    n += 1.0;
                }
            }
        }
    }
    if n == 0.0 {
        return Err(TrainError::Data {
            path: shards.first().cloned().unwrap_or_default(),
            detail: "the motion shards hold no trainable example (see skipped_rows.jsonl)".into(),
        });
    }
    let mut norm = stage1.clone();
    // Constant in the motions, not in stage 1's poses: decided again here.
    norm.constant.clear();
    for k in 0..POSE_DIM {
        let mean = sum[k] / n;
        let sd = (sq[k] / n - mean * mean).max(0.0).sqrt();
        if TRANSLATION.contains(&k) {
            norm.mean[k] = mean as f32;
            norm.std[k] = if sd < 1e-6 { 1.0 } else { sd as f32 };
            if sd < 1e-6 {
                norm.constant.push(k);
            }
        } else {
            // The motions' RMS distance from the stage-1 mean: their own spread and how far
            // their mean sits from stage 1's.
            let shift = mean - norm.mean[k] as f64;
            let rms = (sd * sd + shift * shift).sqrt();
            if rms > norm.std[k] as f64 {
                norm.std[k] = rms as f32;
            }
            if rms < 1e-6 {
                norm.constant.push(k);
            }
        }
    }
    norm.frame = frame.name().into();
    Ok(norm)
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
        "config.json",
        "normalization.json",
        "text_encoder.json",
        "checkpoint.json",
        "ema.safetensors",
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
) -> Result<(RunState<MotionUNet>, MotionUNetConfig, HeldMotions), TrainError> {
    let spatial_cfg: PoseUNetConfig = read_json(&init.join("config.json"))?;
    let model_cfg = MotionUNetConfig::of(spatial_cfg);
    model_cfg.validate().map_err(TrainError::Config)?;
    check_encoder(model_cfg.spatial.text_dim, encoder, text_dir)?;
    let text_record = TextEncoderRecord::of(text_dir, encoder)?;
    let record = MotionRunRecord {
        init: std::path::absolute(init).unwrap_or_else(|_| init.to_path_buf()),
        init_ema_sha256: dataset::hash_file(&init.join("ema.safetensors"))?.1,
        config: mcfg.clone(),
        unconditional: !data.unconditional.is_empty(),
    };
    crate::run::files::claim_run(run)?;
    let ckpt_path = run.join("checkpoint.json");
    let all: Vec<PathBuf> = data
        .shards
        .iter()
        .chain(&data.unconditional)
        .cloned()
        .collect();
    if ckpt_path.exists() {
        if !is_motion_run(run) {
            return Err(TrainError::Config(format!(
                "{} is a stage-1 run (it has a checkpoint but no motion.json): use another --out",
                run.display()
            )));
        }
    }
    let examples = cfg
        .eval_captions
        .unwrap_or(crate::validation::MOTION_CAPTIONS);
    let stage1: Normalization = read_json(&init.join("normalization.json"))?;
    let frame = stage1.frame()?;
    if !ckpt_path.exists() {
        let scan = scan_motions(
            &stage1,
            &data.shards,
            encoder,
            frame,
            cfg.val_share,
            examples,
            mcfg.frames,
        )?;
        let norm = scan.norm;
        write_json(&run.join("text_encoder.json"), &text_record)?;
        write_json(&run.join("normalization.json"), &norm)?;
        write_json(&run.join("config.json"), &model_cfg)?;
        write_json(&run.join("train.json"), cfg)?;
        write_json(&run.join("motion.json"), &record)?;
        crate::run::files::DataRecord::write(run, &all, &scan.split)?;
        let spatial = params::load(
            model_cfg.spatial.init(device).map_err(TrainError::Config)?,
            &init.join("ema.safetensors"),
            recorded_ema_sha256(init)?.as_deref(),
            device,
        )?;
        device.seed(cfg.seed);
        let model = params::name_ids(
            MotionUNet::new(spatial, &model_cfg, device).map_err(TrainError::Config)?,
        );
        return Ok((
            RunState {
                norm,
                ema: model.clone(),
                model,
                optim: optimizer(cfg),
                rng: Rng(cfg.seed),
                start: 0,
                skipped: 0,
            },
            model_cfg,
            (scan.split, scan.held_out),
        ));
    }
    let split = crate::run::files::DataRecord::check(run, &all)?;
    check_resumed_config(run, cfg)?;
    let saved: MotionUNetConfig = read_json(&run.join("config.json"))?;
    let saved_record: MotionRunRecord = read_json(&run.join("motion.json"))?;
    read_json::<TextEncoderRecord>(&run.join("text_encoder.json"))?.check(&text_record, run)?;
    if saved != model_cfg || saved_record.config != record.config {
        return Err(TrainError::Config(format!(
            "{} was started with another model or stage-2 config (see its config.json and motion.json); use another --out",
            run.display()
        )));
    }
    if saved_record.unconditional != record.unconditional {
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
    let ck: Checkpoint = dataset::read_json(&ckpt_path, "checkpoint")?;
    let net = build(&saved, device)?;
    let dir = run.join(&ck.dir);
    let (model, ema) = load_checkpoint_weights(net, run, &ck, device)?;
    let held = match split.absent {
        Some(_) => (split, Vec::new()),
        None => {
            // The held-out examples again (the same by construction, on the recorded data).
            let scan = scan_motions(
                &stage1,
                &data.shards,
                encoder,
                frame,
                split.share,
                examples,
                mcfg.frames,
            )?;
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
            norm: read_json(&run.join("normalization.json"))?,
            model,
            ema,
            optim: load_optimizer(optimizer(cfg), &dir)?,
            rng: ck.rng,
            start: ck.step,
            skipped: ck.skipped,
        },
        saved,
        held,
    ))
}

/// A stage-2 run's validation split and its held-out examples.
type HeldMotions = (crate::validation::Split, Vec<MotionRow>);

/// A motion U-Net of `cfg`'s architecture (weights to be loaded).
pub(crate) fn build(cfg: &MotionUNetConfig, device: &Device) -> Result<MotionUNet, TrainError> {
    let spatial = cfg.spatial.init(device).map_err(TrainError::Config)?;
    Ok(params::name_ids(
        MotionUNet::new(spatial, cfg, device).map_err(TrainError::Config)?,
    ))
}

/// A batch of normalised motion windows, padded to the longest.
struct MotionBatch {
    /// `[B·F·135]`, padded frames 0.
    x: Vec<f32>,
    /// Real frames per motion.
    lengths: Vec<usize>,
    /// F.
    frames: usize,
    /// One caption per motion ("" = the null text).
    captions: Vec<String>,
}

/// The data side of a run: the streams and the generator of every data choice (which set, which
/// window, which caption, whether it is dropped). Not checkpointed: a resumed run replays it
/// from the seed, as it does the streams.
struct Draw {
    cond: ShardStream<MotionRow>,
    uncond: Option<ShardStream<MotionRow>>,
    rng: Rng,
}

impl Draw {
    fn batch(
        &mut self,
        enc: &TextEncoder,
        norm: &Normalization,
        cfg: &TrainConfig,
        mcfg: &MotionTrainConfig,
    ) -> Result<MotionBatch, TrainError> {
        let mut windows: Vec<Vec<Pose>> = Vec::with_capacity(cfg.batch_size);
        let mut captions = Vec::with_capacity(cfg.batch_size);
        for _ in 0..cfg.batch_size {
            let take_uncond =
                self.uncond.is_some() && self.rng.uniform() < mcfg.unconditional_share;
            let row = match (&mut self.uncond, take_uncond) {
                (Some(u), true) => u.next_row(enc)?,
                _ => self.cond.next_row(enc)?,
            };
            let caption = if row.captions.is_empty() {
                String::new()
            } else {
                let c = row.captions[self.rng.below(row.captions.len())].clone();
                if self.rng.uniform() < cfg.cond_drop {
                    String::new()
                } else {
                    c
                }
            };
            let n = row.frames.len();
            let len = n.min(mcfg.frames);
            let start = self.rng.below(n - len + 1);
            windows.push(window(&row.frames, start, len));
            captions.push(caption);
        }
        let frames = windows.iter().map(Vec::len).max().unwrap_or(1);
        let mut x = vec![0f32; cfg.batch_size * frames * POSE_DIM];
        for (b, w) in windows.iter().enumerate() {
            for (f, p) in w.iter().enumerate() {
                let at = (b * frames + f) * POSE_DIM;
                x[at..at + POSE_DIM].copy_from_slice(&norm.apply(p));
            }
        }
        Ok(MotionBatch {
            x,
            lengths: windows.iter().map(Vec::len).collect(),
            frames,
            captions,
        })
    }
}

impl MotionBatch {
    /// The motions `part` of the batch (a rank's share), padded as the whole batch is.
    fn share(self, part: std::ops::Range<usize>) -> MotionBatch {
        let per = self.frames * POSE_DIM;
        MotionBatch {
            x: self.x[part.start * per..part.end * per].to_vec(),
            lengths: self.lengths[part.clone()].to_vec(),
            frames: self.frames,
            captions: self.captions[part].to_vec(),
        }
    }
}

/// One optimiser step on this rank's share (`env.part`) of a motion batch; `None` when the
/// loss is not finite (no update). Timesteps and noise are drawn for the whole global batch
/// and sliced, as in stage 1.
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
    let t = t[part.clone()].to_vec();
    let noise = noise[part.start * f * POSE_DIM..part.end * f * POSE_DIM].to_vec();
    let t_rows: Vec<usize> = t.iter().flat_map(|&s| std::iter::repeat_n(s, f)).collect();
    let x0 = Tensor::<2>::from_data(TensorData::new(batch.x, [b * f, POSE_DIM]), device);
    let noise = Tensor::<2>::from_data(TensorData::new(noise, [b * f, POSE_DIM]), device);
    let mask = FrameMask::new(&batch.lengths, f, device);
    let xt = schedule.q_sample(x0.clone(), &t_rows, noise.clone());
    let ctx = st.model.text_context(text.tokens, text.mask);
    let out = st.model.forward(xt.clone(), &mask, &t, &ctx, text.pooled);
    // The loss sees real frames only.
    let real = FrameMask::real_rows(&batch.lengths, f);
    let real_t: Vec<usize> = real.iter().map(|&r| t_rows[r as usize]).collect();
    let n = real.len();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(real, [n]), device);
    let pick = |x: Tensor<2>| x.select(0, idx.clone());
    let vb_weight = cfg
        .vb_weight
        .unwrap_or_else(|| default_vb_weight(cfg.diffusion_steps));
    let terms = hybrid_loss(
        schedule,
        pick(out),
        pick(x0),
        pick(xt),
        pick(noise),
        &real_t,
        vb_weight,
    );
    update(st, terms, done, env, n)
}

/// Trains (or resumes) a stage-2 run in `run`, starting from the stage-1 run `init`, on
/// `data`. The text encoder is the stage-1 run's (from `text_dir` when given: refused if it is
/// another). `on_log` sees every metrics line and may stop the run after a checkpoint.
#[allow(clippy::too_many_arguments)]
pub fn train_motion(
    data: &MotionData,
    init: &Path,
    run: &Path,
    cfg: &TrainConfig,
    mcfg: &MotionTrainConfig,
    text_dir: Option<&Path>,
    device: &Device,
    world: &World,
    on_log: &mut dyn FnMut(&StepLog) -> std::ops::ControlFlow<()>,
) -> Result<TrainSummary, TrainError> {
    check_init(init)?;
    let spatial: PoseUNetConfig = read_json(&init.join("config.json"))?;
    // Unset, stage 2's lr is a third of stage 1's for its network (fine-tuning: at stage 1's
    // 3e-3 the demo's tiny stage-2 run collapsed within 300 steps to an output that no longer
    // depended on the timestep or the text; at 1e-3 it learns, and the stage-2 test's
    // retrieval is R@1 1.0).
    let cfg = &cfg.with_default_lr(spatial.default_lr() / 3.0);
    check_inputs(data, init, cfg, mcfg)?;
    cfg.check_world(world)?;
    agree(world, &(cfg, mcfg, data, init, text_dir, run))?;
    let recorded: TextEncoderRecord = read_json(&init.join("text_encoder.json"))?;
    let text_dir = text_dir.unwrap_or(&recorded.dir).to_path_buf();
    // Loaded as sampling loads a run's encoder: found by the record, refused if it is another.
    let encoder = crate::sampling::load_encoder(init, Some(&text_dir), device)?;
    let model_cfg = MotionUNetConfig::of(read_json(&init.join("config.json"))?);
    let (root, held) = match world.is_root() {
        true => {
            let (st, _, held) = open_run(run, init, data, cfg, mcfg, &encoder, &text_dir, device)?;
            (Some(st), Some(held))
        }
        false => (None, None),
    };
    let st = share_state(world, root, cfg, || build(&model_cfg, device))?;
    let split = share_split(world, held.as_ref().map(|h| &h.0))?;
    mcfg.validate(model_cfg.max_frames)?;
    let frame = st.norm.frame()?;
    let schedule = Schedule::cosine(cfg.diffusion_steps);
    let stream = |shards: &[PathBuf], salt: u64, read| {
        ShardStream::with_reader(
            shards.to_vec(),
            cfg.shuffle_buffer,
            Rng(cfg.seed ^ salt),
            frame,
            read,
        )
    };
    let mut draw = Draw {
        cond: stream(&data.shards, salt::MOTION_STREAM, read_motions)
            .holding_out(std::sync::Arc::new(split.key_set())),
        uncond: (!data.unconditional.is_empty()).then(|| {
            stream(
                &data.unconditional,
                salt::UNCONDITIONAL_STREAM,
                read_unconditional,
            )
        }),
        rng: Rng(cfg.seed ^ salt::MOTION_DRAW),
    };
    for _ in 0..st.start {
        draw.batch(&encoder, &st.norm, cfg, mcfg)?;
    }
    // Rows skipped while replaying were recorded by the run that drew them first.
    draw.cond.skipped.clear();
    if let Some(u) = &mut draw.uncond {
        u.skipped.clear();
    }
    let mut cache = TextCache::new(cfg.text_cache);
    let skipped_rows = SkippedLog::for_rank(&run.join("skipped_rows.jsonl"), world)?;
    let env = StepEnv::new(&schedule, cfg, device, world);
    let mut validate = match held {
        Some((split, rows)) if split.absent.is_none() => {
            Some(crate::motion::validate::MotionValidation::new(
                rows, &st.norm, &encoder, cfg, mcfg, device,
            )?)
        }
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
            let mut skipped = std::mem::take(&mut draw.cond.skipped);
            if let Some(u) = &mut draw.uncond {
                skipped.append(&mut u.skipped);
            }
            Ok((terms, skipped, env.sync.take()))
        };
    let evaluator = evaluate.as_mut().map(|e| {
        e as &mut dyn FnMut(
            &RunState<MotionUNet>,
        ) -> Result<crate::validation::Validation, TrainError>
    });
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
    fn a_window_starts_above_the_origin_and_keeps_its_height_and_rotations() {
        let frames: Vec<Pose> = (0..5)
            .map(|i| {
                let mut p = pose::skeleton::rest_pose();
                p[7] = 0.1 * i as f32;
                p[TRANSLATION].copy_from_slice(&[
                    2.0 + i as f32,
                    0.9 + 0.01 * i as f32,
                    -3.0 - 0.5 * i as f32,
                ]);
                p
            })
            .collect();
        let w = window(&frames, 2, 3);
        assert_eq!(w.len(), 3);
        for (k, p) in w.iter().enumerate() {
            let src = &frames[2 + k];
            assert_eq!(&p[..TRANSLATION.start], &src[..TRANSLATION.start]);
            let t = &p[TRANSLATION];
            assert!((t[0] - k as f32).abs() < 1e-6, "{t:?}");
            assert_eq!(t[1], src[TRANSLATION.start + 1]);
            assert!((t[2] + 0.5 * k as f32).abs() < 1e-6, "{t:?}");
        }
        assert!(window(&frames, 0, 0).is_empty());
        assert!(window(&[], 0, 0).is_empty());
    }
}
