//! Fixtures for the end-to-end tests: images drawn with OpenCV in a fresh temporary folder, a
//! captions CSV written byte by byte, and a runner for the `tpp` binary.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use opencv::core::{self as cv, Mat, Vector};
use opencv::imgcodecs;
use opencv::prelude::*;

/// The checkout's root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The set-up script's Python (for the independent oracle).
pub fn python() -> PathBuf {
    std::env::var_os("TPP_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join(".cache/venv/bin/python"))
}

pub fn demo(name: &str) -> PathBuf {
    root().join("manifests/demo").join(name)
}

/// A BGR colour.
pub type Bgr = (u8, u8, u8);
pub const RED: Bgr = (0, 0, 255);
pub const BLUE: Bgr = (255, 0, 0);
pub const GREY: Bgr = (200, 200, 200);

pub struct Fixture {
    pub dir: tempfile::TempDir,
    pub images: PathBuf,
}

impl Fixture {
    pub fn new() -> Self {
        let dir = tempfile::tempdir().expect("temp dir");
        let images = dir.path().join("images");
        std::fs::create_dir_all(&images).expect("mkdir");
        Self { dir, images }
    }

    pub fn path(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }

    pub fn out(&self) -> PathBuf {
        self.path("out")
    }

    /// Writes an image (format from the extension) into the images folder.
    pub fn image(&self, name: &str, mat: &Mat) {
        let path = self.images.join(name);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).expect("mkdir");
        }
        let mut buf = Vector::<u8>::new();
        let ext = format!(".{}", name.rsplit('.').next().expect("extension"));
        imgcodecs::imencode(&ext, mat, &mut buf, &Vector::new()).expect("encode");
        std::fs::write(path, buf.as_slice()).expect("write image");
    }

    pub fn raw(&self, name: &str, bytes: &[u8]) {
        std::fs::write(self.images.join(name), bytes).expect("write");
    }

    /// Writes `captions.csv` from (image, caption) pairs, quoting every field.
    pub fn csv(&self, header: &str, rows: &[Vec<&[u8]>]) -> PathBuf {
        let mut out = header.as_bytes().to_vec();
        out.push(b'\n');
        for row in rows {
            let fields: Vec<Vec<u8>> = row
                .iter()
                .map(|f| {
                    let mut q = vec![b'"'];
                    for &b in f.iter() {
                        if b == b'"' {
                            q.push(b'"');
                        }
                        q.push(b);
                    }
                    q.push(b'"');
                    q
                })
                .collect();
            out.extend(fields.join(&b","[..]));
            out.push(b'\n');
        }
        let path = self.path("captions.csv");
        std::fs::write(&path, out).expect("write csv");
        path
    }

    /// `tpp build -q` on this fixture's images and captions into `out`, with extra arguments
    /// (and the demo models, unless `extra` names models).
    pub fn command(&self, out: &Path, extra: &[&str]) -> Command {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_tpp"));
        cmd.arg("build")
            .arg("--images")
            .arg(&self.images)
            .arg("--captions")
            .arg(self.path("captions.csv"))
            .arg("--out")
            .arg(out)
            .arg("-q");
        demo_models(&mut cmd, extra);
        cmd.args(extra);
        cmd
    }

    /// Runs `tpp build --json` on this fixture into `out()` with extra arguments.
    pub fn build(&self, extra: &[&str]) -> Output {
        self.command(&self.out(), extra)
            .arg("--json")
            .output_bounded()
            .expect("run tpp")
    }
}

/// Adds `--detector`/`--lifter` with the demo manifests, for each that `extra` does not name.
pub fn demo_models(cmd: &mut Command, extra: &[&str]) {
    for (flag, name) in [("--detector", "detector.toml"), ("--lifter", "lifter.toml")] {
        if !extra.contains(&flag) {
            cmd.arg(flag).arg(demo(name));
        }
    }
}

pub fn tpp<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tpp"))
        .args(args)
        .output_bounded()
        .expect("run tpp")
}

