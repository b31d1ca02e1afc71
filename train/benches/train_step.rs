//! Stage-1 training and sampling speed on this machine's CPU (burn `flex`), through the real
//! training loop (`train::pose::train`: batching, cached text embeddings, hybrid loss,
//! backward, AdamW, EMA) at batch 256 with captions of exactly 16 tokens (all-MiniLM-L6-v2,
//! 384 wide), for two sizes: widths 128,256 with one residual + attention block per level, and
//! widths 256,512,1024 with two. Reports samples/s, model FLOP/s and MFU (against the CPU's
//! nominal FP32 peak and against a large matmul measured on the same backend), then the time
//! per pose of guided DDPM sampling (50 steps) from each trained run.
//!
//! `cargo bench -p train --bench train_step`. Environment: `TPP_BENCH_STEPS` (timed steps,
//! default 4), `TPP_BENCH_THREADS` (both sides' threads, default every core),
//! `TPP_BENCH_SIZES` (`tiny`, `base` or `tiny,base`), `TPP_BENCH_TORCH=0` and
//! `TPP_BENCH_SAMPLE=0` (skip PyTorch's step, the sampling), `TPP_PEAK_GFLOPS` (override the
//! nominal peak).

#[path = "../tests/common/mod.rs"]
mod common;
#[path = "shared/cpu.rs"]
mod cpu;

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::prelude::*;
use train::pose::PoseUNetConfig;
use train::pose::Run;
use train::pose::train;
use train::run::TrainConfig;
use train::sampling::{SampleConfig, Sampler};
use train::text::TextEncoder;

const BATCH: usize = 256;
const TOKENS: usize = 16;

/// 64 distinct captions of exactly `TOKENS` tokens ([CLS] + 14 words + [SEP]).
fn captions(enc: &TextEncoder) -> Vec<String> {
    let words = [
        "a", "person", "slowly", "raises", "the", "left", "arm", "then", "waves", "and", "turns",
        "around", "to", "sit", "down", "on", "chair", "while", "looking", "up", "right", "hand",
        "leg", "kicks", "jumps", "forward", "back", "bends", "knees", "walks",
    ];
    let mut out = Vec::new();
    let mut k = 0usize;
    while out.len() < 64 {
        let mut rng = train::rng::Rng(k as u64);
        let c: Vec<&str> = (0..14).map(|_| words[rng.below(words.len())]).collect();
        let c = c.join(" ");
        if enc.tokenize(&[&c]).expect("tokenises")[0].len() == TOKENS && !out.contains(&c) {
            out.push(c);
        }
        k += 1;
    }
    out
}

/// 1024 rows over the captions, poses near the rest pose.
fn shards(dir: &Path, captions: &[String]) -> Vec<PathBuf> {
    let rest = pose::skeleton::rest_pose();
    let rows = (0..1024).map(|i| {
        let mut pose = rest;
        pose[(i * 7) % 132] += 0.01 * (i % 13) as f32;
        (captions[i % captions.len()].clone(), pose)
    });
    common::shards_of(dir, rows, 1024)
}

