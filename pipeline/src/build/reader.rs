//! The reader thread: stream the CSV, check each row, and decode and letterbox images in
//! parallel, one chunk at a time, into a bounded channel.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::mpsc::SyncSender;

use dataset::{Part, Reason, RejectRecord};
use detect::{Detector, DetectorManifest, Prepared};
use opencv::core::Mat;
use rayon::prelude::*;

use crate::Result;
use crate::captions::{Captions, Row};
use crate::decode::{DecodeProblem, decode};
use crate::paths::{PathProblem, resolve};

/// A row after reading, checking and decoding.
pub(super) enum Item {
    /// Rejected before the models: its reason is known.
    Rejected(RejectRecord),
    /// Decoded and letterboxed, for the detector.
    Decoded {
        /// The CSV row.
        row: Row,
        /// The upright image.
        image: Mat,
        /// The detector's input.
        prepared: Prepared,
    },
    /// A record (its number) whose key belongs to another part: counted, not processed.
    OtherPart(u64),
}

/// A rejected row with its reason.
pub(super) fn reject(row: &Row, reason: Reason, detail: impl Into<String>) -> RejectRecord {
    RejectRecord {
        row: row.record as i64,
        key: row.key.clone(),
        image: row.image.clone(),
        caption: row.caption.clone(),
        reason,
        detail: detail.into(),
    }
}

/// Checks the cheap things about a row; on success returns the resolved image path.
fn check_row(
    row: &Row,
    root: &Path,
    seen: &mut HashSet<u128>,
) -> std::result::Result<PathBuf, RejectRecord> {
    if !seen.insert(dataset::key_hash(&row.key)) {
        return Err(reject(
            row,
            Reason::DuplicateKey,
            format!("key `{}` appeared on an earlier row", row.key),
        ));
    }
    if row.caption.trim().is_empty() {
        return Err(reject(
            row,
            Reason::EmptyCaption,
            "caption is empty or whitespace",
        ));
    }
    resolve(root, &row.image).map_err(|p| match p {
        PathProblem::Invalid(d) => reject(row, Reason::InvalidPath, d),
        PathProblem::Missing(d) => reject(row, Reason::MissingImage, d),
    })
}

fn decode_row(row: Row, path: &Path, max_pixels: u64, det: &DetectorManifest) -> Item {
    match decode(path, max_pixels) {
        Ok(image) => match Detector::prepare(det, &image) {
            Ok(prepared) => Item::Decoded {
                row,
                image,
                prepared,
            },
            Err(e) => Item::Rejected(reject(&row, Reason::DecodeError, e.to_string())),
        },
        Err(DecodeProblem::TooLarge(d)) => Item::Rejected(reject(&row, Reason::ImageTooLarge, d)),
        Err(DecodeProblem::Undecodable(d)) => Item::Rejected(reject(&row, Reason::DecodeError, d)),
    }
}

/// What the reader needs besides the CSV.
pub(super) struct ReadPlan<'a> {
    /// The images folder, resolved.
    pub root: PathBuf,
    /// The part built.
    pub part: Part,
    /// Rows (images to decode) per chunk.
    pub chunk: usize,
    /// The pixel limit.
    pub max_pixels: u64,
    /// The detector's manifest (for letterboxing).
    pub detector: &'a DetectorManifest,
    /// Records before this one are covered by the checkpoint: only their keys are replayed.
    pub start_record: u64,
}

/// Cheap rejections a chunk may hold at most, per row to decode, so that progress and
/// checkpoints keep flowing through a stretch of bad rows.
const CHEAP_ROWS_PER_DECODE: usize = 64;

/// Reads the next chunk of rows to process (checked, not yet decoded); empty at the end.
fn next_chunk(
    captions: &mut Captions,
    plan: &ReadPlan<'_>,
    seen: &mut HashSet<u128>,
) -> Result<Vec<std::result::Result<(Row, PathBuf), Item>>> {
    let mut todo = Vec::with_capacity(plan.chunk);
    let mut decodes = 0;
    while decodes < plan.chunk && todo.len() < CHEAP_ROWS_PER_DECODE * plan.chunk {
        let Some(next) = captions.next_row()? else {
            break;
        };
        let (record, key) = match &next {
            Ok(row) => (row.record, row.key.as_str()),
            Err(bad) => (bad.record, bad.key.as_str()),
        };
        if !plan.part.contains(key) {
            if record >= plan.start_record {
                todo.push(Err(Item::OtherPart(record)));
            }
            continue;
        }
        if record < plan.start_record {
            // Already written: rebuild the duplicate-key index only.
            if let Ok(row) = &next {
                seen.insert(dataset::key_hash(&row.key));
            }
            continue;
        }
        match next {
            Ok(row) => match check_row(&row, &plan.root, seen) {
                Ok(path) => {
                    decodes += 1;
                    todo.push(Ok((row, path)));
                }
                Err(r) => todo.push(Err(Item::Rejected(r))),
            },
            Err(bad) => todo.push(Err(Item::Rejected(RejectRecord {
                row: bad.record as i64,
                key: bad.key,
                image: bad.image,
                caption: bad.caption,
                reason: Reason::BadRow,
                detail: bad.detail,
            }))),
        }
    }
    Ok(todo)
}

/// The reader thread: rows → checked → decoded chunks, until the CSV ends or the receiver
/// hangs up.
pub(super) fn produce(
    mut captions: Captions,
    plan: ReadPlan<'_>,
    pool: &rayon::ThreadPool,
    tx: SyncSender<Vec<Item>>,
) -> Result<()> {
    let mut seen = HashSet::new();
    loop {
        let todo = next_chunk(&mut captions, &plan, &mut seen)?;
        if todo.is_empty() {
            return Ok(());
        }
        let items: Vec<Item> = pool.install(|| {
            todo.into_par_iter()
                .map(|t| match t {
                    Ok((row, path)) => decode_row(row, &path, plan.max_pixels, plan.detector),
                    Err(item) => item,
                })
                .collect()
        });
        if tx.send(items).is_err() {
            // The model thread stopped; its error is the one to report.
            return Ok(());
        }
    }
}
