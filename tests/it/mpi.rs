//! Data-parallel training through the binary under `mpirun -np 2` on this machine (Open MPI,
//! which scripts/setup.sh installs): two ranks end with the weights of one process trained on
//! the same global batch, a resumed two-rank run ends bit-identical to an unbroken one, a run
//! resumes on another number of processes, SIGTERM to one rank or to mpirun (ten times) stops
//! both at one checkpoint,
//! and a rank that fails ends the job with its rank named instead of leaving the other waiting.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use crate::common::*;

/// `mpirun -np 2` on localhost, as root if need be, each rank running `tpp` with `args`.
fn mpirun(args: &[&str]) -> Command {
    let mut c = Command::new("mpirun");
    c.args(["--allow-run-as-root", "--oversubscribe", "-np", "2"])
        .arg(env!("CARGO_BIN_EXE_tpp"))
        .args(args);
    c
}

/// `tpp train pose` arguments for `run` on `data`, with `extra`.
fn pose_args<'a>(data: &'a Path, run: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec![
        "train",
        "pose",
        "--data",
        s(data),
        "--out",
        s(run),
        "--json",
        "-q",
    ];
    a.extend_from_slice(extra);
    a
}

/// A training config: a learning rate that moves the weights in a few steps (so that a wrong
/// gradient shows), a metrics line and a checkpoint (where the ranks compare weights) per
/// step.
fn config(f: &Fixture) -> PathBuf {
    let p = f.path("train.toml");
    std::fs::write(
        &p,
        "lr = 0.001\nwarmup = 1\nlog_every = 1\ncheckpoint_every = 1\nseed = 7\n",
    )
    .expect("write");
    p
}

/// The float tensors of a safetensors file, by name (parsed here, not by tpp).
fn weights(path: &Path) -> BTreeMap<String, Vec<f32>> {
    let bytes = std::fs::read(path).expect("read weights");
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).expect("header");
    let data = &bytes[8 + n..];
    header
        .as_object()
        .expect("object")
        .iter()
        .filter(|(k, _)| *k != "__metadata__")
        .map(|(k, v)| {
            assert_eq!(v["dtype"], "F32", "{k}");
            let o = &v["data_offsets"];
            let (a, b) = (
                o[0].as_u64().expect("u64") as usize,
                o[1].as_u64().expect("u64") as usize,
            );
            let vals = data[a..b]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (k.clone(), vals)
        })
        .collect()
}

/// The largest |a − b| over all parameters of two files of the same model.
fn max_diff(a: &Path, b: &Path) -> f32 {
    let (a, b) = (weights(a), weights(b));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    a.iter()
        .flat_map(|(k, va)| va.iter().zip(&b[k]).map(|(x, y)| (x - y).abs()))
        .fold(0.0, f32::max)
}

/// Run `pair` (two ranks) ended with run `single`'s weights, to 1e-5 on every one, and
/// logged its losses to 1e-4 (relative).
fn assert_trained_alike(single: &Path, pair: &Path) {
    let d = max_diff(
        &single.join("model.safetensors"),
        &pair.join("model.safetensors"),
    );
    assert!(d < 1e-5, "two ranks differ from one process by {d}");
    for (a, b) in metrics(single).iter().zip(&metrics(pair)) {
        let (la, lb) = (
            a["loss"].as_f64().expect("loss"),
            b["loss"].as_f64().expect("loss"),
        );
        assert!(
            (la - lb).abs() < 1e-4 * la.abs().max(1.0),
            "loss {la} vs {lb}"
        );
    }
}

fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

