//! Crash safety, resume, the output lock, settings mismatches, partitions and merging: the
//! guarantees of a build that runs for days on many nodes.

use std::time::{Duration, Instant};

use crate::common::*;

/// A varied corpus: accepted rows, rejections of several kinds, a duplicate, in `n` rows.
fn corpus(f: &Fixture, n: usize) {
    let mut rows_owned: Vec<(String, String)> = Vec::new();
    for i in 0..n {
        let name = format!("img-{i:03}.png");
        match i % 6 {
            0 => f.image(&name, &canvas(320, 240, GREY)),
            1 => {
                let mut m = canvas(640, 480, GREY);
                person(&mut m, 40, 100, 160, 400);
                person(&mut m, 420, 90, 560, 420);
                f.image(&name, &m);
            }
            2 => {} // missing
            _ => {
                let mut m = canvas(640, 480, GREY);
                let x = 60 + (i as i32 * 13) % 300;
                person(
                    &mut m,
                    x,
                    60 + (i as i32 % 7) * 10,
                    x + 120 + (i as i32 % 5) * 10,
                    420,
                );
                f.image(&name, &m);
            }
        }
        rows_owned.push((name, format!("caption {i}, \"quoted\"")));
        if i % 17 == 5 {
            rows_owned.push((format!("img-{i:03}.png"), "a duplicate".into()));
        }
    }
    let rows: Vec<Vec<&[u8]>> = rows_owned
        .iter()
        .map(|(a, b)| vec![a.as_bytes(), b.as_bytes()])
        .collect();
    f.csv("image,caption", &rows);
}

/// What must be identical between two builds: shard list with hashes, rejected file, counts.
fn outcome(
    out: &std::path::Path,
) -> (
    Vec<dataset::FileInfo>,
    dataset::FileInfo,
    dataset::Counts,
    serde_json::Value,
) {
    let m = dataset::read_manifest(out).expect("manifest");
    (m.shards, m.rejected, m.counts, m.fingerprint)
}

fn spawn_build(f: &Fixture, out: &std::path::Path, extra: &[&str]) -> std::process::Child {
    f.command(out, extra)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn tpp")
}

fn run_to_end(f: &Fixture, out: &std::path::Path, extra: &[&str]) {
    let status = wait_bounded(&mut spawn_build(f, out, extra), CHILD_LIMIT);
    assert!(status.success(), "build into {} failed", out.display());
}

/// Starts a build and SIGKILLs it after `delay` (if it is still running). Returns whether it was killed.
fn kill_after(f: &Fixture, out: &std::path::Path, extra: &[&str], delay: Duration) -> bool {
    let mut child = spawn_build(f, out, extra);
    let t = Instant::now();
    kill_when(&mut child, || t.elapsed() >= delay)
}

