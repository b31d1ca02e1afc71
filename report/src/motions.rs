//! Inspection of motion data (`tpp motion import`'s output, or one motion shard): the summary
//! (examples, frames, hours, per split and source dataset, mirrored share), `--verify`
//! (files against the manifest, finite values, rotations, normalisation, counts) and the rows
//! for `--render` (a filmstrip, drawn by [`crate::draw::filmstrip`]).

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use dataset::motion::{MotionRecord, read_motion_rejected, read_motion_shard};
use dataset::{FileInfo, MotionManifest};
use pose::{JOINTS, joint_6d};

use crate::verify::{Problem, sixd_problem};
use crate::{Error, Result};

/// Motion data opened for inspection.
#[derive(Debug, Clone)]
pub struct Motions {
    /// The import folder, when it is one.
    pub dir: Option<PathBuf>,
    /// Its `manifest.json`.
    pub manifest: Option<MotionManifest>,
    /// The shards, with what the manifest records of each.
    pub shards: Vec<(PathBuf, Option<FileInfo>)>,
}

/// Whether `path` is motion data: an import folder (`manifest.json` of kind `motions`) or a
/// motion shard.
pub fn is_motions(path: &Path) -> bool {
    dataset::motion::is_motion_data(path)
}

/// Opens an import folder or a motion shard.
pub fn open_motions(path: &Path) -> Result<Motions> {
    if !path.is_dir() {
        return Ok(Motions {
            dir: None,
            manifest: None,
            shards: vec![(path.to_path_buf(), None)],
        });
    }
    let m = MotionManifest::read(path)?;
    Ok(Motions {
        dir: Some(path.to_path_buf()),
        shards: m
            .shards
            .iter()
            .map(|f| (path.join(&f.path), Some(f.clone())))
            .collect(),
        manifest: Some(m),
    })
}

/// Every example in turn.
pub fn for_each_motion(m: &Motions, mut f: impl FnMut(&Path, usize, &MotionRecord)) -> Result<()> {
    for (p, _) in &m.shards {
        for (i, r) in read_motion_shard(p)?.iter().enumerate() {
            f(p, i, r);
        }
    }
    Ok(())
}

/// The example with `key`.
pub fn find_motion(m: &Motions, key: &str) -> Result<MotionRecord> {
    for (p, _) in &m.shards {
        if let Some(r) = read_motion_shard(p)?.into_iter().find(|r| r.key == key) {
            return Ok(r);
        }
    }
    Err(Error::User(format!("no example with key `{key}`")))
}

/// The summary, as JSON.
pub fn motion_summary(m: &Motions) -> Result<MotionSummary> {
    let mut examples = 0u64;
    let mut frames = 0u64;
    let mut seconds = 0f64;
    let mut mirrored = 0u64;
    let mut unconditional = 0u64;
    let mut by_split: BTreeMap<String, u64> = BTreeMap::new();
    let mut by_source: BTreeMap<String, u64> = BTreeMap::new();
    let mut lengths = crate::Histogram::new(0.0, 400.0, 400);
    for_each_motion(m, |_, _, r| {
        examples += 1;
        frames += r.pose.len() as u64;
        seconds += r.pose.len() as f64 / r.fps.max(1e-6) as f64;
        mirrored += u64::from(r.mirrored);
        unconditional += u64::from(r.captions.is_empty());
        let split = if r.split.is_empty() { "none" } else { &r.split };
        *by_split.entry(split.to_string()).or_default() += 1;
        let dataset = r.source.split('/').next().unwrap_or("").to_string();
        *by_source.entry(dataset).or_default() += 1;
        lengths.add(r.pose.len() as f64);
    })?;
    let share = if examples > 0 {
        mirrored as f64 / examples as f64
    } else {
        0.0
    };
    Ok(MotionSummary {
        kind: if m.dir.is_some() {
            "motions"
        } else {
            "motion shard"
        },
        shards: m.shards.len(),
        examples,
        frames,
        hours: seconds / 3600.0,
        mirrored,
        mirrored_share: share,
        unconditional,
        by_split,
        by_source,
        frames_per_example: lengths.summary(),
        counts: m.manifest.as_ref().map(|x| x.counts.clone()),
        frame: m.manifest.as_ref().map(|x| x.frame.clone()),
    })
}

