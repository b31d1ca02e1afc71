//! `tpp sample pose`: poses from a trained stage-1 run ([`train::sampler::Run`]), written as an
//! `.npz` in the shard layout and in the layout SMPL tools read, and optionally drawn as stick
//! figures. The sampling itself is the train crate's; this module converts and writes.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use pose_lift::POSE_DIM;
use pose_lift::rotation::{matrix_to_axis_angle, sixd_to_matrix};
use serde::Serialize;
use train::sampler::{Run, SampleConfig};

use crate::UserError;
use crate::npz::{self, Array};

/// What `tpp sample pose` was asked.
#[derive(Debug, Clone)]
pub struct SampleRequest {
    /// The run folder.
    pub run: PathBuf,
    /// Prompts (each sampled `cfg.num` times).
    pub prompts: Vec<String>,
    /// The `.npz` to write.
    pub out: PathBuf,
    /// Stick-figure sheet to write.
    pub png: Option<PathBuf>,
    /// Text encoder folder, when not the one the run records.
    pub text_encoder: Option<PathBuf>,
    /// Sampler settings.
    pub cfg: SampleConfig,
}

/// What was written.
#[derive(Debug, Clone, Serialize)]
pub struct SampleSummary {
    /// The `.npz`.
    pub out: PathBuf,
    /// The picture, if asked.
    pub png: Option<PathBuf>,
    /// Poses written (prompts × num).
    pub poses: usize,
    /// The settings used.
    pub settings: SampleConfig,
    /// Wall time of the sampling (model load excluded).
    pub seconds: f64,
    /// `seconds / poses`.
    pub seconds_per_pose: f64,
    /// Poses with a joint rotation that does not decode (NaN in the axis-angle arrays).
    pub undecodable: usize,
}

/// SMPL's axis-angle layout of one pose: `global_orient` (root), `body_pose` (joints 1–21),
/// `transl`. `None` if a joint's 6D rotation is degenerate or not finite.
pub fn smpl_axis_angle(pose: &[f32; POSE_DIM]) -> Option<([f32; 3], [f32; 63], [f32; 3])> {
    let mut aa = [[0f32; 3]; 22];
    for (j, out) in aa.iter_mut().enumerate() {
        let d: [f32; 6] = std::array::from_fn(|k| pose[6 * j + k]);
        *out = matrix_to_axis_angle(&sixd_to_matrix(&d)?);
    }
    let body: [f32; 63] = std::array::from_fn(|k| aa[1 + k / 3][k % 3]);
    Some((aa[0], body, [pose[132], pose[133], pose[134]]))
}

fn check_writable(path: &Path, what: &str) -> Result<()> {
    let parent = dataset::folder_of(path);
    if !parent.is_dir() {
        return Err(UserError(format!(
            "{what} {}: folder {} does not exist",
            path.display(),
            parent.display()
        ))
        .into());
    }
    Ok(())
}

