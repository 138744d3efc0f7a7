//! Longitudinal control (section II-B, eqs. 23-28): the PI cruise controller, the car-following
//! problem with the lead speed as a measured disturbance, its CILQR controller, and the brake ramp.

use crate::barrier::{exp_barrier, log_box, relaxed_log_box, EXP_CAP};
use crate::cilqr::{Cilqr, CilqrProblem, SolveReport, StageExpansion};
use crate::controller::{ControlInput, LeadObservation, LongitudinalCommand, LongitudinalController};
use crate::objective::{plan_spec, write_plan, ObjectiveSpec, PlanSpec, TermSpec};
use crate::params::{
    AccelBarrier, ControlParams, CurveSpeedParams, FollowParams, LongitudinalParams, PiParams,
};
use crate::sqp::SqpPlanner;
use nalgebra::{SMatrix, SVector, Vector1, Vector3};

pub type LonState = Vector3<f64>;
pub type LonControl = Vector1<f64>;

/// A', B' and C'w' of eq. 25 (x' = [D, v, a], u' = j, w' = [0, v_l, a_l]).
pub fn longitudinal_model(
    dt: f64,
    lead_speed: f64,
    lead_accel: f64,
) -> (SMatrix<f64, 3, 3>, SVector<f64, 3>, SVector<f64, 3>) {
    #[rustfmt::skip]
    let a = SMatrix::<f64, 3, 3>::new(
        1.0, -dt, -0.5 * dt * dt,
        0.0, 1.0, dt,
        0.0, 0.0, 1.0,
    );
    let b = SVector::<f64, 3>::new(0.0, 0.0, dt);
    let c = SVector::<f64, 3>::new(dt * lead_speed + 0.5 * dt * dt * lead_accel, 0.0, 0.0);
    (a, b, c)
}

/// The car-following problem of eqs. 25-27 for one solve.
#[derive(Debug, Clone, Copy)]
pub struct LongitudinalProblem {
    pub a: SMatrix<f64, 3, 3>,
    pub b: SVector<f64, 3>,
    pub c: SVector<f64, 3>,
    pub x0: LonState,
    /// x'_r = [D_r, v_l, a_l], D_r moved out by the gap beyond `gap_window_m` (see there).
    pub x_ref: LonState,
    pub params: LongitudinalParams,
    /// The relaxation of the acceleration log barrier: 0 (exact) when x0's acceleration lies
    /// strictly within the bounds, the parameter's delta otherwise.
    pub accel_delta: f64,
}

impl LongitudinalProblem {
    pub fn new(params: &LongitudinalParams, x0: LonState, lead_speed: f64, lead_accel: f64) -> Self {
        let (a, b, c) = longitudinal_model(params.dt_s, lead_speed, lead_accel);
        let window_excess = (x0[0] - params.ref_gap_m - params.gap_window_m).max(0.0);
        let ref_gap = params.ref_gap_m + window_excess;
        let accel_delta = match params.accel_barrier {
            AccelBarrier::RelaxedLog { delta } if !(x0[2] > params.accel_min && x0[2] < params.accel_max) => {
                delta
            }
            _ => 0.0,
        };
        Self {
            a,
            b,
            c,
            x0,
            x_ref: LonState::new(ref_gap, lead_speed, lead_accel),
            params: *params,
            accel_delta,
        }
    }

    #[inline]
    fn quad(&self, x: &LonState) -> f64 {
        let q = &self.params.q_diag;
        let e = x - self.x_ref;
        q[0] * e[0] * e[0] + q[1] * e[1] * e[1] + q[2] * e[2] * e[2]
    }

    /// The state barriers' (gap, eq. 27b; acceleration, eq. 27c or its log form) first and second
    /// derivatives in D and a. Their value is [`Self::barrier_cost`]'s.
    #[inline]
    fn state_barrier_derivatives(&self, x: &LonState, t: f64) -> (f64, f64, f64, f64) {
        let p = &self.params;
        let (_, dg, hg) = exp_barrier(self.x_ref[0] - x[0], p.gap_q1, p.gap_q2);
        let (da, ha) = match p.accel_barrier {
            AccelBarrier::Exponential { q1, q2 } => {
                let (_, d1, h1) = exp_barrier(p.accel_min - x[2], q1, q2);
                let (_, d2, h2) = exp_barrier(x[2] - p.accel_max, q1, q2);
                (d2 - d1, h1 + h2)
            }
            AccelBarrier::RelaxedLog { .. } => {
                let (_, d, h) = relaxed_log_box(x[2], p.accel_min, p.accel_max, t, self.accel_delta);
                (d, h)
            }
        };
        (-dg, hg, da, ha)
    }

