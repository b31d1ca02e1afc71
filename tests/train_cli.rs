//! `tpp train pose` through the binary: it trains on what `tpp build` wrote, resumes a run that
//! holds a checkpoint, and names bad input.

mod common;

use common::*;

fn built() -> Fixture {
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
    f
}

#[test]
fn trains_on_a_build_and_resumes_from_its_checkpoint() {
    let f = built();
    let run = f.path("run");
    let args = |steps: &str| -> Vec<String> {
        [
            "train",
            "pose",
            "--data",
            f.out().to_str().expect("utf8"),
            "--out",
            run.to_str().expect("utf8"),
        ]
        .iter()
        .map(|s| s.to_string())
        .chain(
            ["--steps", steps, "--batch-size", "4", "--json", "-q"]
                .iter()
                .map(|s| s.to_string()),
        )
        .collect()
    };
    let s = expect_code(&tpp(&args("3")), 0);
    assert_eq!(
        (s["steps"].as_u64(), s["resumed_at"].as_u64()),
        (Some(3), Some(0))
    );
    for file in [
        "config.json",
        "train.json",
        "normalization.json",
        "model.safetensors",
        "ema.safetensors",
        "checkpoint.json",
        "metrics.jsonl",
    ] {
        assert!(run.join(file).is_file(), "{file} missing");
    }
    let s = expect_code(&tpp(&args("5")), 0);
    assert_eq!(
        (s["steps"].as_u64(), s["resumed_at"].as_u64()),
        (Some(5), Some(3))
    );
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).expect("metrics");
    assert!(
        lines
            .lines()
            .all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok())
    );
}

#[test]
fn bad_input_is_named() {
    let f = built();
    let run = f.path("run");
    let out = tpp(&[
        "train",
        "pose",
        "--data",
        f.path("nothing").to_str().expect("utf8"),
        "--out",
        run.to_str().expect("utf8"),
        "-q",
    ]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a shard, a build output"));
    std::fs::write(f.path("train.toml"), "steps = 3\nlearning_rate = 0.1\n").expect("write");
    let out = tpp(&[
        "train",
        "pose",
        "--data",
        f.out().to_str().expect("utf8"),
        "--out",
        run.to_str().expect("utf8"),
        "--config",
        f.path("train.toml").to_str().expect("utf8"),
        "-q",
    ]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("train.toml") && err.contains("learning_rate"),
        "{err}"
    );
}
