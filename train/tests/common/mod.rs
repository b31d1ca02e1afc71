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
