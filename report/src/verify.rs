//! `--verify`: every file against its manifest, the schema and metadata, finite values,
//! orthonormal 6D rotations, boxes and sizes, unique keys, counts that add up. Problems are
//! data ([`Problem`]), each naming the file, row and key.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use dataset::{Dataset, FileInfo, PoseRecord};
use pose::rotation::{rotation_error, sixd_to_matrix};
use pose::skeleton::JOINTS;
use serde::Serialize;

use crate::Result;
use crate::summary::shard_metadata;

/// One problem `--verify` found.
#[derive(Debug, Clone, Serialize)]
pub struct Problem {
    /// The file.
    pub file: PathBuf,
    /// The row (0-based within the file), when the problem is a row's.
    pub row: Option<usize>,
    /// The row's key, when known.
    pub key: Option<String>,
    /// What is wrong.
    pub message: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(r) = self.row {
            write!(f, ": row {r}")?;
        }
        if let Some(k) = &self.key {
            write!(f, " (key {k})")?;
        }
        write!(f, ": {}", self.message)
    }
}

/// Tolerance for the 6D columns' norms and dot product, and for decoded rotations.
pub const ROTATION_TOLERANCE: f32 = 1e-3;

/// Checks one row; problems are pushed to `out`.
fn check_row(file: &Path, i: usize, r: &PoseRecord, out: &mut Vec<Problem>) {
    let mut bad = |m: String| {
        out.push(Problem {
            file: file.to_path_buf(),
            row: Some(i),
            key: Some(r.key.clone()),
            message: m,
        })
    };
    let floats: [(&str, &[f32]); 6] = [
        ("pose", &r.pose),
        ("betas", &r.betas),
        ("camera", &r.camera),
        ("bbox", &r.bbox),
        ("keypoints", &r.keypoints),
        ("det_score", std::slice::from_ref(&r.det_score)),
    ];
    for (name, vals) in floats {
        if let Some(k) = vals.iter().position(|v| !v.is_finite()) {
            bad(format!("{name}[{k}] is {}", vals[k]));
        }
    }
    for j in 0..JOINTS {
        let d: [f32; 6] = r.pose[6 * j..6 * j + 6].try_into().unwrap_or([0.0; 6]);
        let n1 = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let n2 = (d[3] * d[3] + d[4] * d[4] + d[5] * d[5]).sqrt();
        let dot = d[0] * d[3] + d[1] * d[4] + d[2] * d[5];
        let name = pose::skeleton::NAMES[j];
        if (n1 - 1.0).abs() > ROTATION_TOLERANCE
            || (n2 - 1.0).abs() > ROTATION_TOLERANCE
            || dot.abs() > ROTATION_TOLERANCE
        {
            bad(format!(
                "joint {j} ({name}): 6D columns are not orthonormal (|c1| {n1:.4}, |c2| {n2:.4}, c1·c2 {dot:.4})"
            ));
            continue;
        }
        match sixd_to_matrix(&d) {
            Some(m) if rotation_error(&m) <= ROTATION_TOLERANCE => {}
            _ => bad(format!(
                "joint {j} ({name}): 6D does not decode to a proper rotation"
            )),
        }
    }
    if !(r.bbox[0] <= r.bbox[2] && r.bbox[1] <= r.bbox[3]) {
        bad(format!("bbox {:?} has x1 > x2 or y1 > y2", r.bbox));
    }
    if r.width <= 0 || r.height <= 0 {
        bad(format!(
            "image size {}x{} is not positive",
            r.width, r.height
        ));
    }
}

fn check_file(path: &Path, info: &FileInfo, out: &mut Vec<Problem>) -> bool {
    match dataset::check_file(path, info) {
        Ok(()) => true,
        Err(e) => {
            let message = match e {
                dataset::Error::Invalid { detail, .. } => detail,
                other => dataset::error_chain(&other),
            };
            out.push(Problem {
                file: path.to_path_buf(),
                row: None,
                key: None,
                message,
            });
            false
        }
    }
}

