//! Lane post-processing, the paper's section II-C: threshold the lane mask, DBSCAN the lane pixels,
//! map them to the bird's-eye view through the road-plane homography, pick the two lines bounding
//! the ego lane, fit them by least squares as two parallel quadratics, and read off the curvature
//! f''/(1+f'^2)^1.5 at the car and 10 m ahead, the offset from the lane centre and the heading; the
//! published offset and curvatures are the average of the last 8 frames. Not in the paper: a frame
//! that shows only one of the two lines (the inner line of a tight bend leaves the camera's view)
//! yields that line alone (`SingleLine`), which the Kalman estimator reads with the lane width of
//! earlier frames; and each frame also gives the lane where the lines are seen nearest
//! (`LaneNear`), before its extrapolation back to the car, which the Kalman estimator corrects
//! with.
use crate::camera::Camera;
use crate::dbscan::{Dbscan, DbscanParams, NOISE};
use crate::runtime::INPUT_SIZE;
use nalgebra::{Matrix3, Matrix5, Vector3, Vector5};
use std::time::Instant;

/// Tuning of the post-processing, with the reasons for each default.
#[derive(Debug, Clone)]
pub struct LaneParams {
    pub dbscan: DbscanParams,
    /// Clusters with fewer pixels are dropped (speckle the model leaves around shadows).
    pub min_cluster_pixels: usize,
    /// BEV range used, metres ahead of the camera's ground point. Beyond 25 m a mask pixel of a
    /// 228 x 228 image spans most of a metre of road, and the two lines, converging towards the
    /// horizon, come within a few pixels of each other: a model's blobby mask joins them there
    /// into one cluster (measured on a partly trained MTUNet: offset MAE 0.83 m at 40 m, 0.47 m at
    /// 25 m; the ground-truth masks lose nothing).
    pub x_min_m: f64,
    pub x_max_m: f64,
    /// Lateral range kept, metres (the ego lane and one lane either side).
    pub y_max_m: f64,
    /// Clusters that start within this distance seed the ego-lane lines.
    pub near_m: f64,
    /// Near clusters within this lateral distance (at x = 0) of a seed belong to its line: the
    /// dashes of one dashed line.
    pub join_m: f64,
    /// Any other cluster joins a line when its median distance to the fitted line is below this.
    pub attach_m: f64,
    /// The state at the car is fitted on the points up to this distance ahead of the camera.
    pub near_fit_m: f64,
    /// Frames averaged (the paper: 8).
    pub average: usize,
    /// Ridge on the linear and quadratic coefficients (keeps short fits from diverging).
    pub ridge: f64,
}

impl Default for LaneParams {
    fn default() -> Self {
        LaneParams {
            dbscan: DbscanParams::default(),
            min_cluster_pixels: 12,
            x_min_m: 0.5,
            x_max_m: 25.0,
            y_max_m: 10.0,
            near_m: 15.0,
            join_m: 0.8,
            attach_m: 0.5,
            near_fit_m: 12.0,
            average: 8,
            ridge: 1e-3,
        }
    }
}

/// A fitted line y = c0 + c1 x + c2 x^2 in the BEV (x forward, y left, metres, from the camera's
/// ground point).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Line {
    pub c0: f64,
    pub c1: f64,
    pub c2: f64,
    pub points: u32,
    pub x_min: f64,
    pub x_max: f64,
}

impl Line {
    pub fn y(&self, x: f64) -> f64 {
        self.c0 + self.c1 * x + self.c2 * x * x
    }
}

/// Curvature of y = f(x) at x: f'' / (1 + f'^2)^1.5 (positive for a left turn).
pub fn curvature(c1: f64, c2: f64, x: f64) -> f64 {
    let d = c1 + 2.0 * c2 * x;
    2.0 * c2 / (1.0 + d * d).powf(1.5)
}

/// Which ego-lane line a single-line fit is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineSide {
    Left,
    Right,
}

/// The one ego-lane line of a frame that shows only one (in a tight bend the inner line leaves
/// the view; the camera sees 12-15 m of the outer one), read at the car: enough for the offset,
/// heading and curvature once the lane's width is known from earlier frames
/// (`SingleLine::centreline`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SingleLine {
    pub side: LineSide,
    pub line: Line,
    /// Lateral position (from the car's reference point, positive left), slope dy/dx and
    /// curvature of the line at the car, and its curvature 10 m ahead.
    pub y_m: f64,
    pub slope: f64,
    pub curvature_0: f64,
    pub curvature_10: f64,
    /// Where the line is seen nearest, m ahead of the car, and its lateral position (from the
    /// car's forward axis), slope and curvature there (see LaneNear).
    pub near_m: f64,
    pub near_y_m: f64,
    pub near_slope: f64,
    pub near_curvature: f64,
}

impl SingleLine {
    /// The lane's centreline from this line and the lane width: (offset of the car from it,
    /// heading, curvature at the car, curvature 10 m ahead), the conventions of FrameLanes. The
    /// centreline is concentric with the line, half a width to its inside (left line) or
    /// outside: curvature kappa / (1 +- kappa w / 2).
    pub fn centreline(&self, width_m: f64) -> (f64, f64, f64, f64) {
        let (o, h, k0) = self.centre_at(width_m, self.y_m, self.slope, self.curvature_0);
        (o, h, k0, self.centre_curvature(width_m, self.curvature_10))
    }

