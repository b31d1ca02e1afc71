//! `tpp eval motion` on a generated HumanML3D-layout tree and a random evaluator in the original
//! key layout (tests/oracle/t2m.py): embeddings against an independent NumPy forward pass,
//! reports that repeat under a seed, other models' motions by name, and bad inputs refused by
//! name before any embedding.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::common::{Bounded, assert_plain, hold_lock, python, root, s, tpp};

fn oracle(args: &[&std::ffi::OsStr]) -> Output {
    let o = Command::new(python())
        .arg(root().join("tests/oracle/t2m.py"))
        .args(args)
        .output_bounded()
        .expect("python");
    assert!(
        o.status.success(),
        "oracle: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

pub(crate) struct Tree {
    dir: tempfile::TempDir,
    expected: serde_json::Value,
}

impl Tree {
    pub(crate) fn new() -> Tree {
        let dir = tempfile::tempdir().expect("tmp");
        let o = oracle(&["make".as_ref(), dir.path().as_os_str()]);
        let expected = serde_json::from_slice(&o.stdout).expect("oracle json");
        Tree { dir, expected }
    }
    pub(crate) fn p(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }
    /// `tpp eval motion --evaluator … --humanml3d …` and `more`, with small replications.
    pub(crate) fn eval(&self, more: &[&str]) -> Output {
        let (ev, hml) = (self.p("evaluator"), self.p("HumanML3D"));
        let mut args: Vec<&std::ffi::OsStr> = vec![
            "eval".as_ref(),
            "motion".as_ref(),
            "--evaluator".as_ref(),
            ev.as_os_str(),
            "--humanml3d".as_ref(),
            hml.as_os_str(),
            "--diversity-pairs".as_ref(),
            "20".as_ref(),
            "-q".as_ref(),
        ];
        args.extend(more.iter().map(std::ffi::OsStr::new));
        tpp(&args)
    }
}

fn ok(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("json report")
}

fn refused(o: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    for n in needles {
        assert!(err.contains(n), "`{n}` not in: {err}");
    }
    assert_plain(&err);
}

#[test]
fn reference_embeddings_match_numpy_and_a_seed_repeats_the_report() {
    let t = Tree::new();
    let (emb, md) = (t.p("emb.npz"), t.p("report.md"));
    let r = ok(&t.eval(&[
        "--reference",
        "--replications",
        "2",
        "--embeddings",
        s(&emb),
        "--out",
        s(&md),
        "--json",
    ]));
    oracle(&["embed".as_ref(), t.dir.path().as_os_str(), emb.as_os_str()]);
    assert_eq!(r["examples"], t.expected["examples"]);
    assert_eq!(r["left_out"], t.expected["left_out"]);
    assert_eq!(r["protocol"], "mdm");
    let rows = r["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0]["name"], "Real motion");
    assert_eq!(
        rows[0]["samples"], 64,
        "92 examples: two full batches of 32"
    );
    let top: Vec<f64> = (0..3)
        .map(|k| rows[0]["r_precision"][k]["mean"].as_f64().expect("r"))
        .collect();
    assert!(
        top[0] <= top[1] && top[1] <= top[2] && top[2] <= 1.0,
        "{top:?}"
    );
    for m in ["fid", "mm_dist", "diversity"] {
        assert!(rows[0][m]["mean"].as_f64().expect(m) > 0.0, "{m}");
    }
    let text = std::fs::read_to_string(&md).expect("report.md");
    assert!(text.contains("| Real motion |"), "{text}");
    assert!(
        text.contains(r["evaluator_sha256"].as_str().expect("sha")),
        "{text}"
    );
    let again = ok(&t.eval(&["--reference", "--replications", "2", "--json"]));
    assert_eq!(
        again["rows"], r["rows"],
        "the same seed gives the same numbers"
    );
    let other = ok(&t.eval(&[
        "--reference",
        "--replications",
        "2",
        "--seed",
        "1",
        "--json",
    ]));
    assert_ne!(other["rows"], r["rows"], "another seed draws other batches");
}

#[test]
fn another_models_motions_are_read_by_example_name() {
    let t = Tree::new();
    let emb = t.p("emb.npz");
    let motions = t.p("motions");
    let r = ok(&t.eval(&[
        "--motions",
        s(&motions),
        "--name",
        "Copy",
        "--replications",
        "1",
        "--embeddings",
        s(&emb),
        "--json",
    ]));
    let rows = r["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["name"], "Copy");
    // The embeddings are of the files in --motions (the oracle reads them there).
    oracle(&[
        "embed".as_ref(),
        t.dir.path().as_os_str(),
        emb.as_os_str(),
        motions.as_os_str(),
    ]);
    // Joint positions [T, 22, 3]: converted to features (HumanML3D's process_file, the target
    // skeleton from new_joints/) before the encoders; the oracle converts with NumPy.
    let joints = t.p("joints");
    let r = ok(&t.eval(&[
        "--motions",
        s(&joints),
        "--replications",
        "1",
        "--embeddings",
        s(&emb),
        "--overwrite",
        "--json",
    ]));
    assert_eq!(r["rows"][1]["name"], "joints");
    oracle(&[
        "embed".as_ref(),
        t.dir.path().as_os_str(),
        emb.as_os_str(),
        joints.as_os_str(),
    ]);
    // One example's motion missing: refused naming it and how many.
    let gone = std::fs::read_dir(&motions)
        .expect("ls")
        .map(|e| e.expect("entry").path())
        .find(|p| p.to_string_lossy().contains('#'))
        .expect("a sub-range example");
    std::fs::remove_file(&gone).expect("rm");
    let name = gone
        .file_name()
        .expect("name")
        .to_string_lossy()
        .into_owned();
    let n = t.expected["examples"].as_u64().expect("examples");
    let count = format!("1 of {n} test examples have no motion file");
    refused(&t.eval(&["--motions", s(&motions)]), &[&count, &name]);
}

#[test]
fn bad_evaluators_splits_and_outputs_are_refused_by_name_before_any_work() {
    let t = Tree::new();
    let md = t.p("report.md");
    // A wrong tensor shape, with the manifest's sha256 updated to match.
    let o = Command::new(python())
        .arg("-c")
        .arg(
            r#"
import hashlib, json, sys, numpy as np
from safetensors.numpy import load_file, save_file
d = sys.argv[1]
p = d + "/motion_encoder.safetensors"
t = load_file(p); t["hidden"] = np.zeros((2, 1, 1000), np.float32); save_file(t, p)
m = json.load(open(d + "/manifest.json"))
m["files"]["motion_encoder.safetensors"] = hashlib.sha256(open(p, "rb").read()).hexdigest()
json.dump(m, open(d + "/manifest.json", "w"))
"#,
        )
        .arg(t.p("evaluator"))
        .output_bounded()
        .expect("python");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    refused(
        &t.eval(&["--reference", "--out", s(&md)]),
        &[
            "motion_encoder.safetensors",
            "`hidden`",
            "[2, 1, 1000]",
            "[2, 1, 1024]",
        ],
    );
    // The converter refuses a checkpoint without one of the three encoders, naming it.
    let t2m = t.p("checkpoints/t2m");
    let o = Command::new(python())
        .arg("-c")
        .arg(
            r#"
import subprocess, sys, torch
p = sys.argv[1] + "/text_mot_match/model/finest.tar"
ck = torch.load(p, weights_only=True); del ck["motion_encoder"]; torch.save(ck, p)
r = subprocess.run([sys.executable, sys.argv[2], "--t2m", sys.argv[1], "--glove", sys.argv[3],
                    "--out", sys.argv[4]], capture_output=True, text=True)
print(r.returncode, r.stderr)
"#,
        )
        .arg(&t2m)
        .arg(crate::common::root().join("scripts/t2m_to_safetensors.py"))
        .arg(t.p("glove"))
        .arg(t.p("evaluator-2"))
        .output_bounded()
        .expect("python");
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(
        said.starts_with("1 ") && said.contains("has no motion_encoder"),
        "{said}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // Inputs that would run code when unpickled (a harmless `touch`): a checkpoint with a
    // pickled object beside its tensors, a GloVe index with one. Each refused, exit 1, naming
    // what it asked for; nothing of either runs.
    let marker = t.p("ran-code");
    let r = crate::common::py_json(
        r#"
import json, os, pickle, shutil, subprocess, sys, torch
t2m, script, glove, out, marker = sys.argv[1:6]
class Payload:
    def __reduce__(self):
        return (os.system, ("touch " + marker,))
def run(t, g):
    r = subprocess.run([sys.executable, script, "--t2m", t, "--glove", g, "--out", out],
                       capture_output=True, text=True)
    return [r.returncode, r.stderr]
evil_t2m, evil_glove = out + "-t2m", out + "-glove"
shutil.copytree(t2m, evil_t2m)
shutil.copytree(glove, evil_glove)
p = evil_t2m + "/text_mot_match/model/finest.tar"
ck = torch.load(p, weights_only=True)
ck["epoch"] = Payload()
torch.save(ck, p)
with open(evil_glove + "/our_vab_idx.pkl", "wb") as f:
    pickle.dump({"walk": Payload()}, f)
print(json.dumps({"tar": run(evil_t2m, glove), "pkl": run(t2m, evil_glove),
                  "ran": os.path.exists(marker)}))
"#,
        &[
            &t2m,
            &crate::common::root().join("scripts/t2m_to_safetensors.py"),
            &t.p("glove"),
            &t.p("evaluator-3"),
            &marker,
        ],
    );
    assert_eq!(r["ran"], false, "no code of the pickles ran: {r}");
    for (what, said) in [
        ("tar", "finest.tar holds more than weights"),
        ("pkl", "our_vab"),
    ] {
        assert_eq!(r[what][0], 1, "{r}");
        let err = r[what][1].as_str().unwrap_or_default();
        assert!(
            err.contains(said) && err.contains("system"),
            "{what}: {err}"
        );
    }
    assert!(!t.p("evaluator-3").join("manifest.json").exists());
    // A file altered after conversion: its sha256 no longer matches.
    std::fs::write(t.p("evaluator/std.npy"), b"not the file").expect("write");
    refused(
        &t.eval(&["--reference", "--out", s(&md)]),
        &["std.npy", "sha256"],
    );
    // Not an evaluator folder at all: says how to make one.
    let o = tpp(&[
        "eval",
        "motion",
        "--evaluator",
        s(&t.p("HumanML3D")),
        "--humanml3d",
        s(&t.p("HumanML3D")),
        "--reference",
    ]);
    refused(&o, &["not an evaluator folder", "t2m_to_safetensors.py"]);
    std::fs::remove_file(t.p("evaluator/text_encoder.safetensors")).expect("rm");
    refused(&t.eval(&["--reference"]), &["text_encoder.safetensors"]);
    assert!(!md.exists(), "nothing written by a refused run");

    let t = Tree::new();
    let split = t.p("HumanML3D/test.txt");
    let original = std::fs::read_to_string(&split).expect("split");
    // A clip named twice (a split naming one clip 2M times held 2M copies of its features).
    let first = original.lines().next().expect("a clip").to_string();
    std::fs::write(&split, format!("{original}{first}\n")).expect("write");
    refused(
        &t.eval(&["--reference"]),
        &["test.txt", &format!("names clip {first} twice")],
    );
    let mut ids = original.clone();
    ids.push_str("999999\n");
    std::fs::write(&split, ids).expect("write");
    refused(&t.eval(&["--reference"]), &["new_joint_vecs/999999.npy"]);
    std::fs::write(&split, "../outside\n").expect("write");
    refused(
        &t.eval(&["--reference"]),
        &["`../outside` is not a clip id"],
    );
    refused(
        &t.eval(&["--reference", "--out", s(&t.p("HumanML3D/report.md"))]),
        &["outputs never land on inputs"],
    );
    // Every input is protected from the outputs: --out as the --target-skeleton file.
    std::fs::write(&split, &original).expect("restore");
    let skeleton = t.p("skeleton.npy");
    std::fs::write(&skeleton, b"kept").expect("write");
    refused(
        &t.eval(&[
            "--reference",
            "--target-skeleton",
            s(&skeleton),
            "--out",
            s(&skeleton),
            "--overwrite",
        ]),
        &["over the --target-skeleton file"],
    );
    assert_eq!(std::fs::read(&skeleton).expect("read"), b"kept");
}

#[test]
fn a_stage2_run_is_generated_once_per_caption_resumed_and_scored_with_multimodality() {
    let t = Tree::new();
    let run = t.p("run");
    let o = crate::common::train_motion(&run, &["--steps", "3"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let generated = t.p("generated");
    let args = [
        "--run",
        s(&run),
        "--generated",
        s(&generated),
        "--steps",
        "3",
        "--replications",
        "1",
        "--mm-texts",
        "3",
        "--mm-repeats",
        "11",
        "--json",
    ];
    let r = ok(&t.eval(&args));
    let rows = r["rows"].as_array().expect("rows");
    assert_eq!(rows[1]["name"], "run");
    assert!(rows[1]["multimodality"]["mean"].as_f64().expect("mm") > 0.0);
    assert!(
        rows[0]["multimodality"].is_null(),
        "no MultiModality for the real motions"
    );
    assert_eq!(
        r["generation"]["max_frames"], 1024,
        "the model's, not the training window"
    );
    // One file per caption of every example, and 3 × 11 for MultiModality.
    let files: Vec<PathBuf> = std::fs::read_dir(&generated)
        .expect("ls")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "npy"))
        .collect();
    let mm = files
        .iter()
        .filter(|p| p.to_string_lossy().contains('@'))
        .count();
    assert_eq!(mm, 33);
    assert!(files.len() > 33 + t.expected["examples"].as_u64().expect("n") as usize);
    // A caption's motion has its example's length in feature rows (one frame more generated).
    let clip = files
        .iter()
        .find(|p| !p.to_string_lossy().contains('@'))
        .expect("a caption's file");
    let id = clip.file_stem().expect("stem").to_string_lossy();
    let id = id.split('#').next().expect("id");
    let truth = std::fs::read(t.p(&format!("HumanML3D/new_joint_vecs/{id}.npy"))).expect("gt");
    let truth = dataset::npz::parse_npy(&truth).expect("npy").shape;
    let a = dataset::npz::parse_npy(&std::fs::read(clip).expect("read")).expect("npy");
    assert_eq!(a.shape[1], 263);
    assert!(
        (40..=truth[0]).contains(&a.shape[0]),
        "{:?} vs {truth:?}",
        a.shape
    );
    // Interrupted generation: the missing files come back byte for byte, the report the same.
    let kept: Vec<(PathBuf, Vec<u8>)> = files
        .iter()
        .take(3)
        .map(|p| (p.clone(), std::fs::read(p).expect("read")))
        .collect();
    for (p, _) in &kept {
        std::fs::remove_file(p).expect("rm");
    }
    let again = ok(&t.eval(&args));
    assert_eq!(again["rows"], r["rows"]);
    for (p, b) in &kept {
        assert_eq!(
            &std::fs::read(p).expect("regenerated"),
            b,
            "{}",
            p.display()
        );
    }
    // Other settings into the same folder: refused, nothing replaced.
    let mut other = args.to_vec();
    other.extend(["--guidance", "2"]);
    refused(&t.eval(&other), &["other settings", "settings.json"]);
    // The generated folder may not sit inside an input.
    let mut inside = args.to_vec();
    let into_run = run.join("gen");
    inside[3] = s(&into_run);
    refused(&t.eval(&inside), &["overlaps the run folder"]);
    // A second evaluation generating into the folder while one holds it: refused.
    let lock = hold_lock(&generated.join(".tpp-lock"));
    refused(&t.eval(&args), &["another tpp eval motion is writing to"]);
    drop(lock);
    // A generated file replaced by a link out of the folder: refused, not followed.
    let (victim, _) = &kept[0];
    std::fs::remove_file(victim).expect("rm");
    std::os::unix::fs::symlink(
        t.p("HumanML3D/new_joint_vecs").join(format!("{id}.npy")),
        victim,
    )
    .expect("ln");
    refused(&t.eval(&args), &["symbolic link"]);
    // A file as --generated is the user's mistake (exit 1), not a failure while running.
    let file = t.p("a-file");
    std::fs::write(&file, b"mine").expect("write");
    let mut on_file = args.to_vec();
    on_file[3] = s(&file);
    refused(&t.eval(&on_file), &["is not a folder"]);
    assert_eq!(std::fs::read(&file).expect("read"), b"mine");
}

/// One example of the generated tree: its `--motions` name, the key `tpp motion import` gives
/// its SMPL motion, and its frames.
struct Named {
    name: String,
    key: String,
    frames: usize,
}

fn named(t: &Tree) -> Vec<Named> {
    let mut out: Vec<Named> = std::fs::read_dir(t.p("motions"))
        .expect("ls")
        .map(|e| {
            let p = e.expect("entry").path();
            let name = p.file_stem().expect("stem").to_string_lossy().into_owned();
            let frames = dataset::npz::parse_npy(&std::fs::read(&p).expect("read"))
                .expect("npy")
                .shape[0];
            let key = match name.split_once('#') {
                None => name.clone(),
                Some((id, line)) => {
                    let text = std::fs::read_to_string(t.p(&format!("HumanML3D/texts/{id}.txt")))
                        .expect("text");
                    let l: usize = line.parse().expect("line");
                    let f: Vec<&str> = text.lines().nth(l).expect("line").split('#').collect();
                    format!("{id}@{}-{}", f[2], f[3])
                }
            };
            Named { name, key, frames }
        })
        .collect();
    out.sort_by(|a, b| a.name.cmp(&b.name));
    out
}

/// A walk with a turning root and a swinging knee, as AMASS axis-angle frames (z up).
fn smpl_walk(frames: usize, phase: f64) -> Vec<pose::frame::SmplFrame> {
    (0..frames)
        .map(|i| {
            let t = i as f64 / 20.0;
            let mut body = [[0.0; 3]; 21];
            body[3] = [0.6 * (t * 5.0 + phase).sin(), 0.0, 0.0]; // joint 4, the left knee
            body[4] = [0.4 * (t * 5.0 + phase).cos(), 0.0, 0.0];
            pose::frame::SmplFrame {
                root: [0.0, 0.0, 0.3 * t + phase],
                body,
                trans: [0.2 * t, 1.1 * t, 0.9],
            }
        })
        .collect()
}

fn write_amass(path: &Path, frames: &[pose::frame::SmplFrame]) {
    use dataset::npz::Array;
    let t = frames.len();
    let mut poses = vec![0.0f64; t * 156];
    let mut trans = Vec::with_capacity(t * 3);
    for (i, f) in frames.iter().enumerate() {
        poses[i * 156..i * 156 + 3].copy_from_slice(&f.root);
        for (j, b) in f.body.iter().enumerate() {
            poses[i * 156 + 3 + 3 * j..i * 156 + 6 + 3 * j].copy_from_slice(b);
        }
        trans.extend_from_slice(&f.trans);
    }
    dataset::npz::write(
        path,
        &[
            (
                "poses",
                Array::F64 {
                    shape: &[t, 156],
                    data: &poses,
                },
            ),
            (
                "trans",
                Array::F64 {
                    shape: &[t, 3],
                    data: &trans,
                },
            ),
            (
                "betas",
                Array::F64 {
                    shape: &[16],
                    data: &[0.0; 16],
                },
            ),
            (
                "mocap_framerate",
                Array::F64 {
                    shape: &[],
                    data: &[20.0],
                },
            ),
        ],
    )
    .expect("write npz");
}

pub(crate) fn embeddings(path: &Path) -> (Vec<String>, Vec<f64>) {
    let a = dataset::npz::read(path, 1 << 30).expect("embeddings");
    let keys = match &a["key"].values {
        dataset::npz::Values::Str(k) => k.clone(),
        v => panic!("keys: {v:?}"),
    };
    (keys, a["motion"].to_f64().expect("motion").into_owned())
}

#[test]
fn make_an_animations_protocol_converts_the_real_motions_from_smpl_like_the_samples() {
    let t = Tree::new();
    // The split's SMPL motions as `tpp motion import` keys them, one shard; and the same
    // motions brought to 197 frames by hand (the last frame repeated), as AMASS files.
    let (truth, held) = (t.p("truth"), t.p("held"));
    std::fs::create_dir_all(&truth).expect("mkdir");
    std::fs::create_dir_all(&held).expect("mkdir");
    let examples = named(&t);
    let mut records = Vec::new();
    for (k, e) in examples.iter().enumerate() {
        let frames = smpl_walk(e.frames, k as f64 * 0.37);
        let mut padded = frames.clone();
        padded.resize(197, *frames.last().expect("frames"));
        write_amass(&held.join(format!("{}.npz", e.name)), &padded);
        records.push(dataset::motion::MotionRecord {
            key: e.key.clone(),
            split: "test".into(),
            source: format!("X/{}.npz", e.name),
            start_frame: 0,
            end_frame: e.frames as i32,
            mirrored: e.name.starts_with('M'),
            fps: 20.0,
            pose: frames
                .iter()
                .map(|f| pose::frame::smpl_to_pose(f, pose::frame::Frame::AmassZUp))
                .collect(),
            betas: [0.0; 10],
            captions: vec!["a caption".into()],
            tokens: vec!["a/DET".into()],
        });
    }
    let shard = truth.join("motions-00000.parquet");
    let write = |rows: &[dataset::motion::MotionRecord]| {
        let bytes = dataset::motion::encode_motion_shard(rows, 3, &[]).expect("encode");
        std::fs::write(&shard, bytes).expect("write shard");
    };
    write(&records);
    let (e1, e2, md) = (t.p("e1.npz"), t.p("e2.npz"), t.p("maa.md"));
    let r = ok(&t.eval(&[
        "--protocol",
        "maa",
        "--truth-motions",
        s(&truth),
        "--reference",
        "--replications",
        "1",
        "--embeddings",
        s(&e1),
        "--out",
        s(&md),
        "--json",
    ]));
    assert_eq!(r["protocol"], "maa");
    assert_eq!(r["examples"], t.expected["examples"]);
    assert_eq!(r["rows"][0]["samples"], 64);
    assert!(
        std::fs::read_to_string(&md)
            .expect("md")
            .contains("protocol: maa")
    );
    // The real motions' embeddings are those of the same motions held to 197 frames by hand
    // and read as any model's AMASS files: one conversion for both sides.
    ok(&t.eval(&[
        "--motions",
        s(&held),
        "--replications",
        "1",
        "--embeddings",
        s(&e2),
        "--json",
    ]));
    let ((k1, m1), (k2, m2)) = (embeddings(&e1), embeddings(&e2));
    assert_eq!(k1, k2);
    assert_eq!(m1.len(), k1.len() * 512);
    let worst = m1
        .iter()
        .zip(&m2)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-5, "{worst}");
    // A missing real motion is refused with the count and its key; one at another frame rate
    // with its shard and key; maa without --truth-motions and mdm with it, by the flag.
    let gone = records
        .iter()
        .position(|r| r.key.contains('@'))
        .expect("a sub-range");
    let key = records.remove(gone).key;
    write(&records);
    let maa = [
        "--protocol",
        "maa",
        "--truth-motions",
        s(&truth),
        "--reference",
    ];
    let n = t.expected["examples"].as_u64().expect("examples");
    refused(
        &t.eval(&maa),
        &[&format!("1 of {n} test examples have no motion"), &key],
    );
    records[0].fps = 30.0;
    write(&records);
    refused(
        &t.eval(&maa),
        &[&records[0].key, "30 fps", "motions-00000.parquet"],
    );
    refused(
        &t.eval(&["--protocol", "maa", "--reference"]),
        &["--truth-motions"],
    );
    refused(
        &t.eval(&["--truth-motions", s(&truth), "--reference"]),
        &["--protocol maa only"],
    );
}
