//! Tracks: a centreline given by curvature along arc length, integrated to x, y and heading, with
//! three lanes of 4 m, markings and shoulders.
//!
//! The centreline is the centre of the middle lane. Lateral coordinate `n` is measured along the
//! left normal (positive to the left); curvature is positive for a left turn.

use crate::rng::Rng;
use crate::{torcs, Error, Result};
use std::f64::consts::PI;

/// Spacing of the stored centreline samples, metres.
const DS: f64 = 0.25;

/// One piece of a curvature profile: curvature varies linearly from `k0` to `k1` over `length`
/// (a straight has both 0, an arc both equal, a clothoid transition differs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub length: f64,
    pub k0: f64,
    pub k1: f64,
}

impl Segment {
    pub fn straight(length: f64) -> Self {
        Segment {
            length,
            k0: 0.0,
            k1: 0.0,
        }
    }
    pub fn arc(length: f64, k: f64) -> Self {
        Segment { length, k0: k, k1: k }
    }
    pub fn clothoid(length: f64, k0: f64, k1: f64) -> Self {
        Segment { length, k0, k1 }
    }
    /// Heading change over the segment, rad.
    pub fn turning(&self) -> f64 {
        0.5 * (self.k0 + self.k1) * self.length
    }
}

/// Cross-section of the road, metres from the centreline (symmetric left and right).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Layout {
    pub lanes: u32,
    pub lane_width: f64,
    /// Width of a painted marking.
    pub marking_width: f64,
    /// Asphalt beyond the outer marking.
    pub asphalt_margin: f64,
    /// Shoulder (gravel/sand) beyond the asphalt.
    pub shoulder_width: f64,
    /// Dashed inner markings: dash length and period along s.
    pub dash_length: f64,
    pub dash_period: f64,
}

impl Default for Layout {
    fn default() -> Self {
        Layout {
            lanes: 3,
            lane_width: 4.0,
            marking_width: 0.15,
            asphalt_margin: 0.4,
            shoulder_width: 2.0,
            dash_length: 3.0,
            dash_period: 9.0,
        }
    }
}

impl Layout {
    /// Half-width of the painted road between the outer markings' centres.
    pub fn half_width(&self) -> f64 {
        0.5 * self.lanes as f64 * self.lane_width
    }
    /// Lateral position of the centre of lane `i` counted from the right (0 = rightmost).
    pub fn lane_centre(&self, i: u32) -> f64 {
        -self.half_width() + (i as f64 + 0.5) * self.lane_width
    }
    /// Index of the middle lane (the ego lane by default).
    pub fn centre_lane(&self) -> u32 {
        self.lanes / 2
    }
}

/// A pose on the ground: position and heading (rad, CCW from +x).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub heading: f64,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    x: f64,
    y: f64,
    heading: f64,
    cos: f64,
    sin: f64,
    k: f64,
    /// dk/ds within the sample interval.
    dk: f64,
}

/// A track: name, curvature profile, sampled centreline and road layout.
#[derive(Debug, Clone)]
pub struct Track {
    name: String,
    segments: Vec<Segment>,
    samples: Vec<Sample>,
    length: f64,
    closed: bool,
    closure_error: f64,
    pub layout: Layout,
}

/// What `vpd track show --json` reports.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrackSummary {
    pub name: String,
    pub length_m: f64,
    pub max_curvature: f64,
    pub min_radius_m: f64,
    /// Distance between the end and the start of the integrated centreline, metres.
    pub closure_error_m: f64,
    /// Heading difference between end and start (mod 2 pi), rad.
    pub closure_heading_rad: f64,
    /// Total turning / 2 pi: +1 counter-clockwise, -1 clockwise.
    pub winding: f64,
    pub closed: bool,
    pub segments: usize,
    pub lane_count: u32,
    pub lane_width_m: f64,
}

/// A closed track is one whose end meets its start within this distance (metres).
pub const CLOSURE_TOLERANCE: f64 = 1.0;

