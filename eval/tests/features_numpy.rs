//! The 263-d feature conversion against an independent NumPy implementation of HumanML3D's
//! `process_file` (tests/oracle/hml_features.py) on generated motions — a walk (alternating foot
//! contacts), a turn in place (yaw velocity), a jump (both feet in the air) — and the round
//! trip through `recover_from_ric` back to the processed positions.

mod common;

use std::path::Path;
use std::process::Command;

use eval::features::{self, FEET_THRESHOLD, Frame, JOINTS};

fn load(path: &Path) -> (Vec<usize>, Vec<f64>) {
    let bytes = std::fs::read(path).expect("npy");
    let a = dataset::npz::parse_npy(&bytes).expect("parse");
    (a.shape.clone(), a.to_f64().expect("floats").into_owned())
}

fn frames(v: &[f64]) -> Vec<Frame> {
    v.chunks_exact(JOINTS * 3)
        .map(|c| std::array::from_fn(|j| [c[j * 3], c[j * 3 + 1], c[j * 3 + 2]]))
        .collect()
}

#[test]
fn features_and_their_recovery_equal_the_numpy_reference() {
    let dir = tempfile::tempdir().expect("tmp");
    let o = Command::new(common::python())
        .arg(common::oracle("hml_features.py"))
        .arg("make")
        .arg(dir.path())
        .output()
        .expect("python (scripts/setup.sh)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, t) = load(&dir.path().join("target.npy"));
    let target = features::offsets(&frames(&t)[0]);
    for name in ["walk", "turn", "jump"] {
        let (shape, j) = load(&dir.path().join(format!("{name}.npy")));
        assert_eq!(shape[1..], [JOINTS, 3]);
        let p = features::features(&frames(&j), &target, FEET_THRESHOLD).expect(name);
        let (fshape, want) = load(&dir.path().join(format!("{name}.features.npy")));
        assert_eq!(
            fshape,
            [shape[0] - 1, eval::FEATURES],
            "T frames give T - 1 rows"
        );
        assert_eq!(p.rows.len(), want.len());
        let (mut worst, mut at) = (0.0f64, 0);
        for (k, (a, b)) in p.rows.iter().zip(&want).enumerate() {
            let d = (f64::from(*a) - b).abs();
            if d > worst {
                (worst, at) = (d, k);
            }
        }
        assert!(
            worst < 1e-5,
            "{name}: row {} dim {} differs by {worst:e}",
            at / eval::FEATURES,
            at % eval::FEATURES
        );
        let (_, pos) = load(&dir.path().join(format!("{name}.positions.npy")));
        let pos = frames(&pos);
        let flat = |f: &[Frame]| f.iter().flatten().flatten().copied().collect::<Vec<f64>>();
        let d = flat(&p.positions)
            .iter()
            .zip(flat(&pos))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(d < 1e-9, "{name}: processed positions differ by {d:e}");
        let rec = features::recover_from_ric(&p.rows);
        let d = flat(&rec)
            .iter()
            .zip(flat(&pos[..pos.len() - 1]))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(d < 1e-5, "{name}: recover_from_ric misses by {d:e}");
        let col = |k: usize| {
            p.rows
                .iter()
                .skip(k)
                .step_by(eval::FEATURES)
                .copied()
                .collect::<Vec<f32>>()
        };
        let contacts = col(259);
        match name {
            "walk" | "jump" => assert!(
                contacts.contains(&0.0) && contacts.contains(&1.0),
                "{name}: the left foot both planted and moving"
            ),
            _ => assert!(
                col(0).iter().any(|v| v.abs() > 1e-3),
                "turn: a yaw velocity"
            ),
        }
    }
}

#[test]
fn motions_that_cannot_be_converted_are_refused_with_the_reason() {
    let rest: Frame = std::array::from_fn(|j| features::RAW_OFFSETS[j].map(|x| x * 0.1 * j as f64));
    let target = features::offsets(&rest);
    let e = features::features(&[rest], &target, FEET_THRESHOLD).expect_err("one frame");
    assert!(e.contains("at least 2"), "{e}");
    let mut bad = rest;
    bad[5][1] = f64::NAN;
    let e = features::features(&[rest, bad], &target, FEET_THRESHOLD).expect_err("NaN");
    assert!(e.contains("finite"), "{e}");
    let mut flat = rest;
    flat[4] = flat[1];
    let e = features::features(&[rest, flat], &target, FEET_THRESHOLD).expect_err("bone 0");
    assert!(e.contains("joint 4 sits on its parent 1"), "{e}");
}
