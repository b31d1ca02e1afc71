//! `tpp train motion` and `tpp sample motion` through the binary: a stage-1 run on a demo
//! build, motion data from `tpp motion import` of the generated AMASS + HumanML3D + GTA-Human
//! tree, a stage-2 run on it (with an unconditional set), its loss curve and checkpoint, and
//! samples written as AMASS `.npz`, BVH, GIF and filmstrip PNG, checked by an independent
//! NumPy/SciPy/Pillow reader (`tests/oracle/motion_sample.py`): the `.npz` in AMASS's layout
//! and frame, the BVH's forward kinematics equal to tpp's to 1e-4. Bad input is named and
//! writes nothing.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::*;

/// `tpp sample motion --run RUN --prompt PROMPT --frames FRAMES --out OUT -q`, plus `extra`.
fn sample_motion(
    run: &Path,
    prompt: &str,
    frames: &str,
    out: &Path,
    extra: &[&str],
) -> std::process::Output {
    let mut args = vec![
        "sample",
        "motion",
        "--run",
        s(run),
        "--prompt",
        prompt,
        "--frames",
        frames,
        "--out",
        s(out),
        "-q",
    ];
    args.extend_from_slice(extra);
    tpp(&args)
}

fn first_shard(dir: &Path) -> PathBuf {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir.join("shards"))
        .expect("shards")
        .map(|e| e.expect("entry").path())
        .collect();
    v.sort();
    v.remove(0)
}

