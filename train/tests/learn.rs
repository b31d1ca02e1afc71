//! End to end on CPU: a small model trained on shards in which the caption decides the pose
//! learns it — the loss falls well below its start, and guided samples for each prompt are
//! closer to that prompt's pose than to the others'. Fixed seeds throughout.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

mod common;

use burn::prelude::*;
use common::shards_of;
use pose::frame::Frame;
use pose::rotation::{axis_angle_to_matrix, matrix_to_6d};
use pose::skeleton::rest_pose;
use train::sampler::{Run, SampleConfig, Sampler};
use train::trainer::{StepLog, TrainConfig, train};
use train::unet::PoseUNetConfig;

/// The backend's random generator is process-wide: tests that seed it take turns.
static SEEDED: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn minilm() -> PathBuf {
    train::text::installed_minilm().expect("scripts/setup.sh installs all-MiniLM-L6-v2")
}

/// The rest pose with some joints rotated (axis-angle per joint index).
fn posed(rot: &[(usize, [f32; 3])]) -> [f32; 135] {
    let mut p = rest_pose();
    for (j, aa) in rot {
        p[6 * j..6 * j + 6].copy_from_slice(&matrix_to_6d(&axis_angle_to_matrix(*aa)));
    }
    p
}

fn dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// Trains `model` on `shards` into `run` with MiniLM on the CPU; returns the summary and every
/// metrics line.
fn train_logged(
    shards: Vec<PathBuf>,
    run: &Path,
    model: &PoseUNetConfig,
    cfg: &TrainConfig,
) -> (train::trainer::TrainSummary, Vec<StepLog>) {
    let mut logs = Vec::new();
    let s = train(
        shards,
        run,
        model,
        cfg,
        &minilm(),
        &Device::flex().autodiff(),
        &train::collective::World::single(),
        &mut |l| {
            logs.push(l.clone());
            ControlFlow::Continue(())
        },
    )
    .expect("trains");
    (s, logs)
}

/// A one-level U-Net of width `w`, small enough for a few seconds of CPU training.
fn one_level(w: usize) -> PoseUNetConfig {
    PoseUNetConfig::new(vec![w])
        .with_blocks_per_level(1)
        .with_heads(4)
        .with_groups(2)
        .with_text_dim(384)
}

#[test]
fn captions_that_decide_poses_are_learned() {
    let _turn = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
    let prompts = ["left arm up", "right arm up", "squat"];
    let targets = [
        posed(&[(16, [0.0, 0.0, 1.4])]),
        posed(&[(17, [0.0, 0.0, -1.4])]),
        posed(&[
            (4, [1.6, 0.0, 0.0]),
            (5, [1.6, 0.0, 0.0]),
            (1, [-1.2, 0.0, 0.0]),
            (2, [-1.2, 0.0, 0.0]),
        ]),
    ];
    let dir = tempfile::tempdir().expect("tmp");
    // Each caption has exactly one pose: every channel's variation is explained by the caption
    // (a channel of pure jitter would be unpredictable noise after per-channel normalisation).
    let shards = shards_of(
        dir.path(),
        (0..300).map(|i| (prompts[i % 3].to_string(), targets[i % 3])),
        100,
    );
    let device = Device::flex().autodiff();
    let model = PoseUNetConfig::new(vec![64, 128])
        .with_blocks_per_level(1)
        .with_heads(4)
        .with_groups(2)
        .with_text_dim(384);
    let cfg = TrainConfig {
        steps: 600,
        batch_size: 32,
        lr: 5e-3,
        warmup: 20,
        ema_decay: 0.95,
        log_every: 100,
        checkpoint_every: 300,
        shuffle_buffer: 300,
        ..TrainConfig::default()
    };
    let run = dir.path().join("run");
    let (summary, logs) = train_logged(shards, &run, &model, &cfg);
    let (first, last) = (
        summary.first_loss.expect("logged"),
        summary.last_loss.expect("logged"),
    );
    assert!(last < 0.75 * first, "loss {first} → {last}: {logs:?}");
    assert_eq!(summary.skipped, 0);
    assert!(run.join("metrics.jsonl").exists() && run.join("ema.safetensors").exists());

    let r = Run::load(&run, None, &device).expect("loads the run");
    for sampler in [Sampler::Ddim, Sampler::Ddpm] {
        let sc = SampleConfig {
            guidance: 3.0,
            steps: 25,
            seed: 5,
            num: 4,
            sampler,
        };
        let samples = r.sample(&prompts, &sc, &device).expect("samples");
        assert_eq!(samples.len(), 12);
        for (i, s) in samples.iter().enumerate() {
            let own = i / 4;
            // The shards are in the regressor's camera frame; the run trains and samples in the
            // training frame.
            let d: Vec<f32> = targets
                .iter()
                .map(|t| pose::frame::convert(t, Frame::Camera, Frame::Training))
                .map(|t| dist(&s[..132], &t[..132]))
                .collect();
            let nearest = (0..3).min_by(|a, b| d[*a].total_cmp(&d[*b])).expect("3");
            assert_eq!(
                nearest, own,
                "{sampler:?} sample {i} for {:?}: distances {d:?}",
                prompts[own]
            );
        }
    }
}

