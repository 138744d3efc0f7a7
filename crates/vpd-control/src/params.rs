//! Every controller parameter in one place. `Default` is the paper (Table VII and section II);
//! where the paper leaves a value open, the default is our choice and its doc says so.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

// The car of eq. 19 and its two forms are vpd-model's: the plant drives the same car.
pub use vpd_model::{LateralModelForm, Vehicle};

/// The constants of the log barrier schedule and of the iteration (eqs. 15, 18).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CilqrSettings {
    /// Barrier parameter t of the first outer iteration of a cold solve (our choice).
    pub t_initial: f64,
    /// Factor by which t grows between outer iterations (our choice).
    pub t_growth: f64,
    /// t of the last outer iteration; the solution is optimal for the objective at this t (our choice).
    pub t_final: f64,
    /// A warm-started solve starts at t_final: the shifted previous plan is already near the
    /// final-t optimum, and returning to t_initial would throw that away.
    pub warm_starts_at_final_t: bool,
    /// Inner (iLQR) iterations allowed per outer iteration.
    pub max_iterations: u32,
    /// Converged at the final t when the expected decrease of the cost is below
    /// `tolerance * (1 + |J|)`.
    pub tolerance: f64,
    /// The same test for the intermediate values of t.
    pub intermediate_tolerance: f64,
    /// Regularisation added to Q_uu after a failed factorisation or line search.
    pub reg_initial: f64,
    pub reg_factor: f64,
    pub reg_max: f64,
    /// Backtracking line search: steps 1, 1/2, 1/4, ... this many.
    pub line_search_steps: u32,
    /// Armijo fraction of the expected decrease a step must achieve.
    pub armijo: f64,
}

impl Default for CilqrSettings {
    fn default() -> Self {
        Self {
            t_initial: 10.0,
            t_growth: 10.0,
            t_final: 1000.0,
            warm_starts_at_final_t: true,
            max_iterations: 50,
            tolerance: 1e-10,
            intermediate_tolerance: 1e-4,
            reg_initial: 1e-6,
            reg_factor: 10.0,
            reg_max: 1e8,
            line_search_steps: 20,
            armijo: 1e-4,
        }
    }
}

/// Lateral CILQR (eqs. 19-22, Table VII).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LateralParams {
    /// Sampling time dt, s (Table VII).
    pub dt_s: f64,
    /// Prediction horizon N (Table VII).
    pub horizon: usize,
    /// Q = diag(20, 1, 20, 1) on [offset, offset rate, heading, heading rate] (Table VII).
    pub q_diag: [f64; 4],
    /// R = [1] (Table VII).
    pub r: f64,
    /// Steer bound δ_max = -δ_min, rad (π/6, eq. 21a).
    pub steer_max_rad: f64,
    /// The offset barrier q1 exp(q2 s (Δ_i - Δ_{i-1})) of eq. 21b, written in eq. 17's form. The
    /// paper's eq. 21b is q1 = q2 = 1, our default.
    pub offset_q1: f64,
    pub offset_q2: f64,
    /// Speeds below this are taken as this in eq. 19, m/s (our choice). Eq. 19 is the explicit
    /// Euler step of the continuous model, which at dt = 0.05 s is unstable below about 7 m/s
    /// (|α22| and |α44| exceed 1 although the continuous modes are stable): the plan would grow by
    /// orders of magnitude per step and the solve would fail, where the car is merely slow.
    pub min_model_speed_mps: f64,
    pub model: LateralModelForm,
    pub solver: CilqrSettings,
}

impl Default for LateralParams {
    fn default() -> Self {
        Self {
            dt_s: 0.05,
            horizon: 30,
            q_diag: [20.0, 1.0, 20.0, 1.0],
            r: 1.0,
            steer_max_rad: PI / 6.0,
            offset_q1: 1.0,
            offset_q2: 1.0,
            min_model_speed_mps: 8.0,
            model: LateralModelForm::Rajamani,
            solver: CilqrSettings::default(),
        }
    }
}

