//! `tpp build`: arguments → [`BuildConfig`] → [`pipeline::run_build`], with a progress bar
//! and the summary.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use dataset::ShardConfig;
use detect::FilterConfig;
use pipeline::captions::Columns;
use pipeline::{BuildConfig, Progress, run_build};

use crate::exit::UserError;

/// Said when a build uses a synthetic model, at the start and in the summary.
const DEMO_WARNING: &str = "tpp: WARNING: this build uses the synthetic demo models (they detect red regions and regress poses from colour statistics; they do not see people): its output is a pipeline test, not a dataset; point --detector and --lifter at real exports (manifests/README.md)";

/// `tpp build` arguments.
#[derive(Args, Debug)]
pub struct BuildArgs {
    /// Folder that the CSV's image paths are relative to.
    #[arg(long)]
    images: PathBuf,
    /// Captions CSV with a header row (columns `image`, `caption`, optional `key`).
    #[arg(long)]
    captions: PathBuf,
    /// Output folder (shards/, rejected.parquet, manifest.json).
    #[arg(long)]
    out: PathBuf,
    /// Detector manifest (TOML) for a YOLO-pose export (manifests/README.md shows one); the
    /// synthetic demo detector is manifests/demo/detector.toml.
    #[arg(long)]
    detector: PathBuf,
    /// Lifter manifest (TOML) for an HMR 2.0 / PyMAF-X style SMPL regressor export; the
    /// synthetic demo lifter is manifests/demo/lifter.toml.
    #[arg(long)]
    lifter: PathBuf,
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
    /// Images per model run, detector and lifter (0 = 1 on the CPU, 16 on a GPU).
    #[arg(long, default_value_t = 0)]
    batch_size: usize,
    /// Detector sessions, each with its own copy of the model, run side by side by the
    /// --threads workers (0 = one per thread on the CPU, at most 8, and one on a GPU). Small
    /// models run faster as one single-threaded session per core than as one session with many
    /// threads.
    #[arg(long, default_value_t = 0)]
    detector_sessions: usize,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// ONNX Runtime's intra-op threads per session (0 = the detector's sessions share
    /// --threads, and the lifter has them all).
    #[arg(long, default_value_t = 0)]
    ort_threads: usize,
    /// Largest image decoded, in megapixels (held by the header, by the decoder's own header
    /// reading and on the decoded image; files are read only up to what such an image can need).
    #[arg(long, default_value_t = BuildConfig::MAX_PIXELS as f64 / 1e6)]
    max_megapixels: f64,
    /// How images are decoded: `reduced` decodes JPEGs at 1/2, 1/4 or 1/8 of their size when
    /// the models need no more (boxes and keypoints are still in full-resolution pixels);
    /// `full` decodes every image fully (the rule of builds made before this flag).
    #[arg(long, value_enum, default_value = "reduced")]
    decode: DecodeArg,
    /// Where the models run: `cpu`, or `cuda` / `cuda:N` (ONNX Runtime's CUDA provider, from the
    /// onnxruntime-gpu wheel: `scripts/setup.sh --gpu`). Without a usable GPU the build stops
    /// before reading any image, saying what is missing.
    #[arg(long, default_value = "cpu", value_parser = runtime::Device::parse)]
    device: runtime::Device,
    /// Minimum person score.
    #[arg(long, default_value_t = FilterConfig::PERSON_SCORE)]
    person_score: f32,
    /// A second detection at this score makes a crowd, if its box is large enough
    /// (--min-other-area).
    #[arg(long, default_value_t = FilterConfig::CROWD_SCORE)]
    crowd_score: f32,
    /// A second detection counts only with at least this share of the person's box area (0:
    /// every one counts, the rule of builds made before this flag).
    #[arg(long, default_value_t = FilterConfig::MIN_OTHER_AREA)]
    min_other_area: f32,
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
    /// Build only part I of N (0-based): the rows whose key hashes to I (see docs/build.md); or
    /// `auto`, from Slurm array or Kubernetes indexed-job variables.
    #[arg(long, value_name = "I/N|auto")]
    part: Option<String>,
    /// Number of parts, for `--part auto` under a Kubernetes indexed job.
    #[arg(long, value_name = "N")]
    parts: Option<u32>,
    /// The ONNX Runtime library (else TPP_ORT_LIB, ORT_DYLIB_PATH, or the set-up script's venv).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    /// Replace an existing build in --out (only the files tpp wrote are removed).
    #[arg(long)]
    overwrite: bool,
    /// Write into a non-empty --out that is not a tpp build, beside its files (none replaced).
    #[arg(long)]
    allow_non_empty: bool,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Only errors on stderr: no progress bar, messages, summary or warnings (OpenCV's and
    /// libjpeg's included; each image's problem is still recorded in rejected.parquet, and
    /// the use of the demo models in manifest.json).
    #[arg(short, long)]
    quiet: bool,
}

/// What `tpp build` adds to clap's list of missing arguments when a model manifest is among
/// them: the models are never taken by default (a forgotten flag must not build a dataset
/// with the demo models), so the error says where real ones come from and how to ask for the
/// demo ones.
pub const MISSING_MODELS_HINT: &str = "tpp build needs --detector and --lifter: the manifests of \
     your detector and SMPL regressor exports (manifests/README.md shows both)\nhint: to try the \
     pipeline on the synthetic demo models, pass --detector manifests/demo/detector.toml \
     --lifter manifests/demo/lifter.toml (they detect red regions, not people)";

impl BuildArgs {
    /// The pixel limit, 0 when the flag is not a positive number (refused later, by name).
    pub fn max_pixels(&self) -> u64 {
        megapixels(self.max_megapixels)
    }

