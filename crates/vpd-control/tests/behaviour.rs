//! Closing the loop on the paper's linear models (eqs. 19 and 25): the plant is the controller's
//! own model, so these test the controllers, not the model.

use nalgebra::Vector3;
use vpd_control::{
    controller_by_name, lateral_model, longitudinal_model, ControlInput, ControlParams, LateralParams,
    LongitudinalCilqr, LongitudinalSqp, Vehicle,
};

/// From 1 m left of centre at 20 m/s: the offset trajectory over `seconds`, at the lateral dt.
fn lateral_response(name: &str, seconds: f64, feed_rates: bool) -> Vec<f64> {
    let params = ControlParams::default();
    let (mut lat, _) = controller_by_name(name, &params).unwrap();
    let lp = LateralParams::default();
    let (a, b) = lateral_model(&lp, &Vehicle::default(), 20.0);
    let mut x = nalgebra::Vector4::new(1.0, 0.0, 0.0, 0.0);
    let mut offsets = vec![x[0]];
    for _ in 0..(seconds / lp.dt_s).round() as usize {
        let input = ControlInput {
            offset_m: x[0],
            offset_rate_mps: if feed_rates { x[1] } else { 0.0 },
            heading_rad: x[2],
            heading_rate_radps: if feed_rates { x[3] } else { 0.0 },
            speed_mps: 20.0,
            target_speed_mps: 20.0,
            dt_s: lp.dt_s,
            ..ControlInput::default()
        };
        let cmd = lat.step(&input);
        assert!(cmd.steer_cmd.abs() <= 1.0);
        x = a * x + b * cmd.steer_rad;
        offsets.push(x[0]);
    }
    offsets
}

fn assert_settles(name: &str, feed_rates: bool) {
    let off = lateral_response(name, 6.0, feed_rates);
    let per_s = (1.0 / LateralParams::default().dt_s) as usize;
    // Under 0.05 m within 3 s, and staying there.
    let first = off.iter().position(|o| o.abs() < 0.05).unwrap_or(usize::MAX);
    assert!(
        first <= 3 * per_s,
        "{name}: offset first under 0.05 m at step {first}: {off:?}"
    );
    assert!(
        off[3 * per_s..].iter().all(|o| o.abs() < 0.05),
        "{name}: offset left 0.05 m after 3 s: {off:?}"
    );
    let overshoot = -off.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(overshoot < 0.2, "{name}: overshoot {overshoot} m");
    eprintln!(
        "{name} (rates {feed_rates}): under 0.05 m after {:.2} s, overshoot {:.3} m",
        first as f64 / per_s as f64,
        overshoot.max(0.0)
    );
}

#[test]
fn lateral_cilqr_recentres_from_one_metre_at_20_mps() {
    assert_settles("cilqr", true);
    // The paper's perception gives no rates (section II-B assumes them 0).
    assert_settles("cilqr", false);
    // On a straight road VPC has nothing to add.
    assert_settles("vpc-cilqr", true);
}

#[test]
fn lateral_sqp_recentres_from_one_metre_at_20_mps() {
    assert_settles("sqp", true);
}

#[test]
fn stanley_recentres_without_leaving_the_lane() {
    let off = lateral_response("stanley", 10.0, true);
    assert!(off.last().unwrap().abs() < 0.05, "{off:?}");
    assert!(off.iter().all(|o| o.abs() < 1.5));
}

/// Behind a lead at vl, from `gap` at `speed`: the gap over 60 s and the final speed.
fn follow(gap: f64, speed: f64, vl: f64, sqp: bool) -> (Vec<f64>, f64) {
    let params = ControlParams::default();
    let lp = params.longitudinal;
    let (a, b, c) = longitudinal_model(lp.dt_s, vl, 0.0);
    let mut cilqr = LongitudinalCilqr::new(&params);
    let mut sq = LongitudinalSqp::new(&params);
    let mut x = Vector3::new(gap, speed, 0.0);
    let mut gaps = vec![gap];
    for _ in 0..600 {
        let j = if sqp {
            sq.solve(x, vl, 0.0);
            sq.planner.controls()[0][0]
        } else {
            let r = cilqr.solve(x, vl, 0.0, true);
            assert!(r.converged, "{x:?}: {r:?}");
            cilqr.first_jerk()
        };
        assert!((-1.0..=1.0).contains(&j));
        x = a * x + b * j + c;
        assert!(x[2].abs() <= 5.0 + 1e-9);
        gaps.push(x[0]);
    }
    (gaps, x[1])
}

