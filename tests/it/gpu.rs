//! The GPU code path run for real on a CPU Vulkan adapter (Mesa's lavapipe, which
//! scripts/setup.sh installs): stage 1 and stage 2 trained and sampled and the evaluator run on
//! `--device vulkan-cpu`, each beside `--device cpu` from the same seed and data, agreeing
//! within the stated tolerances; checkpoints move between the two. A few steps each: a test of
//! correctness, not a benchmark (lavapipe is a CPU, and compiles every kernel on first use).
//!
//! Tolerances, and why not bit-equal: both devices start from the same weights (drawn on the
//! host) and draw the same timesteps and noise (the run's generator), but their kernels sum in
//! other orders (tiled reductions and products on the GPU, gemm's blocking on the CPU), about
//! 1e-7 relative per operation. Measured on Mesa 22.3.6's lavapipe (2026-12-25): the same
//! loss to the last bit, weights after one step 1.8e-7 apart at most, samples 6e-8 (stage 1)
//! and 2.4e-7 (stage 2), evaluator embeddings 4.9e-6; the bounds below leave a margin of
//! 100–1000× for other drivers. On a cold kernel cache the three tests take about 10 minutes
//! on 2 cores (lavapipe compiles and autotune times every kernel once), on a warm one 3.5.

use std::path::{Path, PathBuf};

use crate::common::*;

