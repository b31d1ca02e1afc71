//! tpp's shards through the tools people filter them with — DuckDB (`COPY … TO`), polars, a
//! pandas round trip and Hugging Face `datasets` (`load_dataset("parquet", …)` then
//! `to_parquet`; `tests/oracle/interop_write.py`) — and back: each rewritten file passes
//! `tpp inspect --verify` and trains with `tpp train pose`, no row skipped; and datasets as
//! people keep them — a plain folder of `.parquet` files, a glob, several `--data` — with the
//! run's `data.json` naming exactly the files, and a resume with another set refused.

use std::process::Command;

use crate::common::*;

#[test]
fn shards_rewritten_by_duckdb_polars_pandas_and_hf_datasets_verify_and_train() {
    let f = four_people("a person stands");
    let dir = tempfile::tempdir().expect("tmp");
    let o = Command::new(python())
        .arg(root().join("tests/oracle/interop_write.py"))
        .args([f.out().join("shards"), dir.path().to_path_buf()])
        .output_bounded()
        .expect("python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(r["source_rows"], 4);
    assert_eq!(r["rows"]["duckdb"], 3, "the DuckDB filter drops one row");
    // DuckDB writes variable-length lists: the case that used to be refused.
    assert!(
        r["pose_types"]["duckdb"]
            .as_str()
            .expect("type")
            .ends_with("[]"),
        "{}",
        r["pose_types"]
    );
    for (name, want) in [
        ("duckdb", 3u64),
        ("polars", 4),
        ("pandas", 4),
        ("datasets", 4),
    ] {
        let file = dir.path().join(format!("{name}.parquet"));
        let v = expect_code(&tpp(&["inspect", s(&file), "--verify", "--json"]), 0);
        assert_eq!(
            v["problems"].as_array().map(Vec::len),
            Some(0),
            "{name}: {v}"
        );
        let run = dir.path().join(format!("run-{name}"));
        let t = expect_code(
            &tpp(&[
                "train",
                "pose",
                "--data",
                s(&file),
                "--out",
                s(&run),
                "--steps",
                "2",
                "--batch-size",
                "2",
                "--json",
                "-q",
            ]),
            0,
        );
        assert_eq!(t["steps"], 2, "{name}");
        assert_eq!(t["rows_skipped"], 0, "{name}: {t}");
        let summary = expect_code(&tpp(&["inspect", s(&file), "--json"]), 0);
        assert_eq!(summary["rows"].as_u64(), Some(want), "{name}: {summary}");
    }
}

#[test]
fn plain_folders_globs_and_several_data_train_and_a_changed_set_is_refused_on_resume() {
    let f = four_people("a person stands");
    let dir = tempfile::tempdir().expect("tmp");
    // A plain folder of Parquet files (no manifest), as copied out of a build.
    let plain = dir.path().join("plain");
    std::fs::create_dir_all(&plain).expect("mkdir");
    let src = f.out().join("shards/shard-00000.parquet");
    std::fs::copy(&src, plain.join("a.parquet")).expect("copy");
    std::fs::write(plain.join("notes.txt"), "not data").expect("write");
    let summary = expect_code(&tpp(&["inspect", s(&plain), "--json"]), 0);
    assert_eq!(summary["rows"], 4, "{summary}");
    let pattern = format!("{}/shards/*.parquet", f.out().display());
    let summary = expect_code(&tpp(&["inspect", &pattern, "--json"]), 0);
    assert_eq!(summary["rows"], 4, "{summary}");
    let e = tpp(&[
        "inspect",
        &format!("{}/nothing-*.parquet", f.out().display()),
    ]);
    assert_eq!(e.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&e.stderr).contains("matches no file"));

    // Several --data mixed: a plain folder and a glob of a copy of the same rows.
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).expect("mkdir");
    std::fs::copy(&src, other.join("b.parquet")).expect("copy");
    let glob = format!("{}/*.parquet", other.display());
    let run = dir.path().join("run");
    let train = |extra: &[&str], data: &[&str]| {
        let mut args = vec![
            "train",
            "pose",
            "--out",
            s(&run),
            "--batch-size",
            "2",
            "--json",
            "-q",
        ];
        for d in data {
            args.extend(["--data", d]);
        }
        args.extend_from_slice(extra);
        tpp(&args)
    };
    let j = expect_code(&train(&["--steps", "2"], &[s(&plain), &glob]), 0);
    assert_eq!(j["steps"], 2);
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("data.json")).expect("data.json"))
            .expect("json");
    let files = record["files"].as_array().expect("files");
    let names: Vec<String> = files
        .iter()
        .map(|f| {
            f["path"]
                .as_str()
                .expect("path")
                .rsplit('/')
                .next()
                .unwrap_or("")
                .to_string()
        })
        .collect();
    assert_eq!(names, vec!["a.parquet", "b.parquet"]);
    let (_, want) = dataset::hash_file(&src).expect("hash");
    assert!(
        files.iter().all(|f| f["sha256"] == want.as_str()),
        "{record}"
    );
    // Resumed with the same set: fine. With a file missing, or one added: refused by name.
    expect_code(&train(&["--steps", "3"], &[s(&plain), &glob]), 0);
    let out = train(&["--steps", "4"], &[s(&plain)]);
    assert_eq!(
        out.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("another set of files") && e.contains("b.parquet"),
        "{e}"
    );
    std::fs::copy(&src, other.join("c.parquet")).expect("copy");
    let out = train(&["--steps", "4"], &[s(&plain), &glob]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("c.parquet"));
    // The same file twice is refused.
    let twice = dir.path().join("twice");
    let out = tpp(&[
        "train",
        "pose",
        "--data",
        s(&plain),
        "--data",
        &format!("{}/a.parquet", plain.display()),
        "--out",
        s(&twice),
        "-q",
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("is given twice"));
    assert!(!twice.exists());
}

