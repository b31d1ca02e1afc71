//! `tpp motion import`: AMASS + HumanML3D (+ GTA-Human) → motion shards
//! ([`motion::run_import`]), with a progress bar and the summary.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};
use motion::{ImportConfig, Progress, run_import};

/// `tpp motion` subcommands.
#[derive(Subcommand, Debug)]
pub enum MotionCommand {
    /// AMASS + HumanML3D texts (+ GTA-Human) → mirrored motion shards in --out (training frame).
    #[command(after_help = "Examples:
  tpp motion import --amass AMASS --humanml3d HumanML3D --out motions
  tpp motion import --amass AMASS --humanml3d HumanML3D --gta gta/npz --out motions --json")]
    Import(ImportArgs),
}

/// `tpp motion import` arguments.
#[derive(Args, Debug)]
pub struct ImportArgs {
    /// The AMASS root: one folder per dataset (KIT/, CMU/, ...), SMPL+H G `.npz` files.
    #[arg(long)]
    amass: PathBuf,
    /// The HumanML3D folder: index.csv, texts/ (unzipped texts.zip), train.txt, val.txt, test.txt.
    #[arg(long)]
    humanml3d: PathBuf,
    /// The output folder (shards/motions-NNNNN.parquet, rejected.parquet, manifest.json).
    #[arg(long)]
    out: PathBuf,
    /// GTA-Human sequences converted with scripts/gta_to_npz.py (imported without captions).
    #[arg(long)]
    gta: Option<PathBuf>,
    /// GTA-Human's capture rate in fps (undocumented by its authors; resampled to 20).
    #[arg(long, default_value_t = ImportConfig::GTA_FPS)]
    gta_fps: f64,
    /// Examples per shard.
    #[arg(long, default_value_t = ImportConfig::SHARD_ROWS)]
    shard_rows: usize,
    /// zstd level of the shards.
    #[arg(long, default_value_t = ImportConfig::ZSTD_LEVEL)]
    zstd_level: i32,
    #[command(flatten)]
    report: crate::args::Report,
}

/// Runs `tpp motion import`.
pub fn import(a: &ImportArgs) -> Result<()> {
    let cfg = ImportConfig {
        amass: a.amass.clone(),
        humanml3d: a.humanml3d.clone(),
        gta: a.gta.clone(),
        gta_fps: a.gta_fps,
        out: a.out.clone(),
        shard_rows: a.shard_rows,
        zstd_level: a.zstd_level,
    };
    let pb = crate::progress::bar(
        !a.report.quiet,
        0,
        "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} sources · {per_sec} · ETA {eta} · {msg}",
    );
    let s = run_import(&cfg, &|p: &Progress| {
        pb.set_length(p.total);
        pb.set_position(p.done);
        pb.set_message(format!("{} examples", p.examples));
    })?;
    pb.finish_and_clear();
    if !a.report.quiet {
        let c = &s.counts;
        eprintln!(
            "tpp: {} index rows: {} imported, {} rejected; {} examples ({} mirrored, {} without captions), {:.2} h, {} shard(s) in {} ({:.1} s)",
            c.index_rows,
            c.rows_imported,
            c.rows_rejected,
            c.examples,
            c.mirrored,
            c.unconditional,
            c.hours,
            s.shards,
            s.out.display(),
            s.elapsed_s
        );
        for (reason, n) in &c.rejected_by_reason {
            eprintln!("tpp:   {reason}: {n}");
        }
    }
    if a.report.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    Ok(())
}
