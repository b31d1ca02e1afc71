//! Sampling motions from a stage-2 run: every frame of a motion denoised at once (not one
//! after another), with stage 1's guidance and samplers (`crate::sampling::denoise`). Returns
//! frames in the run's body frame, de-normalised, the root's ground steps summed back into a
//! path (`GroundTranslation::decode`); writing files is the caller's.

use std::path::Path;

use burn::prelude::*;
use pose::{POSE_DIM, Pose};

use crate::data::Normalization;
use crate::diffusion::Schedule;
use crate::error::TrainError;
use crate::motion::data::GroundTranslation;
use crate::motion::model::{FrameMask, MotionUNet, MotionUNetConfig};
use crate::motion::trainer::{MotionRunRecord, build};
use crate::params;
use crate::pose::model::TextContext;
use crate::rng::Rng;
use crate::run::files::is_motion_run;
use crate::run::files::read_json;
use crate::run::split;
use crate::sampling::{
    SampleConfig, denoise, guided_parts, guided_rows, load_encoder, run_settings,
};
use crate::text::{TextBatch, TextEncoder};

/// A trained stage-2 run, loaded for sampling.
pub struct MotionRun {
    model: MotionUNet,
    cfg: MotionUNetConfig,
    norm: Normalization,
    ground: GroundTranslation,
    schedule: Schedule,
    encoder: TextEncoder,
    threads: usize,
}

impl MotionRun {
    /// Motions denoised at once.
    pub const BATCH: usize = 16;

    /// Loads a stage-2 run's config, settings and EMA weights, and its text encoder (from
    /// `text_dir` when given, refused if it is another).
    pub fn load(run: &Path, text_dir: Option<&Path>, device: &Device) -> Result<Self, TrainError> {
        if !is_motion_run(run) {
            return Err(TrainError::Config(format!(
                "{} is not a stage-2 run (no motion.json){}",
                run.display(),
                if run.join(crate::run::files::CONFIG).is_file() {
                    ": a stage-1 run samples poses (`tpp sample pose`); `tpp train motion --init` it for motions"
                } else {
                    ""
                }
            )));
        }
        let cfg: MotionUNetConfig = read_json(&run.join(crate::run::files::CONFIG))?;
        cfg.validate()?;
        let (norm, schedule) = run_settings(run)?;
        let record: MotionRunRecord = read_json(&run.join(crate::run::files::MOTION))?;
        let model = params::load(
            build(&cfg, device)?,
            &run.join(crate::run::files::EMA),
            crate::run::files::recorded_ema_sha256(run)?.as_deref(),
            device,
        )?;
        Ok(Self {
            model,
            cfg,
            norm,
            ground: record.config.ground,
            schedule,
            encoder: load_encoder(run, text_dir, device)?,
            threads: 1,
        })
    }

    /// The run sampling each batch in parts across `threads` of the CPU at once (1, the
    /// default: one pass; on a GPU, keep 1). The motions agree with one pass's up to float
    /// rounding.
    pub fn with_threads(self, threads: usize) -> Self {
        Self {
            threads: threads.max(1),
            ..self
        }
    }

    /// The longest motion the model takes.
    pub fn max_frames(&self) -> usize {
        self.cfg.max_frames
    }

    /// The body frame the run trained in, which its samples are in.
    pub fn frame(&self) -> pose::frame::Frame {
        self.norm.frame().unwrap_or(pose::frame::Frame::Training)
    }