    /// The barrier terms' value alone, the jerk's (when given) included: the value the line search
    /// evaluates for every stage of every trial step. The jerk and acceleration log barriers share
    /// one logarithm, -(1/t) ln(Π s_i) = -(1/t) Σ ln s_i, which halves the solve's logarithms
    /// (they were a quarter of its time).
    #[inline]
    fn barrier_cost(&self, x: &LonState, jerk: Option<f64>, t: f64) -> f64 {
        let p = &self.params;
        let mut prod = 1.0;
        if let Some(u) = jerk {
            let (a, b) = (u - p.jerk_min, p.jerk_max - u);
            if !(a > 0.0 && b > 0.0) {
                return f64::INFINITY;
            }
            prod = a * b;
        }
        let mut rest = exp_barrier(self.x_ref[0] - x[0], p.gap_q1, p.gap_q2).0;
        match p.accel_barrier {
            AccelBarrier::Exponential { q1, q2 } => {
                rest += exp_barrier(p.accel_min - x[2], q1, q2).0 + exp_barrier(x[2] - p.accel_max, q1, q2).0;
            }
            AccelBarrier::RelaxedLog { .. } => {
                let (sa, sb, d) = (x[2] - p.accel_min, p.accel_max - x[2], self.accel_delta);
                if sa > 0.0 && sb > 0.0 && sa >= d && sb >= d {
                    prod *= sa * sb;
                } else {
                    rest += relaxed_log_box(x[2], p.accel_min, p.accel_max, t, d).0;
                }
            }
        }
        rest - prod.ln() / t
    }

    fn state_expansion(&self, x: &LonState, t: f64) -> (LonState, SMatrix<f64, 3, 3>) {
        let q = SVector::<f64, 3>::from(self.params.q_diag);
        let (dd, hd, da, ha) = self.state_barrier_derivatives(x, t);
        let mut lx = 2.0 * q.component_mul(&(x - self.x_ref));
        lx[0] += dd;
        lx[2] += da;
        let mut lxx = SMatrix::from_diagonal(&(2.0 * q));
        lxx[(0, 0)] += hd;
        lxx[(2, 2)] += ha;
        (lx, lxx)
    }

    fn state_constraint(&self, x: &LonState) -> f64 {
        let p = &self.params;
        (x[2] - p.accel_max)
            .max(p.accel_min - x[2])
            .max(p.min_gap_m - x[0])
    }

