//! `tpp sample motion`: motions from a stage-2 run ([`train::motion::MotionRun`]),
//! written as `.npz` files in the AMASS layout (so that AMASS tools and body-model libraries
//! load them unchanged), and optionally as BVH, an animated GIF and a filmstrip PNG. The
//! sampling is the train crate's; this module converts and writes.
//!
//! One file per sample: AMASS readers take `poses` as one `[T, 156]` sequence per file. With a
//! single sample the paths are used as given; with several, sample `i` (prompt-major: prompt 0's
//! `--num` samples first) goes to `STEM-iii.EXT` beside each given path.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use dataset::npz::Array;
use pose::frame::Frame;
use pose::{POSE_DIM, Pose};
use serde::Serialize;
use train::motion::MotionRun;
use train::sampling::SampleConfig;

use crate::exit::UserError;
use crate::sample::SamplerArg;

/// The rate of every stage-2 motion (HumanML3D's).
pub const FPS: f64 = 20.0;

/// `tpp sample motion` arguments.
#[derive(Args, Debug)]
pub struct SampleMotionArgs {
    /// A `tpp train motion` run folder.
    #[arg(long)]
    run: PathBuf,
    /// A text prompt (repeat for several).
    #[arg(long = "prompt", required = true)]
    prompts: Vec<String>,
    /// Frames per motion, at 20 fps (e.g. 120 = 6 s; at most the model's max_frames).
    #[arg(long)]
    frames: usize,
    /// The .npz to write, AMASS layout: poses [N,156] float64 (root + 21 body joints as
    /// axis-angle, hands 0), trans [N,3], betas [16] (0), gender "neutral", mocap_framerate 20,
    /// all in AMASS's z-up frame; plus pose6d [N,135] (training frame), prompt and settings.
    /// Several samples: STEM-000.npz, STEM-001.npz, …
    #[arg(long)]
    out: PathBuf,
    /// Also write BVH (SMPL hierarchy of 22 joints, y up, 1/20 s per frame; Blender imports it).
    #[arg(long)]
    bvh: Option<PathBuf>,
    /// Also write an animated GIF of the stick figure (front and side).
    #[arg(long)]
    gif: Option<PathBuf>,
    /// Also write a filmstrip PNG of the stick figure (front over side).
    #[arg(long)]
    png: Option<PathBuf>,
    /// Samples per prompt.
    #[arg(long, default_value_t = 1)]
    num: usize,
    /// Classifier-free guidance scale w (1 = conditional only).
    #[arg(long, default_value_t = 3.0)]
    guidance: f64,
    /// Denoising steps (evenly spaced over the run's T).
    #[arg(long, default_value_t = 50)]
    steps: usize,
    /// ddpm: ancestral with the learned variances; ddim: deterministic.
    #[arg(long, value_enum, default_value = "ddpm")]
    sampler: SamplerArg,
    /// Seed of the noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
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

/// What was written for one sample.
#[derive(Debug, Clone, Serialize)]
pub struct MotionFiles {
    /// The prompt.
    pub prompt: String,
    /// The `.npz`.
    pub npz: PathBuf,
    /// The BVH, if asked.
    pub bvh: Option<PathBuf>,
    /// The GIF, if asked.
    pub gif: Option<PathBuf>,
    /// The filmstrip, if asked.
    pub png: Option<PathBuf>,
    /// Frames whose rotations do not decode (NaN rows in `poses`).
    pub undecodable_frames: usize,
}

/// What `tpp sample motion` did (`--json`).
#[derive(Debug, Clone, Serialize)]
pub struct MotionSampleSummary {
    /// One entry per sample, prompt-major.
    pub samples: Vec<MotionFiles>,
    /// Frames per motion.
    pub frames: usize,
    /// Frames per second.
    pub fps: f64,
    /// The settings used.
    pub settings: SampleConfig,
    /// Wall time of the sampling (model load excluded).
    pub seconds: f64,
    /// `seconds` per motion.
    pub seconds_per_motion: f64,
}

/// Path of sample `i` of `total` for a given path: itself when there is one sample.
fn numbered(path: &Path, i: usize, total: usize) -> PathBuf {
    if total == 1 {
        return path.to_path_buf();
    }
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy())
        .unwrap_or_default();
    let name = match path.extension() {
        Some(e) => format!("{stem}-{i:03}.{}", e.to_string_lossy()),
        None => format!("{stem}-{i:03}"),
    };
    path.with_file_name(name)
}

