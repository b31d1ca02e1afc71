//! End-to-end tests of `tpp build`: each builds its own fixture folder, runs the real binary with
//! the generated demo models, and checks what lands on disk.

use crate::common::*;
use dataset::Reason;

fn ok_person(f: &Fixture, name: &str) {
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 200, 100, 300, 400);
    f.image(name, &m);
}

#[test]
fn every_reason_code_is_produced_and_every_row_lands_exactly_once() {
    let f = Fixture::new();
    ok_person(&f, "ok.png");
    ok_person(&f, "sub/ok2.jpg");
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 40, 100, 160, 400);
    person(&mut m, 420, 90, 560, 420);
    f.image("two.png", &m);
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 40, 100, 160, 400);
    fill(&mut m, 420, 90, 560, 420, (0, 0, 102)); // redness 0.4: a crowd, not a person
    f.image("crowd.png", &m);
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 40, 100, 160, 400);
    fill(&mut m, 420, 90, 560, 420, (0, 0, 50)); // redness 0.2: ignored
    f.image("faint-second.png", &m);
    f.image("blank.png", &canvas(640, 480, GREY));
    let mut m = canvas(640, 480, GREY);
    fill(&mut m, 320, 160, 360, 260, RED);
    f.image("small.png", &m);
    let mut m = canvas(640, 480, GREY);
    fill(&mut m, 200, 100, 300, 400, (230, 0, 255)); // blue covers every keypoint
    f.image("hidden.png", &m);
    f.raw("garbage.jpg", b"this is not an image at all");
    f.raw("empty.png", b"");
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 200, 100, 300, 400);
    let mut jpg = Vec::new();
    {
        let mut buf = opencv::core::Vector::<u8>::new();
        opencv::imgcodecs::imencode(".jpg", &m, &mut buf, &opencv::core::Vector::new())
            .expect("enc");
        jpg.extend_from_slice(&buf.as_slice()[..buf.len() / 2]);
    }
    f.raw("truncated.jpg", &jpg);
    f.image("big.png", &canvas(3000, 2000, GREY));
    std::fs::write(f.path("outside.png"), b"x").expect("write");
    std::os::unix::fs::symlink(f.path("outside.png"), f.images.join("link.png")).expect("symlink");

    let rows: Vec<(Vec<&[u8]>, Option<Reason>)> = vec![
        (vec![b"ok.png", b"a person"], None),
        (vec![b"sub/ok2.jpg", b"a person in a jpeg"], None),
        (
            vec![b"two.png", b"two people"],
            Some(Reason::MultiplePersons),
        ),
        (
            vec![b"crowd.png", b"a person and a crowd"],
            Some(Reason::MultiplePersons),
        ),
        (vec![b"faint-second.png", b"a person and a shadow"], None),
        (vec![b"blank.png", b"nobody"], Some(Reason::NoPerson)),
        (
            vec![b"small.png", b"far away"],
            Some(Reason::PersonTooSmall),
        ),
        (
            vec![b"hidden.png", b"occluded"],
            Some(Reason::TooFewKeypoints),
        ),
        (vec![b"garbage.jpg", b"text"], Some(Reason::DecodeError)),
        (vec![b"empty.png", b"nothing"], Some(Reason::DecodeError)),
        (
            vec![b"truncated.jpg", b"half a file"],
            Some(Reason::DecodeError),
        ),
        (vec![b"big.png", b"huge"], Some(Reason::ImageTooLarge)),
        (vec![b"missing.png", b"gone"], Some(Reason::MissingImage)),
        (
            vec![b"../outside.png", b"escape"],
            Some(Reason::InvalidPath),
        ),
        (
            vec![b"/etc/hostname", b"absolute"],
            Some(Reason::InvalidPath),
        ),
        (vec![b"link.png", b"symlink out"], Some(Reason::InvalidPath)),
        (vec![b"ok.png", b"again"], Some(Reason::DuplicateKey)),
        (
            vec![b"faint-second.png", b" \t "],
            Some(Reason::DuplicateKey),
        ),
        (
            vec![b"sub/../blank.png", b"  \n "],
            Some(Reason::EmptyCaption),
        ),
        (
            vec![b"sub/./ok2.jpg", b"caf\xe9 latin-1"],
            Some(Reason::BadRow),
        ),
    ];
    let csv_rows: Vec<Vec<&[u8]>> = rows.iter().map(|r| r.0.clone()).collect();
    f.csv("image,caption", &csv_rows);
    let summary = expect_code(&f.build(&["--max-megapixels", "5"]), 0);
    assert_eq!(summary["rows_read"], rows.len() as u64);

    let accepted: Vec<String> = read_shards(&f.out()).into_iter().map(|r| r.image).collect();
    let want_accepted: Vec<String> = rows
        .iter()
        .filter(|r| r.1.is_none())
        .map(|r| String::from_utf8(r.0[0].to_vec()).expect("utf8"))
        .collect();
    assert_eq!(accepted, want_accepted);
    let rejected: Vec<(i64, Reason)> = read_rejected(&f.out())
        .into_iter()
        .map(|r| (r.row, r.reason))
        .collect();
    let want_rejected: Vec<(i64, Reason)> = rows
        .iter()
        .enumerate()
        .filter_map(|(i, r)| r.1.map(|why| (i as i64 + 1, why)))
        .collect();
    assert_eq!(rejected, want_rejected);
    let manifest = dataset::read_manifest(&f.out()).expect("manifest");
    assert_eq!(
        manifest.counts.accepted + manifest.counts.rejected,
        rows.len() as u64
    );
    assert_eq!(manifest.counts.rejected_by_reason["decode_error"], 3);
    // The rejected file keeps what a person needs to follow up.
    let bad = read_rejected(&f.out())
        .into_iter()
        .find(|r| r.reason == Reason::BadRow)
        .expect("bad row");
    assert!(
        bad.detail.contains("UTF-8") && bad.image == "sub/./ok2.jpg",
        "{bad:?}"
    );
    let big = read_rejected(&f.out())
        .into_iter()
        .find(|r| r.reason == Reason::ImageTooLarge)
        .expect("big");
    assert!(big.detail.contains("3000x2000"), "{big:?}");
}

