//! `tpp merge`: the parts of a partitioned build → one dataset ([`pipeline::merge::run_merge`]).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

/// `tpp merge` arguments.
#[derive(Args, Debug)]
pub struct MergeArgs {
    /// The parts' output folders (every part, 0 to N-1, once).
    #[arg(required = true)]
    parts: Vec<PathBuf>,
    /// The dataset folder (gets dataset.json).
    #[arg(long)]
    out: PathBuf,
    /// Move the shards and rejected files into --out instead of referencing them in place.
    #[arg(long = "move")]
    move_files: bool,
    #[command(flatten)]
    report: crate::args::Report,
}

/// Runs `tpp merge`.
pub fn run(args: &MergeArgs) -> Result<()> {
    let s = pipeline::merge::run_merge(&args.parts, &args.out, args.move_files)?;
    if !args.report.quiet {
        eprintln!(
            "tpp: merged {} parts: {} shards, {} accepted, {} rejected rows, in {}",
            s.parts,
            s.shards,
            s.accepted,
            s.rejected,
            args.out.join("dataset.json").display()
        );
    }
    if args.report.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    }
    Ok(())
}
