//! The model thread: detect, filter, lift, and hand rows to the sink — chunk by chunk, in CSV
//! order.

use std::sync::Mutex;
use std::sync::mpsc::Receiver;

use dataset::{PoseRecord, Reason};
use detect::{Detection, Detector, FilterConfig, Prepared, Rejection, Verdict, judge};
use opencv::core::Mat;
use opencv::prelude::MatTraitConst;
use pose_lift::{Lifter, LifterManifest, SmplParams};
use rayon::prelude::*;

use super::Progress;
use super::reader::{Item, Picture, reject};
use super::sink::Sink;
use crate::captions::Row;
use crate::{Error, Result, error_chain};

/// The two models and what preparing crops needs.
pub(super) struct Models<'a> {
    /// The detector's sessions (at least one), one per pool worker at most: worker `i` uses
    /// session `i % len` (the lock is only contended when there are fewer sessions).
    pub detectors: &'a [Mutex<Detector>],
    /// Images per model run.
    pub batch_size: usize,
    /// The lifter.
    pub lifter: &'a mut Lifter,
    /// The lifter's manifest (for cropping).
    pub lift_manifest: &'a LifterManifest,
    /// The pixel limit (a crop may decode its image again, larger).
    pub max_pixels: u64,
}

/// A lifted pose, or why there is none.
type Lifted = std::result::Result<SmplParams, (Reason, String)>;

fn rejection_reason(r: Rejection) -> Reason {
    match r {
        Rejection::NoPerson => Reason::NoPerson,
        Rejection::MultiplePersons => Reason::MultiplePersons,
        Rejection::PersonTooSmall => Reason::PersonTooSmall,
        Rejection::TooFewKeypoints => Reason::TooFewKeypoints,
    }
}

/// The verdicts and lift results of one chunk's decoded images, in order.
struct Judged {
    verdicts: Vec<Verdict>,
    lifted: Vec<Option<Lifted>>,
}

/// One decoded image of a chunk, as the model thread sees it.
type Decoded<'a> = (&'a Row, &'a Picture, &'a Prepared);

/// A lifter crop, or why cutting it failed.
type Crop = std::result::Result<Vec<f32>, String>;

/// What a session makes of one image: the verdict, and for an accepted person the crop.
type Seen = (Verdict, Option<Crop>);

