//! The scanline renderer: TORCS-like RGB frames and the ground-truth ego-lane mask.
//!
//! Each image row below the horizon is a line on the ground. On a grid of knots (every
//! [`KNOT_STEP`] pixels along each row) the ground point is projected onto the centreline by
//! Newton steps warm-started from the neighbouring knot; pixels interpolate (s, n) between knots.
//! The grid's differences give each pixel's footprint on the road, and every edge (markings,
//! asphalt, shoulder, shadows, dashes) is filtered analytically over it: anti-aliasing without
//! supersampling. The lead car is drawn as shaded boxes, edge pixels 4x4 supersampled.
//! Everything is a pure function of the scene and the style: the same seed gives the same bytes.

use crate::camera::Camera;
use crate::rng::{mix, Rng};
use crate::track::{Pose2, Track};

/// Horizontal knot spacing, pixels.
pub const KNOT_STEP: usize = 8;
/// Ground beyond this distance (m) is drawn as haze.
const FAR: f64 = 400.0;
/// Lane-mask lines are labelled to this distance (m).
pub const MASK_RANGE: f64 = 80.0;
/// Half-width of a labelled line in the mask: the painted half-width plus this margin (m).
pub const MASK_MARGIN: f64 = 0.04;

/// Colours, lighting and texture of a scene, drawn from a seed.
#[derive(Debug, Clone, Copy)]
pub struct Style {
    pub sky_top: [f32; 3],
    pub sky_horizon: [f32; 3],
    pub haze: [f32; 3],
    pub asphalt: [f32; 3],
    pub shoulder: [f32; 3],
    pub offroad: [f32; 3],
    pub trees: [f32; 3],
    pub paint: [f32; 3],
    pub car: [f32; 3],
    pub light: f32,
    pub shadow_darkness: f32,
    /// Probability that a 40 m block of road has a shadow band.
    pub shadow_prob: f32,
    /// Direction towards the sun in world axes (unit).
    pub sun: [f64; 3],
    pub texture_seed: u64,
    tree_phase: [f64; 4],
}

impl Style {
    pub fn from_seed(seed: u64) -> Self {
        let mut r = Rng::new(seed ^ 0x5354_594c_45);
        let mut u = |a: f64, b: f64| r.uniform(a, b) as f32;
        let light = u(0.8, 1.15);
        let sand = u(0.0, 1.0) < 0.3;
        let offroad = if sand { [u(0.62, 0.72), u(0.55, 0.62), u(0.38, 0.45)] } else { [u(0.22, 0.3), u(0.38, 0.48), u(0.14, 0.2)] };
        let g = u(0.33, 0.45);
        let car_palette = [[0.75, 0.1, 0.08], [0.1, 0.25, 0.7], [0.85, 0.75, 0.1], [0.85, 0.85, 0.85], [0.1, 0.5, 0.2]];
        let ci = (u(0.0, 4.999)) as usize;
        let az = u(0.0, 6.283) as f64;
        let el = u(0.35, 1.1) as f64;
        Style {
            sky_top: [u(0.25, 0.35), u(0.42, 0.55), u(0.75, 0.9)],
            sky_horizon: [u(0.7, 0.8), u(0.78, 0.86), u(0.85, 0.95)],
            haze: [0.62, 0.66, 0.7],
            asphalt: [g, g, g * u(0.98, 1.06)],
            shoulder: [u(0.55, 0.65), u(0.5, 0.57), u(0.4, 0.46)],
            offroad,
            trees: [u(0.08, 0.14), u(0.2, 0.3), u(0.08, 0.13)],
            paint: [0.92, 0.92, 0.9],
            car: car_palette[ci],
            light,
            shadow_darkness: u(0.35, 0.6),
            shadow_prob: u(0.2, 0.5),
            sun: [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()],
            texture_seed: r.next_u64(),
            tree_phase: [r.uniform(0.0, 6.3), r.uniform(0.0, 6.3), r.uniform(0.0, 6.3), r.uniform(0.0, 6.3)],
        }
    }
}

/// A car body drawn in the scene: position on the ground and heading.
#[derive(Debug, Clone, Copy)]
pub struct CarPose {
    pub pose: Pose2,
    pub length: f64,
    pub width: f64,
}