/// Checks everything `--verify` promises; returns the problems found (empty when all is well).
pub fn verify(d: &Dataset) -> Result<(u64, Vec<Problem>)> {
    let mut problems = Vec::new();
    let mut seen: HashSet<u128> = HashSet::new();
    let mut rows = 0u64;
    let mut manifest_rows = 0u64;
    for (path, info) in d.shards() {
        if let Some(info) = &info {
            check_file(&path, info, &mut problems);
            manifest_rows += info.rows;
        }
        match shard_metadata(&path) {
            Ok(meta) => {
                let v = meta.get("tpp.schema_version").cloned().unwrap_or_default();
                if v != dataset::SCHEMA_VERSION.to_string() {
                    problems.push(Problem {
                        file: path.clone(),
                        row: None,
                        key: None,
                        message: format!(
                            "metadata tpp.schema_version is `{v}`, expected {}",
                            dataset::SCHEMA_VERSION
                        ),
                    });
                }
                if !meta.contains_key("tpp.schema") {
                    problems.push(Problem {
                        file: path.clone(),
                        row: None,
                        key: None,
                        message: "metadata lacks tpp.schema".into(),
                    });
                }
            }
            Err(e) => {
                problems.push(Problem {
                    file: path.clone(),
                    row: None,
                    key: None,
                    message: e.to_string(),
                });
                continue;
            }
        }
        let recs = match dataset::read_shard(&path) {
            Ok(r) => r,
            Err(e) => {
                problems.push(Problem {
                    file: path.clone(),
                    row: None,
                    key: None,
                    message: format!("cannot read rows: {e}"),
                });
                continue;
            }
        };
        if let Some(info) = &info
            && recs.len() as u64 != info.rows
        {
            problems.push(Problem {
                file: path.clone(),
                row: None,
                key: None,
                message: format!("{} rows, the manifest says {}", recs.len(), info.rows),
            });
        }
        for (i, r) in recs.iter().enumerate() {
            rows += 1;
            check_row(&path, i, r, &mut problems);
            if !seen.insert(dataset::key_hash(&r.key)) {
                problems.push(Problem {
                    file: path.clone(),
                    row: Some(i),
                    key: Some(r.key.clone()),
                    message: "key appears more than once".into(),
                });
            }
        }
    }
    for (path, info) in d.rejected() {
        if check_file(&path, &info, &mut problems) {
            match dataset::read_rejected(&path) {
                Ok(r) if r.len() as u64 == info.rows => {}
                Ok(r) => problems.push(Problem {
                    file: path.clone(),
                    row: None,
                    key: None,
                    message: format!("{} rows, the manifest says {}", r.len(), info.rows),
                }),
                Err(e) => problems.push(Problem {
                    file: path.clone(),
                    row: None,
                    key: None,
                    message: format!("{e}"),
                }),
            }
        }
    }
    let counts = match d {
        Dataset::Build(dir, m) => Some((dir.join("manifest.json"), &m.counts)),
        Dataset::Merged(dir, m) => Some((dir.join("dataset.json"), &m.counts)),
        Dataset::Shard(_) => None,
    };
    if let Some((file, c)) = counts
        && c.accepted != manifest_rows
    {
        problems.push(Problem {
            file,
            row: None,
            key: None,
            message: format!(
                "counts.accepted is {}, the shards listed hold {manifest_rows}",
                c.accepted
            ),
        });
    }
    Ok((rows, problems))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_with_a_bent_rotation_and_a_nan_is_reported_with_its_key() {
        let mut r = PoseRecord {
            key: "k".into(),
            caption: "c".into(),
            image: "i".into(),
            pose: pose::skeleton::rest_pose(),
            betas: [0.0; 10],
            camera: [1.0, 0.0, 0.0],
            bbox: [0.0, 0.0, 10.0, 10.0],
            keypoints: [0.0; 51],
            det_score: 0.9,
            width: 10,
            height: 10,
        };
        let mut out = Vec::new();
        check_row(Path::new("s.parquet"), 3, &r, &mut out);
        assert!(out.is_empty(), "{out:?}");
        r.pose[6 * 4] = 1.2; // joint 4's first column no longer unit length
        r.betas[2] = f32::NAN;
        check_row(Path::new("s.parquet"), 3, &r, &mut out);
        let text: Vec<String> = out.iter().map(|p| p.to_string()).collect();
        assert_eq!(text.len(), 2, "{text:?}");
        assert!(
            text[0].starts_with("s.parquet: row 3 (key k): betas[2] is NaN"),
            "{text:?}"
        );
        assert!(text[1].contains("joint 4 (left_knee)"), "{text:?}");
    }
}