/// The request checked before the run is loaded (the run folder, the outputs, the prompts),
/// as sampling settings.
fn check_request(a: &SampleMotionArgs) -> Result<SampleConfig> {
    // The run first, as `sample pose` does: a missing run is the first thing to fix.
    crate::sample::check_run(
        &a.run,
        "tpp train motion --data MOTIONS --init STAGE1_RUN --out RUN",
    )?;
    // Every file that will be written, under its numbered name: `walk-001.npz` is as much an
    // output as `walk.npz`.
    let total = a.prompts.len().saturating_mul(a.num);
    let files: Vec<(&str, PathBuf)> = [
        ("--out", Some(a.out.as_path())),
        ("--bvh", a.bvh.as_deref()),
        ("--gif", a.gif.as_deref()),
        ("--png", a.png.as_deref()),
    ]
    .into_iter()
    .filter_map(|(flag, p)| p.map(|p| (flag, p)))
    .flat_map(|(flag, p)| (0..total).map(move |i| (flag, numbered(p, i, total))))
    .collect();
    let outs: Vec<(&str, &Path)> = files.iter().map(|(f, p)| (*f, p.as_path())).collect();
    let mut ins: Vec<(&str, &Path)> = vec![("the run folder", &a.run)];
    ins.extend(a.text_encoder.as_deref().map(|p| ("the text encoder", p)));
    crate::outputs::check(
        &outs,
        &ins,
        crate::outputs::Existing::from_flag(a.overwrite),
    )?;
    if a.prompts.iter().any(|p| p.trim().is_empty()) {
        return Err(UserError(
            "--prompt is empty (an unconditional sample is --guidance 0 with any prompt)".into(),
        )
        .into());
    }
    Ok(SampleConfig {
        guidance: a.guidance,
        steps: a.steps,
        seed: a.seed,
        num: a.num,
        sampler: a.sampler.into(),
    })
}

/// Runs `tpp sample motion`.
pub fn sample_motion(a: &SampleMotionArgs) -> Result<()> {
    let cfg = check_request(a)?;
    let opened = crate::device::open(&a.device, a.report.quiet)?;
    let device = opened.device;
    let run =
        MotionRun::load(&a.run, a.text_encoder.as_deref(), &device)?.with_threads(opened.threads);
    let prompts: Vec<&str> = a.prompts.iter().map(String::as_str).collect();
    let clock = Instant::now();
    let motions = run.sample(&prompts, a.frames, &cfg, &device)?;
    let seconds = clock.elapsed().as_secs_f64();
    let total = motions.len();
    let samples = motions
        .iter()
        .enumerate()
        .map(|(i, m)| write_sample(a, &cfg, run.frame(), prompts[i / cfg.num], (i, total), m))
        .collect::<Result<Vec<_>>>()?;
    let bad: usize = samples.iter().map(|s| s.undecodable_frames).sum();
    if bad > 0 {
        eprintln!(
            "tpp: warning: {bad} frame(s) have a rotation that does not decode; their rows of `poses` are NaN"
        );
    }
    let summary = MotionSampleSummary {
        frames: a.frames,
        fps: FPS,
        settings: cfg,
        seconds,
        seconds_per_motion: seconds / total.max(1) as f64,
        samples,
    };
    if !a.report.quiet {
        eprintln!(
            "tpp: {total} motion(s) of {} frames in {seconds:.2} s ({:.2} s per motion) → {}{}",
            a.frames,
            summary.seconds_per_motion,
            numbered(&a.out, 0, total).display(),
            if total > 1 { " …" } else { "" }
        );
    }
    if a.report.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(())
}