impl Track {
    /// Builds a track from a curvature profile starting at the origin heading +x.
    pub fn from_segments(name: impl Into<String>, segments: Vec<Segment>) -> Result<Self> {
        let name = name.into();
        if segments.is_empty() {
            return Err(Error::Track(format!("{name}: no segments")));
        }
        for (i, s) in segments.iter().enumerate() {
            if !(s.length.is_finite() && s.length > 0.0 && s.k0.is_finite() && s.k1.is_finite()) {
                return Err(Error::Track(format!(
                    "{name}: segment {i}: expected a positive length and finite curvature, got {s:?}"
                )));
            }
        }
        let length: f64 = segments.iter().map(|s| s.length).sum();
        let n = (length / DS).ceil() as usize;
        let mut samples = Vec::with_capacity(n + 2);
        // March with a fixed step, split at segment joints so that every piece has linear
        // curvature: heading is then exact, position 3-point Gauss-Legendre per piece.
        let (mut x, mut y, mut h) = (0.0f64, 0.0f64, 0.0f64);
        let kat = |s: f64| curvature_in(&segments, s);
        let gl = [
            (-0.774_596_669_241_483_4, 5.0 / 18.0),
            (0.0, 8.0 / 18.0),
            (0.774_596_669_241_483_4, 5.0 / 18.0),
        ];
        let (mut j, mut acc) = (0usize, 0.0f64);
        for i in 0..=n {
            let s = i as f64 * DS;
            let k = kat(s);
            let dk = (kat((s + DS).min(length)) - k) / DS;
            samples.push(Sample {
                x,
                y,
                heading: h,
                cos: h.cos(),
                sin: h.sin(),
                k,
                dk,
            });
            let s_end = s + DS;
            let mut cur = s;
            while cur < s_end - 1e-12 {
                let seg = segments[j.min(segments.len() - 1)];
                let seg_end = if j + 1 < segments.len() {
                    acc + seg.length
                } else {
                    f64::INFINITY
                };
                let e = s_end.min(seg_end);
                let d = e - cur;
                let slope = (seg.k1 - seg.k0) / seg.length;
                let kc = seg.k0 + slope * (cur - acc).clamp(0.0, seg.length);
                let slope = if cur - acc >= seg.length { 0.0 } else { slope };
                for (g, wt) in gl {
                    let q = 0.5 * d * (1.0 + g);
                    let hh = h + kc * q + 0.5 * slope * q * q;
                    x += wt * d * hh.cos();
                    y += wt * d * hh.sin();
                }
                h += kc * d + 0.5 * slope * d * d;
                cur = e;
                if e >= seg_end - 1e-12 {
                    acc = seg_end;
                    j += 1;
                }
            }
        }
        // End pose at exactly `length`.
        let end = {
            let i = ((length / DS).floor() as usize).min(samples.len() - 1);
            eval_sample(&samples[i], length - i as f64 * DS)
        };
        let closure_error = (end.0 * end.0 + end.1 * end.1).sqrt();
        let closed = closure_error < CLOSURE_TOLERANCE && (wrap(end.2)).abs() < 0.05;
        Ok(Track {
            name,
            segments,
            samples,
            length,
            closed,
            closure_error,
            layout: Layout::default(),
        })
    }

    /// A built-in track: `track-a` (TORCS g-track-3, the paper's Track A: 2843 m, max curvature
    /// 1/30 1/m, counter-clockwise) or `track-b` (TORCS Brondehach, the paper's Track B: 3919 m,
    /// max curvature 0.05 1/m, clockwise as in TORCS).
    pub fn builtin(name: &str) -> Result<Self> {
        match name {
            "track-a" => Self::from_segments("track-a", torcs::segments_of(TRACK_A)),
            "track-b" => Self::from_segments("track-b", torcs::segments_of(TRACK_B)),
            _ => Err(Error::Track(format!(
                "unknown built-in track '{name}' (expected track-a or track-b)"
            ))),
        }
    }

    /// Parses a track spec: `track-a`, `track-b`, `torcs:PATH` or
    /// `random:SEED[:MAX_CURVATURE[:arcs]]` (random tracks of 3000 m with max curvature 0.04 1/m
    /// unless the spec names another, their corners eased in by clothoids unless `:arcs` asks for
    /// plain arcs; use [`Track::random`] for other lengths).
    pub fn parse(spec: &str) -> Result<Self> {
        Self::parse_with(spec, 3000.0, 0.04)
    }

    /// [`Track::parse`] with the length and max curvature a `random:SEED` spec uses.
    pub fn parse_with(spec: &str, random_length: f64, random_max_curvature: f64) -> Result<Self> {
        if let Some(path) = spec.strip_prefix("torcs:") {
            let segs = torcs::parse_file(std::path::Path::new(path))?;
            Self::from_segments(spec, segs)
        } else if let Some(rest) = spec.strip_prefix("random:") {
            // random:SEED, random:SEED:MAX_CURVATURE (tighter random tracks for tuning what
            // the evaluation tracks' corners ask, without touching those tracks) or
            // random:SEED:MAX_CURVATURE:arcs (corners that start and end without a transition,
            // as TORCS's XML builds every corner: a straight runs straight into an arc).
            let mut parts = rest.splitn(3, ':');
            let seed = parts.next().unwrap_or_default();
            let kappa = parts.next();
            let corners = match parts.next() {
                None => RandomCorners::Eased,
                Some("arcs") => RandomCorners::Arcs,
                Some(other) => {
                    return Err(Error::Track(format!(
                        "track '{spec}': expected random:SEED:MAX_CURVATURE:arcs, got '{other}' after the curvature"
                    )))
                }
            };
            let seed: u64 = seed.parse().map_err(|_| {
                Error::Track(format!(
                    "track '{spec}': expected random:SEED[:MAX_CURVATURE] with an integer seed"
                ))
            })?;
            let kappa = match kappa {
                Some(k) => k.parse::<f64>().map_err(|_| {
                    Error::Track(format!(
                        "track '{spec}': expected random:SEED:MAX_CURVATURE with a number of 1/m after the seed, got '{k}'"
                    ))
                })?,
                None => random_max_curvature,
            };
            let mut t = Self::random_with(seed, random_length, kappa, corners)?;
            t.name = spec.to_string();
            Ok(t)
        } else {
            Self::builtin(spec).map_err(|_| {
                Error::Track(format!(
                    "unknown track '{spec}' (expected track-a, track-b, torcs:PATH or random:SEED)"
                ))
            })
        }
    }

