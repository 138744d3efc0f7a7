//! The SQP baselines: the same problems with the barriers replaced by hard constraints (steer
//! bound; jerk, acceleration and safe-gap bounds), solved as QPs.
//!
//! The objective left is the quadratic tracking and effort cost of eqs. 20b/20d and 26b/26d and
//! the dynamics are linear, so SQP's first QP is already the exact problem: one SQP step. The QP
//! is condensed onto the controls (the states eliminated through the dynamics): dense, but with
//! N = 30 far smaller than the banded form with the states as variables. Each solve tries the
//! primal-dual active-set iteration on the control bounds first, hot-started from the previous
//! plan as the paper's ACADO/qpOASES is, and accepts its result only where it meets the KKT
//! conditions; otherwise Clarabel's interior-point method solves the QP. The longitudinal state
//! bounds enter by constraint generation (see [`SqpPlanner::solve_longitudinal`]).

use crate::cilqr::SolveReport;
use crate::controller::{ControlInput, LateralCommand, LateralController};
use crate::lateral::{steer_command, LatState, LateralProblem};
use crate::longitudinal::LongitudinalProblem;
use crate::objective::{plan_spec, write_plan, ObjectiveSpec, PlanSpec, TermSpec};
use crate::params::{ControlParams, LateralParams, Vehicle};
use crate::vpc::Vpc;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, ZeroConeT};
use nalgebra::{DMatrix, DVector, SMatrix, SVector, Vector1};
use std::time::Instant;

/// A QP in Clarabel's form: min ½ zᵀ P z + qᵀ z subject to A z + s = b, s = 0 in the first
/// `m_eq` rows and s >= 0 in the rest. P (upper triangle) and A are compressed sparse columns.
///
/// vpd's planners condense the states out, so z = [u_0, ..., u_{N-1}] and m_eq = 0.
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

/// Whether `v <= bound` fails to hold strictly (NaN included).
fn broken(v: f64, bound: f64) -> bool {
    v.is_nan() || v >= bound
}

/// Active sets [`SqpPlanner::solve_active_set`] tries before it leaves the QP to Clarabel.
pub const ACTIVE_SET_STEPS: usize = 8;