#[test]
fn non_finite_model_output_is_a_rejected_row_not_a_crash() {
    let f = Fixture::new();
    ok_person(&f, "ok.png");
    f.csv("image,caption", &[vec![b"ok.png", b"a person"]]);
    let lifter = std::fs::read_to_string(demo("lifter.toml"))
        .expect("lifter manifest")
        .replace(
            "model = \"lifter.onnx\"",
            &format!("model = \"{}\"", demo("lifter_nan.onnx").display()),
        );
    std::fs::write(f.path("nan.toml"), lifter).expect("write");
    let summary = expect_code(
        &f.build(&["--lifter", f.path("nan.toml").to_str().expect("utf8")]),
        0,
    );
    assert_eq!(summary["accepted"], 0);
    let r = read_rejected(&f.out());
    assert_eq!(r.len(), 1);
    assert_eq!(r[0].reason, Reason::NonFinitePose);
}

#[test]
fn tricky_captions_round_trip_byte_exact() {
    let f = Fixture::new();
    let captions: Vec<&str> = vec![
        "commas, everywhere, really",
        "she said \"jump\", and he did",
        "line one\nline two\r\nline three",
        "ünïcödé — 日本語のキャプション 🤸",
        "  leading and trailing spaces  ",
        "\"\"",
        "tab\tinside",
    ];
    let names: Vec<String> = (0..captions.len()).map(|i| format!("p{i}.png")).collect();
    for n in &names {
        ok_person(&f, n);
    }
    // Custom column names, a key column, an extra column, and a BOM before the header.
    let keys: Vec<String> = (0..captions.len()).map(|i| format!("id-{i:03}")).collect();
    let rows: Vec<Vec<&[u8]>> = (0..captions.len())
        .map(|i| {
            vec![
                keys[i].as_bytes(),
                b"ignored, column",
                names[i].as_bytes(),
                captions[i].as_bytes(),
            ]
        })
        .collect();
    f.csv("\u{feff}id,url,path,text", &rows);
    let out = f.build(&[
        "--image-column",
        "path",
        "--caption-column",
        "text",
        "--key-column",
        "id",
    ]);
    expect_code(&out, 0);
    let got = read_shards(&f.out());
    assert_eq!(
        got.iter().map(|r| r.caption.as_str()).collect::<Vec<_>>(),
        captions
    );
    assert_eq!(got.iter().map(|r| r.key.as_str()).collect::<Vec<_>>(), keys);
}

