//! The `tpp` command line: parse arguments, build a settings struct, run, report.
//!
//! Exit codes: 0 success; 1 a problem the user can fix (arguments, inputs, manifests, an
//! output made with other settings, a held lock); 2 a failure while running (I/O, ONNX
//! Runtime); 3 `tpp inspect --verify` found problems in the data; 130 `tpp train` stopped by
//! Ctrl-C / SIGINT / SIGTERM after writing its checkpoint. stdout carries only data
//! (`--json`); progress and messages go to stderr.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use dataset::ShardConfig;
use detect::FilterConfig;
use pipeline::captions::Columns;
use pipeline::{BuildConfig, UserError, run_build};

const DEMO_DETECTOR: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../manifests/demo/detector.toml"
);
const DEMO_LIFTER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../manifests/demo/lifter.toml");

#[derive(Parser, Debug)]
#[command(
    name = "tpp",
    version,
    about = "Build and inspect the Text Pseudo-Pose dataset"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Images + captions CSV → single-person filter → SMPL poses → Parquet shards.
    Build(BuildArgs),
    /// Check the parts of a partitioned build and list all their shards in one dataset.
    Merge(MergeArgs),
    /// Summarise, verify, sample, render or plot a shard, a build output or a merged dataset.
    Inspect(InspectArgs),
    /// Train models on the shards.
    #[command(subcommand)]
    Train(TrainCommand),
    /// Sample from trained models.
    #[command(subcommand)]
    Sample(SampleCommand),
}

#[derive(Subcommand, Debug)]
enum SampleCommand {
    /// Stage 1: poses for text prompts, as .npz (and stick figures with --png).
    Pose(SamplePoseArgs),
}