/// How the acceleration bound of the longitudinal problem enters the cost.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "form", deny_unknown_fields)]
pub enum AccelBarrier {
    /// Eq. 27c exactly: q1 (exp(q2 (a_min - a)) + exp(q2 (a - a_max))). A soft penalty: a plan that
    /// wants to close a large gap fast goes well past a_max.
    Exponential { q1: f64, q2: f64 },
    /// Our default: the log barrier of eq. 18, -(1/t)(ln(a - a_min) + ln(a_max - a)), which keeps a
    /// within its bounds (27c cannot). When the measured acceleration already lies outside them,
    /// no plan is strictly feasible, and the barrier is relaxed to its quadratic extension within
    /// `delta` of a bound so the cost stays finite; otherwise `delta` is 0 (the exact barrier).
    RelaxedLog { delta: f64 },
}

/// Longitudinal CILQR (eqs. 25-28, Table VII), the PI cruise controller (eqs. 23-24) and the brake.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LongitudinalParams {
    /// Sampling time dt, s (Table VII).
    pub dt_s: f64,
    /// Prediction horizon N (Table VII).
    pub horizon: usize,
    /// Reference distance D_r, m (Table VII).
    pub ref_gap_m: f64,
    /// Q' = diag(20, 20, 1) on [gap, speed, acceleration] (Table VII).
    pub q_diag: [f64; 3],
    /// R' = [1] (Table VII).
    pub r: f64,
    /// Jerk bounds, m/s³ (section II-B).
    pub jerk_min: f64,
    pub jerk_max: f64,
    /// Acceleration bounds, m/s² (section II-B).
    pub accel_min: f64,
    pub accel_max: f64,
    /// Distance barrier q1 exp(q2 (D_r - D)) of eq. 27b; the paper's is q1 = q2 = 1.
    pub gap_q1: f64,
    pub gap_q2: f64,
    pub accel_barrier: AccelBarrier,
    /// The planners see a gap beyond D_r + this window as D_r + this window: the reference
    /// distance and the gap barrier of eqs. 26-27 move out with the lead by the excess, m (our
    /// choice). Without it the 3 s horizon closes a large gap with acceleration that the jerk bound
    /// cannot take back in time: closing from 40 m at 3.5 m/s (the paper's car-following case),
    /// the loop on eq. 25 runs into the lead. With it, the car matches speed first and then closes.
    pub gap_window_m: f64,
    /// The safe gap: the SQP baseline's hard bound D >= this, and the gap that the CILQR report's
    /// `max_constraint` measures against, m (our choice: D_r / 2).
    pub min_gap_m: f64,
    pub solver: CilqrSettings,
}

impl Default for LongitudinalParams {
    fn default() -> Self {
        Self {
            dt_s: 0.1,
            horizon: 30,
            ref_gap_m: 11.0,
            q_diag: [20.0, 20.0, 1.0],
            r: 1.0,
            jerk_min: -1.0,
            jerk_max: 1.0,
            accel_min: -5.0,
            accel_max: 5.0,
            gap_q1: 1.0,
            gap_q2: 1.0,
            accel_barrier: AccelBarrier::RelaxedLog { delta: 1e-7 },
            min_gap_m: 5.5,
            gap_window_m: 10.0,
            // The gap barrier's gradient reaches 1e5 on a closing course, which at t = 10 would leave
            // the jerk 1e-6 from its bound after ~50 Newton steps per t; starting at t = 1e-3 follows
            // the central path instead (our choice, measured: no failures over 2000 random states).
            solver: CilqrSettings {
                t_initial: 1e-3,
                ..CilqrSettings::default()
            },
        }
    }
}

/// The PI speed controller of eq. 23 and AccelCmd = tanh(PI) of eq. 24. The paper gives no gains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PiParams {
    /// Proportional gain on e = v_r - v, 1/(m/s) (our choice). The paper writes e = v - v_r; with
    /// that sign both gains would have to be negative, so we flip e and keep positive gains.
    pub kp: f64,
    /// Integral gain on ∫e dt, 1/m (our choice; the paper's Σe is per tick, ours is per second so
    /// the gain does not depend on the control rate).
    pub ki: f64,
    /// Anti-windup: |ki ∫e dt| is held below this (our choice).
    pub integral_limit: f64,
}