#[test]
fn gap_settles_at_the_reference_behind_a_slower_lead() {
    let dr = vpd_control::LongitudinalParams::default().ref_gap_m;
    // Closing speeds up to 10 m/s, from 15-60 m; the paper's case (Fig. 14) is 76 km/h behind 63.5 km/h.
    for (gap, speed, vl) in [
        (60.0, 21.1, 17.6),
        (40.0, 21.1, 17.6),
        (40.0, 25.0, 20.0),
        (25.0, 24.0, 20.0),
        (15.0, 22.0, 20.0),
        (60.0, 30.0, 20.0),
    ] {
        for sqp in [false, true] {
            let (gaps, v) = follow(gap, speed, vl, sqp);
            let min = gaps.iter().cloned().fold(f64::INFINITY, f64::min);
            let end = *gaps.last().unwrap();
            eprintln!(
                "from {gap} m at {speed} m/s (sqp {sqp}): min gap {min:.2} m, final {end:.3} m at {v:.3} m/s"
            );
            assert!(
                min >= 0.8 * dr,
                "from {gap} m at {speed} m/s (sqp {sqp}): gap fell to {min}"
            );
            assert!(
                (end - dr).abs() < 0.1 && (v - vl).abs() < 0.05,
                "from {gap} m at {speed} m/s (sqp {sqp}): ended at {end} m, {v} m/s"
            );
        }
    }
}

#[test]
fn cruise_and_brake_logic() {
    let params = ControlParams::default();
    let (_, mut lon) = controller_by_name("cilqr", &params).unwrap();
    let base = ControlInput {
        speed_mps: 15.0,
        target_speed_mps: 20.0,
        dt_s: 0.1,
        ..ControlInput::default()
    };
    // Cruising below the set speed: positive AccelCmd = tanh(PI), no plan.
    let c = lon.step(&base);
    assert!(
        c.accel_cmd > 0.0 && c.accel_cmd < 1.0 && !c.following && c.report.is_none() && c.brake_cmd == 0.0
    );
    let (mut j, mut s) = (Vec::new(), Vec::new());
    assert!(lon.plan(&mut j, &mut s).is_none());
    // A slower lead in range: the planner runs and the plan is N jerks and N+1 states.
    let lead = vpd_control::LeadObservation {
        gap_m: 20.0,
        speed_mps: 10.0,
        accel_mps2: 0.0,
    };
    let c = lon.step(&ControlInput {
        lead: Some(lead),
        ..base
    });
    assert!(c.following && c.report.is_some() && c.jerk_mps3 < 0.0);
    assert_eq!(lon.plan(&mut j, &mut s), Some(0.1));
    assert_eq!((j.len(), s.len()), (30, 31 * 3));
    // A faster lead is not followed.
    let c = lon.step(&ControlInput {
        lead: Some(vpd_control::LeadObservation {
            speed_mps: 25.0,
            ..lead
        }),
        ..base
    });
    assert!(!c.following);
    // Inside the critical gap the brake ramps from 0 to 1 and the throttle is cut.
    let brake = |gap: f64| {
        let mut l = controller_by_name("cilqr", &params).unwrap().1;
        l.step(&ControlInput {
            lead: Some(vpd_control::LeadObservation { gap_m: gap, ..lead }),
            ..base
        })
    };
    assert_eq!(brake(10.0).brake_cmd, 0.0);
    let (b1, b2) = (brake(5.0), brake(3.0));
    assert!(b1.brake_cmd > 0.0 && b2.brake_cmd > b1.brake_cmd && b2.brake_cmd < 1.0);
    assert!(b1.accel_cmd <= 0.0);
    assert_eq!(brake(1.0).brake_cmd, 1.0);
}

