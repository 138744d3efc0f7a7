//! DBSCAN of lane-mask pixels on the image grid.
//!
//! Hand-written rather than linfa-clustering: linfa-clustering 0.8 builds on ndarray 0.16 (ort uses
//! 0.17, so the tree would carry two ndarrays) plus ndarray-rand, ndarray-stats, linfa-nn and a
//! k-d tree that it allocates on every call. Lane pixels already sit on a grid, the image, so the
//! eps-neighbourhood of a pixel is a (2r+1)^2 window of the mask itself: an O(pixels * window)
//! DBSCAN with no index to build and no allocation per frame (the buffers live in [`Dbscan`]).
//! It is exact DBSCAN (Ester et al. 1996) with Euclidean eps in pixels; clusters are numbered in
//! raster order of their first core pixel, so the result is deterministic.

/// Parameters, in mask pixels (228 x 228).
#[derive(Debug, Clone, Copy)]
pub struct DbscanParams {
    /// Neighbourhood radius, pixels. 2.5 joins pixels up to a (1, 2) knight's move apart, so a lane
    /// line one pixel wide and broken by a one-pixel gap stays one cluster.
    pub eps: f32,
    /// Pixels within eps (itself included) for a core pixel. 4 rejects isolated speckle while a
    /// one-pixel-wide line still has 5 (itself, two either side).
    pub min_pts: usize,
}

impl Default for DbscanParams {
    fn default() -> Self {
        DbscanParams { eps: 2.5, min_pts: 4 }
    }
}

/// Label of a pixel that belongs to no cluster.
pub const NOISE: i32 = -1;
const UNVISITED: i32 = -2;

/// Reusable DBSCAN state for masks of one size.
#[derive(Debug, Clone)]
pub struct Dbscan {
    width: usize,
    height: usize,
    params: DbscanParams,
    /// Window offsets within eps.
    offsets: Vec<(i32, i32)>,
    /// Per pixel: UNVISITED/NOISE/cluster for foreground pixels, i32::MIN for background.
    labels: Vec<i32>,
    stack: Vec<u32>,
    neighbours: Vec<u32>,
}

impl Dbscan {
    pub fn new(width: usize, height: usize, params: DbscanParams) -> Dbscan {
        let r = params.eps.floor() as i32;
        let mut offsets = Vec::new();
        for dy in -r..=r {
            for dx in -r..=r {
                if ((dx * dx + dy * dy) as f32) <= params.eps * params.eps {
                    offsets.push((dx, dy));
                }
            }
        }
        Dbscan {
            width,
            height,
            params,
            offsets,
            labels: vec![i32::MIN; width * height],
            stack: Vec::new(),
            neighbours: Vec::new(),
        }
    }

    /// Clusters the foreground pixels `fg` (indices y * width + x, in raster order). Returns the
    /// number of clusters; `label(i)` then gives each pixel's cluster or [`NOISE`].
    pub fn run(&mut self, fg: &[u32]) -> usize {
        for &i in fg {
            self.labels[i as usize] = UNVISITED;
        }
        let mut clusters = 0i32;
        for &p in fg {
            if self.labels[p as usize] != UNVISITED {
                continue;
            }
            self.region(p);
            if self.neighbours.len() < self.params.min_pts {
                self.labels[p as usize] = NOISE;
                continue;
            }
            let c = clusters;
            clusters += 1;
            self.labels[p as usize] = c;
            self.stack.clear();
            self.stack.extend_from_slice(&self.neighbours);
            while let Some(q) = self.stack.pop() {
                let l = self.labels[q as usize];
                if l == NOISE {
                    // A border pixel first seen as noise.
                    self.labels[q as usize] = c;
                    continue;
                }
                if l != UNVISITED {
                    continue;
                }
                self.labels[q as usize] = c;
                self.region(q);
                if self.neighbours.len() >= self.params.min_pts {
                    let Dbscan {
                        stack,
                        neighbours,
                        labels,
                        ..
                    } = self;
                    stack.extend(neighbours.iter().copied().filter(|&n| labels[n as usize] < 0));
                }
            }
        }
        clusters as usize
    }