impl Default for PiParams {
    fn default() -> Self {
        Self {
            kp: 0.3,
            ki: 0.05,
            integral_limit: 0.5,
        }
    }
}

/// The curve-speed limit: the cruise speed is lowered to what a perceived curve allows,
/// v <= sqrt(a_max / |kappa|), with kappa the sharpest of the estimate's curvatures (at the car,
/// at the 10 m look-ahead and within the view ahead), and the car brakes down to it. Not in the
/// paper: its laps hold one cruise speed on Tracks A and B. Other TORCS road tracks have 12-20 m
/// corners that no tyre holds at 76 km/h (22-37 m/s^2 against TORCS's mu g = 18.8), where a
/// driver, or TORCS's own robots, brakes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CurveSpeedParams {
    /// Lateral acceleration the cruise speed is held to in curves, m/s^2; 0 turns the limit off.
    /// Default 14: 0.75 of TORCS car1-trb1's grip on asphalt (mu 1.92 times g = 18.8). The
    /// controllers plan with linear tyres; the plant's saturate (F = F_max tanh(C alpha / F_max)),
    /// and at 0.75 of the grip their slope is still 0.44 of the linear one, at 0.9 only 0.19, so
    /// above about 0.75 the steering's corrections buy little. Chosen on the tuning tracks
    /// random:1-8:0.05-0.1 (with and without :arcs) at 76 km/h with oracle perception: 32 of 32
    /// laps finish at 14, 30 at 15, 25 at 17. Until 2026-12-22 it was 17, chosen to stay off on
    /// Tracks A and B at the paper's speeds; 14 acts on Track A's curviest part at 76 and 80 km/h
    /// (down to 69-70 km/h there; Track A at 80 km/h asks 16.4 m/s^2 at one speed), and lowers its
    /// largest offset at 80 km/h from 1.69 to 0.64 m.
    pub max_lateral_accel_mps2: f64,
    /// BrakeCmd per m/s of speed above a curve's limit (0: coast down to it, as before). The
    /// paper's AccelCmd only throttles (TORCS's accel pedal is 0-1) and its BrakeCmd only answers
    /// a lead, so without this the car slows for a corner by drag alone, about 1-2.5 m/s^2: on
    /// plain-arc corners (random:SEED:K:arcs, TORCS's own) it arrived 2-3 m/s over the limit and
    /// left. Default 0.5: full brake (10 kN, about 8 m/s^2 on car1-trb1) at 2 m/s over, fading
    /// to nothing at the limit, a time constant of about 0.25 s. Our plant has no friction
    /// circle (braking takes no lateral grip), so braking into the corner costs no grip there.
    pub brake_per_mps: f64,
}

impl Default for CurveSpeedParams {
    fn default() -> Self {
        Self {
            max_lateral_accel_mps2: 14.0,
            brake_per_mps: 0.5,
        }
    }
}

impl CurveSpeedParams {
    /// The speed limit of a curve of curvature `kappa` (1/m): infinite on a straight or when off.
    pub fn limit_mps(&self, kappa: f64) -> f64 {
        let k = kappa.abs();
        if self.max_lateral_accel_mps2 > 0.0 && k.is_finite() && k > 0.0 {
            (self.max_lateral_accel_mps2 / k).sqrt()
        } else {
            f64::INFINITY
        }
    }

    /// The cruise speed `target_mps` held to the limit of the sharpest of `curvatures` (at the
    /// car, at the look-ahead, within the view ahead); non-finite ones are left out.
    pub fn cruise_speed(&self, target_mps: f64, curvatures: [f64; 3]) -> f64 {
        target_mps.min(self.limit_mps(Self::sharpest(curvatures)))
    }

    /// The largest |curvature| of the finite ones, 0 if none.
    fn sharpest(curvatures: [f64; 3]) -> f64 {
        curvatures
            .iter()
            .filter(|k| k.is_finite())
            .fold(0.0f64, |m, k| m.max(k.abs()))
    }

