//! Stage 1's validation: on the held-out rows, the hybrid loss's terms per timestep bucket on
//! a fixed batch (fixed timesteps and noise, the captions as given), for the EMA and the raw
//! weights; and pose-space retrieval with the EMA weights (one guided DDIM sample per
//! validation caption, at the sampler's defaults and a fixed seed), ranked among the poses of
//! other validation captions ([`crate::validation`]).
//!
//! It never draws from the run's generators and changes no weight: a run validates at the same
//! steps with the same numbers whether it was resumed or not, and trains the same either way.

use std::time::Instant;

use burn::prelude::*;
use burn::tensor::TensorData;
use pose::{POSE_DIM, Pose};

use crate::TrainError;
use crate::data::{Normalization, PoseRow};
use crate::diffusion::{Schedule, hybrid_terms};
use crate::params::to_host;
use crate::pose::model::PoseUNet;
use crate::pose::sampler::sample_guided;
use crate::rng::Rng;
use crate::run::config::{TrainConfig, salt};
use crate::sampling::SampleConfig;
use crate::text::{TextBatch, TextEncoder};
use crate::validation::{self, Validation};

/// A text batch moved to `device` (the text encoder runs on the training device).
pub(crate) fn to_device(tb: TextBatch, device: &Device) -> Result<TextBatch, TrainError> {
    let [b, l, d] = tb.tokens.dims();
    let mask = tb
        .mask
        .into_data()
        .convert::<bool>()
        .try_into_vec::<bool>()
        .map_err(|e| TrainError::Backend(format!("read a text mask back ({e:?})")))?;
    Ok(TextBatch {
        tokens: Tensor::from_data(
            TensorData::new(to_host(tb.tokens, "text tokens")?, [b, l, d]),
            device,
        ),
        mask: Tensor::from_data(TensorData::new(mask, [b, l]), device),
        pooled: Tensor::from_data(
            TensorData::new(to_host(tb.pooled, "pooled text")?, [b, d]),
            device,
        ),
    })
}

/// The fixed loss batch and the retrieval set of a stage-1 run.
pub(crate) struct PoseValidation {
    /// Where validation runs: the training device without autodiff.
    device: Device,
    /// Normalised poses of the loss batch, `[n × 135]`.
    x0: Vec<f32>,
    /// Their fixed timesteps (stratified over the buckets) and noise.
    t: Vec<usize>,
    noise: Vec<f32>,
    /// Their captions' text.
    text: TextBatch,
    /// Retrieval: the sampled captions' text and the null text, one row each.
    cond: Option<(TextBatch, TextBatch)>,
    /// Why there is no retrieval.
    absent: Option<String>,
    /// Every held-out pose (run frame) and, per sampled caption, its gallery (own first).
    poses: Vec<Pose>,
    galleries: Vec<Vec<usize>>,
    norm: Normalization,
    t_total: usize,
    /// The threads retrieval's sampling is cut across.
    threads: usize,
}

impl PoseValidation {
    /// Retrieval's sampling cut across `threads` of the CPU (1: one pass).
    pub(crate) fn with_threads(self, threads: usize) -> Self {
        Self { threads, ..self }
    }