#[test]
fn boxes_and_keypoints_map_back_through_the_letterbox() {
    let f = Fixture::new();
    // Landscape, downscaled by 2 with bands above and below.
    let mut m = canvas(1280, 960, GREY);
    person(&mut m, 500, 300, 700, 800);
    f.image("wide.png", &m);
    // Portrait, upscaled (640/500 = 1.28) with bands left and right.
    let mut m = canvas(400, 500, GREY);
    person(&mut m, 60, 40, 180, 400);
    f.image("tall.png", &m);
    f.csv(
        "image,caption",
        &[vec![b"wide.png", b"w"], vec![b"tall.png", b"t"]],
    );
    expect_code(&f.build(&[]), 0);
    let got = read_shards(&f.out());
    assert_eq!(got.len(), 2);
    let check = |r: &dataset::PoseRecord, want: [f32; 4], size: (i32, i32), tol: f32| {
        assert_eq!((r.width, r.height), size);
        for (g, w) in r.bbox.iter().zip(want) {
            assert!(
                (g - w).abs() <= tol,
                "{}: bbox {:?} vs {want:?}",
                r.image,
                r.bbox
            );
        }
        // The demo detector puts the nose at (0.5, 0.08) of the box.
        let (bw, bh) = (want[2] - want[0], want[3] - want[1]);
        let nose = (want[0] + 0.5 * bw, want[1] + 0.08 * bh);
        assert!(
            (r.keypoints[0] - nose.0).abs() <= tol && (r.keypoints[1] - nose.1).abs() <= tol,
            "{:?}",
            &r.keypoints[..3]
        );
        // Scored 1 - blue: the person's upper half has blue 40.
        assert!(
            (r.keypoints[2] - (1.0 - 40.0 / 255.0)).abs() < 0.02,
            "{}",
            r.keypoints[2]
        );
    };
    // One 4-px cell of the demo model is 8 px at scale 0.5 and ~3 px at 1.28.
    check(&got[0], [500.0, 300.0, 700.0, 800.0], (1280, 960), 8.0);
    check(&got[1], [60.0, 40.0, 180.0, 400.0], (400, 500), 3.2);
}

#[test]
fn colour_order_follows_the_manifest() {
    let f = Fixture::new();
    let mut m = canvas(640, 480, GREY);
    fill(&mut m, 200, 100, 300, 400, BLUE);
    f.image("blue.png", &m);
    ok_person(&f, "red.png");
    f.csv(
        "image,caption",
        &[vec![b"blue.png", b"b"], vec![b"red.png", b"r"]],
    );
    expect_code(&f.build(&[]), 0);
    assert_eq!(
        read_shards(&f.out())
            .iter()
            .map(|r| r.image.as_str())
            .collect::<Vec<_>>(),
        ["red.png"]
    );
    // The same model declared as BGR sees blue as red.
    let bgr = std::fs::read_to_string(demo("detector.toml"))
        .expect("manifest")
        .replace("color = \"rgb\"", "color = \"bgr\"")
        .replace(
            "model = \"detector.onnx\"",
            &format!("model = \"{}\"", demo("detector.onnx").display()),
        );
    std::fs::write(f.path("bgr.toml"), bgr).expect("write");
    expect_code(
        &f.build(&[
            "--overwrite",
            "--detector",
            f.path("bgr.toml").to_str().expect("utf8"),
        ]),
        0,
    );
    assert_eq!(
        read_shards(&f.out())
            .iter()
            .map(|r| r.image.as_str())
            .collect::<Vec<_>>(),
        ["blue.png"]
    );
}

#[test]
fn exif_orientation_is_applied_before_detection() {
    let f = Fixture::new();
    // Stored landscape 640x480; orientation 6 means "rotate 90° clockwise to display".
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 100, 150, 200, 400);
    f.raw("rotated.jpg", &jpeg_with_orientation(&m, 6));
    f.csv("image,caption", &[vec![b"rotated.jpg", b"r"]]);
    expect_code(&f.build(&[]), 0);
    let got = read_shards(&f.out());
    assert_eq!(got.len(), 1);
    let r = &got[0];
    assert_eq!((r.width, r.height), (480, 640));
    // Clockwise: (x, y) -> (H - y, x), so x in [100, 200], y in [150, 400] -> x' in [80, 330], y' in [100, 200].
    for (g, w) in r.bbox.iter().zip([80.0, 100.0, 330.0, 200.0]) {
        assert!((g - w).abs() <= 4.0, "{:?}", r.bbox);
    }
}

