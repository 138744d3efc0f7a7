//! The per-frame perceiver: one stateful object that turns each frame's model outputs (the lane
//! fit of [`crate::lanes`] and the pose head's heading) into the estimate the controllers get.
//! `vpd infer` (one per log, frames in order) and closed-loop replay (one per run) both use it, so
//! a log replayed open loop and the same frames in the loop see the same numbers.
//!
//! Two estimators ([`LaneEstimator`]):
//! - `paper`, the paper's section II-C: heading from the pose head; offset and curvatures the
//!   average of the last 8 frames with two lines.
//! - `kalman` (the default), beyond the paper: a Kalman filter [`LaneKalman`] over the offset e,
//!   the heading psi and the road curvature at the car kappa. It predicts with the ego's speed v,
//!   yaw rate r and lateral speed v_y (`/ego/state`, or the plant in the loop):
//!   e' = v psi + v_y, psi' = r - v kappa, kappa' = 0 (a random walk), and corrects with the
//!   frame's offset, pose heading, line heading and curvature. The 8-frame average lags a weaving
//!   car by 3.5 frames (0.18 s at 20 Hz: 0.1-0.2 m of offset), and a single frame's heading is
//!   noisy at the pixel scale of a 228 x 228 mask; the yaw rate knows how the heading moved
//!   between frames, so the filter has neither lag nor most of the noise.
//!
//! Without ego motion (a log with no /ego/state) the Kalman estimator falls back to `paper`.
use crate::lanes::{FrameLanes, LaneAverager};
use nalgebra::{Matrix3, Vector3};
use std::fmt;
use std::str::FromStr;

/// Which estimate of offset and heading the controllers get.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LaneEstimator {
    /// The paper's: pose-head heading, 8-frame average of offset and curvature.
    Paper,
    /// The Kalman filter over offset, heading and curvature with the ego's motion.
    #[default]
    Kalman,
}

impl LaneEstimator {
    pub const ALL: [LaneEstimator; 2] = [LaneEstimator::Paper, LaneEstimator::Kalman];
    pub fn name(self) -> &'static str {
        match self {
            LaneEstimator::Paper => "paper",
            LaneEstimator::Kalman => "kalman",
        }
    }
}

impl fmt::Display for LaneEstimator {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for LaneEstimator {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| format!("unknown lane estimator {s:?}: expected paper or kalman"))
    }
}

/// The ego's motion at a frame (vpd.EgoState's fields the filter predicts with).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EgoMotion {
    /// Longitudinal speed, m/s.
    pub speed_mps: f64,
    /// Yaw rate, rad/s, positive counter-clockwise.
    pub yaw_rate_rps: f64,
    /// Lateral speed in the body frame, m/s, positive left (0 when not measured).
    pub lateral_speed_mps: f64,
}

impl From<&vpd_msgs::vpd::EgoState> for EgoMotion {
    fn from(e: &vpd_msgs::vpd::EgoState) -> Self {
        EgoMotion {
            speed_mps: e.speed_mps,
            yaw_rate_rps: e.yaw_rate_rps,
            lateral_speed_mps: e.lateral_speed_mps,
        }
    }
}

impl EgoMotion {
    fn is_finite(&self) -> bool {
        self.speed_mps.is_finite() && self.yaw_rate_rps.is_finite() && self.lateral_speed_mps.is_finite()
    }
}

/// Noise model of [`LaneKalman`]: standard deviations, so they read in the measurements' units,
/// and the gain of each measurement (z = gain x state + noise: a model that has learnt a heading
/// shrunk towards 0 has a gain below 1). A model may carry its own, measured on its training
/// roads, as JSON in the ONNX metadata `vpd.lane_estimator` (training/calibrate_estimator.py);
/// missing keys keep these defaults.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KalmanParams {
    /// Process noise of the offset, m per sqrt(s) (slip and model error of e' = v psi + v_y).
    pub q_offset: f64,
    /// Process noise of the heading, rad per sqrt(s) (yaw-rate error).
    pub q_heading: f64,
    /// Process noise of the curvature, 1/m per sqrt(s) (the road's curvature changes along s).
    pub q_curvature: f64,
    /// One frame's offset from the lane fit, m.
    pub r_offset: f64,
    /// One frame's heading from the pose head, rad.
    pub r_heading_pose: f64,
    /// One frame's heading from the fitted lines, rad.
    pub r_heading_lines: f64,
    /// One frame's curvature at the car from the lane fit, 1/m.
    pub r_curvature: f64,
    /// Gains of the offset, pose-heading and line-heading measurements.
    pub gain_offset: f64,
    pub gain_heading_pose: f64,
    pub gain_heading_lines: f64,
    /// A measurement further than this many standard deviations of its innovation is an outlier
    /// (a line fitted to the wrong marking) and is not used...
    pub gate_sigma: f64,
    /// ...unless this many in a row were rejected: then the filter restarts from the frame.
    pub reset_after: u32,
    /// Innovations smaller than these are never outliers, however sure the filter is: a wrong
    /// line is a lane width (3.5-4 m) away, while a car sliding on a tight bend moves by tenths
    /// of a metre between frames, faster than the filter's model expects (offset m, heading rad).
    pub gate_min_offset_m: f64,
    pub gate_min_heading_rad: f64,
    /// The same for the curvature, 1/m (0: gated by its innovation alone; best on the held-out
    /// logs, where a fit reads a step of curvature ahead as a ramp over some metres).
    pub gate_min_curvature: f64,
    /// Use each frame's curvature 10 m ahead as a measurement of the curvature at the car once
    /// the car has driven those 10 m (a road previews its own curvature; the random walk alone
    /// lags a step from straight to arc, and the heading prediction r - v kappa drifts by v times
    /// the lag's error where the lines are out of view).
    pub curvature_preview: bool,
    /// Correct with a frame that shows only one ego-lane line, taking the lane's width from the
    /// frames that showed both (a running mean; in a tight bend the inner line leaves the view for a second
    /// or more, and dead reckoning on a curvature that lags the bend's drifts off).
    pub single_line: bool,
    /// A frame with both lines whose lane width is further than this from the running mean of
    /// earlier frames' is not a lane (the lines met the wrong pixels: in a hairpin, a chord
    /// across the bend); the filter only predicts through it, m (0: off). The roads' lanes keep
    /// their width, and on a Track B lap with the shipped model 25 of 4957 two-line frames are
    /// more than 0.3 m off it, all in the two tightest bends.
    pub gate_lane_width_m: f64,
    /// Correct with the lines where they are seen nearest (FrameLanes::near), through the
    /// filter's curvature under the car, instead of their fit extrapolated back to the car.
    pub near: bool,
}

