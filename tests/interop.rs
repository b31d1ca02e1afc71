//! tpp's shards through the tools people filter them with — DuckDB (`COPY … TO`), polars and a
//! pandas round trip (`tests/oracle/interop_write.py`) — and back: each rewritten file passes
//! `tpp inspect --verify` and trains with `tpp train pose`, no row skipped. (Hugging Face
//! `datasets` is not tested: it pulls in fsspec, huggingface-hub, aiohttp, multiprocess and
//! more, too heavy for the project's environment.)

mod common;

use std::path::Path;
use std::process::Command;

use common::*;

fn s(p: &Path) -> &str {
    p.to_str().expect("utf8 path")
}

#[test]
fn shards_rewritten_by_duckdb_polars_and_pandas_verify_and_train() {
    let f = Fixture::new();
    let mut names = Vec::new();
    for i in 0..4 {
        let mut m = canvas(640, 480, GREY);
        person(&mut m, 100 + 40 * i, 60, 220 + 40 * i, 420);
        let n = format!("p{i}.png");
        f.image(&n, &m);
        names.push(n);
    }
    let rows: Vec<Vec<&[u8]>> = names
        .iter()
        .map(|n| vec![n.as_bytes(), b"a person stands"])
        .collect();
    f.csv("image,caption", &rows);
    expect_code(&f.build(&[]), 0);
    let dir = tempfile::tempdir().expect("tmp");
    let o = Command::new(python())
        .arg(common::root().join("tests/oracle/interop_write.py"))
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
    for (name, want) in [("duckdb", 3u64), ("polars", 4), ("pandas", 4)] {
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