/// `tpp ARGS --device DEVICE -q --json`, checked to succeed, its JSON summary.
fn run_on(device: &str, args: &[&str]) -> serde_json::Value {
    let mut all = args.to_vec();
    all.extend(["--device", device, "-q", "--json"]);
    let out = tpp(&all);
    assert!(
        out.status.success(),
        "{device}: {all:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("a JSON summary")
}

/// `tpp ARGS --out DIR/NAME-DEVICE.npz` on the CPU and on Vulkan: the two files written.
fn sampled_on_both(dir: &Path, name: &str, args: &[&str]) -> [PathBuf; 2] {
    ["cpu", "vulkan-cpu"].map(|d| {
        let out = dir.join(format!("{name}-{d}.npz"));
        let mut all = args.to_vec();
        all.extend(["--out", s(&out)]);
        run_on(d, &all);
        out
    })
}

/// How far two safetensors files of the same tensors are apart: the largest absolute
/// difference, and the share of values that differ by more than 1e-5.
fn weights_apart(a: &Path, b: &Path) -> (f64, f64) {
    let v = py_json(
        "import sys, json, numpy as np\n\
         from safetensors.numpy import load_file\n\
         a, b = load_file(sys.argv[1]), load_file(sys.argv[2])\n\
         assert sorted(a) == sorted(b)\n\
         d = np.concatenate([np.abs(a[k].astype(np.float64) - b[k]).ravel() for k in sorted(a)])\n\
         print(json.dumps([float(d.max()), float((d > 1e-5).mean())]))",
        &[a, b],
    );
    (v[0].as_f64().expect("max"), v[1].as_f64().expect("share"))
}

/// The largest absolute difference between array `key` of two `.npz` files.
fn npz_apart(a: &Path, b: &Path, key: &str) -> f64 {
    let v = py_json(
        &format!(
            "import sys, json, numpy as np\n\
             a, b = np.load(sys.argv[1])['{key}'], np.load(sys.argv[2])['{key}']\n\
             assert a.shape == b.shape and np.isfinite(a).all() and np.isfinite(b).all()\n\
             print(json.dumps(float(np.abs(a.astype(np.float64) - b).max())))"
        ),
        &[a, b],
    );
    v.as_f64().expect("max")
}

#[test]
fn stage_1_on_vulkan_trains_and_samples_as_it_does_on_the_cpu() {
    let f = four_people("a person raises both arms");
    let runs: Vec<_> = ["cpu", "vulkan-cpu"]
        .iter()
        .map(|d| {
            let run = f.path(&format!("run-{d}"));
            let summary = run_on(
                d,
                &[
                    "train",
                    "pose",
                    "--data",
                    s(&f.out()),
                    "--out",
                    s(&run),
                    "--steps",
                    "1",
                    "--batch-size",
                    "4",
                ],
            );
            (run, summary)
        })
        .collect();
    let ((cpu, sc), (vk, sv)) = (&runs[0], &runs[1]);
    assert!(
        sv["device"].as_str().expect("device").contains("(CPU, "),
        "the CPU Vulkan adapter, named: {}",
        sv["device"]
    );
    // One step from the same weights, batch, timesteps and noise: the same loss.
    let (lc, lv) = (
        sc["first_loss"].as_f64().expect("loss"),
        sv["first_loss"].as_f64().expect("loss"),
    );
    eprintln!("stage 1, one step: loss {lc} on the CPU, {lv} on Vulkan");
    assert!((lc - lv).abs() <= 1e-5 * lc.abs(), "{lc} vs {lv}");
    // The same update: AdamW's first step moves every weight by about the learning rate in the
    // direction of its gradient's sign, so a weight whose gradient is near enough to zero for
    // rounding to flip that sign differs by up to twice it; all others by rounding.
    let (max, share) = weights_apart(
        &cpu.join("model.safetensors"),
        &vk.join("model.safetensors"),
    );
    eprintln!("stage 1, one step: weights apart by {max} at most, {share} of them by > 1e-5");
    assert!(
        max < 1e-3 && share < 1e-3,
        "weights apart by {max} ({share} of them)"
    );
    // Sampling one run on both devices with the same seed: the same poses.
    let outs = sampled_on_both(
        f.dir.path(),
        "samples",
        &[
            "sample",
            "pose",
            "--run",
            s(cpu),
            "--prompt",
            "a person raises both arms",
            "--num",
            "2",
            "--steps",
            "4",
        ],
    );
    let apart = npz_apart(&outs[0], &outs[1], "pose6d");
    eprintln!("stage 1 samples (pose6d) apart by {apart}");
    assert!(apart < 1e-4, "samples apart by {apart}");
    // A checkpoint written on the GPU path resumes on the CPU.
    let resumed = run_on(
        "cpu",
        &[
            "train",
            "pose",
            "--data",
            s(&f.out()),
            "--out",
            s(vk),
            "--steps",
            "2",
            "--batch-size",
            "4",
        ],
    );
    assert_eq!(
        (resumed["resumed_at"].as_u64(), resumed["steps"].as_u64()),
        (Some(1), Some(2))
    );
}

#[test]
fn stage_2_trains_and_samples_on_vulkan_and_its_checkpoints_move_to_the_cpu() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = dir.path().join("motion-vk");
    let out = train_motion(&run, &["--steps", "1", "--device", "vulkan-cpu"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let first: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert!(first["first_loss"].as_f64().expect("loss").is_finite());
    let samples = sampled_on_both(
        dir.path(),
        "walk",
        &[
            "sample",
            "motion",
            "--run",
            s(&run),
            "--prompt",
            "a person walks",
            "--frames",
            "8",
            "--steps",
            "3",
        ],
    );
    let apart = npz_apart(&samples[0], &samples[1], "pose6d");
    eprintln!("stage 2 samples (pose6d) apart by {apart}");
    assert!(apart < 1e-4, "motions apart by {apart}");
    // The stage-2 checkpoint written on Vulkan resumes on the CPU.
    let out = train_motion(&run, &["--steps", "2", "--device", "cpu"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let resumed: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(resumed["resumed_at"], 1);
}

#[test]
fn the_evaluator_embeds_alike_on_vulkan_and_the_cpu() {
    let t = crate::eval::Tree::new();
    let emb: Vec<_> = ["cpu", "vulkan-cpu"]
        .iter()
        .map(|d| {
            let e = t.p(&format!("emb-{d}.npz"));
            let out = t.eval(&[
                "--reference",
                "--replications",
                "1",
                "--embeddings",
                s(&e),
                "--json",
                "--device",
                d,
            ]);
            assert!(
                out.status.success(),
                "{d}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            e
        })
        .collect();
    let ((kc, vc), (kv, vv)) = (
        crate::eval::embeddings(&emb[0]),
        crate::eval::embeddings(&emb[1]),
    );
    assert_eq!(kc, kv, "the same motions, in the same order");
    let apart = vc
        .iter()
        .zip(&vv)
        .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
    eprintln!(
        "evaluator embeddings ({} values) apart by {apart}",
        vc.len()
    );
    assert!(
        !vc.is_empty() && apart < 1e-4,
        "embeddings apart by {apart}"
    );
}
