//! The model thread: detect, filter, lift, and hand rows to the sink — chunk by chunk, in CSV
//! order.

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
    /// The detector.
    pub detector: &'a mut Detector,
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

/// Runs the detector, the filter and the lifter on the decoded images of a chunk.
fn judge_chunk(
    decoded: &[(&Row, &Picture, &Prepared)],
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
    // Boxes and keypoints in full-resolution pixels, whatever the decode: the filter's
    // thresholds and the shards mean the same for every image.
    let mut dets = dets;
    for (found, d) in dets.iter_mut().zip(decoded) {
        for det in found.iter_mut() {
            crate::scale::to_full(det, d.1.scale);
        }
    }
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
            .map(|(i, d)| crop(decoded[*i].1, d.bbox, m.lift_manifest, m.max_pixels))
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
        let decoded: Vec<(&Row, &Picture, &Prepared)> = items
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