    /// The centreline where the line is seen nearest (LaneNear, from this line and the width).
    pub fn centreline_near(&self, width_m: f64) -> LaneNear {
        let (offset_m, heading_rad, curvature) =
            self.centre_at(width_m, self.near_y_m, self.near_slope, self.near_curvature);
        LaneNear {
            d_m: self.near_m,
            offset_m,
            heading_rad,
            curvature,
        }
    }

    fn sign(&self) -> f64 {
        match self.side {
            LineSide::Left => 1.0,
            LineSide::Right => -1.0,
        }
    }

    fn centre_curvature(&self, width_m: f64, k: f64) -> f64 {
        k / (1.0 + self.sign() * k * 0.5 * width_m)
    }

    /// (offset, heading, curvature) of the centreline from the line's y, slope and curvature.
    fn centre_at(&self, width_m: f64, y: f64, slope: f64, k: f64) -> (f64, f64, f64) {
        // Half a width along the normal moves y by h / cos(theta).
        let y_c = y - self.sign() * 0.5 * width_m * (1.0 + slope * slope).sqrt();
        (-y_c, -slope.atan(), self.centre_curvature(width_m, k))
    }
}

/// The lane where the camera sees it nearest, `d_m` ahead of the car's reference point, as
/// measured there: before the fit is extrapolated back to the car. The camera shows nothing of
/// the first metres ahead of the car, and every extrapolation back assumes the road's shape
/// continues there: a few metres before a corner, where the road under the car is straight and
/// only the arc is in view, the arc extrapolated back reads the heading wrong by the arc's
/// curvature times the distance (0.23 rad 4 m before a 17 m arc). An estimator that knows the
/// curvature under the car (`LaneKalman`) reads the state at the car from this instead.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LaneNear {
    /// Distance ahead of the car's reference point, m (0: not read; the state at the car only).
    pub d_m: f64,
    /// Lateral position of the car's forward axis from the lane centre there, m, positive left:
    /// e + psi d - kappa d^2 / 2 for a car at offset e and heading psi on a road of curvature
    /// kappa.
    pub offset_m: f64,
    /// Heading of the car relative to the lane there, rad: psi - kappa d.
    pub heading_rad: f64,
    /// The lane's curvature there, 1/m.
    pub curvature: f64,
}

/// The result of one frame, before averaging.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameLanes {
    /// Both ego-lane lines were found (the fields below are set only then).
    pub valid: bool,
    /// Only one was: that line, for an estimator that knows the lane's width.
    pub single: Option<SingleLine>,
    pub left: Line,
    pub right: Line,
    pub clusters: u32,
    /// Offset of the car from the lane centre, metres, positive left.
    pub offset_m: f64,
    pub curvature_0: f64,
    pub curvature_10: f64,
    /// Curvature at the far end both lines reach (at most LaneParams::x_max_m), 1/m; 0 when they
    /// end within 10 m of the car. Where a corner shows first: for the curve-speed limit, not
    /// filtered (the fit's least-constrained point).
    pub curvature_far: f64,
    /// How far ahead of the car that is, m.
    pub far_m: f64,
    /// Heading of the car relative to the lane lines, rad, positive counter-clockwise.
    pub heading_lines_rad: f64,
    pub lane_width_m: f64,
    /// The same read where the lines are seen nearest (see LaneNear).
    pub near: LaneNear,
    /// Stage timings, milliseconds.
    pub cluster_ms: f64,
    pub fit_ms: f64,
}

impl FrameLanes {
    /// Both lines were found and every quantity read from them is finite: the frame's lane, as
    /// the estimators take it.
    pub fn has_lane(&self) -> bool {
        self.valid
            && self.offset_m.is_finite()
            && self.heading_lines_rad.is_finite()
            && self.curvature_0.is_finite()
            && self.curvature_10.is_finite()
    }

    /// Ego-lane lines the frame gave: 2 (a lane), 1 (one line alone, `single`) or 0
    /// (`/perception/lanes`' `lines`).
    pub fn lines(&self) -> u32 {
        if self.has_lane() {
            2
        } else {
            u32::from(self.single.is_some())
        }
    }
}

/// The fixed part of the post-processing for one camera: the BEV coordinates of every mask pixel.
#[derive(Debug, Clone)]
pub struct LaneGeometry {
    pub camera: Camera,
    pub params: LaneParams,
    /// Per mask pixel, its BEV point, or NaN outside the used range.
    bev: Vec<[f32; 2]>,
    /// The car's reference point (base_link origin) in BEV coordinates.
    pub car_x: f64,
    pub car_y: f64,
    /// Image size of the camera before scaling to the mask (the frames' expected size).
    pub camera_source_size: (u32, u32),
}

