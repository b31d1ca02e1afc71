//! `tpp train motion`: stage 2's flags, its motion data checked against the manifests, and
//! its report.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use train::collective::World;
use train::run::TrainSummary;

use super::{
    finish_rank, global_batch, launch_world, plot_losses, print_summary, ranked, training_config,
    with_progress,
};
use crate::exit::{Interrupted, UserError};

/// `tpp train motion` arguments.
#[derive(Args, Debug)]
pub struct TrainMotionArgs {
    /// Text-conditional motion data: a `tpp motion import` output, a motion shard, a folder of
    /// motion shards or a glob (repeat for several).
    #[arg(long = "data", required = true)]
    data: Vec<PathBuf>,
    /// The stage-1 run (`tpp train pose --out`) whose EMA weights, config, normalisation and
    /// text encoder stage 2 starts from.
    #[arg(long)]
    init: PathBuf,
    /// The run folder.
    #[arg(long)]
    out: PathBuf,
    /// Unconditional motion data (e.g. GTA-Human imported as motions; always trained with the
    /// null text); repeat for several.
    #[arg(long)]
    unconditional: Vec<PathBuf>,
    /// Share of each batch drawn from --unconditional (refused without it).
    #[arg(
        long,
        requires = "unconditional",
        default_value_t = train::motion::MotionTrainConfig::UNCONDITIONAL_SHARE
    )]
    unconditional_share: f64,
    /// The longest window of an example, in frames at 20 fps (HumanML3D's 196 by default).
    #[arg(long, default_value_t = train::motion::MotionTrainConfig::FRAMES)]
    frames: usize,
    /// Training settings (TOML; keys as in `train.json`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Optimiser steps [default: the config's `steps`, else 10000; a resumed run keeps its own].
    #[arg(long)]
    steps: Option<usize>,
    /// Motions per step, over all ranks of a data-parallel run [default: the config's
    /// `batch_size`, else 32; a resumed run keeps its own].
    #[arg(long)]
    batch_size: Option<usize>,
    /// Motions per step on each rank (a data-parallel run's global batch is this × ranks).
    #[arg(long, conflicts_with = "batch_size")]
    batch_per_rank: Option<usize>,
    /// Peak learning rate [default: the config's `lr`, else a third of stage 1's default for
    /// the network: 1e-3 for tiny].
    #[arg(long)]
    lr: Option<f64>,
    /// Text encoder folder [default: the stage-1 run's]; refused if it is another encoder.
    #[arg(long)]
    text_encoder: Option<PathBuf>,
    #[command(flatten)]
    device: crate::device::DeviceFlag,
    #[command(flatten)]
    report: crate::args::Report,
}

/// Motions per step when neither the config nor a flag says: stage 2's batches hold up to
/// 196 frames each.
pub const MOTION_BATCH: usize = 32;

/// The shards of motion data (an import folder or a motion shard), sizes checked against the
/// manifest (and sha256 when a run starts).
pub(crate) fn motion_shards(paths: &[PathBuf], fresh: bool, flag: &str) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        // A plain folder of Parquet files or a glob: motion shards without a manifest.
        if let Ok(dataset::Dataset::Files(_, files)) = dataset::resolve(p) {
            if let Some(bad) = files.iter().find(|f| !dataset::motion::is_motion_shard(f)) {
                return Err(UserError(format!(
                    "{flag} {}: {} is not a motion shard (no motion columns)",
                    p.display(),
                    bad.display()
                ))
                .into());
            }
            out.extend(files);
            continue;
        }
        if !p.exists() {
            return Err(UserError(format!(
                "{flag} {}: no such file or folder (give a `tpp motion import --out` folder, \
                 motion shards or a glob)",
                p.display()
            ))
            .into());
        }
        if !report::motions::is_motions(p) {
            return Err(UserError(format!(
                "{flag} {} is not motion data (a `tpp motion import` output or a motion shard){}",
                p.display(),
                if dataset::resolve(p).is_ok() {
                    "; it holds pose shards, which train stage 1 (`tpp train pose`)"
                } else {
                    ""
                }
            ))
            .into());
        }
        let m =
            report::motions::open_motions(p).map_err(|e| UserError(dataset::error_chain(&e)))?;
        for (path, info) in m.shards {
            if let Some(info) = &info {
                let len = std::fs::metadata(&path)
                    .map_err(|e| UserError(format!("shard {}: {e}", path.display())))?
                    .len();
                if len != info.bytes || (fresh && dataset::check_file(&path, info).is_err()) {
                    return Err(UserError(format!(
                        "shard {} differs from what {} records: the data was changed after it was written (check it with `tpp inspect {} --verify`)",
                        path.display(),
                        p.display(),
                        p.display()
                    ))
                    .into());
                }
            }
            out.push(path);
        }
    }
    if out.is_empty() && !paths.is_empty() {
        return Err(UserError(format!("{flag}: the motion data holds no shards")).into());
    }
    Ok(out)
}

