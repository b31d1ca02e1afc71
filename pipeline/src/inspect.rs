//! `tpp inspect`: what a shard, a build output or a merged dataset holds, and whether it is
//! intact. The summary and `--verify` stream shard by shard with fixed-size histograms, so they
//! work on datasets far larger than memory.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use dataset::{Dataset, FileInfo, PoseRecord};
use pose_lift::rotation::{rotation_error, sixd_to_matrix};
use pose_lift::skeleton::JOINTS;
use serde::Serialize;

use crate::UserError;

/// A histogram over a fixed range; values outside land in the edge bins.
#[derive(Debug, Clone, Serialize)]
pub struct Histogram {
    /// Lower edge.
    pub lo: f64,
    /// Upper edge.
    pub hi: f64,
    /// Counts per bin.
    pub bins: Vec<u64>,
    /// Values seen.
    pub n: u64,
    /// Smallest value seen.
    pub min: f64,
    /// Largest value seen.
    pub max: f64,
    /// Sum of values (for the mean).
    pub sum: f64,
}

impl Histogram {
    /// An empty histogram of `bins` bins over `[lo, hi)`.
    pub fn new(lo: f64, hi: f64, bins: usize) -> Self {
        Self {
            lo,
            hi,
            bins: vec![0; bins],
            n: 0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
            sum: 0.0,
        }
    }

    /// The bin of value `v`.
    pub fn bin(&self, v: f64) -> usize {
        let k = ((v - self.lo) / (self.hi - self.lo) * self.bins.len() as f64).floor();
        (k.max(0.0) as usize).min(self.bins.len() - 1)
    }

    /// Adds a value (non-finite values are not counted).
    pub fn add(&mut self, v: f64) {
        if !v.is_finite() {
            return;
        }
        let b = self.bin(v);
        self.bins[b] += 1;
        self.n += 1;
        self.min = self.min.min(v);
        self.max = self.max.max(v);
        self.sum += v;
    }

    /// The value below which a fraction `q` of the values fall (bin-centre resolution).
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.n == 0 {
            return None;
        }
        let target = (q * self.n as f64).ceil().max(1.0) as u64;
        let width = (self.hi - self.lo) / self.bins.len() as f64;
        let mut acc = 0;
        for (i, c) in self.bins.iter().enumerate() {
            acc += c;
            if acc >= target {
                return Some((self.lo + (i as f64 + 0.5) * width).clamp(self.min, self.max));
            }
        }
        Some(self.max)
    }

    fn stats(&self) -> serde_json::Value {
        if self.n == 0 {
            return serde_json::json!({"n": 0});
        }
        serde_json::json!({
            "n": self.n, "min": self.min, "p05": self.quantile(0.05), "p50": self.quantile(0.5),
            "p95": self.quantile(0.95), "max": self.max, "mean": self.sum / self.n as f64,
        })
    }
}

/// Distributions over every row of a dataset.
#[derive(Debug, Clone, Serialize)]
pub struct Distributions {
    /// Person scores.
    pub det_score: Histogram,
    /// Shorter side of the person box, pixels.
    pub box_short_side: Histogram,
    /// Longer side of the person box, pixels.
    pub box_long_side: Histogram,
    /// Rotation angle of each joint's local rotation, radians.
    pub joint_angle: Vec<Histogram>,
}

impl Default for Distributions {
    fn default() -> Self {
        Self {
            det_score: Histogram::new(0.0, 1.0, 20),
            box_short_side: Histogram::new(0.0, 2048.0, 64),
            box_long_side: Histogram::new(0.0, 4096.0, 64),
            joint_angle: (0..JOINTS)
                .map(|_| Histogram::new(0.0, std::f64::consts::PI, 18))
                .collect(),
        }
    }
}

impl Distributions {
    /// Adds one row.
    pub fn add(&mut self, r: &PoseRecord) {
        self.det_score.add(r.det_score as f64);
        let (w, h) = (
            (r.bbox[2] - r.bbox[0]) as f64,
            (r.bbox[3] - r.bbox[1]) as f64,
        );
        self.box_short_side.add(w.min(h));
        self.box_long_side.add(w.max(h));
        for (j, hist) in self.joint_angle.iter_mut().enumerate() {
            let d: [f32; 6] = r.pose[6 * j..6 * j + 6].try_into().unwrap_or([0.0; 6]);
            if let Some(m) = sixd_to_matrix(&d) {
                let tr = (m[0][0] + m[1][1] + m[2][2]) as f64;
                hist.add(((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos());
            }
        }
    }
}

fn kind(d: &Dataset) -> &'static str {
    match d {
        Dataset::Shard(_) => "shard",
        Dataset::Build(..) => "build",
        Dataset::Merged(..) => "merged",
    }
}

/// Opens a dataset path, as a user error when it is not one.
pub fn open(path: &Path) -> Result<Dataset> {
    dataset::resolve(path).map_err(|e| UserError(format!("{e}")).into())
}

/// Reads one shard, naming it on failure.
fn read(path: &Path) -> Result<Vec<PoseRecord>> {
    dataset::read_shard(path).map_err(|e| UserError(format!("{e}")).into())
}

fn shard_metadata(path: &Path) -> Result<BTreeMap<String, String>> {
    let f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let b =
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| {
            UserError(format!(
                "{}: not a readable Parquet file ({e})",
                path.display()
            ))
        })?;
    Ok(b.metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|kv| {
            kv.iter()
                .filter(|k| k.key != "ARROW:schema")
                .map(|k| (k.key.clone(), k.value.clone().unwrap_or_default()))
                .collect()
        })
        .unwrap_or_default())
}