/// Samples and writes.
pub fn run(req: &SampleRequest) -> Result<SampleSummary> {
    if req.prompts.is_empty() {
        return Err(UserError("no --prompt given".into()).into());
    }
    if req.cfg.num == 0 || req.cfg.steps == 0 {
        return Err(UserError("--num and --steps must be at least 1".into()).into());
    }
    check_writable(&req.out, "--out")?;
    if let Some(p) = &req.png {
        check_writable(p, "--png")?;
    }
    let device = crate::train_cli::device()?;
    let run = Run::load(&req.run, req.text_encoder.as_deref(), &device)
        .map_err(|e| UserError(crate::models::error_chain(&e)))?;
    let prompts: Vec<&str> = req.prompts.iter().map(String::as_str).collect();
    let clock = Instant::now();
    let poses = run
        .sample(&prompts, &req.cfg, &device)
        .map_err(|e| UserError(crate::models::error_chain(&e)))?;
    let seconds = clock.elapsed().as_secs_f64();

    let n = poses.len();
    let mut pose6d = Vec::with_capacity(n * POSE_DIM);
    let (mut orient, mut body, mut transl) = (
        Vec::with_capacity(n * 3),
        Vec::with_capacity(n * 63),
        Vec::with_capacity(n * 3),
    );
    let mut undecodable = 0;
    for p in &poses {
        pose6d.extend_from_slice(p);
        match smpl_axis_angle(p) {
            Some((o, b, t)) => {
                orient.extend_from_slice(&o);
                body.extend_from_slice(&b);
                transl.extend_from_slice(&t);
            }
            None => {
                undecodable += 1;
                orient.extend_from_slice(&[f32::NAN; 3]);
                body.extend_from_slice(&[f32::NAN; 63]);
                transl.extend_from_slice(&p[132..135]);
            }
        }
    }
    if undecodable > 0 {
        eprintln!(
            "tpp: warning: {undecodable} of {n} samples have a joint rotation that does not decode; their axis-angle rows are NaN"
        );
    }
    let prompt_of: Vec<String> = prompts
        .iter()
        .flat_map(|p| std::iter::repeat_n(p.to_string(), req.cfg.num))
        .collect();
    let prompt_index: Vec<i64> = (0..n).map(|i| (i / req.cfg.num) as i64).collect();
    let settings = vec![
        serde_json::to_string(&serde_json::json!({
            "run": std::path::absolute(&req.run).unwrap_or_else(|_| req.run.clone()),
            "sample": req.cfg,
        }))
        .context("serialising the settings")?,
    ];
    npz::write(
        &req.out,
        &[
            (
                "pose6d",
                Array::F32 {
                    shape: &[n, POSE_DIM],
                    data: &pose6d,
                },
            ),
            (
                "global_orient",
                Array::F32 {
                    shape: &[n, 3],
                    data: &orient,
                },
            ),
            (
                "body_pose",
                Array::F32 {
                    shape: &[n, 63],
                    data: &body,
                },
            ),
            (
                "transl",
                Array::F32 {
                    shape: &[n, 3],
                    data: &transl,
                },
            ),
            (
                "prompt",
                Array::Str {
                    data: &prompt_of,
                    scalar: false,
                },
            ),
            (
                "prompt_index",
                Array::I64 {
                    shape: &[n],
                    data: &prompt_index,
                },
            ),
            (
                "settings",
                Array::Str {
                    data: &settings,
                    scalar: true,
                },
            ),
        ],
    )
    .with_context(|| format!("writing {}", req.out.display()))?;
    if let Some(png) = &req.png {
        let (img, _) = crate::draw::sample_sheet(&prompts, &poses, req.cfg.num)
            .context("drawing the samples")?;
        let bytes = crate::draw::png(&img).context("encoding the PNG")?;
        dataset::write_atomically(png, &bytes)
            .with_context(|| format!("writing {}", png.display()))?;
    }
    Ok(SampleSummary {
        out: req.out.clone(),
        png: req.png.clone(),
        poses: n,
        settings: req.cfg.clone(),
        seconds,
        seconds_per_pose: seconds / n.max(1) as f64,
        undecodable,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use pose_lift::rotation::{axis_angle_to_matrix, matrix_to_6d};

    #[test]
    fn axis_angle_layout_is_root_then_joints_1_to_21_then_translation() {
        let mut pose = pose_lift::skeleton::rest_pose();
        let set = |pose: &mut [f32; POSE_DIM], j: usize, aa: [f32; 3]| {
            pose[6 * j..6 * j + 6].copy_from_slice(&matrix_to_6d(&axis_angle_to_matrix(aa)));
        };
        set(&mut pose, 0, [0.3, 0.0, 0.0]);
        set(&mut pose, 1, [0.0, 0.5, 0.0]);
        set(&mut pose, 21, [0.0, 0.0, -0.7]);
        pose[132..135].copy_from_slice(&[0.1, 0.2, 3.0]);
        let (o, b, t) = smpl_axis_angle(&pose).expect("decodes");
        let close = |a: &[f32], w: &[f32]| a.iter().zip(w).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(close(&o, &[0.3, 0.0, 0.0]), "{o:?}");
        assert!(close(&b[0..3], &[0.0, 0.5, 0.0]), "{:?}", &b[0..3]);
        assert!(close(&b[60..63], &[0.0, 0.0, -0.7]), "{:?}", &b[60..63]);
        assert_eq!(t, [0.1, 0.2, 3.0]);
        pose[6 * 5..6 * 5 + 6].fill(0.0);
        assert!(smpl_axis_angle(&pose).is_none());
    }
}