    fn config(&self) -> Result<BuildConfig> {
        let part = match &self.part {
            None if self.parts.is_some() => {
                return Err(UserError(
                    "--parts is read only with --part auto (for a Kubernetes indexed job); \
                     with --part I/N the count is N"
                        .into(),
                )
                .into());
            }
            None => dataset::Part::WHOLE,
            Some(spec) => pipeline::partition::parse(spec, self.parts, &|v| std::env::var(v).ok())
                .map_err(UserError)?,
        };
        Ok(BuildConfig {
            part,
            images: self.images.clone(),
            captions: self.captions.clone(),
            out: self.out.clone(),
            detector: self.detector.clone(),
            lifter: self.lifter.clone(),
            columns: Columns {
                image: self.image_column.clone(),
                caption: self.caption_column.clone(),
                key: self.key_column.clone(),
            },
            filter: FilterConfig {
                person_score: self.person_score,
                crowd_score: self.crowd_score,
                min_other_area: self.min_other_area,
                nms_iou: self.nms_iou,
                min_box_side: self.min_box_side,
                keypoint_score: self.keypoint_score,
                min_keypoints: self.min_keypoints,
            },
            max_pixels: self.max_pixels(),
            decode: match self.decode {
                DecodeArg::Reduced => pipeline::scale::DecodePolicy::Reduced,
                DecodeArg::Full => pipeline::scale::DecodePolicy::Full,
            },
            shard: ShardConfig {
                rows_per_shard: self.shard_rows,
                zstd_level: self.zstd_level,
            },
            batch_size: self.batch_size,
            detector_sessions: self.detector_sessions,
            threads: self.threads,
            ort_threads: self.ort_threads,
            ort_lib: self.ort_lib.clone(),
            device: self.device,
            overwrite: self.overwrite,
            allow_non_empty: self.allow_non_empty,
        })
    }
}

/// Pixels of `mp` megapixels; 0 for NaN, infinite, zero or negative values.
pub fn megapixels(mp: f64) -> u64 {
    if mp.is_finite() && mp > 0.0 && mp * 1e6 < u64::MAX as f64 {
        ((mp * 1e6).round() as u64).max(1)
    } else {
        0
    }
}

/// Runs `tpp build`.
pub fn run(args: &BuildArgs) -> Result<()> {
    if args.quiet {
        // Errors still reach the terminal, through the kept copy of stderr.
        crate::stderr::silence_libraries().context("silencing stderr for -q")?;
    }
    let demo = [&args.detector, &args.lifter]
        .iter()
        .any(|m| pipeline::models::is_synthetic(m));
    if demo && !args.quiet {
        eprintln!("{DEMO_WARNING}");
    }
    let pb = crate::progress::bar(
        !args.quiet,
        0,
        "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} rows · {per_sec} · ETA {eta} · {msg}",
    );
    let summary = run_build(&args.config()?, &|p: &Progress| {
        pb.set_length(p.records_total);
        pb.set_position(p.records_done);
        pb.set_message(format!("accepted {} · rejected {}", p.accepted, p.rejected));
    })?;
    pb.finish_and_clear();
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
        if summary.demo_models {
            eprintln!("{DEMO_WARNING}");
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(())
}

/// `--decode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DecodeArg {
    /// JPEGs at the smallest scale the models need.
    Reduced,
    /// Every image at full resolution.
    Full,
}
