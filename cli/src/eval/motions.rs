//! The motions `--motions` names: per test example a `.npy` of 263-d features or of joint
//! positions, or an AMASS-layout `.npz` (tpp's samples, any SMPL exporter's), all as features;
//! and the target skeleton joint positions are converted with.

use std::path::Path;

use anyhow::{Context, Result};
use eval::humanml3d::{self, Example};

use super::EvalMotionArgs;
use crate::exit::UserError;

/// HumanML3D's frame rate: an AMASS file at a multiple of it is strided down to it.
const FPS: f64 = 20.0;

/// An AMASS `.npz` as joint positions at 20 fps in HumanML3D's frame (tpp's neutral skeleton).
fn amass_joints(dir: &Path, rel: &str) -> Result<Vec<eval::features::Frame>> {
    let path = dir.join(rel);
    let bad = |d: String| UserError(format!("{}: {d}", path.display()));
    let what = "--motions folder";
    let file = dataset::paths::resolve(dir, rel, what)
        .and_then(|p| dataset::paths::open_checked(dir, &p, what))
        .map_err(|p| bad(p.detail().to_string()))?;
    let src = motion::amass::read(file, &path).map_err(bad)?;
    let stride = src.fps / FPS;
    if (stride - stride.round()).abs() > 1e-6 || stride < 1.0 {
        return Err(bad(format!(
            "{} fps: motions are read at 20 fps or a multiple of it",
            dataset::number(src.fps)
        ))
        .into());
    }
    let poses: Vec<pose::Pose> = src
        .frames
        .iter()
        .step_by(stride.round() as usize)
        .map(|f| pose::frame::smpl_to_pose(f, pose::frame::Frame::AmassZUp))
        .collect();
    eval::smpl::joints(&poses, pose::frame::Frame::Training).map_err(|d| bad(d).into())
}

/// The target skeleton of the feature conversion: `--target-skeleton`, else the first frame
/// of `new_joints/<first example>.npy`.
pub(super) fn target(
    a: &EvalMotionArgs,
    root: &Path,
    examples: &[Example],
) -> Result<eval::features::Frame> {
    match &a.target_skeleton {
        Some(p) => {
            let bytes = dataset::read_regular(p, 64 << 20)
                .with_context(|| format!("reading --target-skeleton {}", p.display()))?;
            Ok(humanml3d::target_skeleton(p, &bytes)?)
        }
        None => {
            let id = examples.first().map_or("", |e| e.id.as_str());
            humanml3d::target_of(root, id).context(
                "the feature conversion needs the target skeleton: HumanML3D's new_joints/ \
                 (or give --target-skeleton)",
            )
        }
    }
}