/// Patterns of Rust's `Debug` formatting, which no message a user sees may carry.
pub const DEBUG_PATTERNS: [&str; 6] = ["Some(", "None)", "Device<", "Ok(", "Err(", " { "];

/// Panics if `text` (a command's stderr) shows a Rust type's `Debug` formatting.
pub fn assert_plain(text: &str) {
    for p in DEBUG_PATTERNS {
        assert!(!text.contains(p), "debug formatting `{p}` in:\n{text}");
    }
}

/// Panics with the command's stderr unless it exited with `code`, or if its stderr shows Rust
/// debug formatting.
pub fn expect_code(out: &Output, code: i32) -> serde_json::Value {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "stderr:\n{stderr}");
    assert_plain(&stderr);
    if code == 0 {
        serde_json::from_slice(&out.stdout).expect("stdout is the JSON summary")
    } else {
        serde_json::Value::Null
    }
}

pub fn canvas(w: i32, h: i32, c: Bgr) -> Mat {
    Mat::new_rows_cols_with_default(h, w, cv::CV_8UC3, scalar(c)).expect("mat")
}

fn scalar(c: Bgr) -> cv::Scalar {
    cv::Scalar::new(c.0 as f64, c.1 as f64, c.2 as f64, 0.0)
}

/// Fills `x1..x2 × y1..y2` (pixels, end exclusive).
pub fn fill(m: &mut Mat, x1: i32, y1: i32, x2: i32, y2: i32, c: Bgr) {
    let mut roi = Mat::roi_mut(m, cv::Rect::new(x1, y1, x2 - x1, y2 - y1)).expect("roi");
    roi.set_to(&scalar(c), &cv::no_array()).expect("fill");
}

/// A demo "person": a red box whose lower half is darker, so crops have structure.
pub fn person(m: &mut Mat, x1: i32, y1: i32, x2: i32, y2: i32) {
    let ym = (y1 + y2) / 2;
    fill(m, x1, y1, x2, ym, (40, 0, 255));
    fill(m, x1, ym, x2, y2, (0, 0, 190));
}

pub fn read_shards(out: &Path) -> Vec<dataset::PoseRecord> {
    let m = dataset::read_manifest(out).expect("manifest");
    m.shards
        .iter()
        .flat_map(|s| dataset::read_shard(&out.join(&s.path)).expect("shard"))
        .collect()
}

pub fn read_rejected(out: &Path) -> Vec<dataset::RejectRecord> {
    dataset::read_rejected(&out.join("rejected.parquet")).expect("rejected")
}

/// A JPEG with an APP1 EXIF segment carrying `orientation`, inserted after SOI.
pub fn jpeg_with_orientation(mat: &Mat, orientation: u16) -> Vec<u8> {
    let mut buf = Vector::<u8>::new();
    imgcodecs::imencode(".jpg", mat, &mut buf, &Vector::new()).expect("encode");
    let jpg = buf.to_vec();
    // TIFF header (little endian), one IFD entry: tag 0x0112 SHORT count 1 value.
    let mut tiff = b"II*\0\x08\0\0\0".to_vec();
    tiff.extend_from_slice(&1u16.to_le_bytes());
    tiff.extend_from_slice(&0x0112u16.to_le_bytes());
    tiff.extend_from_slice(&3u16.to_le_bytes());
    tiff.extend_from_slice(&1u32.to_le_bytes());
    tiff.extend_from_slice(&orientation.to_le_bytes());
    tiff.extend_from_slice(&[0, 0]);
    tiff.extend_from_slice(&0u32.to_le_bytes());
    let mut app1 = b"Exif\0\0".to_vec();
    app1.extend(tiff);
    let len = (app1.len() + 2) as u16;
    let mut out = jpg[..2].to_vec();
    out.extend_from_slice(&[0xFF, 0xE1]);
    out.extend_from_slice(&len.to_be_bytes());
    out.extend(app1);
    out.extend_from_slice(&jpg[2..]);
    out
}

/// The longest any child process of a test may run before it is killed and the test fails.
pub const CHILD_LIMIT: std::time::Duration = std::time::Duration::from_secs(600);

