//! The reader thread: stream the CSV, check each row, and decode and letterbox images in
//! parallel, one chunk at a time, into a bounded channel.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::mpsc::SyncSender;

use dataset::{Part, Reason, RejectRecord};
use detect::{Detector, DetectorManifest, Prepared};
use opencv::core::Mat;
use opencv::prelude::MatTraitConst;
use rayon::prelude::*;

use crate::Result;
use crate::captions::{Captions, Row};
use crate::decode::{self, DecodeProblem};
use crate::scale::{self, DecodePolicy};
use dataset::paths::{PathProblem, open_checked, resolve};

/// How messages name `--images`.
const IMAGES: &str = "images folder";

/// A row after reading, checking and decoding.
pub(super) enum Item {
    /// Rejected before the models: its reason is known.
    Rejected(RejectRecord),
    /// Decoded and letterboxed, for the detector.
    Decoded {
        /// The CSV row.
        row: Row,
        /// The decoded image.
        picture: Picture,
        /// The detector's input.
        prepared: Prepared,
    },
    /// A record (its number) whose key belongs to another part: counted, not processed.
    OtherPart(u64),
}

/// An image as decoded for the detector ([`crate::scale`]).
pub(super) struct Picture {
    /// The upright image, at `1 / scale` of its full size.
    pub image: Mat,
    /// The reduction it was decoded at (1, 2, 4 or 8).
    pub scale: u32,
    /// The full-resolution size, upright.
    pub full: (u64, u64),
    /// The file, kept when decoded reduced: a small person's crop needs a larger decode.
    pub bytes: Option<Vec<u8>>,
}

/// Decodes `bytes` for the detector: at the reduction [`scale::detector_reduction`] picks for
/// a JPEG under [`DecodePolicy::Reduced`], else (or when the reduced decode's orientation
/// cannot be told) fully.
pub(super) fn decode_for_detector(
    bytes: Vec<u8>,
    max_pixels: u64,
    det: &DetectorManifest,
    policy: DecodePolicy,
) -> std::result::Result<Picture, DecodeProblem> {
    if policy == DecodePolicy::Reduced && decode::is_jpeg(&bytes) {
        let (w, h) = decode::header_size(&bytes)?;
        let s = scale::detector_reduction(w, h, det.input.width, det.input.height);
        if s > 1 {
            let image = decode::decode_bytes_reduced(&bytes, max_pixels, s)?;
            let (cols, rows) = (image.cols() as u64, image.rows() as u64);
            if let Some(full) = scale::oriented_size(w, h, s, cols, rows) {
                return Ok(Picture {
                    image,
                    scale: s,
                    full,
                    bytes: Some(bytes),
                });
            }
        }
    }
    let image = decode::decode_bytes(&bytes, max_pixels)?;
    let full = (image.cols() as u64, image.rows() as u64);
    Ok(Picture {
        image,
        scale: 1,
        full,
        bytes: None,
    })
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
    resolve(root, &row.image, IMAGES).map_err(|p| path_reject(row, p))
}

fn path_reject(row: &Row, p: PathProblem) -> RejectRecord {
    match p {
        PathProblem::Invalid(d) => reject(row, Reason::InvalidPath, d),
        PathProblem::Unusable(d) => reject(row, Reason::MissingImage, d),
        PathProblem::Absent => reject(row, Reason::MissingImage, "no such file"),
    }
}