    /// A seeded random closed track, counter-clockwise, of `length` metres whose curvature stays
    /// within `max_curvature`. Closure is exact by construction: a half that turns by pi is
    /// followed by the same half rotated by pi.
    pub fn random(seed: u64, length: f64, max_curvature: f64) -> Result<Self> {
        Self::random_with(seed, length, max_curvature, RandomCorners::Eased)
    }

    /// [`Track::random`] with the corners' shape chosen. `Arcs` draws its straights and corners
    /// as `Eased` does and leaves the clothoids out.
    pub fn random_with(seed: u64, length: f64, max_curvature: f64, corners: RandomCorners) -> Result<Self> {
        let name = format!("random:{seed}");
        if !(length >= 400.0 && length.is_finite()) {
            return Err(Error::Track(format!(
                "{name}: expected --length >= 400 m, got {length}"
            )));
        }
        if !(max_curvature > 0.004 && max_curvature <= 0.2) {
            return Err(Error::Track(format!(
                "{name}: expected --max-curvature in (0.004, 0.2] 1/m, got {max_curvature}"
            )));
        }
        let mut rng = Rng::new(seed ^ 0x7472_6163_6b00);
        let half = 0.5 * length;
        for _attempt in 0..1000 {
            let mut segs = Vec::new();
            let mut used = 0.0;
            let mut turn = 0.0;
            while used < 0.6 * half {
                let st = rng.uniform(15.0, 0.12 * half);
                let sign = if rng.uniform(0.0, 1.0) < 0.62 { 1.0 } else { -1.0 };
                let k = sign * max_curvature * rng.uniform(0.25, 1.0);
                let lc = corners.transition(rng.uniform(15.0, 40.0));
                let la = rng.uniform(10.0, 1.6 / k.abs()).min(0.15 * half);
                segs.push(Segment::straight(st));
                segs.extend(curve(k, lc, la));
                used += st + 2.0 * lc + la;
                turn += k * (lc + la);
            }
            let rem = PI - turn;
            // Close the half's turning with one more curve within the curvature bound.
            let k = rem.signum() * (0.5 * max_curvature);
            let lc = corners.transition(20.0);
            let la = rem.abs() / k.abs() - lc;
            let (fill, flen) = if la > 0.0 {
                (curve(k, lc, la), 2.0 * lc + la)
            } else {
                let k = rem / lc;
                (
                    vec![Segment::clothoid(lc, 0.0, k), Segment::clothoid(lc, k, 0.0)],
                    2.0 * lc,
                )
            };
            if rem.abs() > 2.5 * PI {
                continue;
            }
            let straight = half - used - flen;
            if straight < 10.0 {
                continue;
            }
            segs.extend(fill);
            segs.push(Segment::straight(straight));
            let full = mirror_half(&segs, length)?;
            let t = Self::from_segments(name.clone(), full)?;
            // A road must not run over itself: retry until no two distant parts come near.
            if t.min_separation(80.0) < 2.0 * (t.layout.half_width() + t.layout.shoulder_width) + 10.0 {
                continue;
            }
            return Ok(t);
        }
        Err(Error::Track(format!(
            "{name}: no track of {length} m fits max curvature {max_curvature}"
        )))
    }

    pub fn name(&self) -> &str {
        &self.name
    }
    pub fn length(&self) -> f64 {
        self.length
    }
    pub fn is_closed(&self) -> bool {
        self.closed
    }
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// Maximum |curvature| of the profile, 1/m.
    pub fn max_curvature(&self) -> f64 {
        self.segments
            .iter()
            .map(|s| s.k0.abs().max(s.k1.abs()))
            .fold(0.0, f64::max)
    }

