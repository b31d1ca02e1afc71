//! End-to-end tests of `tpp motion import` on a generated AMASS + HumanML3D + GTA-Human tree
//! (`scripts/make_motion_fixture.py`; AMASS itself may not be redistributed): every index row
//! accounted for, every example recomputed by an independent NumPy/SciPy implementation
//! (`tests/oracle/motion_import.py`), mirror symmetry, and the output folder rules.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::*;

struct Tree {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

impl Tree {
    fn new() -> Self {
        let dir = tempfile::tempdir().expect("tmp");
        let root = dir.path().to_path_buf();
        motion_tree(&root);
        Self { _dir: dir, root }
    }

    fn p(&self, rel: &str) -> PathBuf {
        self.root.join(rel)
    }

    fn import(&self, out: &Path, extra: &[&str]) -> std::process::Output {
        self.import_with(out, extra, &[])
    }

    fn import_with(
        &self,
        out: &Path,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> std::process::Output {
        self.import_gta("gta/npz", out, extra, env)
    }

    /// [`Tree::import_with`] with `--gta` at `gta` (relative to the tree).
    fn import_gta(
        &self,
        gta: &str,
        out: &Path,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> std::process::Output {
        let mut args: Vec<String> = vec!["motion".into(), "import".into()];
        for (flag, rel) in [
            ("--amass", "amass"),
            ("--humanml3d", "humanml3d"),
            ("--gta", gta),
        ] {
            args.push(flag.into());
            args.push(self.p(rel).display().to_string());
        }
        args.push("--out".into());
        args.push(out.display().to_string());
        args.push("--json".into());
        args.push("-q".into());
        args.extend(extra.iter().map(|s| s.to_string()));
        Command::new(env!("CARGO_BIN_EXE_tpp"))
            .args(&args)
            .envs(env.iter().copied())
            .output_bounded()
            .expect("run tpp")
    }
}

fn shard_rows(out: &Path) -> Vec<dataset::motion::MotionRecord> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(out.join("shards"))
        .expect("shards")
        .map(|e| e.expect("entry").path())
        .collect();
    files.sort();
    files
        .iter()
        .flat_map(|p| dataset::motion::read_motion_shard(p).expect("motion shard"))
        .collect()
}

#[test]
fn every_index_row_is_imported_or_rejected_and_every_example_matches_an_independent_reimplementation()
 {
    let t = Tree::new();
    let out = t.p("motions");
    let s = expect_code(&t.import(&out, &[]), 0);
    let c = &s["counts"];
    assert_eq!(c["index_rows"], 23, "{s}");
    assert_eq!(
        c["rows_imported"].as_u64().expect("n") + c["rows_rejected"].as_u64().expect("n"),
        23
    );
    // Each row that gave no example is in rejected.parquet with the reason the generator meant.
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(t.p("expected_rows.json")).expect("expected"),
    )
    .expect("json");
    let rejected =
        dataset::motion::read_motion_rejected(&out.join("rejected.parquet")).expect("rejected");
    let rows = shard_rows(&out);
    for (row, want) in expected.as_object().expect("object") {
        let row: i64 = row.parse().expect("row number");
        let reasons: Vec<&str> = rejected
            .iter()
            .filter(|r| r.row == row && r.reason != "bad_text_line")
            .map(|r| r.reason.as_str())
            .collect();
        if want == "imported" {
            assert!(
                reasons.iter().all(|r| *r == "too_long"),
                "row {row}: {reasons:?}"
            );
        } else {
            assert!(
                !reasons.is_empty() && reasons.iter().all(|r| r == want),
                "row {row}: want {want}, got {reasons:?}"
            );
        }
    }
    assert!(
        rejected
            .iter()
            .any(|r| r.reason == "bad_text_line" && r.detail.contains("000000.txt line 4"))
    );
    // Every text clip twice (with its mirror), plus one GTA-Human sequence without captions.
    assert_eq!(c["examples"], 23, "{s}");
    assert_eq!(c["mirrored"], 11);
    assert_eq!(c["unconditional"], 1);
    assert_eq!(rows.len(), 23);