    /// The exact objective at barrier parameter t.
    pub fn objective(&self, t: f64) -> ObjectiveSpec {
        let p = &self.params;
        let accel = match p.accel_barrier {
            AccelBarrier::Exponential { q1, q2 } => TermSpec::new(
                "accel_exp_barrier",
                "cost",
                "q1 (exp(q2 (lo - x_k[2])) + exp(q2 (x_k[2] - hi))) (eq. 27c), each exponential continued beyond its exponent z = cap as for the gap",
                "k = 0..N",
                &[("q1", q1), ("q2", q2), ("lo", p.accel_min), ("hi", p.accel_max), ("cap", EXP_CAP)],
            ),
            AccelBarrier::RelaxedLog { .. } => TermSpec::new(
                "accel_relaxed_log_barrier",
                "cost",
                "(1/t) (psi(x_k[2] - lo) + psi(hi - x_k[2])), psi(s) = -ln s for s >= delta, else 0.5 (((s - 2 delta)/delta)^2 - 1) - ln delta; delta = 0: the exact log barrier",
                "k = 0..N",
                &[("lo", p.accel_min), ("hi", p.accel_max), ("delta", self.accel_delta)],
            ),
        };
        ObjectiveSpec {
            problem: "longitudinal".into(),
            solver: "cilqr".into(),
            states: vec!["gap_m".into(), "speed_mps".into(), "accel_mps2".into()],
            controls: vec!["jerk_mps3".into()],
            dt_s: p.dt_s,
            horizon: p.horizon,
            dynamics: "x_{k+1} = A x_k + B u_k + c, c = C' w' (eq. 25)".into(),
            a: (0..3).map(|i| (0..3).map(|j| self.a[(i, j)]).collect()).collect(),
            b: self.b.iter().copied().collect(),
            c: self.c.iter().copied().collect(),
            x0: self.x0.iter().copied().collect(),
            x_ref: self.x_ref.iter().copied().collect(),
            q_diag: p.q_diag.to_vec(),
            r: p.r,
            terms: vec![
                TermSpec::new(
                    "tracking",
                    "cost",
                    "(x_k - x_ref)^T diag(q_diag) (x_k - x_ref); x_ref[0] = D_r + max(0, x_0[0] - D_r - window)",
                    "k = 0..N",
                    &[("D_r", p.ref_gap_m), ("window", p.gap_window_m)],
                ),
                TermSpec::new("effort", "cost", "r u_k^2", "k = 0..N-1", &[]),
                TermSpec::new("jerk_log_barrier", "cost", "-(1/t) (ln(u_k - lo) + ln(hi - u_k)) (eq. 27a)", "k = 0..N-1", &[("lo", p.jerk_min), ("hi", p.jerk_max)]),
                TermSpec::new("gap_exp_barrier", "cost", "q1 exp(q2 (D_r - x_k[0])) (eq. 27b; D_r here is x_ref[0]); the exponential continues as e^cap (1 + y + y^2/2), y = z - cap, beyond its exponent z = cap", "k = 0..N", &[("q1", p.gap_q1), ("q2", p.gap_q2), ("D_r", self.x_ref[0]), ("cap", EXP_CAP)]),
                accel,
            ],
            t: Some(t),
        }
    }
}

impl CilqrProblem<3, 1> for LongitudinalProblem {
    fn horizon(&self) -> usize {
        self.params.horizon
    }

    #[inline]
    fn dynamics(&self, x: &LonState, u: &LonControl) -> LonState {
        self.a * x + self.b * u[0] + self.c
    }

    #[inline]
    fn jacobians(&self, _x: &LonState, _u: &LonControl) -> (SMatrix<f64, 3, 3>, SMatrix<f64, 3, 1>) {
        (self.a, self.b)
    }

    #[inline]
    fn stage_cost(&self, _k: usize, x: &LonState, u: &LonControl, t: f64) -> f64 {
        let p = &self.params;
        self.quad(x) + p.r * u[0] * u[0] + self.barrier_cost(x, Some(u[0]), t)
    }

    #[inline]
    fn stage_expansion(&self, _k: usize, x: &LonState, u: &LonControl, t: f64) -> StageExpansion<3, 1> {
        let p = &self.params;
        let (_, dj, hj) = log_box(u[0], p.jerk_min, p.jerk_max, t);
        let (lx, lxx) = self.state_expansion(x, t);
        StageExpansion {
            lx,
            lu: Vector1::new(2.0 * p.r * u[0] + dj),
            lxx,
            luu: SMatrix::<f64, 1, 1>::new(2.0 * p.r + hj),
            lux: SMatrix::zeros(),
        }
    }

    #[inline]
    fn final_cost(&self, x: &LonState, t: f64) -> f64 {
        self.quad(x) + self.barrier_cost(x, None, t)
    }

    #[inline]
    fn final_expansion(&self, x: &LonState, t: f64) -> (LonState, SMatrix<f64, 3, 3>) {
        self.state_expansion(x, t)
    }

    fn stage_constraint(&self, _k: usize, x: &LonState, u: &LonControl) -> f64 {
        let p = &self.params;
        (u[0] - p.jerk_max)
            .max(p.jerk_min - u[0])
            .max(self.state_constraint(x))
    }

    fn final_constraint(&self, x: &LonState) -> f64 {
        self.state_constraint(x)
    }