#[test]
fn trains_on_imported_motions_and_samples_amass_bvh_gif_and_png() {
    let st = motion_setup();
    let run = st.root.join("run");
    let gta = first_shard(&st.motions);
    let j = expect_code(
        &train_motion(&run, &["--steps", "3", "--unconditional", s(&gta)]),
        0,
    );
    assert_eq!(j["steps"], 3);
    assert_eq!(j["frames"], 16);
    assert_eq!(j["batch_size"], 2);
    assert_eq!(j["interrupted"], false);
    for f in [
        "config.json",
        "train.json",
        "motion.json",
        "normalization.json",
        "text_encoder.json",
        "checkpoint.json",
        "ema.safetensors",
        "model.safetensors",
        "metrics.jsonl",
        "loss.png",
    ] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    let motion: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("motion.json")).expect("read"))
            .expect("json");
    assert_eq!(motion["config"]["frames"], 16);
    assert_eq!(motion["unconditional"], true);
    // Resuming the finished run with more steps continues from its checkpoint.
    let j = expect_code(
        &train_motion(&run, &["--steps", "4", "--unconditional", s(&gta)]),
        0,
    );
    assert_eq!(
        (j["resumed_at"].as_u64(), j["steps"].as_u64()),
        (Some(3), Some(4))
    );

    let out = st.root.join("walk.npz");
    let (bvh, gif, png) = (
        st.root.join("walk.bvh"),
        st.root.join("walk.gif"),
        st.root.join("walk.png"),
    );
    let j = expect_code(
        &sample_motion(
            &run,
            "a person walks",
            "12",
            &out,
            &[
                "--steps",
                "3",
                "--bvh",
                s(&bvh),
                "--gif",
                s(&gif),
                "--png",
                s(&png),
                "--json",
            ],
        ),
        0,
    );
    assert_eq!(j["samples"].as_array().expect("samples").len(), 1);
    assert_eq!(j["fps"], 20.0);
    let o = Command::new(python())
        .arg(root().join("tests/oracle/motion_sample.py"))
        .args([&out, &bvh, &gif])
        .output_bounded()
        .expect("python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    for k in [
        "poses",
        "trans",
        "betas",
        "gender",
        "mocap_framerate",
        "pose6d",
        "prompt",
        "settings",
    ] {
        assert!(
            r["keys"].as_array().expect("keys").iter().any(|v| v == k),
            "{k} missing"
        );
    }
    assert_eq!(r["shapes"]["poses"], serde_json::json!([12, 156]));
    assert_eq!(r["shapes"]["trans"], serde_json::json!([12, 3]));
    assert_eq!(r["shapes"]["betas"], serde_json::json!([16]));
    assert_eq!(r["shapes"]["mocap_framerate"], serde_json::json!([]));
    assert_eq!(r["dtypes"]["poses"], "float64");
    assert_eq!(r["gender"], "neutral");
    assert_eq!(r["mocap_framerate"], 20.0);
    assert_eq!(r["hands_abs_max"], 0.0);
    let err = |k: &str| r[k].as_f64().expect("number");
    assert!(
        err("rotation_max_err") < 1e-4,
        "poses vs pose6d: {}",
        r["rotation_max_err"]
    );
    assert!(
        err("trans_max_err") < 1e-5,
        "trans vs pose6d: {}",
        r["trans_max_err"]
    );
    // The BVH's forward kinematics against tpp's of the same frames.
    assert_eq!(r["bvh"]["frames"], 12);
    assert!((r["bvh"]["frame_time"].as_f64().expect("t") - 0.05).abs() < 1e-9);
    let npz = dataset::npz::read(&out, 1 << 30).expect("npz");
    let pose6d = npz["pose6d"].to_f64().expect("pose6d");
    let mut worst = 0f64;
    for f in 0..12 {
        let p: pose::Pose = std::array::from_fn(|k| pose6d[f * 135 + k] as f32);
        let fk = pose::skeleton::forward_kinematics(&p).expect("decodes");
        for (jn, name) in pose::skeleton::NAMES.iter().enumerate() {
            let b = &r["bvh_positions"][name][f];
            for k in 0..3 {
                worst = worst.max((b[k].as_f64().expect("x") - fk[jn][k] as f64).abs());
            }
        }
    }
    assert!(
        worst < 1e-4,
        "BVH forward kinematics differs from tpp's by {worst} m"
    );
    assert_eq!(r["gif"]["frames"], 12);
    assert_eq!(r["gif"]["durations_ms"], serde_json::json!([50]));
    let m = opencv::imgcodecs::imread(s(&png), opencv::imgcodecs::IMREAD_COLOR).expect("imread");
    use opencv::prelude::*;
    assert!(m.cols() > 0 && m.rows() > 0, "the filmstrip decodes");

    // Two prompts × two samples: numbered files, prompt-major.
    let many = st.root.join("many.npz");
    let j = expect_code(
        &sample_motion(
            &run,
            "a person walks",
            "8",
            &many,
            &[
                "--prompt",
                "a person waves",
                "--num",
                "2",
                "--steps",
                "2",
                "--sampler",
                "ddim",
                "--json",
            ],
        ),
        0,
    );
    let samples = j["samples"].as_array().expect("samples");
    assert_eq!(samples.len(), 4);
    assert_eq!(samples[2]["prompt"], "a person waves");
    for i in 0..4 {
        assert!(st.root.join(format!("many-{i:03}.npz")).is_file());
    }
    // Every numbered name is checked before sampling: one existing file is refused without
    // --overwrite, and a link at one is refused even with it.
    let again = |extra: &[&str]| {
        let mut args = vec!["--prompt", "a person waves", "--num", "2", "--steps", "2"];
        args.extend_from_slice(extra);
        sample_motion(&run, "a person walks", "8", &many, &args)
    };
    let o = again(&[]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("many-000.npz already exists"), "{err}");
    std::fs::remove_file(st.root.join("many-002.npz")).expect("rm");
    std::os::unix::fs::symlink(st.root.join("victim"), st.root.join("many-002.npz")).expect("ln");
    let o = again(&["--overwrite"]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("many-002.npz is a symbolic link"), "{err}");
    assert!(
        !st.root.join("victim").exists(),
        "nothing written through the link"
    );
}

