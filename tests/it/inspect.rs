//! `tpp inspect`: summaries, `--verify` catching damaged data, samples, and pictures whose
//! content is checked pixel by pixel against the documented layouts.

use crate::common::*;
use opencv::core::{self as cv, Mat, Vector};
use opencv::prelude::*;
use report::draw::{Panel, PlotLayout, RenderLayout, colors};

fn built() -> Fixture {
    let f = Fixture::new();
    let mut names = Vec::new();
    for i in 0..6 {
        let mut m = canvas(640, 480, GREY);
        person(&mut m, 100 + 30 * i, 60, 220 + 30 * i, 420 - 10 * i);
        let n = format!("p{i}.png");
        f.image(&n, &m);
        names.push(n);
    }
    names.push("missing.png".into());
    let rows: Vec<Vec<&[u8]>> = names
        .iter()
        .map(|n| vec![n.as_bytes(), b"a person"])
        .collect();
    f.csv("image,caption", &rows);
    expect_code(&f.build(&["--shard-rows", "4"]), 0);
    f
}

fn inspect(args: &[&str]) -> std::process::Output {
    let mut a = vec!["inspect"];
    a.extend_from_slice(args);
    tpp(&a)
}

fn decode_png(path: &std::path::Path) -> Mat {
    let bytes = std::fs::read(path).expect("png written");
    assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "not a PNG");
    opencv::imgcodecs::imdecode(
        &Vector::<u8>::from_slice(&bytes),
        opencv::imgcodecs::IMREAD_COLOR,
    )
    .expect("decodes")
}

fn px(m: &Mat, x: i32, y: i32) -> (u8, u8, u8) {
    let p: cv::Vec3b = *m.at_2d(y, x).expect("inside");
    (p.0[0], p.0[1], p.0[2])
}

#[test]
fn summary_reports_counts_and_distributions() {
    let f = built();
    let out = f.out();
    let s = inspect(&[out.to_str().expect("utf8"), "--json"]);
    let s = expect_code(&s, 0);
    let rows = read_shards(&out);
    assert_eq!(s["kind"], "build");
    assert_eq!(s["rows"], rows.len() as u64);
    assert_eq!(s["shards"], 2);
    assert_eq!(s["counts"]["rejected_by_reason"]["missing_image"], 1);
    let min = rows
        .iter()
        .map(|r| r.det_score)
        .fold(f32::INFINITY, f32::min);
    let max = rows.iter().map(|r| r.det_score).fold(0.0, f32::max);
    assert!((s["det_score"]["min"].as_f64().expect("min") - min as f64).abs() < 1e-6);
    assert!((s["det_score"]["max"].as_f64().expect("max") - max as f64).abs() < 1e-6);
    assert_eq!(s["schema"][3]["name"], "pose");
    assert!(
        s["models"]["detector"]["sha256"]
            .as_str()
            .expect("sha")
            .len()
            == 64
    );
    assert_eq!(s["config"]["filter"]["min_keypoints"], 8);
    // A single shard on its own: provenance comes from its metadata.
    let shard = out.join("shards/shard-00000.parquet");
    let s = expect_code(&inspect(&[shard.to_str().expect("utf8"), "--json"]), 0);
    assert_eq!(
        (s["kind"].as_str(), s["rows"].as_u64()),
        (Some("shard"), Some(4))
    );
    assert_eq!(s["config"]["filter"]["min_keypoints"], 8);
}

#[test]
fn a_manifest_listing_files_outside_its_folder_is_refused_by_every_reader() {
    let f = built();
    let out = f.out();
    let manifest = out.join("manifest.json");
    let original = std::fs::read(&manifest).expect("read");
    // Copied outside the build, then listed by `..`, by an absolute path, and as a FIFO.
    std::fs::copy(
        out.join("shards/shard-00000.parquet"),
        f.path("outside.parquet"),
    )
    .expect("cp");
    let made = std::process::Command::new("mkfifo")
        .arg(out.join("shards/fifo.parquet"))
        .status();
    assert!(made.expect("mkfifo").success());
    let absolute = f.path("outside.parquet").display().to_string();
    for listed in [
        "../outside.parquet",
        absolute.as_str(),
        "shards/fifo.parquet",
    ] {
        let mut m: serde_json::Value = serde_json::from_slice(&original).expect("json");
        m["shards"][0]["path"] = serde_json::json!(listed);
        std::fs::write(&manifest, serde_json::to_vec(&m).expect("json")).expect("write");
        for o in [
            inspect(&[s(&out)]),
            tpp(&[
                "train",
                "pose",
                "--data",
                s(&out),
                "--out",
                s(&f.path("run")),
                "-q",
            ]),
        ] {
            expect_code(&o, 1);
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(
                err.contains("manifest.json") && err.contains(&format!("lists `{listed}`")),
                "{listed}: {err}"
            );
        }
    }
    assert!(
        !f.path("run").join("checkpoint.json").exists(),
        "nothing trained"
    );
}

