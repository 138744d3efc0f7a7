//! Lateral CILQR (section II-B, eqs. 19-22): the lane-keeping error model, its barrier objective,
//! and the controller that turns the first planned steer angle into SteerCmd.

use crate::barrier::{exp_barrier, log_box, EXP_CAP};
use crate::cilqr::{Cilqr, CilqrProblem, SolveReport, StageExpansion};
use crate::controller::{ControlInput, LateralCommand, LateralController};
use crate::objective::{plan_spec, write_plan, ObjectiveSpec, PlanSpec, TermSpec};
use crate::params::{ControlParams, LateralParams, Vehicle};
use crate::vpc::Vpc;
use nalgebra::{SMatrix, SVector, Vector1, Vector4};

pub type LatState = Vector4<f64>;
pub type LatControl = Vector1<f64>;

/// A and B of eq. 19 at speed v (clamped below to `min_model_speed_mps`).
pub fn lateral_model(
    p: &LateralParams,
    veh: &Vehicle,
    speed_mps: f64,
) -> (SMatrix<f64, 4, 4>, SVector<f64, 4>) {
    let v = speed_mps.max(p.min_model_speed_mps);
    let (a, b) = vpd_model::lateral_error_model(veh, p.model, v, p.dt_s);
    (
        SMatrix::<f64, 4, 4>::from_fn(|i, j| a[i][j]),
        SVector::<f64, 4>::from(b),
    )
}

/// The lateral problem of eqs. 19-21 for one solve.
///
/// Eq. 21b's offset barrier B(Δ_i) = q1 exp(q2 s (Δ_i - Δ_{i-1})), s = +1 when Δ_0 >= 0 and -1
/// otherwise, is written for i = 1..N as a term of stage i-1: Δ_i - Δ_{i-1} = (A_0 - e_0)·x +
/// B_0 u is linear in (x_{i-1}, u_{i-1}). The i = 0 term needs the unmeasured Δ_{-1}; we take
/// Δ_{-1} = Δ_0, which makes it the constant q1, left out of the cost.
#[derive(Debug, Clone, Copy)]
pub struct LateralProblem {
    pub a: SMatrix<f64, 4, 4>,
    pub b: SVector<f64, 4>,
    pub x0: LatState,
    pub speed_mps: f64,
    pub params: LateralParams,
    /// s of eq. 21b.
    pub offset_sign: f64,
    ea: SVector<f64, 4>,
    eb: f64,
}

impl LateralProblem {
    pub fn new(params: &LateralParams, veh: &Vehicle, speed_mps: f64, x0: LatState) -> Self {
        let (a, b) = lateral_model(params, veh, speed_mps);
        let offset_sign = if x0[0] >= 0.0 { 1.0 } else { -1.0 };
        let ea = SVector::<f64, 4>::new(a[(0, 0)] - 1.0, a[(0, 1)], a[(0, 2)], a[(0, 3)]) * offset_sign;
        Self {
            a,
            b,
            x0,
            speed_mps,
            params: *params,
            offset_sign,
            ea,
            eb: b[0] * offset_sign,
        }
    }

    /// The exact objective at barrier parameter t.
    pub fn objective(&self, t: f64) -> ObjectiveSpec {
        let p = &self.params;
        ObjectiveSpec {
            problem: "lateral".into(),
            solver: "cilqr".into(),
            states: vec!["offset_m".into(), "offset_rate_mps".into(), "heading_rad".into(), "heading_rate_radps".into()],
            controls: vec!["steer_rad".into()],
            dt_s: p.dt_s,
            horizon: p.horizon,
            dynamics: "x_{k+1} = A x_k + B u_k + c (eq. 19)".into(),
            a: (0..4).map(|i| (0..4).map(|j| self.a[(i, j)]).collect()).collect(),
            b: self.b.iter().copied().collect(),
            c: vec![0.0; 4],
            x0: self.x0.iter().copied().collect(),
            x_ref: vec![0.0; 4],
            q_diag: p.q_diag.to_vec(),
            r: p.r,
            terms: vec![
                TermSpec::new("tracking", "cost", "(x_k - x_ref)^T diag(q_diag) (x_k - x_ref)", "k = 0..N", &[]),
                TermSpec::new("effort", "cost", "r u_k^2", "k = 0..N-1", &[]),
                TermSpec::new("steer_log_barrier", "cost", "-(1/t) (ln(u_k - lo) + ln(hi - u_k))", "k = 0..N-1", &[("lo", -p.steer_max_rad), ("hi", p.steer_max_rad)]),
                TermSpec::new(
                    "offset_exp_barrier",
                    "cost",
                    "q1 exp(q2 s (x_{k+1}[0] - x_k[0])), s = +1 if x_0[0] >= 0 else -1 (eq. 21b; its constant k = -1 term is left out); the exponential continues as e^cap (1 + y + y^2/2), y = z - cap, beyond its exponent z = cap",
                    "k = 0..N-1",
                    &[("q1", p.offset_q1), ("q2", p.offset_q2), ("s", self.offset_sign), ("cap", EXP_CAP)],
                ),
            ],
            t: Some(t),
        }
    }
}

