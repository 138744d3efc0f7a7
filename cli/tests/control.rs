//! End-to-end: `vpd control solve` and `vpd bench control`.

use std::process::Command;

fn vpd(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vpd"))
        .args(args)
        .output()
        .expect("run vpd");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn json(args: &[&str]) -> serde_json::Value {
    let (code, out, err) = vpd(args);
    assert_eq!(code, 0, "vpd {args:?}: {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("vpd {args:?} printed no JSON ({e}): {out}"))
}

#[test]
fn lateral_solve_prints_plan_report_and_objective() {
    let v = json(&[
        "control",
        "solve",
        "--lateral",
        "--state",
        "-0.8,0,0.02,0",
        "--speed-mps",
        "20",
        "--json",
    ]);
    assert_eq!(v["problem"], "lateral");
    let plan = &v["plan"];
    assert_eq!(plan["controls"].as_array().unwrap().len(), 30);
    assert_eq!(plan["states"].as_array().unwrap().len(), 31);
    assert_eq!(plan["states"][0], serde_json::json!([-0.8, 0.0, 0.02, 0.0]));
    assert!(plan["controls"]
        .as_array()
        .unwrap()
        .iter()
        .all(|u| u.as_f64().unwrap().abs() <= std::f64::consts::PI / 6.0));
    assert_eq!(v["report"]["converged"], true);
    assert_eq!(v["cost"], v["report"]["cost"]);
    let o = &v["objective"];
    assert_eq!(o["t"], v["report"]["final_t"]);
    assert_eq!(o["q_diag"], serde_json::json!([20.0, 1.0, 20.0, 1.0]));
    assert_eq!(o["horizon"], 30);
    let names: Vec<&str> = o["terms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["tracking", "effort", "steer_log_barrier", "offset_exp_barrier"]
    );
    // Right of the lane centre (offset < 0) the car steers left (positive).
    assert!(v["plan"]["controls"][0].as_f64().unwrap() > 0.0);
    assert!(v["command"]["steer_cmd"].as_f64().unwrap() > 0.0);
}

#[test]
fn longitudinal_solve_with_cilqr_and_sqp() {
    for c in ["cilqr", "sqp"] {
        let v = json(&[
            "control",
            "solve",
            "--longitudinal",
            "--state",
            "30,22,0",
            "--lead-speed-mps",
            "18",
            "--controller",
            c,
            "--json",
        ]);
        assert_eq!(v["report"]["converged"], true, "{c}: {}", v["report"]);
        let j = v["plan"]["controls"].as_array().unwrap();
        assert_eq!(j.len(), 30);
        assert!(j.iter().all(|u| u.as_f64().unwrap().abs() <= 1.0));
        assert!(v["plan"]["states"]
            .as_array()
            .unwrap()
            .iter()
            .all(|x| x[2].as_f64().unwrap().abs() <= 5.0 + 1e-9));
        let kinds: Vec<&str> = v["objective"]["terms"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t["kind"].as_str().unwrap())
            .collect();
        assert_eq!(kinds.contains(&"constraint"), c == "sqp");
    }
    // gap,accel with --speed is the same problem as gap,speed,accel.
    let a = json(&[
        "control",
        "solve",
        "--longitudinal",
        "--state",
        "30,22,0",
        "--lead-speed-mps",
        "18",
        "--json",
    ]);
    let b = json(&[
        "control",
        "solve",
        "--longitudinal",
        "--state",
        "30,0",
        "--speed-mps",
        "22",
        "--lead-speed-mps",
        "18",
        "--json",
    ]);
    assert_eq!(a["plan"], b["plan"]);
}

#[test]
fn bad_input_is_refused_with_a_reason() {
    let (code, _, err) = vpd(&[
        "control",
        "solve",
        "--lateral",
        "--state",
        "1,2,3",
        "--speed-mps",
        "20",
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("got 3 values"), "{err}");
    let (code, _, err) = vpd(&["control", "solve", "--lateral", "--state", "1,0"]);
    assert_eq!(code, 1);
    assert!(err.contains("--speed"), "{err}");
    let (code, _, err) = vpd(&["control", "solve", "--longitudinal", "--state", "30,20,0"]);
    assert_eq!(code, 1);
    assert!(err.contains("--lead-speed"), "{err}");
    let (code, _, err) = vpd(&[
        "control",
        "solve",
        "--lateral",
        "--state",
        "1,0",
        "--speed-mps",
        "20",
        "--controller",
        "pid",
    ]);
    assert_eq!(code, 2, "an unknown controller is a usage error");
    assert!(err.contains("pid") && err.contains("vpc-sqp"), "{err}");
    let (code, _, _) = vpd(&["control", "solve", "--state", "1,0", "--speed-mps", "20"]);
    assert_eq!(code, 2, "neither --lateral nor --longitudinal is a usage error");
    let (code, _, err) = vpd(&[
        "control",
        "solve",
        "--lateral",
        "--state",
        "1,0",
        "--speed-mps",
        "20",
        "--params",
        "/nonexistent/p.json",
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("/nonexistent/p.json"), "{err}");
}

#[test]
fn params_file_changes_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("p.json");
    std::fs::write(
        &p,
        r#"{"lateral": {"q_diag": [5.0, 1.0, 5.0, 1.0], "solver": {"t_final": 100.0}}}"#,
    )
    .unwrap();
    let v = json(&[
        "control",
        "solve",
        "--lateral",
        "--state",
        "0.5,0",
        "--speed-mps",
        "20",
        "--params",
        p.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(v["objective"]["q_diag"], serde_json::json!([5.0, 1.0, 5.0, 1.0]));
    assert_eq!(v["objective"]["t"], 100.0);
}

#[test]
fn bench_control_reports_percentiles_beside_the_paper() {
    let v = json(&["bench", "control", "--samples", "40", "--json"]);
    for key in [
        "lateral_cilqr",
        "longitudinal_cilqr",
        "lateral_sqp",
        "longitudinal_sqp",
        "vpc",
    ] {
        let e = &v[key];
        let (p50, p99) = (e["p50_us"].as_f64().unwrap(), e["p99_us"].as_f64().unwrap());
        assert!(p50 > 0.0 && p99 >= p50, "{key}: {e}");
        assert!(
            e["cold"]["p50_us"].as_f64().unwrap() > 0.0 && e["warm"]["samples"].as_u64().unwrap() > 0,
            "{key}: {e}"
        );
        assert!(e["paper_ms"].as_f64().is_some(), "{key}");
    }
    assert_eq!(v["lateral_cilqr"]["paper_ms"], 0.58);
    assert_eq!(v["longitudinal_sqp"]["paper_ms"], 14.01);
}

/// Issue 20: each of these `--params` files made `control solve` panic (horizon 0, steer_max < 0,
/// jerk min > max), allocate 80 GB (horizon 100000) or never return (t_growth 1); a misspelled
/// key was ignored. Each is now exit 1 naming the file and the parameter.
#[test]
fn hostile_params_are_refused_with_their_names() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/hostile_params");
    for (file, problem, name) in [
        ("lat_horizon_0.json", "--lateral", "lateral.horizon"),
        ("lat_horizon_100000.json", "--lateral", "lateral.horizon"),
        ("lat_steer_max_-1.json", "--lateral", "lateral.steer_max_rad"),
        ("lon_horizon_0.json", "--longitudinal", "longitudinal.horizon"),
        (
            "lon_jerk_min_above_max.json",
            "--longitudinal",
            "longitudinal.jerk_min",
        ),
        ("tg.json", "--lateral", "lateral.solver.t_growth"),
        ("misspelled.json", "--lateral", "horizn"),
    ] {
        let path = format!("{dir}/{file}");
        let state = if problem == "--lateral" {
            "0.5,0,0,0"
        } else {
            "30,22,0"
        };
        for controller in ["cilqr", "sqp"] {
            let (code, _, err) = vpd(&[
                "control",
                "solve",
                problem,
                "--controller",
                controller,
                "--state",
                state,
                "--speed",
                "20",
                "--lead-speed",
                "18",
                "--params",
                &path,
            ]);
            assert_eq!(code, 1, "{file} {controller}: {err}");
            assert!(
                err.contains(file) && err.contains(name),
                "{file} {controller}: {err}"
            );
        }
    }
}

/// `--speed` and `--lead-speed` are km/h, as in replay, synth and sweep; `--speed-mps` and
/// `--lead-speed-mps` give the problem's own unit. Issue 17: `--speed` was m/s here only.
#[test]
fn speeds_are_km_h_unless_the_flag_says_m_s() {
    let kmh = json(&[
        "control",
        "solve",
        "--lateral",
        "--state",
        "0.5,0",
        "--speed",
        "72",
        "--json",
    ]);
    let mps = json(&[
        "control",
        "solve",
        "--lateral",
        "--state",
        "0.5,0",
        "--speed-mps",
        "20",
        "--json",
    ]);
    assert_eq!(kmh["speed_mps"], 20.0);
    assert_eq!(kmh["plan"], mps["plan"]);
    let kmh = json(&[
        "control",
        "solve",
        "--longitudinal",
        "--state",
        "30,22,0",
        "--lead-speed",
        "64.8",
        "--json",
    ]);
    let mps = json(&[
        "control",
        "solve",
        "--longitudinal",
        "--state",
        "30,22,0",
        "--lead-speed-mps",
        "18",
        "--json",
    ]);
    assert!((kmh["lead_speed_mps"].as_f64().unwrap() - 18.0).abs() < 1e-12);
    assert_eq!(
        kmh["plan"]["controls"].as_array().unwrap().len(),
        mps["plan"]["controls"].as_array().unwrap().len()
    );
    let (code, _, err) = vpd(&[
        "control",
        "solve",
        "--lateral",
        "--state",
        "0.5,0",
        "--speed",
        "72",
        "--speed-mps",
        "20",
    ]);
    assert_eq!(code, 2, "{err}");
}
