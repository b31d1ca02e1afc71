//! `tpp sample pose` (and the dispatch of `tpp sample motion`, in [`crate::sample_motion`]): poses from a trained stage-1 run ([`train::pose::Run`]), written as an
//! `.npz` in the shard layout and in the layout SMPL tools read, and optionally drawn as stick
//! figures. The sampling itself is the train crate's; this module converts and writes.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use dataset::npz::{self, Array};
use pose::POSE_DIM;
use serde::Serialize;
use train::pose::Run;
use train::sampling::SampleConfig;

use crate::exit::UserError;

/// `tpp sample` subcommands.
#[derive(Subcommand, Debug)]
pub enum SampleCommand {
    /// Stage 1: poses for text prompts, as .npz (and stick figures with --png).
    #[command(after_help = "Examples:
  tpp sample pose --run example/run --prompt \"a person raises both arms\" --num 4 \\
      --out samples.npz --png samples.png")]
    Pose(SamplePoseArgs),
    /// Stage 2: motions for text prompts, as AMASS .npz (and BVH, GIF, filmstrip PNG).
    #[command(after_help = "Examples:
  tpp sample motion --run example/run2 --prompt \"a person walks\" --frames 120 \\
      --out walk.npz --bvh walk.bvh --gif walk.gif")]
    Motion(crate::sample_motion::SampleMotionArgs),
}

/// `tpp sample pose` arguments.
#[derive(Args, Debug)]
pub struct SamplePoseArgs {
    /// A `tpp train pose` run folder.
    #[arg(long)]
    run: PathBuf,
    /// A text prompt (repeat for several).
    #[arg(long = "prompt", required = true)]
    prompts: Vec<String>,
    /// The .npz to write: pose6d [N,135], global_orient [N,3], body_pose [N,63] (axis-angle,
    /// SMPL joints 1-21), transl [N,3], prompt [N], prompt_index [N], settings (JSON, with the
    /// body frame: `training-y-up` for runs of this tpp).
    #[arg(long)]
    out: PathBuf,
    /// Also draw every sample as a stick figure (front and side) into this PNG.
    #[arg(long)]
    png: Option<PathBuf>,
    /// Classifier-free guidance scale w (1 = conditional only).
    #[arg(long, default_value_t = 3.0)]
    guidance: f64,
    /// Denoising steps (evenly spaced over the run's T).
    #[arg(long, default_value_t = 50)]
    steps: usize,
    /// Seed of the noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Samples per prompt.
    #[arg(long, default_value_t = 4)]
    num: usize,
    /// ddpm: ancestral with the learned variances; ddim: deterministic.
    #[arg(long, value_enum, default_value = "ddpm")]
    sampler: SamplerArg,
    /// Text encoder folder [default: the one recorded in RUN/text_encoder.json].
    #[arg(long)]
    text_encoder: Option<PathBuf>,
    /// Replace output files that already exist (else they are refused: one may not be tpp's).
    #[arg(long)]
    overwrite: bool,
    #[command(flatten)]
    device: crate::device::DeviceFlag,
    #[command(flatten)]
    report: crate::args::Report,
}

/// The sampler, as a flag.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SamplerArg {
    Ddpm,
    Ddim,
}

impl From<SamplerArg> for train::sampling::Sampler {
    fn from(s: SamplerArg) -> Self {
        match s {
            SamplerArg::Ddpm => train::sampling::Sampler::Ddpm,
            SamplerArg::Ddim => train::sampling::Sampler::Ddim,
        }
    }
}

/// Runs `tpp sample pose`.
pub fn sample_pose(a: &SamplePoseArgs) -> Result<()> {
    let req = SampleRequest {
        run: a.run.clone(),
        prompts: a.prompts.clone(),
        out: a.out.clone(),
        png: a.png.clone(),
        text_encoder: a.text_encoder.clone(),
        existing: crate::outputs::Existing::from_flag(a.overwrite),
        device: a.device,
        cfg: train::sampling::SampleConfig {
            guidance: a.guidance,
            steps: a.steps,
            seed: a.seed,
            num: a.num,
            sampler: a.sampler.into(),
        },
    };
    let s = run(&req)?;
    if !a.report.quiet {
        eprintln!(
            "tpp: {} poses in {:.2} s ({:.1} ms per pose) → {}{}",
            s.poses,
            s.seconds,
            1000.0 * s.seconds_per_pose,
            s.out.display(),
            s.png
                .as_ref()
                .map(|p| format!(", {}", p.display()))
                .unwrap_or_default()
        );
    }
    if a.report.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    Ok(())
}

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
    /// Whether existing output files are replaced (`--overwrite`).
    pub existing: crate::outputs::Existing,
    /// Sampler settings.
    pub cfg: SampleConfig,
    /// The device.
    pub device: crate::device::DeviceFlag,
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
    /// The body frame of the poses (the run's).
    pub frame: &'static str,
}

