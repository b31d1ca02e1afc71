//! Throughput of `tpp build` on photo-sized JPEGs, next to the inference-only time of the same
//! models on the same inputs, so the pipeline's own overhead (reading, decoding, letterboxing,
//! cropping, writing) is visible.
//!
//! `cargo bench -p cli --bench build_throughput` (env: `TPP_BENCH_IMAGES`, default 240;
//! `TPP_BENCH_BATCH`, default 16; `TPP_BENCH_THREADS`, default all cores). Not a test: it
//! asserts nothing about speed, it prints figures.

use std::path::Path;
use std::time::Instant;

/// The synthetic demo models (benchmarks time the pipeline, not a model).
const DEMO_DETECTOR: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../manifests/demo/detector.toml"
);
const DEMO_LIFTER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../manifests/demo/lifter.toml");

use opencv::core::{self as cv, Mat, Vector};
use opencv::{imgcodecs, imgproc};

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// A photo-like 1280×960 frame: smooth colour noise, a gradient, and (mostly) one red person.
fn frame(i: usize) -> Mat {
    let (w, h) = (1280, 960);
    let mut noise =
        Mat::new_rows_cols_with_default(h / 8, w / 8, cv::CV_8UC3, cv::Scalar::all(0.0))
            .expect("mat");
    cv::set_rng_seed(i as i32 + 1).expect("seed");
    cv::randu(
        &mut noise,
        &cv::Scalar::all(40.0),
        &cv::Scalar::new(150.0, 200.0, 140.0, 0.0),
    )
    .expect("randu");
    let mut img = Mat::default();
    imgproc::resize(
        &noise,
        &mut img,
        cv::Size::new(w, h),
        0.0,
        0.0,
        imgproc::INTER_CUBIC,
    )
    .expect("resize");
    let mut fine =
        Mat::new_rows_cols_with_default(h, w, cv::CV_8UC3, cv::Scalar::all(0.0)).expect("mat");
    cv::randu(&mut fine, &cv::Scalar::all(0.0), &cv::Scalar::all(24.0)).expect("randu");
    let mut sum = Mat::default();
    cv::add(&img, &fine, &mut sum, &cv::no_array(), -1).expect("add");
    let people = match i % 10 {
        0 => 0,
        1 => 2,
        _ => 1,
    };
    for p in 0..people {
        let x = 150 + (i * 37 % 500) as i32 + 560 * p;
        let y = 120 + (i * 53 % 300) as i32;
        let (pw, ph) = (140 + (i % 5) as i32 * 20, 360 + (i % 7) as i32 * 30);
        let rect = cv::Rect::new(x.min(w - pw - 1), y.min(h - ph - 1), pw, ph);
        imgproc::rectangle(
            &mut sum,
            rect,
            cv::Scalar::new(30.0, 10.0, 230.0, 0.0),
            -1,
            imgproc::LINE_8,
            0,
        )
        .expect("draw");
    }
    sum
}

fn make_corpus(dir: &Path, n: usize) -> (u64, String) {
    std::fs::create_dir_all(dir.join("images")).expect("mkdir");
    let mut csv = String::from("image,caption\n");
    let mut bytes = 0u64;
    let params = Vector::<i32>::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, 90]);
    for i in 0..n {
        let name = format!("img-{i:05}.jpg");
        let mut buf = Vector::<u8>::new();
        imgcodecs::imencode(".jpg", &frame(i), &mut buf, &params).expect("encode");
        bytes += buf.len() as u64;
        std::fs::write(dir.join("images").join(&name), buf.as_slice()).expect("write");
        csv.push_str(&format!("{name},\"a person, number {i}\"\n"));
    }
    std::fs::write(dir.join("captions.csv"), csv).expect("csv");
    (bytes, dir.join("captions.csv").display().to_string())
}

