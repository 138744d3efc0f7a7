//! End-to-end tests of `vpd replay`, `vpd sweep` and `vpd report` on the binary.
use std::path::Path;
use std::process::{Command, Output};
use vpd_replay::metrics::{meta, read_metrics, MetricsFile, COLUMNS};
use vpd_replay::{EndReason, Outcome};

fn vpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vpd"))
}

fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "vpd failed ({:?}):\n{}\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn closed(out: &Path, controller: &str, extra: &[&str]) -> Output {
    vpd()
        .args([
            "-q",
            "replay",
            "--mode",
            "closed",
            "--track",
            "track-a",
            "--speed",
            "76",
            "--perception",
            "oracle",
        ])
        .args(["--controller", controller, "-o"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn outcome(path: &Path) -> Outcome {
    let m = read_metrics(path).unwrap();
    serde_json::from_str(&m.metadata[meta::OUTCOME]).unwrap()
}

/// A log whose /perception/lanes hold NaN (heading on frames 10..20, every field on 30..35) and
/// whose /ego/state holds an infinite speed on frame 25, as a diverged model or a broken
/// recorder writes them.
fn non_finite_log(path: &Path) {
    use vpd_msgs::vpd::{EgoState, LaneEstimate};
    let mut w = vpd_log::LogWriter::create(path).unwrap();
    for k in 0..40u64 {
        let t = k * 50_000_000;
        let mut l = LaneEstimate {
            valid: true,
            heading_rad: 0.01,
            offset_m: 0.2,
            curvature_0: 0.001,
            curvature_10: 0.001,
            ..Default::default()
        };
        if (10..20).contains(&k) {
            l.heading_rad = f64::NAN;
        }
        if (30..35).contains(&k) {
            (l.heading_rad, l.offset_m, l.curvature_0, l.curvature_10) =
                (f64::NAN, f64::INFINITY, f64::NAN, f64::NEG_INFINITY);
        }
        w.write(vpd_msgs::topics::PERCEPTION_LANES, t, &l).unwrap();
        let speed = if k == 25 { f64::INFINITY } else { 20.0 };
        w.write(
            vpd_msgs::topics::EGO_STATE,
            t,
            &EgoState {
                speed_mps: speed,
                ..Default::default()
            },
        )
        .unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn open_loop_gives_the_controllers_no_nan_and_counts_what_it_replaced() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("nan.mcap");
    non_finite_log(&log);
    for controller in ["vpc-cilqr", "sqp", "stanley"] {
        let out = dir.path().join(format!("{controller}.parquet"));
        let o = ok(vpd()
            .args(["-q", "replay"])
            .arg(&log)
            .args(["--mode", "open", "--controller", controller, "--json", "-o"])
            .arg(&out)
            .output()
            .unwrap());
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(
            v["non_finite_inputs"], 16,
            "{controller}: 10 + 5 estimates, 1 ego state"
        );
        assert_eq!(v["non_finite_commands"], 0, "{controller}");
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(stderr.contains("16 frames had a non-finite estimate"), "{stderr}");
        let m = read_metrics(&out).unwrap();
        assert_eq!(m.metadata[meta::NON_FINITE_INPUTS], "16");
        assert_eq!(m.rows.len(), 40);
        for r in &m.rows {
            let held = (10..20).contains(&r.frame) || (30..35).contains(&r.frame);
            assert_eq!(r.perception_valid, !held, "{controller}: frame {}", r.frame);
            let v = [
                r.est_heading_rad,
                r.est_offset_m,
                r.est_curvature_0,
                r.est_curvature_10,
                r.speed_mps,
                r.steer_cmd,
                r.accel_cmd,
                r.brake_cmd,
            ];
            assert!(
                v.iter()
                    .chain(r.lat_cost.iter())
                    .chain(r.lon_cost.iter())
                    .all(|x| x.is_finite()),
                "{controller}: frame {}: {r:?}",
                r.frame
            );
            if held {
                // The last finite estimate: frame 9's (or 29's), not 0.
                assert_eq!(
                    (r.est_heading_rad, r.est_offset_m),
                    (0.01, 0.2),
                    "frame {}",
                    r.frame
                );
            }
        }
        assert_eq!(m.rows[25].speed_mps, 20.0, "the last finite speed");
    }
}

#[test]
fn closed_loop_completes_track_a_with_vpc_cilqr_and_oracle() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run.parquet");
    // The paper's TORCS car steers without a rate limit and the loop waits for the controller:
    // no added latency and a fast actuator (see the README on what the default plant does).
    ok(closed(
        &out,
        "vpc-cilqr",
        &["--latency", "fixed:0", "--steer-rate", "100"],
    ));
    let o = outcome(&out);
    assert_eq!(o.end, EndReason::Finish, "{o:?}");
    assert!(o.s_m >= 2843.0 - 1.0, "{o:?}");
    let m = read_metrics(&out).unwrap();
    assert_eq!(m.rows.len() as u64, o.frames);
    assert!(m.rows.iter().all(|r| r.true_offset_m.unwrap().abs() <= 2.0));
    assert!(
        m.rows.iter().any(|r| r.vpc_correction != 0.0),
        "VPC acted somewhere on the lap"
    );
    let cfg: serde_json::Value = serde_json::from_str(&m.metadata[meta::CONFIG]).unwrap();
    assert_eq!(cfg["controller"], "vpc-cilqr");
    assert_eq!(m.metadata[meta::SEED], "0");
    assert!(!m.metadata[meta::GIT_SHA].is_empty());
}

#[test]
fn measured_rates_keep_vpc_cilqr_on_track_a_under_the_paper_latency() {
    // With the paper's zero-rate assumption the Table IX delays, when the world does not wait
    // for them (--timing physical), drive VPC-CILQR off Track A; measured offset and heading rates
    // (v sin(heading), yaw rate - v curvature) keep it on.
    let dir = tempfile::tempdir().unwrap();
    let zero = dir.path().join("zero.parquet");
    let measured = dir.path().join("measured.parquet");
    ok(closed(
        &zero,
        "vpc-cilqr",
        &["--latency", "paper", "--timing", "physical"],
    ));
    ok(closed(
        &measured,
        "vpc-cilqr",
        &["--latency", "paper", "--timing", "physical", "--measured-rates"],
    ));
    assert_eq!(outcome(&zero).end, EndReason::Departure, "{:?}", outcome(&zero));
    let o = outcome(&measured);
    assert_eq!(o.end, EndReason::Finish, "{o:?}");
    let cfg: serde_json::Value =
        serde_json::from_str(&read_metrics(&measured).unwrap().metadata[meta::CONFIG]).unwrap();
    assert_eq!(cfg["measured_rates"], true, "the option is recorded with the run");
}

#[test]
fn same_seed_same_rows_and_against_passes_on_itself() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.parquet");
    let b = dir.path().join("b.parquet");
    let args = ["--latency", "paper", "--distance", "150", "--seed", "3"];
    ok(closed(&a, "cilqr", &args));
    let mut with_ref = args.to_vec();
    let a_s = a.to_string_lossy().into_owned();
    with_ref.extend(["--against", a_s.as_str()]);
    let out = ok(closed(&b, "cilqr", &with_ref));
    assert!(String::from_utf8_lossy(&out.stderr).contains("against: OK"));
    let (ra, rb) = (read_metrics(&a).unwrap(), read_metrics(&b).unwrap());
    assert_eq!(ra.rows.len(), rb.rows.len());
    for (x, y) in ra.rows.iter().zip(&rb.rows) {
        for (i, c) in COLUMNS.iter().enumerate() {
            if !c.timing {
                let (u, v) = (x.value(i), y.value(i));
                assert!(
                    u == v || (u.unwrap_or(0.0).is_nan() && v.unwrap_or(0.0).is_nan()),
                    "{} differs at frame {}",
                    c.name,
                    x.frame
                );
            }
        }
    }
    // Another seed gives other noise.
    let c = dir.path().join("c.parquet");
    ok(closed(
        &c,
        "cilqr",
        &["--latency", "paper", "--distance", "150", "--seed", "4"],
    ));
    let rc = read_metrics(&c).unwrap();
    assert_ne!(ra.rows[5].est_offset_m, rc.rows[5].est_offset_m);
}

#[test]
fn against_fails_with_exit_3_on_a_changed_controller() {
    let dir = tempfile::tempdir().unwrap();
    let reference = dir.path().join("ref.parquet");
    ok(closed(
        &reference,
        "vpc-cilqr",
        &["--distance", "120", "--latency", "fixed:0"],
    ));
    let run = dir.path().join("run.parquet");
    let out = closed(
        &run,
        "cilqr",
        &[
            "--distance",
            "120",
            "--latency",
            "fixed:0",
            "--against",
            &reference.to_string_lossy(),
        ],
    );
    assert_eq!(
        out.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("DRIFT") && err.contains("steer_cmd"), "{err}");
}

#[test]
fn departure_is_detected_when_steering_is_disabled() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run.parquet");
    ok(closed(&out, "vpc-cilqr", &["--disable-steering"]));
    let o = outcome(&out);
    assert_eq!(o.end, EndReason::Departure, "{o:?}");
    assert!(o.offset_m.abs() > 2.0 && o.s_m < 2843.0, "{o:?}");
    let m = read_metrics(&out).unwrap();
    let last = m.rows.last().unwrap();
    assert!(last.departed);
    assert!(
        m.rows[..m.rows.len() - 1].iter().all(|r| !r.departed),
        "the run ends at the first departure"
    );
    assert!(m.rows.iter().all(|r| r.steer_cmd == 0.0));
}