fn decode_row(row: Row, path: &Path, plan: &ReadPlan<'_>) -> Item {
    let file = match open_checked(&plan.root, path, IMAGES) {
        Ok(f) => f,
        Err(p) => return Item::Rejected(path_reject(&row, p)),
    };
    let picture = decode::read_bounded(file, plan.max_pixels)
        .and_then(|bytes| decode_for_detector(bytes, plan.max_pixels, plan.detector, plan.decode));
    match picture {
        Ok(picture) => match Detector::prepare(plan.detector, &picture.image) {
            Ok(prepared) => Item::Decoded {
                row,
                picture,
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
    /// How images are decoded.
    pub decode: DecodePolicy,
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
                    Ok((row, path)) => decode_row(row, &path, &plan),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::captions::Columns;

    fn detector_manifest() -> DetectorManifest {
        let text = include_str!("../../../manifests/demo/detector.toml");
        toml::from_str(text).expect("the demo detector manifest")
    }

    fn captions(csv: &str) -> Captions {
        Captions::from_reader(
            std::io::Cursor::new(csv.as_bytes().to_vec()),
            &Columns::default(),
        )
        .expect("header")
    }

    fn kinds(todo: &[std::result::Result<(Row, PathBuf), Item>]) -> Vec<String> {
        todo.iter()
            .map(|t| match t {
                Ok((row, _)) => format!("decode {}", row.key),
                Err(Item::Rejected(r)) => format!("{} {}", r.reason.as_str(), r.key),
                Err(Item::OtherPart(n)) => format!("other part {n}"),
                Err(Item::Decoded { .. }) => "decoded".into(),
            })
            .collect()
    }

    #[test]
    fn a_chunk_checks_rows_in_order_and_stops_at_the_decode_count() {
        let dir = tempfile::tempdir().expect("tmp");
        for name in ["a.png", "b.png", "c.png"] {
            std::fs::write(dir.path().join(name), b"not decoded here").expect("write");
        }
        let det = detector_manifest();
        let plan = ReadPlan {
            root: dir.path().canonicalize().expect("root"),
            part: Part::WHOLE,
            chunk: 2,
            max_pixels: 1_000_000,
            detector: &det,
            decode: DecodePolicy::Reduced,
            start_record: 1,
        };
        let mut c = captions(
            "image,caption,key\na.png,one,k1\n../x.png,two,k2\nb.png,,k3\na.png,dup,k1\nmissing.png,five,k5\nb.png,six,k6\nc.png,seven,k7\n",
        );
        let mut seen = HashSet::new();
        let first = next_chunk(&mut c, &plan, &mut seen).expect("chunk");
        assert_eq!(
            kinds(&first),
            [
                "decode k1",
                "invalid_path k2",
                "empty_caption k3",
                "duplicate_key k1",
                "missing_image k5",
                "decode k6"
            ]
        );
        let second = next_chunk(&mut c, &plan, &mut seen).expect("chunk");
        assert_eq!(kinds(&second), ["decode k7"]);
        assert!(
            next_chunk(&mut c, &plan, &mut seen)
                .expect("end")
                .is_empty()
        );
    }

    #[test]
    fn records_before_the_checkpoint_only_feed_the_duplicate_index_and_other_parts_are_counted() {
        let dir = tempfile::tempdir().expect("tmp");
        std::fs::write(dir.path().join("a.png"), b"x").expect("write");
        let det = detector_manifest();
        let part = Part { index: 0, count: 2 };
        let keys: Vec<String> = (0..8).map(|i| format!("k{i}")).collect();
        let mut csv = String::from("image,caption,key\n");
        for k in &keys {
            csv.push_str(&format!("a.png,c,{k}\n"));
        }
        csv.push_str(&format!("a.png,again,{}\n", keys[0]));
        let plan = ReadPlan {
            root: dir.path().canonicalize().expect("root"),
            part,
            chunk: 100,
            max_pixels: 1_000_000,
            detector: &det,
            decode: DecodePolicy::Reduced,
            start_record: 5,
        };
        let mut seen = HashSet::new();
        let todo = next_chunk(&mut captions(&csv), &plan, &mut seen).expect("chunk");
        let mut want = Vec::new();
        for (i, k) in keys.iter().enumerate().skip(4) {
            want.push(if part.contains(k) {
                format!("decode {k}")
            } else {
                format!("other part {}", i + 1)
            });
        }
        // The repeated key: a duplicate if its first row is in this part, else another part's.
        want.push(if part.contains(&keys[0]) {
            format!("duplicate_key {}", keys[0])
        } else {
            "other part 9".into()
        });
        assert_eq!(kinds(&todo), want);
    }
}
