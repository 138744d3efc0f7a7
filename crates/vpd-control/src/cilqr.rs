//! The CILQR solver of eqs. 4-18, generic over the state and control dimensions.
//!
//! A problem supplies its dynamics, their Jacobians, and its stage and final costs (barriers
//! included, weighted by the barrier parameter t) with their first and second derivatives. The
//! solver runs an outer loop that raises t (eq. 18) and, for each t, the iLQR iteration: a
//! backward pass on the quadratic expansion of eq. 11 without the dynamics' second-order terms
//! (zero for the linear models of eqs. 19 and 25), regularising Q_uu until it is positive
//! definite, then a forward pass (eq. 15) with a backtracking line search. Every buffer lives in
//! [`Cilqr`], allocated once for a horizon, so a solve allocates nothing.

use crate::params::CilqrSettings;
use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Cost derivatives of one stage: l_x, l_u, l_xx, l_uu, l_ux.
#[derive(Debug, Clone, Copy)]
pub struct StageExpansion<const NX: usize, const NU: usize> {
    pub lx: SVector<f64, NX>,
    pub lu: SVector<f64, NU>,
    pub lxx: SMatrix<f64, NX, NX>,
    pub luu: SMatrix<f64, NU, NU>,
    pub lux: SMatrix<f64, NU, NX>,
}

/// An optimal control problem over a horizon of N steps, x_{k+1} = f(x_k, u_k).
pub trait CilqrProblem<const NX: usize, const NU: usize> {
    fn horizon(&self) -> usize;
    fn dynamics(&self, x: &SVector<f64, NX>, u: &SVector<f64, NU>) -> SVector<f64, NX>;
    /// f_x and f_u at (x, u).
    fn jacobians(
        &self,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
    ) -> (SMatrix<f64, NX, NX>, SMatrix<f64, NX, NU>);
    /// Running cost P(x_k, u_k) at barrier parameter t: +inf outside a log barrier's domain.
    fn stage_cost(&self, k: usize, x: &SVector<f64, NX>, u: &SVector<f64, NU>, t: f64) -> f64;
    fn stage_expansion(
        &self,
        k: usize,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
        t: f64,
    ) -> StageExpansion<NX, NU>;
    /// Final cost P_f(x_N) at barrier parameter t.
    fn final_cost(&self, x: &SVector<f64, NX>, t: f64) -> f64;
    fn final_expansion(&self, x: &SVector<f64, NX>, t: f64) -> (SVector<f64, NX>, SMatrix<f64, NX, NX>);
    /// Largest constraint value g(x_k, u_k) at stage k, <= 0 when every bound holds.
    fn stage_constraint(&self, k: usize, x: &SVector<f64, NX>, u: &SVector<f64, NU>) -> f64;
    fn final_constraint(&self, x: &SVector<f64, NX>) -> f64;
    /// The nearest control strictly inside the log-barrier bounds (for initial guesses).
    fn interior_control(&self, u: &SVector<f64, NU>) -> SVector<f64, NU>;
    /// Whether (x, u) lies inside every log barrier's domain (where `stage_cost` is finite). The
    /// line search rolls a trial step out and checks this before it evaluates any cost: most
    /// rejected trials leave a domain, and the check is far cheaper than the barriers' logarithms.
    /// The default, true, leaves the test to `stage_cost`.
    fn in_domain(&self, _k: usize, _x: &SVector<f64, NX>, _u: &SVector<f64, NU>) -> bool {
        true
    }
}

/// What one solve did.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct SolveReport {
    /// Inner iterations (backward passes), all outer iterations together.
    pub iterations: u32,
    /// Outer iterations (values of t); 1 for a one-QP SQP solve.
    pub outer_iterations: u32,
    /// The objective at the returned plan (at `final_t` for barrier solvers).
    pub cost: f64,
    /// Whether the last outer iteration met its tolerance.
    pub converged: bool,
    /// Largest constraint value g(x, u) over the plan (<= 0 when feasible).
    pub max_constraint: f64,
    /// Wall time of the solve, microseconds.
    pub solve_time_us: f64,
    /// The barrier parameter t of the last outer iteration (0 for solvers without one).
    pub final_t: f64,
}

/// The reusable CILQR workspace for one horizon length.
pub struct Cilqr<const NX: usize, const NU: usize> {
    pub settings: CilqrSettings,
    x: Vec<SVector<f64, NX>>,
    u: Vec<SVector<f64, NU>>,
    xn: Vec<SVector<f64, NX>>,
    un: Vec<SVector<f64, NU>>,
    kff: Vec<SVector<f64, NU>>,
    kfb: Vec<SMatrix<f64, NU, NX>>,
    has_solution: bool,
}