impl LaneGeometry {
    /// `camera` is the camera of the original frames; it is scaled to the 228 x 228 mask.
    pub fn new(camera: &Camera, params: LaneParams) -> LaneGeometry {
        let s = INPUT_SIZE as u32;
        let cam = camera.scaled(s, s);
        let mut bev = vec![[f32::NAN; 2]; INPUT_SIZE * INPUT_SIZE];
        for v in 0..INPUT_SIZE {
            for u in 0..INPUT_SIZE {
                if let Some((x, y)) = cam.image_to_ground(u as f64, v as f64) {
                    if x >= params.x_min_m && x <= params.x_max_m && y.abs() <= params.y_max_m {
                        bev[v * INPUT_SIZE + u] = [x as f32, y as f32];
                    }
                }
            }
        }
        let (car_x, car_y) = (-cam.t.x, -cam.t.y);
        LaneGeometry {
            camera: cam,
            params,
            bev,
            car_x,
            car_y,
            camera_source_size: (camera.intrinsics.width, camera.intrinsics.height),
        }
    }

    /// Whether a mask pixel sees the road within the used BEV range.
    pub fn in_range(&self, pixel: usize) -> bool {
        !self.bev[pixel][0].is_nan()
    }

    pub fn bev(&self, pixel: usize) -> Option<(f64, f64)> {
        let [x, y] = self.bev[pixel];
        (!x.is_nan()).then_some((x as f64, y as f64))
    }
}

/// Per-cluster running sums of its BEV points.
#[derive(Debug, Clone, Copy, Default)]
struct ClusterStats {
    n: usize,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
    /// Sums over u = x^2 + y^2 (the circle term of the concentric-arc model).
    su: f64,
    sxu: f64,
    syu: f64,
    suu: f64,
    x_min: f64,
    x_max: f64,
    /// 0 unassigned, 1 left, 2 right.
    side: u8,
    /// Lateral position extrapolated to x = 0 along an arc concentric with the road
    /// (`seed_intercepts`).
    y0: f64,
}

/// Scratch buffers of the post-processing (one per worker thread; nothing is allocated per frame
/// once they have grown to the largest mask seen).
#[derive(Debug, Clone)]
pub struct LaneScratch {
    dbscan: Dbscan,
    fg: Vec<u32>,
    stats: Vec<ClusterStats>,
    /// (cluster, x, y) of every clustered pixel in the BEV range.
    pts: Vec<(u32, f64, f64)>,
    resid: Vec<f64>,
}

impl LaneScratch {
    pub fn new(params: &LaneParams) -> LaneScratch {
        LaneScratch {
            dbscan: Dbscan::new(INPUT_SIZE, INPUT_SIZE, params.dbscan),
            fg: Vec::new(),
            stats: Vec::new(),
            pts: Vec::new(),
            resid: Vec::new(),
        }
    }
}

/// Post-processes one frame's lane logits (228 x 228) thresholded at `threshold`.
pub fn process_logits(
    geom: &LaneGeometry,
    s: &mut LaneScratch,
    logits: &[f32],
    threshold: f32,
) -> FrameLanes {
    s.fg.clear();
    // Only pixels inside the BEV range are clustered: near the horizon the two lines converge,
    // and a blobby mask there joins them into one cluster.
    s.fg.extend(
        logits
            .iter()
            .enumerate()
            .filter(|(i, &l)| l > threshold && geom.in_range(*i))
            .map(|(i, _)| i as u32),
    );
    process_fg(geom, s)
}

/// Post-processes a binary mask (228 x 228, nonzero = lane).
pub fn process_mask(geom: &LaneGeometry, s: &mut LaneScratch, mask: &[u8]) -> FrameLanes {
    s.fg.clear();
    s.fg.extend(
        mask.iter()
            .enumerate()
            .filter(|(i, &m)| m != 0 && geom.in_range(*i))
            .map(|(i, _)| i as u32),
    );
    process_fg(geom, s)
}

fn process_fg(geom: &LaneGeometry, s: &mut LaneScratch) -> FrameLanes {
    let p = &geom.params;
    let t0 = Instant::now();
    let n_clusters = s.dbscan.run(&s.fg);
    s.stats.clear();
    s.stats.resize(
        n_clusters,
        ClusterStats {
            x_min: f64::INFINITY,
            x_max: f64::NEG_INFINITY,
            ..Default::default()
        },
    );
    s.pts.clear();
    for &i in &s.fg {
        let l = s.dbscan.label(i);
        if l == NOISE {
            continue;
        }
        if let Some((x, y)) = geom.bev(i as usize) {
            let c = &mut s.stats[l as usize];
            c.n += 1;
            c.sx += x;
            c.sy += y;
            c.sxx += x * x;
            c.sxy += x * y;
            let u = x * x + y * y;
            c.su += u;
            c.sxu += x * u;
            c.syu += y * u;
            c.suu += u * u;
            c.x_min = c.x_min.min(x);
            c.x_max = c.x_max.max(x);
            s.pts.push((l as u32, x, y));
        }
    }
    s.dbscan.clear(&s.fg);
    let mut out = FrameLanes {
        clusters: n_clusters as u32,
        ..Default::default()
    };
    for c in s.stats.iter_mut() {
        if c.n < p.min_cluster_pixels {
            c.n = 0;
        }
    }
    seed_intercepts(&mut s.stats, p);
    // Seeds: the nearest line on either side among the clusters that start close to the car.
    let mut left: Option<usize> = None;
    let mut right: Option<usize> = None;
    for (k, c) in s.stats.iter().enumerate() {
        if c.n == 0 || c.x_min > p.near_m {
            continue;
        }
        if c.y0 > 0.0 {
            if left.is_none_or(|l| c.y0 < s.stats[l].y0) {
                left = Some(k);
            }
        } else if right.is_none_or(|r| c.y0 > s.stats[r].y0) {
            right = Some(k);
        }
    }
    out.cluster_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    match (left, right) {
        (Some(l), Some(r)) => {
            if !two_lines(geom, s, l, r, &mut out) {
                // No lane from the two: the line with more pixels alone (the other seed is often
                // the inner line's last dash at the edge of the view, or a misread).
                for c in s.stats.iter_mut() {
                    c.side = 0;
                }
                let (one, side) = if s.stats[l].n >= s.stats[r].n {
                    (l, 1)
                } else {
                    (r, 2)
                };
                out.single = single_line(geom, s, one, side);
            }
        }
        (Some(one), None) => out.single = single_line(geom, s, one, 1),
        (None, Some(one)) => out.single = single_line(geom, s, one, 2),
        (None, None) => {}
    }
    out.fit_ms = t1.elapsed().as_secs_f64() * 1e3;
    out
}