/// `--truth-motions` under `--protocol maa`: every example's real motion becomes its SMPL
/// motion's features at 196 rows ([`eval::maa`]), so that both sides went through the same
/// conversion; an example without one is refused, naming how many and the first of them.
pub(super) fn truth_motions(
    a: &EvalMotionArgs,
    data: &Path,
    root: &Path,
    examples: &mut [Example],
    quiet: bool,
) -> Result<()> {
    let target = target(a, root, examples)?;
    let shards = crate::train::motion_shards(&[data.to_path_buf()], false, "--truth-motions")?;
    let keys = eval::maa::Keys::of(examples);
    let mut found: Vec<Option<Vec<f32>>> = vec![None; examples.len()];
    let pb = crate::progress::bar(
        !quiet,
        shards.len() as u64,
        "{elapsed_precise} [{bar:40}] {pos}/{len} shards of real motions read, ETA {eta}",
    );
    for shard in &shards {
        let records = dataset::motion::read_motion_shard(shard)
            .with_context(|| format!("reading --truth-motions shard {}", shard.display()))?;
        for r in records {
            let Some(i) = keys.example(&r.key) else {
                continue;
            };
            let bad =
                |d: String| UserError(format!("{}: example `{}`: {d}", shard.display(), r.key));
            if (f64::from(r.fps) - FPS).abs() > 1e-3 {
                return Err(bad(format!(
                    "{} fps; HumanML3D's motions are at 20",
                    dataset::number(r.fps)
                ))
                .into());
            }
            if found[i].is_none() {
                found[i] = Some(
                    eval::maa::truth(&r.pose, pose::frame::Frame::Training, &target)
                        .map_err(bad)?,
                );
            }
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let missing: Vec<String> = examples
        .iter()
        .zip(&found)
        .filter(|(_, f)| f.is_none())
        .map(|(e, _)| match (e.line, e.texts.first()) {
            // `{:?}` keeps the `.0` a text line writes (`4.0`, as the import's key has it).
            (Some(_), Some(t)) => format!("{}@{:?}-{:?}", e.id, t.from, t.to),
            _ => e.id.clone(),
        })
        .collect();
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(5).map(String::as_str).collect();
        return Err(UserError(format!(
            "--truth-motions {}: {} of {} test examples have no motion ({}{}); import the \
             split with `tpp motion import --amass AMASS --humanml3d HUMANML3D --out DIR`",
            data.display(),
            missing.len(),
            examples.len(),
            shown.join(", "),
            if missing.len() > 5 { ", …" } else { "" }
        ))
        .into());
    }
    for (e, f) in examples.iter_mut().zip(found) {
        let f = f.expect("checked above");
        e.frames = 0..f.len() / eval::FEATURES;
        e.clip = f.into();
        e.len = eval::MAX_MOTION_LEN;
    }
    Ok(())
}

/// The evaluated motions as features, one per example, in example order (joint positions
/// converted); every missing or malformed file is found before any embedding.
pub(super) fn read_motions(
    dir: &Path,
    examples: &[Example],
    target: &mut dyn FnMut() -> Result<eval::features::Frame>,
) -> Result<Vec<Vec<f32>>> {
    let mut out = Vec::with_capacity(examples.len());
    let mut missing = Vec::new();
    let mut skeleton = None;
    for e in examples {
        let npz = format!("{}.npz", e.name());
        let rel = format!("{}.npy", e.name());
        let read = if dir.join(&npz).exists() {
            Ok(None)
        } else {
            dataset::paths::read_inside(dir, &rel, "--motions folder", 64 << 20).map(Some)
        };
        match read {
            Ok(bytes) => {
                let path = dir.join(&rel);
                let given = match bytes {
                    None => humanml3d::Given::Joints(amass_joints(dir, &npz)?),
                    Some(b) => humanml3d::given(&path, &b)?,
                };
                let v = match given {
                    humanml3d::Given::Features(v) => v,
                    humanml3d::Given::Joints(j) => {
                        if skeleton.is_none() {
                            skeleton = Some(target()?);
                        }
                        let tgt = skeleton.as_ref().expect("set above");
                        eval::features::features(&j, tgt, eval::features::FEET_THRESHOLD)
                            .map_err(|d| UserError(format!("{}: {d}", path.display())))?
                            .rows
                    }
                };
                let t = v.len() / eval::FEATURES;
                if t < eval::UNIT_LENGTH {
                    return Err(UserError(format!(
                        "{}: {t} frames; at least {} are needed",
                        path.display(),
                        eval::UNIT_LENGTH
                    ))
                    .into());
                }
                out.push(v);
            }
            Err(dataset::paths::PathProblem::Absent) => missing.push(rel),
            Err(p) => {
                return Err(
                    UserError(format!("{}: {}", dir.join(&rel).display(), p.detail())).into(),
                );
            }
        }
    }
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(5).map(String::as_str).collect();
        return Err(UserError(format!(
            "--motions {}: {} of {} test examples have no motion file ({}{})",
            dir.display(),
            missing.len(),
            examples.len(),
            shown.join(", "),
            if missing.len() > 5 { ", …" } else { "" }
        ))
        .into());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dataset::npz::Array;

    /// An AMASS-layout file of `t` frames at `fps`: a slow root turn and a knee bend.
    fn write_amass(dir: &Path, name: &str, t: usize, fps: f64) -> Vec<pose::frame::SmplFrame> {
        let mut poses = vec![0.0f64; t * 156];
        let mut trans = vec![0.0f64; t * 3];
        let mut frames = Vec::new();
        for i in 0..t {
            let a = i as f64 / t as f64;
            poses[i * 156 + 2] = 0.5 * a; // root about z (up)
            poses[i * 156 + 3 + 3 * 3] = 0.8 * a; // joint 4 (left knee) about x
            trans[i * 3..i * 3 + 3].copy_from_slice(&[0.1 * a, 0.2 * a, 0.9]);
            let row = &poses[i * 156..i * 156 + 66];
            frames.push(pose::frame::SmplFrame {
                root: [row[0], row[1], row[2]],
                body: std::array::from_fn(|j| [row[3 + 3 * j], row[4 + 3 * j], row[5 + 3 * j]]),
                trans: [trans[i * 3], trans[i * 3 + 1], trans[i * 3 + 2]],
            });
        }
        let betas = vec![0.0f64; 16];
        dataset::npz::write(
            &dir.join(name),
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
                        data: &betas,
                    },
                ),
                (
                    "mocap_framerate",
                    Array::F64 {
                        shape: &[],
                        data: &[fps],
                    },
                ),
            ],
        )
        .expect("write npz");
        frames
    }

    #[test]
    fn amass_files_are_read_at_20_fps_in_humanml3ds_frame() {
        let dir = tempfile::tempdir().expect("tmp");
        let d = dir.path().canonicalize().expect("real");
        let frames = write_amass(&d, "a.npz", 60, 60.0);
        let j = amass_joints(&d, "a.npz").expect("joints");
        assert_eq!(j.len(), 20, "60 frames at 60 fps: every third");
        let want: Vec<pose::Pose> = frames
            .iter()
            .step_by(3)
            .map(|f| pose::frame::smpl_to_pose(f, pose::frame::Frame::AmassZUp))
            .collect();
        let want = eval::smpl::joints(&want, pose::frame::Frame::Training).expect("fk");
        assert_eq!(j, want);
        // Root at AMASS (0.1a, 0.2a, 0.9): HumanML3D's frame (−x, z, y) puts its height in y.
        assert!((j[0][0][1] - 0.9).abs() < 1e-6, "{:?}", j[0][0]);
        write_amass(&d, "b.npz", 30, 25.0);
        let e = amass_joints(&d, "b.npz").expect_err("25 fps").to_string();
        assert!(e.contains("25 fps") && e.contains("b.npz"), "{e}");
    }
}