    #[inline]
    fn in_domain(&self, _k: usize, x: &LonState, u: &LonControl) -> bool {
        let p = &self.params;
        let jerk = u[0] > p.jerk_min && u[0] < p.jerk_max;
        // The acceleration barrier is finite everywhere once relaxed (or in its exponential form).
        let accel = match p.accel_barrier {
            AccelBarrier::RelaxedLog { .. } if self.accel_delta <= 0.0 => {
                x[2] > p.accel_min && x[2] < p.accel_max
            }
            _ => true,
        };
        jerk && accel
    }

    #[inline]
    fn interior_control(&self, u: &LonControl) -> LonControl {
        let p = &self.params;
        let m = 1e-6 * (p.jerk_max - p.jerk_min);
        Vector1::new(u[0].clamp(p.jerk_min + m, p.jerk_max - m))
    }
}

/// The PI speed controller of eq. 23 with AccelCmd = tanh(PI) (eq. 24).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PiController {
    pub params: PiParams,
    integral: f64,
}

impl PiController {
    pub fn new(params: PiParams) -> Self {
        Self {
            params,
            integral: 0.0,
        }
    }

    /// tanh(kp e + ki ∫e dt) with e = v_r - v; the integral advances by e dt.
    pub fn update(&mut self, speed_mps: f64, ref_speed_mps: f64, dt_s: f64) -> f64 {
        let p = &self.params;
        let e = ref_speed_mps - speed_mps;
        if e.is_finite() && dt_s.is_finite() && dt_s > 0.0 {
            self.integral += e * dt_s;
            if p.ki > 0.0 {
                let lim = p.integral_limit / p.ki;
                self.integral = self.integral.clamp(-lim, lim);
            }
        }
        let pi = p.kp * e + p.ki * self.integral;
        if pi.is_finite() {
            pi.tanh()
        } else {
            0.0
        }
    }

    pub fn reset(&mut self) {
        self.integral = 0.0;
    }
}

/// The cruise/follow decision, the PI term and the brake ramp, shared by the CILQR and SQP
/// longitudinal controllers (which differ only in the planner).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CruiseLogic {
    pub follow: FollowParams,
    pub curve_speed: CurveSpeedParams,
    pub pi: PiController,
}

impl CruiseLogic {
    pub fn new(params: &ControlParams) -> Self {
        Self {
            follow: params.follow,
            curve_speed: params.curve_speed,
            pi: PiController::new(params.pi),
        }
    }

    /// The cruise speed this tick: the target, held to the curve-speed limit of the perceived
    /// curvature (at the car, at the look-ahead and within the view ahead, whichever is sharpest).
    pub fn cruise_speed(&self, input: &ControlInput) -> f64 {
        self.curve_speed
            .cruise_speed(input.target_speed_mps, input.perceived_curvatures())
    }

    /// The lead to follow: within range and slower than the cruise speed (our reading of "a slower
    /// preceding vehicle is encountered").
    pub fn lead_to_follow(&self, input: &ControlInput) -> Option<LeadObservation> {
        input.lead.filter(|l| {
            l.gap_m.is_finite()
                && l.speed_mps.is_finite()
                && l.gap_m < self.follow.follow_range_m
                && l.speed_mps < input.target_speed_mps
        })
    }

    /// BrakeCmd: 0 at or above brake_gap_m, linear to 1 at full_brake_gap_m.
    pub fn brake(&self, lead: Option<LeadObservation>) -> f64 {
        let f = &self.follow;
        match lead {
            Some(l) if l.gap_m.is_finite() => {
                ((f.brake_gap_m - l.gap_m) / (f.brake_gap_m - f.full_brake_gap_m)).clamp(0.0, 1.0)
            }
            _ => 0.0,
        }
    }