#[test]
fn a_motion_run_recorded_before_the_ground_velocity_resumes_and_samples_with_positions() {
    let st = motion_setup();
    let run = st.root.join("positions");
    let j = expect_code(&train_motion(&run, &["--steps", "2"]), 0);
    assert_eq!(j["ground"], "velocity");
    // What a stage-2 run of the previous tpp recorded: no ground choice.
    let path = run.join("motion.json");
    let mut rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("motion.json")).expect("json");
    rec["config"]
        .as_object_mut()
        .expect("object")
        .remove("ground");
    std::fs::write(&path, rec.to_string()).expect("write");
    let out = train_motion_verbose(&run, &["--steps", "3"]);
    let j = expect_code(&out, 0);
    assert_eq!(
        (j["resumed_at"].as_u64(), j["ground"].as_str()),
        (Some(2), Some("position"))
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("recorded before the ground velocity"),
        "{stderr}"
    );
    // The same network sampled as positions and, with the record changed, as velocities: the
    // seed fixes the noise, so only the decoding differs, and the second's ground path is the
    // running sum of the first's values from the origin (checked by NumPy).
    let sample = |name: &str| {
        let npz = st.root.join(name);
        let out = sample_motion(&run, "a person walks", "8", &npz, &["--seed", "5"]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        npz
    };
    let positions = sample("ground-positions.npz");
    rec["config"]["ground"] = serde_json::json!("velocity");
    std::fs::write(&path, rec.to_string()).expect("write");
    let velocities = sample("ground-velocities.npz");
    let check = "import sys, numpy as np\n\
a = np.load(sys.argv[1])['pose6d'].astype(np.float64)\n\
b = np.load(sys.argv[2])['pose6d'].astype(np.float64)\n\
assert a.shape == b.shape == (8, 135), (a.shape, b.shape)\n\
np.testing.assert_allclose(b[:, :132], a[:, :132], atol=1e-6)\n\
np.testing.assert_allclose(b[:, 133], a[:, 133], atol=1e-6)\n\
g = a[:, [132, 134]].copy()\n\
g[0] = 0\n\
np.testing.assert_allclose(b[:, [132, 134]], np.cumsum(g, 0), atol=1e-5)\n\
assert np.abs(b[1:, 134] - a[1:, 134]).max() > 1e-4, 'the decodings do not differ'\n";
    let o = Command::new(python())
        .args(["-c", check])
        .args([&positions, &velocities])
        .output_bounded()
        .expect("python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn bad_input_is_named_and_writes_nothing() {
    let st = motion_setup();
    let run = st.root.join("never");
    let refused = |out: std::process::Output, want: &str| {
        assert_eq!(
            out.status.code(),
            Some(1),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(e.contains(want), "wanted {want:?} in: {e}");
        assert_plain(&e);
        assert!(!run.exists(), "a refused run wrote {}", run.display());
    };
    let train = |data: &Path, init: &Path, extra: &[&str]| {
        let mut args = vec![
            "train",
            "motion",
            "--data",
            s(data),
            "--init",
            s(init),
            "--out",
            s(&run),
            "--steps",
            "1",
            "-q",
        ];
        args.extend_from_slice(extra);
        tpp(&args)
    };
    refused(
        train(&st.motions, &st.root.join("nowhere"), &[]),
        "no such run folder",
    );
    // A setting that would be ignored is refused instead.
    refused(
        train(&st.motions, &st.stage1, &["--unconditional-share", "0.5"]),
        "--unconditional <UNCONDITIONAL>",
    );
    refused(
        train(&st.root.join("no-motions"), &st.stage1, &[]),
        "no-motions: no such file or folder (give a `tpp motion import --out` folder",
    );
    let sampled = st.root.join("x.npz");
    refused(
        sample_motion(&st.root.join("nowhere"), "walks", "8", &sampled, &[]),
        "nowhere: no such run folder; a run folder is what `tpp train motion",
    );
    assert!(!sampled.exists());
    let incomplete = st.root.join("incomplete");
    std::fs::create_dir_all(&incomplete).expect("mkdir");
    std::fs::copy(
        st.stage1.join("config.json"),
        incomplete.join("config.json"),
    )
    .expect("copy");
    refused(
        train(&st.motions, &incomplete, &[]),
        "not a complete stage-1 run",
    );
    // A run folder (or pose data) is not motion data.
    refused(train(&st.stage1, &st.stage1, &[]), "is not motion data");
    refused(
        train(&st.motions, &st.stage1, &["--frames", "0"]),
        "frames = 0",
    );
    refused(
        train(&st.motions, &st.stage1, &["--frames", "100000"]),
        "frames = 100000",
    );
    // A stage-1 run is not a motion run to sample, and a prompt without tokens is named.
    let out = st.root.join("never.npz");
    let o = sample_motion(&st.stage1, "a person walks", "8", &out, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("is not a stage-2 run"));
    let o = sample_motion(&st.stage1, "  ", "8", &out, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--prompt is empty"));
    assert!(!out.exists());
}

/// Metrics lines a run has logged so far.
fn logged(run: &Path) -> usize {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

#[test]
fn a_killed_motion_run_resumes_bit_identical_and_sigterm_stops_it_at_a_checkpoint() {
    let st = motion_setup();
    let toml = st.root.join("motion.toml");
    std::fs::write(&toml, "steps = 12\ncheckpoint_every = 3\nlog_every = 1\n").expect("write");
    let reference = st.root.join("reference");
    expect_code(&train_motion(&reference, &["--config", s(&toml)]), 0);
    let killed_run = st.root.join("killed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tpp"))
        .args([
            "train",
            "motion",
            "--data",
            s(&st.motions),
            "--init",
            s(&st.stage1),
        ])
        .args([
            "--out",
            s(&killed_run),
            "--frames",
            "16",
            "--batch-size",
            "2",
            "-q",
        ])
        .args(["--config", s(&toml)])
        .spawn()
        .expect("spawn");
    assert!(
        kill_when(&mut child, || logged(&killed_run) >= 5),
        "finished before step 5"
    );
    let j = expect_code(&train_motion(&killed_run, &["--config", s(&toml)]), 0);
    assert_eq!(j["steps"], 12);
    assert!(j["resumed_at"].as_u64().expect("step") >= 3);
    for f in ["model.safetensors", "ema.safetensors"] {
        assert!(
            std::fs::read(killed_run.join(f)).expect("resumed")
                == std::fs::read(reference.join(f)).expect("reference"),
            "{f} differs from the unbroken run"
        );
    }
    // Resumed with another stage-1 run as --init: refused, not silently ignored.
    let other = st.root.join("other-stage1");
    let data = std::fs::read_to_string(st.stage1.join("data.json")).expect("data.json");
    let data: serde_json::Value = serde_json::from_str(&data).expect("json");
    let shard = data["files"][0]["path"]
        .as_str()
        .expect("a shard path")
        .to_string();
    expect_code(
        &tpp(&[
            "train",
            "pose",
            "--data",
            &shard,
            "--out",
            s(&other),
            "--steps",
            "4",
            "--batch-size",
            "4",
            "--json",
            "-q",
        ]),
        0,
    );
    let o = train_motion_from(&other, &killed_run, &["--config", s(&toml)]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("is not the stage-1 run"), "{err}");

    let long = st.root.join("long.toml");
    std::fs::write(
        &long,
        "steps = 100000\ncheckpoint_every = 100000\nlog_every = 1\n",
    )
    .expect("write");
    let run = st.root.join("termed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tpp"))
        .args([
            "train",
            "motion",
            "--data",
            s(&st.motions),
            "--init",
            s(&st.stage1),
        ])
        .args([
            "--out",
            s(&run),
            "--frames",
            "16",
            "--batch-size",
            "2",
            "-q",
            "--json",
        ])
        .args(["--config", s(&long)])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn");
    wait_until(&mut child, "two metrics lines", || logged(&run) >= 2);
    let status = Command::new("kill")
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
    assert_eq!(ck["step"], summary["steps"]);
}
