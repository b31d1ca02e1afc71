//! `tpp train pose` and `tpp sample pose` through the binary: training on what `tpp build`
//! wrote, resuming from a checkpoint, the loss curve, samples read back by numpy and checked
//! against scipy's rotations, stick figures where the layout puts them, a T5 text encoder, and
//! bad input named.

use std::path::{Path, PathBuf};

use crate::common::*;
use opencv::prelude::*;
use report::draw::{CurveLayout, SheetLayout, colors, viewed_joints};

fn built() -> Fixture {
    four_people("a person stands")
}

/// A JSON file of a run, parsed.
fn json_file(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// `tpp train pose --data DATA --out RUN --batch-size 4 --json -q` and `extra`.
fn train(data: &Path, run: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train",
        "pose",
        "--data",
        s(data),
        "--out",
        s(run),
        "--batch-size",
        "4",
        "--json",
        "-q",
    ];
    args.extend_from_slice(extra);
    tpp(&args)
}

/// `tpp sample pose --run RUN --out OUT --steps 4 --json -q` and `extra`.
fn sample(run: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "sample",
        "pose",
        "--run",
        s(run),
        "--out",
        s(out),
        "--steps",
        "4",
        "--json",
        "-q",
    ];
    args.extend_from_slice(extra);
    tpp(&args)
}

/// The `.npz` read by numpy; axis-angle recomputed from `pose6d` with numpy Gram-Schmidt and
/// scipy's `Rotation.as_rotvec`.
const NPZ_CHECK: &str = r#"
import json, sys
import numpy as np
from scipy.spatial.transform import Rotation as R
z = np.load(sys.argv[1])
p = z["pose6d"]
def gs(d):
    a1, a2 = d[:3].astype(np.float64), d[3:].astype(np.float64)
    b1 = a1 / np.linalg.norm(a1)
    u = a2 - b1.dot(a2) * b1
    b2 = u / np.linalg.norm(u)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=1)
aa = np.array([[R.from_matrix(gs(r[6 * j:6 * j + 6])).as_rotvec() for j in range(22)] for r in p])
err = max(np.abs(aa[:, 0] - z["global_orient"]).max(),
          np.abs(aa[:, 1:].reshape(len(p), 63) - z["body_pose"]).max())
print(json.dumps({
    "shapes": {k: list(z[k].shape) for k in z.files},
    "dtypes": {k: str(z[k].dtype) for k in z.files},
    "err": float(err),
    "transl_equal": bool((z["transl"] == p[:, 132:]).all()),
    "prompt": z["prompt"].tolist(),
    "prompt_index": z["prompt_index"].tolist(),
    "settings": json.loads(str(z["settings"])),
    "pose6d": p.tolist(),
}))
"#;

fn read_npz(path: &Path) -> serde_json::Value {
    py_json(NPZ_CHECK, &[path])
}

fn imread(path: &Path) -> opencv::core::Mat {
    let m = opencv::imgcodecs::imread(s(path), opencv::imgcodecs::IMREAD_COLOR).expect("imread");
    assert!(m.rows() > 0, "{} decodes", path.display());
    m
}

fn pixel(m: &opencv::core::Mat, x: i32, y: i32) -> (u8, u8, u8) {
    let p = m.at_2d::<opencv::core::Vec3b>(y, x).expect("inside");
    (p[0], p[1], p[2])
}

fn near(a: (u8, u8, u8), b: (u8, u8, u8)) -> bool {
    let d = |x: u8, y: u8| (x as i32 - y as i32).abs();
    d(a.0, b.0) <= 12 && d(a.1, b.1) <= 12 && d(a.2, b.2) <= 12
}

/// `n` rows of two captions (arms up / arms down) written straight as a shard (160: enough for
/// a validation set of 64).
fn two_pose_shards(dir: &Path, n: usize) -> PathBuf {
    use pose::rotation::{axis_angle_to_matrix, matrix_to_6d};
    let mut w = dataset::ShardWriter::new(
        dir,
        dataset::ShardConfig {
            rows_per_shard: 1000,
            zstd_level: 1,
        },
        vec![],
    )
    .expect("writer");
    for i in 0..n {
        let up = i % 2 == 0;
        let mut pose = pose::skeleton::rest_pose();
        let z = if up { 1.3 } else { -1.3 };
        pose[pose::joint(16)].copy_from_slice(&matrix_to_6d(&axis_angle_to_matrix([0.0, 0.0, z])));
        pose[pose::joint(17)].copy_from_slice(&matrix_to_6d(&axis_angle_to_matrix([0.0, 0.0, -z])));
        w.push(dataset::PoseRecord {
            key: format!("row{i}"),
            caption: if up { "arms up" } else { "arms down" }.into(),
            image: String::new(),
            pose,
            betas: [0.0; 10],
            camera: [1.0, 0.0, 0.0],
            bbox: [0.0, 0.0, 100.0, 200.0],
            keypoints: [0.0; 51],
            det_score: 1.0,
            width: 100,
            height: 200,
        })
        .expect("push");
    }
    let written = w.finish().expect("finish");
    dir.join(&written[0].path)
        .parent()
        .expect("folder")
        .to_path_buf()
}

