//! Throughput of `tpp build` on photo-sized JPEGs (1280×960), in one run beside:
//! - the inference-only time of the same models on the same, already prepared, inputs (so the
//!   pipeline's own overhead is visible), and
//! - a plain one-process Python pipeline (`scripts/bench_python_pipeline.py`: Pillow,
//!   onnxruntime, pyarrow) on the same images and models,
//!
//! with the demo models and with the demo detector that has YOLO11n-pose's compute (fixed
//! batch 1), `--decode reduced` (the default) and `--decode full` (and what the reduced decode
//! changes in the shards: verdicts, boxes, keypoints, poses); then the single-thread CPU
//! cost of each stage (header, decode at each scale, letterbox, crop) and a projection to
//! 35M images on one GPU node.
//!
//! The build and Python figures are whole processes (start, model loading, the CSV's hash and
//! the manifest included, for both); the Python loop's own timer is printed beside them.
//!
//! `cargo bench -p cli --bench build_throughput` (env: `TPP_BENCH_IMAGES`, default 200;
//! `TPP_BENCH_BATCH`, default tpp's CPU default; `TPP_BENCH_THREADS`, default all cores;
//! `TPP_BENCH_REPEATS`, default 3: interleaved build / inference-only pairs). Not a
//! test: it asserts nothing about speed, it prints figures.

use std::path::Path;
use std::time::Instant;

/// The synthetic demo models (benchmarks time the pipeline, not a model).
const DEMO_LIFTER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../manifests/demo/lifter.toml");

use opencv::core::{Mat, Vector};
use opencv::imgcodecs;

#[path = "shared/frame.rs"]
mod frame;
use frame::frame;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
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