/// Starts a build and SIGKILLs it as soon as its checkpoint lists `shards` finished shards, a
/// point that does not depend on how loaded the machine is. Returns whether it was killed.
fn kill_at_checkpoint(f: &Fixture, out: &std::path::Path, extra: &[&str], shards: usize) -> bool {
    let mut child = spawn_build(f, out, extra);
    kill_when(&mut child, || {
        let listed = std::fs::read(out.join(".tpp/state.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .and_then(|v| v["shards"].as_array().map(Vec::len))
            .unwrap_or(0);
        listed >= shards
    })
}

#[test]
fn sigkill_at_many_points_then_resume_gives_the_uninterrupted_bytes() {
    let f = Fixture::new();
    corpus(&f, 72);
    let opts = ["--shard-rows", "3", "--batch-size", "2", "--threads", "2"];
    let reference = f.path("reference");
    let t = Instant::now();
    run_to_end(&f, &reference, &opts);
    let whole = t.elapsed();
    let want = outcome(&reference);
    assert!(
        want.0.len() >= 8,
        "the corpus must give many shards, got {}",
        want.0.len()
    );

    let points = 12;
    let mut killed = 0;
    // Kills that left a checkpoint behind, so that the next run really resumed.
    let mut mid_run = 0;
    for i in 0..points {
        let out = f.path(&format!("run-{i}"));
        // Spread over the whole run, start-up and the final merge included.
        // A later run can be faster than the reference: shorten the delay until it does get killed.
        // Odd points: right after the (i/2 + 1)-th checkpoint, whatever the machine's load.
        let mut first = whole.mul_f64((i as f64 + 0.5) / points as f64);
        let mut at_shard = i / 2 + 1;
        for _ in 0..8 {
            let k = if i % 2 == 1 {
                kill_at_checkpoint(&f, &out, &opts, at_shard)
            } else {
                kill_after(&f, &out, &opts, first)
            };
            if k {
                killed += 1;
                break;
            }
            std::fs::remove_dir_all(&out).expect("start over");
            first = first.mul_f64(0.85);
            at_shard = at_shard.saturating_sub(1).max(1);
        }
        if out.join(".tpp/state.json").exists() {
            mid_run += 1;
        }
        // Kill the resumed run too, early in its own life, then let it finish.
        kill_after(&f, &out, &opts, whole.mul_f64(0.3));
        run_to_end(&f, &out, &opts);
        let got = outcome(&out);
        assert_eq!(
            got, want,
            "after a kill at {first:?} the output differs from the uninterrupted run"
        );
        for (a, b) in want.0.iter().zip(&got.0) {
            let x = std::fs::read(reference.join(&a.path)).expect("ref shard");
            let y = std::fs::read(out.join(&b.path)).expect("shard");
            assert!(x == y, "{} differs byte for byte", b.path);
        }
        assert_eq!(
            std::fs::read(reference.join("rejected.parquet")).expect("ref"),
            std::fs::read(out.join("rejected.parquet")).expect("rejected")
        );
        assert!(
            !out.join(".tpp/state.json").exists(),
            "a finished build keeps no checkpoint"
        );
    }
    assert_eq!(
        killed, points,
        "every run must have been killed while running"
    );
    assert!(
        mid_run >= points / 2,
        "only {mid_run} kills fell after a checkpoint"
    );
}

#[test]
fn a_finished_build_is_not_redone_and_a_changed_one_is_refused() {
    let f = Fixture::new();
    corpus(&f, 12);
    let first = f.build(&[]);
    expect_code(&first, 0);
    let shard = f.out().join("shards/shard-00000.parquet");
    let mtime = std::fs::metadata(&shard)
        .expect("shard")
        .modified()
        .expect("mtime");
    let again = expect_code(&f.build(&[]), 0);
    assert_eq!(again["already_complete"], true);
    assert_eq!(
        std::fs::metadata(&shard)
            .expect("shard")
            .modified()
            .expect("mtime"),
        mtime
    );

    let out = f.build(&["--person-score", "0.6"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("settings.filter.person_score: 0.5 → 0.6") && err.contains("--overwrite"),
        "{err}"
    );

    let lifter = demo("lifter-axis-angle.toml");
    let out = f.build(&["--lifter", lifter.to_str().expect("utf8")]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("lifter.sha256"));

    // Another captions file (one more row) is another build.
    let mut csv = std::fs::read(f.path("captions.csv")).expect("csv");
    csv.extend_from_slice(b"img-000.png,one more\n");
    std::fs::write(f.path("captions.csv"), csv).expect("csv");
    let out = f.build(&[]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("captions_sha256"));
    let s = expect_code(&f.build(&["--overwrite"]), 0);
    assert_eq!(s["already_complete"], false);
}

#[test]
fn a_second_build_on_the_same_output_is_refused_while_the_first_runs() {
    let f = Fixture::new();
    corpus(&f, 6);
    std::fs::create_dir_all(f.out().join(".tpp")).expect("mkdir");
    let lock = hold_lock(&f.out().join(".tpp/lock"));
    let out = f.build(&[]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("another tpp build is writing to"), "{err}");
    drop(lock);
    expect_code(&f.build(&[]), 0);
}

#[test]
fn three_parts_merged_are_the_unsplit_build() {
    let f = Fixture::new();
    corpus(&f, 40);
    let whole = f.path("whole");
    run_to_end(&f, &whole, &["--shard-rows", "4"]);
    let mut parts = Vec::new();
    for i in 0..3 {
        let out = f.path(&format!("part-{i}"));
        run_to_end(
            &f,
            &out,
            &["--shard-rows", "4", "--part", &format!("{i}/3")],
        );
        parts.push(out);
    }
    // Each part is self-contained and only holds its keys.
    let mut part_rows = 0;
    for (i, p) in parts.iter().enumerate() {
        let m = dataset::read_manifest(p).expect("part manifest");
        assert_eq!(
            m.part,
            dataset::Part {
                index: i as u32,
                count: 3
            }
        );
        for r in read_shards(p) {
            assert_eq!(dataset::part_of(&r.key, 3), i as u32);
        }
        part_rows += m.counts.rows_read;
        assert_eq!(
            m.counts.rows_read + m.counts.rows_in_other_parts,
            dataset::read_manifest(&whole).expect("m").counts.rows_read
        );
    }
    assert_eq!(
        part_rows,
        dataset::read_manifest(&whole)
            .expect("whole")
            .counts
            .rows_read
    );

    let merged = f.path("merged");
    let mut args: Vec<String> = vec!["merge".into()];
    args.extend(parts.iter().map(|p| p.display().to_string()));
    args.extend([
        "--out".into(),
        merged.display().to_string(),
        "--json".into(),
    ]);
    // While another merge holds the folder's lock, a merge is refused and writes nothing.
    std::fs::create_dir_all(&merged).expect("mkdir");
    let lock = hold_lock(&merged.join(".tpp-merge.lock"));
    let out = tpp(&args);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("another tpp merge is writing to"), "{err}");
    assert!(!merged.join("dataset.json").exists());
    drop(lock);
    let out = tpp(&args);
    let summary = expect_code(&out, 0);
    assert_eq!(summary["parts"], 3);

    // Same rows (as a set: the order is by part), each once; same rejected rows.
    let key = |r: &dataset::PoseRecord| r.key.clone();
    let mut a: Vec<dataset::PoseRecord> = read_shards(&whole);
    let mut b: Vec<dataset::PoseRecord> =
        pipeline::merge::read_dataset_shards(&merged).expect("merged rows");
    a.sort_by_key(key);
    b.sort_by_key(key);
    assert_eq!(a, b);
    let mut ra: Vec<(String, dataset::Reason)> = read_rejected(&whole)
        .into_iter()
        .map(|r| (r.key, r.reason))
        .collect();
    let mut rb: Vec<(String, dataset::Reason)> = parts
        .iter()
        .flat_map(|p| read_rejected(p))
        .map(|r| (r.key, r.reason))
        .collect();
    ra.sort();
    rb.sort();
    assert_eq!(ra, rb);
}

#[test]
fn merge_names_missing_and_damaged_parts() {
    let f = Fixture::new();
    corpus(&f, 18);
    let mut parts = Vec::new();
    for i in 0..3 {
        let out = f.path(&format!("part-{i}"));
        run_to_end(&f, &out, &["--part", &format!("{i}/3")]);
        parts.push(out.display().to_string());
    }
    let merged = f.path("merged").display().to_string();
    let out = tpp(&["merge", &parts[0], &parts[2], "--out", &merged]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("part 1/3 is missing"), "{err}");

    let out = tpp(&[
        "merge", &parts[0], &parts[1], &parts[1], &parts[2], "--out", &merged,
    ]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("given twice"));

    // A shard altered after the build.
    let m = dataset::read_manifest(std::path::Path::new(&parts[1])).expect("m");
    let shard = std::path::Path::new(&parts[1]).join(&m.shards[0].path);
    let mut bytes = std::fs::read(&shard).expect("shard");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&shard, bytes).expect("write");
    let out = tpp(&["merge", &parts[0], &parts[1], &parts[2], "--out", &merged]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("sha256") && err.contains(&m.shards[0].path),
        "{err}"
    );

    // An unfinished part (no manifest).
    std::fs::remove_file(std::path::Path::new(&parts[2]).join("manifest.json")).expect("rm");
    let out = tpp(&["merge", &parts[0], &parts[2], "--out", &merged]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a finished build"));
}

#[test]
fn part_auto_reads_the_scheduler_environment() {
    let f = Fixture::new();
    corpus(&f, 6);
    let run = |vars: &[(&str, &str)], extra: &[&str]| {
        let out = f.path(&format!("out-{}", vars.first().map_or("none", |v| v.0)));
        let mut cmd = f.command(&out, &["--json", "--part", "auto"]);
        cmd.args(extra)
            .env_remove("SLURM_ARRAY_TASK_ID")
            .env_remove("JOB_COMPLETION_INDEX");
        for (k, v) in vars {
            cmd.env(k, v);
        }
        cmd.output_bounded().expect("run")
    };

    let s = expect_code(
        &run(
            &[
                ("SLURM_ARRAY_TASK_ID", "2"),
                ("SLURM_ARRAY_TASK_COUNT", "4"),
                ("SLURM_ARRAY_TASK_MIN", "1"),
            ],
            &[],
        ),
        0,
    );
    assert_eq!(s["part"], serde_json::json!({"index": 1, "count": 4}));
    let s = expect_code(&run(&[("JOB_COMPLETION_INDEX", "0")], &["--parts", "2"]), 0);
    assert_eq!(s["part"], serde_json::json!({"index": 0, "count": 2}));
    let out = run(&[], &[]);
    expect_code(&out, 1);
    assert!(
        String::from_utf8_lossy(&out.stderr)
            .contains("neither SLURM_ARRAY_TASK_ID nor JOB_COMPLETION_INDEX")
    );
}

#[test]
fn the_slurm_array_script_builds_its_task_s_part() {
    let f = Fixture::new();
    corpus(&f, 8);
    let root = f.path("parts");
    let out = std::process::Command::new("bash")
        .arg(crate::common::root().join("deploy/slurm-array.sh"))
        .arg(&f.images)
        .arg(f.path("captions.csv"))
        .arg(&root)
        .env("TPP", env!("CARGO_BIN_EXE_tpp"))
        .env("TPP_DETECTOR", demo("detector.toml"))
        .env("TPP_LIFTER", demo("lifter.toml"))
        .env("SLURM_ARRAY_TASK_ID", "3")
        .env("SLURM_ARRAY_TASK_MIN", "2")
        .env("SLURM_ARRAY_TASK_COUNT", "2")
        .env("SLURM_CPUS_PER_TASK", "1")
        .output_bounded()
        .expect("run the script");
    let s = expect_code(&out, 0);
    assert_eq!(s["part"], serde_json::json!({"index": 1, "count": 2}));
    let m = dataset::read_manifest(&root.join("part-00001")).expect("the task's part");
    assert_eq!(m.part, dataset::Part { index: 1, count: 2 });
}

#[test]
fn a_merged_dataset_verifies_whether_its_shards_are_referenced_or_moved() {
    let f = Fixture::new();
    corpus(&f, 16);
    let mut parts = Vec::new();
    for i in 0..2 {
        let out = f.path(&format!("part-{i}"));
        run_to_end(
            &f,
            &out,
            &["--shard-rows", "2", "--part", &format!("{i}/2")],
        );
        parts.push(out.display().to_string());
    }
    let whole = f.path("whole");
    run_to_end(&f, &whole, &["--shard-rows", "2"]);
    let referenced = f.path("referenced");
    let o = tpp(&[
        "merge",
        &parts[0],
        &parts[1],
        "--out",
        referenced.to_str().expect("utf8"),
        "--json",
    ]);
    expect_code(&o, 0);
    let o = tpp(&["inspect", referenced.to_str().expect("utf8"), "--verify"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let moved = f.path("moved");
    let o = tpp(&[
        "merge",
        &parts[0],
        &parts[1],
        "--out",
        moved.to_str().expect("utf8"),
        "--move",
        "--json",
    ]);
    let s = expect_code(&o, 0);
    assert_eq!(s["moved"], true);
    let m = dataset::read_dataset_manifest(&moved).expect("dataset.json");
    assert!(
        m.shards.iter().all(|s| s.path.starts_with("shards/part-")),
        "{:?}",
        m.shards
    );
    assert!(
        !std::path::Path::new(&parts[0])
            .join("shards/shard-00000.parquet")
            .exists()
    );
    let o = tpp(&["inspect", moved.to_str().expect("utf8"), "--verify"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut a: Vec<String> = pipeline::merge::read_dataset_shards(&moved)
        .expect("rows")
        .into_iter()
        .map(|r| r.key)
        .collect();
    let mut b: Vec<String> = read_shards(&whole).into_iter().map(|r| r.key).collect();
    a.sort();
    b.sort();
    assert_eq!(a, b);
}

/// Keys of every row of a dataset path, sorted.
fn sorted_keys(path: &std::path::Path) -> Vec<String> {
    let mut k: Vec<String> = pipeline::merge::read_dataset_shards(path)
        .expect("rows")
        .into_iter()
        .map(|r| r.key)
        .collect();
    k.sort();
    k
}

#[test]
fn merge_move_killed_at_any_point_is_finished_by_running_it_again() {
    let f = Fixture::new();
    corpus(&f, 16);
    let whole = f.path("whole");
    run_to_end(&f, &whole, &["--shard-rows", "2"]);
    let want = sorted_keys(&whole);
    // The dataset goes to another filesystem (tmpfs), so files move by copy and delete.
    let shm = tempfile::tempdir_in("/dev/shm").expect("a folder on /dev/shm");
    use std::os::unix::fs::MetadataExt;
    let dev = |p: &std::path::Path| std::fs::metadata(p).expect("stat").dev();
    assert_ne!(
        dev(shm.path()),
        dev(f.dir.path()),
        "/dev/shm is another filesystem"
    );
    // 2 parts × (shards + rejected file): abort before the first move, in the middle, and after
    // the last move but before dataset.json.
    for (k, abort_before) in [0usize, 1, 3, 6].into_iter().enumerate() {
        let mut parts = Vec::new();
        for i in 0..2 {
            let out = f.path(&format!("try-{k}/part-{i}"));
            run_to_end(
                &f,
                &out,
                &["--shard-rows", "2", "--part", &format!("{i}/2")],
            );
            parts.push(out.display().to_string());
        }
        let moves: usize = parts
            .iter()
            .map(|p| {
                dataset::read_manifest(std::path::Path::new(p))
                    .expect("m")
                    .shards
                    .len()
                    + 1
            })
            .sum();
        assert!(abort_before <= moves, "{abort_before} of {moves}");
        let out = shm.path().join(format!("merged-{k}"));
        let args = |extra: &[&str]| {
            let mut a = vec!["merge", &parts[0], &parts[1], "--out"];
            a.push(out.to_str().expect("utf8"));
            a.push("--move");
            a.extend_from_slice(extra);
            a.iter().map(|s| s.to_string()).collect::<Vec<_>>()
        };
        let killed = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"))
            .args(args(&[]))
            .env(pipeline::merge::FAULT_ENV, abort_before.to_string())
            .output_bounded()
            .expect("run tpp");
        assert!(!killed.status.success(), "the merge was meant to abort");
        assert!(
            !out.join("dataset.json").exists(),
            "no dataset.json before the last move"
        );
        assert!(out.join(pipeline::merge::JOURNAL).exists());
        // Other parts are refused while the journal is there.
        let other = tpp(&[
            "merge",
            &parts[0],
            "--out",
            out.to_str().expect("utf8"),
            "--move",
        ]);
        expect_code(&other, 1);
        assert!(
            String::from_utf8_lossy(&other.stderr).contains("unfinished merge"),
            "{}",
            String::from_utf8_lossy(&other.stderr)
        );
        if k == 0 {
            // A journal edited to move someone's file decides nothing: refused, nothing moved.
            let journal = out.join(pipeline::merge::JOURNAL);
            let original = std::fs::read(&journal).expect("read");
            let victim = f.path("victim.parquet");
            std::fs::write(&victim, b"keep").expect("write");
            let mut j: serde_json::Value = serde_json::from_slice(&original).expect("json");
            j["moves"][0]["from"] = victim.display().to_string().into();
            std::fs::write(&journal, serde_json::to_vec(&j).expect("json")).expect("write");
            let forged = tpp(&args(&[]));
            expect_code(&forged, 1);
            let err = String::from_utf8_lossy(&forged.stderr);
            assert!(
                err.contains("is not the journal of a merge of these parts"),
                "{err}"
            );
            assert_eq!(std::fs::read(&victim).expect("victim kept"), b"keep");
            std::fs::write(&journal, original).expect("restore");
        }
        let again = tpp(&args(&["--json"]));
        let s = expect_code(&again, 0);
        assert_eq!(s["moved"], true);
        assert!(!out.join(pipeline::merge::JOURNAL).exists());
        let o = tpp(&["inspect", out.to_str().expect("utf8"), "--verify"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(sorted_keys(&out), want, "abort before move {abort_before}");
        // A finished dataset is never overwritten.
        let over = tpp(&args(&[]));
        expect_code(&over, 1);
        assert!(String::from_utf8_lossy(&over.stderr).contains("already holds a dataset.json"));
    }
}
