//! `tpp train pose`: the command-line side of stage-1 training — presets, the TOML config, the
//! default text encoder, the device, a progress bar, Ctrl-C, `loss.png` — around
//! [`train::trainer::train`].

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use train::trainer::{StepLog, TrainConfig, TrainSummary};
use train::unet::PoseUNetConfig;

use crate::exit::{Interrupted, UserError};

/// `tpp train` subcommands.
#[derive(Subcommand, Debug)]
pub enum TrainCommand {
    /// Stage 1: the text-to-pose diffusion U-Net (resumes when --out holds a checkpoint).
    Pose(TrainPoseArgs),
}

/// `tpp train pose` arguments.
#[derive(Args, Debug)]
pub struct TrainPoseArgs {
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
    preset: Preset,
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

/// Runs `tpp train pose`.
pub fn train_pose(a: &TrainPoseArgs) -> Result<()> {
    let req = TrainRequest {
        data: a.data.clone(),
        out: a.out.clone(),
        config: a.config.clone(),
        preset: a.preset,
        steps: a.steps,
        batch_size: a.batch_size,
        text_encoder: a.text_encoder.clone(),
        progress: !a.quiet,
    };
    let s = run(&req)?;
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

/// The all-MiniLM-L6-v2 folder that `scripts/setup.sh` installs.
pub fn default_text_encoder() -> Option<PathBuf> {
    train::text::installed_minilm()
}

/// What `tpp train pose` was asked.
#[derive(Debug, Clone)]
pub struct TrainRequest {
    /// Dataset path (build output, merged dataset or a shard).
    pub data: PathBuf,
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

/// Runs (or resumes) a training run.
pub fn run(req: &TrainRequest) -> Result<TrainReport> {
    let d = dataset::resolve(&req.data).map_err(|e| UserError(dataset::error_chain(&e)))?;
    if d.demo_models() && req.progress {
        eprintln!(
            "tpp: WARNING: {} was built with the synthetic demo models (they detect red regions, not people): this trains on a pipeline test, not on a dataset",
            req.data.display()
        );
    }
    let fresh = !req.out.join("checkpoint.json").exists();
    let shards = check_shards(&req.data, &d, fresh)?;
    let mut cfg = match &req.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| UserError(format!("cannot read {}: {e}", p.display())))?;
            toml::from_str::<TrainConfig>(&text)
                .map_err(|e| UserError(format!("invalid training config {}: {e}", p.display())))?
        }
        None => TrainConfig::default(),
    };
    if let Some(s) = req.steps {
        cfg.steps = s;
    }
    if let Some(b) = req.batch_size {
        cfg.batch_size = b;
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
    let pb = crate::progress::bar(
        req.progress,
        cfg.steps as u64,
        "{spinner} [{elapsed_precise}] {wide_bar} step {pos}/{len} · ETA {eta} · {msg}",
    );
    let base = device()?;
    let device = base.clone().autodiff();
    let interrupted = interrupt_flag();
    let mut on_log = |l: &StepLog| {
        pb.set_position(l.step as u64);
        pb.set_message(format!(
            "loss {:.4} · {:.0} samples/s · skipped {}",
            l.loss, l.samples_per_s, l.skipped
        ));
        if interrupted.load(Ordering::SeqCst) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let s = train::trainer::train(shards, &req.out, &model, &cfg, &text, &device, &mut on_log)?;
    pb.finish_and_clear();
    let loss_png = plot_losses(&req.out)?;
    Ok(TrainReport {
        interrupted: interrupted.load(Ordering::SeqCst),
        summary: s,
        device: describe(&base),
        text_encoder: text,
        loss_png,
        demo_models: d.demo_models(),
    })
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

/// Draws `RUN/loss.png` from `RUN/metrics.jsonl` (hybrid loss, v MSE and bound term against
/// the step, log scale). Lines a kill cut short are left out. Returns the picture's path, or
/// `None` when there is nothing to plot yet.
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
    let curves = [
        ("loss", (140, 60, 0), series(|l| l.loss)),
        ("v mse", (0, 140, 255), series(|l| l.mse)),
        ("vb term", (0, 160, 0), series(|l| l.vb)),
    ];
    let title = format!("{} ({} log lines)", run.display(), logs.len());
    let Some((img, _)) =
        report::draw::loss_curve(&title, &curves).context("drawing the loss curve")?
    else {
        return Ok(None);
    };
    let out = run.join("loss.png");
    let bytes = report::draw::png(&img).context("encoding the loss curve")?;
    dataset::write_atomically(&out, &bytes)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(Some(out))
}