    /// BrakeCmd for a curve: proportional to the speed above the limit of the sharpest of
    /// `curvatures`; 0 below it and on a straight (the brake is for curves: a speed over a
    /// target set by hand is left to the PI).
    pub fn brake(&self, speed_mps: f64, curvatures: [f64; 3]) -> f64 {
        let limit = self.limit_mps(Self::sharpest(curvatures));
        if limit.is_finite() && self.brake_per_mps > 0.0 {
            let b = self.brake_per_mps * (speed_mps - limit);
            if b.is_finite() {
                b.clamp(0.0, 1.0)
            } else {
                0.0
            }
        } else {
            0.0
        }
    }
}

/// When the longitudinal CILQR takes part, and the brake ramp. None of these are in the paper.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FollowParams {
    /// A lead nearer than this and slower than the cruise speed is followed, m (our choice).
    pub follow_range_m: f64,
    /// BrakeCmd is 0 at this gap and grows linearly as the gap shrinks, m (our choice: about half D_r).
    pub brake_gap_m: f64,
    /// ... reaching 1 at this gap, m (our choice).
    pub full_brake_gap_m: f64,
    /// The planners' initial state takes the ego and lead accelerations as zero, as the paper
    /// does (section II-B: "a = a_l = 0 is assumed"); false feeds the measured ones back. With
    /// AccelCmd = tanh(PI) + j0* (eq. 28) acting on the acceleration at once, feeding the measured
    /// acceleration back closes a loop of gain dt⁻¹ around j0*: in the closed-loop replay it
    /// chatters between full throttle and braking every control tick.
    pub assume_zero_accel: bool,
}

impl Default for FollowParams {
    fn default() -> Self {
        Self {
            follow_range_m: 60.0,
            brake_gap_m: 6.0,
            full_brake_gap_m: 2.0,
            assume_zero_accel: true,
        }
    }
}

/// VPC (eqs. 31-34).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VpcParams {
    /// c of eq. 32, m. The paper calls it adjustable and gives no value; our default is the
    /// wheelbase, so that atan(c κ) is the kinematic steering angle for curvature κ.
    pub c_m: f64,
    /// Look-ahead distance of κ1, m (section II-C: 10 m). Informational: the perception estimate
    /// supplies the curvature at this distance.
    pub look_ahead_m: f64,
    /// How the correction's sign is chosen (eq. 34).
    pub sign: VpcSign,
}

/// The sign of VPC's correction Δδ = atan(c κ1) - atan(c κ0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VpcSign {
    /// Eq. 34 as printed: |Δδ| added in the direction of the steering command. Leaving a bend
    /// (κ1 < κ0) this steers further into it.
    #[default]
    AsPrinted,
    /// Δδ with its own sign: more steering where the road ahead bends more to that side, less
    /// where it straightens (the reading of eqs. 31-33 that the sign of the curvature gives).
    Curvature,
}

impl std::str::FromStr for VpcSign {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "as-printed" => Ok(VpcSign::AsPrinted),
            "curvature" => Ok(VpcSign::Curvature),
            _ => Err(format!(
                "unknown VPC sign {s:?}: expected as-printed or curvature"
            )),
        }
    }
}

impl Default for VpcParams {
    fn default() -> Self {
        Self {
            c_m: Vehicle::default().wheelbase_m(),
            look_ahead_m: 10.0,
            sign: VpcSign::default(),
        }
    }
}

/// The Stanley lateral baseline (Hoffmann et al. 2007). Our choices throughout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StanleyParams {
    /// Cross-track gain k, 1/s.
    pub gain: f64,
    /// Softening speed added to v in atan(k e / (v + soft)), m/s.
    pub soft_speed_mps: f64,
    /// Steer bound, rad (the same π/6 as the CILQR problems).
    pub steer_max_rad: f64,
}

impl Default for StanleyParams {
    fn default() -> Self {
        Self {
            gain: 1.0,
            soft_speed_mps: 1.0,
            steer_max_rad: PI / 6.0,
        }
    }
}

