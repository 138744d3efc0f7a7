//! Detection decoding: the 3 anchors x 15 x 15 grid of the detection head (YOLOv4-style, the
//! paper's section II-A), score threshold, non-maximum suppression, and the association of boxes
//! with radar targets by azimuth.
use crate::camera::Camera;
use crate::runtime::{ModelConventions, ANCHORS, GRID};
use vpd_msgs::vpd::RadarTarget;

/// A decoded box in model-input pixels (228 x 228), top-left corner and size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    pub score: f64,
    pub class_id: u32,
}

#[derive(Debug, Clone, Copy)]
pub struct DetectParams {
    /// Minimum objectness x class probability (training/README.md: 0.25, darknet's conf_thresh).
    pub score_threshold: f64,
    /// Boxes overlapping a better one by more IoU than this are suppressed.
    pub nms_iou: f64,
    /// Azimuth tolerance around a box's horizontal extent for a radar target, rad.
    pub azimuth_margin_rad: f64,
}

impl Default for DetectParams {
    fn default() -> Self {
        DetectParams {
            score_threshold: 0.25,
            nms_iou: 0.45,
            azimuth_margin_rad: 1f64.to_radians(),
        }
    }
}

fn sigmoid(x: f32) -> f64 {
    1.0 / (1.0 + (-(x as f64)).exp())
}

/// Decodes one frame's `detections` ([18, 15, 15]: per anchor a, channels 6a..6a+6 are
/// tx, ty, tw, th, objectness, class logit) into `out`, sorted by score and suppressed.
///
/// Box centre = (cell + sigmoid(t)) * stride, size = anchor * exp(t), score = sigmoid(objectness) *
/// sigmoid(class), the YOLOv4 convention (the head has one class: the lead car).
pub fn decode(det: &[f32], conv: &ModelConventions, p: &DetectParams, out: &mut Vec<Detection>) {
    out.clear();
    let g = GRID * GRID;
    let stride = conv.cell_px;
    for a in 0..ANCHORS {
        let ch = |k: usize, cell: usize| det[(a * 6 + k) * g + cell];
        let [aw, ah] = conv.anchors[a];
        for cell in 0..g {
            let score = sigmoid(ch(4, cell)) * sigmoid(ch(5, cell));
            if score < p.score_threshold {
                continue;
            }
            let (gy, gx) = ((cell / GRID) as f64, (cell % GRID) as f64);
            let cx = (gx + sigmoid(ch(0, cell))) * stride;
            let cy = (gy + sigmoid(ch(1, cell))) * stride;
            let w = aw * (ch(2, cell) as f64).min(10.0).exp();
            let h = ah * (ch(3, cell) as f64).min(10.0).exp();
            out.push(Detection {
                x: cx - w / 2.0,
                y: cy - h / 2.0,
                w,
                h,
                score,
                class_id: 0,
            });
        }
    }
    nms(out, p.nms_iou);
}

pub fn iou(a: &Detection, b: &Detection) -> f64 {
    let ix = (a.x + a.w).min(b.x + b.w) - a.x.max(b.x);
    let iy = (a.y + a.h).min(b.y + b.h) - a.y.max(b.y);
    if ix <= 0.0 || iy <= 0.0 {
        return 0.0;
    }
    let i = ix * iy;
    i / (a.w * a.h + b.w * b.h - i)
}

/// Greedy NMS in place: keeps boxes by descending score (ties: decode order, so deterministic).
pub fn nms(boxes: &mut Vec<Detection>, iou_max: f64) {
    boxes.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut keep = 0;
    for i in 0..boxes.len() {
        let cand = boxes[i];
        if boxes[..keep].iter().all(|k| iou(k, &cand) <= iou_max) {
            boxes[keep] = cand;
            keep += 1;
        }
    }
    boxes.truncate(keep);
}

