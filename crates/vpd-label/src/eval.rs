//! Recall and AP at IoU 0.5 of one box set (the predictions) against another (the truth), the
//! paper's detection metrics, computed exactly as pycocotools' COCOeval does for bounding boxes:
//! greedy matching by descending score to the unmatched truth of highest IoU, at most 100
//! detections an image, precision made monotone and sampled at 101 recall points, averaged over
//! the classes that have truth boxes.

use crate::exchange::images_for;
use crate::store::{iou_xywh, BoxSet, LabelBox, Store};
use crate::Result;
use serde::Serialize;
use std::collections::{BTreeMap, HashSet};

/// Per-image cap on detections, as COCOeval's maxDets[-1].
pub const MAX_DETS: usize = 100;

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ClassEval {
    pub class: String,
    pub truth: usize,
    pub predictions: usize,
    pub recall: f64,
    pub ap50: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EvalReport {
    pub iou_threshold: f64,
    pub images: usize,
    pub truth: usize,
    pub predictions: usize,
    /// Mean over classes with truth boxes of the recall at the last detection.
    pub recall: f64,
    /// Mean over classes with truth boxes of the 101-point interpolated AP.
    pub ap50: f64,
    pub classes: Vec<ClassEval>,
}

/// One box for evaluation: image, class, x y w h, score.
#[derive(Debug, Clone)]
pub struct EvalBox {
    pub image: i64,
    pub class: String,
    pub xywh: [f64; 4],
    pub score: f64,
}

impl From<&LabelBox> for EvalBox {
    fn from(b: &LabelBox) -> Self {
        EvalBox {
            image: b.image_id,
            class: b.class_name.clone(),
            xywh: [b.x, b.y, b.w, b.h],
            score: b.score,
        }
    }
}

/// Evaluates the store's `pred` set against its `truth` set on the truth's images.
pub fn evaluate_store(store: &Store, pred: BoxSet, truth: BoxSet, iou_threshold: f64) -> Result<EvalReport> {
    let images: Vec<i64> = images_for(store, truth)?.iter().map(|i| i.id).collect();
    let keep: HashSet<i64> = images.iter().copied().collect();
    let t: Vec<EvalBox> = store
        .box_set(truth)?
        .iter()
        .filter(|b| keep.contains(&b.image_id))
        .map(EvalBox::from)
        .collect();
    let p: Vec<EvalBox> = store
        .box_set(pred)?
        .iter()
        .filter(|b| keep.contains(&b.image_id))
        .map(EvalBox::from)
        .collect();
    Ok(evaluate(&images, &t, &p, iou_threshold))
}

/// The recall thresholds of COCOeval: np.linspace(0, 1, 101), computed as numpy does.
fn rec_thresholds() -> [f64; 101] {
    let mut r = [0.0; 101];
    let step = 1.0 / 100.0;
    for (i, v) in r.iter_mut().enumerate() {
        *v = i as f64 * step;
    }
    r[100] = 1.0;
    r
}

/// Evaluates `pred` against `truth` over `images` (ids; boxes in image order, then given order).
pub fn evaluate(images: &[i64], truth: &[EvalBox], pred: &[EvalBox], iou_threshold: f64) -> EvalReport {
    let mut img_ids: Vec<i64> = images.to_vec();
    img_ids.sort_unstable();
    img_ids.dedup();
    let classes: BTreeMap<&str, ()> = truth.iter().map(|b| (b.class.as_str(), ())).collect();
    let thr = iou_threshold.min(1.0 - 1e-10);
    let mut out = Vec::new();
    for &class in classes.keys() {
        let mut scores: Vec<f64> = Vec::new();
        let mut matched: Vec<bool> = Vec::new();
        let mut npig = 0usize;
        let mut npred = 0usize;
        for &img in &img_ids {
            let gts: Vec<&EvalBox> = truth
                .iter()
                .filter(|b| b.image == img && b.class == class)
                .collect();
            let mut dts: Vec<&EvalBox> = pred
                .iter()
                .filter(|b| b.image == img && b.class == class)
                .collect();
            // Stable sort by descending score, as np.argsort(-scores, kind='mergesort').
            dts.sort_by(|a, b| b.score.partial_cmp(&a.score).unwrap_or(std::cmp::Ordering::Equal));
            dts.truncate(MAX_DETS);
            npig += gts.len();
            npred += dts.len();
            let mut gtm = vec![false; gts.len()];
            for d in &dts {
                let mut best = thr;
                let mut m: Option<usize> = None;
                for (gi, g) in gts.iter().enumerate() {
                    if gtm[gi] {
                        continue;
                    }
                    let o = iou_xywh(d.xywh, g.xywh);
                    if o < best {
                        continue;
                    }
                    best = o;
                    m = Some(gi);
                }
                if let Some(gi) = m {
                    gtm[gi] = true;
                }
                scores.push(d.score);
                matched.push(m.is_some());
            }
        }
        let mut order: Vec<usize> = (0..scores.len()).collect();
        order.sort_by(|&a, &b| {
            scores[b]
                .partial_cmp(&scores[a])
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        let nd = order.len();
        let mut rc = Vec::with_capacity(nd);
        let mut pr = Vec::with_capacity(nd);
        let (mut tp, mut fp) = (0.0f64, 0.0f64);
        for &i in &order {
            if matched[i] {
                tp += 1.0;
            } else {
                fp += 1.0;
            }
            rc.push(tp / npig as f64);
            pr.push(tp / (fp + tp + f64::EPSILON));
        }
        let recall = rc.last().copied().unwrap_or(0.0);
        for i in (1..nd).rev() {
            if pr[i] > pr[i - 1] {
                pr[i - 1] = pr[i];
            }
        }
        let mut ap = 0.0;
        for t in rec_thresholds() {
            // np.searchsorted(rc, t, side='left'): the first index with rc >= t.
            let k = rc.partition_point(|&r| r < t);
            if k < nd {
                ap += pr[k];
            }
        }
        ap /= 101.0;
        out.push(ClassEval {
            class: class.to_string(),
            truth: npig,
            predictions: npred,
            recall,
            ap50: ap,
        });
    }
    // No class with truth boxes: nothing to average (pycocotools prints -1); 0 here, and the
    // caller sees `classes` empty.
    let n = out.len().max(1) as f64;
    let mean = |f: fn(&ClassEval) -> f64| {
        if out.is_empty() {
            0.0
        } else {
            out.iter().map(f).sum::<f64>() / n
        }
    };
    let (recall, ap50) = (mean(|c| c.recall), mean(|c| c.ap50));
    EvalReport {
        iou_threshold,
        images: img_ids.len(),
        truth: truth
            .iter()
            .filter(|b| img_ids.binary_search(&b.image).is_ok())
            .count(),
        predictions: out.iter().map(|c| c.predictions).sum(),
        recall,
        ap50,
        classes: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(image: i64, x: f64, score: f64) -> EvalBox {
        EvalBox {
            image,
            class: "car".into(),
            xywh: [x, 0.0, 10.0, 10.0],
            score,
        }
    }

    #[test]
    fn perfect_predictions_score_one() {
        let t = vec![b(1, 0.0, 1.0), b(2, 5.0, 1.0)];
        let r = evaluate(&[1, 2], &t, &t, 0.5);
        assert_eq!(r.recall, 1.0);
        assert!((r.ap50 - 1.0).abs() < 1e-12);
    }

    #[test]
    fn known_precision_recall_curve() {
        // Two truths; detections by score: hit, miss, hit. Recall 1; precision envelope is 1 up
        // to recall 0.5 and 2/3 after: AP = (51 * 1 + 50 * 2/3) / 101.
        let t = vec![b(1, 0.0, 1.0), b(1, 50.0, 1.0)];
        let p = vec![b(1, 0.0, 0.9), b(1, 100.0, 0.8), b(1, 51.0, 0.7)];
        let r = evaluate(&[1], &t, &p, 0.5);
        assert_eq!(r.recall, 1.0);
        let want = (51.0 + 50.0 * (2.0 / (3.0 + f64::EPSILON))) / 101.0;
        assert!((r.ap50 - want).abs() < 1e-12, "{} vs {want}", r.ap50);
        // A detection cannot match the same truth twice.
        let dup = vec![b(1, 0.0, 0.9), b(1, 0.0, 0.8)];
        assert!((evaluate(&[1], &t[..1], &dup, 0.5).ap50 - 1.0).abs() < 1e-12);
        let r = evaluate(&[1], &t, &dup, 0.5);
        assert_eq!(r.recall, 0.5);
    }

    #[test]
    fn no_predictions_score_zero_and_classes_average() {
        let mut t = vec![b(1, 0.0, 1.0)];
        t.push(EvalBox {
            class: "truck".into(),
            ..b(1, 40.0, 1.0)
        });
        let r = evaluate(&[1], &t, &t[..1], 0.5);
        assert_eq!(r.classes.len(), 2);
        assert_eq!(r.recall, 0.5);
        assert!((r.ap50 - 0.5).abs() < 1e-12);
    }
}