    // The independent reimplementation, reading the shards with pyarrow.
    let o = Command::new(python())
        .arg(root().join("tests/oracle/motion_import.py"))
        .args([t.p("amass"), t.p("humanml3d"), t.p("gta/npz"), out.clone()])
        .output_bounded()
        .expect("oracle");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let oracle: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(oracle["expected"], oracle["found"], "keys differ");
    assert_eq!(oracle["problems"], serde_json::json!([]), "{oracle}");
    let err = oracle["max_abs_error"].as_f64().expect("error");
    assert!(
        err < 1e-5,
        "largest pose difference {err} at {}",
        oracle["worst_key"]
    );

    // Captions: HumanML3D's shipped M text is used as is; otherwise whole words are swapped.
    let by = |k: &str| {
        rows.iter()
            .find(|r| r.key == k)
            .unwrap_or_else(|| panic!("no {k}"))
    };
    assert_eq!(
        by("M000001").captions,
        vec!["a person walks (shipped mirror text)."]
    );
    assert_eq!(
        by("M000002").captions,
        vec!["turns clockwise to the right, then clockwise."]
    );
    assert!(by("M000002").tokens[0].contains("clockwise/ADV to/ADP the/DET right/NOUN"));
    assert_eq!(by("000000@1.0-3.5").pose.len(), 50);
    assert_eq!(by("000012@2.0-6.0").split, "");
    assert_eq!(by("000001").split, "val");
    assert!(
        (by("000005").fps - 30.0).abs() < 0.01,
        "59.99 fps takes every 2nd frame"
    );
    assert!((by("000004").fps - 250.0 / 12.0).abs() < 0.01);

