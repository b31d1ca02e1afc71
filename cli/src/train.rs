//! `tpp train pose` and `tpp train motion`: the command-line side of stage-1 and stage-2
//! training — presets, the TOML config, the default text encoder, the device, a progress bar,
//! Ctrl-C, `loss.png` — around [`train::pose::train`] and
//! [`train::motion::train_motion`].

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use train::collective::World;
use train::pose::PoseUNetConfig;
use train::run::{StepLog, TrainConfig, TrainSummary};

use crate::exit::{Interrupted, UserError};

/// `tpp train` subcommands.
#[derive(Subcommand, Debug)]
pub enum TrainCommand {
    /// Stage 1: the text-to-pose diffusion U-Net (resumes when --out holds a checkpoint).
    #[command(after_help = "Examples:
  tpp train pose --data example/out --out example/run --steps 300 --batch-size 16
  tpp train pose --data /data/tpp/all --out runs/base --preset base --config train.toml
  mpirun -n 4 tpp train pose --data /data/tpp/all --out runs/base --batch-per-rank 64")]
    Pose(TrainPoseArgs),
    /// Stage 2: temporal layers on a stage-1 run, fine-tuned on motion shards (resumes when
    /// --out holds a checkpoint).
    #[command(after_help = "Examples:
  tpp train motion --data motions --init runs/base --out runs/motion
  tpp train motion --data motions --unconditional gta-motions --init runs/base \\
      --out runs/motion --frames 64 --steps 300")]
    Motion(TrainMotionArgs),
}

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
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Only errors and warnings on stderr: no progress bar, messages or summary.
    #[arg(short, long)]
    quiet: bool,
}

/// Motions per step when neither the config nor a flag says: stage 2's batches hold up to
/// 196 frames each.
pub const MOTION_BATCH: usize = 32;

