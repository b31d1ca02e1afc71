//! What the benchmarks measure FLOP/s against: the CPU's nominal FP32 peak and a matmul on the
//! same backend.

use std::time::Instant;

use burn::prelude::*;

/// The nominal FP32 peak: cores × clock × 32 FLOP/cycle (two 256-bit FMA pipes, as on AMD
/// Zen 3/4 and most AVX2 x86 cores), unless TPP_PEAK_GFLOPS says otherwise.
pub fn nominal_peak() -> (f64, String) {
    if let Some(g) = std::env::var("TPP_PEAK_GFLOPS")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        return (g * 1e9, format!("{g} GFLOP/s (TPP_PEAK_GFLOPS)"));
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mhz = cpuinfo("cpu MHz")
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(2000.0);
    let peak = cores as f64 * mhz * 1e6 * 32.0;
    (
        peak,
        format!(
            "{:.0} GFLOP/s = {cores} cores × {:.2} GHz × 32 FLOP/cycle",
            peak / 1e9,
            mhz / 1e3
        ),
    )
}

/// The first `field` of `/proc/cpuinfo`, trimmed.
fn cpuinfo(field: &str) -> Option<String> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let line = text.lines().find(|l| l.starts_with(field))?;
    Some(line.split(':').nth(1)?.trim().to_string())
}

/// The CPU's model name (`/proc/cpuinfo`), so that every figure says which machine gave it.
pub fn model_name() -> String {
    cpuinfo("model name").unwrap_or_else(|| "unknown CPU".into())
}

/// The threads both sides of a bench run on: `TPP_BENCH_THREADS`, else every core. tpp's
/// (rayon's global pool, which burn's CPU backend and tpp's batch split use) is set here, once,
/// before anything runs; PyTorch's is passed to `scripts/bench_torch.py --threads`.
pub fn threads() -> usize {
    let n = std::env::var("TPP_BENCH_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    // Already built (a second call): the pool keeps its size.
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global();
    n
}

/// Whether `TPP_BENCH_{name}` is unset or not `0` (`TORCH`, `SAMPLE`: parts a quick run skips).
pub fn part_on(name: &str) -> bool {
    std::env::var(format!("TPP_BENCH_{name}")).map_or(true, |v| v != "0")
}

/// The sizes `TPP_BENCH_SIZES` names (`tiny`, `base` or `tiny,base`, the default).
pub fn sizes() -> Vec<String> {
    std::env::var("TPP_BENCH_SIZES")
        .unwrap_or_else(|_| "tiny,base".into())
        .split(',')
        .map(str::to_string)
        .collect()
}

/// What PyTorch measured of one network: samples (stage 2: motions) per second, and its
/// parameter count, which must equal tpp's for the comparison to hold.
#[derive(Debug, Clone, Copy)]
pub struct Torch {
    /// Samples per second.
    pub per_s: f64,
    /// Parameters of PyTorch's network.
    pub params: usize,
}

/// PyTorch's step of the same networks on [`threads`] threads, from `scripts/bench_torch.py`
/// (with `extra` arguments: `--motion` for stage 2) run with the set-up's Python, by model
/// key; `Err` says why there is none (torch not importable, the script failed).
pub fn torch_yardstick(
    steps: usize,
    extra: &[&str],
) -> Result<std::collections::HashMap<String, Torch>, String> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = std::env::var_os("TPP_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root.join(".cache/venv/bin/python"));
    let threads = threads();
    let out = std::process::Command::new(&python)
        .arg(root.join("scripts/bench_torch.py"))
        .args([
            "--threads",
            &threads.to_string(),
            "--steps",
            &steps.to_string(),
            "--json",
        ])
        .args(extra)
        .output()
        .map_err(|e| format!("{}: {e}", python.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(err.lines().last().unwrap_or("failed").to_string());
    }
    let rows: Vec<(String, f64, usize)> =
        serde_json::from_slice(&out.stdout).map_err(|e| format!("bench_torch.py --json: {e}"))?;
    Ok(rows
        .into_iter()
        .map(|(k, per_s, params)| (k, Torch { per_s, params }))
        .collect())
}

/// FLOP/s of a 1024³ matmul on `device` (best of 5).
pub fn matmul_rate(device: &Device) -> f64 {
    let n = 1024;
    let dist = burn::tensor::Distribution::Normal(0.0, 1.0);
    let a = Tensor::<2>::random([n, n], dist, device);
    let b = Tensor::<2>::random([n, n], dist, device);
    let _ = a.clone().matmul(b.clone()).sum().into_scalar::<f32>();
    let mut best = f64::MAX;
    for _ in 0..5 {
        let t = Instant::now();
        let _ = a.clone().matmul(b.clone()).sum().into_scalar::<f32>();
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (n * n * n) as f64 / best
}