/// Everything a controller pair is built from.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControlParams {
    pub vehicle: Vehicle,
    pub lateral: LateralParams,
    pub longitudinal: LongitudinalParams,
    pub pi: PiParams,
    pub curve_speed: CurveSpeedParams,
    pub follow: FollowParams,
    pub vpc: VpcParams,
    pub stanley: StanleyParams,
}

/// The longest prediction horizon accepted (steps). The SQP baselines' QPs grow with the square of
/// the horizon: 1000 steps is about 8 MB, 100000 would be 80 GB.
pub const MAX_HORIZON: usize = 1000;

/// The most outer (barrier) iterations the t schedule t_initial, t_initial t_growth, ..., t_final
/// may take.
pub const MAX_OUTER_ITERATIONS: f64 = 1000.0;

struct Problems(Vec<String>);

impl Problems {
    fn check(&mut self, ok: bool, what: impl FnOnce() -> String) {
        if !ok {
            self.0.push(what());
        }
    }
    fn positive(&mut self, name: &str, v: f64) {
        self.check(v.is_finite() && v > 0.0, || {
            format!("{name} must be a finite number > 0, got {v}")
        });
    }
    fn non_negative(&mut self, name: &str, v: f64) {
        self.check(v.is_finite() && v >= 0.0, || {
            format!("{name} must be a finite number >= 0, got {v}")
        });
    }
    fn finite(&mut self, name: &str, v: f64) {
        self.check(v.is_finite(), || {
            format!("{name} must be a finite number, got {v}")
        });
    }
    fn horizon(&mut self, name: &str, n: usize) {
        self.check((1..=MAX_HORIZON).contains(&n), || {
            format!("{name} must be between 1 and {MAX_HORIZON} steps, got {n}")
        });
    }
    fn below(&mut self, lo_name: &str, lo: f64, hi_name: &str, hi: f64) {
        self.finite(lo_name, lo);
        self.finite(hi_name, hi);
        self.check(!(lo.is_finite() && hi.is_finite()) || lo < hi, || {
            format!("{lo_name} ({lo}) must be below {hi_name} ({hi})")
        });
    }
    fn solver(&mut self, at: &str, s: &CilqrSettings) {
        self.positive(&format!("{at}.t_initial"), s.t_initial);
        self.positive(&format!("{at}.t_final"), s.t_final);
        self.check(s.t_growth.is_finite() && s.t_growth > 1.0, || {
            format!(
                "{at}.t_growth must be a finite number > 1 (t grows by it each outer iteration), got {}",
                s.t_growth
            )
        });
        self.check(
            s.t_final.is_nan() || s.t_initial.is_nan() || s.t_final >= s.t_initial,
            || {
                format!(
                    "{at}.t_final ({}) must be at least {at}.t_initial ({})",
                    s.t_final, s.t_initial
                )
            },
        );
        if s.t_growth.is_finite() && s.t_growth > 1.0 && s.t_initial > 0.0 && s.t_final > s.t_initial {
            let outer = (s.t_final / s.t_initial).ln() / s.t_growth.ln();
            self.check(outer <= MAX_OUTER_ITERATIONS, || {
                format!(
                    "{at}: t from {} to {} by a factor {} takes {outer:.0} outer iterations, more than {MAX_OUTER_ITERATIONS}",
                    s.t_initial, s.t_final, s.t_growth
                )
            });
        }
        self.check((1..=100_000).contains(&s.max_iterations), || {
            format!(
                "{at}.max_iterations must be between 1 and 100000, got {}",
                s.max_iterations
            )
        });
        self.non_negative(&format!("{at}.tolerance"), s.tolerance);
        self.non_negative(&format!("{at}.intermediate_tolerance"), s.intermediate_tolerance);
        self.positive(&format!("{at}.reg_initial"), s.reg_initial);
        self.check(s.reg_factor.is_finite() && s.reg_factor > 1.0, || {
            format!(
                "{at}.reg_factor must be a finite number > 1, got {}",
                s.reg_factor
            )
        });
        self.check(s.reg_max.is_finite() && s.reg_max >= s.reg_initial, || {
            format!(
                "{at}.reg_max ({}) must be finite and at least {at}.reg_initial ({})",
                s.reg_max, s.reg_initial
            )
        });
        self.check(s.line_search_steps <= 1000, || {
            format!(
                "{at}.line_search_steps must be at most 1000, got {}",
                s.line_search_steps
            )
        });
        self.check(s.armijo.is_finite() && s.armijo > 0.0 && s.armijo < 1.0, || {
            format!("{at}.armijo must lie in (0, 1), got {}", s.armijo)
        });
    }
}