/// The shards of motion data (an import folder or a motion shard), sizes checked against the
/// manifest (and sha256 when a run starts).
fn motion_shards(paths: &[PathBuf], fresh: bool, flag: &str) -> Result<Vec<PathBuf>> {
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

/// The training settings. A run that starts takes the defaults (`default_batch` when neither
/// the file nor a flag sets the batch size); a run that resumes takes its own `train.json`,
/// so that a default changed since it started does not change it. Over that: the keys the
/// TOML file sets, then the flags. Returns the settings and, for a resumed run recorded before
/// the EMA warm-up rule, the note that it keeps its old rule.
fn training_config(
    path: Option<&Path>,
    steps: Option<usize>,
    batch_size: Option<usize>,
    default_batch: usize,
    out: &Path,
) -> Result<(TrainConfig, Option<String>)> {
    let resumed = out.join("checkpoint.json").exists() && out.join("train.json").is_file();
    let (base, note) = if resumed {
        let (saved, legacy) =
            TrainConfig::read_record(out).map_err(|e| UserError(dataset::error_chain(&e)))?;
        let note = legacy.then(|| {
            format!(
                "{} was recorded before the EMA warm-up rule: it resumes with its constant EMA \
                 decay {} (a new run warms the EMA up)",
                out.display(),
                saved.ema_decay
            )
        });
        (saved, note)
    } else {
        let base = TrainConfig {
            batch_size: default_batch,
            ..TrainConfig::default()
        };
        (base, None)
    };
    let mut cfg = match path {
        Some(p) => overlay(base, p)?,
        None => base,
    };
    if let Some(s) = steps {
        cfg.steps = s;
    }
    if let Some(b) = batch_size {
        cfg.batch_size = b;
    }
    Ok((cfg, note))
}

/// `base` with the keys the TOML file `p` sets (keys as in `train.json`; an unknown key or a
/// wrong type is refused, naming the file).
fn overlay(base: TrainConfig, p: &Path) -> Result<TrainConfig> {
    let text = std::fs::read_to_string(p)
        .map_err(|e| UserError(format!("cannot read {}: {e}", p.display())))?;
    let invalid = |e: &dyn std::fmt::Display| {
        UserError(format!("invalid training config {}: {e}", p.display()))
    };
    // Parsed whole first: unknown keys and wrong types are refused here.
    toml::from_str::<TrainConfig>(&text).map_err(|e| invalid(&e))?;
    let given = toml::from_str::<toml::Table>(&text).map_err(|e| invalid(&e))?;
    // Merged as TOML, not JSON: JSON has no NaN or infinity, which must reach `validate`.
    let mut merged = toml::Table::try_from(base)?;
    merged.extend(given);
    Ok(merged.try_into().map_err(|e| invalid(&e))?)
}

/// Runs `tpp train motion` (on every rank of a data-parallel job).
pub fn train_motion(a: &TrainMotionArgs) -> Result<()> {
    let world = launch_world()?;
    ranked(&world, || motion_on(a, &world))
}

fn motion_on(a: &TrainMotionArgs, world: &World) -> Result<()> {
    let quiet = a.quiet || !world.is_root();
    let fresh = !a.out.join("checkpoint.json").exists();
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
    let mcfg = train::motion::MotionTrainConfig {
        frames: a.frames,
        unconditional_share: a.unconditional_share,
    };
    let base = device_for(world)?;
    let device = base.clone().autodiff();
    let (summary, interrupted) = with_progress(!quiet, cfg.steps, |on_log| {
        train::motion::train_motion(
            &data,
            &a.init,
            &a.out,
            &cfg,
            &mcfg,
            a.text_encoder.as_deref(),
            &device,
            world,
            on_log,
        )
    })?;
    if !world.is_root() {
        return finish_rank(interrupted);
    }
    let loss_png = plot_losses(&a.out)?;
    let report = MotionTrainReport {
        summary,
        device: describe(&base),
        init: a.init.clone(),
        loss_png,
        interrupted,
        frames: a.frames,
        batch_size: cfg.batch_size,
    };
    if !a.quiet {
        print_summary(&report.summary, &report.device, &a.out);
    }
    if a.json {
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
    /// Motions per step.
    pub batch_size: usize,
}

/// The world this process trains in (one process, or the ranks of the MPI job that
/// launched it).
fn launch_world() -> Result<World> {
    World::from_launcher().map_err(|e| UserError(dataset::error_chain(&e)).into())
}

/// The global batch from `--batch-size` or `--batch-per-rank` (× the ranks), when either is
/// given.
fn global_batch(batch: Option<usize>, per_rank: Option<usize>, world: &World) -> Option<usize> {
    batch.or(per_rank.map(|b| b * world.size()))
}

/// Runs one rank's share of a data-parallel command. An error on one rank ends the whole job
/// (MPI_Abort, with the error and the rank on stderr) instead of leaving the others waiting in
/// a collective; an interrupt is not an error here (every rank stops at the same checkpoint
/// and exits 130). In one process this is `f`.
fn ranked(world: &World, f: impl FnOnce() -> Result<()>) -> Result<()> {
    let result = f();
    match result {
        Err(e) if world.is_parallel() && crate::exit::code_of(&e) != crate::exit::INTERRUPTED => {
            eprintln!("tpp: {}: error: {}", world.describe(), chain(&e));
            world.abort(i32::from(crate::exit::code_of(&e)))
        }
        r => r,
    }
}

/// An error and its causes on one line.
fn chain(e: &anyhow::Error) -> String {
    e.chain()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(": ")
}

/// How a rank other than 0 ends: rank 0 plots, reports and prints.
fn finish_rank(interrupted: bool) -> Result<()> {
    if interrupted {
        return Err(Interrupted.into());
    }
    Ok(())
}

/// The one-line summary on stderr.
fn print_summary(s: &TrainSummary, device: &str, out: &Path) {
    let on = if s.world_size > 1 {
        format!("{} processes on {device} each", s.world_size)
    } else {
        device.to_string()
    };
    if s.replica_resyncs > 0 {
        eprintln!(
            "tpp: WARNING: at {} checkpoint(s) a rank's weights had drifted from rank 0's and were reset to them (ranks on different hardware or libraries?)",
            s.replica_resyncs
        );
    }
    eprintln!(
        "tpp: trained to step {} (started at {}) on {on}, {} step(s) and {} row(s) skipped; loss {} → {}; run in {}",
        s.steps,
        s.resumed_at,
        s.skipped,
        s.rows_skipped,
        s.first_loss.map_or("-".into(), |l| format!("{l:.4}")),
        s.last_loss.map_or("-".into(), |l| format!("{l:.4}")),
        out.display()
    );
    match (&s.validation, &s.validation_absent) {
        (Some(v), _) => {
            let buckets: Vec<String> = v
                .buckets
                .iter()
                .map(|b| format!("t {}–{} {:.4}", b.t_from, b.t_to - 1, b.ema.mse))
                .collect();
            eprintln!(
                "tpp: validation on {} held-out: EMA v-MSE {}",
                s.held_out,
                buckets.join(", ")
            );
            match (&v.retrieval, &v.retrieval_absent) {
                (Some(r), _) => eprintln!(
                    "tpp: retrieval over {} validation captions: R@1 {:.3}, R@3 {:.3} (among {} poses), median {:.1}° from the caption's own pose",
                    r.captions, r.r1, r.r3, r.gallery, r.median_angle_deg
                ),
                (None, Some(why)) => eprintln!("tpp: no retrieval: {why}"),
                (None, None) => {}
            }
            if let Some(f) = &v.frame_step {
                eprintln!(
                    "tpp: sampled motions move {:.1}° per frame (median body-joint angle between frames); the held-out motions {:.1}°",
                    f.samples_deg, f.real_deg
                );
            }
        }
        (None, Some(why)) => eprintln!("tpp: no validation: {why}"),
        (None, None) => {}
    }
}

/// Runs a training loop under a progress bar of `steps` steps and the interrupt flag: the
/// loop's `on_log` moves the bar and stops the run at Ctrl-C / SIGTERM. Returns the summary
/// and whether it was interrupted.
fn with_progress(
    progress: bool,
    steps: usize,
    train: impl FnOnce(
        &mut dyn FnMut(&StepLog) -> ControlFlow<()>,
    ) -> Result<TrainSummary, train::TrainError>,
) -> Result<(TrainSummary, bool)> {
    let pb = crate::progress::bar(
        progress,
        steps as u64,
        "{spinner} [{elapsed_precise}] {wide_bar} step {pos}/{len} · ETA {eta} · {msg}",
    );
    let interrupted = interrupt_flag();
    let mut retrieval = String::new();
    let mut on_log = |l: &StepLog| {
        pb.set_position(l.step as u64);
        let sync = if l.sync_ms > 0.0 {
            format!(" · gradient sync {:.0} ms/step", l.sync_ms)
        } else {
            String::new()
        };
        if let Some(r) = l.validation.as_ref().and_then(|v| v.retrieval.as_ref()) {
            retrieval = format!(
                " · val R@1 {:.2} ({:.1}° to own, step {})",
                r.r1, r.median_angle_deg, l.step
            );
        }
        pb.set_message(format!(
            "loss {:.4} · {:.0} samples/s · skipped {}{sync}{retrieval}",
            l.loss, l.samples_per_s, l.skipped
        ));
        if interrupted.load(Ordering::SeqCst) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let s = train(&mut on_log)?;
    pb.finish_and_clear();
    // Stopped early: by a signal here, or (data-parallel) by one that reached another rank.
    let stopped = interrupted.load(Ordering::SeqCst) || s.steps < steps;
    Ok((s, stopped))
}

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
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Only errors and warnings on stderr: no progress bar, messages or summary.
    #[arg(short, long)]
    quiet: bool,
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
        progress: !a.quiet && world.is_root(),
    };
    let Some(s) = run(&req, world)? else {
        return Ok(());
    };
    if !a.quiet {
        print_summary(&s.summary, &s.device, &a.out);
    }
    if a.json {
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
                .with_text_dim(text_dim),
        }
    }
}