impl Default for KalmanParams {
    fn default() -> Self {
        // Chosen by a grid search on held-out logs (track-b and random:301-303, `vpd infer` with
        // the shipped model, crates/vpd-perception/examples/kalman_replay.rs): the model's errors
        // are biased and correlated from frame to frame, so these are not the per-frame error
        // spreads (those are in models/mtunet-compact.md) but what filters them best. The yaw rate
        // is measured well, so the heading's process noise is small; the curvature jumps at the
        // start of an arc.
        KalmanParams {
            q_offset: 0.02,
            q_heading: 0.01,
            q_curvature: 0.01,
            r_offset: 0.10,
            r_heading_pose: 0.05,
            r_heading_lines: 0.02,
            r_curvature: 0.004,
            gain_offset: 1.0,
            gain_heading_pose: 1.0,
            gain_heading_lines: 1.0,
            gate_sigma: 4.0,
            reset_after: 10,
            gate_min_offset_m: 1.5,
            gate_min_heading_rad: 0.1,
            gate_min_curvature: 0.0,
            curvature_preview: true,
            single_line: true,
            gate_lane_width_m: 0.5,
            near: true,
        }
    }
}

/// Changes to some of the estimator's parameters (`--kalman KEY=VALUE,...` of vpd infer and
/// replay), over whichever set a run starts from (the model's `vpd.lane_estimator`, else the
/// defaults). Parsed once: unknown keys and values of the wrong type are refused up front.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct KalmanSettings(serde_json::Map<String, serde_json::Value>);

impl KalmanSettings {
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The parameters `base` with these changes.
    pub fn apply(&self, base: KalmanParams) -> Result<KalmanParams, String> {
        let mut json = serde_json::to_value(base).map_err(|e| e.to_string())?;
        for (k, v) in &self.0 {
            json[k] = v.clone();
        }
        serde_json::from_value(json).map_err(|e| format!("--kalman: {e}"))
    }
}

impl std::str::FromStr for KalmanSettings {
    type Err = String;

    /// `KEY=VALUE[,KEY=VALUE...]`, keys and values as in KalmanParams (numbers, true/false).
    fn from_str(s: &str) -> Result<Self, String> {
        let mut map = serde_json::Map::new();
        for pair in s.split(',').filter(|p| !p.trim().is_empty()) {
            let (k, v) = pair
                .split_once('=')
                .ok_or_else(|| format!("expected KEY=VALUE, got '{pair}'"))?;
            let v: serde_json::Value = serde_json::from_str(v.trim())
                .map_err(|_| format!("{}: expected a number or true/false, got '{v}'", k.trim()))?;
            map.insert(k.trim().to_string(), v);
        }
        let set = KalmanSettings(map);
        // Checked against the defaults, so a misspelt key fails here, not at the first frame.
        set.apply(KalmanParams::default())?;
        Ok(set)
    }
}

/// A measurement gain the filter can divide by (not NaN, not about 0).
fn usable_gain(g: f64) -> Option<f64> {
    (g.abs() > 1e-3).then_some(g)
}

/// Kalman filter over x = [offset e (m), heading psi (rad), curvature kappa (1/m)].
#[derive(Debug, Clone)]
pub struct LaneKalman {
    pub params: KalmanParams,
    x: Vector3<f64>,
    p: Matrix3<f64>,
    t_ns: Option<u64>,
    rejected: [u32; 4],
    /// Distance driven since the start, m (speed integrated over the predictions).
    s_m: f64,
    /// (distance at which it applies, curvature) of the previews not yet reached, in order.
    preview: std::collections::VecDeque<(f64, f64)>,
    /// The same for the curvatures where the lines are seen nearest (LaneNear).
    preview_near: std::collections::VecDeque<(f64, f64)>,
    /// The same for the curvatures at the far end of the lines (FrameLanes::curvature_far), in
    /// order of position; none supersedes another (sharpest_ahead).
    far: std::collections::VecDeque<(f64, f64)>,
}

/// How far ahead a frame's second curvature is, m (FrameLanes::curvature_10).
const PREVIEW_M: f64 = 10.0;

impl LaneKalman {
    pub fn new(params: KalmanParams) -> LaneKalman {
        LaneKalman {
            params,
            x: Vector3::zeros(),
            p: Matrix3::zeros(),
            t_ns: None,
            rejected: [0; 4],
            s_m: 0.0,
            preview: std::collections::VecDeque::with_capacity(64),
            preview_near: std::collections::VecDeque::with_capacity(64),
            far: std::collections::VecDeque::with_capacity(64),
        }
    }

    /// Whether the filter has a state (after its first frame with two lines).
    pub fn started(&self) -> bool {
        self.t_ns.is_some()
    }

    /// [offset, heading, curvature].
    pub fn state(&self) -> [f64; 3] {
        [self.x[0], self.x[1], self.x[2]]
    }

    /// Standard deviations of the state.
    pub fn sigma(&self) -> [f64; 3] {
        [
            self.p[(0, 0)].sqrt(),
            self.p[(1, 1)].sqrt(),
            self.p[(2, 2)].sqrt(),
        ]
    }

