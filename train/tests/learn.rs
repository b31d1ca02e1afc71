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
use train::pose::Run;
use train::pose::train;
use train::run::{StepLog, TrainConfig};
use train::sampling::{SampleConfig, Sampler};

use train::pose::PoseUNetConfig;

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

/// Trains `model` on `shards` into `run` with MiniLM on the CPU; returns the summary and every
/// metrics line.
fn train_logged(
    shards: Vec<PathBuf>,
    run: &Path,
    model: &PoseUNetConfig,
    cfg: &TrainConfig,
) -> (train::run::TrainSummary, Vec<StepLog>) {
    let mut logs = Vec::new();
    let s = train(
        shards,
        run,
        model,
        cfg,
        &minilm(),
        train::run::Job {
            device: &Device::flex().autodiff(),
            world: &train::collective::World::single(),
            threads: common::threads(),
            on_log: &mut |l| {
                logs.push(l.clone());
                ControlFlow::Continue(())
            },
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

/// The learnability data ([`common::three_poses`]) as shards in the training frame.
fn learnability_shards(dir: &Path) -> (Vec<PathBuf>, [&'static str; 3], [[f32; 135]; 3]) {
    let (prompts, targets, rows) = common::three_poses(128);
    let frame = vec![(
        dataset::FRAME_KEY.to_string(),
        Frame::Training.name().to_string(),
    )];
    (
        common::shards_with(dir, rows.into_iter(), 200, frame),
        prompts,
        targets,
    )
}

/// The shipped defaults, only the run's length and batch set: the tiny preset learns which
/// pose each caption means, and its own validation says so — held-out captions sample poses
/// nearest their own held-out pose among 32 (R@1 ≥ 0.9) and within 10° of it (median over the
/// 21 body joints). With the old EMA rule (0.999 from step 0) this fails: R@1 0.33 and 16°
/// (measured by hand, see the closing note of the change that added this test).
#[test]
fn captions_that_decide_poses_are_learned() {
    let _turn = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().expect("tmp");
    let (shards, prompts, targets) = learnability_shards(&dir.path().join("data"));
    let device = Device::flex().autodiff();
    let cfg = TrainConfig {
        steps: 600,
        batch_size: 64,
        ..TrainConfig::default()
    };
    let run = dir.path().join("run");
    let (summary, logs) = train_logged(shards.clone(), &run, &PoseUNetConfig::tiny(384), &cfg);
    let (first, last) = (
        summary.first_loss.expect("logged"),
        summary.last_loss.expect("logged"),
    );
    // Most of each normalised channel is the rows' 5° of noise, which no caption predicts: the
    // loss falls a little (0.97 → 0.90 measured); what is learned shows in the validation.
    assert!(last < first, "loss {first} → {last}");
    assert_eq!(summary.skipped, 0);
    assert_eq!(summary.held_out, 64, "1 % of 384 rows, at least 64");
    // Ten validations, each in its step's metrics line; the last is the summary's.
    let validated: Vec<&StepLog> = logs.iter().filter(|l| l.validation.is_some()).collect();
    let steps: Vec<usize> = validated.iter().map(|l| l.step).collect();
    assert_eq!(steps, (1..=10).map(|k| 60 * k).collect::<Vec<_>>());
    let v = summary.validation.expect("validated");
    assert_eq!(
        Some(&v),
        validated.last().and_then(|l| l.validation.as_ref())
    );
    assert_eq!(v.buckets.len(), 4);
    let r = v.retrieval.as_ref().expect("retrieval");
    eprintln!("validation at step 600: {v:?}");
    assert_eq!((r.captions, r.gallery), (64, 32));
    assert!(r.r1 >= 0.9, "R@1 {r:?}");
    assert!(r.median_angle_deg <= 10.0, "median angle {r:?}");
    // The first validation (step 60) is worse than the last: the metric follows the training.
    let early = validated[0]
        .validation
        .as_ref()
        .and_then(|v| v.retrieval.clone())
        .expect("early");
    assert!(
        early.median_angle_deg > r.median_angle_deg,
        "{early:?} then {r:?}"
    );

    // Directly: guided samples for each prompt are nearest that prompt's noise-free pose.
    let sampler = Run::load(&run, None, &Device::flex()).expect("loads the run");
    for kind in [Sampler::Ddim, Sampler::Ddpm] {
        let sc = SampleConfig {
            guidance: 3.0,
            steps: 25,
            seed: 5,
            num: 4,
            sampler: kind,
        };
        let samples = sampler
            .sample(&prompts, &sc, &Device::flex())
            .expect("samples");
        for (i, s) in samples.iter().enumerate() {
            let d: Vec<f32> = targets
                .iter()
                .map(|t| pose::body_angle(s, t).expect("decodes").to_degrees())
                .collect();
            let nearest = (0..3).min_by(|a, b| d[*a].total_cmp(&d[*b])).expect("3");
            assert_eq!(
                nearest,
                i / 4,
                "{kind:?} sample {i} for {:?}: {d:?}",
                prompts[i / 4]
            );
        }
    }
    let _ = device;
}

/// The held-out rows are chosen by key hash alone (the same for the same data, whatever the
/// seed), recorded in `data.json`, never drawn by the training stream, and left out of the
/// normalisation; the per-bucket losses of a validation equal a direct computation of the
/// hybrid loss on the same rows, timesteps and noise.
#[test]
fn the_validation_split_is_stable_held_out_and_its_losses_are_the_hybrid_loss() {
    let _turn = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().expect("tmp");
    let (shards, _, _) = learnability_shards(&dir.path().join("data"));
    let enc = train::text::TextEncoder::load(&minilm(), &Device::flex()).expect("encoder");
    let scan =
        |share| train::data::scan_poses(&shards, &enc, Frame::Training, share).expect("scans");
    let (a, b) = (scan(0.01), scan(0.01));
    assert_eq!(a.split, b.split);
    assert_eq!(a.split.keys.len(), 64);
    assert_eq!(
        a.held_out.iter().map(|r| r.key.clone()).collect::<Vec<_>>(),
        a.split.keys
    );
    // The normalisation is the training rows' alone.
    let all = scan(0.0);
    assert!(all.split.absent.is_some() && all.held_out.is_empty());
    assert_ne!(all.norm, a.norm);

    let cfg = TrainConfig {
        steps: 6,
        batch_size: 8,
        eval_every: Some(3),
        eval_captions: Some(8),
        seed: 42,
        ..TrainConfig::default()
    };
    let run = dir.path().join("run");
    let (summary, _) = train_logged(shards.clone(), &run, &one_level(32), &cfg);
    let data: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("data.json")).expect("data.json"))
            .expect("json");
    let recorded: Vec<String> = data["validation"]["keys"]
        .as_array()
        .expect("keys")
        .iter()
        .map(|k| k.as_str().expect("key").to_string())
        .collect();
    assert_eq!(
        recorded, a.split.keys,
        "seed 42 holds out what the default seed does"
    );
    // The stream of training rows never yields a held-out key, and yields every other.
    let held: std::collections::HashSet<String> = recorded.iter().cloned().collect();
    let mut stream =
        train::data::ShardStream::new(shards.clone(), 50, train::rng::Rng(3), Frame::Training)
            .holding_out(std::sync::Arc::new(held.clone()));
    let mut seen = std::collections::HashSet::new();
    for _ in 0..2 * 320 {
        let row = stream.next_row(&enc).expect("row");
        assert!(!held.contains(&row.key), "{} is held out", row.key);
        seen.insert(row.key);
    }
    assert_eq!(seen.len(), 384 - 64);

    // The last validation's buckets from the final EMA, directly.
    let v = summary.validation.expect("validated");
    let device = Device::flex();
    let net = train::params::load(
        one_level(32).init(&device).expect("valid"),
        &run.join("ema.safetensors"),
        None,
        &device,
    )
    .expect("EMA");
    let norm: train::data::Normalization = serde_json::from_str(
        &std::fs::read_to_string(run.join("normalization.json")).expect("norm"),
    )
    .expect("json");
    let rows = &a.held_out;
    let mut rng = train::rng::Rng(cfg.seed ^ train::validation::SALT);
    let t = train::validation::bucket_timesteps(rows.len(), 1000, &mut rng);
    let noise: Vec<f32> = (0..rows.len() * 135).map(|_| rng.normal()).collect();
    let schedule = train::diffusion::Schedule::cosine(1000);
    for b in &v.buckets {
        let idx: Vec<usize> = (0..rows.len())
            .filter(|&i| (b.t_from..b.t_to).contains(&t[i]))
            .collect();
        assert_eq!(idx.len(), b.rows);
        let x: Vec<f32> = idx
            .iter()
            .flat_map(|&i| norm.apply(&rows[i].pose))
            .collect();
        let e: Vec<f32> = idx
            .iter()
            .flat_map(|&i| noise[i * 135..(i + 1) * 135].to_vec())
            .collect();
        let ts: Vec<usize> = idx.iter().map(|&i| t[i]).collect();
        let n = idx.len();
        let x0 = Tensor::<2>::from_data(burn::tensor::TensorData::new(x, [n, 135]), &device);
        let eps = Tensor::<2>::from_data(burn::tensor::TensorData::new(e, [n, 135]), &device);
        let xt = schedule.q_sample(x0.clone(), &ts, eps.clone());
        let caps: Vec<&str> = idx.iter().map(|&i| rows[i].caption.as_str()).collect();
        let text = enc.encode(&caps, false, &device).expect("encodes");
        let out = net.forward(xt.clone(), &ts, text.tokens, text.mask, text.pooled);
        let terms = train::diffusion::hybrid_loss(&schedule, out, x0, xt, eps, &ts, 1.0);
        let (mse, vb) = (
            terms.mse.into_scalar::<f32>() as f64,
            terms.vb.into_scalar::<f32>() as f64,
        );
        assert!(
            (mse - b.ema.mse).abs() < 1e-4 * mse.max(1.0),
            "t {}..{}: {mse} vs {}",
            b.t_from,
            b.t_to,
            b.ema.mse
        );
        assert!(
            (vb - b.ema.vb).abs() < 1e-4 * vb.abs().max(1.0),
            "t {}..{}: {vb} vs {}",
            b.t_from,
            b.t_to,
            b.ema.vb
        );
    }
    // Eight captions sampled, each ranked among 32 poses.
    let r = v.retrieval.expect("retrieval");
    assert_eq!((r.captions, r.gallery), (8, 32));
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
    // Three rows the trainer must leave out and record: a caption of spaces (no tokens), a
    // pose holding a NaN, and a finite pose whose root rotation is all zeros (which
    // `inspect --verify` flags: it would otherwise set the normalisation).
    let shards = shards_of(
        dir.path(),
        (0..30).map(|i| {
            let mut pose = poses[i % 2];
            if i == 13 {
                pose[40] = f32::NAN;
            }
            if i == 21 {
                pose[..6].fill(0.0);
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
        warmup: Some(2),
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
        train::run::Job {
            device: &device,
            world: &train::collective::World::single(),
            threads: common::threads(),
            on_log: &mut |_| ControlFlow::Continue(()),
        },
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
        train::run::Job {
            device: &device,
            world: &train::collective::World::single(),
            threads: common::threads(),
            on_log: &mut stop_at_4,
        },
    )
    .expect("first half");
    assert_eq!(first.steps, 4);
    let s = train(
        shards,
        &split,
        &model,
        &cfg,
        &minilm(),
        train::run::Job {
            device: &device,
            world: &train::collective::World::single(),
            threads: common::threads(),
            on_log: &mut |_| ControlFlow::Continue(()),
        },
    )
    .expect("resumed");
    assert_eq!(s.resumed_at, 4);
    // Each left-out row once, though 32 draws from 28 rows read the shards twice, and the
    // resumed run read them again.
    assert_eq!(s.rows_skipped, 3);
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
                ("k21".to_string(), 1, "implausible_pose".to_string()),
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