/// The burn backends this binary was built with, in the order burn prefers them.
pub const BACKENDS: &[&str] = &[
    #[cfg(feature = "wgpu")]
    "wgpu",
    "flex",
];

/// The device to train or sample on: burn's default (a GPU backend when one is compiled in,
/// else the CPU `flex` backend), or the one `BURN_DEVICE` names, which must be compiled in.
pub fn device() -> Result<burn::prelude::Device> {
    if let Ok(name) = std::env::var("BURN_DEVICE")
        && !BACKENDS.contains(&name.as_str())
    {
        return Err(UserError(format!(
            "BURN_DEVICE={name}: this tpp was built with {} only{}",
            BACKENDS.join(", "),
            if cfg!(feature = "wgpu") {
                ""
            } else {
                " (GPUs: rebuild with `--features wgpu`)"
            }
        ))
        .into());
    }
    Ok(burn::prelude::Device::default())
}

/// The device in plain words, for summaries: "the CPU (flex)" or "a GPU (wgpu)".
pub fn describe(d: &burn::prelude::Device) -> String {
    match d.as_dispatch() {
        burn_dispatch::DispatchDevice::Flex(_) => "the CPU (flex)".into(),
        // The only other backend this binary can be built with (`--features wgpu`).
        _ => "a GPU (wgpu)".into(),
    }
}

