//! Stage-2 training and sampling speed on this machine's CPU (burn `flex`), through the real
//! loop (`train::motion::train_motion`: windows, padding masks, cached text embeddings,
//! the motion U-Net with its temporal convolutions and rotary temporal attention, hybrid loss
//! over real frames, backward, AdamW, EMA) at batch 32 motions with captions of 16 tokens
//! (all-MiniLM-L6-v2), for the tiny (widths 128,256 × 1 block) and base (256,512,1024 × 2)
//! sizes at 64 and 196 frames. Reports motions/s, frames/s, model FLOP/s and MFU (against the
//! nominal FP32 peak and a measured 1024³ matmul), PyTorch's step of the same network beside it
//! (`scripts/bench_torch.py --motion`, when torch is importable), then guided DDPM sampling
//! time per motion.
//!
//! `cargo bench -p train --bench motion_step`. Environment: `TPP_BENCH_STEPS` (timed steps,
//! default 2), `TPP_BENCH_SAMPLE_STEPS` (denoising steps, default 50), `TPP_BENCH_SIZES`
//! (`tiny`, `base` or `tiny,base`, the default), `TPP_BENCH_THREADS` (both sides' threads,
//! default every core), `TPP_BENCH_TORCH=0` and `TPP_BENCH_SAMPLE=0` (skip PyTorch's step, the
//! sampling), `TPP_PEAK_GFLOPS`.

#[path = "../tests/common/mod.rs"]
mod common;
#[path = "shared/cpu.rs"]
mod cpu;

use std::ops::ControlFlow;
use std::time::Instant;

use burn::prelude::*;
use dataset::motion::MotionRecord;
use train::motion::MotionRun;
use train::motion::model::{MotionUNetConfig, Sites};
use train::motion::{MotionData, MotionTrainConfig, train_motion};
use train::pose::PoseUNetConfig;
use train::pose::train;
use train::run::TrainConfig;
use train::sampling::{SampleConfig, Sampler};

const BATCH: usize = 32;
/// "a person walks forward and then turns around to the left" and its kin: 16 MiniLM tokens.
const CAPTION: &str = "a person walks slowly forward then turns around to the left and waves";

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// 64 motions of 196 frames near the rest pose, moving a little each frame.
fn motions(path: &std::path::Path) {
    let rest = pose::skeleton::rest_pose();
    let rows: Vec<MotionRecord> = (0..64)
        .map(|i| {
            let frames = (0..196)
                .map(|f| {
                    // One joint turned a little each frame (a valid rotation: training skips
                    // rows whose 6D is not one).
                    let mut p = rest;
                    let j = 1 + (i * 7 + f) % 21;
                    let r =
                        pose::rotation::axis_angle_to_matrix([0.01 * (f % 13) as f32, 0.0, 0.0]);
                    p[pose::joint(j)].copy_from_slice(&pose::rotation::matrix_to_6d(&r));
                    p[134] = 0.05 * f as f32;
                    p
                })
                .collect::<Vec<_>>();
            MotionRecord {
                key: format!("m{i}"),
                split: "train".into(),
                source: "bench".into(),
                start_frame: 0,
                end_frame: 196,
                mirrored: false,
                fps: 20.0,
                pose: frames,
                betas: [0.0; 10],
                captions: vec![CAPTION.into()],
                tokens: vec![String::new()],
            }
        })
        .collect();
    let bytes = dataset::motion::encode_motion_shard(&rows, 1, &[]).expect("encode");
    std::fs::write(path, bytes).expect("write");
}