/// What `tpp inspect` says of motion data (`--json` prints it as is).
#[derive(Debug, Clone, serde::Serialize)]
pub struct MotionSummary {
    /// `motions` (an import's folder) or `motion shard`.
    pub kind: &'static str,
    /// Shards read.
    pub shards: usize,
    /// Examples in them.
    pub examples: u64,
    /// Frames in all examples.
    pub frames: u64,
    /// Hours of motion (frames over each example's fps).
    pub hours: f64,
    /// Examples that are mirror images.
    pub mirrored: u64,
    /// `mirrored / examples` (0 when there are none).
    pub mirrored_share: f64,
    /// Examples without captions (GTA-Human).
    pub unconditional: u64,
    /// Examples per split (`none` for the unlisted).
    pub by_split: BTreeMap<String, u64>,
    /// Examples per source dataset (the first folder of `source`).
    pub by_source: BTreeMap<String, u64>,
    /// Frames per example.
    pub frames_per_example: crate::Stats,
    /// The import's counts, when there is a manifest.
    pub counts: Option<dataset::MotionCounts>,
    /// The body frame the manifest records.
    pub frame: Option<String>,
}

fn check_example(file: &Path, i: usize, r: &MotionRecord, out: &mut Vec<Problem>) {
    let mut bad = |message: String| out.push(Problem::row(file, i, Some(&r.key), message));
    if r.key.is_empty() {
        bad("the key is empty".into());
    }
    if r.pose.is_empty() {
        bad("no frames".into());
        return;
    }
    if r.captions.len() != r.tokens.len() {
        bad(format!(
            "{} captions but {} token lines",
            r.captions.len(),
            r.tokens.len()
        ));
    }
    if let Some(c) = r.captions.iter().position(|c| c.trim().is_empty()) {
        bad(format!("caption {c} is empty"));
    }
    if !(r.fps.is_finite() && r.fps > 0.0) {
        bad(format!(
            "fps {} is not a positive number",
            dataset::number(r.fps)
        ));
    }
    if r.end_frame - r.start_frame != r.pose.len() as i32 {
        bad(format!(
            "frames {}:{} but {} frames stored",
            r.start_frame,
            r.end_frame,
            r.pose.len()
        ));
    }
    for (f, p) in r.pose.iter().enumerate() {
        if let Some(k) = p.iter().position(|v| !v.is_finite()) {
            bad(format!("frame {f}: pose[{k}] is {}", p[k]));
            return;
        }
        for j in 0..JOINTS {
            if let Some(why) = sixd_problem(&joint_6d(p, j)) {
                bad(format!("frame {f}, joint {j}: {why}"));
                return;
            }
        }
    }
    let first = &r.pose[0];
    let t = pose::translation(first);
    if t[0].abs() > 1e-3 || t[2].abs() > 1e-3 || pose::frame::heading(first).abs() > 1e-3 {
        bad(format!(
            "not normalised: the first frame's root is at x {:.4}, z {:.4}, heading {:.4} rad",
            t[0],
            t[2],
            pose::frame::heading(first)
        ));
    }
}

/// Checks what the motion schema and the manifest promise; returns the examples read and the
/// problems found.
pub fn verify_motions(m: &Motions) -> Result<(u64, Vec<Problem>)> {
    let mut problems = Vec::new();
    let mut seen = HashSet::new();
    let mut examples = 0u64;
    for (path, info) in &m.shards {
        examples += check_motion_shard(path, info.as_ref(), &mut seen, &mut problems);
    }
    if let (Some(dir), Some(man)) = (&m.dir, &m.manifest) {
        check_motion_counts(dir, man, examples, &mut problems);
    }
    Ok((examples, problems))
}