/// Runs the detector, the filter and the lifter on the decoded images of a chunk.
fn judge_chunk(
    decoded: &[Decoded<'_>],
    m: &mut Models<'_>,
    filter: &FilterConfig,
    pool: &rayon::ThreadPool,
) -> Result<Judged> {
    let seen = see_all(decoded, m, filter, pool)?;
    let ok_crops: Vec<&[f32]> = seen
        .iter()
        .filter_map(|(_, c)| c.as_ref()?.as_ref().ok().map(Vec::as_slice))
        .collect();
    let mut poses = Vec::with_capacity(ok_crops.len());
    for group in ok_crops.chunks(m.batch_size.max(1)) {
        poses.extend(m.lifter.lift(group).map_err(Error::Lift)?);
    }
    let mut poses = poses.into_iter();
    let mut verdicts = Vec::with_capacity(seen.len());
    let mut lifted: Vec<Option<Lifted>> = Vec::with_capacity(seen.len());
    for (verdict, crop) in seen {
        verdicts.push(verdict);
        lifted.push(match crop {
            None => None,
            Some(Ok(_)) => Some(
                poses
                    .next()
                    .ok_or_else(|| {
                        Error::Internal("the lifter returned fewer results than crops".into())
                    })?
                    .map_err(|d| (Reason::NonFinitePose, d)),
            ),
            Some(Err(d)) => Some(Err((Reason::DecodeError, format!("crop failed: {d}")))),
        });
    }
    Ok(Judged { verdicts, lifted })
}

/// Detects, judges and crops one run's images (at most `batch`) on one session.
fn see_group(
    det: &mut Detector,
    group: &[Decoded<'_>],
    lm: &LifterManifest,
    max_pixels: u64,
    filter: &FilterConfig,
) -> Result<Vec<Seen>> {
    let prepared: Vec<&Prepared> = group.iter().map(|d| d.2).collect();
    let found = det
        .detect(&prepared, filter.candidate_score(), filter.nms_iou)
        .map_err(Error::Detect)?;
    let mut seen = Vec::with_capacity(group.len());
    for (mut found, d) in found.into_iter().zip(group) {
        // Boxes and keypoints in full-resolution pixels, whatever the decode: the filter's
        // thresholds and the shards mean the same for every image.
        for det in found.iter_mut() {
            crate::scale::to_full(det, d.1.scale);
        }
        let verdict = judge(&found, filter);
        let crop = match &verdict {
            Verdict::Accept(p) => Some(crop(d.1, p.bbox, lm, max_pixels)),
            Verdict::Reject(..) => None,
        };
        seen.push((verdict, crop));
    }
    Ok(seen)
}

/// [`see_group`] over a whole chunk, in order. The chunk is cut into runs of `batch` images
/// by position; the runs are tasks on the build's one thread pool, beside the decoding, and a
/// task uses the session of the worker it runs on. So no more threads are busy than the pool
/// has, and which session saw an image changes nothing (sessions are copies of one model, a
/// run's images are fixed by position, and a model's images do not interact).
fn see_all(
    decoded: &[Decoded<'_>],
    m: &Models<'_>,
    filter: &FilterConfig,
    pool: &rayon::ThreadPool,
) -> Result<Vec<Seen>> {
    let sessions = m.detectors;
    let runs: Vec<Result<Vec<Seen>>> = pool.install(|| {
        decoded
            .par_chunks(m.batch_size.max(1))
            .map(|group| {
                let i = rayon::current_thread_index().unwrap_or(0) % sessions.len();
                let mut det = sessions[i]
                    .lock()
                    .map_err(|_| Error::Internal("a detector session panicked".into()))?;
                see_group(&mut det, group, m.lift_manifest, m.max_pixels, filter)
            })
            .collect()
    });
    let mut all = Vec::with_capacity(decoded.len());
    for run in runs {
        all.extend(run?);
    }
    Ok(all)
}

/// The lifter's input for the person in full-resolution box `bbox`: cut from the detector's
/// decode when that still has the lifter's resolution there, else from a decode of the file at
/// the reduction the crop needs ([`crate::scale::crop_reduction`]).
fn crop(
    pic: &Picture,
    bbox: [f32; 4],
    lm: &LifterManifest,
    max_pixels: u64,
) -> std::result::Result<Vec<f32>, String> {
    use crate::scale;
    let prepare = |image: &Mat, s: u32| {
        Lifter::prepare(lm, image, scale::box_at(bbox, s)).map_err(|e| error_chain(&e))
    };
    let need = scale::crop_reduction(bbox, lm.input.crop_scale, lm.input.width, lm.input.height);
    let Some(bytes) = pic.bytes.as_deref().filter(|_| need < pic.scale) else {
        return prepare(&pic.image, pic.scale);
    };
    let image =
        crate::decode::decode_bytes_reduced(bytes, max_pixels, need).map_err(|p| match p {
            crate::decode::DecodeProblem::TooLarge(d)
            | crate::decode::DecodeProblem::Undecodable(d) => {
                format!("decoding again at 1/{need} for the crop: {d}")
            }
        })?;
    let expected = (
        pic.full.0.div_ceil(need as u64),
        pic.full.1.div_ceil(need as u64),
    );
    if (image.cols() as u64, image.rows() as u64) != expected {
        return Err(format!(
            "decoding again for the crop gave {}x{}, not {}x{}",
            image.cols(),
            image.rows(),
            expected.0,
            expected.1
        ));
    }
    prepare(&image, need)
}

/// Hands one chunk's items to the sink, in order.
fn write_chunk(items: Vec<Item>, mut judged: Judged, sink: &mut Sink<'_>) -> Result<()> {
    let mut decoded = 0;
    for it in items {
        match it {
            Item::OtherPart(record) => sink.other_part(record),
            Item::Rejected(r) => sink.reject(r)?,
            Item::Decoded { row, picture, .. } => {
                let i = decoded;
                decoded += 1;
                let record_no = row.record;
                match (&judged.verdicts[i], judged.lifted[i].take()) {
                    (Verdict::Reject(why, detail), _) => {
                        sink.reject(reject(&row, rejection_reason(*why), detail.clone()))?
                    }
                    (Verdict::Accept(d), Some(Ok(p))) => {
                        sink.accept(record(row, d, p, picture.full), record_no)?
                    }
                    (Verdict::Accept(_), Some(Err((reason, detail)))) => {
                        sink.reject(reject(&row, reason, detail))?
                    }
                    (Verdict::Accept(_), None) => {
                        return Err(Error::Internal(format!(
                            "accepted row {record_no} has no lift result"
                        )));
                    }
                }
            }
        }
    }
    Ok(())
}

/// The model thread's loop, until the reader closes the channel.
pub(super) fn consume(
    rx: Receiver<Vec<Item>>,
    mut m: Models<'_>,
    filter: &FilterConfig,
    pool: &rayon::ThreadPool,
    sink: &mut Sink<'_>,
    on_progress: &dyn Fn(&Progress),
    total_records: u64,
) -> Result<()> {
    for items in rx {
        let decoded: Vec<Decoded<'_>> = items
            .iter()
            .filter_map(|it| match it {
                Item::Decoded {
                    row,
                    picture,
                    prepared,
                } => Some((row, picture, prepared)),
                _ => None,
            })
            .collect();
        let judged = judge_chunk(&decoded, &mut m, filter, pool)?;
        drop(decoded);
        write_chunk(items, judged, sink)?;
        on_progress(&Progress {
            records_done: sink.next_record - 1,
            records_total: total_records,
            accepted: sink.counts.accepted,
            rejected: sink.counts.rejected,
        });
    }
    Ok(())
}

fn record(row: Row, d: &Detection, p: SmplParams, full: (u64, u64)) -> PoseRecord {
    let mut keypoints = [0f32; 51];
    for (k, kp) in d.keypoints.iter().enumerate() {
        keypoints[3 * k..3 * k + 3].copy_from_slice(kp);
    }
    PoseRecord {
        key: row.key,
        caption: row.caption,
        image: row.image,
        pose: p.pose,
        betas: p.betas,
        camera: p.camera,
        bbox: d.bbox,
        keypoints,
        det_score: d.score,
        width: full.0 as i32,
        height: full.1 as i32,
    }
}