#[test]
fn open_loop_on_a_synthetic_log() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("sample.mcap");
    ok(vpd()
        .args([
            "-q",
            "synth",
            "--track",
            "track-b",
            "--duration",
            "4",
            "--size",
            "64x64",
            "--seed",
            "2",
            "-o",
        ])
        .arg(&log)
        .output()
        .unwrap());
    let out = dir.path().join("open.parquet");
    let o = ok(vpd()
        .args(["-q", "replay"])
        .arg(&log)
        .args(["--mode", "open", "--controller", "vpc-cilqr", "--json", "-o"])
        .arg(&out)
        .output()
        .unwrap());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["perception_source"], "ground_truth");
    let m = read_metrics(&out).unwrap();
    assert_eq!(m.rows.len() as u64, v["outcome"]["frames"].as_u64().unwrap());
    assert!(m.rows.len() >= 70, "4 s at 20 Hz");
    assert!(m
        .rows
        .iter()
        .all(|r| r.true_offset_m.is_some() && r.lat_iterations > 0));
    // Steering answers the offset: the car left of centre is steered right, and vice versa.
    let opposite = m
        .rows
        .iter()
        .filter(|r| r.est_offset_m.abs() > 0.3)
        .filter(|r| r.steer_cmd * r.est_offset_m < 0.0)
        .count();
    let big = m.rows.iter().filter(|r| r.est_offset_m.abs() > 0.3).count();
    assert!(opposite * 10 >= big * 7, "{opposite} of {big}");
    let cfg: serde_json::Value = serde_json::from_str(&m.metadata[meta::CONFIG]).unwrap();
    assert_eq!(cfg["mode"], "open");
    assert_eq!(cfg["track"], "track-b");
    // A log without perception or ground truth is refused with its name.
    let bad = dir.path().join("bad.mcap");
    std::fs::write(&bad, b"not an mcap").unwrap();
    let o = vpd()
        .args(["-q", "replay"])
        .arg(&bad)
        .args(["-o"])
        .arg(dir.path().join("x.parquet"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.mcap"));
    assert!(!dir.path().join("x.parquet").exists());
}

#[test]
fn sweep_resumes_and_report_writes_tables_and_figures() {
    let dir = tempfile::tempdir().unwrap();
    let sweep = dir.path().join("sweep");
    let run = |extra: &[&str]| {
        vpd()
            .args([
                "-q",
                "sweep",
                "--controllers",
                "vpc-cilqr,cilqr",
                "--tracks",
                "track-a",
                "--speeds",
                "76",
            ])
            .args(["--latency", "paper", "--distance", "100", "-j", "2", "-o"])
            .arg(&sweep)
            .args(extra)
            .output()
            .unwrap()
    };
    let first = ok(run(&[]));
    assert!(String::from_utf8_lossy(&first.stderr).contains("2 cells, 0 already finished, 2 run"));
    let cell =
        sweep.join("controller=cilqr/track=track-a/speed=76/latency=paper/perception=oracle/part-0.parquet");
    assert!(cell.exists());
    let again = ok(run(&[]));
    assert!(String::from_utf8_lossy(&again.stderr).contains("2 cells, 2 already finished, 0 run"));

    let figs = dir.path().join("figs");
    let md = dir.path().join("report.md");
    let o = ok(vpd()
        .args(["-q", "report"])
        .arg(&sweep)
        .arg("--figures")
        .arg(&figs)
        .arg("-o")
        .arg(&md)
        .output()
        .unwrap());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("Table VIII") && text.contains("Table IX"), "{text}");
    assert!(
        text.contains("| lane-keeping | track-a | 76 | vpc-cilqr |"),
        "{text}"
    );
    assert!(
        text.contains("(0.0980)"),
        "the paper's offset MAE beside ours: {text}"
    );
    assert_eq!(std::fs::read_to_string(&md).unwrap().trim(), text.trim());
    let pngs: Vec<_> = std::fs::read_dir(&figs).unwrap().collect();
    assert_eq!(pngs.len(), 2);
    let o = ok(vpd()
        .args(["-q", "report", "--json"])
        .arg(&sweep)
        .output()
        .unwrap());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["accuracy"].as_array().unwrap().len(), 2);
    assert_eq!(v["timing"][0]["paper_lateral_ms"], 0.58);
}

