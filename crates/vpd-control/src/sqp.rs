//! The SQP baselines: the same problems with the barriers replaced by hard constraints (steer
//! bound; jerk, acceleration and safe-gap bounds), solved by Clarabel's interior-point QP solver.
//!
//! The objective left is the quadratic tracking and effort cost of eqs. 20b/20d and 26b/26d and
//! the dynamics are linear, so SQP's first QP is already the exact problem: one SQP step, whose
//! QP is condensed onto the N controls (states eliminated through the dynamics).

use crate::cilqr::SolveReport;
use crate::controller::{ControlInput, LateralCommand, LateralController};
use crate::lateral::{plan_spec, steer_command, write_plan, LatState, LateralProblem};
use crate::longitudinal::LongitudinalProblem;
use crate::objective::{ObjectiveSpec, PlanSpec, TermSpec};
use crate::params::{ControlParams, LateralParams, VehicleParams};
use crate::vpc::Vpc;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus};
use nalgebra::{SMatrix, SVector, Vector1};
use std::time::Instant;

/// A condensed QP: min ½ Uᵀ P U + qᵀ U subject to A U <= b. Dense, row-major.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DenseQp {
    pub n: usize,
    pub m: usize,
    /// n x n, symmetric.
    pub p: Vec<f64>,
    pub q: Vec<f64>,
    /// m x n.
    pub a: Vec<f64>,
    pub b: Vec<f64>,
}

/// The QP's primal and dual solution, as Clarabel returned them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QpSolution {
    pub x: Vec<f64>,
    /// Multipliers of A U <= b, >= 0.
    pub z: Vec<f64>,
    pub status: String,
    pub iterations: u32,
}

/// Condensing and QP workspace for state dimension NX and one control.
pub struct SqpPlanner<const NX: usize> {
    pub qp: DenseQp,
    pub solution: QpSolution,
    /// Free response (zero controls) x̄_k and impulse responses G_m = A^m B.
    xbar: Vec<SVector<f64, NX>>,
    g: Vec<SVector<f64, NX>>,
    cum: Vec<f64>,
    u: Vec<Vector1<f64>>,
    x: Vec<SVector<f64, NX>>,
    /// Which entries of `qp.a` are structurally nonzero (the CSC pattern must not change between
    /// solves, so that a cached Clarabel solver can take new values).
    a_mask: Vec<bool>,
    p_nz: Vec<f64>,
    a_nz: Vec<f64>,
    /// Clarabel solvers by constraint count, reused through its data-update interface: setting
    /// one up (ordering, symbolic factorisation) costs more than the solve.
    solvers: Vec<(usize, QpSolver)>,
}

/// Clarabel's solver holds a raw pointer slot for foreign-language callbacks, which makes it
/// !Send; vpd never sets a callback, and each solver is owned by exactly one planner.
struct QpSolver(DefaultSolver<f64>);
// SAFETY: the only non-Send field is the unused FFI callback pointer (always null here); the
// solver is never shared, only moved with its planner.
unsafe impl Send for QpSolver {}

impl<const NX: usize> Default for SqpPlanner<NX> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const NX: usize> SqpPlanner<NX> {
    pub fn new() -> Self {
        Self {
            qp: DenseQp::default(),
            solution: QpSolution::default(),
            xbar: Vec::new(),
            g: Vec::new(),
            cum: Vec::new(),
            u: Vec::new(),
            x: Vec::new(),
            a_mask: Vec::new(),
            p_nz: Vec::new(),
            a_nz: Vec::new(),
            solvers: Vec::new(),
        }
    }

    pub fn controls(&self) -> &[Vector1<f64>] {
        &self.u
    }

    pub fn states(&self) -> &[SVector<f64, NX>] {
        &self.x
    }