/// Each cluster's lateral position at x = 0, by which the ego-lane lines are seeded and dashes
/// joined. A straight-line extrapolation fails in tight bends: through a camera at the car, a
/// 20 m curve's outer line is seen from 3 m to 19 m and its straight fit meets x = 0 two metres
/// outside the line; the inner line's last few metres in view, steep, extrapolate to the wrong
/// side of the car. The lines of a road are concentric arcs, so the arc's bend is taken from the
/// longest near cluster (the circle term `a` of the model of `fit_parallel`) and every cluster is
/// extrapolated along an arc with that bend. On a straight road `a` is ~0 and this is the straight
/// extrapolation.
fn seed_intercepts(stats: &mut [ClusterStats], p: &LaneParams) {
    // Shorter clusters leave the bend to the ridge; the reference must show some of it.
    const MIN_SPAN_M: f64 = 5.0;
    let reference = stats
        .iter()
        .filter(|c| c.n > 0 && c.x_min <= p.near_m && c.x_max - c.x_min >= MIN_SPAN_M)
        .max_by_key(|c| c.n);
    let a = reference.map_or(0.0, |c| {
        // y = F + D x + a u, least squares (normalised by n, ridged like fit_parallel).
        let n = c.n as f64;
        let m = Matrix3::new(
            1.0,
            c.sx / n,
            c.su / n,
            c.sx / n,
            c.sxx / n + p.ridge,
            c.sxu / n,
            c.su / n,
            c.sxu / n,
            c.suu / n + p.ridge * 1e2,
        );
        let b = Vector3::new(c.sy / n, c.sxy / n, c.syu / n);
        m.cholesky().map_or(0.0, |ch| ch.solve(&b)[2])
    });
    for c in stats.iter_mut().filter(|c| c.n > 0) {
        // z = y - a u = F + D x along the cluster: a straight-line fit of z.
        let n = c.n as f64;
        let (mx, mz) = (c.sx / n, (c.sy - a * c.su) / n);
        let var = c.sxx / n - mx * mx;
        let d = if c.x_max - c.x_min > 1.5 && var > 1e-9 {
            ((c.sxy - a * c.sxu) / n - mx * mz) / var
        } else {
            0.0
        };
        let f = mz - d * mx;
        // a y^2 - y + F = 0 at x = 0, the root near the car (stable as a -> 0); a cluster whose
        // arc never reaches x = 0 keeps its straight intercept.
        let disc = 1.0 - 4.0 * a * f;
        c.y0 = if disc >= 0.0 {
            2.0 * f / (1.0 + disc.sqrt())
        } else {
            f
        };
    }
}