fn tpp_build(work: &Path, captions: &str, det: &Path, out: &str, extra: &[&str]) -> (f64, u64) {
    let t = Instant::now();
    let res = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"))
        .args(["build", "--images"])
        .arg(work.join("images"))
        .arg("--detector")
        .arg(det)
        .args(["--lifter", DEMO_LIFTER])
        .args(["--captions", captions, "--out"])
        .arg(work.join(out))
        .args(["-q", "--json"])
        .args(extra)
        .output()
        .expect("run tpp");
    let wall = t.elapsed().as_secs_f64();
    assert!(
        res.status.success(),
        "tpp build failed: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&res.stdout).expect("summary");
    (wall, summary["accepted"].as_u64().unwrap_or(0))
}

/// The Python pipeline on the corpus: (seconds of its own loop, seconds of the whole process,
/// accepted). The loop excludes the interpreter's start, imports and model loading; tpp's
/// figures are whole processes, so the process time is the like-for-like one.
fn python_pipeline(root: &Path, work: &Path, captions: &str, det_onnx: &Path) -> (f64, f64, u64) {
    let py = root.join(".cache/venv/bin/python");
    let t = Instant::now();
    let res = std::process::Command::new(py)
        .arg(root.join("scripts/bench_python_pipeline.py"))
        .arg(work.join("images"))
        .arg(captions)
        .arg(det_onnx)
        .arg(root.join("manifests/demo/lifter.onnx"))
        .arg(work.join("python.parquet"))
        .output()
        .expect("run the Python pipeline (scripts/setup.sh installs its packages)");
    let process = t.elapsed().as_secs_f64();
    assert!(
        res.status.success(),
        "python pipeline failed: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&res.stdout).expect("json");
    (
        j["seconds"].as_f64().unwrap_or(f64::NAN),
        process,
        j["accepted"].as_u64().unwrap_or(0),
    )
}

/// Detector + lifter time on inputs decoded and prepared beforehand (full decodes): the
/// detector as `sessions` sessions side by side sharing `threads` (each its contiguous slice,
/// `batch` images a run, or the model's fixed batch), then one lifter session with all
/// `threads`: (detect s, lift s, crops).
fn inference_only(
    env: &runtime::Environment,
    det_manifest: &Path,
    images: &[Mat],
    threads: usize,
    sessions: usize,
    batch: usize,
) -> (f64, f64, usize) {
    let opts = |intra_threads: usize| runtime::SessionOptions {
        intra_threads: intra_threads.max(1),
        ..Default::default()
    };
    let (mut dets, _) =
        pipeline::models::load_detectors(env, det_manifest, opts(threads / sessions), sessions)
            .expect("detector");
    let (mut lifter, _) =
        pipeline::models::load_lifter(env, Path::new(DEMO_LIFTER), opts(threads)).expect("lifter");
    let dm = dets[0].manifest().clone();
    let lm = lifter.manifest().clone();
    let prepared: Vec<detect::Prepared> = images
        .iter()
        .map(|m| detect::Detector::prepare(&dm, m).expect("prep"))
        .collect();
    let filter = detect::FilterConfig::default();
    let per = prepared.len().div_ceil(sessions);
    let t = Instant::now();
    let verdicts: Vec<detect::Verdict> = std::thread::scope(|s| {
        let handles: Vec<_> = dets
            .iter_mut()
            .zip(prepared.chunks(per))
            .map(|(det, slice)| {
                let filter = &filter;
                s.spawn(move || {
                    let mut v = Vec::new();
                    for chunk in slice.chunks(batch) {
                        let refs: Vec<&detect::Prepared> = chunk.iter().collect();
                        for d in det
                            .detect(&refs, filter.candidate_score(), filter.nms_iou)
                            .expect("detect")
                        {
                            v.push(detect::judge(&d, filter));
                        }
                    }
                    v
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("detector thread"))
            .collect()
    });
    let detect_s = t.elapsed().as_secs_f64();
    let crops: Vec<Vec<f32>> = verdicts
        .iter()
        .zip(images)
        .filter_map(|(v, m)| match v {
            detect::Verdict::Accept(d) => {
                Some(pose_lift::Lifter::prepare(&lm, m, d.bbox).expect("crop"))
            }
            detect::Verdict::Reject(..) => None,
        })
        .collect();
    let t = Instant::now();
    for chunk in crops.chunks(batch) {
        let refs: Vec<&[f32]> = chunk.iter().map(Vec::as_slice).collect();
        lifter.lift(&refs).expect("lift");
    }
    (detect_s, t.elapsed().as_secs_f64(), crops.len())
}

/// The accepted records of a build, by key.
fn records(out: &Path) -> std::collections::HashMap<String, dataset::PoseRecord> {
    let m = dataset::read_manifest(out).expect("manifest");
    m.shards
        .iter()
        .flat_map(|s| dataset::read_shard(&out.join(&s.path)).expect("shard"))
        .map(|r| (r.key.clone(), r))
        .collect()
}

/// What `--decode reduced` changes against `--decode full` on the same corpus: images whose
/// verdict differs, then over the images both accept the largest and mean absolute differences
/// of the box, the keypoints' x, y (full-resolution pixels) and the pose's 135 floats.
fn accuracy_cost(reduced: &Path, full: &Path) {
    let (r, f) = (records(reduced), records(full));
    let flipped = r.keys().filter(|k| !f.contains_key(*k)).count()
        + f.keys().filter(|k| !r.contains_key(*k)).count();
    let mut stats = [(0f64, 0f64, 0usize); 3];
    let mut add = |i: usize, a: &[f32], b: &[f32]| {
        for (x, y) in a.iter().zip(b) {
            let d = (x - y).abs() as f64;
            stats[i].0 = stats[i].0.max(d);
            stats[i].1 += d;
            stats[i].2 += 1;
        }
    };
    let both: Vec<_> = r
        .iter()
        .filter_map(|(k, a)| f.get(k).map(|b| (a, b)))
        .collect();
    for (a, b) in &both {
        add(0, &a.bbox, &b.bbox);
        let xy = |kp: &[f32; 51]| -> Vec<f32> {
            kp.chunks_exact(3).flat_map(|p| [p[0], p[1]]).collect()
        };
        add(1, &xy(&a.keypoints), &xy(&b.keypoints));
        add(2, &a.pose, &b.pose);
    }
    let show = |(max, sum, n): (f64, f64, usize)| {
        format!("max {max:.3}, mean {:.4}", sum / n.max(1) as f64)
    };
    println!(
        "  accuracy of --decode reduced against --decode full: {flipped} of the verdicts differ; over the {} accepted by both: box px {}; keypoint px {}; pose (135 floats) {}",
        both.len(),
        show(stats[0]),
        show(stats[1]),
        show(stats[2])
    );
}

/// Rounds of the single-thread stage timings (the best round is printed).
const STAGE_ROUNDS: usize = 5;

fn main() {
    let n = env_usize("TPP_BENCH_IMAGES", 200);
    // 0: tpp's default for the device (the CPU's).
    let batch_arg = env_usize("TPP_BENCH_BATCH", 0);
    let batch = if batch_arg == 0 {
        pipeline::build::BuildConfig::CPU_BATCH_SIZE
    } else {
        batch_arg
    };
    let repeats = env_usize("TPP_BENCH_REPEATS", 3).max(1);
    let threads = env_usize(
        "TPP_BENCH_THREADS",
        std::thread::available_parallelism().map_or(1, |n| n.get()),
    );
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let demo_det = root.join("manifests/demo/detector.toml");
    let heavy_det = root.join("manifests/demo/detector-yolo11n-cost.toml");
    let work = tempfile::tempdir().expect("tmp");
    let (bytes, captions) = make_corpus(work.path(), n);
    eprintln!(
        "bench: corpus of {n} JPEGs 1280x960 ({:.1} MB)",
        bytes as f64 / 1e6
    );
    let images: Vec<Mat> = (0..n)
        .map(|i| {
            pipeline::decode::decode(
                &work.path().join(format!("images/img-{i:05}.jpg")),
                u64::MAX,
            )
            .expect("decode")
        })
        .collect();
    // One ONNX Runtime environment per process.
    let lib = pipeline::ortlib::find(None).expect("ONNX Runtime library");
    let env = runtime::init(&lib.path).expect("ort init");
    let per_s = |s: f64| n as f64 / s;
    let b = batch.to_string();
    let t = threads.to_string();
    let common = ["--batch-size", b.as_str(), "--threads", t.as_str()];
    println!(
        "tpp build on {n} JPEGs 1280x960, batch {batch}, {threads} threads; one run, same images and models; whole processes"
    );
    println!(
        "{:<62} {:>9} {:>10} {:>9}",
        "", "seconds", "images/s", "accepted"
    );
    let row = |name: &str, s: f64, acc: u64| {
        println!("{name:<62} {s:>9.2} {:>10.1} {acc:>9}", per_s(s));
    };
    for (k, (label, det, det_onnx)) in [
        (
            "demo models",
            &demo_det,
            root.join("manifests/demo/detector.onnx"),
        ),
        (
            "YOLO11n-pose-cost detector (fixed batch 1)",
            &heavy_det,
            root.join("manifests/demo/detector-yolo11n-cost.onnx"),
        ),
    ]
    .into_iter()
    .enumerate()
    {
        println!("{label}:");
        // This VM's speed drifts by a third from one minute to the next, so the build and the
        // per-core inference-only time are measured in `repeats` interleaved pairs and
        // compared by their minima (each pair's ratio printed too).
        let mut pairs = Vec::new();
        let mut acc_r = 0;
        let mut crops = 0;
        for r in 0..repeats {
            let (b, acc) = tpp_build(
                work.path(),
                &captions,
                det,
                &format!("out-r{k}-{r}"),
                &common,
            );
            let (dn, ln, c) = inference_only(&env, det, &images, threads, threads, batch);
            acc_r = acc;
            crops = c;
            pairs.push((b, dn, ln));
        }
        let reduced = pairs.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
        let (_, dn, ln) = *pairs
            .iter()
            .min_by(|a, b| (a.1 + a.2).total_cmp(&(b.1 + b.2)))
            .expect("one pair");
        row(
            &format!("  tpp build (the defaults), best of {repeats}"),
            reduced,
            acc_r,
        );
        row(
            &format!("  inference only: {threads} sessions × 1 thread, best of {repeats}"),
            dn + ln,
            crops as u64,
        );
        let each: Vec<String> = pairs
            .iter()
            .map(|(b, d, l)| format!("{:.2}", b / (d + l)))
            .collect();
        println!(
            "  → build ÷ inference only: {:.2} of the best times (each interleaved pair: {})",
            reduced / (dn + ln),
            each.join(", ")
        );
        let mut full_args = common.to_vec();
        full_args.extend(["--decode", "full"]);
        let (full, acc_f) = tpp_build(
            work.path(),
            &captions,
            det,
            &format!("out-f{k}"),
            &full_args,
        );
        row("  tpp build --decode full", full, acc_f);
        accuracy_cost(
            &work.path().join(format!("out-r{k}-0")),
            &work.path().join(format!("out-f{k}")),
        );
        let one = [
            "--batch-size",
            "16",
            "--threads",
            t.as_str(),
            "--detector-sessions",
            "1",
        ];
        let (single, acc_s) = tpp_build(work.path(), &captions, det, &format!("out-s{k}"), &one);
        row(
            "  tpp build --detector-sessions 1 --batch-size 16",
            single,
            acc_s,
        );
        let (py_loop, py, acc_p) = python_pipeline(&root, work.path(), &captions, &det_onnx);
        row("  plain Python (Pillow + onnxruntime + pyarrow)", py, acc_p);
        row(
            "    its loop alone (no start, imports, model loading)",
            py_loop,
            acc_p,
        );
        let (d1, l1, _) = inference_only(&env, det, &images, threads, 1, batch);
        row(
            &format!("  inference only: 1 detector session × {threads} threads"),
            d1 + l1,
            crops as u64,
        );
        println!(
            "  → tpp build (best) is {:.2}× the Python pipeline ({:.2}× its loop alone; {:.2}× with --decode full, {:.2}× with one detector session); per-core inference {:.1} ms/image detector, {:.1} ms/crop lifter",
            py / reduced,
            py_loop / reduced,
            py / full,
            py / single,
            1e3 * dn / n as f64,
            1e3 * ln / crops.max(1) as f64
        );
    }

    // Single-thread stage costs: every stage once per round, the best of the rounds, so that
    // a slow minute of this VM does not land on one stage alone.
    let jpg: Vec<Vec<u8>> = (0..n.min(50))
        .map(|i| std::fs::read(work.path().join(format!("images/img-{i:05}.jpg"))).expect("read"))
        .collect();
    let reps = jpg.len();
    let opts = runtime::SessionOptions {
        intra_threads: 1,
        ..Default::default()
    };
    let (det, _) = pipeline::models::load_detector(&env, &demo_det, opts).expect("detector");
    let (lifter, _) =
        pipeline::models::load_lifter(&env, Path::new(DEMO_LIFTER), opts).expect("lifter");
    let dm = det.manifest().clone();
    let lm = lifter.manifest().clone();
    let halves: Vec<Mat> = jpg
        .iter()
        .map(|b| pipeline::decode::decode_bytes_reduced(b, u64::MAX, 2).expect("d"))
        .collect();
    // Letterbox = resize (reader threads) + the normalised, padded input (session threads).
    // One input buffer for both, as a session has.
    let input =
        std::cell::RefCell::new(vec![0f32; 3 * (dm.input.width * dm.input.height) as usize]);
    let letterbox = |m: &Mat| {
        let p = detect::Detector::prepare(&dm, m).expect("p");
        let mut input = input.borrow_mut();
        p.write_input(&dm, &mut input).expect("input");
        std::hint::black_box(&input);
    };
    let bbox = [400.0f32, 100.0, 700.0, 900.0];
    type Stage<'a> = Box<dyn FnMut(usize) + 'a>;
    let mut stages: Vec<Stage> = vec![Box::new(|k| {
        std::hint::black_box(pipeline::decode::header_size(&jpg[k]).expect("header"));
    })];
    for s in pipeline::scale::REDUCTIONS {
        let jpg = &jpg;
        stages.push(Box::new(move |k| {
            std::hint::black_box(
                pipeline::decode::decode_bytes_reduced(&jpg[k], u64::MAX, s).expect("d"),
            );
        }));
    }
    // OpenCV's imdecode on the same files (what tpp decoded JPEGs with before TurboJPEG).
    for flag in [imgcodecs::IMREAD_COLOR, imgcodecs::IMREAD_REDUCED_COLOR_2] {
        let jpg = &jpg;
        stages.push(Box::new(move |k| {
            let buf = Mat::from_slice(&jpg[k]).expect("buf");
            std::hint::black_box(imgcodecs::imdecode(&buf, flag).expect("opencv"));
        }));
    }
    stages.push(Box::new(|k| letterbox(&images[k])));
    stages.push(Box::new(|k| letterbox(&halves[k])));
    stages.push(Box::new(|k| {
        std::hint::black_box(pose_lift::Lifter::prepare(&lm, &images[k], bbox).expect("c"));
    }));
    // The reduced path as a reader thread runs it, image after image: header, 1/2 decode,
    // letterbox, and the crop for 4 images in 5 (about the share accepted).
    stages.push(Box::new(|k| {
        let b = &jpg[k];
        std::hint::black_box(pipeline::decode::header_size(b).expect("header"));
        let half = pipeline::decode::decode_bytes_reduced(b, u64::MAX, 2).expect("d");
        letterbox(&half);
        if k % 5 != 0 {
            let [x1, y1, x2, y2] = bbox.map(|v| v / 2.0);
            std::hint::black_box(
                pose_lift::Lifter::prepare(&lm, &half, [x1, y1, x2, y2]).expect("c"),
            );
        }
    }));
    let mut best = vec![f64::INFINITY; stages.len()];
    for _ in 0..STAGE_ROUNDS {
        for (b, stage) in best.iter_mut().zip(stages.iter_mut()) {
            let t = Instant::now();
            for k in 0..reps {
                stage(k);
            }
            *b = b.min(t.elapsed().as_secs_f64() / reps as f64);
        }
    }
    drop(stages);
    let [
        header,
        d1,
        d2,
        d4,
        d8,
        cv1,
        cv2,
        letterbox_full,
        letterbox_half,
        crop,
        reduced_path,
    ] = best[..]
    else {
        unreachable!("eleven stages")
    };
    let decode_at = [d1, d2, d4, d8];
    let opencv_at = [cv1, cv2];
    println!();
    println!("single-thread CPU cost per 1280x960 JPEG (ms, best of {STAGE_ROUNDS} rounds):");
    println!(
        "  header {:.1} µs; decode full {:.2}, 1/2 {:.2}, 1/4 {:.2}, 1/8 {:.2} (OpenCV's imdecode: full {:.2}, 1/2 {:.2}); letterbox from full {:.2}, from 1/2 {:.2}; lifter crop {:.2}; all of the reduced path, image after image (header, 1/2 decode, letterbox, the crop for 4 in 5) {:.2}",
        1e6 * header,
        1e3 * decode_at[0],
        1e3 * decode_at[1],
        1e3 * decode_at[2],
        1e3 * decode_at[3],
        1e3 * opencv_at[0],
        1e3 * opencv_at[1],
        1e3 * letterbox_full,
        1e3 * letterbox_half,
        1e3 * crop,
        1e3 * reduced_path
    );

    // The road to 35M images on one node with 8 GPUs.
    let cpu_ms = 1e3 * reduced_path;
    println!();
    println!("projection: 35M images on one node with 8 GPUs (ONNX Runtime CUDA provider)");
    println!(
        "  CPU work per image here, reduced decode path: {cpu_ms:.1} ms (header + 1/2 decode + letterbox + crop for 4 in 5, as a reader thread runs them)"
    );
    println!(
        "{:<40} {:>12} {:>11} {:>10} {:>18}",
        "assumed GPU detector rate", "images/s/GPU", "node img/s", "35M days", "CPU cores to feed"
    );
    for (what, per_gpu) in [
        ("YOLO11n-pose 640, fp16, batch 32", 1000.0),
        ("YOLO11n-pose 640, fp32, batch 32", 500.0),
        ("+ HMR 2.0 ViT-H lifter, fp16", 250.0),
    ] {
        let node = 8.0 * per_gpu;
        let days = 35e6 / node / 86_400.0;
        let cores = node * cpu_ms / 1e3;
        println!("{what:<40} {per_gpu:>12.0} {node:>11.0} {days:>10.2} {cores:>18.0}");
    }
}
