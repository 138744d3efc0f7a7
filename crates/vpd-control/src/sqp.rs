//! The SQP baselines: the same problems with the barriers replaced by hard constraints (steer
//! bound; jerk, acceleration and safe-gap bounds), solved by Clarabel's interior-point QP solver.
//!
//! The objective left is the quadratic tracking and effort cost of eqs. 20b/20d and 26b/26d and
//! the dynamics are linear, so SQP's first QP is already the exact problem: one SQP step. The QP
//! keeps the states as variables with the dynamics as equality constraints (sparse, banded: its
//! factorisation is linear in N, where condensing onto the controls makes it dense).

use crate::cilqr::SolveReport;
use crate::controller::{ControlInput, LateralCommand, LateralController};
use crate::lateral::{steer_command, LatState, LateralProblem};
use crate::longitudinal::LongitudinalProblem;
use crate::objective::{plan_spec, write_plan, ObjectiveSpec, PlanSpec, TermSpec};
use crate::params::{ControlParams, LateralParams, VehicleParams};
use crate::vpc::Vpc;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, ZeroConeT};
use nalgebra::{SMatrix, SVector, Vector1};
use std::time::Instant;

/// A QP in Clarabel's form: min ½ zᵀ P z + qᵀ z subject to A z + s = b, s = 0 in the first
/// `m_eq` rows and s >= 0 in the rest. P (upper triangle) and A are compressed sparse columns.
///
/// z interleaves controls and states: [u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SparseQp {
    pub n: usize,
    pub m_eq: usize,
    pub m: usize,
    pub p_colptr: Vec<usize>,
    pub p_rowval: Vec<usize>,
    pub p_nzval: Vec<f64>,
    pub q: Vec<f64>,
    pub a_colptr: Vec<usize>,
    pub a_rowval: Vec<usize>,
    pub a_nzval: Vec<f64>,
    pub b: Vec<f64>,
}

/// The QP's primal and dual solution, as Clarabel returned them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QpSolution {
    pub x: Vec<f64>,
    /// Multipliers of the rows of A: free on equalities, >= 0 on inequalities.
    pub z: Vec<f64>,
    pub status: String,
    pub iterations: u32,
}

/// A bound on one state component at steps 1..N: sign * x[index] <= bound.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateBound {
    pub index: usize,
    pub sign: f64,
    pub bound: f64,
}

/// QP workspace for state dimension NX and one control.
pub struct SqpPlanner<const NX: usize> {
    pub qp: SparseQp,
    pub solution: QpSolution,
    u: Vec<Vector1<f64>>,
    x: Vec<SVector<f64, NX>>,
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

/// The QP's data for one problem: linear dynamics, diagonal weights, bounds.
struct QpProblem<'a, const NX: usize> {
    a: &'a SMatrix<f64, NX, NX>,
    b: &'a SVector<f64, NX>,
    c: &'a SVector<f64, NX>,
    x0: &'a SVector<f64, NX>,
    n: usize,
    q: &'a SVector<f64, NX>,
    r: f64,
    x_ref: &'a SVector<f64, NX>,
    u_lo: f64,
    u_hi: f64,
    state_bounds: &'a [StateBound],
}

impl<const NX: usize> SqpPlanner<NX> {
    pub fn new() -> Self {
        Self { qp: SparseQp::default(), solution: QpSolution::default(), u: Vec::new(), x: Vec::new(), solvers: Vec::new() }
    }

    pub fn controls(&self) -> &[Vector1<f64>] {
        &self.u
    }

    pub fn states(&self) -> &[SVector<f64, NX>] {
        &self.x
    }

    /// Fills `self.qp` (reusing its buffers). Column of u_k: -B in dynamics block k, then its two
    /// bound rows. Column of x_{k+1}[i]: 1 in block k, -A[:, i] in block k+1, then its bound rows.
    fn build(&mut self, pb: &QpProblem<'_, NX>) {
        let (n, nb) = (pb.n, pb.state_bounds.len());
        let qp = &mut self.qp;
        let m_eq = n * NX;
        let m = m_eq + 2 * n + nb * n;
        qp.n = n * (NX + 1);
        qp.m_eq = m_eq;
        qp.m = m;
        for v in [&mut qp.p_colptr, &mut qp.p_rowval, &mut qp.a_colptr, &mut qp.a_rowval] {
            v.clear();
        }
        for v in [&mut qp.p_nzval, &mut qp.q, &mut qp.a_nzval, &mut qp.b] {
            v.clear();
        }
        qp.p_colptr.push(0);
        qp.a_colptr.push(0);
        for k in 0..n {
            // u_k
            let col = k * (NX + 1);
            qp.p_rowval.push(col);
            qp.p_nzval.push(2.0 * pb.r);
            qp.p_colptr.push(qp.p_rowval.len());
            qp.q.push(0.0);
            for i in 0..NX {
                qp.a_rowval.push(k * NX + i);
                qp.a_nzval.push(-pb.b[i]);
            }
            qp.a_rowval.extend([m_eq + 2 * k, m_eq + 2 * k + 1]);
            qp.a_nzval.extend([1.0, -1.0]);
            qp.a_colptr.push(qp.a_rowval.len());
            // x_{k+1}
            for i in 0..NX {
                qp.p_rowval.push(col + 1 + i);
                qp.p_nzval.push(2.0 * pb.q[i]);
                qp.p_colptr.push(qp.p_rowval.len());
                qp.q.push(-2.0 * pb.q[i] * pb.x_ref[i]);
                qp.a_rowval.push(k * NX + i);
                qp.a_nzval.push(1.0);
                if k + 1 < n {
                    for r in 0..NX {
                        qp.a_rowval.push((k + 1) * NX + r);
                        qp.a_nzval.push(-pb.a[(r, i)]);
                    }
                }
                for (c, sb) in pb.state_bounds.iter().enumerate() {
                    if sb.index == i {
                        qp.a_rowval.push(m_eq + 2 * n + c * n + k);
                        qp.a_nzval.push(sb.sign);
                    }
                }
                qp.a_colptr.push(qp.a_rowval.len());
            }
        }
        // b: the dynamics' constant parts (A x0 enters block 0), the bounds.
        let first = pb.a * pb.x0 + pb.c;
        qp.b.extend(first.iter());
        for _ in 1..n {
            qp.b.extend(pb.c.iter());
        }
        for _ in 0..n {
            qp.b.extend([pb.u_hi, -pb.u_lo]);
        }
        for sb in pb.state_bounds {
            qp.b.extend(std::iter::repeat_n(sb.bound, n));
        }
    }