    pub fn summary(&self) -> TrackSummary {
        let end_h: f64 = self.segments.iter().map(|s| s.turning()).sum();
        let k = self.max_curvature();
        TrackSummary {
            name: self.name.clone(),
            length_m: self.length,
            max_curvature: k,
            min_radius_m: if k > 0.0 { 1.0 / k } else { f64::INFINITY },
            closure_error_m: self.closure_error,
            closure_heading_rad: wrap(end_h),
            winding: end_h / (2.0 * PI),
            closed: self.closed,
            segments: self.segments.len(),
            lane_count: self.layout.lanes,
            lane_width_m: self.layout.lane_width,
        }
    }

    /// Arc length brought into [0, length) on a closed track, clamped on an open one.
    #[inline]
    pub fn wrap_s(&self, s: f64) -> f64 {
        if self.closed {
            if (0.0..self.length).contains(&s) {
                s
            } else {
                // rem_euclid without libm's fmod: this sits in the renderer's inner loop.
                let q = s / self.length;
                let t = q as i64 as f64;
                let f = if t > q { t - 1.0 } else { t };
                (s - f * self.length).clamp(0.0, self.length * (1.0 - f64::EPSILON))
            }
        } else {
            s.clamp(0.0, self.length)
        }
    }

    #[inline]
    fn sample_at(&self, s: f64) -> (&Sample, f64) {
        let s = self.wrap_s(s);
        let i = ((s / DS) as usize).min(self.samples.len() - 1);
        (&self.samples[i], s - i as f64 * DS)
    }

    /// Curvature of the centreline at `s`, 1/m, positive for a left turn.
    #[inline]
    pub fn curvature(&self, s: f64) -> f64 {
        let (p, d) = self.sample_at(s);
        p.k + p.dk * d
    }

    /// The curvature of largest magnitude, signed, on the centreline from `s` to `s + ahead_m`
    /// (sampled every half metre and at both ends): the sharpest part of the road in a view that
    /// reaches `ahead_m` ahead.
    pub fn sharpest_curvature(&self, s: f64, ahead_m: f64) -> f64 {
        let n = (ahead_m.max(0.0) / 0.5).ceil() as usize;
        (0..=n)
            .map(|i| self.curvature(s + (i as f64 * 0.5).min(ahead_m.max(0.0))))
            .fold(0.0, |best: f64, k| if k.abs() > best.abs() { k } else { best })
    }

    /// Heading of the centreline at `s`, rad (unwrapped along the track).
    pub fn heading(&self, s: f64) -> f64 {
        let (p, d) = self.sample_at(s);
        p.heading + p.k * d + 0.5 * p.dk * d * d
    }

    /// The point `lateral` metres left of the centreline at `s`, and the road's heading there.
    #[inline]
    pub fn pose_at(&self, s: f64, lateral: f64) -> Pose2 {
        let (p, d) = self.sample_at(s);
        let (x, y, h) = eval_sample(p, d);
        let (sn, cs) = h.sin_cos();
        Pose2 {
            x: x - sn * lateral,
            y: y + cs * lateral,
            heading: h,
        }
    }

    /// Projects a point onto the centreline near `s_hint` (Newton on the foot-point condition):
    /// returns (s, lateral). `s` is unwrapped relative to the hint so that marching stays
    /// continuous across the start line.
    #[inline]
    pub fn project_near(&self, x: f64, y: f64, s_hint: f64) -> (f64, f64) {
        let mut s = s_hint;
        let mut n = 0.0;
        for _ in 0..4 {
            let (p, d) = self.sample_at(s);
            // Second-order local frame of the centreline at s.
            let k = p.k + p.dk * d;
            let th = p.k * d + 0.5 * p.dk * d * d;
            let (c, sn) = rot(p.cos, p.sin, th);
            let cx = p.x + p.cos * d - p.sin * 0.5 * p.k * d * d;
            let cy = p.y + p.sin * d + p.cos * 0.5 * p.k * d * d;
            let ex = x - cx;
            let ey = y - cy;
            let t = ex * c + ey * sn;
            n = -ex * sn + ey * c;
            let denom = (1.0 - k * n).max(0.2);
            let step = (t / denom).clamp(-30.0, 30.0);
            s += step;
            if step.abs() < 1e-6 {
                break;
            }
        }
        (s, n)
    }

    /// Projects a point onto the centreline with no hint (coarse search, then Newton).
    pub fn project(&self, x: f64, y: f64) -> (f64, f64) {
        let mut best = (f64::INFINITY, 0.0);
        let stride = (4.0 / DS) as usize;
        for (i, p) in self.samples.iter().enumerate().step_by(stride) {
            let d2 = (p.x - x).powi(2) + (p.y - y).powi(2);
            if d2 < best.0 {
                best = (d2, i as f64 * DS);
            }
        }
        let (s, n) = self.project_near(x, y, best.1);
        (self.wrap_s(s), n)
    }