    /// Starts from the frame's measurements, each divided by its gain (the heading: the pose
    /// head's when it has one, else the lines').
    fn start(&mut self, t_ns: u64, f: &FrameLanes, heading_pose: f64) {
        let p = &self.params;
        let heading = match (usable_gain(p.gain_heading_pose), heading_pose.is_finite()) {
            (Some(g), true) => heading_pose / g,
            _ => f.heading_lines_rad / usable_gain(p.gain_heading_lines).unwrap_or(1.0),
        };
        let offset = f.offset_m / usable_gain(p.gain_offset).unwrap_or(1.0);
        self.x = Vector3::new(offset, heading, f.curvature_0);
        self.p = Matrix3::from_diagonal(&Vector3::new(
            p.r_offset.powi(2),
            p.r_heading_lines.min(p.r_heading_pose).powi(2),
            p.r_curvature.powi(2),
        ));
        self.t_ns = Some(t_ns);
        self.rejected = [0; 4];
        self.preview.clear();
        self.preview_near.clear();
        self.far.clear();
    }

    /// Moves the state to `t_ns` with the ego's motion.
    pub fn predict(&mut self, t_ns: u64, ego: &EgoMotion) {
        let Some(t0) = self.t_ns else { return };
        // A frame older than the state (out-of-order log) is corrected at the state's time.
        let dt = t_ns.saturating_sub(t0) as f64 * 1e-9;
        self.t_ns = Some(t_ns.max(t0));
        if dt <= 0.0 {
            return;
        }
        let v = ego.speed_mps;
        let r = ego.yaw_rate_rps;
        self.s_m += v.max(0.0) * dt;
        let (e, psi, k) = (self.x[0], self.x[1], self.x[2]);
        let psi_rate = r - v * k;
        self.x = Vector3::new(
            e + (v * psi + ego.lateral_speed_mps) * dt + 0.5 * v * psi_rate * dt * dt,
            psi + psi_rate * dt,
            k,
        );
        #[rustfmt::skip]
        let f = Matrix3::new(
            1.0, v * dt, -0.5 * v * v * dt * dt,
            0.0, 1.0,    -v * dt,
            0.0, 0.0,    1.0,
        );
        let p = &self.params;
        let q = Matrix3::from_diagonal(&Vector3::new(
            p.q_offset.powi(2) * dt,
            p.q_heading.powi(2) * dt,
            p.q_curvature.powi(2) * dt,
        ));
        self.p = f * self.p * f.transpose() + q;
    }

    /// Scalar update with the measurement `z = gain x state[i] + noise(sigma)`; `slot` counts the
    /// rejections of that measurement. Returns whether it was used.
    fn update(&mut self, i: usize, slot: usize, z: f64, sigma: f64, gain: f64) -> bool {
        let mut h = Vector3::zeros();
        h[i] = 1.0;
        self.update_h(i, h, slot, z, sigma, gain)
    }

    /// Scalar update with `z = gain x h.state + noise(sigma)`, where `h[i]` is 1: the measurement
    /// is of component `i` (its gate floor, its restart), seen through the others.
    fn update_h(&mut self, i: usize, h: Vector3<f64>, slot: usize, z: f64, sigma: f64, gain: f64) -> bool {
        let Some(gain) = usable_gain(gain).filter(|_| z.is_finite()) else {
            return false;
        };
        let r = sigma * sigma;
        let ph = self.p * h;
        let s = gain * gain * h.dot(&ph) + r;
        let innov = z - gain * h.dot(&self.x);
        let floor = match i {
            0 => self.params.gate_min_offset_m,
            1 => self.params.gate_min_heading_rad,
            _ => self.params.gate_min_curvature,
        };
        if innov.abs() > floor && innov * innov > self.params.gate_sigma.powi(2) * s {
            self.rejected[slot] += 1;
            if self.rejected[slot] < self.params.reset_after {
                return false;
            }
            // The measurement has disagreed for too long to be an outlier (a lane change, a
            // filter that diverged): restart this component from it.
            self.rejected[slot] = 0;
            self.x[i] = z / gain - (h.dot(&self.x) - self.x[i]);
            for j in 0..3 {
                self.p[(i, j)] = 0.0;
                self.p[(j, i)] = 0.0;
            }
            self.p[(i, i)] = r / (gain * gain);
            return true;
        }
        self.rejected[slot] = 0;
        let k = ph * (gain / s);
        self.x += k * innov;
        // Joseph form would keep P symmetric under round-off; with three states and scalar
        // updates the plain form, symmetrised, is enough.
        let kp = k * (ph.transpose() * gain);
        self.p -= kp;
        self.p = 0.5 * (self.p + self.p.transpose());
        true
    }

    /// The sharpest curvature that recent frames saw at the far end of the lines, of the points
    /// the car has not yet reached (NaN: none). A corner shows first at the far end of the view,
    /// in a frame or two, and the model's far pixels come and go: remembered until the car gets
    /// there, the corner holds the curve-speed limit as the oracle's view ahead does.
    pub fn sharpest_ahead(&self) -> f64 {
        self.far.iter().map(|q| q.1).fold(
            f64::NAN,
            |a, k| if a.is_nan() || k.abs() > a.abs() { k } else { a },
        )
    }

