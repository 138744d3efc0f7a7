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
use rayon::prelude::*;
use std::sync::Arc;

/// Horizontal knot spacing, pixels.
pub const KNOT_STEP: usize = 8;
/// Ground beyond this distance (m) is drawn as haze.
const FAR: f64 = 400.0;
/// Rows a rayon task shades (228-row frames: about 28 tasks, enough to balance two cores, few
/// enough that scheduling costs nothing next to a row's 228 pixels).
const ROWS_PER_TASK: usize = 8;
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
    /// Probability that a 25 m block of road has a shadow band.
    pub shadow_prob: f32,
    /// Direction towards the sun in world axes (unit).
    pub sun: [f64; 3],
    pub texture_seed: u64,
    tree_phase: [f64; 4],
}

impl Style {
    pub fn from_seed(seed: u64) -> Self {
        let mut r = Rng::new(seed ^ 0x0053_5459_4c45);
        let mut u = |a: f64, b: f64| r.uniform(a, b) as f32;
        let light = u(0.8, 1.15);
        let sand = u(0.0, 1.0) < 0.3;
        let offroad = if sand {
            [u(0.62, 0.72), u(0.55, 0.62), u(0.38, 0.45)]
        } else {
            [u(0.22, 0.3), u(0.38, 0.48), u(0.14, 0.2)]
        };
        let g = u(0.33, 0.45);
        let car_palette = [
            [0.75, 0.1, 0.08],
            [0.1, 0.25, 0.7],
            [0.85, 0.75, 0.1],
            [0.85, 0.85, 0.85],
            [0.1, 0.5, 0.2],
        ];
        let ci = (u(0.0, 4.999)) as usize;
        let az = u(0.0, std::f64::consts::TAU) as f64;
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
            shadow_darkness: u(0.3, 0.5),
            shadow_prob: u(0.25, 0.6),
            sun: [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()],
            texture_seed: r.next_u64(),
            tree_phase: std::array::from_fn(|_| r.uniform(0.0, std::f64::consts::TAU)),
        }
    }
}

/// One box of the car model: x range, half width, z range, colour, glass.
type CarBox = (f64, f64, f64, f64, f64, [f32; 3], bool);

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
    /// Per column: row of the treeline's top and its shade.
    tree_top: Vec<f64>,
    tree_shade: Vec<f32>,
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
        self.tree_top = vec![0.0; width as usize];
        self.tree_shade = vec![0.0; width as usize];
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

/// [`cover`] with the reciprocal of `w` given (the inner loop's filters share one width).
#[inline(always)]
fn cover_i(c: f64, w: f64, inv_w: f64, a: f64, b: f64) -> f64 {
    let lo = (c - 0.5 * w).max(a);
    let hi = (c + 0.5 * w).min(b);
    ((hi - lo) * inv_w).clamp(0.0, 1.0)
}

/// Fraction of [c - w/2, c + w/2] inside the periodic on-intervals [kP, kP + on).
#[inline]
fn cover_periodic(c: f64, w: f64, on: f64, period: f64) -> f64 {
    let f = |x: f64| {
        let k = ffloor(x / period);
        k * on + (x - k * period).min(on)
    };
    ((f(c + 0.5 * w) - f(c - 0.5 * w)) / w).clamp(0.0, 1.0)
}