    /// Label of pixel `i` after [`run`](Self::run).
    pub fn label(&self, i: u32) -> i32 {
        self.labels[i as usize]
    }

    /// Resets the labels of `fg` to background (call after reading them, before the next frame).
    pub fn clear(&mut self, fg: &[u32]) {
        for &i in fg {
            self.labels[i as usize] = i32::MIN;
        }
    }

    fn region(&mut self, p: u32) {
        self.neighbours.clear();
        let (x, y) = ((p as usize % self.width) as i32, (p as usize / self.width) as i32);
        for &(dx, dy) in &self.offsets {
            let (nx, ny) = (x + dx, y + dy);
            if nx < 0 || ny < 0 || nx >= self.width as i32 || ny >= self.height as i32 {
                continue;
            }
            let n = ny as usize * self.width + nx as usize;
            if self.labels[n] != i32::MIN {
                self.neighbours.push(n as u32);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fg_of(w: usize, pts: &[(usize, usize)]) -> Vec<u32> {
        let mut v: Vec<u32> = pts.iter().map(|&(x, y)| (y * w + x) as u32).collect();
        v.sort();
        v
    }

    #[test]
    fn two_lines_and_noise() {
        let w = 50;
        let mut pts = Vec::new();
        for y in 0..40 {
            pts.push((5 + y / 8, y)); // a slanted line
            pts.push((40, y)); // a vertical line, with a one-pixel gap
        }
        pts.retain(|&(x, y)| !(x == 40 && y == 20));
        pts.push((25, 10)); // speckle
        let fg = fg_of(w, &pts);
        let mut d = Dbscan::new(w, 40, DbscanParams::default());
        assert_eq!(d.run(&fg), 2);
        let l1 = d.label((3 * w + 5) as u32);
        let l2 = d.label((3 * w + 40) as u32);
        assert_ne!(l1, l2);
        assert_eq!(
            d.label((39 * w + 40) as u32),
            l2,
            "the gap does not split the line"
        );
        assert_eq!(d.label((10 * w + 25) as u32), NOISE);
        d.clear(&fg);
        assert_eq!(d.run(&[]), 0);
    }

    proptest::proptest! {
        // Against a brute-force DBSCAN: same partition (cluster ids may differ only by order,
        // and both number clusters by first core pixel in raster order, so they are equal).
        #[test]
        fn matches_brute_force(pts in proptest::collection::btree_set((0usize..20, 0usize..20), 0..120)) {
            let w = 20;
            let fg = fg_of(w, &pts.iter().copied().collect::<Vec<_>>());
            let p = DbscanParams::default();
            let mut d = Dbscan::new(w, 20, p);
            d.run(&fg);
            let xy: Vec<(f32, f32)> = fg.iter().map(|&i| ((i as usize % w) as f32, (i as usize / w) as f32)).collect();
            let nb = |a: usize| (0..xy.len()).filter(|&b| { let dx = xy[a].0 - xy[b].0; let dy = xy[a].1 - xy[b].1; dx*dx + dy*dy <= p.eps * p.eps }).collect::<Vec<_>>();
            let core: Vec<bool> = (0..xy.len()).map(|a| nb(a).len() >= p.min_pts).collect();
            for a in 0..xy.len() {
                let la = d.label(fg[a]);
                if core[a] {
                    // Core pixels within eps share a cluster.
                    for b in nb(a) { if core[b] { proptest::prop_assert_eq!(la, d.label(fg[b])); } }
                } else {
                    // Border pixels take a neighbouring core's cluster; others are noise.
                    let cores: Vec<i32> = nb(a).into_iter().filter(|&b| core[b]).map(|b| d.label(fg[b])).collect();
                    if cores.is_empty() { proptest::prop_assert_eq!(la, NOISE); } else { proptest::prop_assert!(cores.contains(&la)); }
                }
            }
        }
    }
}