#[test]
fn two_ranks_train_what_one_process_does_and_resume_exactly() {
    let f = four_people("a person waves");
    let toml = config(&f);
    let data = f.out();
    let cfg = ["--config", s(&toml)];

    // One process, global batch 8.
    let single = f.path("single");
    let mut extra = cfg.to_vec();
    extra.extend(["--steps", "3", "--batch-size", "8"]);
    let one = expect_code(&tpp(&pose_args(&data, &single, &extra)), 0);
    assert_eq!(one["world_size"], 1);

    // Two ranks, 4 each: the same global batch.
    let pair = f.path("pair");
    let mut extra = cfg.to_vec();
    extra.extend(["--steps", "3", "--batch-per-rank", "4"]);
    let out = mpirun(&pose_args(&data, &pair, &extra))
        .output_bounded()
        .expect("mpirun");
    let two = expect_code(&out, 0);
    assert_eq!(two["world_size"], 2, "{two}");
    // The ranks compared their weights bit for bit at every step's checkpoint.
    assert_eq!(two["replica_resyncs"], 0, "{two}");
    let rec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(pair.join("train.json")).expect("train.json"))
            .expect("json");
    assert_eq!(rec["batch_size"], 8, "the run records the global batch");
    let ck: serde_json::Value =
        serde_json::from_slice(&std::fs::read(pair.join("checkpoint.json")).expect("ck"))
            .expect("json");
    assert_eq!(ck["world_size"], 2);
    // Only rank 0 wrote: one metrics line per step, not two.
    let m2 = metrics(&pair);
    assert_eq!(m2.len(), 3, "{m2:?}");

    // Same rows, timesteps and noise: equal up to float summation order (each rank sums its 4
    // rows, then MPI sums the two ranks), about 1e-7 relative in the gradients. AdamW's step
    // is at most lr = 1e-3 per weight, so a gradient that was not the global mean (a rank
    // training on its own rows) moves weights by up to ~1e-3: the 1e-5 bound tells them apart.
    assert_trained_alike(&single, &pair);

    // Stopped at step 2 and resumed to 4, against an unbroken 4-step two-rank run.
    let unbroken = f.path("unbroken");
    let mut extra = cfg.to_vec();
    extra.extend(["--steps", "4", "--batch-per-rank", "4"]);
    expect_code(
        &mpirun(&pose_args(&data, &unbroken, &extra))
            .output_bounded()
            .expect("mpirun"),
        0,
    );
    let broken = f.path("broken");
    for steps in ["2", "4"] {
        let mut extra = cfg.to_vec();
        extra.extend(["--steps", steps, "--batch-per-rank", "4"]);
        expect_code(
            &mpirun(&pose_args(&data, &broken, &extra))
                .output_bounded()
                .expect("mpirun"),
            0,
        );
    }
    for file in ["model.safetensors", "ema.safetensors"] {
        assert_eq!(
            std::fs::read(broken.join(file)).expect("resumed"),
            std::fs::read(unbroken.join(file)).expect("unbroken"),
            "{file}: a resumed two-rank run differs from an unbroken one"
        );
    }

    // A two-rank run resumed by one process (the global batch is what the run records, so the
    // data order is the same): the weights of the unbroken run, up to float order.
    let mut extra = cfg.to_vec();
    extra.extend(["--steps", "5", "--batch-size", "8"]);
    let resumed = expect_code(&tpp(&pose_args(&data, &broken, &extra)), 0);
    assert_eq!(
        (
            resumed["resumed_at"].as_u64(),
            resumed["world_size"].as_u64()
        ),
        (Some(4), Some(1))
    );
    // ... but not with another global batch, which would change what it replays.
    let mut extra = cfg.to_vec();
    extra.extend(["--steps", "6", "--batch-size", "6"]);
    let out = tpp(&pose_args(&data, &broken, &extra));
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("batch_size = 6 (the run has 8)"), "{err}");
}

/// The pid of the `tpp` rank `rank` whose command line names `run`.
fn rank_pid(run: &Path, rank: usize) -> Option<u32> {
    let want = format!("OMPI_COMM_WORLD_RANK={rank}");
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let cmdline = std::fs::read(e.path().join("cmdline")).ok()?;
        let cmdline = String::from_utf8_lossy(&cmdline);
        if !(cmdline.contains(env!("CARGO_BIN_EXE_tpp")) && cmdline.contains(s(run))) {
            return None;
        }
        let environ = std::fs::read(e.path().join("environ")).ok()?;
        environ
            .split(|b| *b == 0)
            .any(|v| v == want.as_bytes())
            .then_some(pid)
    })
}

/// Starts a long two-rank run into `run`, waits for two metrics lines, sends SIGTERM to the
/// process `target` picks (a rank, or mpirun itself), and checks that both ranks stopped at one
/// step whose checkpoint rank 0 wrote; returns the job's exit code.
fn stopped_by_sigterm(
    f: &Fixture,
    run: &Path,
    mca: &[&str],
    target: impl Fn(&std::process::Child) -> u32,
) -> Option<i32> {
    let toml = f.path("long.toml");
    std::fs::write(
        &toml,
        "steps = 100000\ncheckpoint_every = 100000\nlog_every = 1\nlr = 0.001\n",
    )
    .expect("write");
    let mut cmd = Command::new("mpirun");
    cmd.args(["--allow-run-as-root", "--oversubscribe", "-np", "2"])
        .args(mca)
        .arg(env!("CARGO_BIN_EXE_tpp"))
        .args(pose_args(
            &f.out(),
            run,
            &["--config", s(&toml), "--batch-per-rank", "2"],
        ));
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("mpirun");
    wait_until(&mut child, "two metrics lines", || metrics(run).len() >= 2);
    let pid = target(&child);
    let status = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .expect("kill");
    assert!(status.success());
    let out = collect_bounded(child);
    let err = String::from_utf8_lossy(&out.stderr);
    // Both ranks stopped at the same step, and rank 0 wrote that step's checkpoint.
    let ck: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoint.json")).expect("checkpoint"))
            .expect("json");
    let last = metrics(run).last().expect("lines")["step"].as_u64();
    assert_eq!(
        ck["step"].as_u64(),
        last,
        "the checkpoint is the last logged step; stderr:\n{err}"
    );
    assert!(last.is_some_and(|s| (2..100000).contains(&s)));
    assert!(
        rank_pid(run, 0).is_none() && rank_pid(run, 1).is_none(),
        "a rank still runs"
    );
    out.status.code()
}