/// The stage-2 settings: the flags, and for a resumed run what they do not set from its
/// `motion.json` (with a note when that is the ground positions of a run recorded before the
/// ground velocity).
fn motion_config(a: &TrainMotionArgs, quiet: bool) -> Result<train::motion::MotionTrainConfig> {
    let mut mcfg = train::motion::MotionTrainConfig {
        frames: a.frames,
        unconditional_share: a.unconditional_share,
        ..Default::default()
    };
    let saved =
        train::motion::recorded_config(&a.out).map_err(|e| UserError(dataset::error_chain(&e)))?;
    if let Some(saved) = saved {
        mcfg.ground = saved.ground;
        if saved.ground == train::motion::GroundTranslation::Position && !quiet {
            eprintln!(
                "tpp: note: {} was recorded before the ground velocity: it resumes with the \
                 root's ground positions (a new run learns the root's velocity)",
                a.out.display()
            );
        }
    }
    Ok(mcfg)
}

/// Runs `tpp train motion` (on every rank of a data-parallel job).
pub fn train_motion(a: &TrainMotionArgs) -> Result<()> {
    let world = launch_world()?;
    ranked(&world, || motion_on(a, &world))
}

fn motion_on(a: &TrainMotionArgs, world: &World) -> Result<()> {
    let quiet = a.report.quiet || !world.is_root();
    let fresh = !a.out.join(train::run::files::CHECKPOINT).exists();
    let data = train::motion::MotionData {
        shards: motion_shards(&a.data, fresh, "--data")?,
        unconditional: motion_shards(&a.unconditional, fresh, "--unconditional")?,
    };
    let batch = global_batch(a.batch_size, a.batch_per_rank, world);
    let (mut cfg, note) =
        training_config(a.config.as_deref(), a.steps, batch, MOTION_BATCH, &a.out)?;
    if let Some(lr) = a.lr {
        cfg.lr = Some(lr);
    }
    if let Some(n) = &note
        && !quiet
    {
        eprintln!("tpp: note: {n}");
    }
    let mcfg = motion_config(a, quiet)?;
    let opened = crate::device::open_for(&a.device, world, quiet)?;
    let device = opened.device.clone().autodiff();
    let (summary, interrupted) = with_progress(!quiet, cfg.steps, |on_log| {
        train::motion::train_motion(
            &data,
            &a.init,
            &a.out,
            &cfg,
            &mcfg,
            a.text_encoder.as_deref(),
            train::run::Job {
                device: &device,
                world,
                threads: opened.threads,
                on_log,
            },
        )
    })?;
    if !world.is_root() {
        return finish_rank(interrupted);
    }
    let loss_png = plot_losses(&a.out)?;
    let report = MotionTrainReport {
        summary,
        device: opened.name.clone(),
        init: a.init.clone(),
        loss_png,
        interrupted,
        frames: a.frames,
        ground: mcfg.ground,
        batch_size: cfg.batch_size,
    };
    if !a.report.quiet {
        print_summary(&report.summary, &report.device, &a.out);
    }
    if a.report.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    if interrupted {
        return Err(Interrupted.into());
    }
    Ok(())
}

/// What `tpp train motion` reports (`--json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct MotionTrainReport {
    /// The training loop's summary.
    #[serde(flatten)]
    pub summary: TrainSummary,
    /// The burn device it ran on.
    pub device: String,
    /// The stage-1 run it started from.
    pub init: PathBuf,
    /// The loss curve, when there was anything to plot.
    pub loss_png: Option<PathBuf>,
    /// Stopped by Ctrl-C / SIGINT / SIGTERM (after writing a checkpoint).
    pub interrupted: bool,
    /// The longest window, frames.
    pub frames: usize,
    /// How the root's ground translation was learnt (`velocity`; `position` in a run recorded
    /// before that).
    pub ground: train::motion::GroundTranslation,
    /// Motions per step.
    pub batch_size: usize,
}
