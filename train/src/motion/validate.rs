//! Stage 2's validation: one example of each of the first held-out clips, its first caption and
//! its first `frames` frames (the longest training window). The hybrid loss's terms per
//! timestep bucket over the real frames of a fixed batch (fixed timesteps per motion and fixed
//! noise), for the EMA and the raw weights; and motion retrieval with the EMA weights: one
//! guided DDIM sample per example at its own length, ranked by the mean per-frame body-joint
//! angle against the motions of other captions ([`crate::validation`]).
//!
//! Like stage 1's, it never draws from the run's generators and changes no weight.

use std::time::Instant;

use burn::prelude::*;
use burn::tensor::TensorData;
use pose::{POSE_DIM, Pose};

use crate::TrainError;
use crate::data::Normalization;
use crate::diffusion::{Schedule, hybrid_terms};
use crate::motion::data::{GroundTranslation, MotionRow};
use crate::motion::model::{FrameMask, MotionUNet};
use crate::motion::sampler::{MotionRun, sample_motions};
use crate::motion::trainer::MotionTrainConfig;
use crate::params::to_host;
use crate::pose::validate::to_device;
use crate::rng::Rng;
use crate::run::config::{TrainConfig, salt};
use crate::sampling::SampleConfig;
use crate::text::{TextBatch, TextEncoder};
use crate::validation::{self, Validation};

/// The fixed batch and the retrieval set of a stage-2 run.
pub(crate) struct MotionValidation {
    device: Device,
    /// The motions (run frame, ground positions from the start), each cut to the window.
    motions: Vec<Vec<Pose>>,
    /// Normalised and padded to `frames`: `[n × frames × 135]`.
    x0: Vec<f32>,
    frames: usize,
    /// A timestep per motion, and the noise of every (padded) frame.
    t: Vec<usize>,
    noise: Vec<f32>,
    /// The captions' text (one per motion) and the null text, in batches of
    /// [`MotionRun::BATCH`] motions.
    text: Vec<(TextBatch, TextBatch)>,
    galleries: Vec<Vec<usize>>,
    /// Why there is no retrieval.
    absent: Option<String>,
    norm: Normalization,
    ground: GroundTranslation,
    t_total: usize,
    /// The threads retrieval's sampling is cut across.
    threads: usize,
}

impl MotionValidation {
    /// Retrieval's sampling cut across `threads` of the CPU (1: one pass).
    pub(crate) fn with_threads(self, threads: usize) -> Self {
        Self { threads, ..self }
    }

    /// The validation of the held-out examples `rows`.
    pub(crate) fn new(
        rows: Vec<MotionRow>,
        norm: &Normalization,
        encoder: &TextEncoder,
        cfg: &TrainConfig,
        mcfg: &MotionTrainConfig,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let inner = device.clone().without_autodiff();
        let motions: Vec<Vec<Pose>> = rows
            .iter()
            .map(|r| crate::motion::data::window(&r.frames, 0, r.frames.len().min(mcfg.frames)))
            .collect();
        let frames = motions.iter().map(Vec::len).max().unwrap_or(1);
        let n = motions.len();
        let mut x0 = vec![0f32; n * frames * POSE_DIM];
        for (b, m) in motions.iter().enumerate() {
            let mut m = m.clone();
            mcfg.ground.encode(&mut m);
            for (f, p) in m.iter().enumerate() {
                let at = (b * frames + f) * POSE_DIM;
                x0[at..at + POSE_DIM].copy_from_slice(&norm.apply(p));
            }
        }
        let mut rng = Rng(cfg.seed ^ salt::VALIDATION);
        let t = validation::bucket_timesteps(n, cfg.diffusion_steps, &mut rng);
        let noise: Vec<f32> = (0..n * frames * POSE_DIM).map(|_| rng.normal()).collect();
        let captions: Vec<String> = rows.iter().map(|r| r.captions[0].clone()).collect();
        let mut text = Vec::new();
        for chunk in captions.chunks(MotionRun::BATCH) {
            let caps: Vec<&str> = chunk.iter().map(String::as_str).collect();
            let c = to_device(encoder.encode(&caps, false, device)?, &inner)?;
            let u = to_device(
                encoder.encode(&vec![""; caps.len()], false, device)?,
                &inner,
            )?;
            text.push((c, u));
        }
        let galleries = validation::galleries(&captions);
        let absent = if cfg.eval_captions == Some(0) {
            Some("eval_captions = 0: no retrieval".to_string())
        } else if galleries.iter().all(|g| g.len() < 2) {
            Some("every validation clip has the same caption: nothing to tell it from".into())
        } else {
            None
        };
        Ok(Self {
            device: inner,
            motions,
            x0,
            frames,
            t,
            noise,
            text,
            galleries,
            absent,
            norm: norm.clone(),
            ground: mcfg.ground,
            t_total: cfg.diffusion_steps,
            threads: 1,
        })
    }

    fn lengths(&self) -> Vec<usize> {
        self.motions.iter().map(Vec::len).collect()
    }