/// For each box (best first), the radar target whose azimuth falls within the box's horizontal
/// extent (plus a margin) closest to its centre; each target is used once. Returns indices into
/// `targets`. `camera` is the 228 x 228 model camera; its yaw on the car is taken as the radar's.
pub fn associate(
    boxes: &[Detection],
    camera: &Camera,
    targets: &[RadarTarget],
    p: &DetectParams,
) -> Vec<Option<usize>> {
    let az = |u: f64| ((camera.intrinsics.cx - u) / camera.intrinsics.fx).atan();
    let mut used = vec![false; targets.len()];
    boxes
        .iter()
        .map(|b| {
            let (left, right, centre) = (az(b.x), az(b.x + b.w), az(b.x + b.w / 2.0));
            let best = targets
                .iter()
                .enumerate()
                .filter(|(i, t)| {
                    !used[*i]
                        && t.azimuth_rad <= left + p.azimuth_margin_rad
                        && t.azimuth_rad >= right - p.azimuth_margin_rad
                })
                .min_by(|(_, a), (_, b)| {
                    (a.azimuth_rad - centre)
                        .abs()
                        .total_cmp(&(b.azimuth_rad - centre).abs())
                })
                .map(|(i, _)| i);
            if let Some(i) = best {
                used[i] = true;
            }
            best
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_with(cells: &[(usize, usize, usize, f32)]) -> Vec<f32> {
        // Everything far below threshold, then chosen (anchor, gy, gx, objectness logit) cells.
        let g = GRID * GRID;
        let mut d = vec![0.0f32; 18 * g];
        for a in 0..3 {
            for c in 0..g {
                d[(a * 6 + 4) * g + c] = -10.0;
                d[(a * 6 + 5) * g + c] = 10.0;
            }
        }
        for &(a, gy, gx, obj) in cells {
            d[(a * 6 + 4) * g + gy * GRID + gx] = obj;
        }
        d
    }

    #[test]
    fn decodes_centre_and_size() {
        let conv = ModelConventions::default();
        let d = grid_with(&[(1, 7, 7, 5.0)]);
        let mut out = Vec::new();
        decode(&d, &conv, &DetectParams::default(), &mut out);
        assert_eq!(out.len(), 1);
        let b = out[0];
        let stride = 228.0 / 15.0;
        // tx = ty = 0 -> centre of the cell; tw = th = 0 -> the anchor.
        assert!((b.x + b.w / 2.0 - 7.5 * stride).abs() < 1e-9);
        assert!((b.w - conv.anchors[1][0]).abs() < 1e-9 && (b.h - conv.anchors[1][1]).abs() < 1e-9);
        assert!(b.score > 0.99);
    }

    #[test]
    fn nms_keeps_the_best_of_overlaps() {
        let conv = ModelConventions::default();
        // Same cell, anchors 0 and 1 overlap strongly only if similar; use anchor 1 at two
        // adjacent cells (heavily overlapping) and one far away.
        let d = grid_with(&[(2, 7, 7, 4.0), (2, 7, 8, 3.0), (0, 1, 1, 2.0)]);
        let mut out = Vec::new();
        decode(&d, &conv, &DetectParams::default(), &mut out);
        assert_eq!(out.len(), 2, "{out:?}");
        assert!(out[0].score > out[1].score);
    }

    #[test]
    fn radar_by_azimuth() {
        let cam = Camera::default_front();
        let b = Detection {
            x: 100.0,
            y: 100.0,
            w: 28.0,
            h: 20.0,
            score: 0.9,
            class_id: 0,
        };
        let t = |id, az: f64| RadarTarget {
            id,
            range_m: 30.0,
            azimuth_rad: az,
            ..Default::default()
        };
        let targets = [t(1, 0.3), t(2, 0.01), t(3, -0.3)];
        assert_eq!(
            associate(&[b], &cam, &targets, &DetectParams::default()),
            vec![Some(1)]
        );
        assert_eq!(
            associate(&[b], &cam, &targets[..1], &DetectParams::default()),
            vec![None]
        );
    }
}