/// The device of this rank: [`device`], except that the ranks of a data-parallel run on GPUs
/// take the GPU of their local rank (one process per GPU).
pub fn device_for(world: &World) -> Result<burn::prelude::Device> {
    let d = device()?;
    #[cfg(feature = "wgpu")]
    if world.is_parallel() && !matches!(d.as_dispatch(), burn_dispatch::DispatchDevice::Flex(_)) {
        return Ok(burn::prelude::Device::wgpu(
            burn::tensor::DeviceKind::DiscreteGpu(world.local_rank()),
        ));
    }
    let _ = world;
    Ok(d)
}

/// The all-MiniLM-L6-v2 folder that `scripts/setup.sh` installs.
pub fn default_text_encoder() -> Option<PathBuf> {
    train::text::installed_minilm()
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

/// Runs (or resumes) a training run: the report on rank 0, `None` on the other ranks.
pub fn run(req: &TrainRequest, world: &World) -> Result<Option<TrainReport>> {
    let fresh = !req.out.join("checkpoint.json").exists();
    let mut shards: Vec<PathBuf> = Vec::new();
    let mut seen = std::collections::HashSet::new();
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
            if !seen.insert(std::fs::canonicalize(&s).unwrap_or_else(|_| s.clone())) {
                return Err(UserError(format!(
                    "{} is given twice (by more than one --data): each file trains once per epoch",
                    s.display()
                ))
                .into());
            }
            shards.push(s);
        }
    }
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
    let base = device_for(world)?;
    let device = base.clone().autodiff();
    let (s, interrupted) = with_progress(req.progress, cfg.steps, |on_log| {
        train::pose::train(
            shards, &req.out, &model, &cfg, &text, &device, world, on_log,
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
        device: describe(&base),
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

/// Set by the first Ctrl-C, SIGINT or SIGTERM: the run stops at its next metrics line, after a
/// checkpoint. A second one exits at once (exit code 130; the last checkpoint stays valid).
fn interrupt_flag() -> &'static AtomicBool {
    static FLAG: AtomicBool = AtomicBool::new(false);
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    INSTALLED.call_once(|| {
        let installed = ctrlc::set_handler(|| {
            if FLAG.swap(true, Ordering::SeqCst) {
                std::process::exit(130);
            }
            eprintln!("\ntpp: interrupted: stopping after the next checkpoint (again to quit now)");
        });
        if let Err(e) = installed {
            eprintln!("tpp: warning: no Ctrl-C handler ({e}); an interrupt loses the steps since the last checkpoint");
        }
    });
    &FLAG
}

/// Draws `RUN/loss.png` from `RUN/metrics.jsonl`: the training loss, v MSE and bound term
/// and the validation EMA's v MSE per timestep bucket against the step (log scale); below,
/// when the run validated with retrieval, R@1 and R@3 (0–1) and the median angle of samples
/// to their caption's own pose. Lines a kill cut short are left out. Returns the picture's
/// path, or `None` when there is nothing to plot yet.
pub fn plot_losses(run: &Path) -> Result<Option<PathBuf>> {
    let metrics = run.join("metrics.jsonl");
    let text = std::fs::read_to_string(&metrics)
        .with_context(|| format!("reading {}", metrics.display()))?;
    let logs: Vec<StepLog> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let series = |f: fn(&StepLog) -> f64| -> Vec<(f64, f64)> {
        logs.iter().map(|l| (l.step as f64, f(l))).collect()
    };
    let validated: Vec<(f64, &train::validation::Validation)> = logs
        .iter()
        .filter_map(|l| l.validation.as_ref().map(|v| (l.step as f64, v)))
        .collect();
    let mut curves: Vec<report::draw::Curve> = vec![
        ("loss", (140, 60, 0), series(|l| l.loss)),
        ("v mse", (0, 140, 255), series(|l| l.mse)),
        ("vb term", (0, 160, 0), series(|l| l.vb)),
    ];
    // One validation curve per bucket (the EMA's v MSE), light to dark with the noise level.
    let names: Vec<String> = validated
        .first()
        .map(|(_, v)| {
            v.buckets
                .iter()
                .map(|b| format!("val t{}-{}", b.t_from, b.t_to - 1))
                .collect()
        })
        .unwrap_or_default();
    const SHADES: [(u8, u8, u8); 4] = [
        (200, 160, 255),
        (150, 90, 230),
        (100, 40, 180),
        (60, 0, 110),
    ];
    for (k, name) in names.iter().enumerate() {
        let points = validated
            .iter()
            .filter_map(|(s, v)| v.buckets.get(k).map(|b| (*s, b.ema.mse)))
            .collect();
        curves.push((name.as_str(), SHADES[k % SHADES.len()], points));
    }
    let title = format!("{} ({} log lines)", run.display(), logs.len());
    let Some((img, _)) =
        report::draw::loss_curve(&title, &curves).context("drawing the loss curve")?
    else {
        return Ok(None);
    };
    let mut panels = vec![img];
    let retrieval: Vec<(f64, &train::validation::Retrieval)> = validated
        .iter()
        .filter_map(|(s, v)| v.retrieval.as_ref().map(|r| (*s, r)))
        .collect();
    if !retrieval.is_empty() {
        let pick = |f: fn(&train::validation::Retrieval) -> f64| -> Vec<(f64, f64)> {
            retrieval.iter().map(|(s, r)| (*s, f(r))).collect()
        };
        let rates = [
            ("R@1", (0, 0, 200), pick(|r| r.r1)),
            ("R@3", (0, 140, 255), pick(|r| r.r3)),
        ];
        let title = format!(
            "validation retrieval: own pose among {} (chance R@1 {:.3})",
            retrieval[0].1.gallery,
            1.0 / retrieval[0].1.gallery.max(1) as f64
        );
        let angle = [(
            "median angle to own, deg",
            (60, 60, 60),
            pick(|r| r.median_angle_deg),
        )];
        for (t, c, range) in [
            (title.as_str(), &rates[..], Some((0.0, 1.0))),
            (
                "validation: median angle of samples to their caption's own pose (degrees)",
                &angle[..],
                Some((0.0, 10.0)),
            ),
        ] {
            if let Some((p, _)) =
                report::draw::value_curve(t, c, range).context("drawing the retrieval curve")?
            {
                panels.push(p);
            }
        }
    }
    let img = report::draw::stack(&panels).context("stacking the loss picture")?;
    let out = run.join("loss.png");
    let bytes = report::draw::png(&img).context("encoding the loss curve")?;
    dataset::write_atomically(&out, &bytes)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(Some(out))
}
