//! Stage 2's data: `tpp motion import` turns the public downloads — AMASS `.npz` files,
//! HumanML3D's `index.csv`, texts and splits, and optionally GTA-Human sequences — into motion
//! shards in the training frame ([`pose::frame`]), each text clip doubled by its mirror image.
//!
//! [`run_import`] reads as its stages: read `index.csv` → for each row, in parallel chunks, load
//! its AMASS source, select the clip exactly as HumanML3D does ([`humanml3d`]), convert the
//! frames to the training frame, cut one example per caption range ([`text`]), normalise each
//! (root at x = z = 0, facing +z), and add its mirror (HumanML3D's `M` text when shipped, else
//! whole-word left ↔ right) → GTA-Human sequences, resampled to 20 fps, without captions →
//! shards in index order, `rejected.parquet`, `manifest.json` last.
//!
//! Bad input never stops an import: every `index.csv` row becomes examples or a recorded
//! [`Reason`]. This crate draws no progress bar (a callback reports progress), reads no
//! images and knows nothing of training.

pub mod amass;
pub mod humanml3d;
pub mod resample;
pub mod source;
pub mod text;

mod config;
mod out;
mod reason;
mod rows;

pub use config::{Counts, ImportConfig, Progress, Summary};
use out::*;
pub use out::{FAULT_ENV, IMPORT_MARKER, ImportLock};
pub use reason::Reason;
use rows::*;

use std::path::{Path, PathBuf};
use std::time::Instant;

use dataset::motion::{MotionRecord, MotionReject, encode_motion_rejected, encode_motion_shard};
use dataset::{FileInfo, MotionManifest};
use pose::Pose;
use pose::frame::{Frame, mirror, normalize_motion, smpl_to_pose};
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use humanml3d::IndexRow;
use text::Caption;

/// Errors that stop an import (bad rows never do).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A problem the user can fix: a missing folder, a bad setting, an output folder in use.
    #[error("{0}")]
    User(String),
    /// A file-system operation failed.
    #[error("failed to {op} {path}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Writing a shard or a manifest failed.
    #[error(transparent)]
    Dataset(#[from] dataset::Error),
}

impl Error {
    /// Whether the user can fix it (exit code 1), rather than a failure while running.
    pub fn is_user(&self) -> bool {
        match self {
            Error::User(_) => true,
            Error::Io { .. } => false,
            Error::Dataset(e) => e.is_bad_input(),
        }
    }
}

type Result<T, E = Error> = std::result::Result<T, E>;

fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// What an import has counted so far, and the rows it rejected.
#[derive(Default)]
struct Tally {
    counts: Counts,
    rejected: Vec<MotionReject>,
    /// Seconds of motion imported (frames / fps summed).
    seconds: f64,
}

impl Tally {
    /// Counts one source's outcome (an `index.csv` row, or a GTA-Human file) and hands its
    /// examples to the shard writer.
    fn take(&mut self, o: Outcome, from_index: bool, shards: &mut Shards<'_>) -> Result<()> {
        let counts = &mut self.counts;
        if from_index {
            if o.imported {
                counts.rows_imported += 1;
            } else {
                counts.rows_rejected += 1;
            }
        } else {
            counts.gta_files += 1;
        }
        for (reason, r) in o.rejects {
            *counts
                .rejected_by_reason
                .entry(reason.as_str().to_string())
                .or_default() += 1;
            self.rejected.push(r);
        }
        for e in o.examples {
            counts.examples += 1;
            counts.mirrored += u64::from(e.mirrored);
            counts.unconditional += u64::from(e.captions.is_empty());
            let split = if e.split.is_empty() {
                "none"
            } else {
                e.split.as_str()
            };
            *counts.by_split.entry(split.to_string()).or_default() += 1;
            counts.frames += e.pose.len() as u64;
            self.seconds += e.pose.len() as f64 / e.fps as f64;
            shards.push(e)?;
        }
        Ok(())
    }
}

/// An `index.csv` record's outcome: its row's, or a `bad_index_row` for a record that does
/// not parse.
fn index_outcome(
    cfg: &ImportConfig,
    roots: &Roots,
    splits: &std::collections::HashMap<String, &'static str>,
    r: &humanml3d::IndexRecord,
) -> Outcome {
    match r {
        Ok(row) => import_row(cfg, roots, splits, row),
        Err((n, why)) => {
            let row = IndexRow {
                row: *n,
                source_path: String::new(),
                start: 0,
                end: 0,
                name: format!("row {n}"),
            };
            let mut o = Outcome::default();
            o.rejects
                .push(reject(&row, &row.name, Reason::BadIndexRow, why.clone()));
            o
        }
    }
}

/// The inputs, read and checked before the output folder is touched: `index.csv` (its bytes
/// and records), the split files, the GTA-Human files.
struct Inputs {
    index_bytes: Vec<u8>,
    index: Vec<humanml3d::IndexRecord>,
    splits: std::collections::HashMap<String, &'static str>,
    gta_files: Vec<PathBuf>,
}

fn read_inputs(cfg: &ImportConfig, roots: &Roots) -> Result<Inputs> {
    let index_path = cfg.humanml3d.join("index.csv");
    let index_bytes = dataset::paths::read_inside(
        &roots.humanml3d,
        "index.csv",
        "--humanml3d folder",
        humanml3d::MAX_INDEX_BYTES,
    )
    .map_err(|p| Error::User(format!("{}: {}", index_path.display(), p.detail())))?;
    let index = humanml3d::read_index(&index_bytes, &index_path).map_err(Error::User)?;
    Ok(Inputs {
        index,
        index_bytes,
        splits: humanml3d::read_splits(&roots.humanml3d).map_err(Error::User)?,
        gta_files: match (&roots.gta, &cfg.gta) {
            (Some(d), Some(shown)) => gta_files(d, shown)?,
            _ => Vec::new(),
        },
    })
}