/// A motion shard written by pyarrow with other types than tpp writes (lists of lists of
/// float64, large lists and large strings, int64 and float64 scalars, columns reordered, an
/// extra column, no tpp metadata), 3 examples, the second with a frame one value short.
const MOTION_WRITE: &str = r#"
import sys
import numpy as np, pyarrow as pa, pyarrow.parquet as pq
rest = np.zeros(135); rest[[0, 4]] = 1.0
for j in range(22): rest[6 * j] = 1.0; rest[6 * j + 4] = 1.0
def frames(n, k):
    out = []
    for f in range(n):
        p = rest.copy(); p[134] = 0.05 * f; p[133] = 0.9 + 0.01 * k
        out.append(p.tolist())
    return out
pose = [frames(12, 0), frames(12, 1), frames(12, 2)]
pose[1][5] = pose[1][5][:134]
t = pa.table({
    "extra": pa.array(["x", "y", "z"]),
    "pose": pa.array(pose, type=pa.large_list(pa.list_(pa.float64()))),
    "key": pa.array(["a", "b", "c"], type=pa.large_string()),
    "captions": pa.array([["a person walks"]] * 3, type=pa.large_list(pa.large_string())),
    "tokens": pa.array([["a/DET person/NOUN walk/VERB"]] * 3, type=pa.list_(pa.string())),
    "split": ["train"] * 3, "source": ["mine.npz"] * 3,
    "start_frame": pa.array([0] * 3, type=pa.int64()), "end_frame": pa.array([12] * 3, type=pa.int64()),
    "mirrored": [False] * 3, "fps": pa.array([20.0] * 3, type=pa.float64()),
    "frames": pa.array([12] * 3, type=pa.int64()),
    "betas": pa.array([[0.0] * 10] * 3, type=pa.list_(pa.float32())),
})
pq.write_table(t, sys.argv[1])
pq.write_table(t.take([0, 2]), sys.argv[2])
"#;

#[test]
fn a_motion_shard_written_by_pyarrow_is_read_by_meaning_and_its_bad_row_named_not_fatal() {
    let f = four_people("a person stands");
    let dir = tempfile::tempdir().expect("tmp");
    let (bad, good) = (
        dir.path().join("mine.parquet"),
        dir.path().join("good.parquet"),
    );
    let o = Command::new(python())
        .arg("-c")
        .arg(MOTION_WRITE)
        .args([&bad, &good])
        .output_bounded()
        .expect("python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v = expect_code(&tpp(&["inspect", s(&good), "--verify", "--json"]), 0);
    assert_eq!(v["problems"].as_array().map(Vec::len), Some(0), "{v}");
    let out = tpp(&["inspect", s(&bad), "--verify", "--json"]);
    expect_code(&out, 3);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the report");
    let problems = v["problems"].as_array().expect("problems");
    assert_eq!(problems.len(), 1, "{v}");
    assert_eq!(problems[0]["row"], 1);
    assert_eq!(problems[0]["key"], "b");
    assert!(
        problems[0]["message"]
            .as_str()
            .expect("message")
            .contains("`pose` frame 5 has 134 values"),
        "{v}"
    );
    // Training leaves the bad example out and records it.
    let stage1 = dir.path().join("stage1");
    expect_code(
        &tpp(&[
            "train",
            "pose",
            "--data",
            s(&f.out()),
            "--out",
            s(&stage1),
            "--steps",
            "1",
            "--batch-size",
            "2",
            "--json",
            "-q",
        ]),
        0,
    );
    let run = dir.path().join("motion-run");
    let j = expect_code(
        &tpp(&[
            "train",
            "motion",
            "--data",
            s(&bad),
            "--init",
            s(&stage1),
            "--out",
            s(&run),
            "--steps",
            "2",
            "--frames",
            "8",
            "--batch-size",
            "2",
            "--json",
            "-q",
        ]),
        0,
    );
    assert_eq!(j["rows_skipped"], 1, "{j}");
    // The same files as a glob, and a folder holding a pose shard beside them is refused by name.
    let glob_run = dir.path().join("motion-glob");
    let pattern = format!("{}/*.parquet", dir.path().display());
    let j = expect_code(
        &tpp(&[
            "train",
            "motion",
            "--data",
            &pattern,
            "--init",
            s(&stage1),
            "--out",
            s(&glob_run),
            "--steps",
            "1",
            "--frames",
            "8",
            "--batch-size",
            "2",
            "--json",
            "-q",
        ]),
        0,
    );
    assert_eq!(j["steps"], 1);
    std::fs::copy(
        f.out().join("shards/shard-00000.parquet"),
        dir.path().join("pose.parquet"),
    )
    .expect("copy");
    let out = tpp(&[
        "train",
        "motion",
        "--data",
        s(dir.path()),
        "--init",
        s(&stage1),
        "--out",
        s(&dir.path().join("never")),
        "-q",
    ]);
    assert_eq!(out.status.code(), Some(1));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("pose.parquet is not a motion shard"), "{e}");
    let skipped = std::fs::read_to_string(run.join("skipped_rows.jsonl")).expect("skipped");
    assert!(
        skipped.contains("\"key\":\"b\"") && skipped.contains("malformed_row"),
        "{skipped}"
    );
}