fn main() {
    let timed = env("TPP_BENCH_STEPS", 2);
    let sample_steps = env("TPP_BENCH_SAMPLE_STEPS", 50);
    let sizes = cpu::sizes().join(",");
    let threads = cpu::threads();
    let text = train::text::installed_minilm().expect("scripts/setup.sh installs MiniLM");
    let device = Device::flex();
    let enc = train::text::TextEncoder::load(&text, &device).expect("MiniLM");
    let tokens = enc.tokenize(&[CAPTION]).expect("tokenises")[0].len();
    drop(enc);
    let dir = tempfile::tempdir().expect("tmp");
    let shard = dir.path().join("motions.parquet");
    motions(&shard);
    let pose_shards = common::shards_of(
        &dir.path().join("poses"),
        (0..256).map(|_| (CAPTION.to_string(), pose::skeleton::rest_pose())),
        256,
    );
    let (peak, _) = cpu::nominal_peak();
    let gemm = cpu::matmul_rate(&device);
    println!(
        "stage-2 training on this CPU (burn flex, {}, {threads} threads), batch {BATCH} motions, {tokens} tokens × 384; nominal peak {:.0} GFLOP/s, measured 1024³ matmul {:.1} GFLOP/s",
        cpu::model_name(),
        peak / 1e9,
        gemm / 1e9
    );
    println!();
    println!(
        "{:<30} {:>6} {:>8} {:>9} {:>9} {:>10} {:>10} {:>7} {:>8} {:>9}",
        "model",
        "frames",
        "params",
        "s/step",
        "motions/s",
        "frames/s",
        "GFLOP/s",
        "MFU",
        "MFU(mm)",
        "CPU/wall"
    );
    let all = [
        ("tiny (128,256 × 1)", "tiny", PoseUNetConfig::tiny(384)),
        ("base (256,512,1024 × 2)", "base", PoseUNetConfig::base(384)),
    ];
    let mut runs = Vec::new();
    for (name, key, spatial) in all {
        if !sizes.split(',').any(|s| s == key) {
            continue;
        }
        // A one-step stage-1 run to start from: the speed does not depend on the weights.
        let init = dir.path().join(format!("{key}-stage1"));
        let cfg1 = TrainConfig {
            steps: 1,
            batch_size: 8,
            shuffle_buffer: 256,
            ..TrainConfig::default()
        };
        train(
            pose_shards.clone(),
            &init,
            &spatial,
            &cfg1,
            &text,
            train::run::Job {
                device: &device.clone().autodiff(),
                world: &train::collective::World::single(),
                threads,
                on_log: &mut |_| ControlFlow::Continue(()),
            },
        )
        .expect("stage 1");
        let mcfg = MotionUNetConfig::of(spatial.clone());
        let net = spatial.init(&device).expect("valid");
        let sites = Sites::of(&net, &spatial, &device);
        let params = train::motion::MotionUNet::new(net, &mcfg, &device)
            .expect("valid")
            .num_params();
        for frames in [64usize, 196] {
            let run = dir.path().join(format!("{key}-{frames}"));
            let cfg = TrainConfig {
                // Step 1 warms up; the last validates (every run does), so neither is timed.
                steps: 2 + timed,
                batch_size: BATCH,
                log_every: 1,
                checkpoint_every: 2 + timed,
                eval_every: Some(2 + timed),
                eval_captions: Some(0),
                warmup: Some(1),
                shuffle_buffer: 64,
                ..TrainConfig::default()
            };
            let mut windows = Vec::new();
            let mut marks = Vec::new();
            train_motion(
                &MotionData {
                    shards: vec![shard.clone()],
                    unconditional: vec![],
                },
                &init,
                &run,
                &cfg,
                &MotionTrainConfig {
                    frames,
                    unconditional_share: 0.0,
                    ..MotionTrainConfig::default()
                },
                Some(&text),
                train::run::Job {
                    device: &device.clone().autodiff(),
                    world: &train::collective::World::single(),
                    threads,
                    on_log: &mut |l| {
                        windows.push(l.samples_per_s);
                        marks.push((cpu::process_seconds(), std::time::Instant::now()));
                        ControlFlow::Continue(())
                    },
                },
            )
            .expect("trains");
            // Step 1 warms up (text embeddings, buffers); the steps up to the last (which
            // validates) are the steady state.
            let steady: f64 =
                windows[1..=timed].iter().map(|s| 1.0 / s).sum::<f64>() / timed as f64;
            let mps = 1.0 / steady;
            let flops = 3.0 * 2.0 * mcfg.forward_macs(frames, tokens, &sites) as f64 * mps;
            println!(
                "{:<30} {:>6} {:>7.1}M {:>9.2} {:>9.2} {:>10.0} {:>10.1} {:>6.1}% {:>7.1}% {:>9.2}",
                name,
                frames,
                params as f64 / 1e6,
                BATCH as f64 / mps,
                mps,
                mps * frames as f64,
                flops / 1e9,
                100.0 * flops / peak,
                100.0 * flops / gemm,
                cpu::busy(&marks, timed)
            );
            runs.push((name, key, frames, run, mps, params));
        }
    }
    println!();
    // PyTorch's step of the same network (scripts/bench_torch.py --motion), same run.
    let n = tokens.to_string();
    let torch = match cpu::part_on("TORCH") {
        true => cpu::torch_yardstick(timed, &["--motion", "--sizes", &sizes, "--tokens", &n]),
        false => Err("TPP_BENCH_TORCH=0".into()),
    };
    match torch {
        Ok(torch) => {
            println!("PyTorch (scripts/bench_torch.py --motion), {threads} threads, same run:");
            println!(
                "{:<30} {:>6} {:>18} {:>14}",
                "model", "frames", "PyTorch motions/s", "tpp / PyTorch"
            );
            for (name, key, frames, _, mps, params) in &runs {
                match torch.get(&format!("{key}-{frames}")) {
                    Some(t) => {
                        println!(
                            "{name:<30} {frames:>6} {:>18.2} {:>14.2}",
                            t.per_s,
                            mps / t.per_s
                        );
                        assert_eq!(
                            t.params, *params,
                            "PyTorch's {key} network must have tpp's parameters"
                        );
                    }
                    None => println!("{name:<30} {frames:>6} {:>18}", "not measured"),
                }
            }
        }
        Err(why) => println!("PyTorch: not measured ({why})"),
    }
    println!();
    if !cpu::part_on("SAMPLE") {
        return;
    }
    println!(
        "guided DDPM sampling, {sample_steps} steps (2 forward passes per step), text encoding included"
    );
    println!("{:<30} {:>6} {:>14}", "model", "frames", "per motion");
    for (name, _, frames, run, _, _) in runs {
        let r = MotionRun::load(&run, Some(&text), &device)
            .expect("loads")
            .with_threads(threads);
        let cfg = SampleConfig {
            guidance: 3.0,
            steps: sample_steps,
            seed: 1,
            num: 1,
            sampler: Sampler::Ddpm,
        };
        let t = Instant::now();
        r.sample(&[CAPTION], frames, &cfg, &device)
            .expect("samples");
        println!(
            "{:<30} {:>6} {:>12.2} s",
            name,
            frames,
            t.elapsed().as_secs_f64()
        );
    }
}