#[test]
fn a_run_validates_on_held_out_rows_and_reports_it_everywhere() {
    let f = Fixture::new();
    let data = two_pose_shards(&f.path("shards"), 160);
    let run = f.path("run");
    let out = tpp(&[
        "train",
        "pose",
        "--data",
        s(&data),
        "--out",
        s(&run),
        "--steps",
        "5",
        "--batch-size",
        "8",
        "--json",
    ]);
    let summary = expect_code(&out, 0);
    // 64 of 160 rows held out (1 %, at least 64); a validation at every step (ten per run:
    // here each of the five), the last in the summary.
    assert_eq!(summary["held_out"], 64, "{summary}");
    let v = &summary["validation"];
    assert_eq!(v["buckets"].as_array().expect("buckets").len(), 4, "{v}");
    let r = &v["retrieval"];
    assert_eq!(
        (r["captions"].as_u64(), r["gallery"].as_u64()),
        (Some(64), Some(32)),
        "{r}"
    );
    for k in ["r1", "r3", "median_angle_deg"] {
        assert!(r[k].as_f64().is_some_and(f64::is_finite), "{k}: {r}");
    }
    assert_eq!(summary["warmup"], 0, "5 % of 5 steps, rounded down");
    assert_eq!(summary["ema_schedule"], "warmup");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("validation on 64 held-out") && stderr.contains("R@1"),
        "{stderr}"
    );
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json"))
        .collect();
    let validated: Vec<u64> = lines
        .iter()
        .filter(|l| l.get("validation").is_some())
        .map(|l| l["step"].as_u64().expect("step"))
        .collect();
    assert_eq!(validated, (1..=5).collect::<Vec<_>>());
    let data_json = json_file(&run.join("data.json"));
    assert_eq!(
        data_json["validation"]["keys"].as_array().map(Vec::len),
        Some(64)
    );
    // The loss picture: losses, then retrieval, then the angle.
    let curve = imread(&run.join("loss.png"));
    assert_eq!(
        (curve.cols(), curve.rows()),
        (CurveLayout::SIZE.0, 3 * CurveLayout::SIZE.1)
    );

    // Too few rows for a validation set: the run says why, and reports none.
    let small = f.path("small");
    let few = two_pose_shards(&f.path("few"), 100);
    let summary = expect_code(&train(&few, &small, &["--steps", "2"]), 0);
    assert!(summary.get("validation").is_none(), "{summary}");
    let why = summary["validation_absent"].as_str().expect("reason");
    assert!(why.contains("100 trainable rows"), "{why}");
}

#[test]
fn a_run_recorded_before_the_ema_warm_up_resumes_with_its_constant_decay_and_says_so() {
    let f = built();
    let run = f.path("run");
    expect_code(&train(&f.out(), &run, &["--steps", "2"]), 0);
    // What a run of the previous tpp recorded: no EMA schedule, a fixed warm-up, no split.
    let path = run.join("train.json");
    let mut cfg = json_file(&path);
    cfg.as_object_mut().expect("object").remove("ema_schedule");
    cfg["warmup"] = serde_json::json!(500);
    std::fs::write(&path, cfg.to_string()).expect("write");
    let out = tpp(&[
        "train",
        "pose",
        "--data",
        s(&f.out()),
        "--out",
        s(&run),
        "--batch-size",
        "4",
        "--steps",
        "4",
        "--json",
    ]);
    let summary = expect_code(&out, 0);
    assert_eq!(summary["resumed_at"], 2);
    assert_eq!(summary["ema_schedule"], "constant");
    assert_eq!(summary["warmup"], 500);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("recorded before the EMA warm-up rule"),
        "{stderr}"
    );
    let saved = json_file(&path);
    assert_eq!(saved["ema_schedule"], "constant", "now recorded explicitly");
}