    /// One tick: `plan` runs the planner when following and returns j0* and its report.
    pub fn step(
        &mut self,
        input: &ControlInput,
        plan: impl FnOnce(LeadObservation) -> (f64, SolveReport),
    ) -> LongitudinalCommand {
        let lead = self.lead_to_follow(input);
        // While following, the PI tracks the lead's speed and j0* regulates the gap (our reading of
        // eq. 28, which leaves the PI's reference open).
        let cruise = self.cruise_speed(input);
        let v_ref = match lead {
            Some(l) => cruise.min(l.speed_mps),
            None => cruise,
        };
        let mut accel = self.pi.update(input.speed_mps, v_ref, input.dt_s);
        let (jerk, report) = match lead {
            Some(l) => {
                let (j, r) = plan(l);
                (j, Some(r))
            }
            None => (0.0, None),
        };
        accel += jerk; // eq. 28
        let brake = self.brake(input.lead).max(
            self.curve_speed
                .brake(input.speed_mps, input.perceived_curvatures()),
        );
        if brake > 0.0 {
            accel = accel.min(0.0);
        }
        let accel = if accel.is_finite() {
            accel.clamp(-1.0, 1.0)
        } else {
            0.0
        };
        LongitudinalCommand {
            accel_cmd: accel,
            brake_cmd: brake,
            jerk_mps3: jerk,
            following: lead.is_some(),
            cruise_speed_mps: cruise,
            report,
        }
    }
}

impl FollowParams {
    /// The planners' x0 = [D, v, a] and the lead's acceleration: a = a_l = 0 unless
    /// `assume_zero_accel` is off (see there).
    pub fn initial_state(&self, input: &ControlInput, lead: &LeadObservation) -> (LonState, f64) {
        if self.assume_zero_accel {
            (LonState::new(lead.gap_m, input.speed_mps, 0.0), 0.0)
        } else {
            (
                LonState::new(lead.gap_m, input.speed_mps, input.accel_mps2),
                lead.accel_mps2,
            )
        }
    }
}

/// The longitudinal CILQR controller (eqs. 23-28).
pub struct LongitudinalCilqr {
    pub params: LongitudinalParams,
    pub logic: CruiseLogic,
    solver: Cilqr<3, 1>,
    planned: bool,
}

impl LongitudinalCilqr {
    pub fn new(params: &ControlParams) -> Self {
        Self {
            params: params.longitudinal,
            logic: CruiseLogic::new(params),
            solver: Cilqr::new(params.longitudinal.horizon, params.longitudinal.solver),
            planned: false,
        }
    }

    pub fn problem(&self, x0: LonState, lead_speed: f64, lead_accel: f64) -> LongitudinalProblem {
        LongitudinalProblem::new(&self.params, x0, lead_speed, lead_accel)
    }

    /// One CILQR solve from x0 = [D, v, a].
    pub fn solve(&mut self, x0: LonState, lead_speed: f64, lead_accel: f64, warm: bool) -> SolveReport {
        let problem = self.problem(x0, lead_speed, lead_accel);
        let r = self.solver.solve(&problem, &x0, warm);
        self.planned = true;
        r
    }

    /// Forget the previous solution (the next solve is cold).
    pub fn solver_reset(&mut self) {
        self.solver.reset();
    }

    pub fn solver(&self) -> &Cilqr<3, 1> {
        &self.solver
    }

    pub fn first_jerk(&self) -> f64 {
        self.solver.controls()[0][0]
    }

    pub fn plan_spec(&self) -> PlanSpec {
        plan_spec(self.params.dt_s, self.solver.controls(), self.solver.states())
    }
}

impl LongitudinalController for LongitudinalCilqr {
    fn name(&self) -> &'static str {
        "cilqr"
    }

    fn step(&mut self, input: &ControlInput) -> LongitudinalCommand {
        let was_planned = self.planned;
        self.planned = false;
        let mut logic = self.logic;
        let follow = logic.follow;
        let cmd = logic.step(input, |l| {
            let (x0, lead_accel) = follow.initial_state(input, &l);
            let r = self.solve(x0, l.speed_mps, lead_accel, was_planned);
            (self.first_jerk(), r)
        });
        self.logic = logic;
        cmd
    }

    fn plan(&self, jerk_mps3: &mut Vec<f64>, states: &mut Vec<f64>) -> Option<f64> {
        self.planned.then(|| {
            write_plan(self.solver.controls(), self.solver.states(), jerk_mps3, states);
            self.params.dt_s
        })
    }

    fn reset(&mut self) {
        self.solver.reset();
        self.logic.pi.reset();
        self.planned = false;
    }
}

/// The longitudinal SQP baseline: the same cruise logic with the hard-constrained QP planner.
pub struct LongitudinalSqp {
    pub params: LongitudinalParams,
    pub logic: CruiseLogic,
    pub planner: SqpPlanner<3>,
    planned: bool,
}