/// The `.npz` files under `--gta`; none is an error, since an import that was asked for
/// GTA-Human and silently took nothing of it (the raw pickles, say) looks like success.
fn gta_files(root: &Path, shown: &Path) -> Result<Vec<PathBuf>> {
    let files = npz_files(root)?;
    if files.is_empty() {
        return Err(Error::User(format!(
            "--gta {}: no .npz file in it or below it (GTA-Human ships pickles: convert them with `python3 scripts/gta_to_npz.py` first)",
            shown.display()
        )));
    }
    Ok(files)
}

/// Runs an import, reporting progress after every chunk of sources.
pub fn run_import(cfg: &ImportConfig, on_progress: &dyn Fn(&Progress)) -> Result<Summary> {
    let started = Instant::now();
    cfg.validate()?;
    let roots = Roots::of(cfg)?;
    let inputs = read_inputs(cfg, &roots)?;
    let _lock = claim(&cfg.out)?;
    dataset::own::subfolder(&cfg.out, "shards")?;
    let index_sha256 = dataset::hex(&Sha256::digest(&inputs.index_bytes));
    let mut shards = Shards::new(cfg, &index_sha256);
    let mut tally = Tally::default();
    tally.counts.index_rows = inputs.index.len() as u64;
    let total = (inputs.index.len() + inputs.gta_files.len()) as u64;
    let mut done = 0u64;
    let report = |done: u64, tally: &Tally| {
        on_progress(&Progress {
            done,
            total,
            examples: tally.counts.examples,
        });
    };
    for chunk in inputs.index.chunks(ImportConfig::CHUNK) {
        let outcomes: Vec<Outcome> = chunk
            .par_iter()
            .map(|r| index_outcome(cfg, &roots, &inputs.splits, r))
            .collect();
        for o in outcomes {
            tally.take(o, true, &mut shards)?;
        }
        done += chunk.len() as u64;
        report(done, &tally);
    }
    if let Some(root) = &roots.gta {
        for chunk in inputs.gta_files.chunks(ImportConfig::CHUNK) {
            let outcomes: Vec<Outcome> =
                chunk.par_iter().map(|f| import_gta(cfg, root, f)).collect();
            for o in outcomes {
                tally.take(o, false, &mut shards)?;
            }
            done += chunk.len() as u64;
            report(done, &tally);
        }
    }
    shards.flush()?;
    let mut counts = tally.counts;
    counts.hours = tally.seconds / 3600.0;
    let rej_bytes = encode_motion_rejected(&tally.rejected, cfg.zstd_level, &shards.metadata)?;
    let rej_path = cfg.out.join("rejected.parquet");
    dataset::write_atomically(&rej_path, &rej_bytes)?;
    let rejected_info = FileInfo::of(
        "rejected.parquet".into(),
        tally.rejected.len() as u64,
        &rej_bytes,
    );
    let run = dataset::MotionRunStats {
        elapsed_s: started.elapsed().as_secs_f64(),
        peak_rss_mib: dataset::peak_rss_mib(),
    };
    let manifest = manifest_of(
        cfg,
        index_sha256,
        &counts,
        &shards.written,
        rejected_info,
        &run,
    );
    manifest.write(&cfg.out)?;
    // Finished: the folder is an import by its manifest now, no longer an unfinished one.
    let marker = cfg.out.join(IMPORT_MARKER);
    std::fs::remove_file(&marker).map_err(io("remove", &marker))?;
    Ok(Summary {
        out: cfg.out.clone(),
        counts,
        shards: shards.written.len(),
        elapsed_s: run.elapsed_s,
        peak_rss_mib: run.peak_rss_mib,
    })
}

/// The manifest of a finished import.
fn manifest_of(
    cfg: &ImportConfig,
    index_sha256: String,
    counts: &Counts,
    shards: &[FileInfo],
    rejected: FileInfo,
    run: &dataset::MotionRunStats,
) -> MotionManifest {
    let absolute = |p: &Path| std::path::absolute(p).unwrap_or(p.to_path_buf());
    MotionManifest {
        format_version: dataset::MOTION_MANIFEST_FORMAT_VERSION,
        kind: dataset::MOTIONS_KIND.into(),
        tool: dataset::ToolInfo {
            name: "tpp".into(),
            version: env!("CARGO_PKG_VERSION").into(),
        },
        frame: Frame::Training.name().into(),
        motion_schema_version: dataset::motion::MOTION_SCHEMA_VERSION,
        inputs: dataset::MotionInputs {
            amass: absolute(&cfg.amass),
            humanml3d: absolute(&cfg.humanml3d),
            index_sha256,
            gta: cfg.gta.as_deref().map(absolute),
        },
        settings: dataset::MotionSettings {
            fps: humanml3d::FPS,
            stride: "int(source fps / 20), as HumanML3D".into(),
            min_frames: humanml3d::MIN_FRAMES,
            max_frames: humanml3d::MAX_FRAMES,
            gta_fps: cfg.gta_fps,
            shard_rows: cfg.shard_rows,
            zstd_level: cfg.zstd_level,
        },
        counts: counts.clone(),
        shards: shards.to_vec(),
        rejected,
        run: run.clone(),
    }
}