    /// Smallest distance between centreline points more than `min_gap` metres apart along the
    /// track (cyclically on a closed track): how close the road comes to itself.
    pub fn min_separation(&self, min_gap: f64) -> f64 {
        let stride = (5.0 / DS) as usize;
        let pts: Vec<(f64, f64, f64)> = self
            .samples
            .iter()
            .enumerate()
            .step_by(stride)
            .map(|(i, p)| (i as f64 * DS, p.x, p.y))
            .collect();
        let mut best = f64::INFINITY;
        for (i, a) in pts.iter().enumerate() {
            for b in &pts[i + 1..] {
                let mut gap = b.0 - a.0;
                if self.closed {
                    gap = gap.min(self.length - gap);
                }
                if gap > min_gap {
                    best = best.min(((a.1 - b.1).powi(2) + (a.2 - b.2).powi(2)).sqrt());
                }
            }
        }
        best
    }

    /// Bounding box of the road (centreline +- `margin`): (xmin, ymin, xmax, ymax).
    pub fn bounds(&self, margin: f64) -> (f64, f64, f64, f64) {
        let mut b = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for p in &self.samples {
            b.0 = b.0.min(p.x);
            b.1 = b.1.min(p.y);
            b.2 = b.2.max(p.x);
            b.3 = b.3.max(p.y);
        }
        (b.0 - margin, b.1 - margin, b.2 + margin, b.3 + margin)
    }
}

#[inline]
fn rot(c: f64, s: f64, th: f64) -> (f64, f64) {
    // cos/sin of (a + th) for small th without trig (th < 0.02 rad within one sample).
    let th2 = th * th;
    let ct = 1.0 - 0.5 * th2;
    let st = th - th2 * th / 6.0;
    (c * ct - s * st, s * ct + c * st)
}

#[inline]
fn eval_sample(p: &Sample, d: f64) -> (f64, f64, f64) {
    let th = p.k * d + 0.5 * p.dk * d * d;
    // Position to third order in d.
    let k = p.k;
    let a = d - k * k * d * d * d / 6.0;
    let b = 0.5 * k * d * d + p.dk * d * d * d / 6.0;
    (
        p.x + p.cos * a - p.sin * b,
        p.y + p.sin * a + p.cos * b,
        p.heading + th,
    )
}

fn curvature_in(segs: &[Segment], s: f64) -> f64 {
    let mut acc = 0.0;
    for seg in segs {
        if s < acc + seg.length {
            let f = ((s - acc) / seg.length).clamp(0.0, 1.0);
            return seg.k0 + (seg.k1 - seg.k0) * f;
        }
        acc += seg.length;
    }
    segs.last().map(|s| s.k1).unwrap_or(0.0)
}

/// Wraps an angle to (-pi, pi].
pub fn wrap(a: f64) -> f64 {
    let mut a = a.rem_euclid(2.0 * PI);
    if a > PI {
        a -= 2.0 * PI;
    }
    a
}

/// A corner: an arc of curvature `k` and length `la`, eased in and out by clothoids of `lc`
/// metres (none when `lc` is 0).
fn curve(k: f64, lc: f64, la: f64) -> Vec<Segment> {
    if lc > 0.0 {
        vec![
            Segment::clothoid(lc, 0.0, k),
            Segment::arc(la, k),
            Segment::clothoid(lc, k, 0.0),
        ]
    } else {
        vec![Segment::arc(la, k)]
    }
}

/// How a random track's corners begin and end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RandomCorners {
    /// Clothoids of 15-40 m ease the curvature in and out (as Tracks A and B do).
    #[default]
    Eased,
    /// Plain arcs: the curvature steps at the corner's ends, as on TORCS's own tracks, whose XML
    /// knows only straights and arcs.
    Arcs,
}

impl RandomCorners {
    /// The length of a corner's transition curves, given the drawn `eased` length: that length,
    /// or none for plain arcs.
    fn transition(self, eased: f64) -> f64 {
        match self {
            RandomCorners::Eased => eased,
            RandomCorners::Arcs => 0.0,
        }
    }
}

/// A closed track from a half that turns by pi: the half twice. The second copy starts where the
/// first ends, rotated by pi, so it ends exactly at the start. The final straight is stretched so
/// that the whole is `length` metres.
fn mirror_half(half: &[Segment], length: f64) -> Result<Vec<Segment>> {
    let turn: f64 = half.iter().map(|s| s.turning()).sum();
    if (turn - PI).abs() > 1e-9 {
        return Err(Error::Track(format!(
            "half profile turns by {turn} rad, expected pi"
        )));
    }
    let used: f64 = half.iter().map(|s| s.length).sum();
    let mut h = half.to_vec();
    let last = h.last_mut().unwrap();
    if last.k0 != 0.0 || last.k1 != 0.0 {
        return Err(Error::Track("half profile must end with a straight".into()));
    }
    last.length += 0.5 * length - used;
    if last.length <= 0.0 {
        return Err(Error::Track(format!(
            "half profile is longer than {} m",
            0.5 * length
        )));
    }
    let mut full = h.clone();
    full.extend(h);
    Ok(full)
}