/// Samples and writes.
pub fn run(req: &SampleRequest) -> Result<SampleSummary> {
    if req.prompts.is_empty() {
        return Err(UserError("no --prompt given".into()).into());
    }
    if req.cfg.num == 0 || req.cfg.steps == 0 {
        return Err(UserError("--num and --steps must be at least 1".into()).into());
    }
    check_run(&req.run, "tpp train pose --data DATA --out RUN")?;
    let mut outs: Vec<(&str, &Path)> = vec![("--out", &req.out)];
    outs.extend(req.png.as_deref().map(|p| ("--png", p)));
    let mut ins: Vec<(&str, &Path)> = vec![("the run folder", &req.run)];
    ins.extend(req.text_encoder.as_deref().map(|p| ("the text encoder", p)));
    crate::outputs::check(&outs, &ins, req.existing)?;
    let opened = crate::device::open(&req.device, false)?;
    let device = opened.device;
    let run =
        Run::load(&req.run, req.text_encoder.as_deref(), &device)?.with_threads(opened.threads);
    let prompts: Vec<&str> = req.prompts.iter().map(String::as_str).collect();
    let clock = Instant::now();
    let poses = run.sample(&prompts, &req.cfg, &device)?;
    let seconds = clock.elapsed().as_secs_f64();

    let arrays = SmplArrays::of(&poses);
    if arrays.undecodable > 0 {
        eprintln!(
            "tpp: warning: {} of {} samples have a joint rotation that does not decode; their axis-angle rows are NaN",
            arrays.undecodable,
            poses.len()
        );
    }
    write_npz(req, &prompts, &poses, &arrays, run.frame())?;
    if let Some(png) = &req.png {
        let (img, _) = report::draw::sample_sheet(&prompts, &poses, req.cfg.num, run.frame())
            .context("drawing the samples")?;
        let bytes = report::draw::png(&img).context("encoding the PNG")?;
        dataset::write_atomically(png, &bytes)
            .with_context(|| format!("writing {}", png.display()))?;
    }
    Ok(SampleSummary {
        out: req.out.clone(),
        png: req.png.clone(),
        poses: poses.len(),
        settings: req.cfg.clone(),
        seconds,
        seconds_per_pose: seconds / poses.len().max(1) as f64,
        undecodable: arrays.undecodable,
        frame: run.frame().name(),
    })
}

/// The samples in SMPL's axis-angle layout, row-major; NaN rows for a pose that does not decode.
struct SmplArrays {
    global_orient: Vec<f32>,
    body_pose: Vec<f32>,
    transl: Vec<f32>,
    undecodable: usize,
}

impl SmplArrays {
    fn of(poses: &[pose::Pose]) -> Self {
        let n = poses.len();
        let mut a = SmplArrays {
            global_orient: Vec::with_capacity(n * 3),
            body_pose: Vec::with_capacity(n * pose::BODY_AXIS_ANGLE),
            transl: Vec::with_capacity(n * 3),
            undecodable: 0,
        };
        for p in poses {
            match pose::to_smpl_axis_angle(p) {
                Some((o, b, t)) => {
                    a.global_orient.extend_from_slice(&o);
                    a.body_pose.extend_from_slice(&b);
                    a.transl.extend_from_slice(&t);
                }
                None => {
                    a.undecodable += 1;
                    a.global_orient.extend_from_slice(&[f32::NAN; 3]);
                    a.body_pose
                        .extend_from_slice(&[f32::NAN; pose::BODY_AXIS_ANGLE]);
                    a.transl.extend_from_slice(&p[pose::TRANSLATION]);
                }
            }
        }
        a
    }
}

/// Writes the `.npz` (see `SamplePoseArgs::out` for its arrays).
fn write_npz(
    req: &SampleRequest,
    prompts: &[&str],
    poses: &[pose::Pose],
    smpl: &SmplArrays,
    frame: pose::frame::Frame,
) -> Result<()> {
    let n = poses.len();
    let pose6d: Vec<f32> = poses.iter().flatten().copied().collect();
    let prompt_of: Vec<String> = prompts
        .iter()
        .flat_map(|p| std::iter::repeat_n(p.to_string(), req.cfg.num))
        .collect();
    let prompt_index: Vec<i64> = (0..n).map(|i| (i / req.cfg.num) as i64).collect();
    let settings = vec![
        serde_json::to_string(&serde_json::json!({
            "run": std::path::absolute(&req.run).unwrap_or_else(|_| req.run.clone()),
            "sample": req.cfg,
            "frame": frame.name(),
        }))
        .context("serialising the settings")?,
    ];
    let f32s = |shape, data| Array::F32 { shape, data };
    npz::write(
        &req.out,
        &[
            ("pose6d", f32s(&[n, POSE_DIM], &pose6d)),
            ("global_orient", f32s(&[n, 3], &smpl.global_orient)),
            (
                "body_pose",
                f32s(&[n, pose::BODY_AXIS_ANGLE], &smpl.body_pose),
            ),
            ("transl", f32s(&[n, 3], &smpl.transl)),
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
    .with_context(|| format!("writing {}", req.out.display()))
}

/// Refuses a `--run` that is not a training run folder, saying how to make one (`make`).
pub(crate) fn check_run(run: &Path, make: &str) -> Result<()> {
    let why = if std::fs::symlink_metadata(run).is_err() {
        "no such run folder"
    } else if !run.is_dir() {
        "not a folder"
    } else if !run.join(train::run::files::CONFIG).is_file() {
        "not a training run (no config.json)"
    } else {
        return Ok(());
    };
    Err(UserError(format!(
        "--run {}: {why}; a run folder is what `{make}` writes",
        run.display()
    ))
    .into())
}