impl<const NX: usize, const NU: usize> Cilqr<NX, NU> {
    pub fn new(horizon: usize, settings: CilqrSettings) -> Self {
        let mut s = Self {
            settings,
            x: Vec::new(),
            u: Vec::new(),
            xn: Vec::new(),
            un: Vec::new(),
            kff: Vec::new(),
            kfb: Vec::new(),
            has_solution: false,
        };
        s.resize(horizon);
        s
    }

    fn resize(&mut self, n: usize) {
        self.x = vec![SVector::zeros(); n + 1];
        self.xn = vec![SVector::zeros(); n + 1];
        self.u = vec![SVector::zeros(); n];
        self.un = vec![SVector::zeros(); n];
        self.kff = vec![SVector::zeros(); n];
        self.kfb = vec![SMatrix::zeros(); n];
        self.has_solution = false;
    }

    /// Forget the previous solution: the next solve starts cold.
    pub fn reset(&mut self) {
        self.has_solution = false;
    }

    /// The planned controls u_0..u_{N-1} of the last solve.
    pub fn controls(&self) -> &[SVector<f64, NU>] {
        &self.u
    }

    /// The planned states x_0..x_N of the last solve.
    pub fn states(&self) -> &[SVector<f64, NX>] {
        &self.x
    }

    /// Solves from x0. With `warm` and a previous solution, the previous controls shifted by one
    /// step are the initial guess; otherwise zero controls (made interior) are. The shift assumes
    /// one solve per dt; called more often (replay's 150 Hz) it is still only an initial guess.
    /// A warm start that does not converge (a plan far from the new optimum, begun at the final t)
    /// is retried cold; the report counts both.
    pub fn solve<P: CilqrProblem<NX, NU>>(
        &mut self,
        problem: &P,
        x0: &SVector<f64, NX>,
        warm: bool,
    ) -> SolveReport {
        let started = Instant::now();
        let n = problem.horizon();
        if n != self.u.len() {
            self.resize(n);
        }
        let warm = warm && self.has_solution;
        let mut report = self.run(problem, x0, warm);
        if warm && !report.converged {
            let (it, outer) = (report.iterations, report.outer_iterations);
            report = self.run(problem, x0, false);
            report.iterations += it;
            report.outer_iterations += outer;
        }
        report.solve_time_us = started.elapsed().as_secs_f64() * 1e6;
        report
    }

    fn run<P: CilqrProblem<NX, NU>>(
        &mut self,
        problem: &P,
        x0: &SVector<f64, NX>,
        warm: bool,
    ) -> SolveReport {
        let n = self.u.len();
        let st = self.settings;
        let guess = |u: &mut Vec<SVector<f64, NU>>, shift: bool| {
            if shift {
                u.copy_within(1.., 0);
            } else {
                u.fill(SVector::zeros());
            }
            for v in u.iter_mut() {
                *v = problem.interior_control(v);
            }
        };
        guess(&mut self.u, warm);
        let mut t = if warm && st.warm_starts_at_final_t {
            st.t_final
        } else {
            st.t_initial
        };
        let mut cost = self.rollout(problem, x0, t);
        if !cost.is_finite() {
            // Only a shifted plan can leave a barrier's domain from the new x0: start cold.
            guess(&mut self.u, false);
            t = st.t_initial;
            cost = self.rollout(problem, x0, t);
        }

        let mut iterations = 0u32;
        let mut outer = 0u32;
        let mut converged;
        let mut reg = 0.0;
        loop {
            outer += 1;
            let last = t >= st.t_final;
            let tol = if last {
                st.tolerance
            } else {
                st.intermediate_tolerance
            };
            converged = false;
            for _ in 0..st.max_iterations {
                iterations += 1;
                let Some((dv1, dv2)) = self.backward(problem, t, &mut reg) else {
                    break;
                };
                let expected = -(dv1 + dv2);
                if expected <= tol * (1.0 + cost.abs()) {
                    converged = true;
                    break;
                }
                match self.line_search(problem, x0, t, cost, dv1, dv2) {
                    Some(c) => {
                        cost = c;
                        std::mem::swap(&mut self.x, &mut self.xn);
                        std::mem::swap(&mut self.u, &mut self.un);
                        reg = if reg > st.reg_initial {
                            reg / st.reg_factor
                        } else {
                            0.0
                        };
                    }
                    None => {
                        // No step decreased the cost: a flat optimum to rounding, or a bad model.
                        if expected <= 1e3 * tol * (1.0 + cost.abs()) {
                            converged = true;
                            break;
                        }
                        reg = (reg * st.reg_factor).max(st.reg_initial);
                        if reg > st.reg_max {
                            break;
                        }
                    }
                }
            }
            if last {
                break;
            }
            t = (t * st.t_growth).min(st.t_final);
            cost = self.total_cost(problem, t);
        }
        self.has_solution = cost.is_finite();
        let mut max_constraint = f64::NEG_INFINITY;
        for k in 0..n {
            max_constraint = max_constraint.max(problem.stage_constraint(k, &self.x[k], &self.u[k]));
        }
        max_constraint = max_constraint.max(problem.final_constraint(&self.x[n]));
        SolveReport {
            iterations,
            outer_iterations: outer,
            cost,
            converged: converged && cost.is_finite(),
            max_constraint,
            solve_time_us: 0.0,
            final_t: t,
        }
    }