fn main() {
    let timed: usize = std::env::var("TPP_BENCH_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(4);
    let threads = cpu::threads();
    let text = train::text::installed_minilm().expect("scripts/setup.sh installs MiniLM");
    let device = Device::flex();
    let enc = TextEncoder::load(&text, &device).expect("MiniLM");
    let caps = captions(&enc);
    drop(enc);
    let dir = tempfile::tempdir().expect("tmp");
    let shards = shards(dir.path(), &caps);
    let (peak, peak_text) = cpu::nominal_peak();
    let gemm = cpu::matmul_rate(&device);
    println!(
        "stage-1 training on this CPU (burn flex), batch {BATCH}, {TOKENS} tokens × 384; {}, {threads} threads",
        cpu::model_name()
    );
    println!("nominal peak: {peak_text}");
    println!("measured 1024³ matmul on flex: {:.1} GFLOP/s", gemm / 1e9);
    println!();
    println!(
        "{:<34} {:>9} {:>10} {:>10} {:>12} {:>8} {:>9} {:>9}",
        "model", "params", "s/step", "samples/s", "GFLOP/s", "MFU", "MFU(mm)", "CPU/wall"
    );
    // The presets users train (`--preset tiny|base`).
    let all = [
        ("tiny (128,256 × 1)", "tiny", PoseUNetConfig::tiny(384)),
        ("base (256,512,1024 × 2)", "base", PoseUNetConfig::base(384)),
    ];
    let sizes = cpu::sizes();
    let mut runs = Vec::new();
    for (name, key, model) in all {
        if !sizes.iter().any(|s| s == key) {
            continue;
        }
        let run = dir.path().join(name.replace([' ', ',', '×'], "_"));
        // Step 1 is the warm-up (text embeddings computed and cached, buffers allocated);
        // the windows after it are the steady state, up to the last (which validates).
        let cfg = TrainConfig {
            // Step 1 warms up; the last validates (every run does), so neither is timed.
            steps: 2 + timed,
            batch_size: BATCH,
            log_every: 1,
            checkpoint_every: 2 + timed,
            eval_every: Some(2 + timed),
            eval_captions: Some(0),
            warmup: Some(1),
            shuffle_buffer: 1024,
            ..TrainConfig::default()
        };
        let mut windows = Vec::new();
        let mut marks = Vec::new();
        train(
            shards.clone(),
            &run,
            &model,
            &cfg,
            &text,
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
        let steady: f64 = windows[1..=timed].iter().map(|s| 1.0 / s).sum::<f64>() / timed as f64;
        let sps = 1.0 / steady;
        let flops = 3.0 * 2.0 * model.forward_macs(TOKENS) as f64 * sps;
        let params = {
            let net = model.init(&device).expect("valid");
            net.num_params()
        };
        println!(
            "{:<34} {:>8.1}M {:>10.3} {:>10.1} {:>12.1} {:>7.1}% {:>8.1}% {:>9.2}",
            name,
            params as f64 / 1e6,
            BATCH as f64 / sps,
            sps,
            flops / 1e9,
            100.0 * flops / peak,
            100.0 * flops / gemm,
            cpu::busy(&marks, timed)
        );
        runs.push((name, key, run, sps, params));
    }
    println!();
    // PyTorch's step of the same networks, same threads, same machine, same run.
    let torch = match cpu::part_on("TORCH") {
        true => cpu::torch_yardstick(timed, &["--sizes", &sizes.join(",")]),
        false => Err("TPP_BENCH_TORCH=0".into()),
    };
    match torch {
        Ok(torch) => {
            println!("PyTorch (scripts/bench_torch.py), {threads} threads, same run:");
            println!(
                "{:<34} {:>16} {:>13}",
                "model", "PyTorch samples/s", "tpp / PyTorch"
            );
            for (name, key, _, sps, params) in &runs {
                match torch.get(*key) {
                    Some(t) => {
                        println!("{:<34} {:>16.1} {:>13.2}", name, t.per_s, sps / t.per_s);
                        assert_eq!(
                            t.params, *params,
                            "PyTorch's {key} network must have tpp's parameters"
                        );
                    }
                    None => println!("{name:<34} {:>16}", "not measured"),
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
        "guided DDPM sampling, 50 steps (2 forward passes per step), MiniLM text encoding included"
    );
    println!("{:<34} {:>14} {:>14}", "model", "1 pose", "64 poses");
    for (name, _, run, _, _) in runs {
        let r = Run::load(&run, Some(&text), &device)
            .expect("loads")
            .with_threads(threads);
        let mut per = Vec::new();
        for num in [1usize, 64] {
            let cfg = SampleConfig {
                guidance: 3.0,
                steps: 50,
                seed: 1,
                num,
                sampler: Sampler::Ddpm,
            };
            r.sample(&["a person raises the left arm"], &cfg, &device)
                .expect("warm-up");
            let t = Instant::now();
            r.sample(&["a person raises the left arm"], &cfg, &device)
                .expect("samples");
            per.push(t.elapsed().as_secs_f64() / num as f64);
        }
        println!(
            "{:<34} {:>11.1} ms {:>9.2} ms/pose",
            name,
            per[0] * 1e3,
            per[1] * 1e3
        );
    }
}