impl CilqrProblem<4, 1> for LateralProblem {
    fn horizon(&self) -> usize {
        self.params.horizon
    }

    #[inline]
    fn dynamics(&self, x: &LatState, u: &LatControl) -> LatState {
        self.a * x + self.b * u[0]
    }

    #[inline]
    fn jacobians(&self, _x: &LatState, _u: &LatControl) -> (SMatrix<f64, 4, 4>, SMatrix<f64, 4, 1>) {
        (self.a, self.b)
    }

    #[inline]
    fn stage_cost(&self, _k: usize, x: &LatState, u: &LatControl, t: f64) -> f64 {
        let p = &self.params;
        let (bu, _, _) = log_box(u[0], -p.steer_max_rad, p.steer_max_rad, t);
        if bu.is_infinite() {
            return f64::INFINITY;
        }
        let q = &p.q_diag;
        let quad = q[0] * x[0] * x[0]
            + q[1] * x[1] * x[1]
            + q[2] * x[2] * x[2]
            + q[3] * x[3] * x[3]
            + p.r * u[0] * u[0];
        let (bo, _, _) = exp_barrier(self.ea.dot(x) + self.eb * u[0], p.offset_q1, p.offset_q2);
        quad + bu + bo
    }

    #[inline]
    fn stage_expansion(&self, _k: usize, x: &LatState, u: &LatControl, t: f64) -> StageExpansion<4, 1> {
        let p = &self.params;
        let q = SVector::<f64, 4>::from(p.q_diag);
        let (_, du, hu) = log_box(u[0], -p.steer_max_rad, p.steer_max_rad, t);
        let (_, d, h) = exp_barrier(self.ea.dot(x) + self.eb * u[0], p.offset_q1, p.offset_q2);
        StageExpansion {
            lx: 2.0 * q.component_mul(x) + self.ea * d,
            lu: Vector1::new(2.0 * p.r * u[0] + du + d * self.eb),
            lxx: SMatrix::from_diagonal(&(2.0 * q)) + self.ea * self.ea.transpose() * h,
            luu: SMatrix::<f64, 1, 1>::new(2.0 * p.r + hu + h * self.eb * self.eb),
            lux: self.ea.transpose() * (h * self.eb),
        }
    }

    #[inline]
    fn final_cost(&self, x: &LatState, _t: f64) -> f64 {
        let q = &self.params.q_diag;
        q[0] * x[0] * x[0] + q[1] * x[1] * x[1] + q[2] * x[2] * x[2] + q[3] * x[3] * x[3]
    }

    #[inline]
    fn final_expansion(&self, x: &LatState, _t: f64) -> (LatState, SMatrix<f64, 4, 4>) {
        let q = SVector::<f64, 4>::from(self.params.q_diag);
        (2.0 * q.component_mul(x), SMatrix::from_diagonal(&(2.0 * q)))
    }

    fn stage_constraint(&self, _k: usize, _x: &LatState, u: &LatControl) -> f64 {
        u[0].abs() - self.params.steer_max_rad
    }

    fn final_constraint(&self, _x: &LatState) -> f64 {
        f64::NEG_INFINITY
    }

    #[inline]
    fn in_domain(&self, _k: usize, _x: &LatState, u: &LatControl) -> bool {
        u[0].abs() < self.params.steer_max_rad
    }

    #[inline]
    fn interior_control(&self, u: &LatControl) -> LatControl {
        let m = self.params.steer_max_rad * (1.0 - 1e-6);
        Vector1::new(u[0].clamp(-m, m))
    }
}

/// The lateral CILQR controller, with or without VPC (eq. 34).
pub struct LateralCilqr {
    pub params: LateralParams,
    pub vehicle: Vehicle,
    pub vpc: Option<Vpc>,
    solver: Cilqr<4, 1>,
    solved: bool,
}

impl LateralCilqr {
    pub fn new(params: &ControlParams, with_vpc: bool) -> Self {
        Self {
            params: params.lateral,
            vehicle: params.vehicle,
            vpc: with_vpc.then(|| Vpc::new(params.vpc)),
            solver: Cilqr::new(params.lateral.horizon, params.lateral.solver),
            solved: false,
        }
    }

    /// The problem for state x0 at this speed.
    pub fn problem(&self, x0: LatState, speed_mps: f64) -> LateralProblem {
        LateralProblem::new(&self.params, &self.vehicle, speed_mps, x0)
    }

