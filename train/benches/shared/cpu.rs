//! What the benchmarks measure FLOP/s against: the CPU's nominal FP32 peak and a matmul on the
//! same backend.

use std::time::Instant;

use burn::prelude::*;

/// The nominal FP32 peak: the bench's threads × clock × FLOP/cycle, unless TPP_PEAK_GFLOPS says otherwise.
/// FLOP/cycle: 64 with AVX-512 (two 512-bit FMA pipes: AMD Zen 5, Intel's server cores),
/// except on AMD Zen 4 (family 25, which runs 512-bit FMAs in two halves), else 32 (two
/// 256-bit FMA pipes: AVX2 cores).
pub fn nominal_peak() -> (f64, String) {
    if let Some(g) = std::env::var("TPP_PEAK_GFLOPS")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        return (g * 1e9, format!("{g} GFLOP/s (TPP_PEAK_GFLOPS)"));
    }
    // The bench's threads (`threads()` sizes the pool first), not the machine's cores.
    let cores = rayon::current_num_threads();
    let mhz = cpuinfo("cpu MHz")
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(2000.0);
    let avx512 = cpuinfo("flags").is_some_and(|f| f.split(' ').any(|x| x == "avx512f"));
    let zen4 = cpuinfo("vendor_id").as_deref() == Some("AuthenticAMD")
        && cpuinfo("cpu family").as_deref() == Some("25");
    let per_cycle = if avx512 && !zen4 { 64.0 } else { 32.0 };
    let peak = cores as f64 * mhz * 1e6 * per_cycle;
    (
        peak,
        format!(
            "{:.0} GFLOP/s = {cores} cores × {:.2} GHz × {per_cycle} FLOP/cycle",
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

/// CPU seconds this process has used so far, all threads, user and system
/// (`/proc/self/stat`, in clock ticks of 1/100 s): over a window of steps, divided by the wall
/// time, the cores the step kept busy.
pub fn process_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // The command name may hold spaces: the fields counted from after its ')'.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|v| v.parse().ok())
        .collect();
    f.iter().sum::<f64>() / 100.0
}

/// Cores kept busy from the first of `marks` (CPU seconds, wall instant) to the `n`-th after it.
pub fn busy(marks: &[(f64, std::time::Instant)], n: usize) -> f64 {
    let ((c0, w0), (c1, w1)) = (marks[0], marks[n]);
    (c1 - c0) / (w1 - w0).as_secs_f64()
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