#[test]
fn verify_passes_clean_data_and_names_the_damage() {
    let f = built();
    let out = f.out();
    let o = expect_code_raw(inspect(&[out.to_str().expect("utf8"), "--verify"]));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no problems"));
    // Quiet: the exit code says it; nothing on stderr.
    let o = expect_code_raw(inspect(&[out.to_str().expect("utf8"), "--verify", "-q"]));
    assert!(
        o.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );

    // Truncated shard.
    let shard = out.join("shards/shard-00001.parquet");
    let bytes = std::fs::read(&shard).expect("shard");
    std::fs::write(&shard, &bytes[..bytes.len() - 100]).expect("truncate");
    let o = inspect(&[out.to_str().expect("utf8"), "--verify"]);
    expect_code(&o, 3);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("shard-00001.parquet") && err.contains("truncated or altered"),
        "{err}"
    );
    std::fs::write(&shard, &bytes).expect("restore");

    // One altered byte in the rejected file.
    let rej = out.join("rejected.parquet");
    let mut b = std::fs::read(&rej).expect("rejected");
    b[10] ^= 1;
    std::fs::write(&rej, &b).expect("alter");
    let o = inspect(&[out.to_str().expect("utf8"), "--verify", "--json"]);
    expect_code(&o, 3);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(j["ok"], false);
    assert!(
        j["problems"][0]["message"]
            .as_str()
            .expect("msg")
            .contains("sha256"),
        "{j}"
    );
}

#[test]
fn verify_names_the_row_of_a_bad_rotation_a_nan_and_a_duplicate_key() {
    let f = built();
    let mut rows = read_shards(&f.out());
    rows[1].pose[6 * 3 + 1] = 0.5; // spine1's first column is no longer a unit vector
    rows[2].camera[0] = f32::NAN;
    rows[3].key = rows[0].key.clone();
    let dir = f.path("bad");
    let mut w =
        dataset::ShardWriter::new(&dir, dataset::ShardConfig::default(), vec![]).expect("writer");
    for r in rows {
        w.push(r).expect("push");
    }
    w.finish().expect("finish");
    let shard = dir.join("shards/shard-00000.parquet");
    let o = inspect(&[shard.to_str().expect("utf8"), "--verify"]);
    expect_code(&o, 3);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("row 1") && err.contains("joint 3 (spine1)"),
        "{err}"
    );
    assert!(
        err.contains("row 2") && err.contains("camera[0] is NaN"),
        "{err}"
    );
    assert!(
        err.contains("row 3") && err.contains("more than once"),
        "{err}"
    );
    assert!(err.contains("3 problem(s)"), "{err}");
}

#[test]
fn rows_and_key_print_samples() {
    let f = built();
    let out = f.out();
    let o = expect_code_raw(inspect(&[
        out.to_str().expect("utf8"),
        "--rows",
        "2",
        "--json",
    ]));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect();
    assert_eq!(lines.len(), 2);
    assert_eq!(lines[0]["key"], "p0.png");
    assert_eq!(lines[0]["pose"].as_array().expect("pose").len(), 135);
    let o = expect_code_raw(inspect(&[
        out.to_str().expect("utf8"),
        "--key",
        "p4.png",
        "--json",
    ]));
    let row: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(row["image"], "p4.png");
    let o = inspect(&[out.to_str().expect("utf8"), "--key", "nope"]);
    expect_code(&o, 1);
}