#[test]
fn sweep_runs_a_cell_again_when_its_settings_changed() {
    let dir = tempfile::tempdir().unwrap();
    let sweep = dir.path().join("sweep");
    let run = |distance: &str| {
        ok(vpd()
            .args(["-q", "sweep", "--controllers", "cilqr", "--tracks", "track-a"])
            .args(["--speeds", "76", "--latency", "fixed:0", "-j", "1"])
            .args(["--distance", distance, "-o"])
            .arg(&sweep)
            .output()
            .unwrap())
    };
    let cell = sweep
        .join("controller=cilqr/track=track-a/speed=76/latency=fixed-0/perception=oracle/part-0.parquet");
    let first = run("40");
    assert!(String::from_utf8_lossy(&first.stderr).contains("1 cells, 0 already finished, 1 run"));
    let rows = read_metrics(&cell).unwrap().rows.len();
    let same = run("40");
    assert!(String::from_utf8_lossy(&same.stderr).contains("1 cells, 1 already finished, 0 run"));
    let changed = run("60");
    let err = String::from_utf8_lossy(&changed.stderr);
    assert!(
        err.contains("max_distance_m 40 -> 60") && err.contains("running it again"),
        "the changed setting is named: {err}"
    );
    assert!(err.contains("1 cells, 0 already finished, 1 run"), "{err}");
    let m = read_metrics(&cell).unwrap();
    assert!(m.rows.len() > rows, "{} rows, {rows} before", m.rows.len());
    let cfg: serde_json::Value = serde_json::from_str(&m.metadata[meta::CONFIG]).unwrap();
    assert_eq!(cfg["max_distance_m"], 60.0);
    assert_eq!(outcome(&cell).end, EndReason::DistanceLimit);
}

