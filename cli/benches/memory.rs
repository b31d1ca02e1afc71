//! Peak memory of `tpp build` against the number of CSV rows: 100k and 1M rows of captions that
//! point at missing images (so the run measures the streaming machinery, not the models).
//!
//! `cargo bench -p cli --bench memory` (env `TPP_BENCH_ROWS`, default "100000,1000000").
//! Prints the peak resident set that `tpp build` reports for itself (VmHWM).

use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// The synthetic demo models (benchmarks time the pipeline, not a model).
const DEMO_DETECTOR: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../manifests/demo/detector.toml"
);
const DEMO_LIFTER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../manifests/demo/lifter.toml");

fn main() {
    let sizes: Vec<usize> = std::env::var("TPP_BENCH_ROWS")
        .unwrap_or_else(|_| "100000,1000000".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let work = tempfile::tempdir().expect("tmp");
    std::fs::create_dir_all(work.path().join("images")).expect("mkdir");
    println!("tpp build peak memory vs CSV rows (every image missing, so every row is rejected)");
    println!(
        "{:>10} {:>10} {:>12} {:>10} {:>14}",
        "rows", "CSV MB", "peak RSS MiB", "seconds", "rows/s"
    );
    for n in sizes {
        let csv = work.path().join(format!("captions-{n}.csv"));
        {
            let mut f = std::io::BufWriter::new(std::fs::File::create(&csv).expect("csv"));
            writeln!(f, "key,image,caption").expect("write");
            for i in 0..n {
                writeln!(
                    f,
                    "k{i:09},img/{i:09}.jpg,\"a person, doing thing number {i} with some words\""
                )
                .expect("write");
            }
        }
        let mb = std::fs::metadata(&csv).expect("csv").len() as f64 / 1e6;
        let out = work.path().join(format!("out-{n}"));
        let t = Instant::now();
        let res = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"))
            .args(["build", "--images"])
            .arg(work.path().join("images"))
            .args(["--detector", DEMO_DETECTOR, "--lifter", DEMO_LIFTER])
            .arg("--captions")
            .arg(&csv)
            .arg("--out")
            .arg(&out)
            .args(["-q", "--json"])
            .output()
            .expect("run tpp");
        let secs = t.elapsed().as_secs_f64();
        assert!(
            res.status.success(),
            "{}",
            String::from_utf8_lossy(&res.stderr)
        );
        let s: serde_json::Value = serde_json::from_slice(&res.stdout).expect("summary");
        assert_eq!(s["rejected"], n as u64);
        println!(
            "{:>10} {:>10.1} {:>12.1} {:>10.1} {:>14.0}",
            n,
            mb,
            s["peak_rss_mib"].as_f64().unwrap_or(0.0),
            secs,
            n as f64 / secs
        );
        std::fs::remove_dir_all(Path::new(&out)).ok();
    }
}