#[test]
fn every_name_builds_a_pair_and_unknown_names_fail() {
    let params = ControlParams::default();
    for name in vpd_control::CONTROLLER_NAMES {
        let (mut lat, mut lon) = controller_by_name(name, &params).unwrap();
        assert_eq!(lat.name(), name);
        let input = ControlInput {
            offset_m: 0.5,
            heading_rad: 0.02,
            curvature_10: 0.01,
            speed_mps: 20.0,
            target_speed_mps: 20.0,
            dt_s: 0.05,
            ..ControlInput::default()
        };
        let cmd = lat.step(&input);
        assert!(cmd.steer_cmd.is_finite() && cmd.steer_cmd.abs() <= 1.0);
        assert_eq!(cmd.report.is_some(), name != "stanley");
        let (mut u, mut s) = (Vec::new(), Vec::new());
        if name != "stanley" {
            assert_eq!(lat.plan(&mut u, &mut s), Some(0.05));
            assert_eq!((u.len(), s.len()), (30, 31 * 4));
        }
        let _ = lon.step(&input);
        lat.reset();
        lon.reset();
    }
    assert!(controller_by_name("pid", &params).is_err());
}

/// Car following through the commands (eq. 28) at the replay's 150 Hz, on a point mass whose
/// acceleration follows AccelCmd and BrakeCmd at once (throttle up to 3 m/s², brakes up to 8,
/// 0.3 m/s² of resistance the PI's integral must hold), as vpd-sim's plant does. The gap settles
/// at D_r and the speed at the lead's; the acceleration does not chatter. (With the measured
/// acceleration fed back into the plan instead of the paper's a = 0 it swings between full
/// throttle and full brake every tick.)
fn follow_through_commands(name: &str, params: &ControlParams) -> (Vec<f64>, Vec<f64>, f64) {
    let (_, mut lon) = controller_by_name(name, params).unwrap();
    let (dt, vl) = (1.0 / 150.0, 17.6);
    let (mut gap, mut v, mut a) = (40.0, 21.1, 0.0);
    let (mut gaps, mut accels) = (Vec::new(), Vec::new());
    for _ in 0..(60.0 / dt) as usize {
        let input = ControlInput {
            speed_mps: v,
            target_speed_mps: 21.1,
            accel_mps2: a,
            dt_s: dt,
            lead: Some(vpd_control::LeadObservation {
                gap_m: gap,
                speed_mps: vl,
                accel_mps2: 0.0,
            }),
            ..ControlInput::default()
        };
        let c = lon.step(&input);
        let (throttle, brake) = (
            c.accel_cmd.max(0.0),
            c.brake_cmd.max(-c.accel_cmd).clamp(0.0, 1.0),
        );
        a = 3.0 * throttle - 8.0 * brake - 0.3;
        v = (v + a * dt).max(0.0);
        gap += (vl - v) * dt;
        gaps.push(gap);
        accels.push(a);
    }
    (gaps, accels, v)
}

#[test]
fn car_following_through_the_commands_settles_at_the_reference() {
    let params = ControlParams::default();
    let dr = params.longitudinal.ref_gap_m;
    for name in ["cilqr", "sqp"] {
        let (gaps, accels, v) = follow_through_commands(name, &params);
        let last = &gaps[gaps.len() - 1500..]; // the last 10 s
        let mae = last.iter().map(|g| (g - dr).abs()).sum::<f64>() / last.len() as f64;
        let min = gaps.iter().cloned().fold(f64::INFINITY, f64::min);
        let a_last = &accels[accels.len() - 1500..];
        let mean = a_last.iter().sum::<f64>() / a_last.len() as f64;
        let sd = (a_last.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / a_last.len() as f64).sqrt();
        eprintln!("{name}: gap MAE over the last 10 s {mae:.3} m, min gap {min:.2} m, final speed {v:.3} m/s, accel sd {sd:.3} m/s²");
        assert!(mae < 0.5, "{name}: gap MAE {mae} over the last 10 s");
        assert!(min >= 0.8 * dr, "{name}: gap fell to {min}");
        assert!((v - 17.6).abs() < 0.3, "{name}: final speed {v}");
        assert!(sd < 3.0, "{name}: acceleration sd {sd} m/s² (chattering)");
    }
    // The measured acceleration fed back instead: the loop chatters.
    let mut fed = params;
    fed.follow.assume_zero_accel = false;
    let (_, accels, _) = follow_through_commands("cilqr", &fed);
    let a_last = &accels[accels.len() - 1500..];
    let flips = a_last.windows(2).filter(|w| (w[0] > 0.0) != (w[1] > 0.0)).count();
    eprintln!("measured acceleration fed back: {flips} sign changes of the acceleration in 10 s");
    assert!(
        flips > 100,
        "the measured-acceleration loop was expected to chatter ({flips} sign changes)"
    );
}