    /// Solves `self.qp` with Clarabel into `self.solution`.
    fn solve_qp(&mut self) -> Result<(), String> {
        let qp = &self.qp;
        let slot = match self.solvers.iter().position(|(m, _)| *m == qp.m) {
            Some(i) => {
                let s = &mut self.solvers[i].1 .0;
                s.update_P(&qp.p_nzval).map_err(|e| e.to_string())?;
                s.update_q(&qp.q).map_err(|e| e.to_string())?;
                s.update_A(&qp.a_nzval).map_err(|e| e.to_string())?;
                s.update_b(&qp.b).map_err(|e| e.to_string())?;
                i
            }
            None => {
                let p = CscMatrix::new(qp.n, qp.n, qp.p_colptr.clone(), qp.p_rowval.clone(), qp.p_nzval.clone());
                let a = CscMatrix::new(qp.m, qp.n, qp.a_colptr.clone(), qp.a_rowval.clone(), qp.a_nzval.clone());
                // Iterative refinement off: it doubles the solve time. The gap tolerance is tightened
                // from 1e-8 so each complementarity product is small beside the KKT terms, not only
                // beside the objective (tests/optimality.rs checks the KKT conditions to 1e-6).
                let settings = DefaultSettings::<f64> {
                    verbose: false,
                    presolve_enable: false,
                    iterative_refinement_enable: false,
                    tol_gap_abs: 1e-10,
                    tol_gap_rel: 1e-10,
                    ..DefaultSettings::default()
                };
                let cones = [ZeroConeT(qp.m_eq), NonnegativeConeT(qp.m - qp.m_eq)];
                let s = DefaultSolver::new(&p, &qp.q, &a, &qp.b, &cones, settings).map_err(|e| e.to_string())?;
                self.solvers.push((qp.m, QpSolver(s)));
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

    /// The QP's controls, held within [lo, hi] (which they meet to the QP's tolerance), rolled out
    /// through the dynamics into the plan; zero controls when the QP failed.
    fn store_plan(&mut self, pb: &QpProblem<'_, NX>, ok: bool) {
        self.u.clear();
        self.x.clear();
        self.x.push(*pb.x0);
        for k in 0..pb.n {
            let uk = if ok { self.solution.x[k * (NX + 1)] } else { 0.0 };
            let uk = if uk.is_finite() { uk.clamp(pb.u_lo, pb.u_hi) } else { 0.0 };
            self.u.push(Vector1::new(uk));
            let next = pb.a * self.x[k] + pb.b * uk + pb.c;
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
        let qp = QpProblem { a: &pb.a, b: &pb.b, c: &zero, x0: &pb.x0, n: p.horizon, q: &q, r: p.r, x_ref: &zero, u_lo: -p.steer_max_rad, u_hi: p.steer_max_rad, state_bounds: &[] };
        self.build(&qp);
        let ok = self.solve_qp().is_ok();
        self.store_plan(&qp, ok);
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
        let bounds = [
            StateBound { index: 2, sign: 1.0, bound: p.accel_max },
            StateBound { index: 2, sign: -1.0, bound: -p.accel_min },
            StateBound { index: 0, sign: -1.0, bound: -p.min_gap_m },
        ];
        let mut qp = QpProblem { a: &pb.a, b: &pb.b, c: &pb.c, x0: &pb.x0, n: p.horizon, q: &q, r: p.r, x_ref: &pb.x_ref, u_lo: p.jerk_min, u_hi: p.jerk_max, state_bounds: &bounds };
        self.build(&qp);
        let mut ok = self.solve_qp().is_ok();
        let mut iterations = self.solution.iterations;
        let converged = ok;
        if !ok {
            qp.state_bounds = &[];
            self.build(&qp);
            ok = self.solve_qp().is_ok();
            iterations += self.solution.iterations;
        }
        self.store_plan(&qp, ok);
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