#[test]
fn trains_on_a_build_resumes_plots_and_samples() {
    let f = built();
    let run = f.path("run");
    let out = train(&f.out(), &run, &["--steps", "3"]);
    let summary = expect_code(&out, 0);
    assert_eq!(
        (summary["steps"].as_u64(), summary["resumed_at"].as_u64()),
        (Some(3), Some(0))
    );
    // The fixture was built with the demo models, and the run says so.
    assert_eq!(summary["demo_models"], true);
    let device = summary["device"].as_str().expect("the device, in words");
    assert!(device.starts_with("the CPU (flex, "), "{device}");
    // The step was cut across the CPU's threads (every core unless --threads says otherwise).
    assert_eq!(
        summary["threads"],
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    for file in [
        "config.json",
        "train.json",
        "normalization.json",
        "text_encoder.json",
        "model.safetensors",
        "ema.safetensors",
        "checkpoint.json",
        "metrics.jsonl",
        "loss.png",
    ] {
        assert!(run.join(file).is_file(), "{file} missing");
    }
    let summary = expect_code(&train(&f.out(), &run, &["--steps", "5"]), 0);
    assert_eq!(
        (summary["steps"].as_u64(), summary["resumed_at"].as_u64()),
        (Some(5), Some(3))
    );
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).expect("metrics");
    assert!(
        lines
            .lines()
            .all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok())
    );
    let curve = imread(&run.join("loss.png"));
    assert_eq!((curve.cols(), curve.rows()), CurveLayout::SIZE);

    // Two prompts, two samples each.
    let npz = f.path("samples.npz");
    let png = f.path("samples.png");
    let prompts = ["a person stands", "someone jumps high"];
    let out = sample(
        &run,
        &npz,
        &[
            "--prompt",
            prompts[0],
            "--prompt",
            prompts[1],
            "--num",
            "2",
            "--seed",
            "9",
            "--png",
            s(&png),
        ],
    );
    let summary = expect_code(&out, 0);
    assert_eq!(summary["poses"].as_u64(), Some(4));
    let z = read_npz(&npz);
    assert_eq!(z["shapes"]["pose6d"], serde_json::json!([4, 135]));
    assert_eq!(z["shapes"]["global_orient"], serde_json::json!([4, 3]));
    assert_eq!(z["shapes"]["body_pose"], serde_json::json!([4, 63]));
    assert_eq!(z["shapes"]["transl"], serde_json::json!([4, 3]));
    assert_eq!(z["dtypes"]["body_pose"], "float32");
    assert!(
        z["err"].as_f64().expect("err") < 1e-4,
        "axis-angle vs scipy: {}",
        z["err"]
    );
    assert_eq!(z["transl_equal"], true);
    assert_eq!(
        z["prompt"],
        serde_json::json!([prompts[0], prompts[0], prompts[1], prompts[1]])
    );
    assert_eq!(z["prompt_index"], serde_json::json!([0, 0, 1, 1]));
    assert_eq!(z["settings"]["sample"]["seed"], 9);
    assert_eq!(z["settings"]["sample"]["sampler"], "ddpm");
    // A new run trains, and samples, in the training frame (y up, facing +z).
    assert_eq!(z["settings"]["frame"], "training-y-up");

    // Every joint of every sample is drawn where the sheet's layout puts it.
    let sheet = imread(&png);
    let lay = SheetLayout {
        rows: 2,
        columns: 2,
    };
    assert_eq!((sheet.cols(), sheet.rows()), lay.size());
    for i in 0..4 {
        let pose: [f32; 135] =
            std::array::from_fn(|k| z["pose6d"][i][k].as_f64().expect("number") as f32);
        let rel = viewed_joints(&pose, pose::frame::Frame::Training).expect("decodes");
        for side in [false, true] {
            let v = lay.view(i / 2, i % 2, side);
            for (j, p) in rel.iter().enumerate() {
                let (x, y) = v.point(*p);
                assert!(
                    near(pixel(&sheet, x, y), colors::CENTER),
                    "sample {i} joint {j} (side {side}) at ({x}, {y}): {:?}",
                    pixel(&sheet, x, y)
                );
            }
        }
    }

    // Same seed, same samples; DDIM is deterministic and differs from DDPM.
    let again = f.path("again.npz");
    let args = [
        "--prompt", prompts[0], "--prompt", prompts[1], "--num", "2", "--seed", "9",
    ];
    expect_code(&sample(&run, &again, &args), 0);
    assert_eq!(read_npz(&again)["pose6d"], z["pose6d"]);
    // A bare file name is written in the working folder.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"))
        .current_dir(f.path(""))
        .args([
            "sample",
            "pose",
            "--run",
            s(&run),
            "--prompt",
            "hi",
            "--num",
            "1",
        ])
        .args([
            "--steps", "2", "--out", "bare.npz", "--png", "bare.png", "--json", "-q",
        ])
        .output_bounded()
        .expect("run tpp");
    expect_code(&out, 0);
    assert!(f.path("bare.npz").is_file() && f.path("bare.png").is_file());
    let ddim = f.path("ddim.npz");
    let mut ddim_args = args.to_vec();
    ddim_args.extend_from_slice(&["--sampler", "ddim"]);
    expect_code(&sample(&run, &ddim, &ddim_args), 0);
    assert_ne!(read_npz(&ddim)["pose6d"], z["pose6d"]);
}

/// The small random-weight T5 of `scripts/t5_reference.py`, written into `dir`.
fn t5(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).expect("mkdir");
    let out = std::process::Command::new(python())
        .arg(root().join("scripts/t5_reference.py"))
        .arg(dir)
        .arg("--")
        .output_bounded()
        .expect("run the T5 script");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir.to_path_buf()
}