    /// One frame: predict to `t_ns`, then correct with what the frame measured.
    pub fn step(&mut self, t_ns: u64, ego: &EgoMotion, f: &FrameLanes, heading_pose: f64) {
        if !self.started() {
            if f.valid {
                self.start(t_ns, f, heading_pose);
            }
            return;
        }
        self.predict(t_ns, ego);
        let p = self.params;
        if let Some(k) = take_reached(&mut self.preview, self.s_m) {
            self.update(2, 3, k, p.r_curvature, 1.0);
        }
        take_reached(&mut self.far, self.s_m);
        if let Some(k) = take_reached(&mut self.preview_near, self.s_m) {
            self.update(2, 3, k, p.r_curvature, 1.0);
        }
        self.update(1, 1, heading_pose, p.r_heading_pose, p.gain_heading_pose);
        if f.valid {
            let n = f.near;
            if p.near && n.d_m > 0.0 {
                // The lines where they are seen, d metres ahead, through the road under the car
                // (LaneNear), the filter's curvature taken to hold over those metres: where an arc
                // starts within them the heading is off by its curvature times the metres into
                // it, much less than the fit extrapolated back is off by. Their curvature there
                // applies once the car has driven there. (Integrating, instead, the curvatures
                // that earlier frames read over those metres was worse in the loop: single-frame
                // readings are noisy.)
                let d = n.d_m;
                let h_offset = Vector3::new(1.0, d, -0.5 * d * d);
                let h_heading = Vector3::new(0.0, 1.0, -d);
                self.update_h(0, h_offset, 0, n.offset_m, p.r_offset, p.gain_offset);
                self.update_h(
                    1,
                    h_heading,
                    2,
                    n.heading_rad,
                    p.r_heading_lines,
                    p.gain_heading_lines,
                );
                if n.curvature.is_finite() {
                    // Kept in order of position: a newer reading supersedes those it reaches past.
                    let at = self.s_m + d;
                    while self.preview_near.back().is_some_and(|q| q.0 >= at) {
                        self.preview_near.pop_back();
                    }
                    insert_bounded(&mut self.preview_near, (at, n.curvature));
                }
            } else {
                self.update(0, 0, f.offset_m, p.r_offset, p.gain_offset);
                self.update(1, 2, f.heading_lines_rad, p.r_heading_lines, p.gain_heading_lines);
                self.update(2, 3, f.curvature_0, p.r_curvature, 1.0);
            }
            if f.far_m > 0.0 && f.curvature_far.is_finite() && f.curvature_far != 0.0 {
                insert_bounded(&mut self.far, (self.s_m + f.far_m, f.curvature_far));
            }
            if p.curvature_preview && f.curvature_10.is_finite() {
                insert_bounded(&mut self.preview, (self.s_m + PREVIEW_M, f.curvature_10));
            }
        }
    }
}

/// Inserts a (distance, curvature) reading into a queue of readings ahead, in order of position
/// (the lines' far end comes nearer and goes further from frame to frame, and an earlier, further
/// reading still tells of its point; a reading further than all is appended), dropping the
/// nearest when full: bounded, as a car standing still adds readings that it never reaches.
fn insert_bounded(q: &mut std::collections::VecDeque<(f64, f64)>, reading: (f64, f64)) {
    if q.len() == q.capacity() {
        q.pop_front();
    }
    let at = q.partition_point(|r| r.0 <= reading.0);
    q.insert(at, reading);
}

/// Drops the readings at the front of the queue that the car, at `s_m`, has reached, and returns
/// the latest of them.
fn take_reached(q: &mut std::collections::VecDeque<(f64, f64)>, s_m: f64) -> Option<f64> {
    let mut reached = None;
    while q.front().is_some_and(|r| r.0 <= s_m) {
        reached = q.pop_front().map(|r| r.1);
    }
    reached
}

/// What the perceiver gives for one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Perceived {
    /// Two ego-lane lines were found in this frame.
    pub valid: bool,
    /// The heading the controllers get, rad (per the estimator).
    pub heading_rad: f64,
    /// The pose head's heading of this frame alone, rad.
    pub heading_pose_rad: f64,
    /// The offset the controllers get, m (per the estimator).
    pub offset_m: f64,
    /// The paper's 8-frame average of the offset, m.
    pub offset_avg_m: f64,
    /// Curvature at the car and 10 m ahead, 1/m (8-frame averages; at the car the Kalman
    /// filter's once it runs).
    pub curvature_0: f64,
    pub curvature_10: f64,
    /// The sharpest curvature seen ahead and not yet reached, 1/m (`LaneKalman::sharpest_ahead`;
    /// NaN without the Kalman estimator or before it sees one).
    pub curvature_ahead: f64,
    /// The estimator that produced heading_rad and offset_m (Kalman falls back to the paper's
    /// until it has ego motion and a first frame with two lines).
    pub estimator: LaneEstimator,
}

/// The stateful per-frame perceiver (see the module documentation).
#[derive(Debug, Clone)]
pub struct Perceiver {
    pub estimator: LaneEstimator,
    avg: LaneAverager,
    kalman: LaneKalman,
    last: Perceived,
    have_geometry: bool,
    /// Running mean of the lane width of frames with both lines, m (for single-line frames and
    /// the width gate).
    lane_width_m: Option<f64>,
    /// Two-line frames in a row that the width gate refused.
    width_refused: u32,
}

/// After this many two-line frames in a row (a second at 30 Hz) refused by the width gate, the
/// lane's width is taken to have changed and the running mean restarts from the frame's.
const WIDTH_RESTART_FRAMES: u32 = 30;

impl Perceiver {
    /// `average`: frames of the paper's average (LaneParams::average, 8).
    pub fn new(estimator: LaneEstimator, average: usize, kalman: KalmanParams) -> Perceiver {
        Perceiver {
            estimator,
            avg: LaneAverager::new(average),
            kalman: LaneKalman::new(kalman),
            last: Perceived::default(),
            have_geometry: false,
            lane_width_m: None,
            width_refused: 0,
        }
    }

    /// The Kalman filter's curvature at the car, once it has started.
    pub fn kalman_curvature(&self) -> Option<f64> {
        self.kalman.started().then(|| self.kalman.state()[2])
    }