/// What the renderer draws: the camera's car and the lead car, if any.
#[derive(Debug, Clone, Copy)]
pub struct Scene {
    pub ego: Pose2,
    /// Arc length of the ego car (a hint for the projection).
    pub ego_s: f64,
    /// Lateral positions of the two ego-lane lines (left, right) for the mask.
    pub ego_lines: (f64, f64),
    pub lead: Option<CarPose>,
}

/// Reusable buffers: render many frames without allocating.
#[derive(Debug, Clone, Default)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// RGB, row-major, 3 bytes a pixel.
    pub rgb: Vec<u8>,
    /// mono8 ego-lane mask: 255 on line pixels.
    pub mask: Vec<u8>,
    /// Ground-truth box of the lead car (x, y, w, h) in top-left-origin pixels.
    pub lead_box: Option<[f64; 4]>,
    grid: Vec<Knot>,
    car_cov: Vec<f32>,
}

#[derive(Debug, Clone, Copy, Default)]
struct Knot {
    s: f64,
    n: f64,
    /// Forward distance of the row's ground line, m (0 above the horizon).
    x: f64,
}

impl Frame {
    pub fn new(width: u32, height: u32) -> Self {
        let mut f = Frame::default();
        f.resize(width, height);
        f
    }
    fn resize(&mut self, width: u32, height: u32) {
        if self.width == width && self.height == height && !self.rgb.is_empty() {
            return;
        }
        self.width = width;
        self.height = height;
        let n = width as usize * height as usize;
        self.rgb = vec![0; 3 * n];
        self.mask = vec![0; n];
        self.car_cov = vec![0.0; n];
        self.grid = vec![Knot::default(); knots(width as usize) * height as usize];
    }
}

#[inline]
fn knots(w: usize) -> usize {
    (w - 1).div_ceil(KNOT_STEP) + 1
}

#[inline]
fn knot_u(k: usize, w: usize) -> usize {
    (k * KNOT_STEP).min(w - 1)
}

/// Fraction of the interval [c - w/2, c + w/2] inside [a, b].
#[inline]
fn cover(c: f64, w: f64, a: f64, b: f64) -> f64 {
    let lo = (c - 0.5 * w).max(a);
    let hi = (c + 0.5 * w).min(b);
    ((hi - lo) / w).clamp(0.0, 1.0)
}

/// Fraction of [c - w/2, c + w/2] inside the periodic on-intervals [kP, kP + on).
#[inline]
fn cover_periodic(c: f64, w: f64, on: f64, period: f64) -> f64 {
    let f = |x: f64| {
        let k = (x / period).floor();
        k * on + (x - k * period).min(on)
    };
    ((f(c + 0.5 * w) - f(c - 0.5 * w)) / w).clamp(0.0, 1.0)
}

#[inline]
fn hash2(i: i64, j: i64, seed: u64) -> f32 {
    let h = mix((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F) ^ seed);
    (h >> 40) as f32 * (2.0 / (1u64 << 24) as f32) - 1.0
}

/// Bilinear value noise in [-1, 1] with cells of `cell` metres.
#[inline]
fn noise(s: f64, n: f64, cell: f64, seed: u64) -> f32 {
    let x = s / cell;
    let y = n / cell;
    let xi = x.floor();
    let yi = y.floor();
    let fx = (x - xi) as f32;
    let fy = (y - yi) as f32;
    let (i, j) = (xi as i64, yi as i64);
    let a = hash2(i, j, seed);
    let b = hash2(i + 1, j, seed);
    let c = hash2(i, j + 1, seed);
    let d = hash2(i + 1, j + 1, seed);
    let top = a + (b - a) * fx;
    let bot = c + (d - c) * fx;
    top + (bot - top) * fy
}