#[test]
fn a_t5_text_encoder_trains_and_samples_and_another_encoder_is_refused() {
    let f = built();
    let enc = t5(&f.path("t5"));
    let run = f.path("run");
    let summary = expect_code(
        &train(&f.out(), &run, &["--steps", "2", "--text-encoder", s(&enc)]),
        0,
    );
    assert_eq!(summary["steps"].as_u64(), Some(2));
    let record: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("text_encoder.json")).expect("record"),
    )
    .expect("json");
    assert_eq!(
        (record["family"].as_str(), record["width"].as_u64()),
        (Some("t5"), Some(32))
    );
    // Sampling finds the encoder through the run's record.
    let npz = f.path("t5.npz");
    expect_code(
        &sample(&run, &npz, &["--prompt", "a person waves", "--num", "1"]),
        0,
    );
    assert_eq!(
        read_npz(&npz)["shapes"]["pose6d"],
        serde_json::json!([1, 135])
    );
    // Another encoder, for sampling or for resuming, is refused by name.
    let minilm = train::text::installed_minilm().expect("set-up installs MiniLM");
    let out = sample(
        &run,
        &npz,
        &[
            "--prompt",
            "a person waves",
            "--text-encoder",
            s(&minilm),
            "--overwrite",
        ],
    );
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("trained with the t5 text encoder"), "{err}");
    let out = train(&f.out(), &run, &["--steps", "4"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("trained with the t5 text encoder"), "{err}");
}