    /// `cfg.num` motions of `frames` frames for each prompt: `[prompts × num][frames]`.
    pub fn sample(
        &self,
        prompts: &[&str],
        frames: usize,
        cfg: &SampleConfig,
        device: &Device,
    ) -> Result<Vec<Vec<Pose>>, TrainError> {
        cfg.validate(prompts.len())?;
        if frames == 0 || frames > self.cfg.max_frames {
            return Err(TrainError::Sampling(format!(
                "frames = {frames}: must be in 1..={} (the model's max_frames)",
                self.cfg.max_frames
            )));
        }
        let poses = prompts.len().saturating_mul(cfg.num).saturating_mul(frames);
        if poses > SampleConfig::MAX_POSES {
            return Err(TrainError::Sampling(format!(
                "{} prompt(s) × num {} × {frames} frames = {poses} poses, more than the {} one run writes",
                prompts.len(),
                cfg.num,
                SampleConfig::MAX_POSES
            )));
        }
        // Checked per prompt, so that an error names the prompt, not its n-th copy.
        self.encoder.tokenize_content(prompts)?;
        let texts: Vec<&str> = prompts
            .iter()
            .flat_map(|p| std::iter::repeat_n(*p, cfg.num))
            .collect();
        let mut rng = Rng(cfg.seed);
        let mut out = Vec::with_capacity(texts.len());
        for batch in texts.chunks(Self::BATCH) {
            let data = self.sample_batch(batch, frames, cfg, &mut rng, device)?;
            let data = self.norm.invert(&data);
            out.extend(decode_motions(&data, frames, self.ground));
        }
        Ok(out)
    }

    fn sample_batch(
        &self,
        texts: &[&str],
        frames: usize,
        cfg: &SampleConfig,
        rng: &mut Rng,
        device: &Device,
    ) -> Result<Vec<f32>, TrainError> {
        let b = texts.len();
        let cond = self.encoder.encode(texts, false, device)?;
        let null = self.encoder.encode(&vec![""; b], false, device)?;
        let lengths = vec![frames; b];
        sample_motions(
            &self.model,
            &self.schedule,
            (cond, null),
            &lengths,
            cfg,
            rng,
            (device, self.threads),
        )
    }
}

/// De-normalised samples `[b × frames × 135]` as motions, their ground positions decoded.
pub(crate) fn decode_motions(
    data: &[f32],
    frames: usize,
    ground: GroundTranslation,
) -> Vec<Vec<Pose>> {
    data.chunks_exact(frames * POSE_DIM)
        .map(|m| {
            let mut m: Vec<Pose> = m
                .chunks_exact(POSE_DIM)
                .map(|c| std::array::from_fn::<f32, POSE_DIM, _>(|k| c[k]))
                .collect();
            ground.decode(&mut m);
            m
        })
        .collect()
}

/// Guided samples of `model`, one motion per row of `cond` (`null`: the null text) of
/// `lengths[i]` frames, padded to the longest (padded frames masked, their values noise):
/// `[b × F × 135]`, normalised. What `tpp sample motion` and validation both run, its forward
/// passes cut by motions across `threads` ([`guided_parts`]).
pub(crate) fn sample_motions(
    model: &MotionUNet,
    schedule: &Schedule,
    (cond, null): (TextBatch, TextBatch),
    lengths: &[usize],
    cfg: &SampleConfig,
    rng: &mut Rng,
    (device, threads): (&Device, usize),
) -> Result<Vec<f32>, TrainError> {
    let b = lengths.len();
    let frames = lengths.iter().copied().max().unwrap_or(1);
    // Both texts in one batch: each step is one forward pass of 2b motions (the conditional
    // ones first), their rows `b·F + f` then those of the same motions again.
    let both = cond.stack(null);
    let kv = model.text_context(both.tokens, both.mask);
    let ranges = split::parts(b, frames, threads);
    let parts: Vec<(TextContext, Tensor<2>, FrameMask)> = ranges
        .iter()
        .map(|r| {
            let mine = &lengths[r.clone()];
            let twice: Vec<usize> = mine.iter().chain(mine).copied().collect();
            let mask = FrameMask::new(&twice, frames, device);
            if ranges.len() == 1 {
                return (kv.clone(), both.pooled.clone(), mask);
            }
            let idx = guided_rows(b, 1, r, device);
            (kv.select(&idx), both.pooled.clone().select(0, idx), mask)
        })
        .collect();
    denoise(schedule, cfg, b * frames, rng, device, |x2, s| {
        guided_parts(x2, b, frames, &ranges, &|j, x| {
            let (kv, pooled, mask) = &parts[j];
            model.forward(x, mask, &vec![s; mask.batch], kv, pooled.clone())
        })
    })
}
