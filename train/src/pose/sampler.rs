//! Sampling poses from a trained stage-1 run (its EMA weights) through the shared loop of
//! [`crate::sampling`]. Returns poses, de-normalised; writing files is the caller's.

use std::path::Path;

use burn::prelude::*;

use crate::data::Normalization;
use crate::diffusion::Schedule;
use crate::error::TrainError;
use crate::params;
use crate::pose::model::{PoseUNet, PoseUNetConfig, TextContext};
use crate::rng::Rng;
use crate::run::files::read_json;
use crate::run::split;
use crate::sampling::{
    SampleConfig, denoise, guided_parts, guided_rows, load_encoder, run_settings,
};
use crate::text::{TextBatch, TextEncoder};
use pose::POSE_DIM;

/// A trained run, loaded for sampling.
pub struct Run {
    model: PoseUNet,
    norm: Normalization,
    schedule: Schedule,
    encoder: TextEncoder,
    threads: usize,
}

impl Run {
    /// Loads `config.json`, `train.json`, `normalization.json` and `ema.safetensors` from `run`,
    /// and the text encoder it was trained with: from `text_dir` when given (refused if it is
    /// another encoder), else from the folder `text_encoder.json` names.
    pub fn load(run: &Path, text_dir: Option<&Path>, device: &Device) -> Result<Self, TrainError> {
        if crate::run::files::is_motion_run(run) {
            return Err(TrainError::Config(format!(
                "{} is a stage-2 (motion) run: sample it with `tpp sample motion`",
                run.display()
            )));
        }
        let encoder = load_encoder(run, text_dir, device)?;
        let cfg: PoseUNetConfig = read_json(&run.join(crate::run::files::CONFIG))?;
        let (norm, schedule) = run_settings(run)?;
        let model = params::load(
            cfg.init(device)?,
            &run.join(crate::run::files::EMA),
            crate::run::files::recorded_ema_sha256(run)?.as_deref(),
            device,
        )?;
        Ok(Self {
            model,
            norm,
            schedule,
            encoder,
            threads: 1,
        })
    }

    /// The run sampling each batch in parts across `threads` of the CPU at once (1, the
    /// default: one pass; on a GPU, keep 1). The poses agree with one pass's up to float
    /// rounding.
    pub fn with_threads(self, threads: usize) -> Self {
        Self {
            threads: threads.max(1),
            ..self
        }
    }

    /// The body frame the run trained in, which its samples are in.
    pub fn frame(&self) -> pose::frame::Frame {
        self.norm.frame().unwrap_or(pose::frame::Frame::Camera)
    }

    /// `cfg.num` poses for each prompt, in shard layout (de-normalised): `[prompts × num][135]`.
    /// Poses are denoised [`SampleConfig::BATCH`] at a time, so that memory does not grow with
    /// the number asked for (only the output does: 540 bytes a pose).
    pub fn sample(
        &self,
        prompts: &[&str],
        cfg: &SampleConfig,
        device: &Device,
    ) -> Result<Vec<[f32; POSE_DIM]>, TrainError> {
        cfg.validate(prompts.len())?;
        // Checked per prompt, so that an error names the prompt, not its n-th copy.
        self.encoder.tokenize_content(prompts)?;
        let texts: Vec<&str> = prompts
            .iter()
            .flat_map(|p| std::iter::repeat_n(*p, cfg.num))
            .collect();
        let mut rng = Rng(cfg.seed);
        let mut poses = Vec::with_capacity(texts.len());
        for batch in texts.chunks(SampleConfig::BATCH) {
            let data = self.sample_batch(batch, cfg, &mut rng, device)?;
            let data = self.norm.invert(&data);
            poses.extend(
                data.chunks_exact(POSE_DIM)
                    .map(|c| std::array::from_fn::<f32, POSE_DIM, _>(|k| c[k])),
            );
        }
        Ok(poses)
    }

    /// One batch of poses, one per text, normalised.
    fn sample_batch(
        &self,
        texts: &[&str],
        cfg: &SampleConfig,
        rng: &mut Rng,
        device: &Device,
    ) -> Result<Vec<f32>, TrainError> {
        let n = texts.len();
        let cond = self.encoder.encode(texts, false, device)?;
        let null = self.encoder.encode(&vec![""; n], false, device)?;
        sample_guided(
            &self.model,
            &self.schedule,
            (cond, null),
            cfg,
            rng,
            device,
            self.threads,
        )
    }
}

/// Guided samples of `model`, one per row of `cond` (`null`: the null text, as many rows),
/// normalised; what `tpp sample pose` and validation both run, its forward passes cut across
/// `threads` ([`guided_parts`]).
pub(crate) fn sample_guided(
    model: &PoseUNet,
    schedule: &Schedule,
    (cond, null): (TextBatch, TextBatch),
    cfg: &SampleConfig,
    rng: &mut Rng,
    device: &Device,
    threads: usize,
) -> Result<Vec<f32>, TrainError> {
    let n = cond.pooled.dims()[0];
    // Both texts in one batch, so each step is one forward pass of 2n rows (the conditional
    // ones first); their keys and values do not change between steps: projected once.
    let both = cond.stack(null);
    let kv = model.text_context(both.tokens, both.mask);
    let ranges = split::parts(n, 1, threads);
    let parts: Vec<(TextContext, Tensor<2>)> = match ranges.len() {
        1 => vec![(kv, both.pooled)],
        _ => ranges
            .iter()
            .map(|r| {
                let idx = guided_rows(n, 1, r, device);
                (kv.select(&idx), both.pooled.clone().select(0, idx))
            })
            .collect(),
    };
    denoise(schedule, cfg, n, rng, device, |x2, s| {
        guided_parts(x2, n, 1, &ranges, &|j, x| {
            let (kv, pooled) = &parts[j];
            let rows = x.dims()[0];
            model.forward_with(x, &vec![s; rows], kv, pooled.clone())
        })
    })
}