/// QP workspace for state dimension NX and one control.
pub struct SqpPlanner<const NX: usize> {
    pub qp: SparseQp,
    pub solution: QpSolution,
    u: Vec<Vector1<f64>>,
    x: Vec<SVector<f64, NX>>,
    /// Clarabel solvers by sparsity pattern (variables, rows, which state bounds), reused through
    /// its data-update interface: setting one up (ordering, symbolic factorisation) costs more
    /// than the solve.
    solvers: Vec<((usize, usize, u8), QpSolver)>,
    /// Condensing workspace: G_m = A^m B, the free response f_k, the prefix sums of G_{s+d}ᵀ Q G_s.
    g: Vec<SVector<f64, NX>>,
    f: Vec<SVector<f64, NX>>,
    prefix: Vec<f64>,
    /// Try the active-set iteration first (see [`SqpPlanner::solve_active_set`]); off, every
    /// solve goes through Clarabel (`vpd bench control` times both).
    pub active_set_first: bool,
    /// Clarabel's duality-gap tolerance (absolute and relative), read when a solver for a new
    /// sparsity pattern is set up. 1e-10, tighter than Clarabel's 1e-8, so that each
    /// complementarity product is small beside the KKT terms, not only beside the objective
    /// (tests/optimality.rs checks the KKT conditions to 1e-6).
    pub gap_tolerance: f64,
    guess: Vec<i8>,
    grad: Vec<f64>,
    dense: DMatrix<f64>,
    rhs: DVector<f64>,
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
        Self {
            qp: SparseQp::default(),
            solution: QpSolution::default(),
            u: Vec::new(),
            x: Vec::new(),
            solvers: Vec::new(),
            g: Vec::new(),
            f: Vec::new(),
            prefix: Vec::new(),
            active_set_first: true,
            gap_tolerance: 1e-10,
            guess: Vec::new(),
            grad: Vec::new(),
            dense: DMatrix::zeros(0, 0),
            rhs: DVector::zeros(0),
        }
    }

    pub fn controls(&self) -> &[Vector1<f64>] {
        &self.u
    }

    pub fn states(&self) -> &[SVector<f64, NX>] {
        &self.x
    }

    /// Fills `self.qp` (reusing its buffers) with the condensed QP: the states are eliminated
    /// through the dynamics, x_k = f_k + Σ_{j<k} G_{k-1-j} u_j with the free response
    /// f_{k+1} = A f_k + c (f_0 = x0) and G_m = A^m B, so the QP is in the N controls alone:
    /// P_ij = 2 (r δ_ij + Σ_k G_{k-1-i}ᵀ Q G_{k-1-j}), q_j = 2 Σ_k G_{k-1-j}ᵀ Q (f_k - x_ref), the
    /// control bounds as 2N rows and each state bound as N rows sign Σ_j G_{k-1-j}[i] u_j <=
    /// bound - sign f_k[i]. For N = 30 this dense 30 x 30 system factors in a fraction of the time
    /// of the sparse form with the states as variables (the KKT system shrinks from 330 to 90
    /// rows laterally; `vpd bench control` measured 2-3x per solve).
    fn build(&mut self, pb: &QpProblem<'_, NX>) {
        let (n, nb) = (pb.n, pb.state_bounds.len());
        // G_m and the free response f_k.
        self.g.clear();
        let mut g = *pb.b;
        for _ in 0..n {
            self.g.push(g);
            g = pb.a * g;
        }
        self.f.clear();
        let mut f = *pb.x0;
        self.f.push(f);
        for _ in 0..n {
            f = pb.a * f + pb.c;
            self.f.push(f);
        }
        // prefix[d * (n + 1) + l] = Σ_{s<l} G_{s+d}ᵀ Q G_s: then P_ij (i <= j) = 2 (r δ + prefix[j-i][n-j]).
        self.prefix.clear();
        self.prefix.resize(n * (n + 1), 0.0);
        for d in 0..n {
            let row = &mut self.prefix[d * (n + 1)..(d + 1) * (n + 1)];
            for s in 0..n - d {
                row[s + 1] = row[s] + self.g[s + d].component_mul(pb.q).dot(&self.g[s]);
            }
        }
        let qp = &mut self.qp;
        let m = 2 * n + nb * n;
        qp.n = n;
        qp.m_eq = 0;
        qp.m = m;
        for v in [
            &mut qp.p_colptr,
            &mut qp.p_rowval,
            &mut qp.a_colptr,
            &mut qp.a_rowval,
        ] {
            v.clear();
        }
        for v in [&mut qp.p_nzval, &mut qp.q, &mut qp.a_nzval, &mut qp.b] {
            v.clear();
        }
        qp.p_colptr.push(0);
        qp.a_colptr.push(0);
        for j in 0..n {
            // P, upper triangle of column j.
            for i in 0..=j {
                qp.p_rowval.push(i);
                let diag = if i == j { pb.r } else { 0.0 };
                qp.p_nzval
                    .push(2.0 * (diag + self.prefix[(j - i) * (n + 1) + (n - j)]));
            }
            qp.p_colptr.push(qp.p_rowval.len());
            // q_j = 2 Σ_{s=0}^{n-1-j} G_sᵀ Q (f_{s+j+1} - x_ref).
            let mut qj = 0.0;
            for s in 0..n - j {
                qj += self.g[s].component_mul(pb.q).dot(&(self.f[s + j + 1] - pb.x_ref));
            }
            qp.q.push(2.0 * qj);
            // A, column j: its control bounds, then u_j's effect on each bounded state at k > j.
            qp.a_rowval.extend([2 * j, 2 * j + 1]);
            qp.a_nzval.extend([1.0, -1.0]);
            for (c, sb) in pb.state_bounds.iter().enumerate() {
                for k in j + 1..=n {
                    qp.a_rowval.push(2 * n + c * n + (k - 1));
                    qp.a_nzval.push(sb.sign * self.g[k - 1 - j][sb.index]);
                }
            }
            qp.a_colptr.push(qp.a_rowval.len());
        }
        for _ in 0..n {
            qp.b.extend([pb.u_hi, -pb.u_lo]);
        }
        for sb in pb.state_bounds {
            for k in 1..=n {
                qp.b.push(sb.bound - sb.sign * self.f[k][sb.index]);
            }
        }
    }

    /// Solves `self.qp`, whose state bounds are those of `pattern` (a bit per bound), with
    /// Clarabel into `self.solution`.
    fn solve_qp(&mut self, pattern: u8) -> Result<(), String> {
        let qp = &self.qp;
        let key = (qp.n, qp.m, pattern);
        let slot = match self.solvers.iter().position(|(k, _)| *k == key) {
            Some(i) => {
                let s = &mut self.solvers[i].1 .0;
                s.update_P(&qp.p_nzval).map_err(|e| e.to_string())?;
                s.update_q(&qp.q).map_err(|e| e.to_string())?;
                s.update_A(&qp.a_nzval).map_err(|e| e.to_string())?;
                s.update_b(&qp.b).map_err(|e| e.to_string())?;
                i
            }
            None => {
                let p = CscMatrix::new(
                    qp.n,
                    qp.n,
                    qp.p_colptr.clone(),
                    qp.p_rowval.clone(),
                    qp.p_nzval.clone(),
                );
                let a = CscMatrix::new(
                    qp.m,
                    qp.n,
                    qp.a_colptr.clone(),
                    qp.a_rowval.clone(),
                    qp.a_nzval.clone(),
                );
                // Iterative refinement off: it doubles the solve time.
                let settings = DefaultSettings::<f64> {
                    verbose: false,
                    presolve_enable: false,
                    iterative_refinement_enable: false,
                    tol_gap_abs: self.gap_tolerance,
                    tol_gap_rel: self.gap_tolerance,
                    ..DefaultSettings::default()
                };
                let mut cones = Vec::with_capacity(2);
                if qp.m_eq > 0 {
                    cones.push(ZeroConeT(qp.m_eq));
                }
                cones.push(NonnegativeConeT(qp.m - qp.m_eq));
                let s =
                    DefaultSolver::new(&p, &qp.q, &a, &qp.b, &cones, settings).map_err(|e| e.to_string())?;
                self.solvers.push((key, QpSolver(s)));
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

    /// The QP's optimum by the primal-dual active-set method for its control bounds (Hintermüller,
    /// Ito and Kunisch 2002), started from the previous plan's active set, shifted by one step when
    /// the new state is nearer the plan's next state than its first (none before the first
    /// solve): fix the guessed controls at their bounds, solve the
    /// equality-constrained QP for the others (one dense Cholesky solve of P with the fixed rows
    /// replaced by identity rows), read the fixed controls' multipliers off the gradient, and
    /// move each control to the set its value and multiplier call for, until the set repeats.
    /// The result is accepted only when it satisfies the QP's KKT conditions: the free controls
    /// strictly inside their bounds, the fixed ones' multipliers non-negative, every one of
    /// `bounds` strictly kept. The QP is convex, so such a point is its optimum. This is the hot
    /// start of an active-set solver (the paper's SQP is ACADO with qpOASES); in a closed loop
    /// the active set changes little between ticks. After [`ACTIVE_SET_STEPS`] sets, or when a
    /// state bound is touched, false: Clarabel solves the QP.
    fn solve_active_set(&mut self, pb: &QpProblem<'_, NX>, bounds: &[StateBound]) -> bool {
        let n = self.qp.n;
        let side = |u: f64| {
            // Loose: an interior-point solution sits near, not at, its active bounds; the
            // iteration and the KKT check decide.
            let tol = 1e-6 * (pb.u_hi - pb.u_lo);
            if u >= pb.u_hi - tol {
                1i8
            } else if u <= pb.u_lo + tol {
                -1
            } else {
                0
            }
        };
        // The set: -1 at the lower bound, 1 at the upper, 0 free.
        self.guess.clear();
        if self.u.len() == n && self.x.len() == n + 1 {
            // Shifted when the new state is the plan's next one (a solve per dt); as it is when
            // the state has hardly moved (replay solves 15 times per longitudinal dt).
            let shift = (pb.x0 - self.x[1]).norm() < (pb.x0 - self.x[0]).norm();
            let from = if shift { 1 } else { 0 };
            self.guess.extend(self.u[from..].iter().map(|u| side(u[0])));
            if shift {
                self.guess.push(side(self.u[n - 1][0]));
            }
        } else {
            self.guess.resize(n, 0);
        }
        let mut m = std::mem::replace(&mut self.dense, DMatrix::zeros(0, 0));
        if m.nrows() != n {
            m = DMatrix::zeros(n, n);
        }
        if self.rhs.len() != n {
            self.rhs = DVector::zeros(n);
        }
        let mut settled = false;
        for _ in 0..ACTIVE_SET_STEPS {
            let fixed = |k: usize, g: &[i8]| match g[k] {
                1 => Some(pb.u_hi),
                -1 => Some(pb.u_lo),
                _ => None,
            };
            m.fill(0.0);
            for (r, q) in self.rhs.iter_mut().zip(&self.qp.q) {
                *r = -q;
            }
            for j in 0..n {
                for e in self.qp.p_colptr[j]..self.qp.p_colptr[j + 1] {
                    let (i, v) = (self.qp.p_rowval[e], self.qp.p_nzval[e]);
                    // Upper triangle stored: each off-diagonal entry stands for two.
                    let pairs = [(i, j), (j, i)];
                    for &(r, c) in &pairs[..if i == j { 1 } else { 2 }] {
                        match (fixed(r, &self.guess), fixed(c, &self.guess)) {
                            (None, None) => m[(r, c)] = v,
                            (None, Some(uc)) => self.rhs[r] -= v * uc,
                            _ => {}
                        }
                    }
                }
            }
            for k in 0..n {
                if let Some(uk) = fixed(k, &self.guess) {
                    m[(k, k)] = 1.0;
                    self.rhs[k] = uk;
                }
            }
            let Some(chol) = m.cholesky() else {
                self.dense = DMatrix::zeros(n, n);
                return false;
            };
            chol.solve_mut(&mut self.rhs);
            m = chol.unpack();
            // The gradient g = P u + q; the fixed controls' multipliers are -g (upper) and g (lower).
            self.grad.clear();
            self.grad.extend_from_slice(&self.qp.q);
            for j in 0..n {
                for e in self.qp.p_colptr[j]..self.qp.p_colptr[j + 1] {
                    let (i, v) = (self.qp.p_rowval[e], self.qp.p_nzval[e]);
                    self.grad[i] += v * self.rhs[j];
                    if i != j {
                        self.grad[j] += v * self.rhs[i];
                    }
                }
            }
            // The next set: u_k - g_k / P_kk (the free value with the multiplier as a step)
            // beyond a bound fixes u_k there; the same test frees it.
            let mut changed = false;
            for k in 0..n {
                let diag = self.qp.p_nzval[self.qp.p_colptr[k + 1] - 1];
                let trial = self.rhs[k] - self.grad[k] / diag;
                let next = if trial > pb.u_hi {
                    1
                } else if trial < pb.u_lo {
                    -1
                } else {
                    0
                };
                changed |= next != self.guess[k];
                self.guess[k] = next;
            }
            if !changed {
                settled = true;
                break;
            }
        }
        self.dense = m;
        if !settled {
            return false;
        }
        // KKT. Primal: free controls strictly inside, every state bound strictly kept.
        for k in 0..n {
            let u = self.rhs[k];
            if self.guess[k] == 0 && !(u > pb.u_lo && u < pb.u_hi) {
                return false;
            }
        }
        let mut x = *pb.x0;
        for k in 0..n {
            x = pb.a * x + pb.b * self.rhs[k] + pb.c;
            if bounds.iter().any(|sb| broken(sb.sign * x[sb.index], sb.bound)) {
                return false;
            }
        }
        // Dual: rows 2k (u_k <= hi) and 2k + 1 (-u_k <= -lo), g + z_hi - z_lo = 0, z >= 0.
        self.solution.z.clear();
        self.solution.z.resize(self.qp.m, 0.0);
        for k in 0..n {
            let (row, z) = match self.guess[k] {
                1 => (2 * k, -self.grad[k]),
                -1 => (2 * k + 1, self.grad[k]),
                _ => continue,
            };
            if z.is_nan() || z < 0.0 {
                return false;
            }
            self.solution.z[row] = z;
        }
        self.solution.x.clear();
        self.solution.x.extend(self.rhs.iter());
        self.solution.status.clear();
        self.solution.status.push_str("ActiveSet");
        self.solution.iterations = 0;
        true
    }

    /// The QP's controls, held within [lo, hi] (which they meet to the QP's tolerance), rolled out
    /// through the dynamics into the plan; zero controls when the QP failed.
    fn store_plan(&mut self, pb: &QpProblem<'_, NX>, ok: bool) {
        self.u.clear();
        self.x.clear();
        self.x.push(*pb.x0);
        for k in 0..pb.n {
            let uk = if ok { self.solution.x[k] } else { 0.0 };
            let uk = if uk.is_finite() {
                uk.clamp(pb.u_lo, pb.u_hi)
            } else {
                0.0
            };
            self.u.push(Vector1::new(uk));
            let next = pb.a * self.x[k] + pb.b * uk + pb.c;
            self.x.push(next);
        }
    }

    fn quadratic_cost(&self, q: &SVector<f64, NX>, r: f64, x_ref: &SVector<f64, NX>) -> f64 {
        let sx: f64 = self
            .x
            .iter()
            .map(|x| (x - x_ref).component_mul(q).dot(&(x - x_ref)))
            .sum();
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
        let qp = QpProblem {
            a: &pb.a,
            b: &pb.b,
            c: &zero,
            x0: &pb.x0,
            n: p.horizon,
            q: &q,
            r: p.r,
            x_ref: &zero,
            u_lo: -p.steer_max_rad,
            u_hi: p.steer_max_rad,
            state_bounds: &[],
        };
        self.build(&qp);
        let ok = (self.active_set_first && self.solve_active_set(&qp, &[])) || self.solve_qp(0).is_ok();
        self.store_plan(&qp, ok);
        let max_constraint = self
            .u
            .iter()
            .map(|u| u[0].abs() - p.steer_max_rad)
            .fold(f64::NEG_INFINITY, f64::max);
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
    ///
    /// The state bounds are added by constraint generation: the QP is solved with the jerk bounds
    /// and those state bounds the previous QP's plan broke, until the plan keeps them all. The
    /// problem is convex, so a plan that keeps the bounds left out is the optimum of the whole QP
    /// (their multipliers are zero). Most car-following states never come near the safe gap or
    /// the acceleration limits, and one QP in the 60 jerk rows costs a fraction of one in all 150.
    pub fn solve_longitudinal(&mut self, pb: &LongitudinalProblem) -> SolveReport {
        let started = Instant::now();
        let p = &pb.params;
        let q = SVector::<f64, 3>::from(p.q_diag);
        let all = [
            StateBound {
                index: 2,
                sign: 1.0,
                bound: p.accel_max,
            },
            StateBound {
                index: 2,
                sign: -1.0,
                bound: -p.accel_min,
            },
            StateBound {
                index: 0,
                sign: -1.0,
                bound: -p.min_gap_m,
            },
        ];
        let mut chosen = [all[0]; 3];
        let mut iterations = 0;
        let mut mask = 0u8;
        fn qp_for<'a>(
            pb: &'a LongitudinalProblem,
            q: &'a SVector<f64, 3>,
            bounds: &'a [StateBound],
        ) -> QpProblem<'a, 3> {
            let p = &pb.params;
            QpProblem {
                a: &pb.a,
                b: &pb.b,
                c: &pb.c,
                x0: &pb.x0,
                n: p.horizon,
                q,
                r: p.r,
                x_ref: &pb.x_ref,
                u_lo: p.jerk_min,
                u_hi: p.jerk_max,
                state_bounds: bounds,
            }
        }
        let first = qp_for(pb, &q, &[]);
        self.build(&first);
        let shortcut = self.active_set_first && self.solve_active_set(&first, &all);
        if shortcut {
            self.store_plan(&first, true);
        }
        // The QP in `self.qp` is the one with no state bounds (mask 0).
        let mut built = Some(0u8);
        let converged = shortcut
            || loop {
                let mut len = 0;
                for (i, sb) in all.iter().enumerate() {
                    if mask & (1 << i) != 0 {
                        chosen[len] = *sb;
                        len += 1;
                    }
                }
                let qp = qp_for(pb, &q, &chosen[..len]);
                if built != Some(mask) {
                    self.build(&qp);
                }
                built = None;
                let ok = self.solve_qp(mask).is_ok();
                iterations += self.solution.iterations;
                if !ok {
                    break false;
                }
                self.store_plan(&qp, ok);
                let mut broken = 0u8;
                for (i, sb) in all.iter().enumerate() {
                    let tol = 1e-9 * (1.0 + sb.bound.abs());
                    if mask & (1 << i) == 0
                        && self.x[1..].iter().any(|x| sb.sign * x[sb.index] > sb.bound + tol)
                    {
                        broken |= 1 << i;
                    }
                }
                if broken == 0 {
                    break true;
                }
                mask |= broken;
            };
        if !converged {
            let qp = qp_for(pb, &q, &[]);
            self.build(&qp);
            let ok = self.solve_qp(0).is_ok();
            iterations += self.solution.iterations;
            self.store_plan(&qp, ok);
        }
        let mut max_constraint = f64::NEG_INFINITY;
        for (k, x) in self.x.iter().enumerate() {
            let mut g = (x[2] - p.accel_max)
                .max(p.accel_min - x[2])
                .max(p.min_gap_m - x[0]);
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
    o.terms.push(TermSpec::new(
        "steer_bound",
        "constraint",
        "lo <= u_k <= hi",
        "k = 0..N-1",
        &[("lo", -p.steer_max_rad), ("hi", p.steer_max_rad)],
    ));
    o
}

/// The SQP problem statement for `vpd control solve` (longitudinal).
pub fn longitudinal_sqp_objective(pb: &LongitudinalProblem) -> ObjectiveSpec {
    let mut o = pb.objective(0.0);
    let p = &pb.params;
    o.solver = "sqp".into();
    o.t = None;
    o.terms.truncate(2);
    o.terms.push(TermSpec::new(
        "jerk_bound",
        "constraint",
        "lo <= u_k <= hi",
        "k = 0..N-1",
        &[("lo", p.jerk_min), ("hi", p.jerk_max)],
    ));
    o.terms.push(TermSpec::new(
        "accel_bound",
        "constraint",
        "lo <= x_k[2] <= hi",
        "k = 1..N",
        &[("lo", p.accel_min), ("hi", p.accel_max)],
    ));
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
    pub vehicle: Vehicle,
    pub vpc: Option<Vpc>,
    pub planner: SqpPlanner<4>,
    solved: bool,
}

impl LateralSqp {
    pub fn new(params: &ControlParams, with_vpc: bool) -> Self {
        Self {
            params: params.lateral,
            vehicle: params.vehicle,
            vpc: with_vpc.then(|| Vpc::new(params.vpc)),
            planner: SqpPlanner::new(),
            solved: false,
        }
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
        let x0 = LatState::new(
            input.offset_m,
            input.offset_rate_mps,
            input.heading_rad,
            input.heading_rate_radps,
        );
        let report = self.solve(x0, input.speed_mps);
        let steer_cmd = self.planner.controls()[0][0] / self.params.steer_max_rad;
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
            write_plan(self.planner.controls(), self.planner.states(), steer_rad, states);
            self.params.dt_s
        })
    }

    fn reset(&mut self) {
        self.solved = false;
    }
}
