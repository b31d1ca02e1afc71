//! Data-parallel training cost on this machine: the stage-1 loop (`train::pose::train`) at a
//! global batch of 256 for the tiny and base U-Nets, as one process and as two MPI ranks
//! (`mpirun -np 2`, 128 rows each, on the same cores), with the time per step of the gradient
//! exchange (to the host, one all-reduce, back) and of the MPI all-reduce alone, as the run's
//! metrics report them. Then a projection of the base preset on 4 nodes × 8 GPUs over a
//! 100 Gb/s network, from the measured bandwidths and stated assumptions.
//!
//! `cargo bench -p train --bench ddp_step --features mpi`. Environment: `TPP_BENCH_STEPS`
//! (timed steps, default 3). The bench launches itself under `mpirun`: a process started with
//! `TPP_DDP_CHILD=1` is one rank.

#[path = "../tests/common/mod.rs"]
mod common;

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::Command;

use burn::prelude::*;
use train::collective::World;
use train::pose::PoseUNetConfig;
use train::pose::train;
use train::run::{StepLog, TrainConfig};

const BATCH: usize = 256;
const TOKENS: usize = 16;

fn sizes(text_dim: usize) -> [(&'static str, PoseUNetConfig); 2] {
    [
        ("tiny", PoseUNetConfig::tiny(text_dim)),
        ("base", PoseUNetConfig::base(text_dim)),
    ]
}

/// One rank (or the single process): trains `TPP_DDP_SIZE` on the shards in `TPP_DDP_DATA`
/// into `TPP_DDP_RUN`.
fn child() {
    let env = |k: &str| std::env::var(k).unwrap_or_else(|_| panic!("{k} is set by the bench"));
    let world = World::from_launcher().expect("the launcher's world");
    let text = train::text::installed_minilm().expect("scripts/setup.sh installs MiniLM");
    let steps: usize = env("TPP_DDP_STEPS").parse().expect("steps");
    let shards: Vec<PathBuf> = env("TPP_DDP_DATA").split(':').map(PathBuf::from).collect();
    let model = sizes(384)
        .into_iter()
        .find(|(n, _)| *n == env("TPP_DDP_SIZE"))
        .expect("size")
        .1;
    let cfg = TrainConfig {
        steps,
        batch_size: BATCH,
        log_every: 1,
        checkpoint_every: steps,
        warmup: Some(1),
        shuffle_buffer: 1024,
        ..TrainConfig::default()
    };
    let device = Device::flex().autodiff();
    let run = PathBuf::from(env("TPP_DDP_RUN"));
    let trained = train(
        shards,
        &run,
        &model,
        &cfg,
        &text,
        train::run::Job {
            device: &device,
            world: &world,
            threads: 1,
            on_log: &mut |_| ControlFlow::Continue(()),
        },
    );
    if let Err(e) = trained {
        eprintln!("{}: {e}", world.describe());
        world.abort(1)
    }
    // Returning drops the world, which finalises MPI (exiting without it is an abnormal end).
}

/// The steady-state metrics lines of a run (the first step is the warm-up).
fn steady(run: &Path) -> Vec<StepLog> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).expect("metrics");
    let logs: Vec<StepLog> = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("line"))
        .collect();
    logs[1..].to_vec()
}

struct Measured {
    s_per_step: f64,
    sync_ms: f64,
    allreduce_ms: f64,
}

fn measure(run: &Path) -> Measured {
    let logs = steady(run);
    let n = logs.len() as f64;
    Measured {
        s_per_step: logs
            .iter()
            .map(|l| BATCH as f64 / l.samples_per_s)
            .sum::<f64>()
            / n,
        sync_ms: logs.iter().map(|l| l.sync_ms).sum::<f64>() / n,
        allreduce_ms: logs.iter().map(|l| l.allreduce_ms).sum::<f64>() / n,
    }
}