#[inline]
fn mixc(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

#[inline]
fn scale(a: [f32; 3], k: f32) -> [f32; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

#[inline]
fn to_u8(c: f32) -> u8 {
    // Display gamma is left to the viewer (TORCS writes linear framebuffer values too).
    (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// The renderer: a track, a camera and a style.
#[derive(Debug, Clone)]
pub struct Renderer<'a> {
    pub track: &'a Track,
    pub camera: Camera,
    pub style: Style,
}

impl<'a> Renderer<'a> {
    pub fn new(track: &'a Track, camera: Camera, style: Style) -> Self {
        Renderer { track, camera, style }
    }

    /// Renders `scene` into `frame` (RGB, lane mask and the lead-car box).
    pub fn render(&self, scene: &Scene, frame: &mut Frame) {
        let cam = &self.camera;
        frame.resize(cam.width, cam.height);
        let (w, h) = (cam.width as usize, cam.height as usize);
        let nk = knots(w);
        let (sp, cp) = scene.ego.heading.sin_cos();
        let vh = cam.horizon_v();
        let first_row = (vh.floor().max(-1.0) + 1.0).max(0.0) as usize;
        // Knot grid: rows near to far, each row from its middle outwards, so that every Newton
        // start is close and a far off-road corner cannot pull the chain off the road.
        let mid = nk / 2;
        let mut hint_row = scene.ego_s;
        for v in (first_row..h).rev() {
            let mut hint = hint_row;
            for k in (0..=mid).rev().chain(mid + 1..nk) {
                if k == mid + 1 {
                    hint = frame.grid[v * nk + mid].s;
                }
                let u = knot_u(k, w);
                let knot = match cam.ground_point(u as f64, v as f64) {
                    Some((x, y)) if x < FAR => {
                        let wx = scene.ego.x + x * cp - y * sp;
                        let wy = scene.ego.y + x * sp + y * cp;
                        let (s, n) = self.track.project_near(wx, wy, hint);
                        hint = s;
                        Knot { s, n, x }
                    }
                    _ => Knot { s: hint, n: 1e3, x: 0.0 },
                };
                frame.grid[v * nk + k] = knot;
            }
            hint_row = frame.grid[v * nk + mid].s;
        }

        let st = &self.style;
        let lay = &self.track.layout;
        let asphalt_edge = lay.half_width() + 0.5 * lay.marking_width + lay.asphalt_margin;
        let shoulder_edge = asphalt_edge + lay.shoulder_width;
        let mw = lay.marking_width;
        let hw = lay.half_width();
        let inner: Vec<f64> = (1..lay.lanes).map(|i| -hw + i as f64 * lay.lane_width).collect();
        let tseed = st.texture_seed;
        let sun_k = st.light;
        let (l_line, r_line) = scene.ego_lines;
        let mask_half = 0.5 * mw + MASK_MARGIN;
        let lead_shadow = scene.lead.map(|c| {
            let (s, n) = self.track.project_near(c.pose.x, c.pose.y, scene.ego_s + 10.0);
            (s, n, 0.5 * c.length + 0.3, 0.5 * c.width + 0.2)
        });

        for v in 0..h {
            let row = &mut frame.rgb[v * w * 3..(v + 1) * w * 3];
            let mrow = &mut frame.mask[v * w..(v + 1) * w];
            mrow.fill(0);
            // Fraction of the pixel row below the horizon.
            let ground_frac = ((v as f64 + 0.5 - vh).clamp(0.0, 1.0)) as f32;
            // Sky colour by elevation.
            let el = (cam.pitch + ((cam.cy - v as f64) / cam.fy).atan()).max(0.0);
            let tsky = ((el / 0.6).min(1.0)) as f32;
            let sky = scale(mixc(st.sky_horizon, st.sky_top, tsky.sqrt()), sun_k.min(1.05));
            if ground_frac <= 0.0 || v < first_row {
                for u in 0..w {
                    let c = self.sky_pixel(scene, u, v, vh, sky, 0.0);
                    row[3 * u] = to_u8(c[0]);
                    row[3 * u + 1] = to_u8(c[1]);
                    row[3 * u + 2] = to_u8(c[2]);
                }
                continue;
            }
            let g0 = v * nk;
            let up = if v > first_row { v - 1 } else { v };
            let dn = if v + 1 < h { v + 1 } else { v };
            let rows_apart = (dn - up).max(1) as f64;
            let xrow = frame.grid[g0].x;
            let haze = (1.0 - (-xrow / 350.0).exp()) as f32;
            for k in 0..nk - 1 {
                let ua = knot_u(k, w);
                let ub = knot_u(k + 1, w);
                let a = frame.grid[g0 + k];
                let b = frame.grid[g0 + k + 1];
                let span = (ub - ua) as f64;
                let dsu = (b.s - a.s) / span;
                let dnu = (b.n - a.n) / span;
                let au = frame.grid[up * nk + k];
                let ad = frame.grid[dn * nk + k];
                let (dsv, dnv) = if au.x > 0.0 && ad.x > 0.0 {
                    ((ad.s - au.s) / rows_apart, (ad.n - au.n) / rows_apart)
                } else {
                    (0.0, 0.0)
                };
                let ws = (dsu.abs() + dsv.abs()).max(1e-3);
                let wn = (dnu.abs() + dnv.abs()).max(1e-3);
                let tex_att = (0.35 / ws.max(wn)).min(1.0) as f32;
                let last = if k + 1 == nk - 1 { ub + 1 } else { ub };
                for u in ua..last {
                    let f = (u - ua) as f64;
                    let s = a.s + dsu * f;
                    let n = a.n + dnu * f;
                    if a.x <= 0.0 || b.x <= 0.0 || a.n.abs() > 900.0 || b.n.abs() > 900.0 {
                        let c = self.sky_pixel(scene, u, v, vh, sky, ground_frac);
                        let c = mixc(c, st.haze, ground_frac);
                        row[3 * u] = to_u8(c[0]);
                        row[3 * u + 1] = to_u8(c[1]);
                        row[3 * u + 2] = to_u8(c[2]);
                        continue;
                    }
                    let an = n.abs();
                    // Surface bands across the road.
                    let c_asph = cover(n, wn, -asphalt_edge, asphalt_edge) as f32;
                    let c_sh = cover(n, wn, -shoulder_edge, shoulder_edge) as f32 - c_asph;
                    let c_off = 1.0 - c_asph - c_sh;
                    let mut col = [0.0f32; 3];
                    if c_asph > 0.0 {
                        let t = noise(s, n, 0.35, tseed) * 0.07 * tex_att + noise(s, n, 2.3, tseed ^ 1) * 0.05;
                        let mut asph = scale(st.asphalt, 1.0 + t);
                        // Painted lines.
                        let mut paint = cover(n, wn, hw - 0.5 * mw, hw + 0.5 * mw) + cover(n, wn, -hw - 0.5 * mw, -hw + 0.5 * mw);
                        if an < hw {
                            for &m in &inner {
                                let cn = cover(n, wn, m - 0.5 * mw, m + 0.5 * mw);
                                if cn > 0.0 {
                                    paint += cn * cover_periodic(s, ws, lay.dash_length, lay.dash_period);
                                }
                            }
                        }
                        if paint > 0.0 {
                            let wear = 1.0 + 0.06 * noise(s, n, 0.5, tseed ^ 2);
                            asph = mixc(asph, scale(st.paint, wear), (paint as f32).min(1.0));
                        }
                        col = mixc(col, asph, 1.0).map(|x| x * c_asph);
                    }
                    if c_sh > 0.0 {
                        let t = noise(s, n, 0.3, tseed ^ 3) * 0.1 * tex_att;
                        let sh = scale(st.shoulder, 1.0 + t);
                        for i in 0..3 {
                            col[i] += sh[i] * c_sh;
                        }
                    }
                    if c_off > 0.0 {
                        let t = noise(s, n, 0.6, tseed ^ 4) * 0.12 * tex_att + noise(s, n, 5.0, tseed ^ 5) * 0.1;
                        let off = scale(st.offroad, 1.0 + t);
                        for i in 0..3 {
                            col[i] += off[i] * c_off;
                        }
                    }
                    // Shadow bands across the road, world-anchored.
                    let sh = self.shadow(s, n, ws, wn);
                    let mut light = sun_k * (1.0 - st.shadow_darkness * sh);
                    if let Some((ls, ln, hl, hwid)) = lead_shadow {
                        let cs = cover(s, ws, ls - hl, ls + hl);
                        if cs > 0.0 {
                            light *= 1.0 - 0.55 * (cs * cover(n, wn, ln - hwid, ln + hwid)) as f32;
                        }
                    }
                    let mut c = scale(col, light);
                    c = mixc(c, st.haze, haze);
                    if ground_frac < 1.0 {
                        let skyc = self.sky_pixel(scene, u, v, vh, sky, ground_frac);
                        c = mixc(skyc, c, ground_frac);
                    }
                    row[3 * u] = to_u8(c[0]);
                    row[3 * u + 1] = to_u8(c[1]);
                    row[3 * u + 2] = to_u8(c[2]);
                    if xrow < MASK_RANGE && ((n - l_line).abs() <= mask_half || (n - r_line).abs() <= mask_half) {
                        mrow[u] = 255;
                    }
                }
            }
        }
        frame.lead_box = None;
        if let Some(car) = scene.lead {
            self.draw_car(scene, &car, frame);
        }
    }

    /// Sky and treeline for pixel (u, v), with `ground` of the pixel below the horizon.
    #[inline]
    fn sky_pixel(&self, scene: &Scene, u: usize, v: usize, vh: f64, sky: [f32; 3], ground: f32) -> [f32; 3] {
        let cam = &self.camera;
        let st = &self.style;
        let a = (u as f64 - cam.cx) / cam.fx;
        let az = scene.ego.heading - a.atan();
        let p = &st.tree_phase;
        let e = 0.02
            + 0.012 * (3.0 * az + p[0]).sin()
            + 0.008 * (7.0 * az + p[1]).sin()
            + 0.005 * (19.0 * az + p[2]).sin()
            + 0.003 * (53.0 * az + p[3]).sin();
        let vt = cam.cy - cam.fy * (cam.pitch + e).tan();
        let top = v as f64 - 0.5;
        let bottom = (v as f64 + 0.5).min(vh);
        let ct = ((bottom - top.max(vt)).clamp(0.0, 1.0)) as f32;
        let ct = ct.min(1.0 - ground);
        let shade = 0.85 + 0.15 * (37.0 * az + p[1]).sin() as f32;
        let trees = scale(st.trees, st.light * shade);
        let mut c = mixc(sky, trees, ct / (1.0 - ground).max(1e-3));
        c = mixc(c, st.haze, 0.25 * ct);
        c
    }

    /// Shadow coverage in [0, 1] at (s, n) over a footprint (ws, wn).
    #[inline]
    fn shadow(&self, s: f64, n: f64, ws: f64, wn: f64) -> f32 {
        const BLOCK: f64 = 40.0;
        let seed = self.style.texture_seed ^ 0x5348_4144;
        let blk = (s / BLOCK).floor() as i64;
        let mut total = 0.0f32;
        for b in [blk - 1, blk, blk + 1] {
            let h = mix((b as u64) ^ seed);
            if ((h & 0xffff) as f32 / 65536.0) >= self.style.shadow_prob {
                continue;
            }
            let start = b as f64 * BLOCK + ((h >> 16) & 0xff) as f64 / 255.0 * 25.0;
            let width = 2.0 + ((h >> 24) & 0xff) as f64 / 255.0 * 10.0;
            let tilt = ((h >> 32) & 0xff) as f64 / 255.0 - 0.5;
            let sp = s + tilt * n;
            let cs = cover(sp, ws, start, start + width);
            if cs <= 0.0 {
                continue;
            }
            // Some shadows reach only part of the way across.
            let side = (h >> 40) & 3;
            let edge = ((h >> 44) & 0xff) as f64 / 255.0 * 8.0 - 4.0;
            let cn = match side {
                0 => cover(n, wn, edge, 1e4),
                1 => cover(n, wn, -1e4, edge),
                _ => 1.0,
            };
            total += (cs * cn) as f32;
        }
        total.min(1.0)
    }

    fn draw_car(&self, scene: &Scene, car: &CarPose, frame: &mut Frame) {
        let cam = &self.camera;
        let st = &self.style;
        let (w, h) = (cam.width as usize, cam.height as usize);
        // Car pose in base_link.
        let (sp, cp) = scene.ego.heading.sin_cos();
        let dx = car.pose.x - scene.ego.x;
        let dy = car.pose.y - scene.ego.y;
        let bx = dx * cp + dy * sp;
        let by = -dx * sp + dy * cp;
        let rel = car.pose.heading - scene.ego.heading;
        let (rs, rc) = rel.sin_cos();
        let (l2, w2) = (0.5 * car.length, 0.5 * car.width);
        // Boxes (x0, x1, half width, z0, z1, colour, is glass), in the car's frame.
        let dark = [0.05f32, 0.05, 0.06];
        let glass = [0.12f32, 0.16, 0.2];
        let boxes: [(f64, f64, f64, f64, f64, [f32; 3], bool); 3] = [
            (-l2 + 0.25, l2 - 0.25, w2 - 0.08, 0.0, 0.35, dark, false),
            (-l2, l2, w2, 0.3, 0.95, st.car, false),
            (-l2 * 0.45 - 0.3, l2 * 0.45 - 0.3, w2 - 0.15, 0.95, 1.42, glass, true),
        ];
        let to_cam = |x: f64, y: f64, z: f64| {
            let px = bx + x * rc - y * rs;
            let py = by + x * rs + y * rc;
            cam.project(px, py, z)
        };
        // The whole car must be in front of the camera.
        let mut bbox = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for &(x0, x1, hy, z0, z1, _, _) in &boxes {
            for x in [x0, x1] {
                for y in [-hy, hy] {
                    for z in [z0, z1] {
                        let (u, v, d) = to_cam(x, y, z);
                        if d < 0.5 {
                            return;
                        }
                        bbox = [bbox[0].min(u), bbox[1].min(v), bbox[2].max(u), bbox[3].max(v)];
                    }
                }
            }
        }
        if bbox[2] < -0.5 || bbox[0] > w as f64 - 0.5 || bbox[3] < -0.5 || bbox[1] > h as f64 - 0.5 {
            return;
        }
        // Camera position in the car's frame (for back-face culling).
        let cxw = cam.mount_x - bx;
        let cyw = -by;
        let ccx = cxw * rc + cyw * rs;
        let ccy = -cxw * rs + cyw * rc;
        let ccz = cam.mount_height;
        // Sun in the car's frame.
        let sun = st.sun;
        let sh = car.pose.heading;
        let (ss, sc) = sh.sin_cos();
        let sun_c = [sun[0] * sc + sun[1] * ss, -sun[0] * ss + sun[1] * sc, sun[2]];
        for &(x0, x1, hy, z0, z1, colour, glassy) in &boxes {
            // Faces: (normal, 4 corners).
            let faces: [([f64; 3], [[f64; 3]; 4]); 5] = [
                ([-1.0, 0.0, 0.0], [[x0, -hy, z0], [x0, hy, z0], [x0, hy, z1], [x0, -hy, z1]]),
                ([1.0, 0.0, 0.0], [[x1, -hy, z0], [x1, hy, z0], [x1, hy, z1], [x1, -hy, z1]]),
                ([0.0, 1.0, 0.0], [[x0, hy, z0], [x1, hy, z0], [x1, hy, z1], [x0, hy, z1]]),
                ([0.0, -1.0, 0.0], [[x0, -hy, z0], [x1, -hy, z0], [x1, -hy, z1], [x0, -hy, z1]]),
                ([0.0, 0.0, 1.0], [[x0, -hy, z1], [x1, -hy, z1], [x1, hy, z1], [x0, hy, z1]]),
            ];
            for (nrm, q) in faces {
                let c = [
                    0.25 * (q[0][0] + q[1][0] + q[2][0] + q[3][0]),
                    0.25 * (q[0][1] + q[1][1] + q[2][1] + q[3][1]),
                    0.25 * (q[0][2] + q[1][2] + q[2][2] + q[3][2]),
                ];
                let view = [ccx - c[0], ccy - c[1], ccz - c[2]];
                if nrm[0] * view[0] + nrm[1] * view[1] + nrm[2] * view[2] <= 0.0 {
                    continue;
                }
                let lam = (nrm[0] * sun_c[0] + nrm[1] * sun_c[1] + nrm[2] * sun_c[2]).max(0.0) as f32;
                let k = st.light * (0.45 + 0.55 * lam) * if glassy && nrm[2] < 0.5 { 1.0 } else { 1.0 };
                let face_col = if glassy && nrm[2] > 0.5 { st.car } else { colour };
                let pts: [(f64, f64); 4] = std::array::from_fn(|i| {
                    let (u, v, _) = to_cam(q[i][0], q[i][1], q[i][2]);
                    (u, v)
                });
                fill_quad(frame, w, h, &pts, scale(face_col, k));
                // Tail lights on the body's rear face.
                if nrm[0] < -0.5 && colour == st.car && !glassy {
                    for side in [-1.0, 1.0] {
                        let (ya, yb) = (side * (hy - 0.1), side * (hy - 0.45));
                        let lq = [[x0, ya, 0.7], [x0, yb, 0.7], [x0, yb, 0.85], [x0, ya, 0.85]];
                        let lp: [(f64, f64); 4] = std::array::from_fn(|i| {
                            let (u, v, _) = to_cam(lq[i][0], lq[i][1], lq[i][2]);
                            (u, v)
                        });
                        fill_quad(frame, w, h, &lp, [0.8 * st.light, 0.05, 0.05]);
                    }
                }
            }
        }
        // Lines hidden by the car are not labelled.
        let (x0, y0) = (bbox[0].floor().max(0.0) as usize, bbox[1].floor().max(0.0) as usize);
        let (x1, y1) = ((bbox[2].ceil() as usize).min(w - 1), (bbox[3].ceil() as usize).min(h - 1));
        for v in y0..=y1 {
            for u in x0..=x1 {
                let i = v * w + u;
                if frame.car_cov[i] > 0.5 {
                    frame.mask[i] = 0;
                }
                frame.car_cov[i] = 0.0;
            }
        }
        // Box in top-left-origin pixels, clipped to the image.
        let bx0 = (bbox[0] + 0.5).clamp(0.0, w as f64);
        let by0 = (bbox[1] + 0.5).clamp(0.0, h as f64);
        let bx1 = (bbox[2] + 0.5).clamp(0.0, w as f64);
        let by1 = (bbox[3] + 0.5).clamp(0.0, h as f64);
        if bx1 - bx0 >= 1.0 && by1 - by0 >= 1.0 {
            frame.lead_box = Some([bx0, by0, bx1 - bx0, by1 - by0]);
        }
    }
}

/// Fills a convex quad (K pixel coordinates) with colour, anti-aliased: pixels near an edge
/// are 4x4 supersampled. Records coverage in `frame.car_cov`.
fn fill_quad(frame: &mut Frame, w: usize, h: usize, p: &[(f64, f64); 4], col: [f32; 3]) {
    // Orientation so that inside is positive for every edge.
    let area: f64 = (0..4).map(|i| {
        let (a, b) = (p[i], p[(i + 1) % 4]);
        a.0 * b.1 - b.0 * a.1
    }).sum();
    if area.abs() < 1e-6 {
        return;
    }
    let sgn = area.signum();
    let mut edges = [(0.0f64, 0.0f64, 0.0f64); 4];
    for i in 0..4 {
        let (a, b) = (p[i], p[(i + 1) % 4]);
        let (ex, ey) = (b.0 - a.0, b.1 - a.1);
        let len = (ex * ex + ey * ey).sqrt().max(1e-9);
        // Signed distance of (u, v) to the edge, positive inside.
        let nx = -ey / len * sgn;
        let ny = ex / len * sgn;
        edges[i] = (nx, ny, -(nx * a.0 + ny * a.1));
    }
    let umin = p.iter().map(|q| q.0).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
    let vmin = p.iter().map(|q| q.1).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
    let umax = p.iter().map(|q| q.0).fold(f64::NEG_INFINITY, f64::max).ceil().min(w as f64 - 1.0);
    let vmax = p.iter().map(|q| q.1).fold(f64::NEG_INFINITY, f64::max).ceil().min(h as f64 - 1.0);
    if umax < 0.0 || vmax < 0.0 {
        return;
    }
    let (umax, vmax) = (umax as usize, vmax as usize);
    for v in vmin..=vmax {
        for u in umin..=umax {
            let (fu, fv) = (u as f64, v as f64);
            let mut dmin = f64::INFINITY;
            for e in &edges {
                dmin = dmin.min(e.0 * fu + e.1 * fv + e.2);
            }
            let cov = if dmin >= 0.71 {
                1.0
            } else if dmin <= -0.71 {
                continue;
            } else {
                let mut n = 0;
                for sy in 0..4 {
                    for sx in 0..4 {
                        let qu = fu - 0.375 + 0.25 * sx as f64;
                        let qv = fv - 0.375 + 0.25 * sy as f64;
                        if edges.iter().all(|e| e.0 * qu + e.1 * qv + e.2 >= 0.0) {
                            n += 1;
                        }
                    }
                }
                n as f32 / 16.0
            };
            if cov <= 0.0 {
                continue;
            }
            let i = v * w + u;
            let px = &mut frame.rgb[3 * i..3 * i + 3];
            for c in 0..3 {
                let old = px[c] as f32 / 255.0;
                px[c] = to_u8(old + (col[c] - old) * cov);
            }
            frame.car_cov[i] = (frame.car_cov[i] + cov).min(1.0);
        }
    }
}