fn expect_code_raw(o: std::process::Output) -> std::process::Output {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

#[test]
fn render_draws_the_box_keypoints_and_the_stick_figure_where_the_layout_says() {
    let f = built();
    let out = f.out();
    let png = f.path("render.png");
    expect_code_raw(inspect(&[
        out.to_str().expect("utf8"),
        "--render",
        "p2.png",
        "--out",
        png.to_str().expect("utf8"),
    ]));
    let img = decode_png(&png);
    let row = read_shards(&out)
        .into_iter()
        .find(|r| r.key == "p2.png")
        .expect("row");
    let lay = RenderLayout::new(row.width, row.height);
    assert_eq!((img.cols(), img.rows()), lay.size());
    // The box's left edge, halfway down.
    let (x1, y1) = lay.image_point(row.bbox[0], row.bbox[1]);
    let (_, y2) = lay.image_point(row.bbox[2], row.bbox[3]);
    assert_eq!(px(&img, x1, (y1 + y2) / 2), colors::BOX);
    // Away from the person: the image itself (grey background).
    let (gx, gy) = lay.image_point(20.0, 20.0);
    let g = px(&img, gx, gy);
    assert!(g.0.abs_diff(200) < 4 && g.2.abs_diff(200) < 4, "{g:?}");
    // A visible keypoint: the nose.
    let (nx, ny) = lay.image_point(row.keypoints[0], row.keypoints[1]);
    assert_eq!(px(&img, nx, ny), colors::KEYPOINT);
    // The stick figure: every joint of the forward kinematics drawn in both views.
    let joints = pose::skeleton::forward_kinematics(&row.pose).expect("valid pose");
    let root = joints[0];
    for side in [false, true] {
        for j in [0, 15, 20, 21] {
            let rel = [
                joints[j][0] - root[0],
                joints[j][1] - root[1],
                joints[j][2] - root[2],
            ];
            let (x, y) = lay.view_point(rel, side);
            assert_eq!(
                px(&img, x, y),
                colors::CENTER,
                "joint {j} (side view: {side})"
            );
        }
    }
    // An empty corner of the front view stays white.
    assert_eq!(
        px(&img, lay.image_width + 5, lay.header + lay.panel - 5),
        colors::BACKGROUND
    );
}

#[test]
fn plot_draws_bars_in_the_bins_that_hold_the_data() {
    let f = built();
    let out = f.out();
    let png = f.path("plot.png");
    expect_code_raw(inspect(&[
        out.to_str().expect("utf8"),
        "--plot",
        png.to_str().expect("utf8"),
    ]));
    let img = decode_png(&png);
    assert_eq!((img.cols(), img.rows()), PlotLayout::size());
    // Never onto the inspected data: its manifest keeps its bytes.
    let manifest = std::fs::read(out.join("manifest.json")).expect("read");
    let o = inspect(&[
        out.to_str().expect("utf8"),
        "--plot",
        out.join("manifest.json").to_str().expect("utf8"),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("outputs never land on inputs"));
    assert_eq!(
        std::fs::read(out.join("manifest.json")).expect("read"),
        manifest
    );
    let rows = read_shards(&out);
    let area = PlotLayout::bars(PlotLayout::panel(Panel::Score));
    let mut counts = [0u32; PlotLayout::BINS];
    for r in &rows {
        counts[((r.det_score as f64 * PlotLayout::BINS as f64) as usize)
            .min(PlotLayout::BINS - 1)] += 1;
    }
    let y = area.y + area.height - 2; // just above the baseline
    for (i, c) in counts.iter().enumerate() {
        let (x0, x1) = PlotLayout::bin_span(area, i, PlotLayout::BINS);
        let want = if *c > 0 {
            colors::BAR
        } else {
            colors::BACKGROUND
        };
        assert_eq!(
            px(&img, (x0 + x1) / 2, y),
            want,
            "score bin {i} holds {c} rows"
        );
    }
    // The tallest bin reaches the top of the bar area.
    let modal = counts
        .iter()
        .enumerate()
        .max_by_key(|(_, c)| **c)
        .map(|(i, _)| i)
        .expect("bins");
    let (x0, x1) = PlotLayout::bin_span(area, modal, PlotLayout::BINS);
    assert_eq!(px(&img, (x0 + x1) / 2, area.y + 1), colors::BAR);
    // Joint panels exist for all 22 joints: each has a baseline drawn.
    for j in 0..22 {
        let a = PlotLayout::bars(PlotLayout::panel(Panel::Joint(j)));
        assert_eq!(
            px(&img, a.x + a.width / 2, a.y + a.height),
            (0, 0, 0),
            "joint {j} baseline"
        );
    }
}

#[test]
fn shards_written_by_other_tools_are_read_by_meaning() {
    let f = built();
    let src = f.out().join("shards/shard-00000.parquet");
    let (fixed, loose) = rewrite_shard(&src, f.dir.path());
    // Same rows as tpp's own shard, whatever the Arrow types and column order.
    assert_eq!(
        dataset::read_shard(&fixed).expect("read by meaning"),
        dataset::read_shard(&src).expect("tpp's")
    );
    let o = inspect(&[fixed.to_str().expect("utf8"), "--verify"]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // Bad rows are named (file, row, key), not a crash or a refusal of the whole file.
    let o = inspect(&[loose.to_str().expect("utf8"), "--verify"]);
    assert_eq!(o.status.code(), Some(3));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("row 1 (key p1.png): `pose` has 100 values, expected 135"),
        "{err}"
    );
    assert!(err.contains("row 2 (key p2.png): `bbox` is null"), "{err}");
    assert_plain(&err);
    let rows = dataset::read_shard_rows(&loose).expect("rows");
    assert_eq!(rows.iter().filter(|r| r.is_ok()).count(), 2);
}