/// The two ego-lane lines seeded by clusters `l` and `r`, fitted jointly into `out`; false when
/// they do not make a lane.
fn two_lines(geom: &LaneGeometry, s: &mut LaneScratch, l: usize, r: usize, out: &mut FrameLanes) -> bool {
    let p = &geom.params;
    let (yl, yr) = (s.stats[l].y0, s.stats[r].y0);
    for c in s.stats.iter_mut() {
        if c.n == 0 || c.x_min > p.near_m {
            continue;
        }
        if (c.y0 - yl).abs() < p.join_m {
            c.side = 1;
        } else if (c.y0 - yr).abs() < p.join_m {
            c.side = 2;
        }
    }
    let Some(fit) = fit_parallel(&s.pts, &s.stats, p.ridge, f64::INFINITY, true) else {
        return false;
    };
    let fit = attach_clusters(s, p, fit, &[1, 2], true);
    let (xc, yc) = (geom.car_x, geom.car_y);
    // Roads change curvature (TORCS tracks are straights and arcs), and one shape fitted to 30 m
    // of road is a compromise across the change. The state at the car (offset, heading,
    // curvature) is therefore read from a second fit of the near points only, when there are
    // enough of them on both sides; the curvature 10 m ahead from the fit of all points.
    let near = fit_parallel(&s.pts, &s.stats, p.ridge, p.near_fit_m, true)
        .filter(|f| {
            f.n[0] >= p.min_cluster_pixels as u32
                && f.n[1] >= p.min_cluster_pixels as u32
                && f.x_max[0].min(f.x_max[1]) - f.x_min[0].max(f.x_min[1]) > 3.0
        })
        .unwrap_or(fit);
    let (Some((yl, dl, kl)), Some((yr, dr, kr))) = (near.eval(1, xc), near.eval(2, xc)) else {
        return false;
    };
    if yl - yr <= 0.5 {
        // The two "lines" crossed: not a lane.
        return false;
    }
    let (Some((_, _, kl10)), Some((_, _, kr10))) = (fit.eval(1, xc + 10.0), fit.eval(2, xc + 10.0)) else {
        return false;
    };
    out.valid = true;
    out.left = fit.line(1);
    out.right = fit.line(2);
    out.offset_m = yc - 0.5 * (yl + yr);
    let slope = 0.5 * (dl + dr);
    out.heading_lines_rad = -slope.atan();
    out.lane_width_m = (yl - yr) * slope.atan().cos();
    // The centreline's curvature is the mean of the inner and outer line's (to second order).
    out.curvature_0 = 0.5 * (kl + kr);
    out.curvature_10 = 0.5 * (kl10 + kr10);
    // Where the lines are seen nearest: either line, the shape being shared.
    let x_near = near.x_min[0].min(near.x_min[1]).max(xc);
    if let (Some((yl, dl, kl)), Some((yr, dr, kr))) = (near.eval(1, x_near), near.eval(2, x_near)) {
        out.near = LaneNear {
            d_m: x_near - xc,
            offset_m: yc - 0.5 * (yl + yr),
            heading_rad: -(0.5 * (dl + dr)).atan(),
            curvature: 0.5 * (kl + kr),
        };
    }
    let x_far = fit.x_max[0].min(fit.x_max[1]).min(p.x_max_m);
    out.far_m = x_far - xc;
    out.curvature_far = match (fit.eval(1, x_far), fit.eval(2, x_far)) {
        (Some((_, _, a)), Some((_, _, b))) if x_far > xc + 10.0 => 0.5 * (a + b),
        _ => 0.0,
    };
    true
}

/// The fit of the one line seeded by cluster `seed` on `side` (1 left, 2 right), read at the car.
fn single_line(geom: &LaneGeometry, s: &mut LaneScratch, seed: usize, side: u8) -> Option<SingleLine> {
    let p = &geom.params;
    let y0 = s.stats[seed].y0;
    for c in s.stats.iter_mut() {
        if c.n != 0 && c.x_min <= p.near_m && (c.y0 - y0).abs() < p.join_m {
            c.side = side;
        }
    }
    let fit = fit_parallel(&s.pts, &s.stats, p.ridge, f64::INFINITY, false)?;
    let fit = attach_clusters(s, p, fit, &[side], false);
    let i = (side - 1) as usize;
    // One line alone fixes its shape with nothing to check it against: ask for a line seen over
    // some metres, with enough pixels.
    if fit.n[i] < 4 * p.min_cluster_pixels as u32 || fit.x_max[i] - fit.x_min[i] < 4.0 {
        return None;
    }
    let near = fit_parallel(&s.pts, &s.stats, p.ridge, p.near_fit_m, false)
        .filter(|f| f.n[i] >= 4 * p.min_cluster_pixels as u32 && f.x_max[i] - f.x_min[i] > 3.0)
        .unwrap_or(fit);
    let (xc, yc) = (geom.car_x, geom.car_y);
    let (y, slope, curvature_0) = near.eval(side, xc)?;
    let (_, _, curvature_10) = fit.eval(side, xc + 10.0)?;
    let x_near = near.x_min[i].max(xc);
    let (near_y, near_slope, near_curvature) = near.eval(side, x_near)?;
    Some(SingleLine {
        side: if side == 1 {
            LineSide::Left
        } else {
            LineSide::Right
        },
        line: fit.line(side),
        y_m: y - yc,
        slope,
        curvature_0,
        curvature_10,
        near_m: x_near - xc,
        near_y_m: near_y - yc,
        near_slope,
        near_curvature,
    })
}