    // A mirrored "raises the left hand" is the clip built mirror-symmetric.
    let (m, right) = (by("M000015"), by("000016"));
    assert_eq!(m.pose.len(), right.pose.len());
    let worst = m
        .pose
        .iter()
        .flatten()
        .zip(right.pose.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        worst < 1e-5,
        "mirror of the left-hand clip differs from the right-hand clip by {worst}"
    );
    // Normalised: the first frame's root at x = z = 0, facing +z.
    for r in &rows {
        let p = &r.pose[0];
        let t = pose::translation(p);
        assert!(t[0].abs() < 1e-5 && t[2].abs() < 1e-5, "{}: {t:?}", r.key);
        assert!(pose::frame::heading(p).abs() < 1e-5, "{}", r.key);
    }
}

#[test]
fn a_second_import_replaces_the_first_with_the_same_bytes_and_a_foreign_folder_is_refused() {
    let t = Tree::new();
    let out = t.p("motions");
    expect_code(&t.import(&out, &["--shard-rows", "5"]), 0);
    let read = |p: &Path| std::fs::read(p).expect("read");
    let first = read(&out.join("shards/motions-00000.parquet"));
    assert!(out.join("shards/motions-00004.parquet").exists());
    expect_code(&t.import(&out, &["--shard-rows", "5"]), 0);
    assert_eq!(read(&out.join("shards/motions-00000.parquet")), first);
    // Fewer, larger shards: the old ones beyond are gone, nothing else is touched.
    std::fs::write(out.join("notes.txt"), b"mine").expect("write");
    expect_code(&t.import(&out, &[]), 0);
    assert!(!out.join("shards/motions-00001.parquet").exists());
    assert_eq!(read(&out.join("notes.txt")), b"mine");

    let foreign = t.p("foreign");
    std::fs::create_dir_all(&foreign).expect("mkdir");
    std::fs::write(foreign.join("data.parquet"), b"x").expect("write");
    let o = t.import(&foreign, &[]);
    expect_code(&o, 1);
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a tpp motion import"));
    assert_eq!(read(&foreign.join("data.parquet")), b"x");
    // An --out that is a file or a device: the user's mistake (exit 1), nothing replaced.
    for not_folder in [foreign.join("data.parquet"), PathBuf::from("/dev/null")] {
        let o = t.import(&not_folder, &[]);
        expect_code(&o, 1);
        assert!(String::from_utf8_lossy(&o.stderr).contains("give a folder"));
    }
    assert_eq!(read(&foreign.join("data.parquet")), b"x");

    // A manifest that names files outside the folder (or not of an import's names) decides
    // nothing: the next import deletes only its own files.
    let victim = t.p("victim.parquet");
    std::fs::write(&victim, b"keep").expect("write");
    std::fs::write(out.join("shards/mine.parquet"), b"mine").expect("write");
    let manifest = out.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_slice(&read(&manifest)).expect("json");
    std::fs::create_dir(out.join("shards/motions-x")).expect("mkdir");
    let mut attack = m["shards"][0].clone();
    attack["path"] = "shards/motions-x/../../../victim.parquet".into();
    m["shards"].as_array_mut().expect("shards").push(attack);
    m["rejected"]["path"] = "shards/mine.parquet".into();
    std::fs::write(&manifest, serde_json::to_vec(&m).expect("json")).expect("write");
    expect_code(&t.import(&out, &[]), 0);
    assert_eq!(read(&victim), b"keep");
    assert_eq!(read(&out.join("shards/mine.parquet")), b"mine");

    // A file named like a shard the import would write, not listed: refused, kept.
    std::fs::write(out.join("shards/motions-00007.parquet"), b"not tpp's").expect("write");
    let o = t.import(&out, &["--shard-rows", "2"]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("shards/motions-00007.parquet is not one of"),
        "{err}"
    );
    assert_eq!(
        read(&out.join("shards/motions-00007.parquet")),
        b"not tpp's"
    );
}

#[test]
fn gta_given_as_raw_pickles_is_refused_with_what_to_do_instead_of_importing_none_of_it() {
    let t = Tree::new();
    let out = t.p("motions");
    let o = t.import_gta("gta/annotations", &out, &[], &[]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no .npz file") && err.contains("gta_to_npz.py"),
        "{err}"
    );
    assert!(
        !out.exists(),
        "nothing is written before the inputs are checked"
    );
}

#[test]
fn gta_to_npz_converts_plain_pickles_and_refuses_one_that_would_run_code() {
    let t = Tree::new();
    let marker = t.p("ran-code");
    let r = py_json(
        r#"
import json, os, pickle, shutil, subprocess, sys
ann, script, work, marker = sys.argv[1:5]
class Payload:
    def __reduce__(self):
        return (os.system, ("touch " + marker,))
src, out = work + "/annotations", work + "/npz"
os.makedirs(src)
shutil.copy(ann + "/seq_00000001.pkl", src)
with open(src + "/seq_00000009.pkl", "wb") as f:
    pickle.dump({"global_orient": Payload()}, f)
r = subprocess.run([sys.executable, script, src, out], capture_output=True, text=True)
print(json.dumps({"rc": r.returncode, "stderr": r.stderr, "out": sorted(os.listdir(out)),
                  "ran": os.path.exists(marker)}))
"#,
        &[
            &t.p("gta/annotations"),
            &root().join("scripts/gta_to_npz.py"),
            &t.p("evil"),
            &marker,
        ],
    );
    assert_eq!(r["ran"], false, "no code of the pickle ran: {r}");
    assert_eq!(r["rc"], 1, "{r}");
    assert_eq!(r["out"], serde_json::json!(["seq_00000001.npz"]), "{r}");
    let err = r["stderr"].as_str().unwrap_or_default();
    assert!(
        err.contains("seq_00000009.pkl") && err.contains("system") && err.contains("1 of 2"),
        "{err}"
    );
}

#[test]
fn a_killed_import_is_started_over_and_two_imports_never_share_a_folder() {
    let t = Tree::new();
    let read = |p: &Path| std::fs::read(p).expect("read");
    let clean = t.p("clean");
    expect_code(&t.import(&clean, &["--shard-rows", "5"]), 0);
    assert!(
        !clean.join(".tpp-import").exists(),
        "a finished import leaves no marker"
    );
    // Killed after its second shard (the fault hook aborts, as SIGKILL would).
    let out = t.p("killed");
    let o = t.import_with(
        &out,
        &["--shard-rows", "5"],
        &[("TPP_FAULT_IMPORT_AFTER_SHARDS", "2")],
    );
    assert_eq!(o.status.code(), None, "aborted by the hook");
    assert!(out.join("shards/motions-00001.parquet").exists());
    assert!(!out.join("manifest.json").exists());
    assert!(out.join(".tpp-import").exists());
    std::fs::write(out.join("notes.txt"), b"mine").expect("write");
    // The next import starts it over (was: refused forever) and ends as a clean one does.
    expect_code(&t.import(&out, &["--shard-rows", "5"]), 0);
    let mut names: Vec<String> = std::fs::read_dir(clean.join("shards"))
        .expect("ls")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert!(names.len() >= 3, "{names:?}");
    for n in &names {
        let rel = format!("shards/{n}");
        assert_eq!(read(&out.join(&rel)), read(&clean.join(&rel)), "{rel}");
    }
    assert_eq!(
        std::fs::read_dir(out.join("shards")).expect("ls").count(),
        names.len()
    );
    assert_eq!(read(&out.join("notes.txt")), b"mine");
    assert!(!out.join(".tpp-import").exists());
    // While an import holds the folder's lock, another is refused and changes nothing.
    let held = hold_lock(&out.join(".tpp-import"));
    let before = read(&out.join("manifest.json"));
    let o = t.import(&out, &[]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("another tpp motion import"), "{err}");
    assert_eq!(read(&out.join("manifest.json")), before);
    drop(held);
    // tpp's own names as links or FIFOs: a `shards` link to another import's shards, a FIFO
    // as the marker. Refused at once; nothing of the other import is removed or replaced.
    std::fs::remove_file(out.join(".tpp-import")).expect("rm");
    let theirs = read(&clean.join("shards/motions-00000.parquet"));
    std::fs::rename(out.join("shards"), t.p("moved-shards")).expect("mv");
    std::os::unix::fs::symlink(clean.join("shards"), out.join("shards")).expect("ln");
    let o = t.import(&out, &["--shard-rows", "2"]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("shards") && err.contains("symbolic link"),
        "{err}"
    );
    assert_eq!(read(&clean.join("shards/motions-00000.parquet")), theirs);
    std::fs::remove_file(out.join("shards")).expect("rm");
    std::fs::rename(t.p("moved-shards"), out.join("shards")).expect("mv");
    let made = Command::new("mkfifo").arg(out.join(".tpp-import")).status();
    assert!(made.expect("mkfifo").success());
    let o = t.import(&out, &[]);
    expect_code(&o, 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(".tpp-import") && err.contains("FIFO"), "{err}");
    // An --out inside an input folder (through `..` too) is refused before it is created.
    for inside in [t.p("amass/out"), t.p("humanml3d/none/../out")] {
        let o = t.import(&inside, &[]);
        expect_code(&o, 1);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("overlap"), "{err}");
    }
    assert!(!t.p("amass/out").exists() && !t.p("humanml3d/out").exists());
}