    /// Builds P and q of Σ_{k=1..N} (x_k - r)ᵀQ(x_k - r) + Σ_k r_u u_k² with x_k = x̄_k + Σ_{j<k} G_{k-1-j} u_j.
    #[allow(clippy::too_many_arguments)]
    fn condense(&mut self, a: &SMatrix<f64, NX, NX>, b: &SVector<f64, NX>, c: &SVector<f64, NX>, x0: &SVector<f64, NX>, n: usize, q: &SVector<f64, NX>, r: f64, x_ref: &SVector<f64, NX>) {
        self.xbar.clear();
        self.xbar.push(*x0);
        for k in 0..n {
            let next = a * self.xbar[k] + c;
            self.xbar.push(next);
        }
        self.g.clear();
        self.g.push(*b);
        for m in 1..n {
            let next = a * self.g[m - 1];
            self.g.push(next);
        }
        let qp = &mut self.qp;
        qp.n = n;
        qp.p.clear();
        qp.p.resize(n * n, 0.0);
        // H_{i,i+d} = 2 Σ_{s=0}^{N-1-(i+d)} G_{s+d}ᵀ Q G_s: one running sum per diagonal d.
        self.cum.resize(n, 0.0);
        for d in 0..n {
            let mut acc = 0.0;
            for s in 0..n - d {
                acc += self.g[s + d].component_mul(q).dot(&self.g[s]);
                self.cum[s] = acc;
            }
            for i in 0..n - d {
                let j = i + d;
                let h = 2.0 * self.cum[n - 1 - j] + if d == 0 { 2.0 * r } else { 0.0 };
                qp.p[i * n + j] = h;
                qp.p[j * n + i] = h;
            }
        }
        qp.q.clear();
        for j in 0..n {
            let mut gj = 0.0;
            for k in j + 1..=n {
                gj += self.g[k - 1 - j].component_mul(q).dot(&(self.xbar[k] - x_ref));
            }
            qp.q.push(2.0 * gj);
        }
        qp.m = 0;
        qp.a.clear();
        qp.b.clear();
        self.a_mask.clear();
    }

    /// lo <= u_j <= hi for every j.
    fn control_bounds(&mut self, lo: f64, hi: f64) {
        let n = self.qp.n;
        for j in 0..n {
            for (sign, bound) in [(1.0, hi), (-1.0, -lo)] {
                self.qp.a.extend((0..n).map(|i| if i == j { sign } else { 0.0 }));
                self.a_mask.extend((0..n).map(|i| i == j));
                self.qp.b.push(bound);
                self.qp.m += 1;
            }
        }
    }

    /// sᵀ x_k <= beta for k = 1..N.
    fn state_bound(&mut self, s: &SVector<f64, NX>, beta: f64) {
        let n = self.qp.n;
        for k in 1..=n {
            self.qp.a.extend((0..n).map(|j| if j < k { s.dot(&self.g[k - 1 - j]) } else { 0.0 }));
            self.a_mask.extend((0..n).map(|j| j < k));
            self.qp.b.push(beta - s.dot(&self.xbar[k]));
            self.qp.m += 1;
        }
    }

    /// Solves the QP held in `self.qp` with Clarabel into `self.solution`.
    fn solve_qp(&mut self) -> Result<(), String> {
        let qp = &self.qp;
        let (n, m) = (qp.n, qp.m);
        // Values in CSC order: P's whole upper triangle, A's structural entries.
        self.p_nz.clear();
        for j in 0..n {
            self.p_nz.extend((0..=j).map(|i| qp.p[i * n + j]));
        }
        self.a_nz.clear();
        for j in 0..n {
            self.a_nz.extend((0..m).filter(|&i| self.a_mask[i * n + j]).map(|i| qp.a[i * n + j]));
        }
        let slot = match self.solvers.iter().position(|(mm, _)| *mm == m) {
            Some(i) => {
                let s = &mut self.solvers[i].1 .0;
                s.update_P(&self.p_nz).map_err(|e| e.to_string())?;
                s.update_q(&qp.q).map_err(|e| e.to_string())?;
                s.update_A(&self.a_nz).map_err(|e| e.to_string())?;
                s.update_b(&qp.b).map_err(|e| e.to_string())?;
                i
            }
            None => {
                let mut colptr = vec![0];
                let mut rowval = Vec::new();
                for j in 0..n {
                    rowval.extend(0..=j);
                    colptr.push(rowval.len());
                }
                let p = CscMatrix::new(n, n, colptr, rowval, self.p_nz.clone());
                let mut colptr = vec![0];
                let mut rowval = Vec::new();
                for j in 0..n {
                    rowval.extend((0..m).filter(|&i| self.a_mask[i * n + j]));
                    colptr.push(rowval.len());
                }
                let a = CscMatrix::new(m, n, colptr, rowval, self.a_nz.clone());
                let settings = DefaultSettings::<f64> { verbose: false, presolve_enable: false, ..DefaultSettings::default() };
                let s = DefaultSolver::new(&p, &qp.q, &a, &qp.b, &[NonnegativeConeT(m)], settings).map_err(|e| e.to_string())?;
                self.solvers.push((m, QpSolver(s)));
                self.solvers.len() - 1
            }
        };
        let solver = &mut self.solvers[slot].1 .0;
        solver.solve();
        let s = &solver.solution;
        self.solution.x.clear();
        self.solution.x.extend_from_slice(&s.x);
        self.solution.z.clear();
        self.solution.z.extend_from_slice(&s.z);
        self.solution.status = format!("{:?}", s.status);
        self.solution.iterations = s.iterations;
        match s.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => Ok(()),
            other => Err(format!("{other:?}")),
        }
    }

    /// Rolls the QP's controls out through the dynamics into the plan.
    fn store_plan(&mut self, a: &SMatrix<f64, NX, NX>, b: &SVector<f64, NX>, c: &SVector<f64, NX>, x0: &SVector<f64, NX>, ok: bool) {
        let n = self.qp.n;
        self.u.clear();
        self.x.clear();
        self.x.push(*x0);
        for k in 0..n {
            let uk = if ok { self.solution.x[k] } else { 0.0 };
            let uk = if uk.is_finite() { uk } else { 0.0 };
            self.u.push(Vector1::new(uk));
            let next = a * self.x[k] + b * uk + c;
            self.x.push(next);
        }
    }

    fn quadratic_cost(&self, q: &SVector<f64, NX>, r: f64, x_ref: &SVector<f64, NX>) -> f64 {
        let sx: f64 = self.x.iter().map(|x| (x - x_ref).component_mul(q).dot(&(x - x_ref))).sum();
        sx + self.u.iter().map(|u| r * u[0] * u[0]).sum::<f64>()
    }
}