    /// One frame taken at `t_ns` (frames in time order): its lane fit, its pose-head heading and
    /// the ego's motion at that time, if known. A non-finite pose heading is not used (the last
    /// valid one is kept).
    pub fn update(
        &mut self,
        t_ns: u64,
        lanes: &FrameLanes,
        heading_pose_rad: f64,
        ego: Option<&EgoMotion>,
    ) -> Perceived {
        let pose = if heading_pose_rad.is_finite() {
            heading_pose_rad
        } else {
            self.last.heading_pose_rad
        };
        let lanes_ok = lanes.has_lane();
        let mut l = *lanes;
        l.valid = lanes_ok;
        let mut out = self.last;
        out.valid = lanes_ok;
        out.heading_pose_rad = pose;
        if let Some([o, k0, k10]) = self.avg.push(&l) {
            out.offset_avg_m = o;
            out.curvature_0 = k0;
            out.curvature_10 = k10;
            self.have_geometry = true;
        }
        let ego = ego.filter(|e| e.is_finite());
        out.estimator = LaneEstimator::Paper;
        out.curvature_ahead = f64::NAN;
        out.heading_rad = pose;
        out.offset_m = out.offset_avg_m;
        let gate_w = self.kalman.params.gate_lane_width_m;
        let mut wrong_width = lanes_ok
            && gate_w > 0.0
            && self
                .lane_width_m
                .is_some_and(|m| (lanes.lane_width_m - m).abs() > gate_w);
        if wrong_width {
            self.width_refused += 1;
            if self.width_refused >= WIDTH_RESTART_FRAMES {
                self.lane_width_m = None;
                wrong_width = false;
            }
        }
        if lanes_ok && !wrong_width {
            self.width_refused = 0;
            if (2.0..=6.0).contains(&lanes.lane_width_m) {
                // A running mean: one frame's width is off by tenths where a line is misread.
                let w = lanes.lane_width_m;
                self.lane_width_m = Some(self.lane_width_m.map_or(w, |m| m + 0.05 * (w - m)));
            }
        }
        if self.estimator == LaneEstimator::Kalman {
            if let Some(ego) = ego {
                // A frame the width gate refused has two lines, so no single-line stand-in.
                l.valid = lanes_ok && !wrong_width;
                let one = self.single_line_frame(lanes);
                self.kalman
                    .step(t_ns, ego, one.as_ref().unwrap_or(&l), heading_pose_rad);
                if self.kalman.started() {
                    // The filter's curvature at the car too: with the preview it follows a change
                    // of curvature that the 8-frame average lags, and it is not frozen while the
                    // lines are out of view (held-out set A: MAE 0.0016 against 0.0024 1/m).
                    let [e, psi, kappa] = self.kalman.state();
                    out.offset_m = e;
                    out.heading_rad = psi;
                    out.curvature_0 = kappa;
                    out.curvature_ahead = self.kalman.sharpest_ahead();
                    out.estimator = LaneEstimator::Kalman;
                }
            }
        }
        if !self.have_geometry {
            out.offset_m = 0.0;
        }
        self.last = out;
        out
    }

    /// A frame with one line, as the filter's measurement of the centreline (a running filter
    /// only: one line does not start it).
    fn single_line_frame(&self, lanes: &FrameLanes) -> Option<FrameLanes> {
        if lanes.valid || !self.kalman.params.single_line || !self.kalman.started() {
            return None;
        }
        let (one, width) = (lanes.single?, self.lane_width_m?);
        let (offset_m, heading_lines_rad, curvature_0, curvature_10) = one.centreline(width);
        let f = FrameLanes {
            valid: true,
            offset_m,
            heading_lines_rad,
            curvature_0,
            curvature_10,
            lane_width_m: width,
            near: one.centreline_near(width),
            ..*lanes
        };
        [offset_m, heading_lines_rad, curvature_0, curvature_10]
            .iter()
            .all(|v| v.is_finite())
            .then_some(f)
    }
}

/// Timings of one frame's stages, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameTiming {
    pub decode_ms: f64,
    pub inference_ms: f64,
    pub postprocess_ms: f64,
}

/// The `/perception/lanes` message of each frame: the one home of its fields for `vpd infer`
/// and the closed loop's `--record`, so a recorded run and an inferred log read alike. It holds
/// the frame's own fit (polynomials, raw offset and curvatures, line heading, lane width) and the
/// estimator's output; a frame without two lines repeats the geometric fields of the last that had
/// them (LaneEstimate.proto).
#[derive(Debug, Clone, Default)]
pub struct LaneMessages {
    last: vpd_msgs::vpd::LaneEstimate,
}

