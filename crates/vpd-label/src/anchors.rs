//! Anchor boxes by k-means on box sizes with distance 1 - IoU (boxes compared as if they shared a
//! centre), as YOLOv2 introduced and the paper used to choose its M = 3 anchors.
//!
//! Hand-written rather than linfa-clustering: linfa's KMeans needs its own Distance trait over
//! ndarray (pulling ndarray, linfa-nn, kdtree, ndarray-rand, ndarray-stats, noisy_float into a
//! cold CI build) and only offers L-p metrics there, where 1 - IoU needs a custom one anyway;
//! the whole algorithm is forty lines.

use serde::Serialize;

/// IoU of two sizes placed on the same centre.
pub fn size_iou(a: [f64; 2], b: [f64; 2]) -> f64 {
    let inter = a[0].min(b[0]) * a[1].min(b[1]);
    let union = a[0] * a[1] + b[0] * b[1] - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Anchors {
    /// (w, h) in pixels, by increasing area.
    pub anchors: Vec<[f64; 2]>,
    /// Mean over boxes of the best IoU with an anchor.
    pub mean_iou: f64,
    /// Boxes per anchor.
    pub counts: Vec<usize>,
    pub boxes: usize,
    pub iterations: usize,
}

/// Mean best IoU of `sizes` with `anchors`.
pub fn mean_iou(sizes: &[[f64; 2]], anchors: &[[f64; 2]]) -> f64 {
    if sizes.is_empty() {
        return 0.0;
    }
    sizes
        .iter()
        .map(|s| anchors.iter().map(|a| size_iou(*s, *a)).fold(0.0, f64::max))
        .sum::<f64>()
        / sizes.len() as f64
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(2685821657736338717) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// k-means with 1 - IoU distance: k-means++ seeding, `restarts` runs from `seed`, the run with
/// the highest mean IoU kept. Centroids are cluster means (YOLOv2). Deterministic for a seed.
pub fn kmeans_iou(sizes: &[[f64; 2]], k: usize, restarts: usize, seed: u64) -> Option<Anchors> {
    let sizes: Vec<[f64; 2]> = sizes
        .iter()
        .copied()
        .filter(|s| s[0] > 0.0 && s[1] > 0.0 && s[0].is_finite() && s[1].is_finite())
        .collect();
    if k == 0 || sizes.len() < k {
        return None;
    }
    let dist = |a: [f64; 2], b: [f64; 2]| 1.0 - size_iou(a, b);
    let mut best: Option<Anchors> = None;
    for r in 0..restarts.max(1) {
        let mut rng = Rng(seed
            .wrapping_mul(0x9E3779B97F4A7C15)
            .wrapping_add(r as u64 * 7919 + 1)
            | 1);
        let mut cent = vec![sizes[(rng.next() * sizes.len() as f64) as usize % sizes.len()]];
        while cent.len() < k {
            let d2: Vec<f64> = sizes
                .iter()
                .map(|s| cent.iter().map(|c| dist(*s, *c)).fold(f64::MAX, f64::min).powi(2))
                .collect();
            let total: f64 = d2.iter().sum();
            if total <= 0.0 {
                // Fewer distinct sizes than k: duplicate a centroid (its cluster stays empty).
                cent.push(cent[0]);
                continue;
            }
            let mut u = rng.next() * total;
            let mut pick = sizes.len() - 1;
            for (i, d) in d2.iter().enumerate() {
                if u < *d {
                    pick = i;
                    break;
                }
                u -= d;
            }
            cent.push(sizes[pick]);
        }
        let mut assign = vec![usize::MAX; sizes.len()];
        let mut iterations = 0;
        for it in 0..300 {
            iterations = it + 1;
            let mut changed = false;
            for (i, s) in sizes.iter().enumerate() {
                let mut bi = 0;
                let mut bd = f64::MAX;
                for (j, c) in cent.iter().enumerate() {
                    let d = dist(*s, *c);
                    if d < bd {
                        bd = d;
                        bi = j;
                    }
                }
                if assign[i] != bi {
                    assign[i] = bi;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
            for (j, c) in cent.iter_mut().enumerate() {
                let (mut sw, mut sh, mut n) = (0.0, 0.0, 0usize);
                for (i, s) in sizes.iter().enumerate() {
                    if assign[i] == j {
                        sw += s[0];
                        sh += s[1];
                        n += 1;
                    }
                }
                if n > 0 {
                    *c = [sw / n as f64, sh / n as f64];
                }
            }
        }
        let mut order: Vec<usize> = (0..k).collect();
        order.sort_by(|&a, &b| (cent[a][0] * cent[a][1]).total_cmp(&(cent[b][0] * cent[b][1])));
        let anchors: Vec<[f64; 2]> = order.iter().map(|&j| cent[j]).collect();
        let counts = order
            .iter()
            .map(|&j| assign.iter().filter(|&&a| a == j).count())
            .collect();
        let m = mean_iou(&sizes, &anchors);
        if best.as_ref().is_none_or(|b| m > b.mean_iou) {
            best = Some(Anchors {
                anchors,
                mean_iou: m,
                counts,
                boxes: sizes.len(),
                iterations,
            });
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_three_well_separated_sizes() {
        let mut s = Vec::new();
        for i in 0..30 {
            let j = (i % 5) as f64 * 0.2;
            s.push([10.0 + j, 10.0 - j]);
            s.push([40.0 + j, 20.0 + j]);
            s.push([20.0 - j, 80.0 + j]);
        }
        let a = kmeans_iou(&s, 3, 5, 1).unwrap();
        assert_eq!(a.counts, vec![30, 30, 30]);
        assert!(
            (a.anchors[0][0] - 10.4).abs() < 1e-9 && (a.anchors[2][1] - 80.4).abs() < 1e-9,
            "{a:?}"
        );
        assert!(a.mean_iou > 0.95);
        assert_eq!(kmeans_iou(&s, 3, 5, 1), Some(a), "deterministic");
    }

    #[test]
    fn more_anchors_fit_at_least_as_well() {
        let s: Vec<[f64; 2]> = (0..200)
            .map(|i| [5.0 + (i * 37 % 97) as f64, 5.0 + (i * 53 % 89) as f64])
            .collect();
        let m: Vec<f64> = (1..=5)
            .map(|k| kmeans_iou(&s, k, 5, 3).unwrap().mean_iou)
            .collect();
        assert!(m.windows(2).all(|w| w[1] >= w[0] - 1e-9), "{m:?}");
        assert!(kmeans_iou(&s[..2], 3, 1, 1).is_none());
    }
}
