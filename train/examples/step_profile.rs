//! Where one uncut training step spends its time on this CPU: forward, loss, backward,
//! gradient collection and AdamW timed apart on a fixed batch (stage 1: 256 poses, 16 tokens
//! of 384; stage 2 with `FRAMES=F`: 32 motions of F frames, 15 tokens), for the tiny and base
//! presets. A tool for finding what to speed up, under `perf record` for instance; the benches
//! (`train_step`, `motion_step`) give the figures that are quoted, through the real loop.
//!
//! `cargo run --release -p train --example step_profile [tiny|base] [reps]`;
//! `RAYON_NUM_THREADS` sets the threads.

use std::time::Instant;

use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::{Distribution, TensorData};
use train::diffusion::{Schedule, hybrid_loss};
use train::pose::PoseUNetConfig;

fn main() {
    let mut args = std::env::args().skip(1);
    let size = args.next().unwrap_or_else(|| "tiny".into());
    let reps: usize = args.next().and_then(|r| r.parse().ok()).unwrap_or(5);
    let cfg = match size.as_str() {
        "base" => PoseUNetConfig::base(384),
        _ => PoseUNetConfig::tiny(384),
    };
    if let Ok(frames) = std::env::var("FRAMES") {
        motion(cfg, frames.parse().expect("frames"), reps);
        return;
    }
    let (b, l, d) = (256usize, 16usize, 384usize);
    let device = Device::flex().autodiff();
    device.seed(1);
    let mut model = cfg.init(&device).expect("valid");
    let schedule = Schedule::cosine(1000);
    let mut optim = burn::optim::AdamWConfig::new().init();
    let normal = Distribution::Normal(0.0, 1.0);
    let x0 = Tensor::<2>::random([b, 135], normal, &device);
    let noise = Tensor::<2>::random([b, 135], normal, &device);
    let tokens = Tensor::<3>::random([b, l, d], normal, &device);
    let mask = Tensor::<2, Bool>::from_data(TensorData::new(vec![false; b * l], [b, l]), &device);
    let pooled = Tensor::<2>::random([b, d], normal, &device);
    let t: Vec<usize> = (0..b).map(|i| (i * 397) % 1000).collect();
    let mut sums = [0f64; 5];
    let names = ["forward", "loss", "backward", "grads", "adamw"];
    for rep in 0..=reps {
        let mut marks = [0f64; 5];
        let c = Instant::now();
        let xt = schedule.q_sample(x0.clone(), &t, noise.clone());
        let out = model.forward(xt.clone(), &t, tokens.clone(), mask.clone(), pooled.clone());
        let _ = out.clone().slice([0..1, 0..1]).into_scalar::<f32>();
        marks[0] = c.elapsed().as_secs_f64();
        let c = Instant::now();
        let terms = hybrid_loss(&schedule, out, x0.clone(), xt, noise.clone(), &t, 1e-3);
        let _ = terms.loss.clone().into_scalar::<f32>();
        marks[1] = c.elapsed().as_secs_f64();
        let c = Instant::now();
        let g = terms.loss.backward();
        marks[2] = c.elapsed().as_secs_f64();
        let c = Instant::now();
        let grads = GradientsParams::from_grads(g, &model);
        marks[3] = c.elapsed().as_secs_f64();
        let c = Instant::now();
        model = optim.step(1e-4, model, grads);
        marks[4] = c.elapsed().as_secs_f64();
        if rep > 0 {
            for (s, m) in sums.iter_mut().zip(marks) {
                *s += m;
            }
        }
    }
    let total: f64 = sums.iter().sum::<f64>() / reps as f64;
    println!(
        "{size}: {:.1} ms/step, {:.1} samples/s, {} threads",
        total * 1e3,
        b as f64 / total,
        rayon::current_num_threads()
    );
    for (n, s) in names.iter().zip(sums) {
        println!("  {n:<9} {:8.1} ms", s / reps as f64 * 1e3);
    }
}

/// Stage 2's step, phase by phase: 32 motions of `frames` frames, 15 tokens.
fn motion(cfg: PoseUNetConfig, frames: usize, reps: usize) {
    use train::motion::model::FrameMask;
    use train::motion::{MotionUNet, MotionUNetConfig};
    let (b, l, d, f) = (32usize, 15usize, 384usize, frames);
    let device = Device::flex().autodiff();
    device.seed(1);
    let mcfg = MotionUNetConfig::of(cfg.clone());
    let mut model =
        MotionUNet::new(cfg.init(&device).expect("valid"), &mcfg, &device).expect("valid");
    let schedule = Schedule::cosine(1000);
    let mut optim = burn::optim::AdamWConfig::new().init();
    let normal = Distribution::Normal(0.0, 1.0);
    let x0 = Tensor::<2>::random([b * f, 135], normal, &device);
    let noise = Tensor::<2>::random([b * f, 135], normal, &device);
    let tokens = Tensor::<3>::random([b, l, d], normal, &device);
    let tmask = Tensor::<2, Bool>::from_data(TensorData::new(vec![false; b * l], [b, l]), &device);
    let pooled = Tensor::<2>::random([b, d], normal, &device);
    let t: Vec<usize> = (0..b).map(|i| (i * 397) % 1000).collect();
    let t_rows: Vec<usize> = t.iter().flat_map(|&s| std::iter::repeat_n(s, f)).collect();
    let mask = FrameMask::new(&vec![f; b], f, &device);
    let mut sums = [0f64; 4];
    for rep in 0..=reps {
        let mut marks = [0f64; 4];
        let c = Instant::now();
        let xt = schedule.q_sample(x0.clone(), &t_rows, noise.clone());
        let ctx = model.text_context(tokens.clone(), tmask.clone());
        let out = model.forward(xt.clone(), &mask, &t, &ctx, pooled.clone());
        let _ = out.clone().slice([0..1, 0..1]).into_scalar::<f32>();
        marks[0] = c.elapsed().as_secs_f64();
        let c = Instant::now();
        let terms = hybrid_loss(&schedule, out, x0.clone(), xt, noise.clone(), &t_rows, 1e-3);
        let g = terms.loss.backward();
        marks[1] = c.elapsed().as_secs_f64();
        let c = Instant::now();
        let grads = GradientsParams::from_grads(g, &model);
        marks[2] = c.elapsed().as_secs_f64();
        let c = Instant::now();
        model = optim.step(1e-4, model, grads);
        marks[3] = c.elapsed().as_secs_f64();
        if rep > 0 {
            for (s, m) in sums.iter_mut().zip(marks) {
                *s += m;
            }
        }
    }
    let total: f64 = sums.iter().sum::<f64>() / reps as f64;
    println!(
        "motion {f} frames: {:.1} ms/step, {:.2} motions/s",
        total * 1e3,
        b as f64 / total
    );
    for (n, s) in ["forward", "backward", "grads", "adamw"].iter().zip(sums) {
        println!("  {n:<9} {:8.1} ms", s / reps as f64 * 1e3);
    }
}