    /// Rolls self.u out from x0 into self.x and returns the cost at t.
    fn rollout<P: CilqrProblem<NX, NU>>(&mut self, problem: &P, x0: &SVector<f64, NX>, t: f64) -> f64 {
        self.x[0] = *x0;
        for k in 0..self.u.len() {
            self.x[k + 1] = problem.dynamics(&self.x[k], &self.u[k]);
        }
        self.total_cost(problem, t)
    }

    fn total_cost<P: CilqrProblem<NX, NU>>(&self, problem: &P, t: f64) -> f64 {
        let n = self.u.len();
        let mut c = problem.final_cost(&self.x[n], t);
        for k in 0..n {
            c += problem.stage_cost(k, &self.x[k], &self.u[k], t);
        }
        c
    }

    /// Eqs. 11-14 from k = N-1 down to 0; returns the expected decrease terms (Σ kᵀQ_u, Σ ½kᵀQ_uu k),
    /// or None when Q_uu cannot be made positive definite within reg_max.
    fn backward<P: CilqrProblem<NX, NU>>(
        &mut self,
        problem: &P,
        t: f64,
        reg: &mut f64,
    ) -> Option<(f64, f64)> {
        let n = self.u.len();
        let st = self.settings;
        'retry: loop {
            let (mut vx, mut vxx) = problem.final_expansion(&self.x[n], t);
            let (mut dv1, mut dv2) = (0.0, 0.0);
            for k in (0..n).rev() {
                let (x, u) = (&self.x[k], &self.u[k]);
                let e = problem.stage_expansion(k, x, u, t);
                let (fx, fu) = problem.jacobians(x, u);
                let vxx_fx = vxx * fx;
                let vxx_fu = vxx * fu;
                let qx = e.lx + fx.transpose() * vx;
                let qu = e.lu + fu.transpose() * vx;
                let qxx = e.lxx + fx.transpose() * vxx_fx;
                let quu = e.luu + fu.transpose() * vxx_fu;
                let qux = e.lux + fu.transpose() * vxx_fx;
                let mut quu_reg = quu;
                for i in 0..NU {
                    quu_reg[(i, i)] += *reg;
                }
                let Some(chol) = quu_reg.cholesky() else {
                    *reg = (*reg * st.reg_factor).max(st.reg_initial);
                    if *reg > st.reg_max {
                        return None;
                    }
                    continue 'retry;
                };
                let kf = -chol.solve(&qu);
                let kb = -chol.solve(&qux);
                let kbt = kb.transpose();
                vx = qx + kbt * (quu * kf) + kbt * qu + qux.transpose() * kf;
                vxx = qxx + kbt * quu * kb + kbt * qux + qux.transpose() * kb;
                vxx = (vxx + vxx.transpose()) * 0.5;
                dv1 += kf.dot(&qu);
                dv2 += 0.5 * kf.dot(&(quu * kf));
                self.kff[k] = kf;
                self.kfb[k] = kb;
            }
            return Some((dv1, dv2));
        }
    }

    /// Eq. 15 with λ = 1, 1/2, 1/4, ...: the new trajectory goes to xn/un; returns its cost.
    fn line_search<P: CilqrProblem<NX, NU>>(
        &mut self,
        problem: &P,
        x0: &SVector<f64, NX>,
        t: f64,
        cost: f64,
        dv1: f64,
        dv2: f64,
    ) -> Option<f64> {
        let n = self.u.len();
        let mut alpha = 1.0;
        for _ in 0..self.settings.line_search_steps {
            self.xn[0] = *x0;
            let mut inside = true;
            for k in 0..n {
                let un = self.u[k] + self.kff[k] * alpha + self.kfb[k] * (self.xn[k] - self.x[k]);
                self.un[k] = un;
                if !problem.in_domain(k, &self.xn[k], &un) {
                    inside = false;
                    break;
                }
                self.xn[k + 1] = problem.dynamics(&self.xn[k], &un);
            }
            let mut c = if inside { 0.0 } else { f64::INFINITY };
            if inside {
                for k in 0..n {
                    c += problem.stage_cost(k, &self.xn[k], &self.un[k], t);
                    if !c.is_finite() {
                        break;
                    }
                }
            }
            if c.is_finite() {
                c += problem.final_cost(&self.xn[n], t);
                let expected = -(alpha * dv1 + alpha * alpha * dv2);
                if c.is_finite() && cost - c >= self.settings.armijo * expected && c < cost {
                    return Some(c);
                }
            }
            alpha *= 0.5;
        }
        None
    }
}