#[derive(Args, Debug)]
struct SamplePoseArgs {
    /// A `tpp train pose` run folder.
    #[arg(long)]
    run: PathBuf,
    /// A text prompt (repeat for several).
    #[arg(long = "prompt", required = true)]
    prompts: Vec<String>,
    /// The .npz to write: pose6d [N,135], global_orient [N,3], body_pose [N,63] (axis-angle,
    /// SMPL joints 1-21), transl [N,3], prompt [N], prompt_index [N], settings (JSON).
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
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// No messages.
    #[arg(short, long)]
    quiet: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum SamplerArg {
    Ddpm,
    Ddim,
}

fn sample_pose(a: &SamplePoseArgs) -> anyhow::Result<()> {
    let req = pipeline::sample_cli::SampleRequest {
        run: a.run.clone(),
        prompts: a.prompts.clone(),
        out: a.out.clone(),
        png: a.png.clone(),
        text_encoder: a.text_encoder.clone(),
        cfg: train::sampler::SampleConfig {
            guidance: a.guidance,
            steps: a.steps,
            seed: a.seed,
            num: a.num,
            sampler: match a.sampler {
                SamplerArg::Ddpm => train::sampler::Sampler::Ddpm,
                SamplerArg::Ddim => train::sampler::Sampler::Ddim,
            },
        },
    };
    let s = pipeline::sample_cli::run(&req)?;
    if !a.quiet {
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
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    Ok(())
}

#[derive(Subcommand, Debug)]
enum TrainCommand {
    /// Stage 1: the text-to-pose diffusion U-Net (resumes when --out holds a checkpoint).
    Pose(TrainPoseArgs),
}

#[derive(Args, Debug)]
struct TrainPoseArgs {
    /// A `tpp build` output, a `tpp merge` dataset, or one shard.
    #[arg(long)]
    data: PathBuf,
    /// The run folder (config, weights, EMA, checkpoint, metrics).
    #[arg(long)]
    out: PathBuf,
    /// Training settings (TOML; keys as in `train.json`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// U-Net size.
    #[arg(long, value_enum, default_value = "tiny")]
    preset: pipeline::train_cli::Preset,
    /// Optimiser steps (overrides the config).
    #[arg(long)]
    steps: Option<usize>,
    /// Poses per step (overrides the config).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Text encoder folder (config.json, model.safetensors, tokenizer.json) [default: the
    /// all-MiniLM-L6-v2 that scripts/setup.sh installs].
    #[arg(long)]
    text_encoder: Option<PathBuf>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// No progress bar.
    #[arg(short, long)]
    quiet: bool,
}

fn train_pose(a: &TrainPoseArgs) -> anyhow::Result<()> {
    let req = pipeline::train_cli::TrainRequest {
        data: a.data.clone(),
        out: a.out.clone(),
        config: a.config.clone(),
        preset: a.preset,
        steps: a.steps,
        batch_size: a.batch_size,
        text_encoder: a.text_encoder.clone(),
        progress: !a.quiet,
    };
    let s = pipeline::train_cli::run(&req)?;
    if !a.quiet {
        eprintln!(
            "tpp: trained to step {} (started at {}) on {}, {} step(s) and {} row(s) skipped; loss {} → {}; run in {}",
            s.summary.steps,
            s.summary.resumed_at,
            s.device,
            s.summary.skipped,
            s.summary.rows_skipped,
            s.summary
                .first_loss
                .map_or("-".into(), |l| format!("{l:.4}")),
            s.summary
                .last_loss
                .map_or("-".into(), |l| format!("{l:.4}")),
            a.out.display()
        );
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    if s.interrupted {
        return Err(Interrupted.into());
    }
    Ok(())
}

/// A run stopped by Ctrl-C after writing its checkpoint: exit code 130.
#[derive(Debug, thiserror::Error)]
#[error("interrupted; the run resumes from its checkpoint")]
struct Interrupted;

#[derive(Args, Debug)]
struct InspectArgs {
    /// A shard (.parquet), a `tpp build` output folder, or a `tpp merge` dataset folder.
    path: PathBuf,
    /// Check checksums, row counts, schema, metadata, finite values, rotations and unique keys;
    /// exit code 3 if anything is wrong.
    #[arg(long)]
    verify: bool,
    /// Print the first N rows.
    #[arg(long, value_name = "N")]
    rows: Option<usize>,
    /// Print the row with this key.
    #[arg(long, value_name = "KEY")]
    key: Option<String>,
    /// Draw the row with this key (image, box, keypoints, 3D stick figure) into --out.
    #[arg(long, value_name = "KEY", requires = "out")]
    render: Option<String>,
    /// The PNG file for --render.
    #[arg(long, value_name = "FILE.png")]
    out: Option<PathBuf>,
    /// Draw histograms of scores, box sizes and joint angles into this PNG file.
    #[arg(long, value_name = "FILE.png")]
    plot: Option<PathBuf>,
    /// The images folder for --render (default: the one the build recorded).
    #[arg(long)]
    images: Option<PathBuf>,
    /// JSON on stdout.
    #[arg(long)]
    json: bool,
}

/// Exit code when `--verify` finds problems.
const EXIT_VERIFY_FAILED: u8 = 3;

fn write_png(path: &std::path::Path, img: &opencv::core::Mat) -> anyhow::Result<()> {
    use anyhow::Context;
    let bytes = pipeline::draw::png(img).context("encoding the PNG")?;
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

fn inspect(args: &InspectArgs) -> anyhow::Result<u8> {
    use anyhow::Context;
    use pipeline::inspect;
    let d = inspect::open(&args.path)?;
    if let Some(key) = &args.render {
        let out = args
            .out
            .as_ref()
            .ok_or_else(|| UserError("--render needs --out FILE.png".into()))?;
        let row = inspect::select(&d, None, Some(key))?.remove(0);
        let dir = inspect::images_dir(&d, args.images.as_deref())?;
        let path = dir.join(&row.image);
        let image = pipeline::decode::decode(&path, u64::MAX).map_err(|e| {
            UserError(format!(
                "{}: cannot decode the image of `{key}`: {e:?}",
                path.display()
            ))
        })?;
        let (img, _) = pipeline::draw::render(&row, &image, FilterConfig::KEYPOINT_SCORE)
            .context("drawing")?;
        write_png(out, &img)?;
        eprintln!("tpp: drew `{key}` into {}", out.display());
        return Ok(0);
    }
    if let Some(out) = &args.plot {
        let mut scores = Vec::new();
        let mut shorts = Vec::new();
        let mut dist = inspect::Distributions::default();
        inspect::for_each_row(&d, |r| {
            scores.push(r.det_score);
            shorts.push((r.bbox[2] - r.bbox[0]).min(r.bbox[3] - r.bbox[1]));
            dist.add(r);
        })?;
        let data = pipeline::draw::PlotData::new(&scores, &shorts, dist.joint_angle);
        let img = pipeline::draw::plot(&data, scores.len() as u64).context("drawing")?;
        write_png(out, &img)?;
        eprintln!("tpp: plotted {} rows into {}", scores.len(), out.display());
        return Ok(0);
    }
    if args.rows.is_some() || args.key.is_some() {
        for r in inspect::select(&d, args.rows, args.key.as_deref())? {
            if args.json {
                println!("{}", inspect::row_json(&r));
            } else {
                println!(
                    "{}\t{}\tscore {:.3}\tbox {:?}\t{}x{}",
                    r.key, r.image, r.det_score, r.bbox, r.width, r.height
                );
                println!("  caption: {:?}", r.caption);
                println!("  root 6D: {:?}", &r.pose[..6]);
            }
        }
        return Ok(0);
    }
    if args.verify {
        let (rows, problems) = inspect::verify(&d)?;
        if args.json {
            println!(
                "{}",
                serde_json::json!({"rows": rows, "ok": problems.is_empty(), "problems": problems})
            );
        }
        for p in problems.iter().take(50) {
            eprintln!("tpp: {p}");
        }
        if problems.len() > 50 {
            eprintln!("tpp: ... and {} more problems", problems.len() - 50);
        }
        if problems.is_empty() {
            eprintln!(
                "tpp: {} verified: {rows} rows, no problems",
                args.path.display()
            );
            return Ok(0);
        }
        eprintln!(
            "tpp: {} FAILED verification: {} problem(s)",
            args.path.display(),
            problems.len()
        );
        return Ok(EXIT_VERIFY_FAILED);
    }
    let s = inspect::summary(&d)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        print_summary(&args.path, &s);
    }
    Ok(0)
}

fn print_summary(path: &std::path::Path, s: &serde_json::Value) {
    println!("{} ({})", path.display(), s["kind"].as_str().unwrap_or("?"));
    println!(
        "  rows {}  shards {}  bytes {}",
        s["rows"], s["shards"], s["bytes"]
    );
    if s["counts"].is_object() {
        let c = &s["counts"];
        println!(
            "  CSV rows {}  accepted {}  rejected {}  acceptance {:.1} %",
            c["rows_read"],
            c["accepted"],
            c["rejected"],
            100.0 * s["acceptance_rate"].as_f64().unwrap_or(0.0)
        );
        if let Some(by) = c["rejected_by_reason"].as_object() {
            for (k, v) in by {
                println!("    {k:<18} {v}");
            }
        }
    }
    for (name, label) in [
        ("det_score", "det score"),
        ("box_short_side", "box short side"),
        ("box_long_side", "box long side"),
    ] {
        let d = &s[name];
        if d["n"].as_u64().unwrap_or(0) > 0 {
            println!(
                "  {label:<15} min {:.3}  p05 {:.3}  p50 {:.3}  p95 {:.3}  max {:.3}",
                d["min"].as_f64().unwrap_or(0.0),
                d["p05"].as_f64().unwrap_or(0.0),
                d["p50"].as_f64().unwrap_or(0.0),
                d["p95"].as_f64().unwrap_or(0.0),
                d["max"].as_f64().unwrap_or(0.0)
            );
        }
    }
    println!(
        "  schema: {}",
        s["schema"]
            .as_array()
            .map(|a| a
                .iter()
                .map(|f| format!(
                    "{} {}",
                    f["name"].as_str().unwrap_or(""),
                    f["type"].as_str().unwrap_or("")
                ))
                .collect::<Vec<_>>()
                .join(", "))
            .unwrap_or_default()
    );
    for m in ["detector", "lifter"] {
        let v = &s["models"][m];
        if v.is_object() {
            println!(
                "  {m}: {} (sha256 {})",
                v["model_path"].as_str().unwrap_or("?"),
                v["sha256"].as_str().unwrap_or("?")
            );
        }
    }
    if s["config"].is_object() {
        println!("  filter: {}", s["config"]["filter"]);
    }
}

#[derive(Args, Debug)]
struct MergeArgs {
    /// The parts' output folders (every part, 0 to N-1, once).
    #[arg(required = true)]
    parts: Vec<PathBuf>,
    /// The dataset folder (gets dataset.json).
    #[arg(long)]
    out: PathBuf,
    /// Move the shards and rejected files into --out instead of referencing them in place.
    #[arg(long = "move")]
    move_files: bool,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Nothing on stderr but errors.
    #[arg(short, long)]
    quiet: bool,
}

fn merge(args: &MergeArgs) -> anyhow::Result<()> {
    let s = pipeline::merge::run_merge(&args.parts, &args.out, args.move_files)?;
    if !args.quiet {
        eprintln!(
            "tpp: merged {} parts: {} shards, {} accepted, {} rejected rows, in {}",
            s.parts,
            s.shards,
            s.accepted,
            s.rejected,
            args.out.join("dataset.json").display()
        );
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    Ok(())
}

#[derive(Args, Debug)]
struct BuildArgs {
    /// Folder that the CSV's image paths are relative to.
    #[arg(long)]
    images: PathBuf,
    /// Captions CSV with a header row (columns `image`, `caption`, optional `key`).
    #[arg(long)]
    captions: PathBuf,
    /// Output folder (shards/, rejected.parquet, manifest.json).
    #[arg(long)]
    out: PathBuf,
    /// Detector manifest (TOML) [default: the bundled demo detector].
    #[arg(long)]
    detector: Option<PathBuf>,
    /// Lifter manifest (TOML) [default: the bundled demo lifter].
    #[arg(long)]
    lifter: Option<PathBuf>,
    /// CSV column holding image paths.
    #[arg(long, default_value = "image")]
    image_column: String,
    /// CSV column holding captions.
    #[arg(long, default_value = "caption")]
    caption_column: String,
    /// CSV column holding keys [default: `key` if present, else the image value].
    #[arg(long)]
    key_column: Option<String>,
    /// Rows per shard.
    #[arg(long, default_value_t = ShardConfig::ROWS_PER_SHARD)]
    shard_rows: usize,
    /// Images per detector batch.
    #[arg(long, default_value_t = BuildConfig::BATCH_SIZE)]
    batch_size: usize,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Largest image decoded, in megapixels (from the header, before decoding).
    #[arg(long, default_value_t = BuildConfig::MAX_PIXELS as f64 / 1e6)]
    max_megapixels: f64,
    /// Minimum person score.
    #[arg(long, default_value_t = FilterConfig::PERSON_SCORE)]
    person_score: f32,
    /// A second detection at this score makes a crowd.
    #[arg(long, default_value_t = FilterConfig::CROWD_SCORE)]
    crowd_score: f32,
    /// NMS IoU threshold.
    #[arg(long, default_value_t = FilterConfig::NMS_IOU)]
    nms_iou: f32,
    /// Minimum shorter side of the person box, in pixels.
    #[arg(long, default_value_t = FilterConfig::MIN_BOX_SIDE)]
    min_box_side: f32,
    /// Score at which a keypoint is visible.
    #[arg(long, default_value_t = FilterConfig::KEYPOINT_SCORE)]
    keypoint_score: f32,
    /// Visible keypoints required (of 17).
    #[arg(long, default_value_t = FilterConfig::MIN_KEYPOINTS)]
    min_keypoints: usize,
    /// zstd level of the shards.
    #[arg(long, default_value_t = ShardConfig::ZSTD_LEVEL)]
    zstd_level: i32,
    /// Build only part I of N (0-based): the rows whose key hashes to I (see the README); or
    /// `auto`, from Slurm array or Kubernetes indexed-job variables.
    #[arg(long, value_name = "I/N|auto")]
    part: Option<String>,
    /// Number of parts, for `--part auto` under a Kubernetes indexed job.
    #[arg(long, value_name = "N")]
    parts: Option<u32>,
    /// The ONNX Runtime library (else TPP_ORT_LIB, ORT_DYLIB_PATH, or the set-up script's venv).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    /// Replace an existing build in --out.
    #[arg(long)]
    overwrite: bool,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// No progress bar or summary on stderr.
    #[arg(short, long)]
    quiet: bool,
}

impl BuildArgs {
    fn config(&self) -> anyhow::Result<BuildConfig> {
        let part = match &self.part {
            None => dataset::Part::WHOLE,
            Some(spec) => pipeline::partition::parse(spec, self.parts, &|v| std::env::var(v).ok())
                .map_err(UserError)?,
        };
        Ok(BuildConfig {
            part,
            images: self.images.clone(),
            captions: self.captions.clone(),
            out: self.out.clone(),
            detector: self
                .detector
                .clone()
                .unwrap_or_else(|| PathBuf::from(DEMO_DETECTOR)),
            lifter: self
                .lifter
                .clone()
                .unwrap_or_else(|| PathBuf::from(DEMO_LIFTER)),
            columns: Columns {
                image: self.image_column.clone(),
                caption: self.caption_column.clone(),
                key: self.key_column.clone(),
            },
            filter: FilterConfig {
                person_score: self.person_score,
                crowd_score: self.crowd_score,
                nms_iou: self.nms_iou,
                min_box_side: self.min_box_side,
                keypoint_score: self.keypoint_score,
                min_keypoints: self.min_keypoints,
            },
            max_pixels: (self.max_megapixels * 1e6).round() as u64,
            shard: ShardConfig {
                rows_per_shard: self.shard_rows,
                zstd_level: self.zstd_level,
            },
            batch_size: self.batch_size,
            threads: self.threads,
            ort_lib: self.ort_lib.clone(),
            overwrite: self.overwrite,
            progress: !self.quiet,
        })
    }
}

fn build(args: &BuildArgs) -> anyhow::Result<()> {
    if args.batch_size == 0 {
        return Err(UserError("--batch-size must be at least 1".into()).into());
    }
    let summary = run_build(&args.config()?)?;
    if !args.quiet && summary.already_complete {
        eprintln!(
            "tpp: {} already holds this build, complete; nothing to do",
            summary.out.display()
        );
    } else if !args.quiet {
        if summary.resumed_at_record > 1 {
            eprintln!("tpp: resumed at CSV record {}", summary.resumed_at_record);
        }
        eprintln!(
            "tpp: {} rows read, {} accepted, {} rejected, {} shard(s) in {} ({:.1} s, {:.1} rows/s)",
            summary.rows_read,
            summary.accepted,
            summary.rejected,
            summary.shards,
            summary.out.display(),
            summary.elapsed_s,
            summary.rows_per_s
        );
        for (reason, n) in &summary.rejected_by_reason {
            eprintln!("tpp:   {reason}: {n}");
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Build(args) => build(args),
        Command::Merge(args) => merge(args),
        Command::Train(TrainCommand::Pose(args)) => train_pose(args),
        Command::Sample(SampleCommand::Pose(args)) => sample_pose(args),
        Command::Inspect(args) => match inspect(args) {
            Ok(0) => Ok(()),
            Ok(code) => return ExitCode::from(code),
            Err(e) => Err(e),
        },
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.is::<Interrupted>() => {
            eprintln!("tpp: {e}");
            ExitCode::from(130)
        }
        Err(e) => {
            let user = e.chain().any(|c| c.is::<UserError>());
            eprintln!("tpp: error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::from(if user { 1 } else { 2 })
        }
    }
}
