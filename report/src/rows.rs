//! Picking rows out of a dataset: the first N, one by key, or all in turn.

use std::path::{Path, PathBuf};

use dataset::{Dataset, PoseRecord};

use crate::summary::read;
use crate::{Error, Result};

/// Finds the rows to print: the first `n`, or the one with `key`.
pub fn select(d: &Dataset, n: Option<usize>, key: Option<&str>) -> Result<Vec<PoseRecord>> {
    let mut out = Vec::new();
    for (p, _) in d.shards() {
        for r in read(&p)? {
            match key {
                Some(k) if r.key == k => return Ok(vec![r]),
                Some(_) => {}
                None => {
                    if out.len() >= n.unwrap_or(0) {
                        return Ok(out);
                    }
                    out.push(r);
                }
            }
        }
    }
    if let Some(k) = key {
        return Err(Error::User(format!("no row with key `{k}`")));
    }
    Ok(out)
}

/// One row as JSON (every column).
pub fn row_json(r: &PoseRecord) -> serde_json::Value {
    serde_json::json!({
        "key": r.key, "caption": r.caption, "image": r.image,
        "pose": r.pose.to_vec(), "betas": r.betas, "camera": r.camera, "bbox": r.bbox,
        "keypoints": r.keypoints.to_vec(), "det_score": r.det_score, "width": r.width, "height": r.height,
    })
}

/// The images folder a dataset's rows are relative to (from its manifest), unless overridden.
pub fn images_dir(d: &Dataset, flag: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = flag {
        return Ok(p.to_path_buf());
    }
    let from = match d {
        Dataset::Build(_, m) => m.inputs["images"].as_str().map(PathBuf::from),
        Dataset::Merged(..) | Dataset::Shard(_) | Dataset::Files(..) => None,
    };
    from.ok_or_else(|| {
        Error::User("this dataset does not record its images folder: pass --images DIR".into())
    })
}

/// Every shard's rows in turn (for the plot).
pub fn for_each_row(d: &Dataset, mut f: impl FnMut(&PoseRecord)) -> Result<()> {
    for (p, _) in d.shards() {
        for r in read(&p)? {
            f(&r);
        }
    }
    Ok(())
}