/// Clusters not yet assigned (far dashes, the far part of a curve) join the line of `sides` they
/// follow, nearest first, refitting after each: a fit extrapolated far beyond its points is poor,
/// so the tolerance grows with the square of the extrapolation distance.
fn attach_clusters(
    s: &mut LaneScratch,
    p: &LaneParams,
    mut fit: ParallelFit,
    sides: &[u8],
    need_both: bool,
) -> ParallelFit {
    loop {
        let mut best: Option<(usize, u8)> = None;
        for k in 0..s.stats.len() {
            let c = s.stats[k];
            if c.n == 0 || c.side != 0 || best.is_some_and(|b| s.stats[b.0].x_min <= c.x_min) {
                continue;
            }
            for &side in sides {
                s.resid.clear();
                s.resid.extend(
                    s.pts
                        .iter()
                        .filter(|q| q.0 as usize == k)
                        .map(|&(_, x, y)| (y - fit.y(side, x)).abs()),
                );
                if s.resid.is_empty() {
                    break;
                }
                let m = s.resid.len() / 2;
                let med = *s.resid.select_nth_unstable_by(m, |a, b| a.total_cmp(b)).1;
                let dx = (c.x_min - fit.x_max[(side - 1) as usize]).max(0.0);
                if med < p.attach_m + 0.01 * dx * dx {
                    best = Some((k, side));
                    break;
                }
            }
        }
        let Some((k, side)) = best else { break };
        s.stats[k].side = side;
        match fit_parallel(&s.pts, &s.stats, p.ridge, f64::INFINITY, need_both) {
            Some(f) => fit = f,
            None => break,
        }
    }
    fit
}

/// The two ego-lane lines, fitted jointly by least squares with the same shape ("parallel"):
///
///   y = F_side + D x + a (x^2 + y^2) + e x^3
///
/// With a = 0 this is the paper's quadratic plus a cubic term (curvature changing along the road,
/// which the curvature 10 m ahead needs); the y^2 term makes the lines concentric circular arcs
/// when e = 0. Without it, a quadratic in x fitted to 20 m of a 30 m-radius bend misses by
/// 0.7 m at the far end, which moves the extrapolated offset at the car by half a metre. The model
/// stays linear in its unknowns (y on the right-hand side is data), so it is one 5 x 5 solve.
#[derive(Debug, Clone, Copy)]
struct ParallelFit {
    f: [f64; 2],
    d: f64,
    a: f64,
    e: f64,
    n: [u32; 2],
    x_min: [f64; 2],
    x_max: [f64; 2],
}

impl ParallelFit {
    /// Lateral position, slope and curvature of a line at x (None beyond the arc's extent).
    fn eval(&self, side: u8, x: f64) -> Option<(f64, f64, f64)> {
        let (a, d, e) = (self.a, self.d, self.e);
        let c = self.f[(side - 1) as usize] + d * x + a * x * x + e * x * x * x;
        // a y^2 - y + c = 0, the root near the car in the form that is stable as a -> 0.
        let disc = 1.0 - 4.0 * a * c;
        if disc < 0.0 {
            return None;
        }
        let y = 2.0 * c / (1.0 + disc.sqrt());
        // Implicit curve G = a(x^2+y^2) + D x + e x^3 - y + F = 0.
        let gx = 2.0 * a * x + d + 3.0 * e * x * x;
        let gy = 2.0 * a * y - 1.0;
        let (gxx, gyy) = (2.0 * a + 6.0 * e * x, 2.0 * a);
        let slope = -gx / gy;
        let k = (gy * gy * gxx + gx * gx * gyy) / (gx * gx + gy * gy).powf(1.5);
        Some((y, slope, k))
    }

    /// The line as the quadratic of vpd.LanePolynomial: its Taylor expansion at x = 0.
    fn line(&self, side: u8) -> Line {
        let i = (side - 1) as usize;
        let (y, s, k) = self.eval(side, 0.0).unwrap_or((self.f[i], self.d, 0.0));
        Line {
            c0: y,
            c1: s,
            c2: 0.5 * k * (1.0 + s * s).powf(1.5),
            points: self.n[i],
            x_min: self.x_min[i],
            x_max: self.x_max[i],
        }
    }

    fn y(&self, side: u8, x: f64) -> f64 {
        self.eval(side, x).map_or(f64::INFINITY, |v| v.0)
    }
}

/// Least squares over the points of the clusters assigned to a side; normal equations of the five
/// unknowns (F_left, F_right, D, a, e), accumulated without storing the design matrix.
fn fit_parallel(
    pts: &[(u32, f64, f64)],
    stats: &[ClusterStats],
    ridge: f64,
    x_lim: f64,
    need_both: bool,
) -> Option<ParallelFit> {
    let mut m = Matrix5::<f64>::zeros();
    let mut b = Vector5::<f64>::zeros();
    let mut n = [0u32; 2];
    let mut x_min = [f64::INFINITY; 2];
    let mut x_max = [f64::NEG_INFINITY; 2];
    for &(k, x, _) in pts {
        let side = stats[k as usize].side;
        if side == 0 || stats[k as usize].n == 0 || x > x_lim {
            continue;
        }
        let i = (side - 1) as usize;
        n[i] += 1;
        x_min[i] = x_min[i].min(x);
        x_max[i] = x_max[i].max(x);
    }
    // Three points a side, or on one side at least for a single-line fit.
    let (left_ok, right_ok) = (n[0] >= 3, n[1] >= 3);
    if !(if need_both {
        left_ok && right_ok
    } else {
        left_ok || right_ok
    }) {
        return None;
    }
    // Every pixel weighs the same (normalised so that the ridge below means the same for any
    // count): the concentric-arc model gives the inner and the outer line their own curvature, so
    // a line seen over a longer range may dominate the shape without biasing the centreline's.
    let w = 1.0 / (n[0] + n[1]) as f64;
    for &(k, x, y) in pts {
        let side = stats[k as usize].side;
        if side == 0 || stats[k as usize].n == 0 || x > x_lim {
            continue;
        }
        let (l, r) = if side == 1 { (1.0, 0.0) } else { (0.0, 1.0) };
        let row = Vector5::new(l, r, x, x * x + y * y, x * x * x);
        m += row * row.transpose() * w;
        b += row * (y * w);
    }
    // A ridge, scaled to each column's typical size (x ~ 10 m), keeps the shape terms from
    // diverging when the points span a short range; the cubic gets more (it is the least
    // determined and the least needed).
    m[(2, 2)] += ridge;
    m[(3, 3)] += ridge * 1e2;
    m[(4, 4)] += ridge * 1e9;
    // A side without points (a single-line fit) has no row: pin its offset to 0.
    for i in 0..2 {
        if n[i] == 0 {
            m[(i, i)] += 1.0;
        }
    }
    let c = m.cholesky()?.solve(&b);
    Some(ParallelFit {
        f: [c[0], c[1]],
        d: c[2],
        a: c[3],
        e: c[4],
        n,
        x_min,
        x_max,
    })
}

