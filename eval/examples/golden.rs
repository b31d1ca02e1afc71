//! Checks tpp's HumanML3D conversion against a clip of your HumanML3D (or the two the
//! HumanML3D repository ships, `012314`): `recover_from_ric` of its `new_joint_vecs` file
//! against its `new_joints` file, and the features of those joints (HumanML3D's skeleton
//! already, on the floor, facing +z) against its features.
//!
//! `cargo run --release -p eval --example golden -- NEW_JOINT_VECS.npy NEW_JOINTS.npy`

use eval::features::{self, FEET_THRESHOLD, Frame, JOINTS};

fn load(path: &str) -> (Vec<usize>, Vec<f64>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let a = dataset::npz::parse_npy(&bytes).unwrap_or_else(|e| panic!("{path}: {e}"));
    (
        a.shape.clone(),
        a.to_f64().expect("a float array").into_owned(),
    )
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [vecs, joints] = args.as_slice() else {
        eprintln!("usage: golden NEW_JOINT_VECS.npy NEW_JOINTS.npy");
        std::process::exit(2);
    };
    let (vshape, v) = load(vecs);
    let (jshape, j) = load(joints);
    println!("features {vshape:?}, joints {jshape:?}");
    let rows: Vec<f32> = v.iter().map(|&x| x as f32).collect();
    let rec = features::recover_from_ric(&rows);
    let frames: Vec<Frame> = j
        .chunks_exact(JOINTS * 3)
        .map(|c| std::array::from_fn(|k| [c[k * 3], c[k * 3 + 1], c[k * 3 + 2]]))
        .collect();
    let worst = rec
        .iter()
        .zip(&frames)
        .flat_map(|(a, b)| {
            a.iter()
                .zip(b)
                .flat_map(|(p, q)| p.iter().zip(q).map(|(x, y)| (x - y).abs()))
        })
        .fold(0.0, f64::max);
    println!("recover_from_ric(features) vs joints: max |Δ| = {worst:.2e} m");
    let target = features::offsets(&frames[0]);
    let p = features::features(&frames, &target, FEET_THRESHOLD).expect("convertible");
    let f = eval::FEATURES;
    let n = p.rows.len() / f;
    // The last frames differ by construction: the joints file is one frame shorter than the
    // motion the features were made from, which moves the smoothing's edge.
    for (name, range) in [
        ("root (0..4)", 0..4),
        ("ric (4..67)", 4..67),
        ("rot6d (67..193)", 67..193),
        ("local velocity (193..259)", 193..259),
        ("foot contacts (259..263)", 259..263),
    ] {
        let edge = n.saturating_sub(40);
        let d = (0..edge)
            .flat_map(|t| range.clone().map(move |k| (t, k)))
            .map(|(t, k)| (f64::from(p.rows[t * f + k]) - v[t * f + k]).abs())
            .fold(0.0, f64::max);
        println!("features of the joints vs the file, rows 0..{edge}, {name}: max |Δ| = {d:.2e}");
    }
}