#[test]
fn a_stopped_run_resumed_from_its_checkpoint_ends_where_an_unbroken_one_does() {
    let _turn = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().expect("tmp");
    let captions = ["left arm up", "squat"];
    let poses = [
        posed(&[(16, [0.0, 0.0, 1.4])]),
        posed(&[(4, [1.6, 0.0, 0.0])]),
    ];
    // Two rows the trainer must leave out and record: a caption of spaces (no tokens) and a
    // pose holding a NaN.
    let shards = shards_of(
        dir.path(),
        (0..30).map(|i| {
            let mut pose = poses[i % 2];
            if i == 13 {
                pose[40] = f32::NAN;
            }
            let caption = if i == 7 { "   " } else { captions[i % 2] };
            (caption.to_string(), pose)
        }),
        10,
    );
    let device = Device::flex().autodiff();
    let model = one_level(32);
    let cfg = TrainConfig {
        steps: 8,
        batch_size: 4,
        warmup: 2,
        log_every: 2,
        checkpoint_every: 100,
        shuffle_buffer: 15,
        ..TrainConfig::default()
    };
    let whole = dir.path().join("whole");
    train(
        shards.clone(),
        &whole,
        &model,
        &cfg,
        &minilm(),
        &device,
        &train::collective::World::single(),
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("unbroken");
    // The same run stopped at step 4 (checkpointing on its way out), then started again.
    let split = dir.path().join("split");
    let mut stop_at_4 = |l: &StepLog| {
        if l.step == 4 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let first = train(
        shards.clone(),
        &split,
        &model,
        &cfg,
        &minilm(),
        &device,
        &train::collective::World::single(),
        &mut stop_at_4,
    )
    .expect("first half");
    assert_eq!(first.steps, 4);
    let s = train(
        shards,
        &split,
        &model,
        &cfg,
        &minilm(),
        &device,
        &train::collective::World::single(),
        &mut |_| ControlFlow::Continue(()),
    )
    .expect("resumed");
    assert_eq!(s.resumed_at, 4);
    // Each left-out row once, though 32 draws from 28 rows read the shards twice, and the
    // resumed run read them again.
    assert_eq!(s.rows_skipped, 2);
    for run in [&whole, &split] {
        let text = std::fs::read_to_string(run.join("skipped_rows.jsonl")).expect("recorded");
        let mut got: Vec<(String, u64, String)> = text
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).expect("json line");
                (
                    v["key"].as_str().expect("key").to_string(),
                    v["row"].as_u64().expect("row"),
                    v["reason"].as_str().expect("reason").to_string(),
                )
            })
            .collect();
        got.sort();
        assert_eq!(
            got,
            [
                ("k13".to_string(), 3, "non_finite_pose".to_string()),
                ("k7".to_string(), 7, "caption_without_tokens".to_string()),
            ]
        );
    }
    for f in ["model.safetensors", "ema.safetensors"] {
        let a = std::fs::read(whole.join(f)).expect("whole");
        let b = std::fs::read(split.join(f)).expect("split");
        let (ta, tb) = (
            safetensors::SafeTensors::deserialize(&a).expect("st"),
            safetensors::SafeTensors::deserialize(&b).expect("st"),
        );
        let mut names: Vec<String> = ta.names().into_iter().map(str::to_string).collect();
        names.sort();
        for n in names {
            assert_eq!(
                ta.tensor(&n).expect("a").data(),
                tb.tensor(&n).expect("b").data(),
                "{f}: {n} differs after resume"
            );
        }
    }
}
