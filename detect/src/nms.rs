//! Greedy non-maximum suppression over person boxes.

use crate::Detection;

/// Intersection over union of two `x1, y1, x2, y2` boxes (0 when either is empty).
pub fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let area = |r: &[f32; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let union = area(a) + area(b) - inter;
    if union <= 0.0 { 0.0 } else { inter / union }
}

/// Keeps the highest-scoring boxes, dropping any whose IoU with a kept one exceeds `iou_threshold`.
/// The result is sorted by descending score; ties keep the input order, so the output is deterministic.
pub fn nms(mut candidates: Vec<Detection>, iou_threshold: f32) -> Vec<Detection> {
    candidates.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Detection> = Vec::new();
    for c in candidates {
        if kept.iter().all(|k| iou(&k.bbox, &c.bbox) <= iou_threshold) {
            kept.push(c);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(bbox: [f32; 4], score: f32) -> Detection {
        Detection {
            bbox,
            score,
            keypoints: [[0.0; 3]; 17],
        }
    }

    #[test]
    fn iou_of_known_boxes() {
        assert_eq!(iou(&[0.0, 0.0, 10.0, 10.0], &[0.0, 0.0, 10.0, 10.0]), 1.0);
        assert_eq!(iou(&[0.0, 0.0, 10.0, 10.0], &[10.0, 0.0, 20.0, 10.0]), 0.0);
        // overlap 5x10 = 50, union 150
        assert!((iou(&[0.0, 0.0, 10.0, 10.0], &[5.0, 0.0, 15.0, 10.0]) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(iou(&[0.0, 0.0, 0.0, 0.0], &[0.0, 0.0, 0.0, 0.0]), 0.0);
    }

    #[test]
    fn suppresses_overlaps_above_threshold_only() {
        let out = nms(
            vec![
                det([0.0, 0.0, 10.0, 10.0], 0.8),
                det([1.0, 0.0, 11.0, 10.0], 0.9), // IoU 0.818 with the first: suppresses it
                det([5.0, 0.0, 15.0, 10.0], 0.7), // IoU 0.43 with the kept one: stays at 0.6
                det([50.0, 50.0, 60.0, 60.0], 0.4),
            ],
            0.6,
        );
        let scores: Vec<f32> = out.iter().map(|d| d.score).collect();
        assert_eq!(scores, vec![0.9, 0.7, 0.4]);
        let out = nms(
            vec![
                det([0.0, 0.0, 10.0, 10.0], 0.9),
                det([5.0, 0.0, 15.0, 10.0], 0.7),
            ],
            0.3,
        );
        assert_eq!(out.len(), 1);
    }
}