    /// One CILQR solve from x0, warm-started from the previous solve when `warm`.
    pub fn solve(&mut self, x0: LatState, speed_mps: f64, warm: bool) -> SolveReport {
        let problem = self.problem(x0, speed_mps);
        let report = self.solver.solve(&problem, &x0, warm);
        self.solved = true;
        report
    }

    /// Forget the previous solution (the next solve is cold).
    pub fn solver_reset(&mut self) {
        self.solver.reset();
    }

    pub fn solver(&self) -> &Cilqr<4, 1> {
        &self.solver
    }

    /// The first planned steer angle δ0*, rad.
    pub fn first_steer_rad(&self) -> f64 {
        self.solver.controls()[0][0]
    }

    pub fn plan_spec(&self) -> PlanSpec {
        plan_spec(self.params.dt_s, self.solver.controls(), self.solver.states())
    }
}

impl LateralController for LateralCilqr {
    fn name(&self) -> &'static str {
        if self.vpc.is_some() {
            "vpc-cilqr"
        } else {
            "cilqr"
        }
    }

    fn step(&mut self, input: &ControlInput) -> LateralCommand {
        let x0 = LatState::new(
            input.offset_m,
            input.offset_rate_mps,
            input.heading_rad,
            input.heading_rate_radps,
        );
        let report = self.solve(x0, input.speed_mps, true);
        let steer_cmd = self.first_steer_rad() / self.params.steer_max_rad; // eq. 22
        steer_command(
            steer_cmd,
            self.params.steer_max_rad,
            self.vpc.as_ref(),
            input,
            Some(report),
        )
    }

    fn plan(&self, steer_rad: &mut Vec<f64>, states: &mut Vec<f64>) -> Option<f64> {
        self.solved.then(|| {
            write_plan(self.solver.controls(), self.solver.states(), steer_rad, states);
            self.params.dt_s
        })
    }

    fn reset(&mut self) {
        self.solver.reset();
        self.solved = false;
    }
}

/// SteerCmd, corrected by VPC when there is one, as a command.
pub(crate) fn steer_command(
    steer_cmd: f64,
    steer_max_rad: f64,
    vpc: Option<&Vpc>,
    input: &ControlInput,
    report: Option<SolveReport>,
) -> LateralCommand {
    let (cmd, corr) = match vpc {
        Some(v) => v.apply(steer_cmd, input.curvature_0, input.curvature_10),
        None => (steer_cmd.clamp(-1.0, 1.0), 0.0),
    };
    LateralCommand {
        steer_cmd: cmd,
        steer_rad: cmd * steer_max_rad,
        vpc_correction: corr,
        report,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::LateralModelForm;

    #[test]
    fn eq_19_at_20_mps() {
        let p = LateralParams::default();
        let veh = Vehicle::default();
        let (a, b) = lateral_model(&p, &veh, 20.0);
        // By hand from eq. 19 with m 1150, Iz 2000, lf 1.27, lr 1.37, C 80 000, dt 0.05.
        let close = |x: f64, y: f64| (x - y).abs() < 1e-12 * (1.0 + y.abs());
        assert!(
            close(a[(0, 0)], 1.0)
                && close(a[(0, 1)], 0.05)
                && close(a[(2, 3)], 0.05)
                && close(a[(2, 2)], 1.0)
        );
        assert!(close(a[(1, 1)], 1.0 - 16_000.0 / 23_000.0));
        assert!(close(a[(1, 2)], 16_000.0 / 1150.0));
        assert!(close(a[(1, 3)], 800.0 / 23_000.0));
        assert!(close(a[(3, 1)], 800.0 / 40_000.0));
        assert!(close(a[(3, 2)], -800.0 / 2000.0));
        assert!(close(
            a[(3, 3)],
            1.0 - 2.0 * (80_000.0 * 1.27 * 1.27 + 80_000.0 * 1.37 * 1.37) * 0.05 / 40_000.0
        ));
        assert!(
            close(b[1], 8000.0 / 1150.0) && close(b[3], 8000.0 * 1.27 / 2000.0) && b[0] == 0.0 && b[2] == 0.0
        );
        // As printed, the yaw row differs in two signs, and its heading-rate mode exceeds 1.
        let (ap, bp) = lateral_model(
            &LateralParams {
                model: LateralModelForm::AsPrinted,
                ..p
            },
            &veh,
            20.0,
        );
        assert!(close(ap[(3, 1)], -a[(3, 1)]));
        assert!(ap[(3, 3)] > 1.0);
        assert_eq!(bp, b);
        // Below the model speed floor the model is the floor's.
        assert_eq!(
            lateral_model(&p, &veh, 2.0),
            lateral_model(&p, &veh, p.min_model_speed_mps)
        );
    }
}