/// Waits for `child`, polling; after `limit` it is SIGKILLed and the test fails, so that no
/// test can hang on a child.
pub fn wait_bounded(
    child: &mut std::process::Child,
    limit: std::time::Duration,
) -> std::process::ExitStatus {
    let t = std::time::Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("poll the child") {
            return status;
        }
        if t.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("child {} still running after {limit:?}: killed", child.id());
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

/// Collects a spawned child's piped stdout and stderr and waits for it, bounded by
/// [`CHILD_LIMIT`].
pub fn collect_bounded(mut child: std::process::Child) -> Output {
    use std::io::Read;
    let drain = |pipe: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            if let Some(mut p) = pipe {
                let _ = p.read_to_end(&mut buf);
            }
            buf
        })
    };
    let out = drain(
        child
            .stdout
            .take()
            .map(|p| Box::new(p) as Box<dyn Read + Send>),
    );
    let err = drain(
        child
            .stderr
            .take()
            .map(|p| Box::new(p) as Box<dyn Read + Send>),
    );
    let status = wait_bounded(&mut child, CHILD_LIMIT);
    Output {
        status,
        stdout: out.join().expect("stdout reader"),
        stderr: err.join().expect("stderr reader"),
    }
}

/// `Command::output`, bounded by [`CHILD_LIMIT`].
pub trait Bounded {
    /// Runs to the end with stdout and stderr captured; kills the child after the limit.
    fn output_bounded(&mut self) -> std::io::Result<Output>;
}

impl Bounded for Command {
    fn output_bounded(&mut self) -> std::io::Result<Output> {
        let child = self
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()?;
        Ok(collect_bounded(child))
    }
}