/// Writes sample `i` of `total` (frames in the run's body frame `frame`): its `.npz` and the
/// BVH, GIF and PNG that were asked for.
fn write_sample(
    a: &SampleMotionArgs,
    cfg: &SampleConfig,
    frame: Frame,
    prompt: &str,
    (i, total): (usize, usize),
    m: &[Pose],
) -> Result<MotionFiles> {
    let npz_path = numbered(&a.out, i, total);
    let settings = serde_json::to_string(&serde_json::json!({
        "run": std::path::absolute(&a.run).unwrap_or_else(|_| a.run.clone()),
        "sample": cfg,
        "index": i,
        "frames": a.frames,
        "fps": FPS,
        "frame_of_poses": Frame::AmassZUp.name(),
        "frame_of_pose6d": frame.name(),
    }))
    .context("serialising the settings")?;
    let undecodable = write_amass(&npz_path, m, frame, prompt, &settings)?;
    let training: Vec<Pose> = m
        .iter()
        .map(|p| pose::frame::convert(p, frame, Frame::Training))
        .collect();
    // Each picture asked for: drawn, then written atomically under its numbered name.
    let write = |flag: &Option<PathBuf>, draw: &dyn Fn() -> Result<Vec<u8>>| -> Result<_> {
        let Some(p) = flag else { return Ok(None) };
        let p = numbered(p, i, total);
        dataset::write_atomically(&p, &draw()?)
            .with_context(|| format!("writing {}", p.display()))?;
        Ok(Some(p))
    };
    let bvh = write(&a.bvh, &|| {
        let text = pose::bvh::bvh(&training, FPS as f32).map_err(|f| {
            anyhow::anyhow!(
                "sample {i} ({prompt}): frame {f} has a rotation that does not decode; no BVH"
            )
        })?;
        Ok(text.into_bytes())
    })?;
    let gif = write(&a.gif, &|| {
        report::draw::animation(prompt, &training, FPS as f32).context("drawing the animation")
    })?;
    let png = write(&a.png, &|| {
        let (img, _) = report::draw::filmstrip(prompt, &training, FPS as f32)
            .context("drawing the filmstrip")?;
        report::draw::png(&img).context("encoding the PNG")
    })?;
    Ok(MotionFiles {
        prompt: prompt.to_string(),
        npz: npz_path,
        bvh,
        gif,
        png,
        undecodable_frames: undecodable,
    })
}

/// Writes one motion as an AMASS `.npz` ([`motion::amass::write`]) with tpp's own arrays
/// after AMASS's: `pose6d` (the frames as sampled), the prompt and the settings; returns the
/// frames that do not decode.
fn write_amass(
    path: &Path,
    frames: &[Pose],
    frame: Frame,
    prompt: &str,
    settings: &str,
) -> Result<usize> {
    let n = frames.len();
    let pose6d: Vec<f32> = frames.iter().flatten().copied().collect();
    let strs = |s: &str| vec![s.to_string()];
    let (prompt, settings) = (strs(prompt), strs(settings));
    let scalar = |data| Array::Str { data, scalar: true };
    motion::amass::write(
        path,
        frames,
        frame,
        FPS,
        &[
            (
                "pose6d",
                Array::F32 {
                    shape: &[n, POSE_DIM],
                    data: &pose6d,
                },
            ),
            ("prompt", scalar(&prompt)),
            ("settings", scalar(&settings)),
        ],
    )
    .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn several_samples_are_numbered_beside_the_given_path() {
        let p = Path::new("out/walk.npz");
        assert_eq!(numbered(p, 0, 1), PathBuf::from("out/walk.npz"));
        assert_eq!(numbered(p, 2, 3), PathBuf::from("out/walk-002.npz"));
        assert_eq!(numbered(Path::new("a/b"), 1, 2), PathBuf::from("a/b-001"));
    }
}