/// TORCS g-track-3 (the paper's Track A), as its segment table: (type, lg or arc in degrees,
/// radius, end radius). From tracks/road/g-track-3/g-track-3.xml of TORCS 1.3.7 (the geometry
/// only: lengths and radii).
pub(crate) const TRACK_A: &[(&str, f64, f64, f64, usize)] = &[
    ("str", 40.0, 0.0, 0.0, 1),
    ("rgt", 40.0, 40.0, 40.0, 1),
    ("str", 70.0, 0.0, 0.0, 1),
    ("str", 80.0, 0.0, 0.0, 1),
    ("lft", 110.0, 40.0, 40.0, 1),
    ("str", 20.0, 0.0, 0.0, 1),
    ("lft", 80.0, 90.0, 90.0, 1),
    ("rgt", 60.0, 50.0, 50.0, 1),
    ("str", 143.1376, 0.0, 0.0, 1),
    ("lft", 90.0, 50.0, 50.0, 1),
    ("str", 38.0, 0.0, 0.0, 1),
    ("str", 20.0, 0.0, 0.0, 1),
    ("str", 20.0, 0.0, 0.0, 1),
    ("rgt", 140.0, 50.0, 50.0, 1),
    ("str", 60.0, 0.0, 0.0, 1),
    ("str", 100.0, 0.0, 0.0, 1),
    ("lft", 20.0, 250.0, 250.0, 1),
    ("lft", 20.0, 250.0, 250.0, 1),
    ("lft", 90.0, 90.0, 90.0, 1),
    ("lft", 45.0, 150.0, 150.0, 1),
    ("lft", 45.0, 150.0, 150.0, 1),
    ("rgt", 70.0, 90.0, 90.0, 1),
    ("str", 50.0, 0.0, 0.0, 1),
    ("lft", 80.0, 90.0, 90.0, 1),
    ("rgt", 60.0, 30.0, 30.0, 1),
    ("str", 30.0, 0.0, 0.0, 1),
    ("str", 40.0, 0.0, 0.0, 1),
    ("str", 40.0, 0.0, 0.0, 1),
    ("str", 40.0, 0.0, 0.0, 1),
    ("lft", 50.0, 150.0, 150.0, 1),
    ("lft", 30.0, 100.0, 100.0, 1),
    ("rgt", 30.0, 100.0, 100.0, 1),
    ("str", 27.9, 0.0, 0.0, 1),
    ("lft", 50.0, 90.0, 90.0, 1),
    ("lft", 10.0, 30.0, 30.0, 1),
    ("lft", 40.0, 60.0, 60.0, 1),
    ("str", 50.667, 0.0, 0.0, 1),
    ("str", 50.0, 0.0, 0.0, 1),
    ("str", 260.09, 0.0, 0.0, 1),
];

