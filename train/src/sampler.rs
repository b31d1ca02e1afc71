//! Sampling poses from a trained run: the EMA weights, classifier-free guidance
//! (v_u + w (v_c − v_u)), and either ancestral DDPM steps with the learned variances (on a
//! respaced schedule when fewer steps than T are asked for) or deterministic DDIM steps.

use std::path::Path;

use burn::prelude::*;
use burn::tensor::TensorData;
use serde::{Deserialize, Serialize};

use crate::data::Normalization;
use crate::diffusion::{Schedule, guide};
use crate::error::TrainError;
use crate::params;
use crate::rng::Rng;
use crate::run_files::{TextEncoderRecord, read_json};
use crate::text::TextEncoder;
use crate::trainer::TrainConfig;
use crate::unet::{PoseUNet, PoseUNetConfig};
use pose::POSE_DIM;

/// The two samplers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampler {
    /// Ancestral sampling with the learned variances.
    Ddpm,
    /// Deterministic DDIM (η = 0).
    Ddim,
}

/// How to sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleConfig {
    /// Guidance scale w (1 = no guidance).
    pub guidance: f64,
    /// Denoising steps (≤ T; evenly spaced).
    pub steps: usize,
    /// Seed of the noise.
    pub seed: u64,
    /// Poses per prompt.
    pub num: usize,
    /// Which sampler.
    pub sampler: Sampler,
}

impl Default for SampleConfig {
    fn default() -> Self {
        Self {
            guidance: 3.0,
            steps: 50,
            seed: 1,
            num: 4,
            sampler: Sampler::Ddim,
        }
    }
}

/// A trained run, loaded for sampling.
pub struct Run {
    model: PoseUNet,
    norm: Normalization,
    schedule: Schedule,
    encoder: TextEncoder,
}

impl Run {
    /// Loads `config.json`, `train.json`, `normalization.json` and `ema.safetensors` from `run`,
    /// and the text encoder it was trained with: from `text_dir` when given (refused if it is
    /// another encoder), else from the folder `text_encoder.json` names.
    pub fn load(run: &Path, text_dir: Option<&Path>, device: &Device) -> Result<Self, TrainError> {
        let record: TextEncoderRecord = read_json(&run.join("text_encoder.json"))?;
        let text_dir = text_dir.unwrap_or(&record.dir);
        if !text_dir.join("config.json").is_file() {
            return Err(TrainError::Config(format!(
                "the text encoder of {} is not in {} (moved? pass its folder)",
                run.display(),
                text_dir.display()
            )));
        }
        let cfg: PoseUNetConfig = read_json(&run.join("config.json"))?;
        let train: TrainConfig = read_json(&run.join("train.json"))?;
        let norm: Normalization = read_json(&run.join("normalization.json"))?;
        let model = params::load(
            cfg.init(device).map_err(TrainError::Config)?,
            &run.join("ema.safetensors"),
            device,
        )?;
        let encoder = TextEncoder::load(text_dir, device)?;
        record.check(&TextEncoderRecord::of(text_dir, &encoder)?, run)?;
        Ok(Self {
            model,
            norm,
            schedule: Schedule::cosine(train.diffusion_steps),
            encoder,
        })
    }

    /// `cfg.num` poses for each prompt, in shard layout (de-normalised): `[prompts × num][135]`.
    pub fn sample(
        &self,
        prompts: &[&str],
        cfg: &SampleConfig,
        device: &Device,
    ) -> Result<Vec<[f32; POSE_DIM]>, TrainError> {
        let seq = timesteps(cfg.steps, self.schedule.steps);
        let steps = seq.len();
        let respaced = respaced(&self.schedule, &seq);
        let n = prompts.len() * cfg.num;
        let texts: Vec<&str> = prompts
            .iter()
            .flat_map(|p| std::iter::repeat_n(*p, cfg.num))
            .collect();
        // Checked per prompt, so that an error names the prompt, not its n-th copy.
        self.encoder.tokenize_content(prompts)?;
        let cond = self.encoder.encode(&texts, false, device)?;
        let null = self.encoder.encode(&vec![""; n], false, device)?;
        // The text's keys and values do not change between steps: projected once.
        let cond_kv = self
            .model
            .text_context(cond.tokens.clone(), cond.mask.clone());
        let null_kv = self
            .model
            .text_context(null.tokens.clone(), null.mask.clone());
        let mut rng = Rng(cfg.seed);
        let mut normal = |k: usize| -> Tensor<2> {
            let v: Vec<f32> = (0..k).map(|_| rng.normal()).collect();
            Tensor::from_data(TensorData::new(v, [k / POSE_DIM, POSE_DIM]), device)
        };
        let mut x = normal(n * POSE_DIM);
        for (i, &s) in seq.iter().enumerate() {
            let t = vec![s; n];
            let out_c = self
                .model
                .forward_with(x.clone(), &t, &cond_kv, cond.pooled.clone());
            let out_u = self
                .model
                .forward_with(x.clone(), &t, &null_kv, null.pooled.clone());
            let v = guide(
                out_u.clone().slice([0..n, 0..POSE_DIM]),
                out_c.clone().slice([0..n, 0..POSE_DIM]),
                cfg.guidance,
            );
            x = match cfg.sampler {
                Sampler::Ddim => {
                    let prev = seq.get(i + 1).copied();
                    self.schedule.ddim_step(x, v, &t, prev)
                }
                Sampler::Ddpm => {
                    // The variance output interpolates β'/β̃' of the respaced schedule.
                    let raw = out_c.slice([0..n, POSE_DIM..2 * POSE_DIM]);
                    let k = vec![steps - 1 - i; n];
                    let noise = normal(n * POSE_DIM);
                    let x0 = self.schedule.x0_from_v(x.clone(), v, &t);
                    // The respaced step works on ε-free quantities: posterior from x̂₀ and x_t.
                    respaced.ddpm_step_from_x0(x0, x, raw, &k, noise)
                }
            };
        }
        let data = x
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap_or_default();
        let poses = self.norm.invert(&data);
        Ok(poses
            .chunks_exact(POSE_DIM)
            .map(|c| std::array::from_fn(|k| c[k]))
            .collect())
    }
}

/// `steps` evenly spaced timesteps of a `t_total`-step schedule, from T−1 down to 0.
fn timesteps(steps: usize, t_total: usize) -> Vec<usize> {
    let steps = steps.clamp(1, t_total);
    (0..steps)
        .map(|i| {
            ((steps - 1 - i) as f64 * (t_total - 1) as f64 / (steps - 1).max(1) as f64).round()
                as usize
        })
        .collect()
}

/// The schedule respaced to the timesteps `seq` (descending), for DDPM:
/// β'_i = 1 − ᾱ_{s_i} / ᾱ_{s_{i−1}}.
fn respaced(schedule: &Schedule, seq: &[usize]) -> Schedule {
    let asc: Vec<usize> = seq.iter().rev().copied().collect();
    Schedule::from_betas(
        asc.iter()
            .enumerate()
            .map(|(i, &s)| {
                let prev = if i == 0 {
                    1.0
                } else {
                    schedule.alphas_cumprod[asc[i - 1]]
                };
                1.0 - schedule.alphas_cumprod[s] / prev
            })
            .collect(),
    )
}
