//! The single-person filter: exactly one confident, large enough, visible enough person.

use serde::{Deserialize, Serialize};

use crate::Detection;

/// Thresholds of the filter; recorded in every build manifest.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterConfig {
    /// A detection at or above this score is a person.
    pub person_score: f32,
    /// A second detection at or above this score makes the image a crowd.
    pub crowd_score: f32,
    /// IoU above which NMS drops the lower-scoring box.
    pub nms_iou: f32,
    /// The person box's shorter side must be at least this many pixels (original image).
    pub min_box_side: f32,
    /// A keypoint counts as visible at or above this score.
    pub keypoint_score: f32,
    /// At least this many of the 17 keypoints must be visible.
    pub min_keypoints: usize,
}

impl FilterConfig {
    /// Default person score.
    pub const PERSON_SCORE: f32 = 0.5;
    /// Default crowd score.
    pub const CROWD_SCORE: f32 = 0.3;
    /// Default NMS IoU.
    pub const NMS_IOU: f32 = 0.6;
    /// Default minimum box side in pixels.
    pub const MIN_BOX_SIDE: f32 = 64.0;
    /// Default keypoint score.
    pub const KEYPOINT_SCORE: f32 = 0.3;
    /// Default minimum number of visible keypoints.
    pub const MIN_KEYPOINTS: usize = 8;

    /// The lowest score a candidate needs to matter to the filter at all.
    pub fn candidate_score(&self) -> f32 {
        self.person_score.min(self.crowd_score)
    }

    /// Checks that the thresholds make sense together.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("person_score", self.person_score),
            ("crowd_score", self.crowd_score),
            ("nms_iou", self.nms_iou),
            ("keypoint_score", self.keypoint_score),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{name} = {v} is outside [0, 1]"));
            }
        }
        if self.min_keypoints > crate::NUM_KEYPOINTS {
            return Err(format!(
                "min_keypoints = {} exceeds {}",
                self.min_keypoints,
                crate::NUM_KEYPOINTS
            ));
        }
        if self.min_box_side.is_nan() || self.min_box_side < 0.0 {
            return Err(format!("min_box_side = {} must be >= 0", self.min_box_side));
        }
        Ok(())
    }
}

impl Default for FilterConfig {
    fn default() -> Self {
        Self {
            person_score: Self::PERSON_SCORE,
            crowd_score: Self::CROWD_SCORE,
            nms_iou: Self::NMS_IOU,
            min_box_side: Self::MIN_BOX_SIDE,
            keypoint_score: Self::KEYPOINT_SCORE,
            min_keypoints: Self::MIN_KEYPOINTS,
        }
    }
}

/// Why the filter turned an image down (a closed set; see the reason codes in the README).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// No detection at the person score.
    NoPerson,
    /// More than one person, or one person and a crowd-score detection.
    MultiplePersons,
    /// The person's box is too small.
    PersonTooSmall,
    /// Too few keypoints are visible.
    TooFewKeypoints,
}

/// The filter's decision for one image.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Exactly one usable person.
    Accept(Detection),
    /// Turned down, with a human-readable detail.
    Reject(Rejection, String),
}

/// Decides on one image's detections (after NMS, sorted by descending score).
pub fn judge(dets: &[Detection], cfg: &FilterConfig) -> Verdict {
    let persons = dets.iter().filter(|d| d.score >= cfg.person_score).count();
    let Some(best) = dets.iter().find(|d| d.score >= cfg.person_score) else {
        let top = dets.first().map_or("no detection".to_string(), |d| {
            format!("best score {:.3}", d.score)
        });
        return Verdict::Reject(Rejection::NoPerson, format!("{top} < {}", cfg.person_score));
    };
    let others = dets
        .iter()
        .filter(|d| !std::ptr::eq(*d, best) && d.score >= cfg.crowd_score)
        .count();
    if persons > 1 || others > 0 {
        return Verdict::Reject(
            Rejection::MultiplePersons,
            format!(
                "{persons} detections >= {}, {} other(s) >= {}",
                cfg.person_score, others, cfg.crowd_score
            ),
        );
    }
    let (w, h) = best.size();
    if w.min(h) < cfg.min_box_side {
        return Verdict::Reject(
            Rejection::PersonTooSmall,
            format!("box {w:.0}x{h:.0}, shorter side < {}", cfg.min_box_side),
        );
    }
    let visible = best
        .keypoints
        .iter()
        .filter(|k| k[2] >= cfg.keypoint_score)
        .count();
    if visible < cfg.min_keypoints {
        return Verdict::Reject(
            Rejection::TooFewKeypoints,
            format!(
                "{visible} keypoints >= {}, need {}",
                cfg.keypoint_score, cfg.min_keypoints
            ),
        );
    }
    Verdict::Accept(*best)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(bbox: [f32; 4], score: f32, visible: usize) -> Detection {
        let mut keypoints = [[0.0, 0.0, 0.1]; 17];
        for k in keypoints.iter_mut().take(visible) {
            k[2] = 0.9;
        }
        Detection {
            bbox,
            score,
            keypoints,
        }
    }

    fn check(dets: &[Detection], want: Option<Rejection>) {
        let got = judge(dets, &FilterConfig::default());
        match (got, want) {
            (Verdict::Accept(_), None) => {}
            (Verdict::Reject(r, _), Some(w)) if r == w => {}
            (got, want) => panic!("got {got:?}, want {want:?}"),
        }
    }

    #[test]
    fn each_rule_in_turn() {
        let big = [0.0, 0.0, 100.0, 200.0];
        check(&[], Some(Rejection::NoPerson));
        check(&[det(big, 0.49, 17)], Some(Rejection::NoPerson));
        check(&[det(big, 0.5, 17)], None);
        check(
            &[det(big, 0.9, 17), det(big, 0.6, 17)],
            Some(Rejection::MultiplePersons),
        );
        check(
            &[det(big, 0.9, 17), det(big, 0.3, 17)],
            Some(Rejection::MultiplePersons),
        );
        check(&[det(big, 0.9, 17), det(big, 0.29, 17)], None);
        check(
            &[det([0.0, 0.0, 63.0, 200.0], 0.9, 17)],
            Some(Rejection::PersonTooSmall),
        );
        check(&[det([0.0, 0.0, 64.0, 200.0], 0.9, 17)], None);
        check(&[det(big, 0.9, 7)], Some(Rejection::TooFewKeypoints));
        check(&[det(big, 0.9, 8)], None);
    }

    #[test]
    fn thresholds_are_validated() {
        let cfg = FilterConfig {
            person_score: 1.5,
            ..FilterConfig::default()
        };
        assert!(
            cfg.validate()
                .expect_err("must fail")
                .contains("person_score")
        );
        let cfg = FilterConfig {
            min_keypoints: 18,
            ..FilterConfig::default()
        };
        assert!(cfg.validate().is_err());
        FilterConfig::default()
            .validate()
            .expect("defaults are valid");
    }
}