    /// The validation of the held-out `rows` (smallest hash first), normalised by `norm`,
    /// their captions embedded once by `encoder` on `device` (the training device).
    pub(crate) fn new(
        rows: Vec<PoseRow>,
        norm: &Normalization,
        encoder: &TextEncoder,
        cfg: &TrainConfig,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let inner = device.clone().without_autodiff();
        let mut rng = Rng(cfg.seed ^ salt::VALIDATION);
        let n = rows.len().min(validation::LOSS_ROWS);
        let t = validation::bucket_timesteps(n, cfg.diffusion_steps, &mut rng);
        let noise: Vec<f32> = (0..n * POSE_DIM).map(|_| rng.normal()).collect();
        let x0: Vec<f32> = rows[..n].iter().flat_map(|r| norm.apply(&r.pose)).collect();
        let captions: Vec<&str> = rows[..n].iter().map(|r| r.caption.as_str()).collect();
        let text = to_device(encoder.encode(&captions, false, device)?, &inner)?;
        let all: Vec<String> = rows.iter().map(|r| r.caption.clone()).collect();
        let k = cfg
            .eval_captions
            .unwrap_or(validation::POSE_CAPTIONS)
            .min(rows.len());
        let mut galleries = validation::galleries(&all);
        galleries.truncate(k);
        let absent = if k == 0 {
            Some("eval_captions = 0: no retrieval".to_string())
        } else if galleries.iter().all(|g| g.len() < 2) {
            Some("every validation row has the same caption: nothing to tell it from".into())
        } else {
            None
        };
        let cond = match absent {
            Some(_) => None,
            None => {
                let caps: Vec<&str> = all[..k].iter().map(String::as_str).collect();
                let c = to_device(encoder.encode(&caps, false, device)?, &inner)?;
                let u = to_device(encoder.encode(&vec![""; k], false, device)?, &inner)?;
                Some((c, u))
            }
        };
        Ok(Self {
            device: inner,
            x0,
            t,
            noise,
            text,
            cond,
            absent,
            poses: rows.iter().map(|r| r.pose).collect(),
            galleries,
            norm: norm.clone(),
            t_total: cfg.diffusion_steps,
            threads: 1,
        })
    }

    /// The per-row (v MSE, bound term) of `model` on the loss batch.
    fn terms(&self, model: &PoseUNet, schedule: &Schedule) -> Result<Vec<(f64, f64)>, TrainError> {
        let n = self.t.len();
        let d = &self.device;
        let x0 = Tensor::<2>::from_data(TensorData::new(self.x0.clone(), [n, POSE_DIM]), d);
        let noise = Tensor::<2>::from_data(TensorData::new(self.noise.clone(), [n, POSE_DIM]), d);
        let xt = schedule.q_sample(x0.clone(), &self.t, noise.clone());
        let text = self.text.clone();
        let out = model.forward(xt.clone(), &self.t, text.tokens, text.mask, text.pooled);
        let (mse, vb) = hybrid_terms(schedule, out, x0, xt, noise, &self.t);
        let (mse, vb) = (
            to_host(mse, "validation MSE")?,
            to_host(vb, "validation bound")?,
        );
        Ok(mse
            .iter()
            .zip(&vb)
            .map(|(&m, &v)| (m as f64, v as f64))
            .collect())
    }

    /// Validates the raw `model` and the `ema` weights.
    pub(crate) fn run(
        &mut self,
        model: &PoseUNet,
        ema: &PoseUNet,
        schedule: &Schedule,
    ) -> Result<Validation, TrainError> {
        let clock = Instant::now();
        let (model, ema) = (model.valid(), ema.valid());
        let weights = vec![1; self.t.len()];
        let buckets = validation::bucket_losses(
            self.t_total,
            &self.t,
            &weights,
            &self.terms(&ema, schedule)?,
            &self.terms(&model, schedule)?,
        );
        let mut retrieval = None;
        let mut absent = self.absent.clone();
        if let Some((cond, null)) = &self.cond {
            let sc = SampleConfig {
                steps: validation::SAMPLE_STEPS,
                ..SampleConfig::default()
            };
            let mut rng = Rng(sc.seed ^ salt::VALIDATION);
            let x = sample_guided(
                &ema,
                schedule,
                (cond.clone(), null.clone()),
                &sc,
                &mut rng,
                &self.device,
                self.threads,
            )?;
            let samples: Vec<Pose> = self
                .norm
                .invert(&x)
                .chunks_exact(POSE_DIM)
                .map(|c| std::array::from_fn(|k| c[k]))
                .collect();
            retrieval = validation::retrieve::<Pose>(
                &samples,
                &self.galleries,
                &self.poses,
                validation::pose_angle,
            );
            if retrieval.is_none() {
                absent = Some("no validation caption has another to be told from".into());
            }
        }
        Ok(Validation {
            buckets,
            retrieval,
            retrieval_absent: absent,
            frame_step: None,
            seconds: clock.elapsed().as_secs_f64(),
        })
    }
}