/// TORCS Brondehach, the paper's Track B (3919 m, max curvature 0.05 1/m), as its segment table
/// with TORCS's step counts resolved: (type, lg or arc in degrees, radius, end radius, steps).
/// From tracks/road/brondehach/brondehach.xml of TORCS 1.3.7 (the geometry only).
pub(crate) const TRACK_B: &[(&str, f64, f64, f64, usize)] = &[
    ("str", 2.0, 0.0, 0.0, 1),
    ("str", 84.0, 0.0, 0.0, 1),
    ("rgt", 8.0, 306.0, 517.0, 15),
    ("rgt", 8.0, 248.0, 108.0, 7),
    ("str", 23.0, 0.0, 0.0, 1),
    ("rgt", 12.000000000000002, 147.0, 144.0, 8),
    ("rgt", 24.000000000000004, 111.0, 108.0, 12),
    ("rgt", 38.0, 40.0, 92.0, 11),
    ("rgt", 7.0, 222.0, 179.0, 7),
    ("rgt", 13.0, 199.0, 82.0, 8),
    ("str", 50.0, 0.0, 0.0, 1),
    ("str", 26.0, 0.0, 0.0, 1),
    ("rgt", 7.499999999999999, 134.0, 238.0, 7),
    ("str", 13.0, 0.0, 0.0, 1),
    ("str", 37.0, 0.0, 0.0, 1),
    ("str", 50.0, 0.0, 0.0, 1),
    ("rgt", 35.0, 56.0, 27.0, 7),
    ("rgt", 40.0, 33.0, 33.0, 1),
    ("rgt", 50.0, 33.0, 33.0, 1),
    ("rgt", 50.0, 33.0, 43.0, 9),
    ("str", 50.0, 0.0, 0.0, 1),
    ("str", 45.0, 0.0, 0.0, 1),
    ("lft", 21.999999999999996, 105.0, 63.0, 9),
    ("str", 49.0, 0.0, 0.0, 1),
    ("lft", 18.0, 46.0, 43.0, 4),
    ("lft", 62.0, 27.0, 40.0, 10),
    ("str", 10.0, 0.0, 0.0, 1),
    ("str", 65.0, 0.0, 0.0, 1),
    ("str", 19.0, 0.0, 0.0, 1),
    ("lft", 12.5, 322.0, 199.0, 15),
    ("str", 50.0, 0.0, 0.0, 1),
    ("str", 23.0, 0.0, 0.0, 1),
    ("lft", 29.999999999999996, 413.0, 46.0, 31),
    ("lft", 23.0, 137.0, 56.0, 10),
    ("lft", 40.0, 53.0, 56.0, 10),
    ("lft", 47.0, 56.0, 50.0, 11),
    ("str", 50.0, 0.0, 0.0, 1),
    ("str", 81.0, 0.0, 0.0, 1),
    ("str", 45.0, 0.0, 0.0, 1),
    ("rgt", 12.8, 202.0, 192.0, 12),
    ("str", 50.0, 0.0, 0.0, 1),
    ("str", 91.0, 0.0, 0.0, 1),
    ("str", 36.0, 0.0, 0.0, 1),
    ("str", 32.0, 0.0, 0.0, 1),
    ("str", 75.0, 0.0, 0.0, 1),
    ("str", 65.0, 0.0, 0.0, 1),
    ("str", 68.0, 0.0, 0.0, 1),
    ("rgt", 29.999999999999996, 166.0, 111.0, 19),
    ("rgt", 29.999999999999996, 105.0, 79.0, 13),
    ("rgt", 24.299999999999997, 134.0, 92.0, 12),
    ("str", 42.0, 0.0, 0.0, 1),
    ("str", 110.0, 0.0, 0.0, 1),
    ("rgt", 4.0, 770.0, 744.0, 14),
    ("rgt", 14.999999999999998, 105.0, 53.0, 6),
    ("rgt", 20.0, 37.0, 50.0, 4),
    ("rgt", 18.0, 43.0, 30.0, 3),
    ("str", 29.0, 0.0, 0.0, 1),
    ("str", 50.0, 0.0, 0.0, 1),
    ("rgt", 33.2, 95.0, 37.0, 10),
    ("str", 50.0, 0.0, 0.0, 1),
    ("str", 62.0, 0.0, 0.0, 1),
    ("rgt", 26.300000000000004, 153.0, 124.0, 16),
    ("str", 39.0, 0.0, 0.0, 1),
    ("str", 42.0, 0.0, 0.0, 1),
    ("rgt", 53.0, 20.0, 20.0, 1),
    ("lft", 16.0, 66.0, 43.0, 4),
    ("lft", 16.0, 37.0, 20.0, 2),
    ("str", 19.0, 0.0, 0.0, 1),
    ("rgt", 46.0, 63.0, 95.0, 16),
    ("str", 45.0, 0.0, 0.0, 1),
    ("str", 16.0, 0.0, 0.0, 1),
    ("str", 32.0, 0.0, 0.0, 1),
    ("lft", 40.0, 82.0, 37.0, 11),
    ("lft", 54.0, 43.0, 37.0, 10),
    ("str", 42.0, 0.0, 0.0, 1),
    ("str", 23.0, 0.0, 0.0, 1),
    ("str", 50.0, 0.0, 0.0, 1),
    ("str", 62.0, 0.0, 0.0, 1),
    ("str", 62.0, 0.0, 0.0, 1),
    ("str", 39.0, 0.0, 0.0, 1),
    ("str", 50.0, 0.0, 0.0, 1),
    ("str", 55.0, 0.0, 0.0, 1),
    ("rgt", 29.999999999999996, 50.0, 72.0, 8),
    ("rgt", 20.0, 53.0, 153.0, 9),
    ("rgt", 20.0, 86.2, 127.0, 10),
    ("rgt", 20.0, 127.0, 371.0, 22),
    ("rgt", 10.0, 248.0, 244.0, 11),
    ("rgt", 35.4, 142.1, 176.0, 25),
    ("str", 3.8, 0.0, 0.0, 1),
    ("str", 100.0, 0.0, 0.0, 1),
    ("str", 80.0, 0.0, 0.0, 1),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn track_a_is_g_track_3() {
        let t = Track::builtin("track-a").unwrap();
        assert!((t.length() - 2843.0).abs() < 1.0, "length {}", t.length());
        assert!((t.max_curvature() - 1.0 / 30.0).abs() < 1e-9);
        assert!(t.is_closed());
        assert!(t.summary().closure_error_m < 1.0, "{:?}", t.summary());
        assert!((t.summary().winding - 1.0).abs() < 1e-6, "counter-clockwise");
    }

    #[test]
    fn track_b_geometry() {
        // TORCS Brondehach: the paper's Track B (3919 m, max curvature 0.05 1/m), clockwise.
        let t = Track::builtin("track-b").unwrap();
        assert!((t.length() - 3919.0).abs() < 1.0, "length {}", t.length());
        assert!((t.max_curvature() - 0.05).abs() < 1e-9);
        assert!(t.summary().closure_error_m < 1.0, "{:?}", t.summary());
        assert!(t.is_closed());
        assert!((t.summary().winding + 1.0).abs() < 1e-6, "clockwise");
        // Fig. 14's car following starts on a straight at 1075 m.
        assert_eq!(t.curvature(1075.0), 0.0);
    }

    #[test]
    fn random_tracks_close_and_respect_bounds() {
        for seed in 0..20 {
            let t = Track::random(seed, 2500.0, 0.04).unwrap();
            assert!((t.length() - 2500.0).abs() < 1e-6);
            assert!(t.max_curvature() <= 0.04 + 1e-12);
            assert!(
                t.summary().closure_error_m < 1.0,
                "seed {seed}: {:?}",
                t.summary()
            );
            assert!(
                t.min_separation(80.0) > 25.0,
                "seed {seed}: the road crosses itself"
            );
        }
        let a = Track::random(3, 2000.0, 0.05).unwrap();
        let b = Track::random(3, 2000.0, 0.05).unwrap();
        assert_eq!(a.segments(), b.segments());
        assert_ne!(a.segments(), Track::random(4, 2000.0, 0.05).unwrap().segments());
    }

    #[test]
    fn pose_and_projection_round_trip() {
        let t = Track::builtin("track-a").unwrap();
        for i in 0..200 {
            let s = i as f64 * 14.1;
            let n = (i as f64 * 0.37).sin() * 7.0;
            let p = t.pose_at(s, n);
            let (s2, n2) = t.project(p.x, p.y);
            let ds = wrap((s2 - t.wrap_s(s)) / t.length() * 2.0 * PI) / (2.0 * PI) * t.length();
            assert!(
                ds.abs() < 1e-3 && (n2 - n).abs() < 1e-3,
                "s {s} n {n} -> {s2} {n2}"
            );
        }
    }

    #[test]
    fn heading_matches_position_derivative() {
        let t = Track::builtin("track-b").unwrap();
        for i in 0..100 {
            let s = i as f64 * 37.3 + 0.11;
            let a = t.pose_at(s - 0.01, 0.0);
            let b = t.pose_at(s + 0.01, 0.0);
            let h = (b.y - a.y).atan2(b.x - a.x);
            assert!(wrap(h - t.pose_at(s, 0.0).heading).abs() < 1e-4, "s {s}");
        }
    }

    #[test]
    fn bad_specs_are_errors() {
        assert!(Track::parse("track-z").is_err());
        assert!(Track::parse("random:x").is_err());
        assert!(Track::parse("random:3:x").is_err());
        assert!(Track::parse("random:3:0.5").is_err());
        assert!(Track::parse("random:3:0.08:clothoids").is_err());
        // :arcs: corners without transitions, within the bound, and a closed track.
        let arcs = Track::parse("random:3:0.08:arcs").unwrap();
        assert_eq!(arcs.name(), "random:3:0.08:arcs");
        assert!(arcs.segments().iter().all(|s| s.k0 == s.k1));
        assert!(arcs.segments().iter().any(|s| s.k0.abs() > 0.06));
        assert!(arcs.max_curvature() <= 0.08 + 1e-12);
        assert!(arcs.is_closed());
        assert!(Track::parse("random:3:0.08")
            .unwrap()
            .segments()
            .iter()
            .any(|s| s.k0 != s.k1));
        // The curvature after the seed: the same track as Track::random with that bound.
        let t = Track::parse("random:3:0.08").unwrap();
        assert_eq!(t.name(), "random:3:0.08");
        assert_eq!(t.segments(), Track::random(3, 3000.0, 0.08).unwrap().segments());
        assert_eq!(
            Track::parse("random:3").unwrap().segments(),
            Track::random(3, 3000.0, 0.04).unwrap().segments()
        );
        assert!(Track::random(1, 100.0, 0.04).is_err());
        assert!(Track::from_segments("t", vec![Segment::straight(-1.0)]).is_err());
    }
}
