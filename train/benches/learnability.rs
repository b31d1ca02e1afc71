//! How well stage 1 learns at a given run length and setting, on the learnability data (three
//! captions, each a distinct body pose, 128 rows each with 5° of noise per body joint; see
//! `tests/common::three_poses`): the tiny preset (widths 128, 256) with all-MiniLM-L6-v2 on the
//! CPU, the shipped defaults unless a row says otherwise. For each row it prints the run's own
//! validation (R@1 / R@3 among 32 validation poses, median angle of a sample to its caption's
//! own held-out pose; EMA v-MSE per timestep bucket) and, independently, the median body-joint
//! angle of 32 guided DDIM samples per prompt to the prompt's noise-free pose.
//!
//! `cargo bench -p train --bench learnability`. Environment: `TPP_LEARN_ROWS` picks rows by
//! name (comma-separated; default `defaults-300,defaults-600,defaults-2000,old-defaults-600`),
//! `TPP_LEARN_BATCH` (default 64), `TPP_LEARN_PRESET` (`tiny`, the default, or `base`: widths
//! 256, 512, 1024, two blocks per level). Row names: `defaults-N` (N steps), `old-defaults-N` (the
//! defaults before the EMA warm-up: lr 1e-4, warm-up 500, EMA decay 0.999 from step 0),
//! `constant-ema-N` (today's, with the old EMA rule and warm-up), `lr-X-N` (peak learning rate X, e.g.
//! `lr-3e-4-600`), `batch-B-N`, `no-cosine-N` (the learning rate held after warm-up).

#[path = "../tests/common/mod.rs"]
mod common;

use std::ops::ControlFlow;
use std::time::Instant;

use burn::prelude::*;
use train::pose::PoseUNetConfig;
use train::pose::Run;
use train::pose::train;
use train::run::{EmaSchedule, TrainConfig};
use train::sampling::SampleConfig;

fn row_config(name: &str, batch: usize) -> Option<TrainConfig> {
    let parts: Vec<&str> = name.split('-').collect();
    let steps: usize = parts.last()?.parse().ok()?;
    let d = TrainConfig {
        steps,
        batch_size: batch,
        log_every: 50,
        checkpoint_every: steps,
        ..TrainConfig::default()
    };
    Some(match parts[..parts.len() - 1] {
        ["defaults"] => d,
        ["constant", "ema"] => TrainConfig {
            ema_schedule: EmaSchedule::Constant,
            warmup: Some(500),
            ..d
        },
        ["old", "defaults"] => TrainConfig {
            lr: Some(1e-4),
            ema_schedule: EmaSchedule::Constant,
            warmup: Some(500),
            ..d
        },
        ["lr", a, b] => TrainConfig {
            lr: Some(format!("{a}-{b}").parse().ok()?),
            ..d
        },
        ["lr", a] => TrainConfig {
            lr: Some(a.parse().ok()?),
            ..d
        },
        ["batch", b] => TrainConfig {
            batch_size: b.parse().ok()?,
            ..d
        },
        ["no", "cosine"] => TrainConfig {
            // Held: a cosine over a run far longer than this one barely moves.
            steps: steps * 1000,
            warmup: Some(d.warmup_steps()),
            ..d
        },
        _ => return None,
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn main() {
    let names = std::env::var("TPP_LEARN_ROWS")
        .unwrap_or_else(|_| "defaults-300,defaults-600,defaults-2000,old-defaults-600".to_string());
    let batch: usize = std::env::var("TPP_LEARN_BATCH")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64);
    let minilm =
        train::text::installed_minilm().expect("scripts/setup.sh installs all-MiniLM-L6-v2");
    let dir = tempfile::tempdir().expect("tmp");
    let (prompts, targets, rows) = common::three_poses(128);
    let frame = vec![(
        dataset::FRAME_KEY.to_string(),
        pose::frame::Frame::Training.name().to_string(),
    )];
    let shards = common::shards_with(&dir.path().join("data"), rows.into_iter(), 200, frame);
    let model = match std::env::var("TPP_LEARN_PRESET").as_deref() {
        Ok("base") => PoseUNetConfig::base(384),
        _ => PoseUNetConfig::tiny(384),
    };
    println!(
        "| row | steps × batch | train s | val R@1 | val R@3 | val median ° (own held-out pose) | median ° to the prompt's pose (32 × 3 samples) | EMA v-MSE by t bucket |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for name in names.split(',') {
        let Some(cfg) = row_config(name, batch) else {
            eprintln!("learnability: unknown row {name:?}");
            continue;
        };
        let run = dir.path().join(name);
        let device = Device::flex().autodiff();
        let clock = Instant::now();
        let steps = if name.starts_with("no-cosine") {
            cfg.steps / 1000
        } else {
            cfg.steps
        };
        let mut stop = |l: &train::run::StepLog| {
            if l.step >= steps {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        };
        let cfg = TrainConfig {
            eval_every: Some(steps),
            ..cfg
        };
        let s = train(
            shards.clone(),
            &run,
            &model,
            &cfg,
            &minilm,
            train::run::Job {
                device: &device,
                world: &train::collective::World::single(),
                threads: common::threads(),
                on_log: &mut stop,
            },
        )
        .expect("trains");
        let secs = clock.elapsed().as_secs_f64();
        let v = s.validation.expect("validated");
        let r = v.retrieval.expect("retrieval");
        let buckets: Vec<String> = v
            .buckets
            .iter()
            .map(|b| format!("{}–{}: {:.3}", b.t_from, b.t_to - 1, b.ema.mse))
            .collect();
        let sampler = Run::load(&run, None, &Device::flex())
            .expect("loads")
            .with_threads(common::threads());
        let sc = SampleConfig {
            num: 32,
            ..SampleConfig::default()
        };
        let samples = sampler
            .sample(&prompts, &sc, &Device::flex())
            .expect("samples");
        let to_prompt: Vec<f64> = samples
            .iter()
            .enumerate()
            .map(|(i, p)| {
                (pose::body_angle(p, &targets[i / 32]).unwrap_or(f32::NAN) as f64).to_degrees()
            })
            .collect();
        println!(
            "| {name} | {steps} × {} | {secs:.0} | {:.3} | {:.3} | {:.1} | {:.1} | {} |",
            cfg.batch_size,
            r.r1,
            r.r3,
            r.median_angle_deg,
            median(to_prompt),
            buckets.join(", ")
        );
    }
}
