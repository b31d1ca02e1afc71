//! What both stages' samplers share: the settings ([`SampleConfig`]), the run's normalisation,
//! schedule and text encoder as it recorded them, and the denoising loop (`denoise`): the
//! EMA weights' predictions under classifier-free guidance (v_u + w (v_c − v_u)), then either
//! ancestral DDPM steps with the learned variances (on a respaced schedule when fewer steps
//! than T are asked for) or deterministic DDIM steps. Knows no model; writes no files.

use std::path::Path;

use burn::prelude::*;
use burn::tensor::TensorData;
use serde::{Deserialize, Serialize};

use crate::data::Normalization;
use crate::diffusion::{Schedule, guide};
use crate::error::TrainError;
use crate::rng::Rng;
use crate::run::TrainConfig;
use crate::run::files::{TextEncoderRecord, read_json};
use crate::text::TextEncoder;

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

impl SampleConfig {
    /// Poses denoised at once.
    pub const BATCH: usize = 256;
    /// The most poses one call returns (540 MB of output).
    pub(crate) const MAX_POSES: usize = 1_000_000;
    /// The largest guidance scale accepted (far past any useful one; CFG papers use 1–10).
    pub(crate) const MAX_GUIDANCE: f64 = 100.0;

    /// Checks every setting for `prompts` prompts; the error names the setting.
    pub fn validate(&self, prompts: usize) -> Result<(), TrainError> {
        let bad = |m: String| Err(TrainError::Sampling(m));
        if !self.guidance.is_finite() || self.guidance.abs() > Self::MAX_GUIDANCE {
            return bad(format!(
                "guidance = {}: must be a finite number in [-{m}, {m}]",
                self.guidance,
                m = Self::MAX_GUIDANCE
            ));
        }
        if self.num == 0 || self.steps == 0 {
            return bad("num and steps must be at least 1".into());
        }
        let total = prompts.saturating_mul(self.num);
        if total > Self::MAX_POSES {
            return bad(format!(
                "{prompts} prompt(s) × num {} = {total} poses, more than the {} one run writes; \
                 sample in several runs (different --seed values)",
                self.num,
                Self::MAX_POSES
            ));
        }
        Ok(())
    }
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

/// The text encoder a run was trained with: from `text_dir` when given (refused if it is
/// another encoder), else from the folder `text_encoder.json` names.
pub(crate) fn load_encoder(
    run: &Path,
    text_dir: Option<&Path>,
    device: &Device,
) -> Result<TextEncoder, TrainError> {
    let record: TextEncoderRecord = read_json(&run.join(crate::run::files::TEXT_ENCODER))?;
    let text_dir = text_dir.unwrap_or(&record.dir);
    if !text_dir.join("config.json").is_file() {
        return Err(TrainError::Config(format!(
            "the text encoder of {} is not in {} (moved? pass its folder)",
            run.display(),
            text_dir.display()
        )));
    }
    let encoder = TextEncoder::load(text_dir, device)?;
    record.check(&TextEncoderRecord::of(text_dir, &encoder)?, run)?;
    Ok(encoder)
}

/// A run's normalisation (its frame checked) and diffusion schedule.
pub(crate) fn run_settings(run: &Path) -> Result<(Normalization, Schedule), TrainError> {
    let train: TrainConfig = read_json(&run.join(crate::run::files::TRAIN))?;
    let norm: Normalization = read_json(&run.join(crate::run::files::NORMALIZATION))?;
    norm.frame()?;
    Ok((norm, Schedule::cosine(train.diffusion_steps)))
}

/// A guided prediction `predict` over `x2` (the rows of `units` samples of `unit_rows` rows
/// each, twice over: the conditional text's rows, then the null text's) run as the samples'
/// `ranges` at once on the CPU's threads: part `j` gets its samples' rows of both halves
/// (conditional first) and returns their outputs in the same order; the parts' outputs are
/// laid out again as `x2`'s rows. One range is one call on all of `x2`.
pub(crate) fn guided_parts(
    x2: Tensor<2>,
    units: usize,
    unit_rows: usize,
    ranges: &[std::ops::Range<usize>],
    predict: &(dyn Fn(usize, Tensor<2>) -> Tensor<2> + Sync),
) -> Tensor<2> {
    if ranges.len() <= 1 {
        return predict(0, x2);
    }
    use rayon::prelude::*;
    let [_, w] = x2.dims();
    let half = units * unit_rows;
    let outs: Vec<Tensor<2>> = ranges
        .par_iter()
        .enumerate()
        .map(|(j, r)| {
            let rows = r.start * unit_rows..r.end * unit_rows;
            let cond = x2.clone().slice([rows.clone(), 0..w]);
            let null = x2.clone().slice([half + rows.start..half + rows.end, 0..w]);
            predict(j, Tensor::cat(vec![cond, null], 0))
        })
        .collect();
    let (mut cond, mut null) = (Vec::new(), Vec::new());
    for (out, r) in outs.into_iter().zip(ranges) {
        let [_, wo] = out.dims();
        let k = r.len() * unit_rows;
        cond.push(out.clone().slice([0..k, 0..wo]));
        null.push(out.slice([k..2 * k, 0..wo]));
    }
    cond.extend(null);
    Tensor::cat(cond, 0)
}

/// The rows of the samples `r` in a guided batch of `units` samples of `unit_rows` rows each
/// (its conditional half, then its null half), as indices: what [`guided_parts`] hands part
/// `r`, for selecting its text.
pub(crate) fn guided_rows(
    units: usize,
    unit_rows: usize,
    r: &std::ops::Range<usize>,
    device: &Device,
) -> Tensor<1, Int> {
    let half = (units * unit_rows) as i64;
    let rows: Vec<i64> = (r.start * unit_rows..r.end * unit_rows)
        .map(|i| i as i64)
        .chain((r.start * unit_rows..r.end * unit_rows).map(|i| half + i as i64))
        .collect();
    let n = rows.len();
    Tensor::from_data(TensorData::new(rows, [n]), device)
}

/// The denoising loop of every sampler: `rows` rows of pose channels from noise, where
/// `predict(x2, s)` runs the model once at step `s` on `x2`, the rows twice over (`2 × rows`:
/// the conditional text's rows first, then the null text's, as [`TextBatch::stack`] lays the
/// texts out); guided v, then a DDIM step or a DDPM step with the learned variances of the
/// respaced schedule. Returns the rows, normalised.
///
/// [`TextBatch::stack`]: crate::text::TextBatch::stack
pub(crate) fn denoise(
    schedule: &Schedule,
    cfg: &SampleConfig,
    rows: usize,
    rng: &mut Rng,
    device: &Device,
    predict: impl Fn(Tensor<2>, usize) -> Tensor<2>,
) -> Result<Vec<f32>, TrainError> {
    let seq = timesteps(cfg.steps, schedule.steps);
    let steps = seq.len();
    let respaced = respaced(schedule, &seq);
    let n = rows;
    let mut normal = |k: usize| -> Tensor<2> {
        let v: Vec<f32> = (0..k).map(|_| rng.normal()).collect();
        Tensor::from_data(TensorData::new(v, [k / POSE_DIM, POSE_DIM]), device)
    };
    let mut x = normal(n * POSE_DIM);
    for (i, &s) in seq.iter().enumerate() {
        let t = vec![s; n];
        // One forward pass for both texts.
        let out = predict(Tensor::cat(vec![x.clone(), x.clone()], 0), s);
        let w = out.dims()[1];
        let (out_c, out_u) = (out.clone().slice([0..n, 0..w]), out.slice([n..2 * n, 0..w]));
        let v = guide(
            out_u.slice([0..n, 0..POSE_DIM]),
            out_c.clone().slice([0..n, 0..POSE_DIM]),
            cfg.guidance,
        );
        x = match cfg.sampler {
            Sampler::Ddim => {
                let prev = seq.get(i + 1).copied();
                schedule.ddim_step(x, v, &t, prev)
            }
            Sampler::Ddpm => {
                // The variance output interpolates β'/β̃' of the respaced schedule.
                let raw = out_c.slice([0..n, POSE_DIM..2 * POSE_DIM]);
                let k = vec![steps - 1 - i; n];
                let noise = normal(n * POSE_DIM);
                let x0 = schedule.x0_from_v(x.clone(), v, &t);
                // The respaced step works on ε-free quantities: posterior from x̂₀ and x_t.
                respaced.ddpm_step_from_x0(x0, x, raw, &k, noise)
            }
        };
    }
    x.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|_| TrainError::Backend("read the samples back as f32".into()))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guidance_counts_and_totals_are_checked_before_any_work() {
        let d = SampleConfig::default;
        assert!(d().validate(3).is_ok());
        for (cfg, prompts, want) in [
            (
                SampleConfig {
                    guidance: f64::NAN,
                    ..d()
                },
                1,
                "guidance = NaN",
            ),
            (
                SampleConfig {
                    guidance: f64::INFINITY,
                    ..d()
                },
                1,
                "guidance = inf",
            ),
            (SampleConfig { num: 0, ..d() }, 1, "at least 1"),
            (
                SampleConfig {
                    num: 200_000,
                    ..d()
                },
                6,
                "1200000 poses",
            ),
        ] {
            let e = cfg.validate(prompts).expect_err(want).to_string();
            assert!(e.contains(want), "{want}: {e}");
        }
    }
}