impl SqpPlanner<4> {
    /// The lateral SQP: the quadratic cost of eq. 20 under |δ_k| <= π/6.
    pub fn solve_lateral(&mut self, pb: &LateralProblem) -> SolveReport {
        let started = Instant::now();
        let p = &pb.params;
        let q = SVector::<f64, 4>::from(p.q_diag);
        let zero = SVector::<f64, 4>::zeros();
        self.condense(&pb.a, &pb.b, &zero, &pb.x0, p.horizon, &q, p.r, &zero);
        self.control_bounds(-p.steer_max_rad, p.steer_max_rad);
        let ok = self.solve_qp().is_ok();
        self.store_plan(&pb.a, &pb.b, &zero, &pb.x0, ok);
        // The QP's bounds are met to its tolerance; the plan is held exactly within them.
        for u in self.u.iter_mut() {
            u[0] = u[0].clamp(-p.steer_max_rad, p.steer_max_rad);
        }
        let max_constraint = self.u.iter().map(|u| u[0].abs() - p.steer_max_rad).fold(f64::NEG_INFINITY, f64::max);
        SolveReport {
            iterations: self.solution.iterations,
            outer_iterations: 1,
            cost: self.quadratic_cost(&q, p.r, &zero),
            converged: ok,
            max_constraint,
            solve_time_us: started.elapsed().as_secs_f64() * 1e6,
            final_t: 0.0,
        }
    }
}

impl SqpPlanner<3> {
    /// The longitudinal SQP: the quadratic cost of eq. 26 under the jerk and acceleration bounds
    /// and D_k >= min_gap_m. When those cannot all hold (a gap already too short, an acceleration
    /// already outside), it solves with the jerk bounds alone and reports no convergence.
    pub fn solve_longitudinal(&mut self, pb: &LongitudinalProblem) -> SolveReport {
        let started = Instant::now();
        let p = &pb.params;
        let q = SVector::<f64, 3>::from(p.q_diag);
        self.condense(&pb.a, &pb.b, &pb.c, &pb.x0, p.horizon, &q, p.r, &pb.x_ref);
        self.control_bounds(p.jerk_min, p.jerk_max);
        let jerk_rows = (self.qp.m, self.qp.a.len());
        self.state_bound(&SVector::<f64, 3>::new(0.0, 0.0, 1.0), p.accel_max);
        self.state_bound(&SVector::<f64, 3>::new(0.0, 0.0, -1.0), -p.accel_min);
        self.state_bound(&SVector::<f64, 3>::new(-1.0, 0.0, 0.0), -p.min_gap_m);
        let mut iterations = 0;
        let mut ok = self.solve_qp().is_ok();
        iterations += self.solution.iterations;
        let mut converged = ok;
        if !ok {
            self.qp.m = jerk_rows.0;
            self.qp.a.truncate(jerk_rows.1);
            self.qp.b.truncate(jerk_rows.0);
            self.a_mask.truncate(jerk_rows.1);
            ok = self.solve_qp().is_ok();
            iterations += self.solution.iterations;
            converged = false;
        }
        self.store_plan(&pb.a, &pb.b, &pb.c, &pb.x0, ok);
        for u in self.u.iter_mut() {
            u[0] = u[0].clamp(p.jerk_min, p.jerk_max);
        }
        // Re-roll after the clamp so the states match the controls exactly.
        for k in 0..self.u.len() {
            self.x[k + 1] = pb.a * self.x[k] + pb.b * self.u[k][0] + pb.c;
        }
        let mut max_constraint = f64::NEG_INFINITY;
        for (k, x) in self.x.iter().enumerate() {
            let mut g = (x[2] - p.accel_max).max(p.accel_min - x[2]).max(p.min_gap_m - x[0]);
            if let Some(u) = self.u.get(k) {
                g = g.max(u[0] - p.jerk_max).max(p.jerk_min - u[0]);
            }
            max_constraint = max_constraint.max(g);
        }
        SolveReport {
            iterations,
            outer_iterations: 1,
            cost: self.quadratic_cost(&q, p.r, &pb.x_ref),
            converged,
            max_constraint,
            solve_time_us: started.elapsed().as_secs_f64() * 1e6,
            final_t: 0.0,
        }
    }
}

