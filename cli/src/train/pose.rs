//! `tpp train pose`: stage 1's flags, presets, the datasets checked against their manifests,
//! and its report.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;
use train::collective::World;

use super::{
    finish_rank, global_batch, launch_world, plot_losses, print_summary, ranked, training_config,
    with_progress,
};
use crate::exit::{Interrupted, UserError};
use train::pose::PoseUNetConfig;
use train::run::{TrainConfig, TrainSummary};

use super::default_text_encoder;
/// `tpp train pose` arguments.
#[derive(Args, Debug)]
pub struct TrainPoseArgs {
    /// A `tpp build` output, a `tpp merge` dataset, one shard, a folder of .parquet files (its
    /// subfolders too), or a glob pattern ('shards/*.parquet', quoted); repeat to train on several.
    #[arg(long = "data", required = true)]
    data: Vec<PathBuf>,
    /// The run folder (config, weights, EMA, checkpoint, metrics).
    #[arg(long)]
    out: PathBuf,
    /// Training settings (TOML; keys as in `train.json`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// U-Net size.
    #[arg(long, value_enum, default_value = "tiny")]
    preset: Preset,
    /// Optimiser steps [default: the config's `steps`, else 10000; a resumed run keeps its own].
    #[arg(long)]
    steps: Option<usize>,
    /// Poses per step, over all ranks of a data-parallel run [default: the config's
    /// `batch_size`, else 256; a resumed run keeps its own].
    #[arg(long)]
    batch_size: Option<usize>,
    /// Poses per step on each rank (a data-parallel run's global batch is this × ranks).
    #[arg(long, conflicts_with = "batch_size")]
    batch_per_rank: Option<usize>,
    /// Text encoder folder (config.json, model.safetensors, tokenizer.json) [default: the
    /// all-MiniLM-L6-v2 that scripts/setup.sh installs].
    #[arg(long)]
    text_encoder: Option<PathBuf>,
    #[command(flatten)]
    device: crate::device::DeviceFlag,
    #[command(flatten)]
    report: crate::args::Report,
}

/// Runs `tpp train pose` (on every rank of a data-parallel job).
pub fn train_pose(a: &TrainPoseArgs) -> Result<()> {
    let world = launch_world()?;
    ranked(&world, || pose_on(a, &world))
}

fn pose_on(a: &TrainPoseArgs, world: &World) -> Result<()> {
    for d in &a.data {
        if !dataset::is_pattern(d) && std::fs::symlink_metadata(d).is_err() {
            return Err(UserError(format!(
                "--data {}: no such file or folder (give a `tpp build --out` folder, a pose \
                 shard, a folder of shards or a glob)",
                d.display()
            ))
            .into());
        }
    }
    let req = TrainRequest {
        data: a.data.clone(),
        out: a.out.clone(),
        config: a.config.clone(),
        preset: a.preset,
        steps: a.steps,
        batch_size: global_batch(a.batch_size, a.batch_per_rank, world),
        text_encoder: a.text_encoder.clone(),
        progress: !a.report.quiet && world.is_root(),
        device: a.device,
    };
    let Some(s) = run(&req, world)? else {
        return Ok(());
    };
    if !a.report.quiet {
        print_summary(&s.summary, &s.device, &a.out);
    }
    if a.report.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    if s.interrupted {
        return Err(Interrupted.into());
    }
    Ok(())
}

/// U-Net sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
pub enum Preset {
    /// Widths 128, 256, one block per level: minutes on a CPU.
    Tiny,
    /// Widths 256, 512, 1024, two blocks per level.
    Base,
    /// Widths 320, 640, 1280, three blocks per level, 16 heads: for T5-XXL on GPUs.
    Paper,
}

impl Preset {
    /// The U-Net config for a text encoder of width `text_dim`.
    pub fn config(self, text_dim: usize) -> PoseUNetConfig {
        match self {
            Preset::Tiny => PoseUNetConfig::tiny(text_dim),
            Preset::Base => PoseUNetConfig::base(text_dim),
            Preset::Paper => PoseUNetConfig::new(vec![320, 640, 1280])
                .with_blocks_per_level(3)
                .with_heads(16)
                .with_text_dim(text_dim)
                .with_input_skip(Some(true)),
        }
    }
}

/// What `tpp train pose` was asked.
#[derive(Debug, Clone)]
pub struct TrainRequest {
    /// Dataset paths (build outputs, merged datasets, shards, folders of .parquet files, globs).
    pub data: Vec<PathBuf>,
    /// Run folder.
    pub out: PathBuf,
    /// TOML training config.
    pub config: Option<PathBuf>,
    /// U-Net size.
    pub preset: Preset,
    /// Overrides of the config.
    pub steps: Option<usize>,
    /// Override of the batch size.
    pub batch_size: Option<usize>,
    /// Text encoder folder.
    pub text_encoder: Option<PathBuf>,
    /// Progress bar on stderr.
    pub progress: bool,
    /// The device.
    pub device: crate::device::DeviceFlag,
}