impl LaneMessages {
    pub fn message(
        &mut self,
        t_ns: u64,
        lanes: &FrameLanes,
        p: &Perceived,
        road_type_probs: &[f64],
        timing: FrameTiming,
    ) -> vpd_msgs::vpd::LaneEstimate {
        use vpd_msgs::vpd::{LaneEstimate, LanePolynomial};
        let poly = |l: &crate::lanes::Line| LanePolynomial {
            c0: l.c0,
            c1: l.c1,
            c2: l.c2,
            points: l.points,
            x_min_m: l.x_min,
            x_max_m: l.x_max,
        };
        let mut est = if p.valid {
            LaneEstimate {
                heading_lines_rad: lanes.heading_lines_rad,
                left: Some(poly(&lanes.left)),
                right: Some(poly(&lanes.right)),
                lane_width_m: lanes.lane_width_m,
                offset_raw_m: lanes.offset_m,
                curvature_0_raw: lanes.curvature_0,
                curvature_10_raw: lanes.curvature_10,
                near_m: lanes.near.d_m,
                offset_near_m: lanes.near.offset_m,
                heading_near_rad: lanes.near.heading_rad,
                curvature_near: lanes.near.curvature,
                ..Default::default()
            }
        } else {
            self.last.clone()
        };
        est.timestamp = Some(vpd_msgs::timestamp(t_ns));
        est.valid = p.valid;
        est.heading_rad = p.heading_rad;
        est.heading_pose_rad = p.heading_pose_rad;
        est.offset_m = p.offset_m;
        est.offset_avg_m = p.offset_avg_m;
        est.curvature_0 = p.curvature_0;
        est.curvature_10 = p.curvature_10;
        est.estimator = p.estimator.to_string();
        est.road_type_probs = road_type_probs.to_vec();
        est.clusters = lanes.clusters;
        est.lines = lanes.lines();
        est.decode_ms = timing.decode_ms;
        est.inference_ms = timing.inference_ms;
        est.postprocess_ms = timing.postprocess_ms;
        if p.valid {
            self.last = est.clone();
        }
        est
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lanes::LaneNear;

    fn frame(offset: f64, heading: f64, curvature: f64) -> FrameLanes {
        FrameLanes {
            valid: true,
            offset_m: offset,
            heading_lines_rad: heading,
            curvature_0: curvature,
            curvature_10: curvature,
            ..Default::default()
        }
    }

    /// A car weaving on a straight road: e = A sin(w t), psi = e' / v. Noisy measurements.
    #[test]
    fn kalman_tracks_a_weaving_car_better_than_the_average() {
        let (v, a, w) = (20.0, 1.0, 2.0 * std::f64::consts::PI / 6.0);
        let mut rng = 12345u64;
        let mut noise = || {
            // xorshift, then a sum of uniforms: close enough to Gaussian for this test.
            let mut s = 0.0;
            for _ in 0..12 {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                s += (rng >> 11) as f64 / (1u64 << 53) as f64;
            }
            s - 6.0
        };
        let mut kal = Perceiver::new(LaneEstimator::Kalman, 8, KalmanParams::default());
        let mut pap = Perceiver::new(LaneEstimator::Paper, 8, KalmanParams::default());
        let (mut ek, mut ep, mut hk, mut hp) = (0.0, 0.0, 0.0, 0.0);
        let n = 400;
        for i in 0..n {
            let t = i as f64 * 0.05;
            let e = a * (w * t).sin();
            let psi = a * w * (w * t).cos() / v;
            let r = -a * w * w * (w * t).sin() / v;
            let ego = EgoMotion {
                speed_mps: v,
                yaw_rate_rps: r,
                lateral_speed_mps: 0.0,
            };
            let f = frame(e + 0.08 * noise(), psi + 0.02 * noise(), 0.002 * noise());
            let pose = psi + 0.015 * noise();
            let t_ns = (t * 1e9) as u64;
            let k = kal.update(t_ns, &f, pose, Some(&ego));
            let p = pap.update(t_ns, &f, pose, Some(&ego));
            assert_eq!(k.estimator, LaneEstimator::Kalman);
            assert_eq!(p.estimator, LaneEstimator::Paper);
            if i >= 40 {
                ek += (k.offset_m - e).abs();
                ep += (p.offset_m - e).abs();
                hk += (k.heading_rad - psi).abs();
                hp += (p.heading_rad - psi).abs();
            }
        }
        let m = (n - 40) as f64;
        let (ek, ep, hk, hp) = (ek / m, ep / m, hk / m, hp / m);
        assert!(ek < 0.6 * ep, "offset MAE kalman {ek} vs average {ep}");
        assert!(hk < 0.6 * hp, "heading MAE kalman {hk} vs pose {hp}");
        assert!(hk < 0.006, "heading MAE {hk}");
    }

    /// A straight into a 20 m arc (Track B's hairpin) at 14 m/s, the car following the road: the
    /// fit reads the curvature 10 m ahead (as a ramp over the 10 m it sees, as on Track B) but
    /// none yet at the car, and the lines are lost once the car is in the arc. With the preview
    /// the heading predicted through the arc stays right.
    #[test]
    fn the_curvature_preview_carries_the_heading_into_an_arc() {
        let run = |preview: bool| {
            let params = KalmanParams {
                curvature_preview: preview,
                ..Default::default()
            };
            let mut kal = Perceiver::new(LaneEstimator::Kalman, 8, params);
            let (v, dt, arc_at) = (14.0, 1.0 / 30.0, 50.0);
            let kappa = |s: f64| if s >= arc_at { -0.05 } else { 0.0 };
            let mut worst: f64 = 0.0;
            for i in 0..150 {
                let s = v * dt * i as f64;
                let ego = EgoMotion {
                    speed_mps: v,
                    yaw_rate_rps: v * kappa(s),
                    lateral_speed_mps: 0.0,
                };
                let mut f = frame(0.0, 0.0, 0.0);
                f.curvature_10 = (0..10).map(|d| kappa(s + 5.0 + d as f64)).sum::<f64>() / 10.0;
                f.valid = s < arc_at;
                let k = kal.update((i as f64 * dt * 1e9) as u64, &f, f64::NAN, Some(&ego));
                worst = worst.max(k.heading_rad.abs());
            }
            worst
        };
        let (with, without) = (run(true), run(false));
        // Measured: 0.089 rad at the worst frame (the gate holds the first previews of the
        // step back) against 0.98 rad without (the curvature state stays at the straight's 0).
        assert!(with < 0.12, "heading error with the preview: {with}");
        assert!(without > 0.5, "without it the filter's curvature lags: {without}");
    }

    /// A car holding 0.3 m left of the centre of a 33 m left arc, 0.02 rad off its direction; the
    /// lines seen from 3.5 m ahead. Read there through the filter's curvature, the state at the
    /// car comes out right, although the frames' own values at the car are wrong (0 and 0):
    /// the measurement model's d and d^2 terms carry the offset and heading back to the car.
    #[test]
    fn the_state_at_the_car_is_read_through_the_curvature_from_where_the_lines_are_seen() {
        let (e, psi, kappa, d, v, dt) = (0.3, 0.02, 0.03, 3.5, 14.0, 1.0 / 30.0);
        let run = |near: bool| {
            let params = KalmanParams {
                near,
                ..Default::default()
            };
            let mut kal = Perceiver::new(LaneEstimator::Kalman, 8, params);
            let ego = EgoMotion {
                speed_mps: v,
                yaw_rate_rps: v * kappa,
                // e' = v psi + v_y = 0: the car keeps its offset.
                lateral_speed_mps: -v * psi,
            };
            let mut f = frame(0.0, 0.0, kappa);
            f.near = LaneNear {
                d_m: d,
                offset_m: e + psi * d - 0.5 * kappa * d * d,
                heading_rad: psi - kappa * d,
                curvature: kappa,
            };
            let mut out = Perceived::default();
            for i in 0..90 {
                out = kal.update((i as f64 * dt * 1e9) as u64, &f, f64::NAN, Some(&ego));
            }
            (out.offset_m, out.heading_rad, out.curvature_0)
        };
        let (o, h, k) = run(true);
        assert!(
            (o - e).abs() < 0.02 && (h - psi).abs() < 0.003 && (k - kappa).abs() < 1e-3,
            "{o} {h} {k}"
        );
        // Reading the frames' values at the car instead gives about those.
        let (o, h, _) = run(false);
        assert!((o - e).abs() > 0.2 && (h - psi).abs() > 0.01, "{o} {h}");
    }

    /// 40 frames of a straight at 15 m/s, 20 Hz, frame i reading (far_m, curvature_far) =
    /// `far(i)` (None: no far reading): the curve-speed limit's `curvature_ahead` of each.
    fn curvature_ahead_run(far: impl Fn(usize) -> Option<(f64, f64)>) -> Vec<f64> {
        let mut kal = Perceiver::new(LaneEstimator::Kalman, 8, KalmanParams::default());
        let (v, dt) = (15.0, 0.05);
        let ego = EgoMotion {
            speed_mps: v,
            yaw_rate_rps: 0.0,
            lateral_speed_mps: 0.0,
        };
        (0..40)
            .map(|i| {
                let mut f = frame(0.0, 0.0, 0.0);
                if let Some(r) = far(i) {
                    (f.far_m, f.curvature_far) = r;
                }
                let t = (i as f64 * dt * 1e9) as u64;
                kal.update(t, &f, f64::NAN, Some(&ego)).curvature_ahead
            })
            .collect()
    }

    /// A corner read at the far end of the lines in one frame only (the model's far pixels come
    /// and go) is kept for the curve-speed limit until the car reaches it, and then dropped.
    #[test]
    fn a_corner_seen_once_ahead_is_remembered_until_the_car_gets_there() {
        let ahead = curvature_ahead_run(|i| match i {
            2 => Some((20.0, 0.07)),
            3.. => Some((20.0, 0.01)),
            _ => None,
        });
        assert!(ahead[1].is_nan(), "nothing seen yet: {ahead:?}");
        // Seen in frame 2 (the filter started in frame 0, so the car is at 1.5 m) at 21.5 m: held
        // through frame 29 (21.75 m driven), and the gentler curvatures seen since after it.
        assert!(ahead[2..=28].iter().all(|&k| k == 0.07), "{ahead:?}");
        assert!(ahead[30..].iter().all(|&k| k == 0.01), "{ahead:?}");
    }

    /// The lines' far end comes nearer in a bend: a corner read close ahead after a gentler one
    /// read further ahead is let go once the car passes it, not held until the car reaches the
    /// further point (the queue is kept in order of position).
    #[test]
    fn a_nearer_corner_read_later_is_let_go_where_the_car_passes_it() {
        let ahead = curvature_ahead_run(|i| match i {
            2 => Some((20.0, 0.05)),
            3 => Some((5.0, 0.09)),
            _ => None,
        });
        // The car is at 0.75 m a frame after frame 0: the 0.09 read in frame 3 applies at 7.25 m
        // (frame 9.7), the 0.05 of frame 2 at 21.5 m (frame 28.7).
        assert!(ahead[3..=9].iter().all(|&k| k == 0.09), "{ahead:?}");
        assert!(ahead[10..=28].iter().all(|&k| k == 0.05), "{ahead:?}");
        assert!(ahead[29..].iter().all(|k| k.is_nan()), "{ahead:?}");
    }

    /// A straight into a 20 m arc whose start the fit did not preview (curvature 10 m ahead read
    /// as 0), the inner line out of view in the arc: the outer line alone keeps the estimate.
    #[test]
    fn one_line_keeps_the_estimate_where_the_other_leaves_the_view() {
        use crate::lanes::{LineSide, SingleLine};
        let run = |single_line: bool| {
            let params = KalmanParams {
                single_line,
                ..Default::default()
            };
            let mut kal = Perceiver::new(LaneEstimator::Kalman, 8, params);
            let (v, dt, arc_at, kappa) = (14.0, 1.0 / 30.0, 50.0, -0.05);
            let mut worst: f64 = 0.0;
            for i in 0..150 {
                let s = v * dt * i as f64;
                let in_arc = s >= arc_at;
                let ego = EgoMotion {
                    speed_mps: v,
                    yaw_rate_rps: if in_arc { v * kappa } else { 0.0 },
                    lateral_speed_mps: 0.0,
                };
                let mut f = FrameLanes {
                    lane_width_m: 4.0,
                    ..frame(0.0, 0.0, 0.0)
                };
                if in_arc {
                    // The outer (left) line, concentric, half a lane outside the centreline.
                    let k_line = kappa / (1.0 - kappa * 2.0);
                    f.valid = false;
                    f.single = Some(SingleLine {
                        side: LineSide::Left,
                        line: Default::default(),
                        y_m: 2.0,
                        slope: 0.0,
                        curvature_0: k_line,
                        curvature_10: k_line,
                        near_m: 0.0,
                        near_y_m: 2.0,
                        near_slope: 0.0,
                        near_curvature: k_line,
                    });
                }
                let k = kal.update((i as f64 * dt * 1e9) as u64, &f, f64::NAN, Some(&ego));
                worst = worst.max(k.heading_rad.abs());
            }
            worst
        };
        let (with, without) = (run(true), run(false));
        // Measured: 0.25 rad at the worst frame with the line (the gate holds the line's
        // heading and curvature back for `reset_after` frames, then takes them) against 0.98 rad
        // dead-reckoning on the straight's curvature. A smaller reset_after keeps this lower but
        // was worse on the held-out logs (heading MAE 0.0065 against 0.0046 at 3 frames, set B).
        assert!(with < 0.3, "heading error with one line: {with}");
        assert!(without > 0.5, "without it the heading drifts: {without}");
    }

    /// In a 20 m arc the fit reads a chord for half a second: lines slanting off, 2.5 m apart
    /// in a 4 m lane, the offset 0.9 m short. With the lane-width gate the filter predicts
    /// through those frames on the ego motion; without, it takes the short offsets (each under
    /// `gate_min_offset_m`).
    #[test]
    fn a_fit_narrower_than_the_lane_gives_no_offset() {
        let run = |gate_lane_width_m: f64| {
            let params = KalmanParams {
                gate_lane_width_m,
                ..Default::default()
            };
            let mut kal = Perceiver::new(LaneEstimator::Kalman, 8, params);
            let (v, dt, kappa) = (16.0, 1.0 / 30.0, -0.05);
            let ego = EgoMotion {
                speed_mps: v,
                yaw_rate_rps: v * kappa,
                lateral_speed_mps: 0.0,
            };
            let mut worst: f64 = 0.0;
            for i in 0..90 {
                let chord = (60..75).contains(&i);
                let f = if chord {
                    FrameLanes {
                        lane_width_m: 2.5,
                        ..frame(-0.9, 0.3, 0.002)
                    }
                } else {
                    FrameLanes {
                        lane_width_m: 4.0,
                        ..frame(0.0, 0.0, kappa)
                    }
                };
                let k = kal.update((i as f64 * dt * 1e9) as u64, &f, 0.0, Some(&ego));
                if i >= 60 {
                    worst = worst.max(k.offset_m.abs());
                }
            }
            worst
        };
        let (with, without) = (run(0.5), run(0.0));
        // Measured: 0 m with the gate, 0.71 m without.
        assert!(with < 0.1, "offset error with the width gate: {with}");
        assert!(without > 0.5, "without it the chord's offset is taken: {without}");
    }

    #[test]
    fn kalman_settings_change_named_parameters_and_refuse_unknown_ones() {
        let set: KalmanSettings = "curvature_preview=false, r_offset=0.2".parse().unwrap();
        let p = set.apply(KalmanParams::default()).unwrap();
        assert!(!p.curvature_preview && p.r_offset == 0.2 && p.single_line);
        let e = "curvature_previw=false".parse::<KalmanSettings>().unwrap_err();
        assert!(e.contains("curvature_previw"), "{e}");
        assert!("r_offset=fast".parse::<KalmanSettings>().is_err());
        assert!(
            "single_line=1".parse::<KalmanSettings>().is_err(),
            "a bool, not a number"
        );
        assert!("".parse::<KalmanSettings>().unwrap().is_empty());
    }

    #[test]
    fn falls_back_without_ego_motion_and_ignores_non_finite() {
        let mut p = Perceiver::new(LaneEstimator::Kalman, 8, KalmanParams::default());
        let out = p.update(0, &frame(0.3, 0.01, 0.0), 0.02, None);
        assert_eq!(out.estimator, LaneEstimator::Paper);
        assert!((out.offset_m - 0.3).abs() < 1e-12 && (out.heading_rad - 0.02).abs() < 1e-12);
        let bad = FrameLanes {
            offset_m: f64::NAN,
            ..frame(0.0, 0.0, 0.0)
        };
        let out = p.update(50_000_000, &bad, f64::NAN, None);
        assert!(!out.valid);
        assert!(out.offset_m.is_finite() && out.heading_rad.is_finite(), "{out:?}");
        let ego = EgoMotion {
            speed_mps: f64::INFINITY,
            ..Default::default()
        };
        let out = p.update(100_000_000, &frame(0.3, 0.01, 0.0), 0.02, Some(&ego));
        assert_eq!(out.estimator, LaneEstimator::Paper);
    }

    #[test]
    fn an_outlier_is_gated_and_a_lasting_jump_resets() {
        let mut k = LaneKalman::new(KalmanParams::default());
        let ego = EgoMotion {
            speed_mps: 20.0,
            ..Default::default()
        };
        let mut t = 0u64;
        for _ in 0..40 {
            k.step(t, &ego, &frame(0.0, 0.0, 0.0), 0.0);
            t += 50_000_000;
        }
        // One frame fitted to the next lane's line, 3.5 m away: ignored.
        k.step(t, &ego, &frame(3.5, 0.0, 0.0), 0.0);
        assert!(k.state()[0].abs() < 0.05, "{:?}", k.state());
        // The car really is there (a lane change): after reset_after frames the filter follows.
        for _ in 0..KalmanParams::default().reset_after + 5 {
            t += 50_000_000;
            k.step(t, &ego, &frame(3.5, 0.0, 0.0), 0.0);
        }
        assert!((k.state()[0] - 3.5).abs() < 0.2, "{:?}", k.state());
    }

    #[test]
    fn a_shrunk_measurement_with_its_gain_is_unbiased() {
        // A pose head that reports 0.4 of the heading: with gain 0.4 the filter recovers it.
        let p = KalmanParams {
            gain_heading_pose: 0.4,
            r_heading_lines: 1e3,
            ..KalmanParams::default()
        };
        let mut k = LaneKalman::new(p);
        let ego = EgoMotion {
            speed_mps: 20.0,
            ..Default::default()
        };
        // Lines in the first frame only: then the pose head alone measures the heading.
        k.step(0, &ego, &frame(0.0, 0.0, 0.0), 0.4 * 0.02);
        let no_lines = FrameLanes::default();
        for i in 1..100u64 {
            k.step(i * 50_000_000, &ego, &no_lines, 0.4 * 0.02);
        }
        assert!((k.state()[1] - 0.02).abs() < 2e-3, "{:?}", k.state());
        let json: KalmanParams =
            serde_json::from_str(r#"{"gain_heading_pose": 0.4, "r_offset": 0.2}"#).unwrap();
        assert_eq!(
            (json.gain_heading_pose, json.r_offset, json.q_heading),
            (0.4, 0.2, KalmanParams::default().q_heading)
        );
        assert!(
            serde_json::from_str::<KalmanParams>(r#"{"gain": 1}"#).is_err(),
            "unknown keys are refused"
        );
    }

    #[test]
    fn estimator_names_round_trip() {
        for e in LaneEstimator::ALL {
            assert_eq!(e.name().parse::<LaneEstimator>().unwrap(), e);
        }
        assert!("kalmann".parse::<LaneEstimator>().is_err());
    }
}