#[inline]
fn hash2(i: i64, j: i64, seed: u64) -> f32 {
    let h = mix((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed);
    (h >> 40) as f32 * (2.0 / (1u64 << 24) as f32) - 1.0
}

/// floor without a libm call (the release profile targets baseline x86-64, which has no
/// rounding instruction).
#[inline(always)]
fn ffloor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

const TEX: usize = 256;

/// A tileable table of value noise, looked up bilinearly: world-anchored texture without
/// hashing per pixel.
#[derive(Debug)]
struct NoiseTex(Vec<f32>);

impl NoiseTex {
    fn new(seed: u64) -> Self {
        let mut v = Vec::with_capacity(TEX * TEX);
        for j in 0..TEX as i64 {
            for i in 0..TEX as i64 {
                v.push(hash2(i, j, seed));
            }
        }
        NoiseTex(v)
    }
    /// Value noise in [-1, 1] at (s, n) with cells of `cell` metres; `layer` decorrelates uses.
    #[inline(always)]
    fn at(&self, s: f64, n: f64, inv_cell: f64, layer: u32) -> f32 {
        let x = s * inv_cell + 61.7 * layer as f64;
        let y = n * inv_cell + 23.3 * layer as f64;
        let xi = ffloor(x);
        let yi = ffloor(y);
        let fx = (x - xi) as f32;
        let fy = (y - yi) as f32;
        let i = (xi as i64 as usize) & (TEX - 1);
        let j = (yi as i64 as usize) & (TEX - 1);
        let i1 = (i + 1) & (TEX - 1);
        let j1 = (j + 1) & (TEX - 1);
        let t = &self.0;
        let a = t[j * TEX + i];
        let b = t[j * TEX + i1];
        let c = t[j1 * TEX + i];
        let d = t[j1 * TEX + i1];
        let top = a + (b - a) * fx;
        let bot = c + (d - c) * fx;
        top + (bot - top) * fy
    }
}

/// A shadow band across the road in one 25 m block (None: no shadow there).
#[derive(Debug, Clone, Copy)]
struct ShadowBand {
    start: f64,
    width: f64,
    tilt: f64,
    side: u8,
    edge: f64,
}

const SHADOW_BLOCK: f64 = 25.0;

#[inline]
fn mixc(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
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

/// The renderer: a track, a camera, a style and the tables built from them. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Renderer {
    pub track: Arc<Track>,
    pub camera: Camera,
    pub style: Style,
    tex: Arc<NoiseTex>,
    shadows: Arc<Vec<Option<ShadowBand>>>,
    inv_blocks: f64,
}

impl Renderer {
    pub fn new(track: Arc<Track>, camera: Camera, style: Style) -> Self {
        let tex = Arc::new(NoiseTex::new(style.texture_seed));
        let nb = ((track.length() / SHADOW_BLOCK).ceil() as usize).max(1);
        let seed = style.texture_seed ^ 0x5348_4144;
        let shadows = (0..nb as u64)
            .map(|b| {
                let h = mix(b ^ seed);
                if ((h & 0xffff) as f32 / 65536.0) >= style.shadow_prob {
                    return None;
                }
                Some(ShadowBand {
                    start: ((h >> 16) & 0xff) as f64 / 255.0 * 14.0,
                    width: 1.5 + ((h >> 24) & 0xff) as f64 / 255.0 * 7.5,
                    tilt: ((h >> 32) & 0xff) as f64 / 255.0 - 0.5,
                    side: ((h >> 40) & 3) as u8,
                    edge: ((h >> 44) & 0xff) as f64 / 255.0 * 8.0 - 4.0,
                })
            })
            .collect();
        Renderer {
            track,
            camera,
            style,
            tex,
            shadows: Arc::new(shadows),
            inv_blocks: 1.0 / nb as f64,
        }
    }

    /// Renders `scene` into `frame` (RGB, lane mask and the lead-car box).
    pub fn render(&self, scene: &Scene, frame: &mut Frame) {
        let cam = &self.camera;
        frame.resize(cam.intrinsics.width, cam.intrinsics.height);
        let (w, h) = (cam.intrinsics.width as usize, cam.intrinsics.height as usize);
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
                    _ => Knot {
                        s: hint,
                        n: 1e3,
                        x: 0.0,
                    },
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
        // Inner (dashed) markings, without allocating: at most 8 lanes.
        let mut inner_buf = [0.0f64; 7];
        let n_inner = (lay.lanes.clamp(1, 8) - 1) as usize;
        for (i, m) in inner_buf.iter_mut().enumerate().take(n_inner) {
            *m = -hw + (i + 1) as f64 * lay.lane_width;
        }
        let inner = &inner_buf[..n_inner];
        let tex = &*self.tex;
        let sun_k = st.light;
        let (l_line, r_line) = scene.ego_lines;
        let mask_half = 0.5 * mw + MASK_MARGIN;
        let lead_shadow = scene.lead.map(|c| {
            let (s, n) = self.track.project_near(c.pose.x, c.pose.y, scene.ego_s + 10.0);
            (s, n, 0.5 * c.length + 0.3, 0.5 * c.width + 0.2)
        });

        self.treeline(scene, frame);
        let tree_min = frame.tree_top.iter().copied().fold(f64::INFINITY, f64::min);
        // Rows shade independently once the knot grid is laid: in parallel, a few rows a task.
        let (grid, tree_top, tree_shade) = (&frame.grid, &frame.tree_top, &frame.tree_shade);
        let shade_row = |v: usize, row: &mut [u8], mrow: &mut [u8]| {
            mrow.fill(0);
            // Fraction of the pixel row below the horizon.
            let ground_frac = ((v as f64 + 0.5 - vh).clamp(0.0, 1.0)) as f32;
            // Sky colour by elevation.
            let el = (cam.pitch + ((cam.intrinsics.cy - v as f64) / cam.intrinsics.fy).atan()).max(0.0);
            let tsky = ((el / 0.6).min(1.0)) as f32;
            let sky = scale(mixc(st.sky_horizon, st.sky_top, tsky.sqrt()), sun_k.min(1.05));
            if ground_frac <= 0.0 || v < first_row {
                if (v as f64 + 0.5) <= tree_min {
                    // Clear sky across the whole row: one colour.
                    let px = [to_u8(sky[0]), to_u8(sky[1]), to_u8(sky[2])];
                    for p in row.chunks_exact_mut(3) {
                        p.copy_from_slice(&px);
                    }
                    return;
                }
                for u in 0..w {
                    let c = self.sky_pixel(tree_top[u], tree_shade[u], v, vh, sky, 0.0);
                    row[3 * u] = to_u8(c[0]);
                    row[3 * u + 1] = to_u8(c[1]);
                    row[3 * u + 2] = to_u8(c[2]);
                }
                return;
            }
            let g0 = v * nk;
            let up = if v > first_row { v - 1 } else { v };
            let dn = if v + 1 < h { v + 1 } else { v };
            let rows_apart = (dn - up).max(1) as f64;
            let xrow = grid[g0].x;
            let haze = (1.0 - (-xrow / 350.0).exp()) as f32;
            for k in 0..nk - 1 {
                let ua = knot_u(k, w);
                let ub = knot_u(k + 1, w);
                let a = grid[g0 + k];
                let b = grid[g0 + k + 1];
                let span = (ub - ua) as f64;
                let dsu = (b.s - a.s) / span;
                let dnu = (b.n - a.n) / span;
                let au = grid[up * nk + k];
                let ad = grid[dn * nk + k];
                let (dsv, dnv) = if au.x > 0.0 && ad.x > 0.0 {
                    ((ad.s - au.s) / rows_apart, (ad.n - au.n) / rows_apart)
                } else {
                    (0.0, 0.0)
                };
                let ws = (dsu.abs() + dsv.abs()).max(1e-3);
                let wn = (dnu.abs() + dnv.abs()).max(1e-3);
                let tex_att = (0.35 / ws.max(wn)).min(1.0) as f32;
                let fine_att = (0.09 / ws.max(wn)).min(1.0) as f32;
                // The car's shadow is a rectangle: filter it over the row's footprint only.
                let wn_row = dnu.abs().max(1e-3);
                let inv_wn = 1.0 / wn;
                let inv_wsp = 1.0 / (ws + 0.6);
                // Shadow edges move with n by the band's tilt (|tilt| <= 0.5) and soften by 0.3 m.
                let reach = 0.5 * a.n.abs().max(b.n.abs()) + ws + 1.0;
                let shadow_here = a.x > 0.0
                    && b.x > 0.0
                    && a.n.abs() < 900.0
                    && b.n.abs() < 900.0
                    && self.shadow_near(a.s.min(b.s) - reach, a.s.max(b.s) + reach);
                let last = if k + 1 == nk - 1 { ub + 1 } else { ub };
                for u in ua..last {
                    let f = (u - ua) as f64;
                    let s = a.s + dsu * f;
                    let n = a.n + dnu * f;
                    if a.x <= 0.0 || b.x <= 0.0 || a.n.abs() > 900.0 || b.n.abs() > 900.0 {
                        let c = self.sky_pixel(tree_top[u], tree_shade[u], v, vh, sky, ground_frac);
                        let c = mixc(c, st.haze, ground_frac);
                        row[3 * u] = to_u8(c[0]);
                        row[3 * u + 1] = to_u8(c[1]);
                        row[3 * u + 2] = to_u8(c[2]);
                        continue;
                    }
                    let an = n.abs();
                    // Surface bands across the road (the common cases skip the filters).
                    let hf = 0.5 * wn;
                    let (c_asph, c_sh) = if an + hf <= asphalt_edge {
                        (1.0, 0.0)
                    } else if an - hf >= shoulder_edge {
                        (0.0, 0.0)
                    } else {
                        let a = cover_i(n, wn, inv_wn, -asphalt_edge, asphalt_edge) as f32;
                        (
                            a,
                            cover_i(n, wn, inv_wn, -shoulder_edge, shoulder_edge) as f32 - a,
                        )
                    };
                    let c_off = 1.0 - c_asph - c_sh;
                    let mut col = [0.0f32; 3];
                    if c_asph > 0.0 {
                        let t = tex.at(s, n, 1.0 / 0.09, 0) * 0.06 * fine_att
                            + tex.at(s, n, 1.0 / 0.35, 1) * 0.05 * tex_att
                            + tex.at(s, n, 1.0 / 2.3, 2) * 0.05;
                        let mut asph = scale(st.asphalt, 1.0 + t);
                        // Painted lines.
                        let reach = 0.5 * mw + hf;
                        let mut paint = 0.0;
                        if (an - hw).abs() < reach {
                            paint += cover_i(an, wn, inv_wn, hw - 0.5 * mw, hw + 0.5 * mw);
                        }
                        for &m in inner {
                            if (n - m).abs() < reach {
                                let cn = cover_i(n, wn, inv_wn, m - 0.5 * mw, m + 0.5 * mw);
                                paint += cn * cover_periodic(s, ws, lay.dash_length, lay.dash_period);
                            }
                        }
                        if paint > 0.0 {
                            let wear = 1.0 + 0.06 * tex.at(s, n, 1.0 / 0.5, 3);
                            asph = mixc(asph, scale(st.paint, wear), (paint as f32).min(1.0));
                        }
                        col = scale(asph, c_asph);
                    }
                    if c_sh > 0.0 {
                        let t = tex.at(s, n, 1.0 / 0.3, 4) * 0.1 * tex_att;
                        let sh = scale(st.shoulder, (1.0 + t) * c_sh);
                        for i in 0..3 {
                            col[i] += sh[i];
                        }
                    }
                    if c_off > 0.0 {
                        let t =
                            tex.at(s, n, 1.0 / 0.6, 5) * 0.12 * tex_att + tex.at(s, n, 1.0 / 5.0, 6) * 0.1;
                        let off = scale(st.offroad, (1.0 + t) * c_off);
                        for i in 0..3 {
                            col[i] += off[i];
                        }
                    }
                    // Shadow bands across the road, world-anchored.
                    let sh = if shadow_here {
                        self.shadow(s, n, ws, wn, inv_wsp, inv_wn)
                    } else {
                        0.0
                    };
                    let mut light = sun_k * (1.0 - st.shadow_darkness * sh);
                    if let Some((ls, ln, hl, hwid)) = lead_shadow {
                        let cs = cover(s, ws, ls - hl, ls + hl);
                        if cs > 0.0 {
                            light *= 1.0 - 0.55 * (cs * cover(n, wn_row, ln - hwid, ln + hwid)) as f32;
                        }
                    }
                    let mut c = scale(col, light);
                    if haze > 0.004 {
                        c = mixc(c, st.haze, haze);
                    }
                    if ground_frac < 1.0 {
                        let skyc = self.sky_pixel(tree_top[u], tree_shade[u], v, vh, sky, ground_frac);
                        c = mixc(skyc, c, ground_frac);
                    }
                    row[3 * u] = to_u8(c[0]);
                    row[3 * u + 1] = to_u8(c[1]);
                    row[3 * u + 2] = to_u8(c[2]);
                    if xrow < MASK_RANGE
                        && ((n - l_line).abs() <= mask_half || (n - r_line).abs() <= mask_half)
                    {
                        mrow[u] = 255;
                    }
                }
            }
        };
        frame
            .rgb
            .par_chunks_mut(w * 3)
            .zip(frame.mask.par_chunks_mut(w))
            .enumerate()
            .with_min_len(ROWS_PER_TASK)
            .for_each(|(v, (row, mrow))| shade_row(v, row, mrow));
        frame.lead_box = None;
        if let Some(car) = scene.lead {
            self.draw_car(scene, &car, frame);
        }
    }

    /// The treeline per column for this frame (azimuth-anchored, so it turns with the car).
    fn treeline(&self, scene: &Scene, frame: &mut Frame) {
        let cam = &self.camera;
        let p = &self.style.tree_phase;
        for u in 0..cam.intrinsics.width as usize {
            let a = (u as f64 - cam.intrinsics.cx) / cam.intrinsics.fx;
            let az = scene.ego.heading - a.atan();
            let e = 0.02
                + 0.012 * (3.0 * az + p[0]).sin()
                + 0.008 * (7.0 * az + p[1]).sin()
                + 0.005 * (19.0 * az + p[2]).sin()
                + 0.003 * (53.0 * az + p[3]).sin();
            frame.tree_top[u] = cam.intrinsics.cy - cam.intrinsics.fy * (cam.pitch + e).tan();
            frame.tree_shade[u] = 0.85 + 0.15 * (37.0 * az + p[1]).sin() as f32;
        }
    }

    /// Sky and treeline for pixel (u, v), with `ground` of the pixel below the horizon.
    #[inline]
    fn sky_pixel(
        &self,
        tree_top: f64,
        shade: f32,
        v: usize,
        vh: f64,
        sky: [f32; 3],
        ground: f32,
    ) -> [f32; 3] {
        let st = &self.style;
        let top = v as f64 - 0.5;
        let bottom = (v as f64 + 0.5).min(vh);
        let ct = ((bottom - top.max(tree_top)).clamp(0.0, 1.0)) as f32;
        if ct <= 0.0 {
            return sky;
        }
        let ct = ct.min(1.0 - ground);
        let trees = scale(st.trees, st.light * shade);
        let c = mixc(sky, trees, ct / (1.0 - ground).max(1e-3));
        mixc(c, st.haze, 0.25 * ct)
    }

    /// Shadow coverage in [0, 1] at (s, n) over a footprint (ws, wn).
    #[inline]
    fn shadow(&self, s: f64, n: f64, ws: f64, wn: f64, inv_wsp: f64, inv_wn: f64) -> f32 {
        let nb = self.shadows.len() as i64;
        let blk = ffloor(s * (1.0 / SHADOW_BLOCK)) as i64;
        // Block index modulo the table without an integer division.
        let base = blk - ffloor(blk as f64 * self.inv_blocks) as i64 * nb;
        let mut total = 0.0f32;
        for (b, i) in [(blk - 1, base - 1), (blk, base), (blk + 1, base + 1)] {
            let i = if i < 0 {
                i + nb
            } else if i >= nb {
                i - nb
            } else {
                i
            };
            let Some(band) = self.shadows[(i.clamp(0, nb - 1)) as usize] else {
                continue;
            };
            let start = b as f64 * SHADOW_BLOCK + band.start;
            let sp = s + band.tilt * n;
            // Soft edges: a penumbra of about half a metre.
            let cs = cover_i(sp, ws + 0.6, inv_wsp, start, start + band.width);
            if cs <= 0.0 {
                continue;
            }
            // Some shadows reach only part of the way across.
            let cn = match band.side {
                0 => cover_i(n, wn, inv_wn, band.edge, 1e4),
                1 => cover_i(n, wn, inv_wn, -1e4, band.edge),
                _ => 1.0,
            };
            total += (cs * cn) as f32;
        }
        total.min(1.0)
    }

    /// Whether any shadow band can touch arc lengths [s0, s1].
    fn shadow_near(&self, s0: f64, s1: f64) -> bool {
        if s1 - s0 > 4.0 * SHADOW_BLOCK {
            return true;
        }
        let nb = self.shadows.len() as i64;
        let b0 = ffloor(s0 * (1.0 / SHADOW_BLOCK)) as i64 - 1;
        let b1 = ffloor(s1 * (1.0 / SHADOW_BLOCK)) as i64 + 1;
        for b in b0..=b1 {
            if let Some(band) = self.shadows[b.rem_euclid(nb) as usize] {
                let start = b as f64 * SHADOW_BLOCK + band.start;
                if start <= s1 && start + band.width >= s0 {
                    return true;
                }
            }
        }
        false
    }

    fn draw_car(&self, scene: &Scene, car: &CarPose, frame: &mut Frame) {
        let cam = &self.camera;
        let st = &self.style;
        let (w, h) = (cam.intrinsics.width as usize, cam.intrinsics.height as usize);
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
        let boxes: [CarBox; 3] = [
            (-l2 + 0.25, l2 - 0.25, w2 - 0.08, 0.0, 0.35, dark, false),
            (-l2, l2, w2, 0.3, 0.95, st.car, false),
            (
                -l2 * 0.45 - 0.3,
                l2 * 0.45 - 0.3,
                w2 - 0.15,
                0.95,
                1.42,
                glass,
                true,
            ),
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
                (
                    [-1.0, 0.0, 0.0],
                    [[x0, -hy, z0], [x0, hy, z0], [x0, hy, z1], [x0, -hy, z1]],
                ),
                (
                    [1.0, 0.0, 0.0],
                    [[x1, -hy, z0], [x1, hy, z0], [x1, hy, z1], [x1, -hy, z1]],
                ),
                (
                    [0.0, 1.0, 0.0],
                    [[x0, hy, z0], [x1, hy, z0], [x1, hy, z1], [x0, hy, z1]],
                ),
                (
                    [0.0, -1.0, 0.0],
                    [[x0, -hy, z0], [x1, -hy, z0], [x1, -hy, z1], [x0, -hy, z1]],
                ),
                (
                    [0.0, 0.0, 1.0],
                    [[x0, -hy, z1], [x1, -hy, z1], [x1, hy, z1], [x0, hy, z1]],
                ),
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
                let k = st.light * (0.45 + 0.55 * lam);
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
        let (x0, y0) = (
            bbox[0].floor().max(0.0) as usize,
            bbox[1].floor().max(0.0) as usize,
        );
        let (x1, y1) = (
            (bbox[2].ceil() as usize).min(w - 1),
            (bbox[3].ceil() as usize).min(h - 1),
        );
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
    let area: f64 = (0..4)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % 4]);
            a.0 * b.1 - b.0 * a.1
        })
        .sum();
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
    let umin = p
        .iter()
        .map(|q| q.0)
        .fold(f64::INFINITY, f64::min)
        .floor()
        .max(0.0) as usize;
    let vmin = p
        .iter()
        .map(|q| q.1)
        .fold(f64::INFINITY, f64::min)
        .floor()
        .max(0.0) as usize;
    let umax = p
        .iter()
        .map(|q| q.0)
        .fold(f64::NEG_INFINITY, f64::max)
        .ceil()
        .min(w as f64 - 1.0);
    let vmax = p
        .iter()
        .map(|q| q.1)
        .fold(f64::NEG_INFINITY, f64::max)
        .ceil()
        .min(h as f64 - 1.0);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shadows_fall_on_the_road() {
        let t = Arc::new(Track::builtin("track-a").unwrap());
        let r = Renderer::new(t, Camera::default(), Style::from_seed(1));
        let active = r.shadows.iter().filter(|b| b.is_some()).count();
        assert!(active > 5, "{active} of {}", r.shadows.len());
        let shaded = (0..2000)
            .filter(|i| r.shadow(*i as f64, 0.0, 0.1, 0.1, 1.0 / 0.7, 10.0) > 0.5)
            .count();
        assert!(shaded > 100, "{shaded}");
    }

    #[test]
    fn coverage_filters() {
        assert_eq!(cover(0.0, 1.0, -1.0, 1.0), 1.0);
        assert!((cover(1.0, 1.0, -1.0, 1.0) - 0.5).abs() < 1e-12);
        assert!((cover_periodic(0.0, 90.0, 3.0, 9.0) - 1.0 / 3.0).abs() < 1e-9);
        assert!((cover_periodic(1.5, 0.1, 3.0, 9.0) - 1.0).abs() < 1e-12);
        assert_eq!(cover_periodic(5.0, 0.1, 3.0, 9.0), 0.0);
        assert_eq!(ffloor(-0.5), -1.0);
        assert_eq!(ffloor(2.0), 2.0);
    }
}