/// The 8-frame average of offset and curvatures over the last valid frames, in frame order.
#[derive(Debug, Clone)]
pub struct LaneAverager {
    len: usize,
    ring: Vec<[f64; 3]>,
    next: usize,
}

impl LaneAverager {
    pub fn new(len: usize) -> LaneAverager {
        LaneAverager {
            len: len.max(1),
            ring: Vec::with_capacity(len.max(1)),
            next: 0,
        }
    }

    /// Adds a frame (ignored when invalid) and returns the average [offset, curvature_0,
    /// curvature_10] of the last `len` valid frames, or None before the first valid one.
    pub fn push(&mut self, f: &FrameLanes) -> Option<[f64; 3]> {
        if f.valid {
            let v = [f.offset_m, f.curvature_0, f.curvature_10];
            if self.ring.len() < self.len {
                self.ring.push(v);
            } else {
                self.ring[self.next] = v;
            }
            self.next = (self.next + 1) % self.len;
        }
        if self.ring.is_empty() {
            return None;
        }
        let n = self.ring.len() as f64;
        let mut m = [0.0; 3];
        for v in &self.ring {
            for j in 0..3 {
                m[j] += v[j] / n;
            }
        }
        Some(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::{render_mask, Road};

    /// The road's true mask through `default_front`, vpd-sim's camera.
    fn run(road: &Road) -> FrameLanes {
        let geom = LaneGeometry::new(&Camera::default_front(), LaneParams::default());
        let mut mask = vec![0u8; INPUT_SIZE * INPUT_SIZE];
        render_mask(&geom.camera, road, &mut mask);
        let mut s = LaneScratch::new(&geom.params);
        process_mask(&geom, &mut s, &mask)
    }

    /// Through vpd-sim's own camera a perfect mask of a 20 m left curve with the car centred
    /// shows the inner line only 7-9 m ahead (52 pixels, steep), and the outer line from 3 m to
    /// 19 m. Seeded by straight-line intercepts at the car, the inner line read -0.2 m (the
    /// wrong side) and the outer -4.2 m for -2.0: no lane. Seeded along arcs concentric with the
    /// outer line (`seed_intercepts`) the lane is found.
    #[test]
    fn a_20_m_curve_through_the_sim_camera() {
        let road = Road {
            curvature: 0.05,
            ..Default::default()
        };
        let f = run(&road);
        assert!(f.valid && f.offset_m.abs() < 0.05, "{f:?}");
    }

    #[test]
    fn tight_bends_through_the_sim_camera() {
        // Through vpd-sim's camera (at the car, 1.3 m high: the near metres of a bend's inner line
        // are out of view), bends to 14 m radius with the car off centre: two lines with the
        // offset, heading and curvature of the road, or in the tightest, the outer line alone.
        // Seeded by straight-line intercepts, 5 of these 27 gave no lane at all.
        for k in [0.0, 0.02, -0.02, 0.033, -0.033, 0.05, -0.05, 0.06, 0.07] {
            for off in [-0.4, 0.0, 0.4] {
                let road = Road {
                    offset_m: off,
                    curvature: k,
                    ..Default::default()
                };
                let f = run(&road);
                let (o, h, k0) = match f.single {
                    Some(one) if k > 0.05 => {
                        assert_eq!(one.side, LineSide::Right, "the outer line {road:?} {f:?}");
                        let (o, h, k0, _) = one.centreline(road.lane_width_m);
                        (o, h, k0)
                    }
                    _ => {
                        assert!(f.valid, "{road:?} {f:?}");
                        (f.offset_m, f.heading_lines_rad, f.curvature_0)
                    }
                };
                assert!((o - off).abs() < 0.05, "offset {road:?} {f:?}");
                assert!(h.abs() < 0.012, "heading {road:?} {f:?}");
                assert!((k0 - k).abs() < 0.007, "curvature {road:?} {f:?}");
            }
        }
    }

    #[test]
    fn curvature_formula() {
        // y = x^2 / (2R) has curvature 1/R at its vertex.
        assert!((curvature(0.0, 1.0 / 200.0, 0.0) - 0.01).abs() < 1e-12);
        assert!(curvature(1.0, 0.01, 0.0) < 0.02);
    }

    #[test]
    fn straight_centred() {
        let f = run(&Road::default());
        assert!(f.valid, "{f:?}");
        assert!(f.offset_m.abs() < 0.05, "{f:?}");
        assert!(
            f.curvature_0.abs() < 0.002 && f.curvature_10.abs() < 0.002,
            "{f:?}"
        );
        assert!((f.lane_width_m - 4.0).abs() < 0.1, "{f:?}");
        assert!(f.heading_lines_rad.abs() < 0.01, "{f:?}");
    }

    #[test]
    fn recovers_offset_heading_curvature() {
        for &(off, hd, k) in &[
            (0.5, 0.0, 0.0),
            (-0.7, 0.02, 0.01),
            (0.3, -0.03, -0.033),
            (0.0, 0.0, 0.05),
            (-0.4, 0.01, -0.05),
        ] {
            let road = Road {
                offset_m: off,
                heading_rad: hd,
                curvature: k,
                ..Default::default()
            };
            let f = run(&road);
            eprintln!(
                "{off} {hd} {k}: offset {:.3} k0 {:.4} k10 {:.4} heading {:.4} width {:.2}",
                f.offset_m, f.curvature_0, f.curvature_10, f.heading_lines_rad, f.lane_width_m
            );
            assert!(f.valid, "{road:?} {f:?}");
            assert!((f.offset_m - off).abs() < 0.05, "offset {road:?} {f:?}");
            assert!((f.curvature_0 - k).abs() < 0.002, "curvature {road:?} {f:?}");
            assert!((f.curvature_10 - k).abs() < 0.002, "curvature_10 {road:?} {f:?}");
            assert!((f.heading_lines_rad - hd).abs() < 0.01, "heading {road:?} {f:?}");
        }
    }

    #[test]
    fn one_line_gives_the_centreline_with_the_width() {
        let geom = LaneGeometry::new(&Camera::default_front(), LaneParams::default());
        let mut s = LaneScratch::new(&geom.params);
        let mut mask = vec![0u8; INPUT_SIZE * INPUT_SIZE];
        // A tight bend's outer line alone (the inner one out of view), and gentler cases. Solid
        // lines, as the model paints a dashed one (one 3 m dash alone is too short to read).
        for &(off, hd, k, left) in &[
            (0.0, 0.0, 0.0, true),
            (0.3, 0.02, 0.0, false),
            (-0.4, -0.01, -0.05, true),
            (0.2, 0.05, 0.05, false),
            (0.5, 0.1, -0.05, true),
        ] {
            let road = Road {
                offset_m: off,
                heading_rad: hd,
                curvature: k,
                dashed_left: false,
                ..Default::default()
            };
            mask.fill(0);
            crate::render::render_line(&geom.camera, &road, left, &mut mask);
            let f = process_mask(&geom, &mut s, &mask);
            assert!(!f.valid, "{road:?} {f:?}");
            let one = f.single.unwrap_or_else(|| panic!("no line: {road:?} {f:?}"));
            assert_eq!(one.side == LineSide::Left, left, "{road:?} {one:?}");
            let (o, h, k0, k10) = one.centreline(road.lane_width_m);
            eprintln!("{off} {hd} {k} {left}: offset {o:.3} heading {h:.4} k0 {k0:.4} k10 {k10:.4}");
            assert!((o - off).abs() < 0.1, "offset {road:?} {one:?}");
            assert!((h - hd).abs() < 0.015, "heading {road:?} {one:?}");
            assert!((k0 - k).abs() < 0.004, "curvature {road:?} {one:?}");
            assert!((k10 - k).abs() < 0.004, "curvature_10 {road:?} {one:?}");
        }
    }

    #[test]
    fn one_line_is_invalid() {
        let geom = LaneGeometry::new(&Camera::default_front(), LaneParams::default());
        let mut mask = vec![0u8; INPUT_SIZE * INPUT_SIZE];
        render_mask(&geom.camera, &Road::default(), &mut mask);
        // Erase the right half of the image (the right line).
        for row in mask.chunks_mut(INPUT_SIZE) {
            row[114..].fill(0);
        }
        let mut s = LaneScratch::new(&geom.params);
        assert!(!process_mask(&geom, &mut s, &mask).valid);
        assert!(!process_mask(&geom, &mut s, &vec![0u8; INPUT_SIZE * INPUT_SIZE]).valid);
    }

    #[test]
    fn average_of_last_eight_valid() {
        let mut a = LaneAverager::new(8);
        assert!(a.push(&FrameLanes::default()).is_none());
        for i in 0..10 {
            let f = FrameLanes {
                valid: true,
                offset_m: i as f64,
                ..Default::default()
            };
            let m = a.push(&f).unwrap();
            let lo = (i as f64 - 7.0).max(0.0);
            assert!((m[0] - (lo + i as f64) / 2.0).abs() < 1e-12);
        }
        // Invalid frames leave the average unchanged.
        assert!((a.push(&FrameLanes::default()).unwrap()[0] - 5.5).abs() < 1e-12);
    }
}