/// The summary of a dataset.
pub fn summary(d: &Dataset) -> Result<serde_json::Value> {
    let mut dist = Distributions::default();
    let mut rows = 0u64;
    let mut bytes = 0u64;
    let shards = d.shards();
    for (p, _) in &shards {
        bytes += std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
        for r in read(p)? {
            rows += 1;
            dist.add(&r);
        }
    }
    let schema: Vec<serde_json::Value> = dataset::shard_schema()
        .fields()
        .iter()
        .map(|f| serde_json::json!({"name": f.name(), "type": f.data_type().to_string()}))
        .collect();
    let (counts, models, config) = match d {
        Dataset::Shard(p) => {
            let meta = shard_metadata(p)?;
            let build: serde_json::Value = meta
                .get("tpp.build")
                .and_then(|s| serde_json::from_str(s).ok())
                .unwrap_or_default();
            (
                serde_json::Value::Null,
                build.clone(),
                build["settings"].clone(),
            )
        }
        Dataset::Build(_, m) => (
            serde_json::to_value(&m.counts)?,
            m.models.clone(),
            m.config.clone(),
        ),
        Dataset::Merged(_, m) => (
            serde_json::to_value(&m.counts)?,
            m.models.clone(),
            m.config.clone(),
        ),
    };
    let acceptance = match (counts["accepted"].as_u64(), counts["rows_read"].as_u64()) {
        (Some(a), Some(n)) if n > 0 => serde_json::json!(a as f64 / n as f64),
        _ => serde_json::Value::Null,
    };
    let angles: BTreeMap<&str, serde_json::Value> = pose_lift::skeleton::NAMES
        .iter()
        .zip(&dist.joint_angle)
        .map(|(n, h)| (*n, serde_json::json!({"p50": h.quantile(0.5), "p95": h.quantile(0.95), "max": if h.n > 0 { h.max } else { 0.0 }})))
        .collect();
    Ok(serde_json::json!({
        "kind": kind(d),
        "rows": rows,
        "shards": shards.len(),
        "bytes": bytes,
        "schema": schema,
        "counts": counts,
        "acceptance_rate": acceptance,
        "det_score": dist.det_score.stats(),
        "box_short_side": dist.box_short_side.stats(),
        "box_long_side": dist.box_long_side.stats(),
        "joint_angle_rad": angles,
        "models": models,
        "config": config,
    }))
}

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
        let name = pose_lift::skeleton::NAMES[j];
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
                other => crate::models::error_chain(&other),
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
                    message: format!("{e:#}"),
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
        return Err(UserError(format!("no row with key `{k}`")).into());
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
        Dataset::Merged(..) | Dataset::Shard(_) => None,
    };
    from.ok_or_else(|| {
        UserError("this dataset does not record its images folder: pass --images DIR".into()).into()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_quantiles_and_edges() {
        let mut h = Histogram::new(0.0, 1.0, 10);
        for v in [0.05, 0.15, 0.15, 0.95, 2.0, f64::NAN] {
            h.add(v);
        }
        assert_eq!(h.n, 5);
        assert_eq!(h.bins, vec![1, 2, 0, 0, 0, 0, 0, 0, 0, 2]);
        let q = |x: f64| h.quantile(x).expect("values");
        assert!((q(0.5) - 0.15).abs() < 1e-12);
        assert!((q(1.0) - 0.95).abs() < 1e-12);
        assert_eq!(h.max, 2.0);
        assert_eq!(Histogram::new(0.0, 1.0, 4).quantile(0.5), None);
    }

    #[test]
    fn a_row_with_a_bent_rotation_and_a_nan_is_reported_with_its_key() {
        let mut r = PoseRecord {
            key: "k".into(),
            caption: "c".into(),
            image: "i".into(),
            pose: pose_lift::skeleton::rest_pose(),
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