fn main() {
    let n = env_usize("TPP_BENCH_IMAGES", 240);
    let batch = env_usize("TPP_BENCH_BATCH", 16);
    let threads = env_usize(
        "TPP_BENCH_THREADS",
        std::thread::available_parallelism().map_or(1, |n| n.get()),
    );
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let det_manifest = root.join("manifests/demo/detector.toml");
    let lift_manifest = root.join("manifests/demo/lifter.toml");
    let work = tempfile::tempdir().expect("tmp");
    let t = Instant::now();
    let (bytes, captions) = make_corpus(work.path(), n);
    eprintln!(
        "bench: corpus of {n} JPEGs 1280x960 ({:.1} MB) written in {:.1} s",
        bytes as f64 / 1e6,
        t.elapsed().as_secs_f64()
    );

    // 1. The whole pipeline, as a user runs it.
    let out = work.path().join("out");
    let t = Instant::now();
    let res = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"))
        .args(["build", "--images"])
        .arg(work.path().join("images"))
        .args(["--detector", DEMO_DETECTOR, "--lifter", DEMO_LIFTER])
        .args(["--captions", &captions, "--out"])
        .arg(&out)
        .args([
            "-q",
            "--json",
            "--batch-size",
            &batch.to_string(),
            "--threads",
            &threads.to_string(),
        ])
        .output()
        .expect("run tpp");
    let wall = t.elapsed().as_secs_f64();
    assert!(
        res.status.success(),
        "tpp build failed: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&res.stdout).expect("summary");

    // 2. Inference only: the same models on the same images, decoded and prepared beforehand.
    let lib = pipeline::ortlib::find(None).expect("ONNX Runtime library");
    let env = runtime::init(&lib.path).expect("ort init");
    let opts = runtime::SessionOptions {
        intra_threads: threads,
        spin: true,
    };
    let (mut det, _) =
        pipeline::models::load_detector(&env, &det_manifest, opts).expect("detector");
    let (mut lifter, _) =
        pipeline::models::load_lifter(&env, &lift_manifest, opts).expect("lifter");
    let dm = det.manifest().clone();
    let lm = lifter.manifest().clone();
    let t = Instant::now();
    let images: Vec<Mat> = (0..n)
        .map(|i| {
            pipeline::decode::decode(
                &work.path().join(format!("images/img-{i:05}.jpg")),
                u64::MAX,
            )
            .expect("decode")
        })
        .collect();
    let decode_s = t.elapsed().as_secs_f64();
    // Timed apart, one tensor alive at a time as in the pipeline (keeping all 240 would time page faults).
    let t = Instant::now();
    for m in &images {
        std::hint::black_box(detect::Detector::prepare(&dm, m).expect("prep"));
    }
    let letterbox_s = t.elapsed().as_secs_f64();
    let prepared: Vec<detect::Prepared> = images
        .iter()
        .map(|m| detect::Detector::prepare(&dm, m).expect("prep"))
        .collect();
    let filter = detect::FilterConfig::default();
    // Detection first (timed), to know which crops to lift.
    let t = Instant::now();
    let mut verdicts = Vec::new();
    for chunk in prepared.chunks(batch) {
        let refs: Vec<&detect::Prepared> = chunk.iter().collect();
        for d in det
            .detect(&refs, filter.candidate_score(), filter.nms_iou)
            .expect("detect")
        {
            verdicts.push(detect::judge(&d, &filter));
        }
    }
    let detect_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let crops: Vec<Vec<f32>> = verdicts
        .iter()
        .zip(&images)
        .filter_map(|(v, m)| match v {
            detect::Verdict::Accept(d) => {
                Some(pose_lift::Lifter::prepare(&lm, m, d.bbox).expect("crop"))
            }
            detect::Verdict::Reject(..) => None,
        })
        .collect();
    let crop_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    for chunk in crops.chunks(batch) {
        let refs: Vec<&[f32]> = chunk.iter().map(Vec::as_slice).collect();
        lifter.lift(&refs).expect("lift");
    }
    let lift_s = t.elapsed().as_secs_f64();
    let infer = detect_s + lift_s;

    let per_s = |s: f64| n as f64 / s;
    println!(
        "tpp build throughput ({n} JPEGs 1280x960, batch {batch}, {threads} threads, demo models)"
    );
    println!(
        "  accepted {} / rejected {} (as the build says: {})",
        crops.len(),
        n - crops.len(),
        summary["accepted"]
    );
    println!(
        "  tpp build, whole pipeline (wall, incl. start-up): {wall:>8.2} s  {:>8.1} images/s",
        per_s(wall)
    );
    println!(
        "  inference only (detector + lifter):             {infer:>8.2} s  {:>8.1} images/s",
        per_s(infer)
    );
    println!(
        "    detector {:.1} ms/image, lifter {:.1} ms/crop",
        1e3 * detect_s / n as f64,
        1e3 * lift_s / crops.len().max(1) as f64
    );
    println!(
        "  single-thread stage costs: decode {:.1} ms/image, letterbox {:.1} ms/image, crop {:.2} ms/crop",
        1e3 * decode_s / n as f64,
        1e3 * letterbox_s / n as f64,
        1e3 * crop_s / crops.len().max(1) as f64
    );
    let cpu = decode_s + letterbox_s + crop_s;
    let bound = infer + cpu / threads as f64;
    println!(
        "  pipeline overhead over inference: {:.0} %",
        100.0 * (wall - infer) / infer
    );
    println!(
        "  CPU-bound floor (inference on all cores + {cpu:.2} core-s of decode/letterbox/crop spread over {threads}): \
         {bound:.2} s; the build reaches {:.0} % of it",
        100.0 * bound / wall
    );
}