/// A motion shard's file, rows and keys (`seen`: the keys of the shards before it); returns
/// the examples read.
fn check_motion_shard(
    path: &Path,
    info: Option<&dataset::FileInfo>,
    seen: &mut HashSet<String>,
    problems: &mut Vec<Problem>,
) -> u64 {
    if let Some(info) = info
        && let Err(e) = dataset::check_file(path, info)
    {
        problems.push(Problem::file(path, dataset::error_chain(&e)));
        return 0;
    }
    let rows = match dataset::motion::read_motion_rows(path) {
        Ok(r) => r,
        Err(e) => {
            problems.push(Problem::file(path, dataset::error_chain(&e)));
            return 0;
        }
    };
    // Rows that do not fit the schema are named; the others are checked.
    let total = rows.len();
    let rows: Vec<(usize, MotionRecord)> = rows
        .into_iter()
        .enumerate()
        .filter_map(|(i, r)| match r {
            Ok(r) => Some((i, r)),
            Err(p) => {
                problems.push(Problem::row(path, i, Some(&p.key), p.detail));
                None
            }
        })
        .collect();
    if let Some(info) = info
        && total as u64 != info.rows
    {
        problems.push(Problem::file(
            path,
            format!("{total} examples, the manifest says {}", info.rows),
        ));
    }
    for (i, r) in &rows {
        check_example(path, *i, r, problems);
        if !seen.insert(r.key.clone()) {
            problems.push(Problem::row(
                path,
                *i,
                Some(&r.key),
                "key appears more than once",
            ));
        }
    }
    total as u64
}

/// The manifest's counts against the `examples` the shards hold and its rejected-rows file.
fn check_motion_counts(
    dir: &Path,
    man: &MotionManifest,
    examples: u64,
    problems: &mut Vec<Problem>,
) {
    let file = MotionManifest::path_in(dir);
    let c = &man.counts;
    if c.examples != examples {
        problems.push(Problem::file(
            &file,
            format!(
                "counts.examples is {}, the shards hold {examples}",
                c.examples
            ),
        ));
    }
    if c.rows_imported + c.rows_rejected != c.index_rows {
        problems.push(Problem::file(
            &file,
            format!(
                "counts.index_rows is {}, but imported {} + rejected {} is {}",
                c.index_rows,
                c.rows_imported,
                c.rows_rejected,
                c.rows_imported + c.rows_rejected
            ),
        ));
    }
    let p = dir.join(&man.rejected.path);
    match dataset::check_file(&p, &man.rejected).and_then(|()| read_motion_rejected(&p)) {
        Ok(rej) => {
            let mut by: BTreeMap<String, u64> = BTreeMap::new();
            for r in &rej {
                *by.entry(r.reason.clone()).or_default() += 1;
            }
            if c.rejected_by_reason != by {
                problems.push(Problem::file(
                    &file,
                    format!(
                        "counts.rejected_by_reason disagrees with {} ({} entries there)",
                        p.display(),
                        rej.len()
                    ),
                ));
            }
        }
        Err(e) => problems.push(Problem::file(&p, dataset::error_chain(&e))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unnormalised_or_bent_example_is_named() {
        let mut frames = vec![pose::skeleton::rest_pose(); 3];
        let ok = MotionRecord {
            key: "k".into(),
            split: "train".into(),
            source: "KIT/x.npz".into(),
            start_frame: 0,
            end_frame: 3,
            mirrored: false,
            fps: 20.0,
            pose: frames.clone(),
            betas: [0.0; 10],
            captions: vec!["walks".into()],
            tokens: vec!["walk/VERB".into()],
        };
        let check = |r: &MotionRecord| {
            let mut out = Vec::new();
            check_example(Path::new("m.parquet"), 0, r, &mut out);
            out.into_iter().map(|p| p.message).collect::<Vec<_>>()
        };
        assert!(check(&ok).is_empty(), "{:?}", check(&ok));
        frames[0][pose::TRANSLATION.start] = 0.5;
        let p = check(&MotionRecord {
            pose: frames.clone(),
            ..ok.clone()
        });
        assert!(p.len() == 1 && p[0].contains("not normalised"), "{p:?}");
        frames[0][pose::TRANSLATION.start] = 0.0;
        frames[2][6 * 4] = 1.3;
        let p = check(&MotionRecord {
            pose: frames,
            ..ok.clone()
        });
        assert!(p.len() == 1 && p[0].contains("frame 2, joint 4"), "{p:?}");
        let p = check(&MotionRecord {
            tokens: vec![],
            ..ok
        });
        assert!(p[0].contains("1 captions but 0 token lines"), "{p:?}");
    }
}