#[test]
fn sigterm_to_one_rank_stops_both_after_one_checkpoint() {
    let f = four_people("a person jumps");
    let run = f.path("run");
    let code = stopped_by_sigterm(&f, &run, &[], |_| {
        rank_pid(&run, 1).expect("rank 1 is running")
    });
    assert_eq!(code, Some(130), "a rank's own exit code is the job's");
}

#[test]
fn sigterm_to_mpirun_stops_every_rank_after_one_checkpoint_ten_times_in_a_row() {
    // Open MPI forwards the signal to every rank and SIGKILLs them odls_base_sigkill_timeout
    // seconds later: given time to checkpoint (docs/cluster.md), each stops after the step all
    // agree on and exits 130, but mpirun, signalled itself, exits 1 whatever its ranks return
    // (Open MPI 4.1) after waiting out the timeout.
    let f = four_people("a person bows");
    let mca = ["--mca", "odls_base_sigkill_timeout", "5"];
    for i in 0..10 {
        let run = f.path(&format!("run-{i}"));
        let code = stopped_by_sigterm(&f, &run, &mca, std::process::Child::id);
        assert_ne!(code, Some(0), "try {i}: a stopped job is not a success");
    }
}

/// MPMD `mpirun`: rank 0 runs `tpp` with `rank0`, rank 1 with `rank1`.
fn mpmd(rank0: &[&str], rank1: &[&str]) -> std::process::Output {
    let mut c = Command::new("mpirun");
    c.args(["--allow-run-as-root", "--oversubscribe", "-np", "1"])
        .arg(env!("CARGO_BIN_EXE_tpp"))
        .args(rank0)
        .args([":", "-np", "1"])
        .arg(env!("CARGO_BIN_EXE_tpp"))
        .args(rank1);
    c.output_bounded().expect("mpirun")
}

#[test]
fn a_failing_rank_ends_the_job_and_is_named() {
    let f = four_people("a person sits");
    let run = f.path("run");
    let data = f.out();
    let missing = f.path("no-such-data");
    // Rank 0 gets good data, rank 1 a path that does not exist.
    let out = mpmd(
        &pose_args(&data, &run, &["--steps", "2"]),
        &pose_args(&missing, &run, &["--steps", "2"]),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("rank 1 of 2: error"), "{err}");
    assert!(err.contains("no-such-data"), "{err}");

    // Ranks given different settings are refused before anything is written.
    let out = mpmd(
        &pose_args(&data, &run, &["--steps", "2"]),
        &pose_args(&data, &run, &["--steps", "3"]),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0), "{err}");
    assert!(
        err.contains("rank(s) 1 were started with other settings"),
        "{err}"
    );
    assert!(!run.exists(), "a refused job wrote {}", run.display());
    // So are ranks given different run folders (rank 1's would be ignored, its run lost).
    let other = f.path("run-1");
    let out = mpmd(
        &pose_args(&data, &run, &["--steps", "2"]),
        &pose_args(&data, &other, &["--steps", "2"]),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("or --out"), "{err}");
    assert!(
        !run.exists() && !other.exists(),
        "a refused job wrote a run folder"
    );

    // A global batch that does not split over the ranks is refused by name.
    let out = mpirun(&pose_args(
        &data,
        &run,
        &["--steps", "2", "--batch-size", "5"],
    ))
    .output_bounded()
    .expect("mpirun");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("batch_size = 5"), "{err}");
}

#[test]
fn two_ranks_train_stage_two_as_one_process_does() {
    // Motions of different lengths: each rank's loss is a mean over its real frames, so the
    // ranks' gradients are weighted by their frames, not averaged alike.
    let st = motion_setup();
    let toml = st.root.join("mpi-motion.toml");
    std::fs::write(
        &toml,
        "lr = 0.001\nwarmup = 1\nlog_every = 1\ncheckpoint_every = 1\n",
    )
    .expect("write");
    let args = |run: &Path, batch: &[&'static str]| -> Vec<String> {
        let mut a: Vec<String> = [
            "train",
            "motion",
            "--data",
            s(&st.motions),
            "--init",
            s(&st.stage1),
            "--out",
            s(run),
            "--frames",
            "64",
            "--steps",
            "3",
            "--config",
            s(&toml),
            "--json",
            "-q",
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        a.extend(batch.iter().map(|x| x.to_string()));
        a
    };
    let single = st.root.join("mpi-motion-1");
    expect_code(&tpp(&args(&single, &["--batch-size", "4"])), 0);
    let pair = st.root.join("mpi-motion-2");
    let a = args(&pair, &["--batch-per-rank", "2"]);
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let two = expect_code(&mpirun(&a).output_bounded().expect("mpirun"), 0);
    assert_eq!(
        (two["world_size"].as_u64(), two["replica_resyncs"].as_u64()),
        (Some(2), Some(0))
    );
    assert_trained_alike(&single, &pair);
}
