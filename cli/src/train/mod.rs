//! `tpp train pose` and `tpp train motion`: the command-line side of stage-1 and stage-2
//! training — presets, the TOML config, the default text encoder, the device, a progress bar,
//! Ctrl-C, `loss.png` — around [`train::pose::train`] and
//! [`train::motion::train_motion`]. The two commands are [`pose`] and [`motion`]; what they
//! share (the config overlay, the world and device, the progress bar and interrupt, the
//! summary) is here, `loss.png` in [`plot`].

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Result;
use clap::Subcommand;
use train::collective::World;
use train::run::{StepLog, TrainConfig, TrainSummary};

use crate::exit::{Interrupted, UserError};

mod motion;
mod plot;
mod pose;

pub(crate) use motion::motion_shards;
pub use motion::{TrainMotionArgs, train_motion};
use plot::plot_losses;
pub use pose::{TrainPoseArgs, train_pose};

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

/// The training settings. A run that starts takes the defaults (`default_batch` when neither
/// the file nor a flag sets the batch size); a run that resumes takes its own `train.json`,
/// so that a default changed since it started does not change it. Over that: the keys the
/// TOML file sets, then the flags. Returns the settings and, for a resumed run recorded before
/// the EMA warm-up rule, the note that it keeps its old rule.
pub(super) fn training_config(
    path: Option<&Path>,
    steps: Option<usize>,
    batch_size: Option<usize>,
    default_batch: usize,
    out: &Path,
) -> Result<(TrainConfig, Option<String>)> {
    let resumed = out.join(train::run::files::CHECKPOINT).exists()
        && out.join(train::run::files::TRAIN).is_file();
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
pub(super) fn overlay(base: TrainConfig, p: &Path) -> Result<TrainConfig> {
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

/// The world this process trains in (one process, or the ranks of the MPI job that
/// launched it).
pub(super) fn launch_world() -> Result<World> {
    World::from_launcher().map_err(|e| UserError(dataset::error_chain(&e)).into())
}

/// The global batch from `--batch-size` or `--batch-per-rank` (× the ranks), when either is
/// given.
pub(super) fn global_batch(
    batch: Option<usize>,
    per_rank: Option<usize>,
    world: &World,
) -> Option<usize> {
    batch.or(per_rank.map(|b| b * world.size()))
}

/// Runs one rank's share of a data-parallel command. An error on one rank ends the whole job
/// (MPI_Abort, with the error and the rank on stderr) instead of leaving the others waiting in
/// a collective; an interrupt is not an error here (every rank stops at the same checkpoint
/// and exits 130). In one process this is `f`.
pub(super) fn ranked(world: &World, f: impl FnOnce() -> Result<()>) -> Result<()> {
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
pub(super) fn chain(e: &anyhow::Error) -> String {
    e.chain()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(": ")
}

/// How a rank other than 0 ends: rank 0 plots, reports and prints.
pub(super) fn finish_rank(interrupted: bool) -> Result<()> {
    if interrupted {
        return Err(Interrupted.into());
    }
    Ok(())
}

/// The one-line summary on stderr.
pub(super) fn print_summary(s: &TrainSummary, device: &str, out: &Path) {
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
pub(super) fn with_progress(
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

/// The all-MiniLM-L6-v2 folder that `scripts/setup.sh` installs.
pub fn default_text_encoder() -> Option<PathBuf> {
    train::text::installed_minilm()
}

/// Set by the first Ctrl-C, SIGINT or SIGTERM: the run stops at its next metrics line, after a
/// checkpoint. A second one exits at once (exit code 130; the last checkpoint stays valid).
pub(super) fn interrupt_flag() -> &'static AtomicBool {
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