/// The dataset's shards, each checked against what its manifest records: the size always, the
/// sha256 too when a run starts (a resumed run trusts what its start checked, and the size).
fn check_shards(data: &Path, d: &dataset::Dataset, fresh: bool) -> Result<Vec<PathBuf>> {
    let shards = d.shards();
    if shards.is_empty() {
        return Err(UserError(format!(
            "dataset {} holds no shards (did its build accept any row? see `tpp inspect {}`)",
            data.display(),
            data.display()
        ))
        .into());
    }
    for (path, info) in &shards {
        let Some(info) = info else { continue };
        let len = std::fs::metadata(path)
            .map_err(|e| UserError(format!("shard {}: {e}", path.display())))?
            .len();
        if len != info.bytes {
            return Err(UserError(format!(
                "shard {} is {len} bytes, its manifest says {}: the dataset was changed after it \
                 was written (check it with `tpp inspect {} --verify`)",
                path.display(),
                info.bytes,
                data.display()
            ))
            .into());
        }
        if fresh {
            dataset::check_file(path, info).map_err(|e| {
                UserError(format!(
                    "{} (check the dataset with `tpp inspect {} --verify`)",
                    dataset::error_chain(&e),
                    data.display()
                ))
            })?;
        }
    }
    Ok(shards.into_iter().map(|(p, _)| p).collect())
}

/// Every `--data`'s shards, checked, each file once; and whether any was built with the demo
/// models (warned about on rank 0).
fn shards_of(req: &TrainRequest, world: &World, fresh: bool) -> Result<(Vec<PathBuf>, bool)> {
    let mut shards: Vec<PathBuf> = Vec::new();
    let mut seen = std::collections::HashMap::new();
    let mut demo_models = false;
    for data in &req.data {
        // The error names the file; the flag is named here (e.g. motion data given to stage 1).
        let d = dataset::resolve(data)
            .map_err(|e| UserError(format!("--data {}", dataset::error_chain(&e))))?;
        if d.demo_models() && req.progress && world.is_root() {
            eprintln!(
                "tpp: WARNING: {} was built with the synthetic demo models (they detect red regions, not people): this trains on a pipeline test, not on a dataset",
                data.display()
            );
        }
        demo_models |= d.demo_models();
        for s in check_shards(data, &d, fresh)? {
            let real = std::fs::canonicalize(&s).unwrap_or_else(|_| s.clone());
            if let Some(first) = seen.insert(real, s.clone()) {
                // One file under two names (a link, two --data, or a glob that matches both).
                return Err(UserError(format!(
                    "{} is given twice ({} is the same file): each file trains once per epoch",
                    s.display(),
                    first.display()
                ))
                .into());
            }
            shards.push(s);
        }
    }
    Ok((shards, demo_models))
}

/// Runs (or resumes) a training run: the report on rank 0, `None` on the other ranks.
pub fn run(req: &TrainRequest, world: &World) -> Result<Option<TrainReport>> {
    let fresh = !req.out.join(train::run::files::CHECKPOINT).exists();
    let (shards, demo_models) = shards_of(req, world, fresh)?;
    let (cfg, note) = training_config(
        req.config.as_deref(),
        req.steps,
        req.batch_size,
        TrainConfig::default().batch_size,
        &req.out,
    )?;
    if let Some(n) = &note
        && req.progress
    {
        eprintln!("tpp: note: {n}");
    }
    let text = match &req.text_encoder {
        Some(p) => p.clone(),
        None => default_text_encoder().ok_or_else(|| {
            UserError("no text encoder found: run scripts/setup.sh, or pass --text-encoder DIR (config.json, model.safetensors, tokenizer.json)".into())
        })?,
    };
    let text_dim = train::text::TextEncoder::width_of(&text)
        .map_err(|e| UserError(dataset::error_chain(&e)))?;
    let model = req.preset.config(text_dim);
    let opened = crate::device::open_for(&req.device, world, !req.progress)?;
    let device = opened.device.clone().autodiff();
    let (s, interrupted) = with_progress(req.progress, cfg.steps, |on_log| {
        train::pose::train(
            shards,
            &req.out,
            &model,
            &cfg,
            &text,
            train::run::Job {
                device: &device,
                world,
                threads: opened.threads,
                on_log,
            },
        )
    })?;
    if !world.is_root() {
        finish_rank(interrupted)?;
        return Ok(None);
    }
    let loss_png = plot_losses(&req.out)?;
    Ok(Some(TrainReport {
        interrupted,
        summary: s,
        device: opened.name.clone(),
        text_encoder: text,
        loss_png,
        demo_models,
    }))
}

/// What `tpp train pose` reports (`--json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainReport {
    /// The training loop's summary.
    #[serde(flatten)]
    pub summary: TrainSummary,
    /// The burn device it ran on.
    pub device: String,
    /// The text encoder folder.
    pub text_encoder: PathBuf,
    /// The loss curve, when there was anything to plot.
    pub loss_png: Option<PathBuf>,
    /// Stopped by Ctrl-C / SIGINT / SIGTERM (after writing a checkpoint).
    pub interrupted: bool,
    /// The dataset was built with the synthetic demo models.
    pub demo_models: bool,
}
