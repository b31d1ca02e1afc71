//! The model thread: detect, filter, lift, and hand rows to the sink — chunk by chunk, in CSV
//! order.

use std::sync::mpsc::Receiver;

use dataset::{PoseRecord, Reason};
use detect::{Detection, Detector, FilterConfig, Prepared, Rejection, Verdict, judge};
use opencv::core::Mat;
use pose_lift::{Lifter, LifterManifest, SmplParams};
use rayon::prelude::*;

use super::Progress;
use super::reader::{Item, reject};
use super::sink::Sink;
use crate::captions::Row;
use crate::{Error, Result, error_chain};

/// The two models and what preparing crops needs.
pub(super) struct Models<'a> {
    /// The detector.
    pub detector: &'a mut Detector,
    /// The lifter.
    pub lifter: &'a mut Lifter,
    /// The lifter's manifest (for cropping).
    pub lift_manifest: &'a LifterManifest,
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

/// Runs the detector, the filter and the lifter on the decoded images of a chunk.
fn judge_chunk(
    decoded: &[(&Row, &Mat, &Prepared)],
    m: &mut Models<'_>,
    filter: &FilterConfig,
    pool: &rayon::ThreadPool,
) -> Result<Judged> {
    let prepared: Vec<&Prepared> = decoded.iter().map(|d| d.2).collect();
    let dets = if prepared.is_empty() {
        Vec::new()
    } else {
        m.detector
            .detect(&prepared, filter.candidate_score(), filter.nms_iou)
            .map_err(Error::Detect)?
    };
    let verdicts: Vec<Verdict> = dets.iter().map(|d| judge(d, filter)).collect();
    let accepted: Vec<(usize, Detection)> = verdicts
        .iter()
        .enumerate()
        .filter_map(|(i, v)| match v {
            Verdict::Accept(d) => Some((i, *d)),
            Verdict::Reject(..) => None,
        })
        .collect();
    let crops: Vec<std::result::Result<Vec<f32>, String>> = pool.install(|| {
        accepted
            .par_iter()
            .map(|(i, d)| {
                Lifter::prepare(m.lift_manifest, decoded[*i].1, d.bbox).map_err(|e| error_chain(&e))
            })
            .collect()
    });
    let ok_crops: Vec<&[f32]> = crops
        .iter()
        .filter_map(|c| c.as_ref().ok().map(Vec::as_slice))
        .collect();
    let mut poses = if ok_crops.is_empty() {
        Vec::new()
    } else {
        m.lifter.lift(&ok_crops).map_err(Error::Lift)?
    }
    .into_iter();
    let mut lifted: Vec<Option<Lifted>> = vec![None; decoded.len()];
    for ((i, _), crop) in accepted.iter().zip(&crops) {
        lifted[*i] = Some(match crop {
            Ok(_) => poses
                .next()
                .ok_or_else(|| {
                    Error::Internal("the lifter returned fewer results than crops".into())
                })?
                .map_err(|d| (Reason::NonFinitePose, d)),
            Err(d) => Err((Reason::DecodeError, format!("crop failed: {d}"))),
        });
    }
    Ok(Judged { verdicts, lifted })
}

/// Hands one chunk's items to the sink, in order.
fn write_chunk(items: Vec<Item>, mut judged: Judged, sink: &mut Sink<'_>) -> Result<()> {
    let mut decoded = 0;
    for it in items {
        match it {
            Item::OtherPart(record) => sink.other_part(record),
            Item::Rejected(r) => sink.reject(r)?,
            Item::Decoded { row, image, .. } => {
                let i = decoded;
                decoded += 1;
                let record_no = row.record;
                match (&judged.verdicts[i], judged.lifted[i].take()) {
                    (Verdict::Reject(why, detail), _) => {
                        sink.reject(reject(&row, rejection_reason(*why), detail.clone()))?
                    }
                    (Verdict::Accept(d), Some(Ok(p))) => {
                        sink.accept(record(row, d, p, &image), record_no)?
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
        let decoded: Vec<(&Row, &Mat, &Prepared)> = items
            .iter()
            .filter_map(|it| match it {
                Item::Decoded {
                    row,
                    image,
                    prepared,
                } => Some((row, image, prepared)),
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

fn record(row: Row, d: &Detection, p: SmplParams, image: &Mat) -> PoseRecord {
    use opencv::prelude::MatTraitConst;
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
        width: image.cols(),
        height: image.rows(),
    }
}
