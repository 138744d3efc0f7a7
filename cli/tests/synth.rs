//! End-to-end tests of `vpd synth`, `vpd track show` and `vpd bench render`.

use std::path::Path;
use std::process::Command;
use vpd_log::{LogReader, ReadFilter};
use vpd_msgs::topics;
use vpd_msgs::vpd::{Boxes2D, GroundTruth, RadarScan};

fn vpd(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_vpd"))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("vpd runs")
}

/// The same command twice (in two folders, same relative output) gives byte-identical MCAP.
#[test]
fn synth_is_deterministic() {
    let args = [
        "-q",
        "synth",
        "--track",
        "track-b",
        "--scenario",
        "car-following",
        "--duration",
        "3",
        "--seed",
        "7",
        "-o",
        "out.mcap",
    ];
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    for d in [&a, &b] {
        let o = vpd(d.path(), &args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let x = std::fs::read(a.path().join("out.mcap")).unwrap();
    let y = std::fs::read(b.path().join("out.mcap")).unwrap();
    assert!(x.len() > 10_000);
    assert!(x == y, "two runs of the same command differ");
    // Another seed, another log (over the first: --force).
    let mut other = args.to_vec();
    other[9] = "8";
    other.push("--force");
    let o = vpd(a.path(), &other);
    assert!(o.status.success());
    assert_ne!(std::fs::read(a.path().join("out.mcap")).unwrap(), x);
}

#[test]
fn synth_writes_every_topic() {
    let d = tempfile::tempdir().unwrap();
    let o = vpd(
        d.path(),
        &[
            "-q",
            "synth",
            "--track",
            "track-b",
            "--scenario",
            "car-following",
            "--duration",
            "2",
            "--lead-gap",
            "25",
            "-o",
            "cf.mcap",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = LogReader::open(d.path().join("cf.mcap")).unwrap();
    let frames = 40;
    for (topic, n) in [
        (topics::CAMERA_FRONT, frames),
        (topics::CAMERA_CALIBRATION, frames),
        (topics::TF, frames),
        (topics::EGO_STATE, frames),
        (topics::GROUND_TRUTH_STATE, frames),
        (topics::GROUND_TRUTH_LANE_MASK, frames),
        (topics::GROUND_TRUTH_BOXES, frames),
        (topics::RADAR_FRONT, 40),
    ] {
        assert_eq!(r.count(topic).unwrap(), n, "{topic}");
    }
    let gt = r
        .read::<GroundTruth>(topics::GROUND_TRUTH_STATE, &ReadFilter::default())
        .unwrap();
    let (_, g) = &gt[0];
    assert_eq!(g.track, "track-b");
    assert!(
        (g.s_m - 1075.0).abs() < 1.0,
        "Fig. 14 starts at 1075 m: {}",
        g.s_m
    );
    assert!(g.lead_present && (g.lead_distance_m - 20.5).abs() < 0.5, "{g:?}");
    assert!((g.speed_mps - 76.0 / 3.6).abs() < 0.1);
    assert!((g.lead_speed_mps * 3.6 - 63.5).abs() < 0.6);
    let boxes = r
        .read::<Boxes2D>(topics::GROUND_TRUTH_BOXES, &ReadFilter::default())
        .unwrap();
    let b = &boxes[0].1.boxes[0];
    assert_eq!((b.class_name.as_str(), b.class_id), ("car", 0));
    assert!(b.w > 5.0 && b.h > 5.0 && b.x > 50.0 && b.x + b.w < 178.0, "{b:?}");
    let radar = r
        .read::<RadarScan>(topics::RADAR_FRONT, &ReadFilter::default())
        .unwrap();
    let hits: Vec<f64> = radar
        .iter()
        .filter_map(|(_, s)| s.targets.first().map(|t| t.range_m))
        .collect();
    assert!(hits.len() >= 30, "few dropouts");
    assert!((hits[0] - 20.5).abs() < 1.0, "radar range {}", hits[0]);
    let meta = r.metadata().unwrap();
    let src = meta
        .iter()
        .find(|m| m.name == "vpd.source")
        .expect("vpd.source metadata");
    assert_eq!(src.metadata.get("track").map(String::as_str), Some("track-b"));
    assert!(src.metadata.get("command").unwrap().contains("synth"));
}

#[test]
fn track_show_json_and_png() {
    let d = tempfile::tempdir().unwrap();
    let o = vpd(
        d.path(),
        &[
            "track", "show", "track-a", "--json", "--png", "a.png", "--size", "256",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!((j["length_m"].as_f64().unwrap() - 2843.0).abs() < 1.0);
    assert!((j["max_curvature"].as_f64().unwrap() - 1.0 / 30.0).abs() < 1e-6);
    assert!(j["closure_error_m"].as_f64().unwrap() < 1.0);
    assert_eq!(j["lane_count"], 3);
    assert_eq!(j["lane_width_m"], 4.0);
    assert!(std::fs::read(d.path().join("a.png"))
        .unwrap()
        .starts_with(b"\x89PNG"));
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../crates/vpd-sim/tests/fixtures/mini-track.xml"
    );
    let o = vpd(
        d.path(),
        &["track", "show", &format!("torcs:{fixture}"), "--json"],
    );
    assert!(o.status.success());
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!((j["max_curvature"].as_f64().unwrap() - 0.04).abs() < 1e-9);
}

#[test]
fn bad_input_is_a_clear_error() {
    let d = tempfile::tempdir().unwrap();
    let o = vpd(d.path(), &["track", "show", "torcs:/no/such/track.xml"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/no/such/track.xml"));
    std::fs::write(d.path().join("bad.xml"), "<params>\n<section name=\"Main Track\"><section name=\"Track Segments\">\n<section name=\"x\"><attstr name=\"type\" val=\"lft\"/></section></section></section></params>").unwrap();
    let o = vpd(d.path(), &["track", "show", "torcs:bad.xml"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("bad.xml:3") && e.contains("radius"), "{e}");
    // A value out of range is a usage error, as the README's exit codes say.
    let o = vpd(d.path(), &["synth", "--speed=-3", "-o", "x.mcap"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--speed"));
    assert!(!d.path().join("x.mcap").exists(), "no partial output");
    let o = vpd(d.path(), &["synth", "--scenario", "chase", "-o", "x.mcap"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("car-following"));
}

#[test]
fn bench_render_reports_rates() {
    let d = tempfile::tempdir().unwrap();
    let o = vpd(d.path(), &["bench", "render", "--frames", "20", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(j["frames_per_s_per_core"].as_f64().unwrap() > 0.0);
    assert!(j["frames_per_s"].as_f64().unwrap() > 0.0);
    assert_eq!(j["width"], 228);
}

#[test]
fn synth_png_any_size_random_track() {
    let d = tempfile::tempdir().unwrap();
    let o = vpd(
        d.path(),
        &[
            "-q",
            "synth",
            "--track",
            "random:3",
            "--length",
            "1500",
            "--max-curvature",
            "0.05",
            "--format",
            "png",
            "--size",
            "96x64",
            "--duration",
            "0.5",
            "--rate",
            "10",
            "-o",
            "r.mcap",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = LogReader::open(d.path().join("r.mcap")).unwrap();
    let imgs = r
        .read::<vpd_msgs::foxglove::CompressedImage>(topics::CAMERA_FRONT, &ReadFilter::default())
        .unwrap();
    assert_eq!(imgs.len(), 5);
    assert_eq!(imgs[0].1.format, "png");
    assert!(imgs[0].1.data.starts_with(b"\x89PNG"));
    let cal = r
        .read::<vpd_msgs::foxglove::CameraCalibration>(topics::CAMERA_CALIBRATION, &ReadFilter::default())
        .unwrap();
    assert_eq!((cal[0].1.width, cal[0].1.height), (96, 64));
    let masks = r
        .read::<vpd_msgs::foxglove::RawImage>(topics::GROUND_TRUTH_LANE_MASK, &ReadFilter::default())
        .unwrap();
    assert_eq!(masks[0].1.data.len(), 96 * 64);
    let gt = r
        .read::<GroundTruth>(topics::GROUND_TRUTH_STATE, &ReadFilter::default())
        .unwrap();
    assert_eq!(gt[0].1.track, "random:3");
    let o = vpd(d.path(), &["synth", "--size", "12x9000", "-o", "x.mcap"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--size"));
}

/// A fresh synthetic log starts at the documented epoch (or `--start-time`) and is in log-time
/// order: `vpd doctor` reports no warning (radar scans used to be written ahead of the frames of
/// their batch).
#[test]
fn synth_logs_start_at_the_epoch_and_doctor_is_clean() {
    let d = tempfile::tempdir().unwrap();
    // 3 s: 60 frames, two render batches.
    let o = vpd(
        d.path(),
        &[
            "-q",
            "synth",
            "--scenario",
            "car-following",
            "--track",
            "track-b",
            "--duration",
            "3",
            "-o",
            "a.mcap",
            "--json",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["frames"], 60);
    assert_eq!(v["start_time"], "2024-01-01T00:00:00Z");
    let r = LogReader::open(d.path().join("a.mcap")).unwrap();
    let st = r.summary().unwrap().stats.clone().unwrap();
    assert_eq!(st.message_start_time, vpd_sim::synth::SYNTH_EPOCH_NS);
    assert_eq!(st.message_start_time, 1_704_067_200_000_000_000);
    let d1 = vpd(d.path(), &["doctor", "--json", "a.mcap"]);
    let rep: serde_json::Value = serde_json::from_slice(&d1.stdout).unwrap();
    assert_eq!(d1.status.code(), Some(0), "{rep:#}");
    assert_eq!(rep["warnings"].as_array().unwrap().len(), 0, "{rep:#}");
    let o = vpd(
        d.path(),
        &[
            "-q",
            "synth",
            "--duration",
            "1",
            "--start-time",
            "2024-06-30T14:00:00.5+02:00",
            "-o",
            "b.mcap",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = LogReader::open(d.path().join("b.mcap")).unwrap();
    let gt = r
        .read::<GroundTruth>(topics::GROUND_TRUTH_STATE, &ReadFilter::default())
        .unwrap();
    assert_eq!(gt[0].0, 1_719_748_800_500_000_000);
    assert_eq!(gt[1].0, 1_719_748_800_550_000_000);
    let ts = gt[0].1.timestamp.unwrap();
    assert_eq!(
        (ts.seconds, ts.nanos),
        (1_719_748_800, 500_000_000),
        "header stamps follow"
    );
    // ns, and the end of time: a usage error, nothing written.
    let o = vpd(
        d.path(),
        &[
            "-q",
            "synth",
            "--duration",
            "1",
            "--start-time",
            "5ns",
            "-o",
            "c.mcap",
        ],
    );
    assert!(o.status.success());
    assert_eq!(
        LogReader::open(d.path().join("c.mcap"))
            .unwrap()
            .summary()
            .unwrap()
            .stats
            .as_ref()
            .unwrap()
            .message_start_time,
        5
    );
    for bad in ["18446744073709551615", "2024-02-30T00:00:00Z", "yesterday"] {
        let o = vpd(
            d.path(),
            &[
                "-q",
                "synth",
                "--duration",
                "1",
                "--start-time",
                bad,
                "-o",
                "d.mcap",
            ],
        );
        assert_eq!(
            o.status.code(),
            Some(2),
            "{bad}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(!d.path().join("d.mcap").exists());
    }
}