#[test]
fn bad_flags_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.parquet");
    let o = closed(&out, "vpc-cilqr", &["--latency", "slow"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected measured, paper or fixed:MS"));
    let o = closed(&out, "nope", &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        o.status.code(),
        Some(2),
        "an unknown controller is a usage error: {err}"
    );
    assert!(
        err.contains("'nope'") && err.contains("vpc-cilqr, cilqr, vpc-sqp, sqp, stanley"),
        "the valid values are listed: {err}"
    );
    let o = vpd()
        .args([
            "-q",
            "replay",
            "--mode",
            "closed",
            "--track",
            "no-such-track",
            "-o",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no-such-track"));
    assert!(!out.exists());
}

#[test]
fn recorded_closed_loop_replays_open_loop_to_the_same_steering() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec.mcap");
    let run = dir.path().join("closed.parquet");
    ok(vpd()
        .args([
            "-q",
            "replay",
            "--mode",
            "closed",
            "--track",
            "track-b",
            "--speed",
            "50",
            "--controller",
            "cilqr",
        ])
        .args(["--distance", "30", "--record"])
        .arg(&rec)
        .arg("-o")
        .arg(&run)
        .output()
        .unwrap());
    let r = vpd_log::LogReader::open(&rec).unwrap();
    for t in [
        vpd_msgs::topics::CAMERA_FRONT,
        vpd_msgs::topics::PERCEPTION_LANES,
        vpd_msgs::topics::CONTROL_COMMAND,
        vpd_msgs::topics::GROUND_TRUTH_STATE,
        vpd_msgs::topics::EGO_STATE,
        vpd_msgs::topics::RADAR_FRONT,
    ] {
        assert!(r.count(t).unwrap() > 0, "{t} recorded");
    }
    let open = dir.path().join("open.parquet");
    ok(vpd()
        .args(["-q", "replay"])
        .arg(&rec)
        .args(["--controller", "cilqr", "-o"])
        .arg(&open)
        .output()
        .unwrap());
    let m = read_metrics(&open).unwrap();
    assert!(m.rows.len() > 50);
    // The same estimate and speed give the same optimum, whatever the warm start.
    for row in &m.rows {
        let d = row.steer_diff.expect("a recorded command at every frame");
        assert!(d.abs() < 1e-6, "frame {}: steer differs by {d}", row.frame);
    }
}

#[test]
fn open_loop_on_the_bundled_sample() {
    let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("../sample_logs/sample.mcap");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sample.parquet");
    ok(vpd()
        .args(["-q", "replay"])
        .arg(&sample)
        .args(["--controller", "cilqr", "-o"])
        .arg(&out)
        .output()
        .unwrap());
    let m = read_metrics(&out).unwrap();
    assert_eq!(m.rows.len(), 400, "20 s at 20 Hz");
    let cfg: serde_json::Value = serde_json::from_str(&m.metadata[meta::CONFIG]).unwrap();
    assert_eq!(cfg["scenario"], "car-following");
    assert_eq!(cfg["perception"], "ground_truth");
    // The radar sees the lead car and the longitudinal controller follows it.
    assert!(
        m.rows.iter().filter(|r| r.radar_gap_m.is_some()).count() > 150,
        "the radar loses the lead on the bends (10 degree field of view)"
    );
    assert!(m.rows.iter().any(|r| r.following && r.lon_iterations > 0));
    let o = ok(vpd().args(["-q", "report", "--json"]).arg(&out).output().unwrap());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["accuracy"][0]["maneuver"], "car-following");
}

#[test]
fn closed_loop_with_the_shipped_model() {
    // The shipped compact model is untrained: this checks the wiring (render, inference, lane
    // fit, metadata), not the driving.
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mtunet-compact.onnx");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("model.parquet");
    ok(vpd()
        .args([
            "-q",
            "replay",
            "--mode",
            "closed",
            "--track",
            "track-b",
            "--speed",
            "50",
            "--controller",
            "cilqr",
        ])
        .args(["--perception", "model", "--distance", "20", "--model"])
        .arg(&model)
        .arg("-o")
        .arg(&out)
        .arg("--record")
        .arg(dir.path().join("rec.mcap"))
        .output()
        .unwrap());
    let m = read_metrics(&out).unwrap();
    assert_eq!(m.metadata[meta::MODEL_SHA256].len(), 64);
    // The recording's perception messages are vpd infer's: the frame's own fit beside the
    // estimate the controllers got.
    let rec = vpd_log::LogReader::open(dir.path().join("rec.mcap")).unwrap();
    let lanes: Vec<(u64, vpd_msgs::vpd::LaneEstimate)> = rec
        .read(vpd_msgs::topics::PERCEPTION_LANES, &Default::default())
        .unwrap();
    assert!(!lanes.is_empty());
    // Every frame also carries what `vpd synth` writes with it (the camera's calibration and
    // mount, the true mask and boxes), so vpd infer and vpd dataset export read a record as a log.
    for t in [
        vpd_msgs::topics::CAMERA_CALIBRATION,
        vpd_msgs::topics::TF,
        vpd_msgs::topics::GROUND_TRUTH_LANE_MASK,
        vpd_msgs::topics::GROUND_TRUTH_BOXES,
    ] {
        assert_eq!(rec.count(t).unwrap(), lanes.len() as u64, "{t} at every frame");
    }
    let fitted: Vec<_> = lanes.iter().map(|(_, l)| l).filter(|l| l.valid).collect();
    assert!(!fitted.is_empty(), "two lines found on a straight");
    for l in &fitted {
        assert_eq!(l.estimator, "kalman");
        assert!(l.left.is_some() && l.right.is_some());
        assert!((3.0..5.0).contains(&l.lane_width_m), "{l:?}");
        assert_eq!(l.road_type_probs.len(), 3);
    }
    assert!(
        fitted.iter().any(|l| l.offset_raw_m != l.offset_m)
            && fitted.iter().any(|l| l.heading_pose_rad != l.heading_rad),
        "the raw fit and the pose head are recorded, not copies of the estimate"
    );
    let frames: Vec<_> = m.rows.iter().filter(|r| r.new_frame).collect();
    assert!(!frames.is_empty());
    assert!(frames
        .iter()
        .all(|r| r.inference_ms > 0.0 && r.render_time_ms > 0.0));
    // Without --model the shipped model is found at run time (here: in the working tree).
    let default = dir.path().join("default.parquet");
    ok(vpd()
        .args([
            "-q",
            "replay",
            "--mode",
            "closed",
            "--perception",
            "model",
            "--distance",
            "20",
            "-o",
        ])
        .arg(&default)
        .output()
        .unwrap());
    assert_eq!(
        read_metrics(&default).unwrap().metadata[meta::MODEL_SHA256],
        m.metadata[meta::MODEL_SHA256],
        "the default is the shipped model"
    );
    // A named model that does not exist is an error naming it.
    let o = vpd()
        .args([
            "-q",
            "replay",
            "--mode",
            "closed",
            "--perception",
            "model",
            "--model",
            "nope.onnx",
            "-o",
        ])
        .arg(dir.path().join("x.parquet"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("nope.onnx"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The largest true offset of a run, m.
fn largest_offset(m: &MetricsFile) -> f64 {
    m.rows
        .iter()
        .map(|r| r.true_offset_m.unwrap().abs())
        .fold(0.0, f64::max)
}

/// A closed-loop run with every setting at its default but the track, speed, distance and `extra`.
fn defaults_run(
    out: &Path,
    controller: &str,
    track: &str,
    speed: &str,
    distance: &str,
    extra: &[&str],
) -> Outcome {
    ok(vpd()
        .args([
            "-q",
            "replay",
            "--mode",
            "closed",
            "--controller",
            controller,
            "--track",
            track,
        ])
        .args(["--speed", speed, "--distance", distance, "-o"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap());
    outcome(out)
}

#[test]
fn the_defaults_drive_each_built_in_track() {
    // The defaults model the paper's TORCS setup (sync timing, TORCS car1-trb1 steering, the
    // paper's zero rates): the lane-keeping controllers stay in lane on the bends of both tracks
    // (Track A's first 1.2 km holds its 40 m bends; Track B's first 1.5 km its 25-40 m ones).
    let dir = tempfile::tempdir().unwrap();
    for (controller, track, speed, distance) in [
        ("vpc-cilqr", "track-a", "76", "1200"),
        ("cilqr", "track-a", "76", "1200"),
        ("vpc-cilqr", "track-b", "60", "1500"),
        ("sqp", "track-b", "50", "1500"),
    ] {
        let out = dir.path().join(format!("{controller}-{track}.parquet"));
        let o = defaults_run(&out, controller, track, speed, distance, &[]);
        assert_eq!(o.end, EndReason::DistanceLimit, "{controller} {track}: {o:?}");
        let m = read_metrics(&out).unwrap();
        let mae = m.rows.iter().map(|r| r.true_offset_m.unwrap().abs()).sum::<f64>() / m.rows.len() as f64;
        let max = largest_offset(&m);
        assert!(
            mae < 0.15 && max < 1.2,
            "{controller} {track}: offset MAE {mae}, max {max}"
        );
        let cfg: serde_json::Value = serde_json::from_str(&m.metadata[meta::CONFIG]).unwrap();
        assert_eq!(cfg["timing"], "sync");
        assert!((cfg["steer_lock_rad"].as_f64().unwrap() - 21f64.to_radians()).abs() < 1e-12);
    }
}

/// Two 22 m hairpins joined by 200 m straights (TORCS's format): 76 km/h asks 20 m/s^2 of a
/// grip of 18.8.
const HAIRPINS: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<params name="hairpins" type="trackdef" mode="mw">
  <section name="Main Track">
    <attnum name="width" unit="m" val="12.0"/>
    <section name="Track Segments">
      <section name="s1"><attstr name="type" val="str"/><attnum name="lg" unit="m" val="200"/></section>
      <section name="h1"><attstr name="type" val="lft"/><attnum name="radius" unit="m" val="22"/><attnum name="arc" unit="deg" val="180"/></section>
      <section name="s2"><attstr name="type" val="str"/><attnum name="lg" unit="m" val="200"/></section>
      <section name="h2"><attstr name="type" val="lft"/><attnum name="radius" unit="m" val="22"/><attnum name="arc" unit="deg" val="180"/></section>
    </section>
  </section>
</params>"#;

#[test]
fn the_curve_speed_limit_brakes_for_a_corner_beyond_grip() {
    let dir = tempfile::tempdir().unwrap();
    let xml = dir.path().join("hairpins.xml");
    std::fs::write(&xml, HAIRPINS).unwrap();
    let track = format!("torcs:{}", xml.display());
    // One cruise speed throughout (the limit off) cannot hold the first hairpin ...
    let off = dir.path().join("off.parquet");
    let o = defaults_run(&off, "vpc-cilqr", &track, "76", "0", &["--curve-accel", "0"]);
    assert_eq!(o.end, EndReason::Departure, "{o:?}");
    assert!(o.s_m > 200.0 && o.s_m < 270.0, "left in the first hairpin: {o:?}");
    // ... the default limit slows the car to about sqrt(14 * 22) = 17.5 m/s there and the lap ends.
    let on = dir.path().join("on.parquet");
    let o = defaults_run(&on, "vpc-cilqr", &track, "76", "0", &[]);
    assert_eq!(o.end, EndReason::Finish, "{o:?}");
    let m = read_metrics(&on).unwrap();
    let min_target = m
        .rows
        .iter()
        .map(|r| r.target_speed_mps)
        .fold(f64::INFINITY, f64::min);
    let min_speed = m.rows.iter().map(|r| r.speed_mps).fold(f64::INFINITY, f64::min);
    assert!(
        min_target < 20.0 && min_speed < 19.5,
        "target {min_target}, speed {min_speed}"
    );
    // Straights run at the cruise speed.
    assert!(m
        .rows
        .iter()
        .any(|r| (r.target_speed_mps - 76.0 / 3.6).abs() < 1e-9));
    // The car brakes into the hairpin (no lead to brake for) ...
    assert!(m.rows.iter().any(|r| r.brake_cmd > 0.5));
    // ... and with the curve brake off it only coasts down.
    let coast = dir.path().join("coast.parquet");
    defaults_run(&coast, "vpc-cilqr", &track, "76", "0", &["--curve-brake", "0"]);
    let c = read_metrics(&coast).unwrap();
    assert!(c.rows.iter().all(|r| r.brake_cmd == 0.0));
}

/// A random track whose corners are plain arcs (as TORCS builds them), at 76 km/h with oracle
/// perception and every default: the car slows for the corners and finishes. It left before the
/// curve brake, and with the curve-speed limit at 17 m/s^2.
#[test]
fn plain_arc_corners_are_driven_with_the_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("arcs.parquet");
    let o = defaults_run(&out, "vpc-cilqr", "random:2:0.08:arcs", "76", "0", &[]);
    assert_eq!(o.end, EndReason::Finish, "{o:?}");
    let m = read_metrics(&out).unwrap();
    let worst = largest_offset(&m);
    assert!(worst < 1.5, "largest offset {worst} m");
    let left = dir.path().join("left.parquet");
    let o = defaults_run(
        &left,
        "vpc-cilqr",
        "random:2:0.08:arcs",
        "76",
        "0",
        &["--curve-accel", "17", "--curve-brake", "0"],
    );
    assert_eq!(o.end, EndReason::Departure, "{o:?}");
}

/// The same kind of track at 60 km/h with the lane fit in the loop (`--perception mask`: the
/// rendered frames' true masks): the camera shows nothing of the first metres ahead of the car,
/// so a few metres before each corner only its arc is in view. Read back at the car, the fit
/// put the car in the arc already (heading off by 0.2 rad) and the car left at the first corner
/// (75 m); read where the lines are seen (the Kalman estimator's default) it drives on.
#[test]
fn the_lane_fit_drives_into_plain_arc_corners() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("near.parquet");
    let o = defaults_run(
        &out,
        "vpc-cilqr",
        "random:4:0.08:arcs",
        "60",
        "600",
        &["--perception", "mask"],
    );
    assert_eq!(o.end, EndReason::DistanceLimit, "{o:?}");
    let m = read_metrics(&out).unwrap();
    let worst = largest_offset(&m);
    assert!(worst < 1.0, "largest offset {worst} m");
    let at_car = dir.path().join("at-car.parquet");
    let o = defaults_run(
        &at_car,
        "vpc-cilqr",
        "random:4:0.08:arcs",
        "60",
        "600",
        &["--perception", "mask", "--kalman", "near=false"],
    );
    assert_eq!(o.end, EndReason::Departure, "{o:?}");
    assert!(o.s_m < 150.0, "{o:?}");
}

#[test]
fn the_defaults_are_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.parquet"), dir.path().join("b.parquet"));
    defaults_run(&a, "vpc-cilqr", "track-b", "60", "400", &[]);
    defaults_run(&b, "vpc-cilqr", "track-b", "60", "400", &[]);
    let (ma, mb) = (read_metrics(&a).unwrap(), read_metrics(&b).unwrap());
    assert_eq!(ma.rows.len(), mb.rows.len());
    for (x, y) in ma.rows.iter().zip(&mb.rows) {
        assert_eq!(
            (
                x.true_offset_m,
                x.true_heading_rad,
                x.steer_cmd,
                x.applied_steer_cmd
            ),
            (
                y.true_offset_m,
                y.true_heading_rad,
                y.steer_cmd,
                y.applied_steer_cmd
            )
        );
    }
}

#[test]
fn the_defaults_drive_with_the_shipped_model() {
    // Model perception with every default (the shipped model found at run time, the Kalman lane
    // estimator): the first bends of both built-in tracks, in lane and near its centre.
    let dir = tempfile::tempdir().unwrap();
    for (track, speed, distance) in [("track-a", "76", "500"), ("track-b", "60", "500")] {
        let out = dir.path().join(format!("model-{track}.parquet"));
        let o = defaults_run(
            &out,
            "vpc-cilqr",
            track,
            speed,
            distance,
            &["--perception", "model"],
        );
        assert_eq!(o.end, EndReason::DistanceLimit, "{track}: {o:?}");
        let m = read_metrics(&out).unwrap();
        let n = m.rows.len() as f64;
        let mae = m.rows.iter().map(|r| r.true_offset_m.unwrap().abs()).sum::<f64>() / n;
        let est = m
            .rows
            .iter()
            .map(|r| (r.est_offset_m - r.true_offset_m.unwrap()).abs())
            .sum::<f64>()
            / n;
        assert!(
            mae < 0.2 && est < 0.1,
            "{track}: offset MAE {mae}, estimate error {est}"
        );
        assert_eq!(m.metadata[meta::MODEL_SHA256].len(), 64);
    }
}

/// Track B's 20 m hairpin (2740-2760 m) and its approach and exit, m along the track.
const TRACK_B_HAIRPIN: std::ops::Range<f64> = 2730.0..2790.0;

/// VPC-CILQR with every default but `perception` through Track B's hairpin at 60 km/h (2850 m
/// of the lap): the run must not leave the lane; its metrics.
fn track_b_hairpin_run(perception: &str) -> vpd_replay::metrics::MetricsFile {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join(format!("{perception}-hairpin.parquet"));
    let o = defaults_run(
        &out,
        "vpc-cilqr",
        "track-b",
        "60",
        "2850",
        &["--perception", perception],
    );
    assert_eq!(o.end, EndReason::DistanceLimit, "{perception}: {o:?}");
    read_metrics(&out).unwrap()
}

#[test]
fn the_shipped_model_drives_track_b_hairpin() {
    // The shipped model and every default: the lap that the lane-width gate (a two-line fit
    // narrower or wider than the lane is not a lane: in the hairpin, a chord across the bend)
    // brought home.
    let m = track_b_hairpin_run("model");
    let widest = m
        .rows
        .iter()
        .filter(|r| TRACK_B_HAIRPIN.contains(&r.s_m))
        .map(|r| r.true_offset_m.unwrap().abs())
        .fold(0.0, f64::max);
    // Measured: 1.13 m (without the gate the car leaves at 2759 m).
    assert!(widest < 1.5, "largest offset in the hairpin: {widest} m");
}

#[test]
fn ground_truth_masks_drive_track_b_hairpin() {
    // `--perception mask`: the rendered frames' true lane masks through the same lane fit and
    // Kalman estimator as the model's. Through the hairpin, where the shipped model's masks lose
    // the lane, a perfect segmentation keeps it: what is left of that failure is the model's.
    let m = track_b_hairpin_run("mask");
    assert_eq!(m.metadata[meta::MODEL_SHA256], "", "no model in a mask run");
    let hairpin: Vec<_> = m
        .rows
        .iter()
        .filter(|r| r.new_frame && TRACK_B_HAIRPIN.contains(&r.s_m))
        .collect();
    assert!(hairpin.len() > 50);
    let err: Vec<f64> = hairpin
        .iter()
        .map(|r| (r.est_offset_m - r.true_offset_m.unwrap()).abs())
        .collect();
    let mean = err.iter().sum::<f64>() / err.len() as f64;
    let max = err.iter().fold(0.0, |a: f64, &b| a.max(b));
    // Measured: 0.11 m mean, 0.29 m largest (the shipped model's: 0.45 m and 2.1 m, leaving,
    // before the lane-width gate).
    assert!(
        mean < 0.2 && max < 0.5,
        "estimate error in the hairpin: mean {mean} m, largest {max} m"
    );
}

#[test]
fn closed_loop_with_a_model_that_outputs_nan() {
    // Every output NaN (a diverged model): the run ends normally, the controllers never see a
    // NaN (no lines: perception_valid false on every frame, the estimate stays finite), and the
    // frames are counted in the metadata and on stderr.
    let model =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../crates/vpd-perception/tests/fixtures/nan.onnx");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("nan.parquet");
    let o = ok(vpd()
        .args([
            "replay",
            "--mode",
            "closed",
            "--perception",
            "model",
            "--distance",
            "30",
            "--model",
        ])
        .arg(&model)
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("non-finite model outputs"), "{stderr}");
    let m = read_metrics(&out).unwrap();
    let frames: Vec<_> = m.rows.iter().filter(|r| r.new_frame).collect();
    assert!(!frames.is_empty());
    assert_eq!(m.metadata[meta::NON_FINITE_INPUTS], frames.len().to_string());
    for r in &m.rows {
        assert!(!r.perception_valid, "{r:?}");
        assert!(
            [
                r.est_offset_m,
                r.est_heading_rad,
                r.est_curvature_0,
                r.steer_cmd,
                r.applied_steer_cmd.unwrap_or(0.0)
            ]
            .iter()
            .all(|v| v.is_finite()),
            "{r:?}"
        );
    }
    // A sound model counts none.
    let sound = dir.path().join("sound.parquet");
    defaults_run(
        &sound,
        "vpc-cilqr",
        "track-a",
        "76",
        "10",
        &["--perception", "model"],
    );
    assert_eq!(
        read_metrics(&sound).unwrap().metadata[meta::NON_FINITE_INPUTS],
        "0"
    );
}

#[test]
fn sweep_plans_and_runs_one_cell() {
    // What `python -m vpd_fleet sweep` builds on: --plan lists the cells with their state, --cell
    // runs one of them with the sweep's own naming and resume rules.
    let dir = tempfile::tempdir().unwrap();
    let sweep = dir.path().join("sweep");
    let run = |extra: &[&str]| {
        vpd()
            .args([
                "-q",
                "sweep",
                "--controllers",
                "vpc-cilqr,cilqr",
                "--tracks",
                "track-a",
            ])
            .args(["--speeds", "76", "--latency", "fixed:0", "--distance", "40", "-o"])
            .arg(&sweep)
            .args(extra)
            .output()
            .unwrap()
    };
    let states = |o: Output| -> Vec<(u64, String)> {
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        v["cells"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| {
                (
                    c["index"].as_u64().unwrap(),
                    c["state"].as_str().unwrap().to_string(),
                )
            })
            .collect()
    };
    let plan = ok(run(&["--plan"]));
    assert_eq!(states(plan), [(0, "missing".into()), (1, "missing".into())]);
    assert!(!sweep.exists(), "--plan writes nothing");
    let o = ok(run(&["--cell", "1", "--json"]));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (v["cells"].as_u64(), v["ran"].as_array().unwrap().len()),
        (Some(1), 1)
    );
    let cell = sweep
        .join("controller=cilqr/track=track-a/speed=76/latency=fixed-0/perception=oracle/part-0.parquet");
    assert!(cell.exists());
    assert_eq!(outcome(&cell).end, EndReason::DistanceLimit);
    assert_eq!(
        states(ok(run(&["--plan"]))),
        [(0, "missing".into()), (1, "finished".into())]
    );
    let again = ok(run(&["--cell", "1"]));
    assert!(String::from_utf8_lossy(&again.stderr).contains("1 cells, 1 already finished, 0 run"));
    let o = run(&["--cell", "2"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--cell 2: the grid has 2 cells"));
}

/// Open loop replays only the frames in `--start/--end`; a range with no frame, one past the end
/// of time, or `--start` in closed loop are clear errors.
#[test]
fn open_loop_replays_a_time_range() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("s.mcap");
    ok(vpd()
        .args([
            "-q",
            "synth",
            "--track",
            "track-a",
            "--duration",
            "3",
            "--size",
            "64x64",
            "-o",
        ])
        .arg(&log)
        .output()
        .unwrap());
    let t0 = vpd_log::copy::first_log_time(&log).unwrap().unwrap();
    let out = dir.path().join("r.parquet");
    let start_ns = format!("{}ns", t0 + 1_000_000_000);
    ok(vpd()
        .args(["-q", "replay"])
        .arg(&log)
        .args(["--start", &start_ns, "--end", "2.5", "-o"])
        .arg(&out)
        .output()
        .unwrap());
    let m = read_metrics(&out).unwrap();
    assert_eq!(m.rows.len(), 30, "1.5 s at 20 Hz");
    assert_eq!(m.rows[0].log_time_ns, t0 + 1_000_000_000);
    assert!(m.rows.iter().all(|r| r.log_time_ns < t0 + 2_500_000_000));
    let cfg: serde_json::Value = serde_json::from_str(&m.metadata[meta::CONFIG]).unwrap();
    assert_eq!(cfg["start_ns"], t0 + 1_000_000_000);
    let run = |args: &[&str]| {
        vpd()
            .args(["-q", "replay"])
            .args(args)
            .arg("-o")
            .arg(dir.path().join("x.parquet"))
            .output()
            .unwrap()
    };
    let l = log.to_str().unwrap();
    for (args, code, says) in [
        (
            vec![l, "--start", "10"],
            1,
            "no /perception/lanes or /ground_truth/state message in log time",
        ),
        (
            vec![l, "--start", "18446744073709551615ns"],
            1,
            "in log time [18446744073709551615, end)",
        ),
        (
            vec![l, "--start", "18446744073709551616"],
            2,
            "beyond the largest",
        ),
        (vec![l, "--start", "2", "--end", "1"], 2, "before --start"),
        (vec!["--mode", "closed", "--start", "1"], 2, "open-loop"),
        (vec![l, "--topic", "/ego/state"], 2, "--topic"),
        (vec![], 2, "--mode open needs a LOG.mcap"),
        (vec!["--mode", "closed", l], 2, "not a log"),
        (vec![l, "--record", "r.mcap"], 2, "--record is for closed loop"),
    ] {
        let o = run(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(!dir.path().join("x.parquet").exists());
    }
}

/// Summaries say how a run ended in words, not by the Rust name (issue 17: "DistanceLimit at
/// 200 m"); the JSON keeps the snake_case names.
#[test]
fn summaries_name_the_end_in_words() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c.parquet");
    let o = vpd()
        .args(["replay", "--mode", "closed", "--distance", "30", "-o"])
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("reached the distance limit at 30 m"), "{err}");
    assert!(!err.contains("DistanceLimit"), "{err}");
    assert_eq!(outcome(&out).end, EndReason::DistanceLimit);
}