/// SIGKILLs `child` as soon as `ready()` holds and returns true; false if the child ended
/// first. Fails the test after [`CHILD_LIMIT`].
pub fn kill_when(child: &mut std::process::Child, ready: impl Fn() -> bool) -> bool {
    let t = std::time::Instant::now();
    loop {
        if child.try_wait().expect("poll the child").is_some() {
            return false;
        }
        if ready() {
            child.kill().expect("SIGKILL");
            wait_bounded(child, CHILD_LIMIT);
            return true;
        }
        if t.elapsed() > CHILD_LIMIT {
            let _ = child.kill();
            panic!(
                "child {} neither ended nor got ready in {CHILD_LIMIT:?}",
                child.id()
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
}

/// Waits until `ready()` holds while `child` runs, failing the test after [`CHILD_LIMIT`], or
/// at once, with its exit status and stderr, if the child ends first (a crash must not stall
/// the test for the whole limit and lose what the child said).
pub fn wait_until(child: &mut std::process::Child, what: &str, ready: impl Fn() -> bool) {
    use std::io::Read;
    let t = std::time::Instant::now();
    while !ready() {
        if let Some(status) = child.try_wait().expect("poll the child") {
            if ready() {
                return;
            }
            let mut err = String::new();
            if let Some(mut p) = child.stderr.take() {
                let _ = p.read_to_string(&mut err);
            }
            panic!("the child ended ({status}) before {what}; its stderr:\n{err}");
        }
        assert!(
            t.elapsed() < CHILD_LIMIT,
            "waited {CHILD_LIMIT:?} for {what}"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}

/// A JPEG that libjpeg decodes at `w × h` while a naive header reader sees 1 × 1: a fill byte
/// after SOI makes such a reader take the next marker's bytes as a length and skip to a fake
/// SOF placed after the real image's end; the real SOF is patched to `w × h` (its scan is tiny:
/// libjpeg fills the rest).
pub fn misleading_jpeg(w: u16, h: u16) -> Vec<u8> {
    let mut buf = Vector::<u8>::new();
    imgcodecs::imencode(".jpg", &canvas(16, 16, GREY), &mut buf, &Vector::new()).expect("enc");
    let real = buf.as_slice().to_vec();
    let sof = real
        .windows(2)
        .position(|m| m == [0xFF, 0xC0])
        .expect("baseline SOF");
    let mut real = real;
    real[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    real[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    // FF D8 | FF (fill) | FF E0 ...: the naive reader reads "FF FF" as a marker and "E0 00" as
    // its length, so it skips to offset 2 + 2 + 0xE000.
    let mut out = vec![0xFF, 0xD8, 0xFF];
    out.extend_from_slice(&real[2..]);
    let fake_at = 2 + 2 + 0xE000;
    assert!(
        out.len() < fake_at,
        "the real JPEG fits before the fake SOF"
    );
    out.resize(fake_at, 0);
    out.extend_from_slice(&[0xFF, 0xC0, 0x00, 0x11, 0x08, 0x00, 0x01, 0x00, 0x01, 0x03]);
    out.extend_from_slice(&[0u8; 9]);
    out.extend_from_slice(&[0xFF, 0xD9]);
    out
}

/// Rewrites a built shard with pyarrow the way other tools write Parquet: `element` inner
/// fields, variable-length lists of doubles, reordered and extra columns, no tpp metadata.
pub const REWRITE_SHARD: &str = r#"
import sys, pyarrow as pa, pyarrow.parquet as pq
src, fixed_out, loose_out = sys.argv[1:4]
t = pq.read_table(src)
cols = {n: t.column(n).to_pylist() for n in t.column_names}
n = t.num_rows
fixed = {}
for name in ["pose", "betas", "camera", "bbox", "keypoints"]:
    width = len(cols[name][0])
    fixed[name] = pa.array(cols[name], type=pa.list_(pa.field("element", pa.float32()), width))
order = ["height", "width", "det_score", "keypoints", "bbox", "camera", "betas", "pose", "image", "caption", "key"]
arrays = [fixed.get(c, pa.array(cols[c])) for c in order] + [pa.array(["extra"] * n)]
pq.write_table(pa.Table.from_arrays(arrays, names=order + ["note"]), fixed_out)
loose = {c: pa.array(cols[c]) for c in ["key", "caption", "image"]}
for name in ["pose", "betas", "camera", "bbox", "keypoints"]:
    rows = [list(map(float, r)) for r in cols[name]]
    if name == "pose":
        rows[1] = rows[1][:100]           # a row of the wrong length
    if name == "bbox":
        rows[2] = None                    # a null list
    loose[name] = pa.array(rows, type=pa.list_(pa.float64()))
loose["det_score"] = pa.array(cols["det_score"], type=pa.float64())
loose["width"] = pa.array(cols["width"], type=pa.int64())
loose["height"] = pa.array(cols["height"], type=pa.int64())
pq.write_table(pa.table(loose), loose_out)
"#;

/// Runs [`REWRITE_SHARD`] on `src`: returns the well-formed rewrite and the one with bad rows.
pub fn rewrite_shard(src: &Path, dir: &Path) -> (PathBuf, PathBuf) {
    let (fixed, loose) = (dir.join("fixed.parquet"), dir.join("loose.parquet"));
    let o = Command::new(python())
        .arg("-c")
        .arg(REWRITE_SHARD)
        .args([src, &fixed, &loose])
        .output_bounded()
        .expect("pyarrow");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (fixed, loose)
}

/// A demo build of four people side by side (`p0.png` … `p3.png`), each captioned `caption`.
#[allow(dead_code)] // not every test file builds one
pub fn four_people(caption: &str) -> Fixture {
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
        .map(|n| vec![n.as_bytes(), caption.as_bytes()])
        .collect();
    f.csv("image,caption", &rows);
    expect_code(&f.build(&[]), 0);
    f
}

/// A demo build, a stage-1 run on it, and motion data imported from the generated AMASS +
/// HumanML3D + GTA-Human tree (`tpp motion import`), made once per test binary.
pub struct MotionSetup {
    _dir: tempfile::TempDir,
    pub root: PathBuf,
    pub stage1: PathBuf,
    pub motions: PathBuf,
}

/// `tpp train motion` on [`motion_setup`]'s data from its stage-1 run into `run` (16 frames,
/// batch 2, `--json -q`), plus `extra`.
#[allow(dead_code)] // not every test file trains stage 2
pub fn train_motion(run: &Path, extra: &[&str]) -> std::process::Output {
    train_motion_from(&motion_setup().stage1, run, extra)
}

/// [`train_motion`] from the stage-1 run `init`.
#[allow(dead_code)] // not every test file trains stage 2
pub fn train_motion_from(init: &Path, run: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = motion_args(init, run);
    args.push("-q");
    args.extend_from_slice(extra);
    tpp(&args)
}

/// [`train_motion`] without `-q`: its notes and progress on stderr.
#[allow(dead_code)] // not every test file trains stage 2
pub fn train_motion_verbose(run: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = motion_args(&motion_setup().stage1, run);
    args.extend_from_slice(extra);
    tpp(&args)
}

/// `train motion` on [`motion_setup`]'s data from `init` into `run`, 16 frames, batch 2, `--json`.
fn motion_args<'a>(init: &'a Path, run: &'a Path) -> Vec<&'a str> {
    let st = motion_setup();
    vec![
        "train",
        "motion",
        "--data",
        s(&st.motions),
        "--init",
        s(init),
        "--out",
        s(run),
        "--frames",
        "16",
        "--batch-size",
        "2",
        "--json",
    ]
}

pub fn motion_setup() -> &'static MotionSetup {
    static SETUP: std::sync::OnceLock<MotionSetup> = std::sync::OnceLock::new();
    SETUP.get_or_init(|| {
        let f = four_people("a person walks");
        let dir = tempfile::tempdir().expect("tmp");
        let base = dir.path().to_path_buf();
        let stage1 = base.join("stage1");
        expect_code(
            &tpp(&[
                "train",
                "pose",
                "--data",
                s(&f.out()),
                "--out",
                s(&stage1),
                "--steps",
                "3",
                "--batch-size",
                "4",
                "--json",
                "-q",
            ]),
            0,
        );
        let tree = base.join("tree");
        motion_tree(&tree);
        let motions = base.join("motions");
        expect_code(
            &tpp(&[
                "motion",
                "import",
                "--amass",
                s(&tree.join("amass")),
                "--humanml3d",
                s(&tree.join("humanml3d")),
                "--gta",
                s(&tree.join("gta/npz")),
                "--out",
                s(&motions),
                "--json",
                "-q",
            ]),
            0,
        );
        // The build's fixture folder lives as long as the process (the stage-1 run records it).
        std::mem::forget(f);
        MotionSetup {
            _dir: dir,
            root: base,
            stage1,
            motions,
        }
    })
}

/// A path as the `&str` a `tpp` argument list takes (the tests' paths are UTF-8).
pub fn s(path: &Path) -> &str {
    path.to_str().expect("utf8 path")
}

/// Python on the set-up's venv: `code` run with `args`, checked to succeed, the one JSON value it
/// prints.
#[allow(dead_code)] // not every test file reads Python's answers
/// Takes the OS lock on `path` (created if missing, kept as it is) as another tpp process
/// would hold it; released when the returned file is dropped.
pub fn hold_lock(path: &Path) -> std::fs::File {
    let file = std::fs::File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    file.try_lock().expect("the test takes the lock");
    file
}

pub fn py_json(code: &str, args: &[&Path]) -> serde_json::Value {
    let out = Command::new(python())
        .arg("-c")
        .arg(code)
        .args(args)
        .output_bounded()
        .expect("python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("json")
}

/// Writes the generated AMASS + HumanML3D + GTA-Human tree into `dir`
/// (`scripts/make_motion_fixture.py`, then `scripts/gta_to_npz.py` on its GTA-Human pickles).
pub fn motion_tree(dir: &Path) {
    let py = |script: &str, args: &[&Path]| {
        let o = Command::new(python())
            .arg(root().join(script))
            .args(args)
            .output_bounded()
            .expect("python");
        assert!(
            o.status.success(),
            "{script}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    py("scripts/make_motion_fixture.py", &[dir]);
    py(
        "scripts/gta_to_npz.py",
        &[&dir.join("gta/annotations"), &dir.join("gta/npz")],
    );
}