#[test]
fn every_supported_format_goes_through_the_pipeline() {
    use opencv::core::{self as cv, Mat};
    use opencv::prelude::*;
    let f = Fixture::new();
    let mut base = canvas(640, 480, GREY);
    person(&mut base, 200, 100, 300, 400);
    for ext in ["jpg", "png", "webp", "bmp", "tiff"] {
        f.image(&format!("p.{ext}"), &base);
    }
    let mut deep = Mat::default();
    base.convert_to(&mut deep, cv::CV_16UC3, 257.0, 0.0)
        .expect("16-bit");
    f.image("p16.png", &deep);
    let mut rgba = Mat::default();
    opencv::imgproc::cvt_color(&base, &mut rgba, opencv::imgproc::COLOR_BGR2BGRA, 0)
        .expect("alpha");
    f.image("alpha.png", &rgba);
    let names = [
        "p.jpg",
        "p.png",
        "p.webp",
        "p.bmp",
        "p.tiff",
        "p16.png",
        "alpha.png",
    ];
    let rows: Vec<Vec<&[u8]>> = names
        .iter()
        .map(|n| vec![n.as_bytes(), b"a person"])
        .collect();
    f.csv("image,caption", &rows);
    let s = expect_code(&f.build(&[]), 0);
    assert_eq!(s["accepted"], names.len() as u64, "{s}");
    let got = read_shards(&f.out());
    // Lossless formats give the very same pose; JPEG and WebP come close.
    let reference = &got[1].pose;
    for r in &got {
        let diff = r
            .pose
            .iter()
            .zip(reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let tol = if r.image.ends_with("jpg") || r.image.ends_with("webp") {
            0.05
        } else {
            1e-6
        };
        assert!(diff <= tol, "{}: pose differs by {diff}", r.image);
    }
}

#[test]
fn a_model_that_disagrees_with_its_manifest_is_refused_before_any_image_is_read() {
    let f = Fixture::new();
    ok_person(&f, "ok.png");
    f.csv("image,caption", &[vec![b"ok.png", b"a person"]]);
    let wrong = std::fs::read_to_string(demo("detector.toml"))
        .expect("manifest")
        .replace("width = 640", "width = 320")
        .replace("height = 640", "height = 320")
        .replace(
            "model = \"detector.onnx\"",
            &format!("model = \"{}\"", demo("detector.onnx").display()),
        );
    std::fs::write(f.path("wrong.toml"), wrong).expect("write");
    let out = f.build(&["--detector", f.path("wrong.toml").to_str().expect("utf8")]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("`images`")
            && err.contains("[batch, 3, 320, 320]")
            && err.contains("[?, 3, 640, 640]"),
        "{err}"
    );
    assert!(!f.out().join("manifest.json").exists() && !f.out().join("shards").exists());

    let lifter = std::fs::read_to_string(demo("lifter.toml"))
        .expect("manifest")
        .replace("body_model = \"smpl\"", "body_model = \"smplx\"")
        .replace(
            "model = \"lifter.onnx\"",
            &format!("model = \"{}\"", demo("lifter.onnx").display()),
        );
    std::fs::write(f.path("smplx.toml"), lifter).expect("write");
    let out = f.build(&["--lifter", f.path("smplx.toml").to_str().expect("utf8")]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("`body_pose`")
            && err.contains("[batch, 21, 3, 3]")
            && err.contains("[?, 23, 3, 3]"),
        "{err}"
    );
}

#[test]
fn shards_are_cut_in_csv_order_and_identical_whatever_the_batching() {
    let f = Fixture::new();
    let mut rows_owned = Vec::new();
    for i in 0..23 {
        let mut m = canvas(640, 480, GREY);
        // Vary the person so every pose differs.
        person(&mut m, 100 + 10 * i, 80 + 5 * i, 220 + 12 * i, 400);
        let name = format!("img-{i:02}.png");
        f.image(&name, &m);
        rows_owned.push((name, format!("caption {i}")));
        if i % 5 == 0 {
            rows_owned.push((format!("missing-{i}.png"), "gone".into()));
        }
    }
    let rows: Vec<Vec<&[u8]>> = rows_owned
        .iter()
        .map(|(a, b)| vec![a.as_bytes(), b.as_bytes()])
        .collect();
    f.csv("image,caption", &rows);
    expect_code(
        &f.build(&["--shard-rows", "10", "--batch-size", "1", "--threads", "1"]),
        0,
    );
    let a = dataset::read_manifest(&f.out()).expect("manifest");
    assert_eq!(
        a.shards.iter().map(|s| s.rows).collect::<Vec<_>>(),
        [10, 10, 3]
    );
    let keys: Vec<String> = read_shards(&f.out()).into_iter().map(|r| r.key).collect();
    let want: Vec<String> = (0..23).map(|i| format!("img-{i:02}.png")).collect();
    assert_eq!(keys, want);
    expect_code(
        &f.build(&[
            "--shard-rows",
            "10",
            "--batch-size",
            "7",
            "--threads",
            "2",
            "--overwrite",
        ]),
        0,
    );
    let b = dataset::read_manifest(&f.out()).expect("manifest");
    assert_eq!(
        a.shards, b.shards,
        "same inputs must give the same shard bytes"
    );
    assert_eq!(a.rejected.sha256, b.rejected.sha256);
    assert_eq!(b.run["detector_sessions"], 2, "one session per thread");
    // Three detector sessions on two workers, runs of 2 images (the last one short): which
    // session ran an image changes nothing.
    expect_code(
        &f.build(&[
            "--shard-rows",
            "10",
            "--batch-size",
            "2",
            "--detector-sessions",
            "3",
            "--threads",
            "2",
            "--overwrite",
        ]),
        0,
    );
    let c = dataset::read_manifest(&f.out()).expect("manifest");
    assert_eq!(c.run["detector_sessions"], 3);
    assert_eq!(c.run["batch_size"], 2);
    assert_eq!(a.shards, c.shards, "sessions must not change the shards");
    assert_eq!(a.rejected.sha256, c.rejected.sha256);
}

#[test]
fn shards_match_an_independent_python_reference() {
    let f = Fixture::new();
    let mut rows_owned = Vec::new();
    let sizes = [(640, 480), (480, 640), (1280, 960), (640, 640)];
    for (i, (w, h)) in sizes.iter().enumerate() {
        let mut m = canvas(*w, *h, GREY);
        let (x1, y1) = (w / 4 + 8 * i as i32, h / 6);
        person(&mut m, x1, y1, x1 + w / 4, y1 + h / 2);
        // Structure inside the person for the lifter to see.
        fill(
            &mut m,
            x1 + 4,
            y1 + 4,
            x1 + w / 8,
            y1 + h / 8,
            (90, 200, 255),
        );
        let name = format!("ref-{i}.png");
        f.image(&name, &m);
        rows_owned.push(name);
    }
    let rows: Vec<Vec<&[u8]>> = rows_owned
        .iter()
        .map(|n| vec![n.as_bytes(), b"a person"])
        .collect();
    f.csv("image,caption", &rows);
    for lifter in ["lifter.toml", "lifter-axis-angle.toml"] {
        let lifter = demo(lifter);
        let out = f.build(&["--overwrite", "--lifter", lifter.to_str().expect("utf8")]);
        let s = expect_code(&out, 0);
        assert_eq!(s["accepted"], sizes.len() as u64, "{s}");
        let oracle = std::process::Command::new(python())
            .arg(root().join("tests/oracle.py"))
            .arg(f.out())
            .arg(&f.images)
            .arg(demo("detector.toml"))
            .arg(&lifter)
            .output_bounded()
            .expect("run the Python oracle (scripts/setup.sh installs it)");
        assert!(
            oracle.status.success(),
            "oracle failed for {}:\n{}\n{}",
            lifter.display(),
            String::from_utf8_lossy(&oracle.stdout),
            String::from_utf8_lossy(&oracle.stderr)
        );
    }
}

#[test]
fn user_errors_exit_1_with_a_message_naming_the_problem() {
    let f = Fixture::new();
    ok_person(&f, "ok.png");
    f.csv("picture,caption", &[vec![b"ok.png", b"a person"]]);
    let out = f.build(&[]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no column `image`") && err.contains("captions.csv"),
        "{err}"
    );
    f.csv("image,caption", &[vec![b"ok.png", b"a person"]]);
    let out = f.build(&["--ort-lib", "/nonexistent/libonnxruntime.so"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/nonexistent/libonnxruntime.so") && err.contains("hint:"),
        "{err}"
    );
    let (det, lift) = (demo("detector.toml"), demo("lifter.toml"));
    let out = tpp(&[
        "build",
        "--detector",
        det.to_str().expect("utf8"),
        "--lifter",
        lift.to_str().expect("utf8"),
        "--images",
        "/nonexistent",
        "--captions",
        "x.csv",
        "--out",
        "o",
    ]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent"));
}

#[test]
fn a_build_with_the_demo_models_cannot_be_mistaken_for_a_real_one() {
    let f = Fixture::new();
    ok_person(&f, "ok.png");
    f.csv("image,caption", &[vec![b"ok.png", b"a person"]]);
    // No default models: a forgotten flag is an error that says how to ask for the demo ones.
    let o = tpp(&[
        "build",
        "--images",
        f.images.to_str().expect("utf8"),
        "--captions",
        f.path("captions.csv").to_str().expect("utf8"),
        "--out",
        f.out().to_str().expect("utf8"),
    ]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("needs --detector and --lifter")
            && err.contains("manifests/demo/detector.toml"),
        "{err}"
    );
    // With nothing at all: one error lists every missing flag, the models' hint included.
    let o = tpp(&["build"]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    for flag in ["--images", "--captions", "--out", "--detector", "--lifter"] {
        assert!(err.contains(&format!("{flag} <")), "{flag}: {err}");
    }
    assert!(err.contains("manifests/demo/lifter.toml"), "{err}");
    // Only the models missing the hint: a missing --out alone gets none.
    let o = tpp(&[
        "build",
        "--images",
        "i",
        "--captions",
        "c",
        "--detector",
        "d",
        "--lifter",
        "l",
    ]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--out <OUT>") && !err.contains("hint:"),
        "{err}"
    );
    assert!(!f.out().exists());
    // With them: said at the start and in the summary, recorded, and repeated by inspect.
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"));
    cmd.args(["build", "--images"])
        .arg(&f.images)
        .arg("--captions")
        .arg(f.path("captions.csv"))
        .arg("--out")
        .arg(f.out());
    demo_models(&mut cmd, &[]);
    let o = cmd.output_bounded().expect("run tpp");
    assert_eq!(o.status.code(), Some(0));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.matches("synthetic demo models").count(), 2, "{err}");
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(f.out().join("manifest.json")).expect("manifest"),
    )
    .expect("json");
    assert_eq!(m["demo_models"], true);
    let o = tpp(&["inspect", f.out().to_str().expect("utf8")]);
    assert!(
        String::from_utf8_lossy(&o.stdout)
            .contains("WARNING: built with the synthetic demo models")
    );
    let s = expect_code(
        &tpp(&["inspect", f.out().to_str().expect("utf8"), "--json"]),
        0,
    );
    assert_eq!(s["demo_models"], true);
    // A real model (a copy of the demo manifest without the mark) is not flagged.
    let unmarked = |name: &str, model: &str| {
        let toml = std::fs::read_to_string(demo(name))
            .expect("manifest")
            .lines()
            .filter(|l| !l.starts_with("synthetic"))
            .collect::<Vec<_>>()
            .join("\n")
            .replace(
                &format!("model = \"{model}\""),
                &format!("model = \"{}\"", demo(model).display()),
            );
        let path = f.path(name);
        std::fs::write(&path, toml).expect("write");
        path
    };
    let det = unmarked("detector.toml", "detector.onnx");
    let lif = unmarked("lifter.toml", "lifter.onnx");
    let out = f.path("real");
    let o = f
        .command(
            &out,
            &[
                "--detector",
                det.to_str().expect("utf8"),
                "--lifter",
                lif.to_str().expect("utf8"),
                "--json",
            ],
        )
        .output_bounded()
        .expect("run");
    let s = expect_code(&o, 0);
    assert_eq!(s["demo_models"], false);
}

/// The dominant-person rule on generated images: a person with a small second figure (2.5 % of
/// the person's box area: a spectator) is kept, one with a figure of 13 % is not, and with
/// `--min-other-area 0` (every detection counts) the spectator image is turned down too — so
/// the small figure is detected at all.
#[test]
fn a_small_second_figure_does_not_reject_the_person_and_a_large_one_does() {
    let f = Fixture::new();
    let draw = |name: &str, w: i32, h: i32| {
        let mut m = canvas(640, 480, GREY);
        person(&mut m, 100, 40, 260, 440); // 160 × 400 = 64 000 px²
        fill(&mut m, 460, 100, 460 + w, 100 + h, RED);
        f.image(name, &m);
    };
    draw("spectator.png", 40, 40); // 1 600 px²: 2.5 %
    draw("companion.png", 80, 104); // 8 320 px²: 13 %
    f.csv(
        "image,caption",
        &[
            vec![b"spectator.png", b"a footballer"],
            vec![b"companion.png", b"two people"],
        ],
    );
    expect_code(&f.build(&[]), 0);
    let kept: Vec<String> = read_shards(&f.out()).into_iter().map(|r| r.image).collect();
    assert_eq!(kept, vec!["spectator.png".to_string()]);
    let rejected = read_rejected(&f.out());
    assert_eq!(rejected.len(), 1);
    assert_eq!(rejected[0].reason, Reason::MultiplePersons);
    assert!(
        rejected[0]
            .detail
            .contains("of the person's box area (largest 1"),
        "{}",
        rejected[0].detail
    );
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(f.out().join("manifest.json")).expect("manifest"),
    )
    .expect("json");
    let recorded = manifest.to_string();
    assert!(recorded.contains("\"min_other_area\":0.1"), "{recorded}");
    // Every detection counting: the spectator is detected, and now rejects its image.
    expect_code(&f.build(&["--overwrite", "--min-other-area", "0"]), 0);
    assert!(read_shards(&f.out()).is_empty());
    assert_eq!(read_rejected(&f.out()).len(), 2);
}

#[test]
fn jpegs_decode_at_the_scale_the_models_need_with_full_resolution_coordinates() {
    let f = Fixture::new();
    let jpeg = |m: &opencv::core::Mat| {
        let mut buf = opencv::core::Vector::<u8>::new();
        opencv::imgcodecs::imencode(".jpg", m, &mut buf, &opencv::core::Vector::new())
            .expect("encode");
        buf.as_slice().to_vec()
    };
    // 1280 × 960: the 640 letterbox halves it, so it decodes at 1/2. A tall person's crop
    // (1.2 × 800 px) still has the lifter's 224 px there; a small one's (1.2 × 170 px) does
    // not, and is cut from a second, full decode.
    let mut tall = canvas(1280, 960, GREY);
    person(&mut tall, 400, 100, 700, 900);
    f.raw("tall.jpg", &jpeg(&tall));
    let mut small = canvas(1280, 960, GREY);
    person(&mut small, 600, 400, 690, 570);
    f.raw("small.jpg", &jpeg(&small));
    // Stored landscape, shown portrait (EXIF orientation 6), decoded reduced and rotated.
    f.raw("rotated.jpg", &jpeg_with_orientation(&tall, 6));
    // 2600 × 1950 decodes at 1/4.
    let mut large = canvas(2600, 1950, GREY);
    person(&mut large, 900, 300, 1500, 1800);
    f.raw("large.jpg", &jpeg(&large));
    // A PNG is never decoded reduced.
    f.image("tall.png", &tall);
    let names = [
        "tall.jpg",
        "small.jpg",
        "rotated.jpg",
        "large.jpg",
        "tall.png",
    ];
    let rows: Vec<Vec<&[u8]>> = names
        .iter()
        .map(|n| vec![n.as_bytes(), b"a person"])
        .collect();
    f.csv("image,caption", &rows);
    let reduced = f.path("reduced");
    let full = f.path("full");
    for (out, extra) in [
        (&reduced, vec!["--json"]),
        (&full, vec!["--json", "--decode", "full"]),
    ] {
        let mut cmd = f.command(out, &extra);
        let s = expect_code(&cmd.output_bounded().expect("build"), 0);
        assert_eq!(s["accepted"], names.len() as u64, "{s}");
        let manifest: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("manifest.json")).expect("manifest"),
        )
        .expect("json");
        let want = if extra.len() == 1 { "reduced" } else { "full" };
        assert_eq!(
            manifest["config"]["decode"], want,
            "the manifest records the policy: {}",
            manifest["config"]
        );
    }
    let by_image =
        |out: &std::path::Path| -> std::collections::BTreeMap<String, dataset::PoseRecord> {
            read_shards(out)
                .into_iter()
                .map(|r| (r.image.clone(), r))
                .collect()
        };
    let (r, fu) = (by_image(&reduced), by_image(&full));
    for name in names {
        let (a, b) = (&r[name], &fu[name]);
        // Full-resolution sizes and coordinates whatever the decode.
        assert_eq!((a.width, a.height), (b.width, b.height), "{name}");
        let s = match name {
            "large.jpg" => 4.0,
            n if n.ends_with(".jpg") => 2.0,
            _ => 1.0,
        };
        // The demo detector finds the red box to its 32-px anchor cell in the letterbox,
        // which is s full-resolution pixels per letterbox pixel at both decodes; the two
        // decodes' pixels differ by JPEG rounding: boxes agree to about one reduced pixel.
        for (x, y) in a.bbox.iter().zip(&b.bbox) {
            assert!(
                (x - y).abs() <= 2.0 * s,
                "{name}: {:?} vs {:?}",
                a.bbox,
                b.bbox
            );
        }
        for (x, y) in a.keypoints.iter().zip(&b.keypoints) {
            assert!((x - y).abs() <= 2.0 * s + 0.05, "{name}: keypoints");
        }
        // The crop's pixels differ (cut from a reduced decode, or not): the demo lifter, which
        // regresses from colour statistics, moves by 0.004–0.05 here (measured); a crop cut
        // at the wrong place would move it by far more.
        for (x, y) in a.pose.iter().zip(&b.pose) {
            assert!((x - y).abs() < 0.1, "{name}: pose {x} vs {y}");
        }
        if name == "tall.png" || name == "small.jpg" {
            // A PNG decodes fully under either policy; the small person's crop comes from a
            // second, full decode: the very pixels of a full build.
            assert_eq!(a.pose, b.pose, "{name}");
        }
    }
    assert_eq!(
        (r["rotated.jpg"].width, r["rotated.jpg"].height),
        (960, 1280)
    );
    assert_eq!((r["large.jpg"].width, r["large.jpg"].height), (2600, 1950));
    // Resuming with the other policy is refused by name.
    let mut cmd = f.command(&reduced, &["--decode", "full"]);
    let out = cmd.output_bounded().expect("build");
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("decode"), "{err}");
}