impl LongitudinalSqp {
    pub fn new(params: &ControlParams) -> Self {
        Self {
            params: params.longitudinal,
            logic: CruiseLogic::new(params),
            planner: SqpPlanner::new(),
            planned: false,
        }
    }

    pub fn problem(&self, x0: LonState, lead_speed: f64, lead_accel: f64) -> LongitudinalProblem {
        LongitudinalProblem::new(&self.params, x0, lead_speed, lead_accel)
    }

    pub fn solve(&mut self, x0: LonState, lead_speed: f64, lead_accel: f64) -> SolveReport {
        let problem = self.problem(x0, lead_speed, lead_accel);
        let r = self.planner.solve_longitudinal(&problem);
        self.planned = true;
        r
    }

    pub fn plan_spec(&self) -> PlanSpec {
        plan_spec(self.params.dt_s, self.planner.controls(), self.planner.states())
    }
}

impl LongitudinalController for LongitudinalSqp {
    fn name(&self) -> &'static str {
        "sqp"
    }

    fn step(&mut self, input: &ControlInput) -> LongitudinalCommand {
        self.planned = false;
        let mut logic = self.logic;
        let follow = logic.follow;
        let cmd = logic.step(input, |l| {
            let (x0, lead_accel) = follow.initial_state(input, &l);
            let r = self.solve(x0, l.speed_mps, lead_accel);
            (self.planner.controls()[0][0], r)
        });
        self.logic = logic;
        cmd
    }

    fn plan(&self, jerk_mps3: &mut Vec<f64>, states: &mut Vec<f64>) -> Option<f64> {
        self.planned.then(|| {
            write_plan(self.planner.controls(), self.planner.states(), jerk_mps3, states);
            self.params.dt_s
        })
    }

    fn reset(&mut self) {
        self.logic.pi.reset();
        self.planned = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq_25_propagates_gap_speed_and_acceleration() {
        let (a, b, c) = longitudinal_model(0.1, 20.0, 0.0);
        // 10 m behind at 22 m/s, accelerating 1 m/s², jerk 0.5, lead at 20 m/s.
        let x = a * LonState::new(10.0, 22.0, 1.0) + b * 0.5 + c;
        assert!((x[0] - (10.0 - 2.2 - 0.005 + 2.0)).abs() < 1e-12);
        assert!((x[1] - 22.1).abs() < 1e-12);
        assert!((x[2] - 1.05).abs() < 1e-12);
    }

    #[test]
    fn gap_window_moves_the_reference_out_with_a_distant_lead() {
        let p = LongitudinalParams::default();
        let near = LongitudinalProblem::new(&p, LonState::new(15.0, 20.0, 0.0), 18.0, 0.0);
        assert_eq!(near.x_ref, LonState::new(11.0, 18.0, 0.0));
        let far = LongitudinalProblem::new(&p, LonState::new(50.0, 20.0, 0.0), 18.0, 0.0);
        assert_eq!(far.x_ref[0], 50.0 - 10.0);
        // The acceleration barrier is exact unless the measured acceleration is already outside.
        assert_eq!(near.accel_delta, 0.0);
        assert!(LongitudinalProblem::new(&p, LonState::new(15.0, 20.0, -5.5), 18.0, 0.0).accel_delta > 0.0);
    }

    #[test]
    fn pi_is_tanh_of_proportional_plus_integral() {
        let mut pi = PiController::new(PiParams {
            kp: 0.3,
            ki: 0.05,
            integral_limit: 0.5,
        });
        let a = pi.update(18.0, 20.0, 0.1);
        assert!((a - (0.3f64 * 2.0 + 0.05 * 0.2).tanh()).abs() < 1e-15);
        // The integral is held at integral_limit / ki.
        for _ in 0..10_000 {
            pi.update(0.0, 20.0, 0.1);
        }
        assert!((pi.update(20.0, 20.0, 0.0) - 0.5f64.tanh()).abs() < 1e-12);
        pi.reset();
        assert_eq!(pi.update(20.0, 20.0, 0.1), 0.0);
        assert_eq!(pi.update(f64::NAN, 20.0, 0.1), 0.0);
    }
}