fn main() {
    if std::env::var_os("TPP_DDP_CHILD").is_some() {
        return child();
    }
    let timed: usize = std::env::var("TPP_BENCH_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let dir = tempfile::tempdir().expect("tmp");
    let rest = pose::skeleton::rest_pose();
    let rows = (0..1024).map(|i| {
        let mut pose = rest;
        pose[(i * 7) % 132] += 0.01 * (i % 13) as f32;
        (
            // 64 captions, cached after the warm-up step (as in train_step).
            format!(
                "a person slowly raises the left arm then waves number {}",
                i % 64
            ),
            pose,
        )
    });
    let shards = common::shards_of(dir.path(), rows, 1024);
    let data: Vec<String> = shards.iter().map(|p| p.display().to_string()).collect();
    let exe = std::env::current_exe().expect("own path");
    println!(
        "data-parallel stage-1 training on this machine ({} cores, burn flex), global batch {BATCH}, {TOKENS}-token captions",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!(
        "{:<6} {:>8} {:>6} {:>10} {:>11} {:>14} {:>15} {:>11}",
        "model",
        "params",
        "ranks",
        "s/step",
        "samples/s",
        "sync ms/step",
        "allreduce ms",
        "grad MB"
    );
    let mut base_shm_gbs = None;
    let mut base_params = 0usize;
    let mut base_step_s = 0.0;
    for (name, model) in sizes(384) {
        let params = model.init(&Device::flex()).expect("valid").num_params();
        let mb = 4.0 * params as f64 / 1e6;
        for ranks in [1usize, 2] {
            let run = dir.path().join(format!("{name}-{ranks}"));
            let mut cmd = if ranks == 1 {
                Command::new(&exe)
            } else {
                let mut c = Command::new("mpirun");
                c.args(["--allow-run-as-root", "--oversubscribe", "-np", "2"])
                    .arg(&exe);
                c
            };
            let status = cmd
                .env("TPP_DDP_CHILD", "1")
                .env("TPP_DDP_SIZE", name)
                .env("TPP_DDP_STEPS", (1 + timed).to_string())
                .env("TPP_DDP_DATA", data.join(":"))
                .env("TPP_DDP_RUN", &run)
                .status()
                .expect("run a rank");
            assert!(status.success(), "{name} × {ranks}: {status}");
            let m = measure(&run);
            println!(
                "{:<6} {:>7.1}M {:>6} {:>10.3} {:>11.1} {:>14.1} {:>15.1} {:>11.1}",
                name,
                params as f64 / 1e6,
                ranks,
                m.s_per_step,
                BATCH as f64 / m.s_per_step,
                m.sync_ms,
                m.allreduce_ms,
                mb
            );
            if name == "base" && ranks == 2 {
                // A 2-rank ring moves (2·(N−1)/N) = 1 buffer per rank.
                base_shm_gbs = Some(mb / 1e3 / (m.allreduce_ms / 1e3));
                base_params = params;
            }
            if name == "base" && ranks == 1 {
                base_step_s = m.s_per_step;
            }
        }
    }
    project(base_params, base_shm_gbs.expect("measured"), base_step_s);
}

/// The base preset on 4 nodes × 8 GPUs, 100 Gb/s between nodes, no overlap of the exchange
/// with the backward pass (tpp's exchange runs after it).
fn project(params: usize, shm_gbs: f64, cpu_step_s: f64) {
    let model = PoseUNetConfig::base(384);
    let flop_per_sample = 3.0 * 2.0 * model.forward_macs(TOKENS) as f64;
    let bytes = 4.0 * params as f64;
    let ranks = 32.0;
    // Assumptions, each stated in the output.
    let nic_gbs = 100.0 / 8.0; // 100 Gb/s per node, one NIC
    let pcie_gbs = 25.0; // PCIe 4.0 x16, effective, each way
    let gpu_tflops = 20.0; // burn wgpu f32 achieved on an H100-class GPU: an assumption, unmeasured
    let ring = 2.0 * (ranks - 1.0) / ranks;
    // The ring's slowest hop: the node's NIC (8 ranks' traffic funnels through one link only
    // where the ring leaves the node, once per node in a node-ordered ring) or shared memory.
    // Open MPI's shared-memory transport on a GPU server (vader with CMA): an assumption;
    // this VM's (measured, printed) is far lower and is not what a node would give.
    let node_shm_gbs = 10.0;
    let inter_ms = ring * bytes / (nic_gbs * 1e9) * 1e3;
    let intra_ms = ring * bytes / (node_shm_gbs * 1e9) * 1e3;
    let allreduce_ms = inter_ms.max(intra_ms);
    let staging_ms = 2.0 * bytes / (pcie_gbs * 1e9) * 1e3;
    println!();
    println!(
        "projection: base preset ({:.1}M params, {:.0} MB of f32 gradients), 4 nodes × 8 GPUs = 32 ranks",
        params as f64 / 1e6,
        bytes / 1e6
    );
    println!(
        "assumed: 100 Gb/s (12.5 GB/s) per node; {node_shm_gbs} GB/s shared-memory all-reduce per rank inside a node; PCIe {pcie_gbs} GB/s each way; {gpu_tflops} TFLOP/s achieved per GPU (f32, wgpu; not measured: no GPU here); the exchange does not overlap the backward pass"
    );
    println!(
        "measured here (2-core VM, not used above): shared-memory all-reduce {shm_gbs:.2} GB/s per rank; base step {cpu_step_s:.2} s at batch {BATCH}"
    );
    println!(
        "ring all-reduce: max(NIC {inter_ms:.1} ms, shared memory {intra_ms:.1} ms) = {allreduce_ms:.1} ms; host staging (GPU→host→GPU) {staging_ms:.1} ms"
    );
    println!(
        "{:>14} {:>13} {:>14} {:>12} {:>18}",
        "batch per GPU", "compute ms", "exchange ms", "efficiency", "samples/s (32 GPUs)"
    );
    for per_gpu in [256usize, 1024, 4096] {
        let compute_ms = per_gpu as f64 * flop_per_sample / (gpu_tflops * 1e12) * 1e3;
        let exchange_ms = allreduce_ms + staging_ms;
        let step_ms = compute_ms + exchange_ms;
        println!(
            "{:>14} {:>13.1} {:>14.1} {:>11.0}% {:>18.0}",
            per_gpu,
            compute_ms,
            exchange_ms,
            100.0 * compute_ms / step_ms,
            ranks * per_gpu as f64 / (step_ms / 1e3)
        );
    }
}