/// The SQP problem statement for `vpd control solve` (lateral).
pub fn lateral_sqp_objective(pb: &LateralProblem) -> ObjectiveSpec {
    let mut o = pb.objective(0.0);
    let p = &pb.params;
    o.solver = "sqp".into();
    o.t = None;
    o.terms.truncate(2);
    o.terms.push(TermSpec::new("steer_bound", "constraint", "lo <= u_k <= hi", "k = 0..N-1", &[("lo", -p.steer_max_rad), ("hi", p.steer_max_rad)]));
    o
}

/// The SQP problem statement for `vpd control solve` (longitudinal).
pub fn longitudinal_sqp_objective(pb: &LongitudinalProblem) -> ObjectiveSpec {
    let mut o = pb.objective(0.0);
    let p = &pb.params;
    o.solver = "sqp".into();
    o.t = None;
    o.terms.truncate(2);
    o.terms.push(TermSpec::new("jerk_bound", "constraint", "lo <= u_k <= hi", "k = 0..N-1", &[("lo", p.jerk_min), ("hi", p.jerk_max)]));
    o.terms.push(TermSpec::new("accel_bound", "constraint", "lo <= x_k[2] <= hi", "k = 1..N", &[("lo", p.accel_min), ("hi", p.accel_max)]));
    o.terms.push(TermSpec::new(
        "gap_bound",
        "constraint",
        "x_k[0] >= min_gap (dropped, with converged = false, when the bounds together are infeasible)",
        "k = 1..N",
        &[("min_gap", p.min_gap_m)],
    ));
    o
}

/// The lateral SQP controller, with or without VPC.
pub struct LateralSqp {
    pub params: LateralParams,
    pub vehicle: VehicleParams,
    pub vpc: Option<Vpc>,
    pub planner: SqpPlanner<4>,
    solved: bool,
}

impl LateralSqp {
    pub fn new(params: &ControlParams, with_vpc: bool) -> Self {
        Self { params: params.lateral, vehicle: params.vehicle, vpc: with_vpc.then(|| Vpc::new(params.vpc)), planner: SqpPlanner::new(), solved: false }
    }

    pub fn problem(&self, x0: LatState, speed_mps: f64) -> LateralProblem {
        LateralProblem::new(&self.params, &self.vehicle, speed_mps, x0)
    }

    pub fn solve(&mut self, x0: LatState, speed_mps: f64) -> SolveReport {
        let pb = self.problem(x0, speed_mps);
        self.solved = true;
        self.planner.solve_lateral(&pb)
    }

    pub fn plan_spec(&self) -> PlanSpec {
        plan_spec(self.params.dt_s, self.planner.controls(), self.planner.states())
    }
}

impl LateralController for LateralSqp {
    fn name(&self) -> &'static str {
        if self.vpc.is_some() {
            "vpc-sqp"
        } else {
            "sqp"
        }
    }

    fn step(&mut self, input: &ControlInput) -> LateralCommand {
        let x0 = LatState::new(input.offset_m, input.offset_rate_mps, input.heading_rad, input.heading_rate_radps);
        let report = self.solve(x0, input.speed_mps);
        let steer_cmd = self.planner.controls()[0][0] / self.params.steer_max_rad;
        steer_command(steer_cmd, self.params.steer_max_rad, self.vpc.as_ref(), input, Some(report))
    }

    fn plan(&self, steer_rad: &mut Vec<f64>, states: &mut Vec<f64>) -> Option<f64> {
        self.solved.then(|| {
            write_plan(self.planner.controls(), self.planner.states(), steer_rad, states);
            self.params.dt_s
        })
    }

    fn reset(&mut self) {
        self.solved = false;
    }
}
