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
    let mhz = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("cpu MHz"))
                .and_then(|l| l.split(':').nth(1))
                .and_then(|v| v.trim().parse::<f64>().ok())
        })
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