#[test]
fn device_cuda_without_a_gpu_stops_before_any_image_is_read() {
    let f = Fixture::new();
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 100, 100, 300, 400);
    f.image("p.png", &m);
    f.csv("image,caption", &[vec![b"p.png", b"a person"]]);
    // This machine's ONNX Runtime is the CPU wheel: no CUDA provider.
    let out = f.build(&["--device", "cuda"]);
    expect_code(&out, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no CUDA execution provider") && err.contains("onnxruntime-gpu"),
        "{err}"
    );
    assert!(
        !f.out().exists(),
        "a build that cannot start wrote {}",
        f.out().display()
    );
    let out = f.build(&["--device", "gpu"]);
    expect_code(&out, 1);
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected cpu, cuda or cuda:N"));
}

#[test]
fn the_binary_links_no_opencv_image_codec() {
    // Decoding is TurboJPEG's and the image crate's: OpenCV's imgcodecs would bring ~120
    // libraries (GDAL, GDCM, ...) into every start of every command.
    let out = std::process::Command::new("ldd")
        .arg(env!("CARGO_BIN_EXE_tpp"))
        .output()
        .expect("run ldd");
    assert!(out.status.success(), "ldd failed");
    let libs = String::from_utf8_lossy(&out.stdout);
    assert!(libs.contains("libturbojpeg"), "{libs}");
    assert!(libs.contains("libopencv_imgproc"), "{libs}");
    assert!(!libs.contains("libopencv_imgcodecs"), "{libs}");
}
