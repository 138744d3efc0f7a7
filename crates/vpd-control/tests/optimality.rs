//! CILQR reaches the optimum of its own barrier objective (checked against Newton's method on the
//! objective rebuilt from the published spec), and the SQP solution satisfies its QP's KKT
//! conditions.

mod common;

use common::{lateral_state, longitudinal_state, newton_optimum, rng, Objective};
use nalgebra::DVector;
use vpd_control::sqp::{QpSolution, SparseQp};
use vpd_control::{ControlParams, LateralCilqr, LateralSqp, LongitudinalCilqr, LongitudinalSqp, ObjectiveSpec, SolveReport};

fn rel_gap(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-9)
}

/// Checks one converged CILQR solve against Newton's optimum of the same objective: the reported
/// cost is the objective at the plan, and within 1e-6 (relative) of the optimum. Returns the gap.
fn check_optimal(what: &str, report: &SolveReport, spec: &ObjectiveSpec, controls: impl Iterator<Item = f64>) -> f64 {
    assert!(report.converged, "{what}: {report:?}");
    let u = DVector::from_iterator(spec.horizon, controls);
    let at_plan = Objective::new(spec).value(&u);
    assert!(rel_gap(report.cost, at_plan) < 1e-9, "{what}: reported {} vs {at_plan}", report.cost);
    let jn = newton_optimum(spec);
    let gap = rel_gap(report.cost, jn);
    assert!(gap < 1e-6, "{what}: CILQR {} vs Newton {jn}", report.cost);
    gap
}

#[test]
fn lateral_cilqr_matches_newton_on_1000_random_states() {
    let mut c = LateralCilqr::new(&ControlParams::default(), false);
    let mut r = rng(1);
    let mut worst = 0.0f64;
    for i in 0..1000 {
        let (x, v) = lateral_state(&mut r);
        let x0 = nalgebra::Vector4::from(x);
        let report = c.solve(x0, v, i % 2 == 1);
        let spec = c.problem(x0, v).objective(report.final_t);
        worst = worst.max(check_optimal(&format!("state {i}: {x:?} at {v} m/s"), &report, &spec, c.solver().controls().iter().map(|u| u[0])));
    }
    eprintln!("lateral: worst relative gap to Newton {worst:e}");
}

#[test]
fn longitudinal_cilqr_matches_newton_on_1000_random_states() {
    let mut c = LongitudinalCilqr::new(&ControlParams::default());
    let mut r = rng(2);
    let mut worst = 0.0f64;
    for i in 0..1000 {
        let (x, vl) = longitudinal_state(&mut r);
        let x0 = nalgebra::Vector3::from(x);
        let report = c.solve(x0, vl, 0.0, i % 2 == 1);
        let spec = c.problem(x0, vl, 0.0).objective(report.final_t);
        worst = worst.max(check_optimal(&format!("state {i}: {x:?} lead {vl}"), &report, &spec, c.solver().controls().iter().map(|u| u[0])));
    }
    eprintln!("longitudinal: worst relative gap to Newton {worst:e}");
}

/// Stationarity, primal and dual feasibility and complementarity of min ½zᵀPz + qᵀz subject to
/// Az + s = b (s = 0 on the equality rows, s >= 0 on the rest), each relative to the size of the
/// terms it balances.
fn assert_kkt(qp: &SparseQp, sol: &QpSolution, what: &str) {
    let (n, m) = (qp.n, qp.m);
    assert_eq!(sol.x.len(), n, "{what}: {}", sol.status);
    let (x, y) = (&sol.x, &sol.z);
    // P z from the upper triangle; Aᵀy and A z column by column.
    let (mut pz, mut aty, mut az) = (vec![0.0; n], vec![0.0; n], vec![0.0; m]);
    for j in 0..n {
        for e in qp.p_colptr[j]..qp.p_colptr[j + 1] {
            let (i, v) = (qp.p_rowval[e], qp.p_nzval[e]);
            pz[i] += v * x[j];
            if i != j {
                pz[j] += v * x[i];
            }
        }
        for e in qp.a_colptr[j]..qp.a_colptr[j + 1] {
            let (r, v) = (qp.a_rowval[e], qp.a_nzval[e]);
            aty[j] += v * y[r];
            az[r] += v * x[j];
        }
    }
    let scale = (0..n).map(|i| pz[i].abs().max(qp.q[i].abs()).max(aty[i].abs())).fold(1.0, f64::max);
    for i in 0..n {
        let res = pz[i] + qp.q[i] + aty[i];
        assert!(res.abs() <= 1e-6 * scale, "{what}: stationarity {res} (scale {scale}) at {i}");
    }
    for r in 0..m {
        let slack = qp.b[r] - az[r];
        let bscale = 1.0 + qp.b[r].abs();
        if r < qp.m_eq {
            assert!(slack.abs() <= 1e-6 * bscale, "{what}: dynamics row {r} off by {slack}");
        } else {
            assert!(slack >= -1e-6 * bscale, "{what}: row {r} violated by {slack}");
            assert!(y[r] >= -1e-6, "{what}: multiplier {r} = {}", y[r]);
            assert!((y[r] * slack).abs() <= 1e-6 * scale, "{what}: complementarity {} at row {r}", y[r] * slack);
        }
    }
}

#[test]
fn sqp_solutions_satisfy_kkt() {
    let params = ControlParams::default();
    let mut lat = LateralSqp::new(&params, false);
    let mut lon = LongitudinalSqp::new(&params);
    let mut r = rng(3);
    let mut active = 0;
    for i in 0..1000 {
        let (x, v) = lateral_state(&mut r);
        let rep = lat.solve(nalgebra::Vector4::from(x), v);
        assert!(rep.converged, "lateral {i}: {rep:?} {}", lat.planner.solution.status);
        assert_kkt(&lat.planner.qp, &lat.planner.solution, &format!("lateral {i} {x:?} {v}"));
        let m_eq = lat.planner.qp.m_eq;
        active += lat.planner.solution.z[m_eq..].iter().any(|z| *z > 1e-3) as usize;
        let (y, vl) = longitudinal_state(&mut r);
        let rep = lon.solve(nalgebra::Vector3::from(y), vl, 0.0);
        assert_kkt(&lon.planner.qp, &lon.planner.solution, &format!("longitudinal {i} {y:?} {vl} ({rep:?})"));
    }
    // The steer bound is active in some of these problems, so the multipliers were exercised.
    assert!(active > 10, "only {active} lateral problems touched the steer bound");
}