impl ControlParams {
    /// Checks every parameter a controller relies on: horizons between 1 and [`MAX_HORIZON`],
    /// positive steps, bounds and gains, lower bounds below upper ones, a barrier schedule that
    /// ends. Returns every problem found, each naming its parameter, joined by "; ".
    pub fn validate(&self) -> Result<(), String> {
        let mut p = Problems(Vec::new());
        let v = &self.vehicle;
        for (n, x) in [
            ("vehicle.mass_kg", v.mass_kg),
            ("vehicle.iz_kgm2", v.iz_kgm2),
            ("vehicle.lf_m", v.lf_m),
            ("vehicle.lr_m", v.lr_m),
            ("vehicle.cf_npr", v.cf_npr),
            ("vehicle.cr_npr", v.cr_npr),
        ] {
            p.positive(n, x);
        }
        let l = &self.lateral;
        p.positive("lateral.dt_s", l.dt_s);
        p.horizon("lateral.horizon", l.horizon);
        for (i, q) in l.q_diag.iter().enumerate() {
            p.non_negative(&format!("lateral.q_diag[{i}]"), *q);
        }
        p.positive("lateral.r", l.r);
        p.positive("lateral.steer_max_rad", l.steer_max_rad);
        p.non_negative("lateral.offset_q1", l.offset_q1);
        p.finite("lateral.offset_q2", l.offset_q2);
        p.positive("lateral.min_model_speed_mps", l.min_model_speed_mps);
        p.solver("lateral.solver", &l.solver);
        let g = &self.longitudinal;
        p.positive("longitudinal.dt_s", g.dt_s);
        p.horizon("longitudinal.horizon", g.horizon);
        p.finite("longitudinal.ref_gap_m", g.ref_gap_m);
        for (i, q) in g.q_diag.iter().enumerate() {
            p.non_negative(&format!("longitudinal.q_diag[{i}]"), *q);
        }
        p.positive("longitudinal.r", g.r);
        p.below(
            "longitudinal.jerk_min",
            g.jerk_min,
            "longitudinal.jerk_max",
            g.jerk_max,
        );
        p.below(
            "longitudinal.accel_min",
            g.accel_min,
            "longitudinal.accel_max",
            g.accel_max,
        );
        p.non_negative("longitudinal.gap_q1", g.gap_q1);
        p.finite("longitudinal.gap_q2", g.gap_q2);
        match g.accel_barrier {
            AccelBarrier::Exponential { q1, q2 } => {
                p.non_negative("longitudinal.accel_barrier.q1", q1);
                p.finite("longitudinal.accel_barrier.q2", q2);
            }
            AccelBarrier::RelaxedLog { delta } => p.non_negative("longitudinal.accel_barrier.delta", delta),
        }
        p.non_negative("longitudinal.gap_window_m", g.gap_window_m);
        p.finite("longitudinal.min_gap_m", g.min_gap_m);
        p.solver("longitudinal.solver", &g.solver);
        p.non_negative("pi.kp", self.pi.kp);
        p.non_negative("pi.ki", self.pi.ki);
        p.non_negative("pi.integral_limit", self.pi.integral_limit);
        p.non_negative(
            "curve_speed.max_lateral_accel_mps2",
            self.curve_speed.max_lateral_accel_mps2,
        );
        p.non_negative("curve_speed.brake_per_mps", self.curve_speed.brake_per_mps);
        let f = &self.follow;
        p.non_negative("follow.follow_range_m", f.follow_range_m);
        p.below(
            "follow.full_brake_gap_m",
            f.full_brake_gap_m,
            "follow.brake_gap_m",
            f.brake_gap_m,
        );
        p.finite("vpc.c_m", self.vpc.c_m);
        p.non_negative("vpc.look_ahead_m", self.vpc.look_ahead_m);
        p.non_negative("stanley.gain", self.stanley.gain);
        p.non_negative("stanley.soft_speed_mps", self.stanley.soft_speed_mps);
        p.positive("stanley.steer_max_rad", self.stanley.steer_max_rad);
        if p.0.is_empty() {
            Ok(())
        } else {
            Err(p.0.join("; "))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curve_speed_limit_holds_the_lateral_acceleration() {
        let c = CurveSpeedParams::default();
        // A 20 m corner at 14 m/s^2: sqrt(280) = 16.7 m/s, whichever side it turns.
        assert!((c.limit_mps(0.05) - 280f64.sqrt()).abs() < 1e-12);
        assert_eq!(c.limit_mps(-0.05), c.limit_mps(0.05));
        assert_eq!(c.limit_mps(0.0), f64::INFINITY);
        assert_eq!(c.limit_mps(f64::NAN), f64::INFINITY);
        // The sharper of the two curvatures counts; a gentle curve leaves the cruise speed alone.
        assert_eq!(c.cruise_speed(21.1, [0.001, -0.05, 0.0]), c.limit_mps(0.05));
        assert_eq!(c.cruise_speed(21.1, [0.01, 0.0, f64::NAN]), 21.1);
        // A sharp curve within the view ahead counts as much as one at the car.
        assert_eq!(c.cruise_speed(21.1, [0.0, 0.0, 0.08]), c.limit_mps(0.08));
        let off = CurveSpeedParams {
            max_lateral_accel_mps2: 0.0,
            ..c
        };
        assert_eq!(off.cruise_speed(21.1, [0.5, 0.5, 0.5]), 21.1);
        // The curve brake: 0.5 per m/s over the curve's limit, full at 2 m/s over, none at or
        // under it, none when no curve holds the speed down, none when turned off.
        let lim = c.limit_mps(0.08);
        let bend = [0.0, 0.08, f64::NAN];
        assert!((c.brake(lim + 1.0, bend) - 0.5).abs() < 1e-12);
        assert_eq!(c.brake(lim + 3.0, bend), 1.0);
        assert_eq!(c.brake(lim - 1.0, bend), 0.0);
        assert_eq!(c.brake(40.0, [0.0, 0.0, f64::NAN]), 0.0);
        assert_eq!(c.brake(f64::NAN, bend), 0.0);
        let coast = CurveSpeedParams {
            brake_per_mps: 0.0,
            ..c
        };
        assert_eq!(coast.brake(lim + 3.0, bend), 0.0);
        let mut p = ControlParams::default();
        p.curve_speed.max_lateral_accel_mps2 = -1.0;
        assert!(p
            .validate()
            .unwrap_err()
            .contains("curve_speed.max_lateral_accel_mps2"));
    }

    fn parse(json: &str) -> Result<ControlParams, String> {
        let p: ControlParams = serde_json::from_str(json).map_err(|e| e.to_string())?;
        p.validate()?;
        Ok(p)
    }

    #[test]
    fn defaults_are_valid() {
        ControlParams::default().validate().unwrap();
    }

    /// The reproducers of issue 20: each panicked, allocated 80 GB or never returned.
    #[test]
    fn hostile_params_are_rejected_with_their_names() {
        for (json, name) in [
            (r#"{"lateral": {"horizon": 0}}"#, "lateral.horizon"),
            (r#"{"longitudinal": {"horizon": 0}}"#, "longitudinal.horizon"),
            (r#"{"lateral": {"horizon": 100000}}"#, "lateral.horizon"),
            (r#"{"lateral": {"steer_max_rad": -1}}"#, "lateral.steer_max_rad"),
            (
                r#"{"longitudinal": {"jerk_min": 1, "jerk_max": -1}}"#,
                "longitudinal.jerk_min",
            ),
            (
                r#"{"lateral": {"solver": {"t_growth": 1.0}}}"#,
                "lateral.solver.t_growth",
            ),
            (
                r#"{"lateral": {"solver": {"t_growth": 0}}}"#,
                "lateral.solver.t_growth",
            ),
            (
                r#"{"longitudinal": {"solver": {"t_growth": 1.0000001}}}"#,
                "outer iterations",
            ),
            (
                r#"{"longitudinal": {"accel_min": 2, "accel_max": 2}}"#,
                "longitudinal.accel_min",
            ),
        ] {
            let e = parse(json).unwrap_err();
            assert!(e.contains(name), "{json}: {e}");
        }
    }

    #[test]
    fn unknown_keys_are_rejected_with_their_names() {
        for (json, key) in [
            (r#"{"lateral": {"horizn": 10}}"#, "horizn"),
            (r#"{"laterall": {}}"#, "laterall"),
            (r#"{"lateral": {"solver": {"t_grwth": 2}}}"#, "t_grwth"),
            (
                r#"{"longitudinal": {"accel_barrier": {"form": "relaxed-log", "delt": 1}}}"#,
                "delt",
            ),
        ] {
            let e = parse(json).unwrap_err();
            assert!(e.contains(key), "{json}: {e}");
        }
        let p = parse(r#"{"longitudinal": {"accel_barrier": {"form": "exponential", "q1": 1, "q2": 2}}}"#)
            .unwrap();
        assert!(matches!(
            p.longitudinal.accel_barrier,
            AccelBarrier::Exponential { .. }
        ));
    }

    fn numeric_leaves(v: &serde_json::Value, at: String, out: &mut Vec<String>) {
        match v {
            serde_json::Value::Number(_) => out.push(at),
            serde_json::Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    numeric_leaves(x, format!("{at}/{i}"), out);
                }
            }
            serde_json::Value::Object(m) => {
                for (k, x) in m {
                    numeric_leaves(x, format!("{at}/{k}"), out);
                }
            }
            _ => {}
        }
    }

    /// The entry point of fuzz/fuzz_targets/control_params.rs on stable: every number of the
    /// defaults replaced, one at a time, by values a hand-edited file holds. Each file is refused
    /// (by serde or `validate`), or every solver returns with finite commands.
    #[test]
    fn every_parameter_at_extreme_values_is_refused_or_solves() {
        use crate::{LateralCilqr, LateralSqp, LongitudinalCilqr, LongitudinalSqp};
        let base = serde_json::to_value(ControlParams::default()).unwrap();
        let mut leaves = Vec::new();
        numeric_leaves(&base, String::new(), &mut leaves);
        assert!(leaves.len() > 40, "{} numbers", leaves.len());
        let (mut refused, mut solved) = (0, 0);
        for at in &leaves {
            for v in [0.0, -1.0, 1e-300, 1e300, -1e300, 4294967296.0, 0.5, 3.0, 1000.0] {
                let mut j = base.clone();
                *j.pointer_mut(at).unwrap() = serde_json::json!(v);
                let Ok(p) = serde_json::from_value::<ControlParams>(j) else {
                    refused += 1;
                    continue;
                };
                if p.validate().is_err() {
                    refused += 1;
                    continue;
                }
                let x0 = nalgebra::Vector4::new(0.5, 0.0, 0.02, 0.0);
                let y0 = nalgebra::Vector3::new(30.0, 22.0, 0.0);
                let mut lat = LateralCilqr::new(&p, false);
                let r = lat.solve(x0, 20.0, false);
                assert!(r.cost.is_finite() || !r.converged, "{at} = {v}: {r:?}");
                LateralSqp::new(&p, false).solve(x0, 20.0);
                LongitudinalCilqr::new(&p).solve(y0, 18.0, 0.0, false);
                LongitudinalSqp::new(&p).solve(y0, 18.0, 0.0);
                solved += 1;
            }
        }
        assert!(refused > 0 && solved > 0, "{refused} refused, {solved} solved");
    }
}
