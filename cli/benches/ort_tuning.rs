//! ONNX Runtime settings, measured to pick `tpp build`'s defaults from: one session with all
//! cores' intra-op threads, with and without spinning, against one single-threaded session per
//! core run side by side (what `--detector-sessions` does), at several batch sizes, with and
//! without ONNX Runtime's CPU memory arena. Each setting runs in a process of its own, so that
//! its peak resident memory is its own. Inputs are letterboxed photo-like frames prepared
//! beforehand: this times inference only.
//!
//! `cargo bench -p cli --bench ort_tuning` (env: `TPP_BENCH_IMAGES`, default 64).

use std::path::Path;
use std::time::Instant;

#[path = "shared/frame.rs"]
mod frame;

/// Set in a child: the setting it measures (`detector|sessions|threads|spin|arena|batch`).
const CHILD: &str = "TPP_ORT_TUNING_SETTING";

#[derive(Debug, Clone, Copy)]
struct Setting {
    detector: &'static str,
    sessions: usize,
    threads: usize,
    spin: bool,
    arena: bool,
    batch: usize,
}

const DETECTORS: [(&str, &str); 2] = [
    (
        "YOLO11n-pose cost",
        "manifests/demo/detector-yolo11n-cost.toml",
    ),
    ("demo", "manifests/demo/detector.toml"),
];

/// Runs one setting in this process and prints `ms_per_image peak_rss_mib`.
fn child(s: Setting, n: usize) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let manifest = DETECTORS
        .iter()
        .find(|d| d.0 == s.detector)
        .map(|d| root.join(d.1))
        .expect("detector");
    let lib = pipeline::ortlib::find(None).expect("ONNX Runtime library");
    let env = runtime::init(&lib.path).expect("ort init");
    let opts = runtime::SessionOptions {
        intra_threads: s.threads,
        spin: s.spin,
        device: runtime::Device::Cpu,
        arena: s.arena,
    };
    let (mut dets, _) =
        pipeline::models::load_detectors(&env, &manifest, opts, s.sessions).expect("detector");
    let dm = dets[0].manifest().clone();
    let prepared: Vec<detect::Prepared> = (0..8)
        .map(|i| detect::Detector::prepare(&dm, &frame::frame(i)).expect("prepare"))
        .collect();
    let per = n / s.sessions;
    let run = |det: &mut detect::Detector, count: usize| {
        let mut k = 0;
        while k < count {
            let group: Vec<&detect::Prepared> = (k..(k + s.batch).min(count))
                .map(|i| &prepared[i % prepared.len()])
                .collect();
            det.detect(&group, 0.25, 0.6).expect("detect");
            k += group.len();
        }
    };
    for d in &mut dets {
        run(d, s.batch);
    }
    let t = Instant::now();
    std::thread::scope(|sc| {
        for d in &mut dets {
            sc.spawn(|| run(d, per));
        }
    });
    let secs = t.elapsed().as_secs_f64();
    println!(
        "{} {}",
        1e3 * secs / (per * s.sessions) as f64,
        dataset::peak_rss_mib()
    );
}

fn main() {
    let n: usize = std::env::var("TPP_BENCH_IMAGES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64);
    if let Ok(spec) = std::env::var(CHILD) {
        let f: Vec<&str> = spec.split('|').collect();
        let detector = DETECTORS.iter().find(|d| d.0 == f[0]).expect("detector").0;
        child(
            Setting {
                detector,
                sessions: f[1].parse().expect("sessions"),
                threads: f[2].parse().expect("threads"),
                spin: f[3] == "true",
                arena: f[4] == "true",
                batch: f[5].parse().expect("batch"),
            },
            n,
        );
        return;
    }
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    println!(
        "ONNX Runtime settings, {n} letterboxed 1280x960 frames, {cores} cores, one process each"
    );
    println!(
        "{:<20} {:>5} {:<40} {:>9} {:>9} {:>13}",
        "detector", "batch", "settings", "ms/image", "images/s", "peak RSS MiB"
    );
    let mut settings = Vec::new();
    for (detector, _) in DETECTORS {
        // The YOLO11n-cost export has a fixed batch of 1, as many real exports do.
        let batches: &[usize] = if detector == "demo" {
            &[1, 4, 16]
        } else {
            &[1]
        };
        for &batch in batches {
            let one = Setting {
                detector,
                sessions: 1,
                threads: cores,
                spin: false,
                arena: true,
                batch,
            };
            let per_core = Setting {
                sessions: cores,
                threads: 1,
                ..one
            };
            settings.extend([
                one,
                Setting { spin: true, ..one },
                per_core,
                Setting {
                    arena: false,
                    ..per_core
                },
            ]);
        }
    }
    let exe = std::env::current_exe().expect("own path");
    for s in settings {
        let spec = format!(
            "{}|{}|{}|{}|{}|{}",
            s.detector, s.sessions, s.threads, s.spin, s.arena, s.batch
        );
        let out = std::process::Command::new(&exe)
            .env(CHILD, &spec)
            .output()
            .expect("run a setting");
        assert!(
            out.status.success(),
            "setting {spec} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8_lossy(&out.stdout);
        let v: Vec<f64> = text
            .split_whitespace()
            .map(|x| x.parse().expect("number"))
            .collect();
        let label = format!(
            "{} session{} × {} thread{}{}{}",
            s.sessions,
            if s.sessions == 1 { "" } else { "s" },
            s.threads,
            if s.threads == 1 { "" } else { "s" },
            if s.spin { ", spinning" } else { "" },
            if s.arena { "" } else { ", no arena" },
        );
        println!(
            "{:<20} {:>5} {label:<40} {:>9.2} {:>9.1} {:>13.0}",
            s.detector,
            s.batch,
            v[0],
            1e3 / v[0],
            v[1]
        );
    }
}
