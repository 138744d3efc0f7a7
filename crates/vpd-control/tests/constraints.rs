//! Over 10^5 random states (wide ranges, unavoidable collisions included): no NaN, every planned
//! steer within ±π/6, jerk within [-1, 1], acceleration within [-5, 5], and a report that tells
//! the truth about the plan and about convergence.

mod common;

use common::{newton_optimum, rng, wide_lateral_state, wide_longitudinal_state, Objective};
use nalgebra::{DVector, Vector3, Vector4};
use std::f64::consts::PI;
use vpd_control::{
    CilqrSettings, ControlParams, LateralCilqr, LateralSqp, LongitudinalCilqr, LongitudinalSqp,
};

const STATES: usize = 100_000;

fn threads() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get()).min(8)
}

#[test]
fn lateral_cilqr_plans_are_finite_and_within_the_steer_bound() {
    let per = STATES / threads();
    let failures: usize = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads())
            .map(|th| {
                s.spawn(move || {
                    let mut c = LateralCilqr::new(&ControlParams::default(), false);
                    let mut r = rng(100 + th as u64);
                    let mut unconverged = 0;
                    for i in 0..per {
                        let (x, v) = wide_lateral_state(&mut r);
                        let rep = c.solve(Vector4::from(x), v, i % 3 != 0);
                        let sol = c.solver();
                        assert!(rep.cost.is_finite(), "{x:?} {v}: {rep:?}");
                        let mut g = f64::NEG_INFINITY;
                        for u in sol.controls() {
                            assert!(
                                u[0].is_finite() && u[0].abs() <= PI / 6.0,
                                "{x:?} {v}: steer {}",
                                u[0]
                            );
                            g = g.max(u[0].abs() - PI / 6.0);
                        }
                        assert!(
                            sol.states().iter().all(|s| s.iter().all(|v| v.is_finite())),
                            "{x:?} {v}"
                        );
                        assert_eq!(
                            rep.max_constraint, g,
                            "{x:?} {v}: the report's max constraint is the plan's"
                        );
                        unconverged += !rep.converged as usize;
                    }
                    unconverged
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).sum()
    });
    eprintln!("lateral: {failures} of {STATES} unconverged");
}

#[test]
fn longitudinal_cilqr_plans_keep_jerk_and_acceleration_bounds() {
    let per = STATES / threads();
    let (unconverged, worst_accel): (usize, f64) = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads())
            .map(|th| {
                s.spawn(move || {
                    let mut c = LongitudinalCilqr::new(&ControlParams::default());
                    let mut r = rng(200 + th as u64);
                    let (mut unconverged, mut worst) = (0, 0.0f64);
                    for i in 0..per {
                        let (x, vl) = wide_longitudinal_state(&mut r);
                        let rep = c.solve(Vector3::from(x), vl, 0.0, i % 3 != 0);
                        let sol = c.solver();
                        assert!(rep.cost.is_finite(), "{x:?} {vl}: {rep:?}");
                        for u in sol.controls() {
                            assert!(
                                u[0].is_finite() && (-1.0..=1.0).contains(&u[0]),
                                "{x:?} {vl}: jerk {}",
                                u[0]
                            );
                        }
                        for s in sol.states() {
                            assert!(s.iter().all(|v| v.is_finite()), "{x:?} {vl}");
                            worst = worst.max(s[2].abs() - 5.0);
                            assert!(
                                s[2].abs() <= 5.0 + 1e-6,
                                "{x:?} {vl}: acceleration {} ({rep:?})",
                                s[2]
                            );
                        }
                        unconverged += !rep.converged as usize;
                    }
                    (unconverged, worst)
                })
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap())
            .fold((0, f64::NEG_INFINITY), |a, b| (a.0 + b.0, a.1.max(b.1)))
    });
    eprintln!("longitudinal: {unconverged} of {STATES} unconverged; largest |a| - 5 = {worst_accel:e}");
}

#[test]
fn sqp_plans_keep_their_hard_bounds() {
    let params = ControlParams::default();
    let mut lat = LateralSqp::new(&params, false);
    let mut lon = LongitudinalSqp::new(&params);
    let mut r = rng(300);
    for _ in 0..5_000 {
        let (x, v) = wide_lateral_state(&mut r);
        let rep = lat.solve(Vector4::from(x), v);
        assert!(rep.cost.is_finite());
        assert!(lat.planner.controls().iter().all(|u| u[0].abs() <= PI / 6.0));
        let (y, vl) = wide_longitudinal_state(&mut r);
        let rep = lon.solve(Vector3::from(y), vl, 0.0);
        assert!(rep.cost.is_finite());
        assert!(lon
            .planner
            .controls()
            .iter()
            .all(|u| (-1.0..=1.0).contains(&u[0])));
        let planned = lon.planner.states()[1..]
            .iter()
            .map(|x| (x[2].abs() - 5.0).max(5.5 - x[0]))
            .fold(f64::NEG_INFINITY, f64::max);
        if rep.converged {
            // Converged means every hard bound held over the plan, the safe gap included.
            assert!(planned <= 1e-6, "{y:?} {vl}: {rep:?}");
        }
        assert!(rep.max_constraint >= planned, "{y:?} {vl}: {rep:?}");
    }
}

/// `converged` is only claimed for an optimum (checked against Newton on a sample), and a solve
/// stopped early says so.
#[test]
fn reports_are_honest_about_convergence() {
    let params = ControlParams::default();
    let mut lat = LateralCilqr::new(&params, false);
    let mut lon = LongitudinalCilqr::new(&params);
    let mut r = rng(400);
    for i in 0..300 {
        let (x, v) = wide_lateral_state(&mut r);
        let x0 = Vector4::from(x);
        let rep = lat.solve(x0, v, false);
        let spec = lat.problem(x0, v).objective(rep.final_t);
        let u = DVector::from_iterator(30, lat.solver().controls().iter().map(|u| u[0]));
        assert!(
            (Objective::new(&spec).value(&u) - rep.cost).abs() <= 1e-9 * rep.cost.abs(),
            "lateral {i}"
        );
        if rep.converged {
            let jn = newton_optimum(&spec);
            assert!(
                (rep.cost - jn).abs() <= 1e-6 * jn.abs(),
                "lateral {i} {x:?} {v}: claimed converged at {} vs {jn}",
                rep.cost
            );
        }
        let (y, vl) = wide_longitudinal_state(&mut r);
        let y0 = Vector3::from(y);
        let rep = lon.solve(y0, vl, 0.0, false);
        let spec = lon.problem(y0, vl, 0.0).objective(rep.final_t);
        if rep.converged {
            let jn = newton_optimum(&spec);
            assert!(
                (rep.cost - jn).abs() <= 1e-6 * jn.abs(),
                "longitudinal {i} {y:?} {vl}: claimed converged at {} vs {jn}",
                rep.cost
            );
        }
    }
    // One inner iteration per t cannot converge from an offset of 1 m, and the report says so.
    let mut p = ControlParams::default();
    p.lateral.solver = CilqrSettings {
        max_iterations: 1,
        ..CilqrSettings::default()
    };
    let mut c = LateralCilqr::new(&p, false);
    let rep = c.solve(Vector4::new(1.0, 0.0, 0.05, 0.0), 20.0, false);
    assert!(!rep.converged, "{rep:?}");
    assert!(rep.iterations <= 3 && rep.outer_iterations == 3, "{rep:?}");
}
