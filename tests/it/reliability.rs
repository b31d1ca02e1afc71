//! End-to-end tests of what a build must never do, whatever it is given: delete or replace
//! files it did not write, write among its input images, decode past its limit, read outside
//! its images folder, hang on a pipe, or accept a setting that makes its output unusable.

use std::path::Path;

use crate::common::*;

fn ok_person(f: &Fixture, name: &str) {
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 200, 100, 300, 400);
    f.image(name, &m);
}

/// A fixture with two good rows.
fn two_rows() -> Fixture {
    let f = Fixture::new();
    ok_person(&f, "a.png");
    ok_person(&f, "b.png");
    f.csv(
        "image,caption",
        &[vec![b"a.png", b"a person"], vec![b"b.png", b"another"]],
    );
    f
}

/// The command's stderr, checked for Rust debug formatting on the way.
fn stderr(out: &std::process::Output) -> String {
    let s = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_plain(&s);
    s
}

fn build_into(f: &Fixture, out: &Path, extra: &[&str]) -> std::process::Output {
    f.command(out, extra).output_bounded().expect("run tpp")
}

#[test]
fn a_non_empty_folder_that_is_not_a_build_is_refused_and_left_as_it_was() {
    let f = two_rows();
    let out = f.out();
    std::fs::create_dir_all(out.join("shards")).expect("mkdir");
    std::fs::write(out.join("shards/mine.parquet"), b"my data").expect("write");
    std::fs::write(out.join("shards/shard-00000.parquet"), b"also mine").expect("write");
    std::fs::write(out.join("rejected.parquet"), b"my rejects").expect("write");
    for extra in [&[][..], &["--overwrite"][..]] {
        let r = build_into(&f, &out, extra);
        assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
        assert!(
            stderr(&r).contains("not empty and is not a tpp build"),
            "{}",
            stderr(&r)
        );
    }
    // Told to write beside them, it still refuses to take a name that is in use.
    let r = build_into(&f, &out, &["--allow-non-empty"]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(stderr(&r).contains("is not tpp's"), "{}", stderr(&r));
    assert_eq!(
        std::fs::read(out.join("shards/mine.parquet")).expect("kept"),
        b"my data"
    );
    assert_eq!(
        std::fs::read(out.join("shards/shard-00000.parquet")).expect("kept"),
        b"also mine"
    );
    assert_eq!(
        std::fs::read(out.join("rejected.parquet")).expect("kept"),
        b"my rejects"
    );
    assert!(!out.join(".tpp").exists(), "nothing of tpp's was created");
}

#[test]
fn beside_other_files_a_build_and_its_overwrite_touch_only_their_own() {
    let f = two_rows();
    let out = f.out();
    std::fs::create_dir_all(&out).expect("mkdir");
    std::fs::write(out.join("notes.txt"), b"keep me").expect("write");
    let r = build_into(&f, &out, &["--allow-non-empty", "--shard-rows", "1"]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    assert_eq!(read_shards(&out).len(), 2);
    // The user then keeps a file of their own in shards/: neither an overwrite nor a resumed
    // build of other settings may remove it.
    std::fs::write(out.join("shards/notes.parquet"), b"mine").expect("write");
    let r = build_into(&f, &out, &["--overwrite", "--shard-rows", "2"]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    assert_eq!(
        std::fs::read(out.join("notes.txt")).expect("kept"),
        b"keep me"
    );
    assert_eq!(
        std::fs::read(out.join("shards/notes.parquet")).expect("kept"),
        b"mine"
    );
    assert!(
        !out.join("shards/shard-00001.parquet").exists(),
        "the old build's second shard was removed"
    );
    assert_eq!(read_shards(&out).len(), 2);
}

#[test]
fn a_builds_own_names_as_links_or_fifos_are_refused_before_anything_is_removed() {
    let f = two_rows();
    let theirs = f.path("theirs");
    let r = build_into(&f, &theirs, &["--shard-rows", "1"]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    let their_shard = std::fs::read(theirs.join("shards/shard-00000.parquet")).expect("read");
    let out = f.out();
    let r = build_into(&f, &out, &["--shard-rows", "1"]);
    assert_eq!(r.status.code(), Some(0), "{}", stderr(&r));
    // `shards` swapped for a link to another build's: an overwrite would remove and replace
    // their shards by number. Refused, theirs untouched.
    std::fs::remove_dir_all(out.join("shards")).expect("rm");
    std::os::unix::fs::symlink(theirs.join("shards"), out.join("shards")).expect("ln");
    let r = build_into(&f, &out, &["--overwrite", "--shard-rows", "2"]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(
        stderr(&r).contains("shards") && stderr(&r).contains("symbolic link"),
        "{}",
        stderr(&r)
    );
    assert_eq!(
        std::fs::read(theirs.join("shards/shard-00000.parquet")).expect("theirs stays"),
        their_shard
    );
    assert!(theirs.join("shards/shard-00001.parquet").is_file());
    // A FIFO as the state folder's lock: refused at once, never waited on.
    std::fs::remove_file(out.join("shards")).expect("rm");
    std::fs::create_dir_all(out.join(".tpp")).expect("mkdir");
    std::fs::remove_file(out.join(".tpp/lock")).ok();
    let made = std::process::Command::new("mkfifo")
        .arg(out.join(".tpp/lock"))
        .status();
    assert!(made.expect("mkfifo").success());
    let r = build_into(&f, &out, &["--overwrite"]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(stderr(&r).contains("FIFO"), "{}", stderr(&r));
}

#[test]
fn an_output_folder_overlapping_the_images_is_refused_before_anything_is_written() {
    let f = two_rows();
    let inside = f.images.join("out");
    let above = f.dir.path().to_path_buf();
    for out in [f.images.clone(), inside.clone(), above] {
        let r = build_into(&f, &out, &["--allow-non-empty", "--overwrite"]);
        assert_eq!(
            r.status.code(),
            Some(1),
            "{}: {}",
            out.display(),
            stderr(&r)
        );
        assert!(stderr(&r).contains("overlap"), "{}", stderr(&r));
    }
    // Through a symlink too.
    let link = f.path("link-to-images");
    std::os::unix::fs::symlink(&f.images, &link).expect("symlink");
    let r = build_into(&f, &link.join("new"), &[]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(f.images.join("a.png").is_file() && f.images.join("b.png").is_file());
    assert!(!inside.exists() && !f.images.join(".tpp").exists());
    // Through `..` after a folder that does not exist yet: `missing/../images/out`.
    let name = f.images.file_name().expect("images folder name");
    let sneaky = f.path("missing").join("..").join(name).join("out");
    let r = build_into(&f, &sneaky, &[]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(stderr(&r).contains("overlap"), "{}", stderr(&r));
    assert!(!inside.exists() && !f.path("missing").exists());
}

#[test]
fn an_output_path_that_is_a_file_is_a_user_error() {
    let f = two_rows();
    let file = f.path("a-file");
    std::fs::write(&file, b"x").expect("write");
    let r = build_into(&f, &file, &[]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(stderr(&r).contains("is a file"), "{}", stderr(&r));
    assert_eq!(std::fs::read(&file).expect("kept"), b"x");
}

#[test]
fn the_pixel_limit_holds_for_what_the_decoder_decodes_and_bytes_are_bounded() {
    let f = Fixture::new();
    f.raw("liar.jpg", &misleading_jpeg(8000, 8000));
    // A real 640×480 picture followed by far more bytes than such an image can need.
    let mut m = canvas(640, 480, GREY);
    person(&mut m, 200, 100, 300, 400);
    let mut buf = opencv::core::Vector::<u8>::new();
    opencv::imgcodecs::imencode(".png", &m, &mut buf, &opencv::core::Vector::new()).expect("enc");
    let mut padded = buf.as_slice().to_vec();
    padded.resize(padded.len() + (24 << 20), 0);
    f.raw("padded.png", &padded);
    ok_person(&f, "fine.png");
    f.csv(
        "image,caption",
        &[
            vec![b"liar.jpg", b"looks 1x1"],
            vec![b"padded.png", b"24 MB of padding"],
            vec![b"fine.png", b"a person"],
        ],
    );
    let s = expect_code(&f.build(&["--max-megapixels", "1"]), 0);
    assert_eq!(s["accepted"], 1, "{s}");
    let rejected = read_rejected(&f.out());
    let liar = rejected
        .iter()
        .find(|r| r.image == "liar.jpg")
        .expect("liar rejected");
    assert_eq!(
        liar.reason,
        dataset::Reason::ImageTooLarge,
        "{}",
        liar.detail
    );
    // Refused by OpenCV's own cap, before it allocated 8000×8000 (not after, by our check).
    assert!(liar.detail.contains("decoder found"), "{}", liar.detail);
    let padded = rejected
        .iter()
        .find(|r| r.image == "padded.png")
        .expect("padded");
    assert_eq!(
        padded.reason,
        dataset::Reason::ImageTooLarge,
        "{}",
        padded.detail
    );
    assert!(
        padded.detail.contains("more than a 640x480 image needs"),
        "{}",
        padded.detail
    );
}

/// Writes one shard holding `rows` of a built fixture with their image paths replaced.
fn shard_with_images(f: &Fixture, images: &[&str]) -> std::path::PathBuf {
    let base = read_shards(&f.out()).remove(0);
    let rows: Vec<dataset::PoseRecord> = images
        .iter()
        .map(|img| dataset::PoseRecord {
            key: format!("k-{img}"),
            image: img.to_string(),
            ..base.clone()
        })
        .collect();
    let bytes = dataset::encode_shard(&rows, 3, &[]).expect("encode");
    let path = f.path("crafted.parquet");
    std::fs::write(&path, bytes).expect("write");
    path
}

#[test]
fn inspect_render_applies_the_build_s_path_rules_and_limits() {
    let f = two_rows();
    expect_code(&f.build(&[]), 0);
    std::fs::write(f.path("secret.png"), b"x").expect("write");
    std::os::unix::fs::symlink("/dev/zero", f.images.join("zero.png")).expect("symlink");
    let fifo = f.images.join("fifo.png");
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .expect("mkfifo")
            .success()
    );
    f.raw("liar.jpg", &misleading_jpeg(8000, 8000));
    let shard = shard_with_images(
        &f,
        &[
            "../secret.png",
            "/etc/passwd",
            "zero.png",
            "fifo.png",
            "liar.jpg",
            "a.png",
        ],
    );
    let render = |img: &str| {
        tpp(&[
            "inspect",
            shard.to_str().expect("utf8"),
            "--render",
            &format!("k-{img}"),
            "--images",
            f.images.to_str().expect("utf8"),
            "--max-megapixels",
            "1",
            "--out",
            f.path("r.png").to_str().expect("utf8"),
        ])
    };
    for (img, why) in [
        ("../secret.png", "escapes the images folder"),
        ("/etc/passwd", "absolute path"),
        ("zero.png", "outside the images folder"),
        ("fifo.png", "not a regular file"),
        ("liar.jpg", "decoder found"),
    ] {
        let o = render(img);
        assert_eq!(o.status.code(), Some(1), "{img}: {}", stderr(&o));
        assert!(stderr(&o).contains(why), "{img}: {}", stderr(&o));
    }
    let o = render("a.png");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

#[test]
fn captions_from_a_pipe_are_refused_not_half_read() {
    let f = two_rows();
    let csv = std::fs::read(f.path("captions.csv")).expect("csv");
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"));
    cmd.args(["build", "-q", "--captions", "/dev/stdin", "--images"])
        .arg(&f.images)
        .args(["--detector", demo("detector.toml").to_str().expect("utf8")])
        .args(["--lifter", demo("lifter.toml").to_str().expect("utf8")])
        .arg("--out")
        .arg(f.out())
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    let mut child = cmd.spawn().expect("spawn");
    let mut stdin = child.stdin.take().expect("stdin");
    // The writer may see a closed pipe once tpp has refused: that is the point.
    let _ = std::io::Write::write_all(&mut stdin, &csv);
    drop(stdin);
    let o = collect_bounded(child);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("not a regular file"), "{}", stderr(&o));
    assert!(!f.out().join("manifest.json").exists());
    // A named pipe with no writer: refused at once, not waited on.
    let fifo = f.path("fifo.csv");
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .expect("mkfifo")
            .success()
    );
    let o = tpp(&[
        "build",
        "-q",
        "--detector",
        demo("detector.toml").to_str().expect("utf8"),
        "--lifter",
        demo("lifter.toml").to_str().expect("utf8"),
        "--captions",
        fifo.to_str().expect("utf8"),
        "--images",
        f.images.to_str().expect("utf8"),
        "--out",
        f.out().to_str().expect("utf8"),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
}

#[test]
fn model_paths_must_be_regular_onnx_files_of_bounded_size() {
    let f = two_rows();
    let fifo = f.path("fifo.onnx");
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .expect("mkfifo")
            .success()
    );
    std::fs::write(f.path("text.onnx"), b"this is not an ONNX model").expect("write");
    let manifest = std::fs::read_to_string(demo("detector.toml")).expect("demo manifest");
    for (model, why) in [
        (fifo.display().to_string(), "not a regular file"),
        ("/dev/zero".to_string(), "not a regular file"),
        (
            f.path("text.onnx").display().to_string(),
            "failed to load the ONNX model",
        ),
    ] {
        let toml = manifest.replace("model = \"detector.onnx\"", &format!("model = \"{model}\""));
        assert_ne!(toml, manifest, "the demo manifest names detector.onnx");
        let path = f.path("det.toml");
        std::fs::write(&path, toml).expect("write");
        let r = build_into(&f, &f.out(), &["--detector", path.to_str().expect("utf8")]);
        assert_eq!(r.status.code(), Some(1), "{model}: {}", stderr(&r));
        assert!(stderr(&r).contains(why), "{model}: {}", stderr(&r));
    }
    // The manifest itself, too.
    let r = build_into(&f, &f.out(), &["--detector", "/dev/zero"]);
    assert_eq!(r.status.code(), Some(1), "{}", stderr(&r));
    assert!(stderr(&r).contains("not a regular file"), "{}", stderr(&r));
}

#[test]
fn verify_holds_the_manifest_counts_to_the_rejected_rows_file() {
    let f = Fixture::new();
    ok_person(&f, "a.png");
    f.csv(
        "image,caption",
        &[vec![b"a.png", b"a person"], vec![b"gone.png", b"missing"]],
    );
    expect_code(&f.build(&[]), 0);
    let out = f.out();
    let verify = || tpp(&["inspect", out.to_str().expect("utf8"), "--verify"]);
    assert_eq!(verify().status.code(), Some(0), "{}", stderr(&verify()));
    let path = out.join("manifest.json");
    let original = std::fs::read_to_string(&path).expect("manifest");
    let edit = |f: &dyn Fn(&mut serde_json::Value)| {
        let mut m: serde_json::Value = serde_json::from_str(&original).expect("json");
        f(&mut m);
        std::fs::write(&path, serde_json::to_string(&m).expect("json")).expect("write");
        let o = verify();
        assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
        String::from_utf8_lossy(&o.stdout).into_owned() + &stderr(&o)
    };
    let text = edit(&|m| m["counts"]["rejected_by_reason"] = serde_json::json!({"no_person": 1}));
    assert!(
        text.contains("counts.rejected_by_reason is no_person 1, the rejected-rows file(s) hold missing_image 1"),
        "{text}"
    );
    let text = edit(&|m| m["counts"]["rejected"] = serde_json::json!(2));
    assert!(
        text.contains("counts.rejected is 2, the rejected-rows file(s) hold 1"),
        "{text}"
    );
    assert!(text.contains("counts.rows_read is 2"), "{text}");
}

#[test]
fn every_bad_number_or_argument_is_refused_at_start_with_exit_1_naming_it() {
    let f = two_rows();
    let cases: &[(&[&str], &str)] = &[
        (&["--max-megapixels", "nan"], "--max-megapixels"),
        (&["--max-megapixels", "0"], "--max-megapixels"),
        (&["--zstd-level", "100"], "--zstd-level 100"),
        (&["--threads", "100000"], "--threads 100000"),
        (&["--ort-threads", "100000"], "--ort-threads 100000"),
        (&["--batch-size", "100000"], "--batch-size 100000"),
        (
            &["--detector-sessions", "100000"],
            "--detector-sessions 100000",
        ),
        (&["--parts", "4"], "--parts is read only with --part auto"),
        (&["--part", "0/2", "--parts", "4"], "--parts is read only"),
        (&["--person-score", "nan"], "person_score"),
        (&["--shard-rows", "-5"], "-5"),
        (&["--no-such-flag"], "--no-such-flag"),
    ];
    for (extra, want) in cases {
        let r = build_into(&f, &f.out(), extra);
        assert_eq!(r.status.code(), Some(1), "{extra:?}: {}", stderr(&r));
        assert!(stderr(&r).contains(want), "{extra:?}: {}", stderr(&r));
        assert!(
            !f.out().join("shards").exists(),
            "{extra:?} wrote something"
        );
    }
    // Manifests' numbers, too.
    let det = std::fs::read_to_string(demo("detector.toml")).expect("detector manifest");
    let lift = std::fs::read_to_string(demo("lifter.toml")).expect("lifter manifest");
    let manifests = [
        (
            "--detector",
            edit_toml(&det, "[input]", "mean = [nan, 0.0, 0.0]"),
            "mean must be finite",
        ),
        (
            "--lifter",
            edit_toml(&lift, "[input]", "crop_scale = 1e30"),
            "crop_scale = 1000000",
        ),
    ];
    for (flag, toml, want) in manifests {
        let path = demo_copy(&f, flag, &toml);
        let r = build_into(&f, &f.out(), &[flag, path.to_str().expect("utf8")]);
        assert_eq!(r.status.code(), Some(1), "{flag}: {}", stderr(&r));
        assert!(stderr(&r).contains(want), "{flag}: {}", stderr(&r));
    }
    // Help is not an error.
    assert_eq!(tpp(&["build", "--help"]).status.code(), Some(0));
}

/// `toml` with the key of `line` removed wherever it was and `line` put right after the
/// `section` header.
fn edit_toml(toml: &str, section: &str, line: &str) -> String {
    let key = line.split('=').next().expect("key").trim();
    let kept: Vec<&str> = toml
        .lines()
        .filter(|l| {
            !l.trim_start().starts_with(&format!("{key} "))
                && !l.trim_start().starts_with(&format!("{key}="))
        })
        .collect();
    let kept = kept.join("\n");
    assert!(kept.contains(section), "{section} in {toml}");
    kept.replacen(section, &format!("{section}\n{line}"), 1)
}

/// Writes a manifest next to the demo models (its `model` path is relative to it).
fn demo_copy(f: &Fixture, flag: &str, toml: &str) -> std::path::PathBuf {
    let name = if flag == "--detector" {
        "detector.onnx"
    } else {
        "lifter.onnx"
    };
    let toml = toml.replace(
        &format!("model = \"{name}\""),
        &format!("model = \"{}\"", demo(name).display()),
    );
    let path = f.path(&format!("{}.toml", &flag[2..]));
    std::fs::write(&path, toml).expect("write");
    path
}

#[test]
fn a_corrupt_jpeg_prints_no_library_noise_and_quiet_prints_nothing_but_errors() {
    let f = Fixture::new();
    // Made libjpeg print "Corrupt JPEG data" warnings when OpenCV decoded it; TurboJPEG keeps
    // its warnings to itself (and hands such a file to the image crate), so nothing but tpp's
    // own lines reaches stderr even without -q.
    f.raw("warns.jpg", &misleading_jpeg(600, 400));
    ok_person(&f, "a.png");
    f.csv(
        "image,caption",
        &[vec![b"warns.jpg", b"noisy"], vec![b"a.png", b"a person"]],
    );
    let loud = std::process::Command::new(env!("CARGO_BIN_EXE_tpp"))
        .arg("build")
        .arg("--images")
        .arg(&f.images)
        .arg("--captions")
        .arg(f.path("captions.csv"))
        .arg("--out")
        .arg(f.path("loud"))
        .args(["--detector", demo("detector.toml").to_str().expect("utf8")])
        .args(["--lifter", demo("lifter.toml").to_str().expect("utf8")])
        .output_bounded()
        .expect("run tpp");
    assert_eq!(loud.status.code(), Some(0), "{}", stderr(&loud));
    for line in stderr(&loud).lines() {
        assert!(line.starts_with("tpp:"), "a library printed: {line}");
    }
    let quiet = build_into(&f, &f.path("quiet"), &[]); // the fixture's command passes -q
    assert_eq!(quiet.status.code(), Some(0));
    assert_eq!(stderr(&quiet), "", "-q printed something");
    // An error still reaches stderr under -q.
    let r = build_into(&f, &f.path("err"), &["--detector", "/nonexistent.toml"]);
    assert_eq!(r.status.code(), Some(1));
    assert!(stderr(&r).contains("/nonexistent.toml"), "{}", stderr(&r));
}

/// A fresh pids cgroup allowing `max` tasks (v1's `pids` hierarchy or v2's), removed on drop;
/// `None` where this machine gives none to write (not root, or no pids controller).
struct PidsLimit(std::path::PathBuf);

impl PidsLimit {
    fn new(max: usize) -> Option<Self> {
        let roots = ["/sys/fs/cgroup/pids", "/sys/fs/cgroup"];
        let name = format!("tpp-test-{}-{max}", std::process::id());
        for r in roots {
            let dir = Path::new(r).join(&name);
            if std::fs::create_dir(&dir).is_ok() {
                if std::fs::write(dir.join("pids.max"), max.to_string()).is_ok() {
                    return Some(Self(dir));
                }
                let _ = std::fs::remove_dir(&dir);
            }
        }
        None
    }
}

impl Drop for PidsLimit {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir(&self.0);
    }
}

#[test]
fn a_build_the_system_refuses_threads_to_fails_with_the_limit_named_instead_of_hanging() {
    // Before the check, ONNX Runtime waited forever inside session creation for a worker
    // thread it could not finish starting (seen with pids.max 4 and --threads 4).
    let f = two_rows();
    let Some(limit) = PidsLimit::new(8) else {
        eprintln!("skipped: no pids cgroup can be created here (needs root and a pids controller)");
        return;
    };
    let mut cmd = std::process::Command::new("sh");
    cmd.arg("-c")
        .arg(format!(
            "echo $$ > {}/cgroup.procs && exec \"$0\" \"$@\"",
            limit.0.display()
        ))
        .arg(env!("CARGO_BIN_EXE_tpp"))
        .args(["build", "--images"])
        .arg(&f.images)
        .arg("--captions")
        .arg(f.path("captions.csv"))
        .arg("--out")
        .arg(f.out())
        .args(["--threads", "4", "-q"]);
    demo_models(&mut cmd, &[]);
    let out = cmd.output_bounded().expect("run tpp");
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("threads at once")
            && err.contains("lower --threads")
            && err.contains("pids.max"),
        "{err}"
    );
    assert!(!f.out().exists(), "nothing is written before the check");
}
