//! CILQR reaches the optimum of its own barrier objective (checked against Newton's method on the
//! objective rebuilt from the published spec), and the SQP solution satisfies its QP's KKT
//! conditions.

mod common;

use common::{lateral_state, longitudinal_state, newton_optimum, rng, Objective};
use nalgebra::DVector;
use vpd_control::sqp::{lateral_sqp_objective, DenseQp, QpSolution};
use vpd_control::{ControlParams, LateralCilqr, LateralSqp, LongitudinalCilqr, LongitudinalSqp};

fn rel_gap(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-9)
}

#[test]
fn lateral_cilqr_matches_newton_on_1000_random_states() {
    let params = ControlParams::default();
    let mut c = LateralCilqr::new(&params, false);
    let mut r = rng(1);
    let mut worst = 0.0f64;
    for i in 0..1000 {
        let (x, v) = lateral_state(&mut r);
        let x0 = nalgebra::Vector4::from(x);
        let report = c.solve(x0, v, i % 2 == 1);
        assert!(report.converged, "state {i}: {x:?} at {v} m/s: {report:?}");
        let spec = c.problem(x0, v).objective(report.final_t);
        let obj = Objective::new(&spec);
        let u = DVector::from_iterator(30, c.solver().controls().iter().map(|u| u[0]));
        // The report's cost is the spec's objective at the returned plan.
        assert!(rel_gap(report.cost, obj.value(&u)) < 1e-9, "state {i}: reported {} vs {}", report.cost, obj.value(&u));
        let jn = newton_optimum(&spec);
        let gap = rel_gap(report.cost, jn);
        worst = worst.max(gap);
        assert!(gap < 1e-6, "state {i}: {x:?} at {v} m/s: CILQR {} vs Newton {jn}", report.cost);
    }
    eprintln!("lateral: worst relative gap to Newton {worst:e}");
}

#[test]
fn longitudinal_cilqr_matches_newton_on_1000_random_states() {
    let params = ControlParams::default();
    let mut c = LongitudinalCilqr::new(&params);
    let mut r = rng(2);
    let mut worst = 0.0f64;
    for i in 0..1000 {
        let (x, vl) = longitudinal_state(&mut r);
        let x0 = nalgebra::Vector3::from(x);
        let report = c.solve(x0, vl, 0.0, i % 2 == 1);
        assert!(report.converged, "state {i}: {x:?} lead {vl}: {report:?}");
        let spec = c.problem(x0, vl, 0.0).objective(report.final_t);
        let obj = Objective::new(&spec);
        let u = DVector::from_iterator(30, c.solver().controls().iter().map(|u| u[0]));
        assert!(rel_gap(report.cost, obj.value(&u)) < 1e-9, "state {i}: reported {} vs {}", report.cost, obj.value(&u));
        let jn = newton_optimum(&spec);
        let gap = rel_gap(report.cost, jn);
        worst = worst.max(gap);
        assert!(gap < 1e-6, "state {i}: {x:?} lead {vl}: CILQR {} vs Newton {jn}", report.cost);
    }
    eprintln!("longitudinal: worst relative gap to Newton {worst:e}");
}

/// Stationarity, primal and dual feasibility and complementarity of min ½UᵀPU + qᵀU s.t. AU <= b,
/// each relative to the size of the terms it balances.
fn assert_kkt(qp: &DenseQp, sol: &QpSolution, what: &str) {
    let (n, m) = (qp.n, qp.m);
    assert_eq!(sol.x.len(), n, "{what}: {}", sol.status);
    let mut scale = 1.0f64;
    for i in 0..n {
        let pu: f64 = (0..n).map(|j| qp.p[i * n + j] * sol.x[j]).sum();
        let atz: f64 = (0..m).map(|r| qp.a[r * n + i] * sol.z[r]).sum();
        scale = scale.max(pu.abs()).max(qp.q[i].abs()).max(atz.abs());
    }
    for i in 0..n {
        let pu: f64 = (0..n).map(|j| qp.p[i * n + j] * sol.x[j]).sum();
        let atz: f64 = (0..m).map(|r| qp.a[r * n + i] * sol.z[r]).sum();
        let res = pu + qp.q[i] + atz;
        assert!(res.abs() <= 1e-6 * scale, "{what}: stationarity {res} (scale {scale}) at {i}");
    }
    for r in 0..m {
        let au: f64 = (0..n).map(|j| qp.a[r * n + j] * sol.x[j]).sum();
        let slack = qp.b[r] - au;
        let bscale = 1.0 + qp.b[r].abs();
        assert!(slack >= -1e-6 * bscale, "{what}: row {r} violated by {slack}");
        assert!(sol.z[r] >= -1e-6, "{what}: multiplier {r} = {}", sol.z[r]);
        assert!((sol.z[r] * slack).abs() <= 1e-6 * scale, "{what}: complementarity {} at row {r}", sol.z[r] * slack);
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
        active += lat.planner.solution.z.iter().any(|z| *z > 1e-3) as usize;
        let (y, vl) = longitudinal_state(&mut r);
        let rep = lon.solve(nalgebra::Vector3::from(y), vl, 0.0);
        assert_kkt(&lon.planner.qp, &lon.planner.solution, &format!("longitudinal {i} {y:?} {vl} ({rep:?})"));
    }
    // The steer bound is active in some of these problems, so the multipliers were exercised.
    assert!(active > 10, "only {active} lateral problems touched the steer bound");
    let _ = lateral_sqp_objective;
}
