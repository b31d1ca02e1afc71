//! Synthetic shards for the train crate's tests and benchmark (the benchmark includes this
//! file with `#[path]`).

use std::path::{Path, PathBuf};

/// Writes `rows` of (caption, pose) as shards of `per_shard` rows into `dir`; returns their paths.
#[allow(dead_code)] // not every includer uses it
pub fn shards_of(
    dir: &Path,
    rows: impl Iterator<Item = (String, [f32; 135])>,
    per_shard: usize,
) -> Vec<PathBuf> {
    shards_with(dir, rows, per_shard, vec![])
}

/// [`shards_of`] with `metadata` in every shard (e.g. the body frame, `tpp.frame`).
#[allow(dead_code)] // not every includer uses it
pub fn shards_with(
    dir: &Path,
    rows: impl Iterator<Item = (String, [f32; 135])>,
    per_shard: usize,
    metadata: Vec<(String, String)>,
) -> Vec<PathBuf> {
    let cfg = dataset::ShardConfig {
        rows_per_shard: per_shard,
        zstd_level: 1,
    };
    let mut w = dataset::ShardWriter::new(dir, cfg, metadata).expect("writer");
    for (i, (caption, pose)) in rows.enumerate() {
        w.push(dataset::PoseRecord {
            key: format!("k{i}"),
            caption,
            image: String::new(),
            pose,
            betas: [0.0; 10],
            camera: [1.0, 0.0, 0.0],
            bbox: [0.0, 0.0, 100.0, 200.0],
            keypoints: [0.0; 51],
            det_score: 1.0,
            width: 100,
            height: 200,
        })
        .expect("push");
    }
    w.finish()
        .expect("finish")
        .iter()
        .map(|s| dir.join(&s.path))
        .collect()
}

/// [`three_poses`]: the prompts, their noise-free poses, the (caption, pose) rows.
#[allow(dead_code)] // not every includer uses it
pub type ThreePoses = (
    [&'static str; 3],
    [[f32; 135]; 3],
    Vec<(String, [f32; 135])>,
);

/// The learnability data: three captions, each its own distinct body pose, 128 rows of each
/// with 5° of noise on every body joint (each joint turned by 5° about a random axis); in the
/// training frame. Returns the prompts, their noise-free poses and the rows.
#[allow(dead_code)] // not every includer uses it
pub fn three_poses(per_prompt: usize) -> ThreePoses {
    use pose::rotation::{axis_angle_to_matrix, matrix_to_6d, sixd_to_matrix};
    let prompts = [
        "a person raises both arms",
        "a person squats down",
        "a person stands with the arms down",
    ];
    let posed = |rot: &[(usize, [f32; 3])]| {
        let mut p = pose::skeleton::rest_pose();
        for (j, aa) in rot {
            p[6 * j..6 * j + 6].copy_from_slice(&matrix_to_6d(&axis_angle_to_matrix(*aa)));
        }
        p[132..135].copy_from_slice(&[0.0, 0.9, 0.0]);
        p
    };
    let targets = [
        posed(&[(16, [0.0, 0.0, 1.3]), (17, [0.0, 0.0, -1.3])]),
        posed(&[
            (1, [-1.5, 0.0, 0.0]),
            (2, [-1.5, 0.0, 0.0]),
            (4, [1.7, 0.0, 0.0]),
            (5, [1.7, 0.0, 0.0]),
            (3, [0.4, 0.0, 0.0]),
        ]),
        posed(&[(16, [0.0, 0.0, -1.3]), (17, [0.0, 0.0, 1.3])]),
    ];
    let mut rng = train::rng::Rng(20_230_601);
    let five = 5f32.to_radians();
    let mut rows = Vec::new();
    for i in 0..3 * per_prompt {
        let k = i % 3;
        let mut p = targets[k];
        for j in 1..22 {
            let axis = [rng.normal(), rng.normal(), rng.normal()];
            let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
            let turn = axis_angle_to_matrix(axis.map(|a| a / n * five));
            let mut d = [0f32; 6];
            d.copy_from_slice(&p[6 * j..6 * j + 6]);
            let m = sixd_to_matrix(&d).expect("a rotation");
            let mut r = [[0f32; 3]; 3];
            for (a, row) in r.iter_mut().enumerate() {
                for (b, v) in row.iter_mut().enumerate() {
                    *v = (0..3).map(|c| m[a][c] * turn[c][b]).sum();
                }
            }
            p[6 * j..6 * j + 6].copy_from_slice(&matrix_to_6d(&r));
        }
        rows.push((prompts[k].to_string(), p));
    }
    (prompts, targets, rows)
}

/// The threads a test's training steps are cut across: every core, as `tpp train` does.
#[allow(dead_code)] // not every includer uses it
pub fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
