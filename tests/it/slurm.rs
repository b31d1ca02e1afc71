//! The Slurm scripts in `deploy/` on a real Slurm: a one-node cluster on this machine
//! (`scripts/slurm-local.sh`: Debian's slurm-wlm and munge), a 3-task array build of the
//! bundled example merged into one dataset, and a 2-task data-parallel training run launched
//! through `srun --mpi=pmix`. Skipped, saying so, only where this machine cannot run Slurm (not
//! root, or slurm-wlm not installed); a Slurm that is installed but does not start fails.

use std::path::Path;
use std::process::Command;

use crate::common::*;

/// Starts the one-node cluster; `false` (with the reason on stderr) where it cannot run here.
fn slurm() -> bool {
    let out = Command::new("bash")
        .arg(root().join("scripts/slurm-local.sh"))
        .arg("start")
        .output_bounded()
        .expect("run slurm-local.sh");
    let why = String::from_utf8_lossy(&out.stderr);
    match out.status.code() {
        Some(0) => true,
        Some(3) => {
            eprintln!("slurm test skipped: this machine cannot run Slurm: {why}");
            false
        }
        _ => panic!("Slurm is installed but did not start:\n{why}"),
    }
}

/// `sbatch --wait` with `args`, run in `dir`; the job's exit code is sbatch's.
fn sbatch(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new("sbatch")
        .current_dir(dir)
        .arg("--wait")
        .arg("--time=15:00")
        .args(args)
        .output_bounded()
        .expect("run sbatch")
}

fn logs(dir: &Path) -> String {
    let mut all = String::new();
    for e in std::fs::read_dir(dir).expect("read dir").flatten() {
        if e.path().extension().is_some_and(|x| x == "log") {
            all += &format!(
                "--- {}\n{}\n",
                e.path().display(),
                std::fs::read_to_string(e.path()).unwrap_or_default()
            );
        }
    }
    all
}

#[test]
fn the_array_build_and_the_two_task_training_run_on_a_real_slurm() {
    if !slurm() {
        return;
    }
    let f = Fixture::new();
    let (images, captions) = (
        root().join("example/images"),
        root().join("example/captions.csv"),
    );
    let env = format!(
        "ALL,TPP={},TPP_DETECTOR={},TPP_LIFTER={}",
        env!("CARGO_BIN_EXE_tpp"),
        s(&demo("detector.toml")),
        s(&demo("lifter.toml"))
    );
    let parts = f.path("parts");
    let out = sbatch(
        f.dir.path(),
        &[
            "--array=0-2",
            "--cpus-per-task=1",
            "--mem=2G",
            "--output=build-%A_%a.log",
            &format!("--export={env}"),
            s(&root().join("deploy/slurm-array.sh")),
            s(&images),
            s(&captions),
            s(&parts),
        ],
    );
    assert!(
        out.status.success(),
        "array job: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        logs(f.dir.path())
    );
    let names: Vec<String> = (0..3).map(|i| format!("part-{i:05}")).collect();
    for n in &names {
        let m: serde_json::Value = serde_json::from_slice(
            &std::fs::read(parts.join(n).join("manifest.json")).expect("a part's manifest"),
        )
        .expect("json");
        assert_eq!(m["part"]["count"], 3, "{n}: {m}");
    }
    let merged = f.path("merged");
    let part_dirs: Vec<String> = names
        .iter()
        .map(|n| s(&parts.join(n)).to_string())
        .collect();
    let mut merge = vec!["merge".to_string()];
    merge.extend(part_dirs);
    merge.extend([
        "--out".into(),
        s(&merged).into(),
        "--json".into(),
        "-q".into(),
    ]);
    expect_code(&tpp(&merge), 0);
    // The three parts hold what one build of the same input does.
    let whole = f.path("whole");
    expect_code(
        &tpp(&[
            "build",
            "--images",
            s(&images),
            "--captions",
            s(&captions),
            "--out",
            s(&whole),
            "--detector",
            s(&demo("detector.toml")),
            "--lifter",
            s(&demo("lifter.toml")),
            "--json",
            "-q",
        ]),
        0,
    );
    let summary = |p: &Path| expect_code(&tpp(&["inspect", s(p), "--json"]), 0);
    let (a, b) = (summary(&merged), summary(&whole));
    assert_eq!(a["rows"], b["rows"]);
    assert_eq!(a["counts"]["accepted"], b["counts"]["accepted"]);
    assert_eq!(
        a["counts"]["rejected_by_reason"],
        b["counts"]["rejected_by_reason"]
    );

    // Two tasks on the one node, each given one of its two "GPUs", training on the CPU.
    let run = f.path("run");
    let out = sbatch(
        f.dir.path(),
        &[
            "--nodes=1",
            "--ntasks-per-node=2",
            "--cpus-per-task=1",
            "--mem=6G",
            "--output=train-%j.log",
            &format!(
                "--export=ALL,TPP={},BURN_DEVICE=flex",
                env!("CARGO_BIN_EXE_tpp")
            ),
            s(&root().join("deploy/slurm-train.sh")),
            "pose",
            "--data",
            s(&merged),
            "--out",
            s(&run),
            "--steps",
            "2",
            "--batch-size",
            "8",
        ],
    );
    assert!(
        out.status.success(),
        "training job: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        logs(f.dir.path())
    );
    let ck: serde_json::Value = serde_json::from_slice(
        &std::fs::read(run.join("checkpoint.json")).expect("the run's checkpoint"),
    )
    .expect("json");
    assert_eq!(ck["world_size"], 2, "{ck}\n{}", logs(f.dir.path()));
    assert_eq!(ck["step"], 2, "{ck}");
    // One summary, from rank 0 (the JSON on stdout is the job's log here).
    let log = logs(f.dir.path());
    assert_eq!(log.matches("\"world_size\": 2").count(), 1, "{log}");
}