#[test]
fn inspect_summarises_verifies_and_renders_motion_data() {
    let t = Tree::new();
    let out = t.p("motions");
    expect_code(&t.import(&out, &[]), 0);
    let o = tpp(&["inspect", out.to_str().expect("utf8"), "--json"]);
    let s = expect_code(&o, 0);
    assert_eq!(
        (s["examples"].as_u64(), s["mirrored"].as_u64()),
        (Some(23), Some(11))
    );
    assert_eq!(s["by_split"]["val"], 2);
    assert_eq!(s["by_source"]["KIT"], 6);
    let o = tpp(&["inspect", out.to_str().expect("utf8"), "--verify"]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("23 examples, no problems"));
    let png = t.p("strip.png");
    let o = tpp(&[
        "inspect",
        out.to_str().expect("utf8"),
        "--render",
        "M000015",
        "--out",
        png.to_str().expect("utf8"),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let img =
        opencv::imgcodecs::imread(png.to_str().expect("utf8"), opencv::imgcodecs::IMREAD_COLOR)
            .expect("png");
    use opencv::prelude::*;
    let lay = report::draw::FilmstripLayout { panels: 8 };
    assert_eq!((img.cols(), img.rows()), lay.size());
    // A shard altered after the import fails verification, named.
    let shard = out.join("shards/motions-00000.parquet");
    let mut bytes = std::fs::read(&shard).expect("read");
    let n = bytes.len();
    bytes[n / 2] ^= 0x55;
    std::fs::write(&shard, bytes).expect("write");
    let o = tpp(&["inspect", out.to_str().expect("utf8"), "--verify"]);
    assert_eq!(o.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&o.stderr).contains("motions-00000.parquet"));
}