#[test]
fn bad_input_is_named() {
    let f = built();
    let run = f.path("run");
    let out = train(&f.path("nothing"), &run, &[]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--data")
            && err.contains("nothing: no such file or folder")
            && err.contains("tpp build --out"),
        "{err}"
    );

    // A build that accepted no row: the message names the dataset, not the run folder.
    let empty = Fixture::new();
    empty.csv("image,caption", &[vec![b"gone.png", b"missing"]]);
    expect_code(&empty.build(&[]), 0);
    let out = train(&empty.out(), &run, &[]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!(
            "dataset {} holds no shards",
            empty.out().display()
        )),
        "{err}"
    );

    // A shard swapped after the build: refused before training, named.
    let swapped = built();
    let shard = swapped.out().join("shards/shard-00000.parquet");
    let mut bytes = std::fs::read(&shard).expect("shard");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xFF;
    std::fs::write(&shard, &bytes).expect("write");
    let out = train(&swapped.out(), &swapped.path("run"), &["--steps", "1"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("shard-00000.parquet") && err.contains("sha256"),
        "{err}"
    );
    assert!(!swapped.path("run/checkpoint.json").exists());

    std::fs::write(f.path("train.toml"), "steps = 3\nlearning_rate = 0.1\n").expect("write");
    let out = train(&f.out(), &run, &["--config", s(&f.path("train.toml"))]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("train.toml") && err.contains("learning_rate"),
        "{err}"
    );

    // A backend this binary was not built with.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"))
        .args([
            "train",
            "pose",
            "--data",
            s(&f.out()),
            "--out",
            s(&run),
            "-q",
        ])
        .env("BURN_DEVICE", "cuda")
        .output_bounded()
        .expect("run tpp");
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("BURN_DEVICE=cuda") && err.contains("flex"),
        "{err}"
    );
    // --device: a GPU backend this binary lacks, or a GPU this machine lacks (a CPU Vulkan
    // adapter is not one), is refused by name, never replaced by the CPU, and nothing is
    // written.
    let no_gpu = if cfg!(feature = "gpu") {
        "no GPU among"
    } else {
        "--features gpu"
    };
    for (device, needle) in [
        ("gpu", no_gpu),
        ("wgpu:0", no_gpu),
        ("cuda:0", "--device gpu"),
    ] {
        let out = train(&f.out(), &run, &["--steps", "1", "--device", device]);
        expect_code(&out, 1);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{device}: {err}");
        assert!(
            !run.join("train.json").exists(),
            "{device}: nothing written"
        );
    }
    let out = train(&f.out(), &run, &["--steps", "1", "--device", "tpu"]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected auto, cpu, gpu"));

    // A Parquet file of another schema.
    let bad = f.path("other.parquet");
    let py = std::process::Command::new(python())
        .arg("-c")
        .arg("import sys, pyarrow as pa, pyarrow.parquet as pq; pq.write_table(pa.table({'key': ['a'], 'caption': ['x']}), sys.argv[1])")
        .arg(&bad)
        .status()
        .expect("pyarrow");
    assert!(py.success());
    let out = train(&bad, &run, &["--steps", "1"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("other.parquet"), "{err}");

    // Sampling: a folder that is not a run, then a prompt with no tokens.
    let out = sample(&f.path("nothing"), &f.path("x.npz"), &["--prompt", "hi"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--run")
            && err.contains("nothing: no such run folder")
            && err.contains("tpp train pose"),
        "{err}"
    );
    // A folder that is not a run: named as such, not as a missing JSON file.
    std::fs::create_dir_all(f.path("not-a-run")).expect("mkdir");
    let out = sample(&f.path("not-a-run"), &f.path("x.npz"), &["--prompt", "hi"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not a training run (no config.json)"), "{err}");
    // Numbers that would make the run unusable are refused at start, by name.
    for (toml, want) in [
        ("lr = nan\n", "lr = NaN"),
        ("lr = -1.0\n", "lr = -1"),
        ("ema_decay = 5.0\n", "ema_decay = 5"),
        ("grad_clip = -1.0\n", "grad_clip = -1"),
        ("weight_decay = nan\n", "weight_decay = NaN"),
    ] {
        std::fs::write(f.path("bad.toml"), toml).expect("write");
        let out = train(&f.out(), &run, &["--config", s(&f.path("bad.toml"))]);
        expect_code(&out, 1);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{toml}: {err}");
        assert!(!run.join("checkpoint.json").exists());
    }
    expect_code(&train(&f.out(), &run, &["--steps", "1"]), 0);
    for (extra, want) in [
        (&["--guidance", "nan"][..], "guidance = NaN"),
        (&["--guidance", "inf"][..], "guidance = inf"),
        (&["--num", "2000000"][..], "2000000 poses"),
    ] {
        let mut args = vec!["--prompt", "fine"];
        args.extend_from_slice(extra);
        let out = sample(&run, &f.path("x.npz"), &args);
        expect_code(&out, 1);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{extra:?}: {err}");
    }
    // More poses than one batch: sampled batch by batch, every one of them.
    let many = f.path("many.npz");
    let n = train::sampling::SampleConfig::BATCH + 3;
    let out = sample(&run, &many, &["--prompt", "fine", "--num", &n.to_string()]);
    expect_code(&out, 0);
    let npz = read_npz(&many);
    assert_eq!(npz["shapes"]["pose6d"], serde_json::json!([n, 135]));
    let first = &npz["pose6d"][0];
    let last = &npz["pose6d"][n - 1];
    assert!(
        first != last,
        "the last batch is its own noise, not a copy of the first"
    );
    // A run started with one model size does not resume with another.
    let out = train(&f.out(), &run, &["--steps", "2", "--preset", "base"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("another model config"), "{err}");
    let out = sample(
        &run,
        &f.path("x.npz"),
        &["--prompt", "fine", "--prompt", "  "],
    );
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("caption 1") && err.contains("tokenises to nothing"),
        "{err}"
    );
    assert!(!f.path("x.npz").exists(), "nothing written on failure");
    let out = sample(&run, &f.path("no/such/dir/x.npz"), &["--prompt", "fine"]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("does not exist"));

    // An --out that holds someone's files is refused before anything is written (a run never
    // writes over, or prunes, what it did not write).
    let theirs = f.path("theirs");
    std::fs::create_dir_all(theirs.join("checkpoints/keep")).expect("mkdir");
    std::fs::write(theirs.join("config.json"), b"their config").expect("write");
    std::fs::write(theirs.join("notes.txt"), b"mine").expect("write");
    let out = train(&f.out(), &theirs, &["--steps", "2"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("checkpoints/keep, notes.txt") && err.contains("use another --out"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(theirs.join("config.json")).expect("read"),
        b"their config"
    );
    assert!(theirs.join("checkpoints/keep").is_dir());
    assert_eq!(
        std::fs::read_dir(&theirs).expect("ls").count(),
        3,
        "nothing added"
    );
    // An --out that is a file or a device is the user's mistake (exit 1), not an I/O failure.
    for not_folder in [theirs.join("notes.txt"), PathBuf::from("/dev/null")] {
        let out = train(&f.out(), &not_folder, &["--steps", "2"]);
        expect_code(&out, 1);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("give a folder"), "{err}");
    }
    assert_eq!(
        std::fs::read(theirs.join("notes.txt")).expect("read"),
        b"mine"
    );

    // Outputs never land on inputs or on what is not a regular file, checked before sampling.
    let weights = std::fs::read(run.join("ema.safetensors")).expect("read");
    let out = sample(&run, &run.join("ema.safetensors"), &["--prompt", "fine"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("outputs never land on inputs"), "{err}");
    assert_eq!(
        std::fs::read(run.join("ema.safetensors")).expect("read"),
        weights
    );
    let out = sample(&run, Path::new("/dev/null"), &["--prompt", "fine"]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("is a device"));
    // A file that exists may not be tpp's (`--out my/captions.csv`): refused, kept as it was,
    // and replaced only with --overwrite.
    let mine = f.path("captions.csv");
    std::fs::write(&mine, b"file,caption\n").expect("write");
    let out = sample(&run, &mine, &["--prompt", "fine"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("already exists") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(std::fs::read(&mine).expect("read"), b"file,caption\n");
    let out = sample(&run, &mine, &["--prompt", "fine", "--overwrite"]);
    expect_code(&out, 0);
    assert!(
        std::fs::read(&mine).expect("read").starts_with(b"PK"),
        "now the .npz"
    );

    // Weights changed after the run wrote them (one bit of one value) are refused by the
    // digest checkpoint.json records, by sampling and by a resume.
    let mut flipped = weights.clone();
    let last = flipped.len() - 2;
    flipped[last] ^= 1;
    std::fs::write(run.join("ema.safetensors"), &flipped).expect("write");
    let out = sample(&run, &f.path("flipped.npz"), &["--prompt", "fine"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("sha256") && err.contains("ema.safetensors"),
        "{err}"
    );
    assert!(!f.path("flipped.npz").exists());
    std::fs::write(run.join("ema.safetensors"), &weights).expect("restore");
    let ck: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoint.json")).expect("read"))
            .expect("json");
    let step_ema = run
        .join(ck["dir"].as_str().expect("dir"))
        .join("ema.safetensors");
    let good = std::fs::read(&step_ema).expect("read");
    std::fs::write(&step_ema, &flipped).expect("write");
    let steps = (ck["step"].as_u64().expect("step") + 1).to_string();
    let out = train(&f.out(), &run, &["--steps", &steps]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("sha256"));
    std::fs::write(&step_ema, &good).expect("restore");
}

#[test]
fn a_run_folders_own_names_are_trusted_by_kind_and_the_folder_is_locked() {
    let f = built();
    let run = f.path("run");
    expect_code(&train(&f.out(), &run, &["--steps", "2"]), 0);
    let refused = |run: &Path, want: &[&str]| {
        let out = train(&f.out(), run, &["--steps", "3"]);
        expect_code(&out, 1);
        let err = String::from_utf8_lossy(&out.stderr).to_string();
        for w in want {
            assert!(err.contains(w), "want {w:?} in:\n{err}");
        }
    };
    // Another run's checkpoints behind a `checkpoints` link: refused, nothing of theirs pruned.
    let victim = f.path("victim/checkpoints/step-00000001");
    std::fs::create_dir_all(&victim).expect("mkdir");
    std::fs::write(victim.join("ema.safetensors"), b"theirs").expect("write");
    let planted = f.path("planted");
    std::fs::create_dir_all(&planted).expect("mkdir");
    std::os::unix::fs::symlink(f.path("victim/checkpoints"), planted.join("checkpoints"))
        .expect("ln");
    refused(&planted, &["checkpoints", "symbolic link"]);
    assert!(
        victim.join("ema.safetensors").is_file(),
        "their checkpoint stays"
    );

    // Logs the run appends to, as links (one to /dev/zero) or a FIFO: refused at once, nothing
    // appended through them, no memory spent, no wait.
    for (name, target) in [
        ("metrics.jsonl", PathBuf::from("/dev/zero")),
        ("skipped_rows.jsonl", f.path("victim.txt")),
    ] {
        let own = run.join(name);
        let kept = std::fs::read(&own).unwrap_or_default();
        std::fs::write(f.path("victim.txt"), b"theirs").expect("write");
        std::fs::remove_file(&own).ok();
        std::os::unix::fs::symlink(&target, &own).expect("ln");
        refused(&run, &[name, "symbolic link"]);
        assert_eq!(
            std::fs::read(f.path("victim.txt")).expect("read"),
            b"theirs"
        );
        std::fs::remove_file(&own).expect("rm");
        let made = std::process::Command::new("mkfifo").arg(&own).status();
        assert!(made.expect("mkfifo").success());
        refused(&run, &[name, "FIFO"]);
        std::fs::remove_file(&own).expect("rm");
        std::fs::write(&own, kept).expect("restore");
    }

    // A second writer: refused while another process holds the run's lock.
    let lock = hold_lock(&run.join(".tpp-lock"));
    refused(&run, &["another tpp train is writing to"]);
    drop(lock);

    // checkpoint.json naming a folder out of the run, and an optimiser state changed after the
    // run wrote it (one bit): refused, naming the file.
    let ck_path = run.join("checkpoint.json");
    let ck = std::fs::read(&ck_path).expect("read");
    let mut moved: serde_json::Value = serde_json::from_slice(&ck).expect("json");
    moved["dir"] = serde_json::json!("../victim/checkpoints/step-00000001");
    std::fs::write(&ck_path, serde_json::to_vec(&moved).expect("json")).expect("write");
    refused(&run, &["checkpoint.json", "`dir`"]);
    std::fs::write(&ck_path, &ck).expect("restore");
    let opt = run.join("checkpoints/step-00000002/optimizer.bin");
    let state = std::fs::read(&opt).expect("read");
    let mut flipped = state.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 1;
    std::fs::write(&opt, &flipped).expect("write");
    refused(&run, &["optimizer.bin", "sha256"]);
    std::fs::write(&opt, &state).expect("restore");

    // Restored, the run resumes.
    let j = expect_code(&train(&f.out(), &run, &["--steps", "3"]), 0);
    assert_eq!(j["resumed_at"], 2, "{j}");
}

/// Steps and losses of a run's metrics log.
fn losses(run: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("a whole JSON line");
            (
                v["step"].as_u64().expect("step"),
                v["loss"].as_f64().expect("loss"),
            )
        })
        .collect()
}

/// Metrics lines a run has logged so far.
fn logged(run: &Path) -> usize {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

#[test]
fn sigkill_during_training_then_resume_ends_bit_identical() {
    let f = built();
    let toml = f.path("train.toml");
    std::fs::write(&toml, "steps = 24\ncheckpoint_every = 2\nlog_every = 1\n").expect("write");
    let reference = f.path("reference");
    expect_code(&train(&f.out(), &reference, &["--config", s(&toml)]), 0);
    let want = losses(&reference);
    assert_eq!(want.len(), 24);
    // Kill points by logged steps: right after a checkpoint and between two.
    for (i, after) in [1usize, 4, 7, 12, 17, 22].into_iter().enumerate() {
        let run = f.path(&format!("run-{i}"));
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"))
            .args(["train", "pose", "--data", s(&f.out()), "--out", s(&run)])
            .args(["--batch-size", "4", "-q", "--config", s(&toml)])
            .spawn()
            .expect("spawn");
        let killed = kill_when(&mut child, || logged(&run) >= after);
        assert!(killed, "run {i} finished before step {after}");
        let summary = expect_code(&train(&f.out(), &run, &["--config", s(&toml)]), 0);
        assert_eq!(summary["steps"].as_u64(), Some(24));
        for file in ["model.safetensors", "ema.safetensors"] {
            assert!(
                std::fs::read(run.join(file)).expect("resumed")
                    == std::fs::read(reference.join(file)).expect("reference"),
                "kill after step {after}: {file} differs from the unbroken run"
            );
        }
        assert_eq!(
            losses(&run),
            want,
            "kill after step {after}: the logged losses differ"
        );
        let dirs: Vec<_> = std::fs::read_dir(run.join("checkpoints"))
            .expect("checkpoints")
            .collect();
        assert_eq!(dirs.len(), 1, "only the latest checkpoint is kept");
    }
}

#[test]
fn sigterm_stops_training_at_a_checkpoint_with_exit_code_130() {
    let f = built();
    let toml = f.path("long.toml");
    std::fs::write(
        &toml,
        "steps = 100000\ncheckpoint_every = 100000\nlog_every = 1\n",
    )
    .expect("write");
    let run = f.path("run");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"))
        .args(["train", "pose", "--data", s(&f.out()), "--out", s(&run)])
        .args(["--batch-size", "4", "-q", "--json", "--config", s(&toml)])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn");
    wait_until(&mut child, "three metrics lines", || logged(&run) >= 3);
    // What Slurm sends at a time limit or preemption.
    let status = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .expect("kill");
    assert!(status.success());
    let out = collect_bounded(child);
    assert_eq!(
        out.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).expect("summary");
    assert_eq!(summary["interrupted"], true);
    let ck: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("checkpoint.json")).expect("a checkpoint"),
    )
    .expect("json");
    let step = ck["step"].as_u64().expect("step");
    assert!(
        step >= 3 && Some(step) == summary["steps"].as_u64(),
        "{ck} {summary}"
    );
    let until = (step + 2).to_string();
    let resumed = expect_code(
        &train(&f.out(), &run, &["--config", s(&toml), "--steps", &until]),
        0,
    );
    assert_eq!(resumed["resumed_at"].as_u64(), Some(step));
}

#[test]
fn a_shard_written_by_pyarrow_trains_and_its_bad_rows_are_recorded_not_fatal() {
    let f = built();
    let src = f.out().join("shards/shard-00000.parquet");
    let (fixed, loose) = rewrite_shard(&src, f.dir.path());
    expect_code(&train(&fixed, &f.path("run-fixed"), &["--steps", "1"]), 0);
    let run = f.path("run-loose");
    expect_code(&train(&loose, &run, &["--steps", "1"]), 0);
    let skipped = std::fs::read_to_string(run.join("skipped_rows.jsonl")).expect("skipped rows");
    let lines: Vec<serde_json::Value> = skipped
        .lines()
        .map(|l| serde_json::from_str(l).expect("json"))
        .collect();
    assert_eq!(lines.len(), 2, "{skipped}");
    assert!(lines.iter().all(|l| l["reason"] == "malformed_row"));
    assert_eq!(
        lines
            .iter()
            .map(|l| l["key"].as_str().unwrap_or(""))
            .collect::<Vec<_>>(),
        vec!["p1.png", "p2.png"]
    );
}

#[test]
fn waiting_on_a_child_that_crashed_fails_at_once_with_its_stderr() {
    let mut child = std::process::Command::new("sh")
        .args(["-c", "echo 'it broke' >&2; exit 3"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn sh");
    let t = std::time::Instant::now();
    let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        wait_until(&mut child, "something that never happens", || false)
    }));
    let msg = caught.expect_err("a crash fails the wait");
    let msg = msg.downcast_ref::<String>().cloned().unwrap_or_default();
    assert!(msg.contains("it broke") && msg.contains("3"), "{msg}");
    assert!(
        t.elapsed() < std::time::Duration::from_secs(30),
        "{:?}",
        t.elapsed()
    );
}

#[test]
fn help_states_the_defaults_the_code_uses() {
    let d = train::run::TrainConfig::default();
    let help = |args: &[&str]| {
        let out = tpp(args);
        assert_eq!(out.status.code(), Some(0), "{args:?}");
        String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ")
    };
    let pose = help(&["train", "pose", "--help"]);
    assert!(
        pose.contains(&format!("else {}; a resumed run", d.steps)),
        "{pose}"
    );
    assert!(
        pose.contains(&format!("else {}; a resumed run", d.batch_size)),
        "{pose}"
    );
    let motion = help(&["train", "motion", "--help"]);
    assert!(
        motion.contains(&format!("else {}; a resumed run", d.steps)),
        "{motion}"
    );
    assert!(
        motion.contains(&format!("else {}; a resumed run", cli_motion_batch())),
        "{motion}"
    );
    let tiny = train::pose::PoseUNetConfig::tiny(384).default_lr() / 3.0;
    assert!(
        motion.contains(&format!("{tiny:e} for tiny")),
        "{tiny:e}: {motion}"
    );
    for cmd in [
        "build",
        "merge",
        "inspect",
        "sample pose",
        "sample motion",
        "train pose",
        "train motion",
        "motion import",
    ] {
        let mut args: Vec<&str> = cmd.split(' ').collect();
        args.push("--help");
        let h = help(&args);
        assert!(
            h.contains("Only errors") && h.contains("on stderr"),
            "{cmd}: -q is worded as everywhere else: {h}"
        );
    }
}

/// `tpp train motion`'s batch when neither the config nor a flag says (cli's MOTION_BATCH).
fn cli_motion_batch() -> usize {
    32
}

#[test]
fn a_folder_with_a_copied_build_inside_trains_on_its_shards() {
    let f = built();
    // As a user keeps data: build outputs copied under one folder, beside notes.
    let kept = f.path("kept");
    let copy = kept.join("2026/batch-a");
    std::fs::create_dir_all(copy.join("shards")).expect("mkdir");
    for name in ["manifest.json", "rejected.parquet"] {
        std::fs::copy(f.out().join(name), copy.join(name)).expect("copy");
    }
    for e in std::fs::read_dir(f.out().join("shards")).expect("shards") {
        let p = e.expect("entry").path();
        std::fs::copy(&p, copy.join("shards").join(p.file_name().expect("name"))).expect("copy");
    }
    std::fs::write(kept.join("README.txt"), "notes").expect("write");
    let run = f.path("run");
    let out = train(&kept, &run, &["--steps", "1"]);
    expect_code(&out, 0);
    let data = json_file(&run.join("data.json"));
    let text = data.to_string();
    assert!(text.contains("shard-00000.parquet"), "{text}");
    assert!(!text.contains("rejected.parquet"), "{text}");
}

#[test]
fn every_subcommand_shows_examples_that_parse() {
    let commands = [
        "build",
        "merge",
        "inspect",
        "motion import",
        "train pose",
        "train motion",
        "sample pose",
        "sample motion",
    ];
    for cmd in commands {
        let mut args: Vec<&str> = cmd.split(' ').collect();
        args.push("--help");
        let out = tpp(&args);
        assert_eq!(out.status.code(), Some(0), "{cmd}");
        let help = String::from_utf8_lossy(&out.stdout).to_string();
        let examples = help
            .split("Examples:")
            .nth(1)
            .unwrap_or_else(|| panic!("{cmd}: no examples"));
        // Each example, its continuation lines joined, comments dropped.
        let joined = examples.replace("\\\n", " ");
        let lines: Vec<&str> = joined
            .lines()
            .map(|l| l.split("  # ").next().unwrap_or("").trim())
            .filter(|l| l.starts_with("tpp ") || l.starts_with("mpirun "))
            .collect();
        assert!(!lines.is_empty(), "{cmd}: {help}");
        for line in lines {
            let words = shell_words(line);
            let at = words.iter().position(|w| w == "tpp").expect("tpp") + 1;
            assert_eq!(words[at..at + args.len() - 1].join(" "), cmd, "{line}");
            // Every flag and value parses: `--help` at the end is only reached if they do.
            let mut given: Vec<&str> = words[at..].iter().map(String::as_str).collect();
            given.push("--help");
            let out = tpp(&given);
            assert_eq!(
                out.status.code(),
                Some(0),
                "{line}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

/// Splits a shell line on spaces, keeping double-quoted words whole (enough for the examples).
fn shell_words(line: &str) -> Vec<String> {
    let (mut out, mut word, mut quoted) = (Vec::new(), String::new(), false);
    for c in line.chars() {
        match c {
            '"' => quoted = !quoted,
            '\'' => {}
            ' ' if !quoted => {
                if !word.is_empty() {
                    out.push(std::mem::take(&mut word));
                }
            }
            c => word.push(c),
        }
    }
    if !word.is_empty() {
        out.push(word);
    }
    out
}
