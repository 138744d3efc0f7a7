//! CILQR reaches the optimum of its own barrier objective (checked against Newton's method on the
//! objective rebuilt from the published spec), and the SQP solution satisfies its QP's KKT
//! conditions.

mod common;

use common::{lateral_state, longitudinal_state, newton_optimum, rng, Objective};
use nalgebra::DVector;
use vpd_control::sqp::{QpSolution, SparseQp};
use vpd_control::{
    ControlParams, LateralCilqr, LateralSqp, LongitudinalCilqr, LongitudinalSqp, ObjectiveSpec, SolveReport,
};

fn rel_gap(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-9)
}

/// Checks one converged CILQR solve against Newton's optimum of the same objective: the reported
/// cost is the objective at the plan, and within 1e-6 (relative) of the optimum. Returns the gap.
fn check_optimal(
    what: &str,
    report: &SolveReport,
    spec: &ObjectiveSpec,
    controls: impl Iterator<Item = f64>,
) -> f64 {
    assert!(report.converged, "{what}: {report:?}");
    let u = DVector::from_iterator(spec.horizon, controls);
    let at_plan = Objective::new(spec).value(&u);
    assert!(
        rel_gap(report.cost, at_plan) < 1e-9,
        "{what}: reported {} vs {at_plan}",
        report.cost
    );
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
        worst = worst.max(check_optimal(
            &format!("state {i}: {x:?} at {v} m/s"),
            &report,
            &spec,
            c.solver().controls().iter().map(|u| u[0]),
        ));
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
        worst = worst.max(check_optimal(
            &format!("state {i}: {x:?} lead {vl}"),
            &report,
            &spec,
            c.solver().controls().iter().map(|u| u[0]),
        ));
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
    let scale = (0..n)
        .map(|i| pz[i].abs().max(qp.q[i].abs()).max(aty[i].abs()))
        .fold(1.0, f64::max);
    for i in 0..n {
        let res = pz[i] + qp.q[i] + aty[i];
        assert!(
            res.abs() <= 1e-6 * scale,
            "{what}: stationarity {res} (scale {scale}) at {i}"
        );
    }
    for r in 0..m {
        let slack = qp.b[r] - az[r];
        let bscale = 1.0 + qp.b[r].abs();
        if r < qp.m_eq {
            assert!(
                slack.abs() <= 1e-6 * bscale,
                "{what}: dynamics row {r} off by {slack}"
            );
        } else {
            assert!(slack >= -1e-6 * bscale, "{what}: row {r} violated by {slack}");
            assert!(y[r] >= -1e-6, "{what}: multiplier {r} = {}", y[r]);
            assert!(
                (y[r] * slack).abs() <= 1e-6 * scale,
                "{what}: complementarity {} at row {r}",
                y[r] * slack
            );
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
        assert!(
            rep.converged,
            "lateral {i}: {rep:?} {}",
            lat.planner.solution.status
        );
        assert_kkt(
            &lat.planner.qp,
            &lat.planner.solution,
            &format!("lateral {i} {x:?} {v}"),
        );
        let m_eq = lat.planner.qp.m_eq;
        active += lat.planner.solution.z[m_eq..].iter().any(|z| *z > 1e-3) as usize;
        let (y, vl) = longitudinal_state(&mut r);
        let rep = lon.solve(nalgebra::Vector3::from(y), vl, 0.0);
        assert_kkt(
            &lon.planner.qp,
            &lon.planner.solution,
            &format!("longitudinal {i} {y:?} {vl} ({rep:?})"),
        );
    }
    // The steer bound is active in some of these problems, so the multipliers were exercised.
    assert!(
        active > 10,
        "only {active} lateral problems touched the steer bound"
    );
}

/// The SQP's two shortcuts leave its answer unchanged: the active-set iteration's result is taken
/// only where it meets the KKT conditions, and state bounds left out of the QP are checked on its
/// plan. Every converged plan keeps all bounds, and the plans equal Clarabel's on every solve.
#[test]
fn sqp_shortcuts_agree_with_clarabel_on_every_solve() {
    use rand::Rng;
    let params = ControlParams::default();
    let (mut lat, mut lat_qp) = (LateralSqp::new(&params, false), LateralSqp::new(&params, false));
    lat_qp.planner.active_set_first = false;
    let (mut lon, mut lon_qp) = (LongitudinalSqp::new(&params), LongitudinalSqp::new(&params));
    lon_qp.planner.active_set_first = false;
    let mut r = rng(11);
    let (mut lat_guess, mut lon_guess, mut with_state_bounds) = (0, 0, 0);
    // Clarabel's controls are accurate to 1e-6-1e-5 (its gap tolerance is 1e-10 in the cost, and
    // the cost is flat along a weakly active bound); an accepted active set is exact, so its cost
    // is never above Clarabel's.
    let close = |a: &[nalgebra::Vector1<f64>], b: &[nalgebra::Vector1<f64>]| {
        a.iter().zip(b).all(|(x, y)| (x[0] - y[0]).abs() <= 1e-4)
    };
    for i in 0..500 {
        let (x, v) = lateral_state(&mut r);
        let (a, b) = (
            lat.solve(nalgebra::Vector4::from(x), v),
            lat_qp.solve(nalgebra::Vector4::from(x), v),
        );
        assert!(a.converged && b.converged, "lateral {i}");
        assert!(
            close(lat.planner.controls(), lat_qp.planner.controls()),
            "lateral {i}: {:?} vs {:?}",
            lat.planner.controls(),
            lat_qp.planner.controls()
        );
        lat_guess += (a.iterations == 0) as usize;
        // Half the longitudinal states fall behind a faster lead while accelerating hard, where
        // the acceleration bound binds (the safe gap binds only where the jerk bound cannot avoid
        // it: those are infeasible).
        let (y, vl) = if i % 2 == 0 {
            let vl = r.gen_range(10.0..25.0);
            (
                [
                    r.gen_range(15.0..40.0),
                    vl - r.gen_range(3.0..8.0),
                    r.gen_range(3.5..4.9),
                ],
                vl,
            )
        } else {
            longitudinal_state(&mut r)
        };
        let (a, b) = (
            lon.solve(nalgebra::Vector3::from(y), vl, 0.0),
            lon_qp.solve(nalgebra::Vector3::from(y), vl, 0.0),
        );
        assert_eq!(a.converged, b.converged, "longitudinal {i} {y:?} {vl}");
        if a.converged {
            assert!(
                a.max_constraint <= 1e-6,
                "longitudinal {i}: a bound left out of the QP is broken: {a:?}"
            );
            assert!(
                close(lon.planner.controls(), lon_qp.planner.controls()),
                "longitudinal {i} {y:?} {vl}"
            );
            assert!(
                a.cost <= b.cost + 1e-9 * (1.0 + b.cost.abs()),
                "longitudinal {i}: {} above Clarabel's {}",
                a.cost,
                b.cost
            );
            assert!(
                b.cost - a.cost <= 1e-7 * (1.0 + b.cost.abs()),
                "longitudinal {i}: {} vs {}",
                a.cost,
                b.cost
            );
        }
        lon_guess += (a.iterations == 0) as usize;
        with_state_bounds += (lon_qp.planner.qp.m > 2 * params.longitudinal.horizon) as usize;
    }
    // Closed loops (each state the previous plan's next one), where the guessed active set is
    // the previous tick's: it must be kept often, bounds active included, and agree throughout.
    let mut kept_active = 0;
    for episode in 0..20 {
        let (mut y, vl) = if episode % 2 == 0 {
            longitudinal_state(&mut r)
        } else {
            let vl = r.gen_range(10.0..25.0);
            (
                [
                    r.gen_range(15.0..40.0),
                    vl - r.gen_range(3.0..8.0),
                    r.gen_range(3.5..4.9),
                ],
                vl,
            )
        };
        for tick in 0..25 {
            let (a, b) = (
                lon.solve(nalgebra::Vector3::from(y), vl, 0.0),
                lon_qp.solve(nalgebra::Vector3::from(y), vl, 0.0),
            );
            assert_eq!(a.converged, b.converged, "episode {episode} tick {tick}");
            if a.converged {
                assert!(
                    close(lon.planner.controls(), lon_qp.planner.controls()),
                    "episode {episode} tick {tick} {y:?}"
                );
                assert!(
                    a.cost <= b.cost + 1e-9 * (1.0 + b.cost.abs()),
                    "episode {episode} tick {tick}: {} above Clarabel's {}",
                    a.cost,
                    b.cost
                );
                assert!(a.max_constraint <= 1e-6, "episode {episode} tick {tick}: {a:?}");
            }
            if a.iterations == 0 {
                lon_guess += 1;
                kept_active += lon.planner.solution.z.iter().any(|z| *z > 1e-6) as usize;
            }
            let next = lon.planner.states()[1];
            y = [next[0], next[1], next[2]];
        }
    }
    assert!(
        kept_active > 50,
        "only {kept_active} closed-loop longitudinal solves kept an active set with a bound in it"
    );
    eprintln!("settled by the active-set iteration: lateral {lat_guess}/500, longitudinal {lon_guess}/1000 (500 random, 500 in closed loops); longitudinal with state bounds {with_state_bounds}/500");
    assert!(
        lat_guess > 50,
        "only {lat_guess} lateral solves settled by the active-set iteration"
    );
    assert!(
        with_state_bounds > 20,
        "only {with_state_bounds} longitudinal solves needed a state bound"
    );
}
