//! ONNX Runtime settings for a detector with real compute and a fixed batch of 1 (the demo
//! detector with YOLO11n-pose's cost): one session with all cores' intra-op threads (what
//! `tpp build` does), with and without spinning, against one session per core run
//! concurrently with one thread each. Inputs are letterboxed beforehand: this times inference
//! only, to pick the defaults from.
//!
//! `cargo bench -p cli --bench ort_tuning` (env: `TPP_BENCH_IMAGES`, default 64).

use std::path::Path;
use std::time::Instant;

use opencv::core::{self as cv, Mat};

fn main() {
    let n: usize = std::env::var("TPP_BENCH_IMAGES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64);
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let lib = pipeline::ortlib::find(None).expect("ONNX Runtime library");
    let env = runtime::init(&lib.path).expect("ort init");
    let image = Mat::new_rows_cols_with_default(960, 1280, cv::CV_8UC3, cv::Scalar::all(90.0))
        .expect("mat");
    println!("ONNX Runtime settings, {n} letterboxed 1280x960 images, {cores} cores");
    println!(
        "{:<28} {:<44} {:>10} {:>10}",
        "detector", "settings", "ms/image", "images/s"
    );
    for (name, manifest) in [
        (
            "YOLO11n-pose cost, batch 1",
            "manifests/demo/detector-yolo11n-cost.toml",
        ),
        ("demo", "manifests/demo/detector.toml"),
    ] {
        let manifest = root.join(manifest);
        let load = |threads: usize, spin: bool| {
            let opts = runtime::SessionOptions {
                intra_threads: threads,
                spin,
                device: runtime::Device::Cpu,
            };
            pipeline::models::load_detector(&env, &manifest, opts)
                .expect("detector")
                .0
        };
        let dm = load(1, false).manifest().clone();
        let prepared = detect::Detector::prepare(&dm, &image).expect("prepare");
        let run = |det: &mut detect::Detector, count: usize| {
            for _ in 0..count {
                det.detect(&[&prepared], 0.25, 0.6).expect("detect");
            }
        };
        let report = |settings: String, seconds: f64| {
            println!(
                "{name:<28} {settings:<44} {:>10.1} {:>10.1}",
                1e3 * seconds / n as f64,
                n as f64 / seconds
            );
        };
        for spin in [false, true] {
            let mut det = load(cores, spin);
            run(&mut det, 2);
            let t = Instant::now();
            run(&mut det, n);
            report(
                format!("1 session × {cores} intra-op threads, spin {spin}"),
                t.elapsed().as_secs_f64(),
            );
        }
        let mut dets: Vec<detect::Detector> = (0..cores).map(|_| load(1, false)).collect();
        for d in &mut dets {
            run(d, 1);
        }
        let t = Instant::now();
        std::thread::scope(|s| {
            for d in &mut dets {
                s.spawn(|| run(d, n / cores));
            }
        });
        report(
            format!("{cores} sessions × 1 thread, concurrently"),
            t.elapsed().as_secs_f64(),
        );
    }
}