    /// Per motion: (v MSE, bound term) averaged over its real frames, `model` on the batch.
    fn terms(
        &self,
        model: &MotionUNet,
        schedule: &Schedule,
    ) -> Result<Vec<(f64, f64)>, TrainError> {
        let (per, f) = (MotionRun::BATCH, self.frames);
        let lengths = self.lengths();
        let mut out = Vec::with_capacity(lengths.len());
        for (c, (text, _)) in self.text.iter().enumerate() {
            let range = c * per..((c + 1) * per).min(lengths.len());
            let b = range.len();
            let cut = |v: &[f32]| v[range.start * f * POSE_DIM..range.end * f * POSE_DIM].to_vec();
            let d = &self.device;
            let x0 = Tensor::<2>::from_data(TensorData::new(cut(&self.x0), [b * f, POSE_DIM]), d);
            let noise =
                Tensor::<2>::from_data(TensorData::new(cut(&self.noise), [b * f, POSE_DIM]), d);
            let t = self.t[range.clone()].to_vec();
            let t_rows: Vec<usize> = t.iter().flat_map(|&s| std::iter::repeat_n(s, f)).collect();
            let lens = &lengths[range];
            let mask = FrameMask::new(lens, f, d);
            let xt = schedule.q_sample(x0.clone(), &t_rows, noise.clone());
            let ctx = model.text_context(text.tokens.clone(), text.mask.clone());
            let outp = model.forward(xt.clone(), &mask, &t, &ctx, text.pooled.clone());
            let (mse, vb) = hybrid_terms(schedule, outp, x0, xt, noise, &t_rows);
            let (mse, vb) = (
                to_host(mse, "validation MSE")?,
                to_host(vb, "validation bound")?,
            );
            for (i, &len) in lens.iter().enumerate() {
                let rows = i * f..i * f + len;
                let mean =
                    |v: &[f32]| v[rows.clone()].iter().map(|&x| x as f64).sum::<f64>() / len as f64;
                out.push((mean(&mse), mean(&vb)));
            }
        }
        Ok(out)
    }

    /// One guided sample per held-out caption, of its motion's length (de-normalised).
    fn samples(
        &self,
        ema: &MotionUNet,
        schedule: &Schedule,
        lengths: &[usize],
    ) -> Result<Vec<Vec<Pose>>, TrainError> {
        let sc = SampleConfig {
            steps: validation::SAMPLE_STEPS,
            ..SampleConfig::default()
        };
        let mut rng = Rng(sc.seed ^ salt::VALIDATION);
        let mut samples: Vec<Vec<Pose>> = Vec::with_capacity(lengths.len());
        for (c, (cond, null)) in self.text.iter().enumerate() {
            let lens =
                &lengths[c * MotionRun::BATCH..((c + 1) * MotionRun::BATCH).min(lengths.len())];
            let f = lens.iter().copied().max().unwrap_or(1);
            let x = sample_motions(
                ema,
                schedule,
                (cond.clone(), null.clone()),
                lens,
                &sc,
                &mut rng,
                (&self.device, self.threads),
            )?;
            let x = self.norm.invert(&x);
            for (i, &len) in lens.iter().enumerate() {
                let mut m: Vec<Pose> = (0..len)
                    .map(|k| {
                        let at = (i * f + k) * POSE_DIM;
                        std::array::from_fn(|j| x[at + j])
                    })
                    .collect();
                self.ground.decode(&mut m);
                samples.push(m);
            }
        }
        Ok(samples)
    }

    /// Validates the raw `model` and the `ema` weights.
    pub(crate) fn run(
        &mut self,
        model: &MotionUNet,
        ema: &MotionUNet,
        schedule: &Schedule,
    ) -> Result<Validation, TrainError> {
        let clock = Instant::now();
        let (model, ema) = (model.valid(), ema.valid());
        let lengths = self.lengths();
        let buckets = validation::bucket_losses(
            self.t_total,
            &self.t,
            &lengths,
            &self.terms(&ema, schedule)?,
            &self.terms(&model, schedule)?,
        );
        let mut retrieval = None;
        let mut frame_step = None;
        let mut absent = self.absent.clone();
        if absent.is_none() {
            let samples = self.samples(&ema, schedule, &lengths)?;
            retrieval = validation::retrieve::<[Pose]>(
                &samples,
                &self.galleries,
                &self.motions,
                validation::motion_angle,
            );
            // Each sample against the held-out motion of its caption, cut to the same length.
            let real = self.galleries.iter().zip(&samples).map(|(g, s)| {
                let own = &self.motions[g[0]];
                validation::frame_step(&own[..own.len().min(s.len())])
            });
            frame_step = Some(validation::FrameStep {
                samples_deg: validation::median_deg(
                    samples.iter().map(|s| validation::frame_step(s)),
                ),
                real_deg: validation::median_deg(real),
            });
            if retrieval.is_none() {
                absent = Some("no validation caption has another to be told from".into());
            }
        }
        Ok(Validation {
            buckets,
            retrieval,
            retrieval_absent: absent,
            frame_step,
            seconds: clock.elapsed().as_secs_f64(),
        })
    }
}
