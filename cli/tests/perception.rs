//! End-to-end tests of `vpd infer` and of the lane post-processing on `vpd synth` logs.
use std::path::{Path, PathBuf};
use std::process::Command;
use vpd_log::{LogReader, ReadFilter};
use vpd_msgs::foxglove::RawImage;
use vpd_msgs::topics;
use vpd_msgs::vpd::{GroundTruth, LaneEstimate};
use vpd_perception::lanes::{self, LaneGeometry, LaneParams, LaneScratch};

fn vpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vpd"))
}

#[path = "../../tests/fixtures/paths.rs"]
mod fixture_paths;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../crates/vpd-perception/tests/fixtures")
        .join(name)
}

fn synth(dir: &Path, name: &str, args: &[&str]) -> PathBuf {
    let out = dir.join(name);
    let st = vpd()
        .arg("-q")
        .arg("synth")
        .args(args)
        .arg("-o")
        .arg(&out)
        .status()
        .unwrap();
    assert!(st.success(), "vpd synth {args:?}");
    out
}

struct GtErrors {
    offset: f64,
    offset_max: f64,
    curvature_0: f64,
    curvature_10: f64,
    /// curvature_0 MAE over frames whose road keeps one curvature from the car to 10 m ahead.
    curvature_0_steady: f64,
    /// Heading from the fitted lines.
    heading: f64,
    valid: f64,
}

/// Errors of the post-processing alone on every ground-truth mask of `log`.
fn gt_mask_errors(log: &Path) -> GtErrors {
    let r = LogReader::open(log).unwrap();
    let (cam, _) = vpd_perception::pipeline::log_camera(&r).unwrap();
    let geom = LaneGeometry::new(&cam, LaneParams::default());
    let mut s = LaneScratch::new(&geom.params);
    let gts = r
        .read::<GroundTruth>(topics::GROUND_TRUTH_STATE, &ReadFilter::default())
        .unwrap();
    let masks = r
        .read::<RawImage>(topics::GROUND_TRUTH_LANE_MASK, &ReadFilter::default())
        .unwrap();
    assert_eq!(gts.len(), masks.len());
    let (mut eo, mut e0, mut e10, mut valid, mut worst) = (0.0, 0.0, 0.0, 0usize, 0.0f64);
    let (mut es, mut ns, mut eh) = (0.0, 0usize, 0.0);
    for ((t, gt), (tm, m)) in gts.iter().zip(&masks) {
        assert_eq!(t, tm);
        assert_eq!((m.width, m.height), (228, 228));
        let f = lanes::process_mask(&geom, &mut s, &m.data);
        if !f.valid {
            continue;
        }
        valid += 1;
        eo += (f.offset_m - gt.offset_m).abs();
        e0 += (f.curvature_0 - gt.curvature_0).abs();
        e10 += (f.curvature_10 - gt.curvature_10).abs();
        worst = worst.max((f.offset_m - gt.offset_m).abs());
        eh += (f.heading_lines_rad - gt.heading_rad).abs();
        if (gt.curvature_0 - gt.curvature_10).abs() < 1e-4 {
            es += (f.curvature_0 - gt.curvature_0).abs();
            ns += 1;
        }
        if std::env::var_os("VPD_TEST_VERBOSE").is_some()
            && ((f.curvature_0 - gt.curvature_0).abs() > 0.004 || (f.offset_m - gt.offset_m).abs() > 0.1)
        {
            eprintln!("s {:.0} gt off {:.3} h {:.3} k0 {:.4} k10 {:.4} | est off {:.3} h {:.3} k0 {:.4} k10 {:.4} n {} {} x {:.1}-{:.1} {:.1}-{:.1}", gt.s_m, gt.offset_m, gt.heading_rad, gt.curvature_0, gt.curvature_10, f.offset_m, f.heading_lines_rad, f.curvature_0, f.curvature_10, f.left.points, f.right.points, f.left.x_min, f.left.x_max, f.right.x_min, f.right.x_max);
        }
    }
    let n = valid.max(1) as f64;
    GtErrors {
        offset: eo / n,
        offset_max: worst,
        curvature_0: e0 / n,
        curvature_10: e10 / n,
        curvature_0_steady: es / ns.max(1) as f64,
        heading: eh / n,
        valid: valid as f64 / gts.len() as f64,
    }
}

#[test]
fn post_processing_recovers_ground_truth_on_track_a_and_b() {
    let dir = tempfile::tempdir().unwrap();
    for track in ["track-a", "track-b"] {
        // A whole lap at 2 frames/s: straights, every bend, the driver weaving across the lane.
        let log = synth(
            dir.path(),
            &format!("{track}.mcap"),
            &[
                "--track",
                track,
                "--duration",
                "190",
                "--rate",
                "2",
                "--format",
                "png",
            ],
        );
        let e = gt_mask_errors(&log);
        eprintln!(
            "{track}: offset MAE {:.4} m (max {:.3}), curvature_0 MAE {:.5} 1/m ({:.5} where the curvature is steady over 10 m), curvature_10 MAE {:.5} 1/m, heading (lines) MAE {:.4} rad, lanes found in {:.1}% of frames",
            e.offset, e.offset_max, e.curvature_0, e.curvature_0_steady, e.curvature_10, e.heading, e.valid * 100.0
        );
        assert!(e.valid > 0.95, "{track}: lanes found in {}", e.valid);
        assert!(e.offset <= 0.05, "{track}: offset MAE {}", e.offset);
        assert!(e.heading <= 0.02, "{track}: heading MAE {}", e.heading);
        assert!(
            e.curvature_10 <= 0.002,
            "{track}: curvature_10 MAE {}",
            e.curvature_10
        );
        assert!(
            e.curvature_0_steady <= 0.002,
            "{track}: curvature_0 MAE {}",
            e.curvature_0_steady
        );
        // Where the curvature steps (TORCS tracks are straights and arcs) the road at the car is
        // out of the camera's view (the nearest visible road is ~4 m ahead of base_link), so the
        // step shows up a few metres early: bounded, not within 0.002.
        assert!(
            e.curvature_0 <= 0.004,
            "{track}: curvature_0 MAE {}",
            e.curvature_0
        );
    }
}

fn small_log(dir: &Path) -> PathBuf {
    synth(
        dir,
        "small.mcap",
        &["--track", "track-a", "--duration", "2", "--format", "png"],
    )
}

fn infer(input: &Path, output: &Path, model: &Path, extra: &[&str]) -> std::process::Output {
    vpd()
        .arg("-q")
        .arg("infer")
        .arg(input)
        .arg("-o")
        .arg(output)
        .arg("--model")
        .arg(model)
        .args(extra)
        .output()
        .unwrap()
}

/// Every message of one topic as (log_time, bytes).
fn raw(path: &Path, topic: &str) -> Vec<(u64, Vec<u8>)> {
    let r = LogReader::open(path).unwrap();
    let mut v = Vec::new();
    r.for_each(&ReadFilter::topic(topic), |m| {
        v.push((m.log_time, m.data.to_vec()));
        Ok(())
    })
    .unwrap();
    v
}

#[test]
fn infer_writes_perception_topics_and_copies_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let log = small_log(dir.path());
    let out = dir.path().join("out.mcap");
    let o = infer(&log, &out, &fixture("tiny.onnx"), &["--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["frames"], 40);
    assert_eq!(report["processed"], 40);
    let r_in = LogReader::open(&log).unwrap();
    let r_out = LogReader::open(&out).unwrap();
    for (t, _) in r_in.topics().unwrap() {
        assert_eq!(raw(&log, &t), raw(&out, &t), "{t} copied unchanged");
    }
    for t in [
        topics::PERCEPTION_LANES,
        topics::PERCEPTION_LANE_MASK,
        topics::PERCEPTION_BOXES,
        topics::PERCEPTION_OVERLAY,
    ] {
        assert_eq!(r_out.count(t).unwrap(), 40, "{t}");
    }
    let lanes = r_out
        .read::<LaneEstimate>(topics::PERCEPTION_LANES, &ReadFilter::default())
        .unwrap();
    let cams = raw(&log, topics::CAMERA_FRONT);
    assert!(
        lanes.iter().zip(&cams).all(|((t, _), (tc, _))| t == tc),
        "one estimate per frame at its log_time"
    );
    assert!(lanes
        .iter()
        .all(|(_, l)| l.road_type_probs.len() == 3 && l.heading_rad.is_finite()));
    // The mask is a PNG of the input size.
    let masks = r_out
        .read::<vpd_msgs::foxglove::CompressedImage>(topics::PERCEPTION_LANE_MASK, &ReadFilter::default())
        .unwrap();
    assert_eq!(masks[0].1.format, "png");
    assert_eq!(image_size(&masks[0].1.data), (228, 228));
    // The model's sha256 is in the metadata.
    let sha = {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(std::fs::read(fixture("tiny.onnx")).unwrap()))
    };
    let meta = r_out.metadata().unwrap();
    let p = meta
        .iter()
        .find(|m| m.name == "perception")
        .expect("perception metadata");
    assert_eq!(p.metadata["model_sha256"], sha);
    // No vpd.precision in the file: fp32, in the metadata and the report.
    assert_eq!(p.metadata["precision"], "fp32");
    assert_eq!(report["model_precision"], "fp32");
}

#[test]
fn non_finite_model_outputs_are_counted_replaced_and_fail_strict() {
    let dir = tempfile::tempdir().unwrap();
    let log = small_log(dir.path());
    for (model, outputs, any_lanes) in [
        ("nan.onnx", "lane_logits, heading, road_type, detections", false),
        ("nan_heading.onnx", "heading", true),
    ] {
        let out = dir.path().join(format!("{model}.mcap"));
        let o = infer(&log, &out, &fixture(model), &["--json"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let nf = report["non_finite"].as_array().unwrap();
        assert_eq!(nf.len(), 40, "{model}: every frame counted");
        assert_eq!(
            (nf[0]["frame"].as_u64(), nf[0]["outputs"].as_str()),
            (Some(0), Some(outputs))
        );
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(
            stderr.contains("40 of 40 frames had non-finite model outputs"),
            "{stderr}"
        );
        // Nothing non-finite is written: the controllers downstream never see a NaN.
        let r = LogReader::open(&out).unwrap();
        let lanes = r
            .read::<LaneEstimate>(topics::PERCEPTION_LANES, &ReadFilter::default())
            .unwrap();
        assert_eq!(lanes.len(), 40);
        for (t, l) in &lanes {
            let v = [
                l.heading_rad,
                l.heading_pose_rad,
                l.offset_m,
                l.offset_avg_m,
                l.curvature_0,
                l.curvature_10,
                l.heading_lines_rad,
                l.offset_raw_m,
            ];
            assert!(
                v.iter().chain(&l.road_type_probs).all(|x| x.is_finite()),
                "{model}: log_time {t}: {l:?}"
            );
        }
        assert_eq!(lanes.iter().any(|(_, l)| l.valid), any_lanes, "{model}");
        let boxes = r
            .read::<vpd_msgs::vpd::Boxes2D>(topics::PERCEPTION_BOXES, &ReadFilter::default())
            .unwrap();
        assert!(boxes
            .iter()
            .flat_map(|(_, b)| &b.boxes)
            .all(|b| [b.x, b.y, b.w, b.h, b.score].iter().all(|v| v.is_finite())));
        // --strict: exit 3, naming the first frame, its log time and the outputs.
        let o = infer(&log, &out, &fixture(model), &["--strict", "--force"]);
        assert_eq!(o.status.code(), Some(3), "{model}");
        let stderr = String::from_utf8_lossy(&o.stderr);
        // The first frame's log time is the log's start (vpd synth's epoch, not 0).
        let t0 = raw(&log, topics::CAMERA_FRONT)[0].0;
        assert!(
            stderr.contains(&format!(
                "frame 0 (log_time {t0}): model output {outputs} is not finite"
            )),
            "{stderr}"
        );
    }
    // A model with finite outputs reports none.
    let out = dir.path().join("classical.mcap");
    let o = infer(&log, &out, &fixture("classical.onnx"), &["--json", "--strict"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["non_finite"].as_array().unwrap().len(), 0);
}

fn image_size(png: &[u8]) -> (u32, u32) {
    // PNG IHDR: width and height big-endian at bytes 16..24.
    assert_eq!(&png[1..4], b"PNG");
    (
        u32::from_be_bytes(png[16..20].try_into().unwrap()),
        u32::from_be_bytes(png[20..24].try_into().unwrap()),
    )
}

#[test]
fn infer_is_deterministic_across_windows_and_threads() {
    let dir = tempfile::tempdir().unwrap();
    let log = synth(dir.path(), "det.mcap", &["--track", "track-b", "--duration", "3"]);
    let mut runs = Vec::new();
    for (i, extra) in [
        &["--window", "64"][..],
        &["--window", "8"],
        &["--window", "24", "--threads", "1"],
        &["--window", "16", "--sessions", "2", "--threads", "1"],
    ]
    .iter()
    .enumerate()
    {
        let out = dir.path().join(format!("det{i}.mcap"));
        let o = infer(&log, &out, &fixture("tiny.onnx"), extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        // Timings differ from run to run; everything else must not.
        let lanes: Vec<LaneEstimate> = LogReader::open(&out)
            .unwrap()
            .read::<LaneEstimate>(topics::PERCEPTION_LANES, &ReadFilter::default())
            .unwrap()
            .into_iter()
            .map(|(_, mut l)| {
                l.decode_ms = 0.0;
                l.inference_ms = 0.0;
                l.postprocess_ms = 0.0;
                l
            })
            .collect();
        runs.push((
            lanes,
            raw(&out, topics::PERCEPTION_BOXES),
            raw(&out, topics::PERCEPTION_LANE_MASK),
        ));
    }
    for r in &runs[1..] {
        assert!(r.0 == runs[0].0, "lane estimates differ");
        assert!(r.1 == runs[0].1, "boxes differ");
        assert!(r.2 == runs[0].2, "masks differ");
    }
}

#[test]
fn wrong_input_shape_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let log = small_log(dir.path());
    let out = dir.path().join("out.mcap");
    let o = infer(&log, &out, &fixture("wrong_input.onnx"), &[]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("wrong_input.onnx")
            && err.contains("model contract")
            && err.contains("[N, 3, 228, 228]"),
        "{err}"
    );
    assert!(!out.exists(), "no partial output");
}

#[test]
fn missing_runtime_library_says_how_to_install_it() {
    let dir = tempfile::tempdir().unwrap();
    let log = small_log(dir.path());
    let out = dir.path().join("out.mcap");
    let o = vpd()
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .args(["-q", "infer"])
        .arg(&log)
        .arg("-o")
        .arg(&out)
        .arg("--model")
        .arg(fixture("tiny.onnx"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("ONNX Runtime library not found")
            && err.contains("ORT_DYLIB_PATH")
            && err.contains("pip install onnxruntime"),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn a_corrupt_frame_skips_that_frame_only() {
    use vpd_msgs::foxglove::{CameraCalibration, CompressedImage, FrameTransforms};
    let dir = tempfile::tempdir().unwrap();
    let log = small_log(dir.path());
    let r = LogReader::open(&log).unwrap();
    let bad = dir.path().join("bad.mcap");
    let mut w = vpd_log::LogWriter::create(&bad).unwrap();
    for (t, m) in r
        .read::<CameraCalibration>(topics::CAMERA_CALIBRATION, &ReadFilter::default())
        .unwrap()
    {
        w.write(topics::CAMERA_CALIBRATION, t, &m).unwrap();
    }
    for (t, m) in r
        .read::<FrameTransforms>(topics::TF, &ReadFilter::default())
        .unwrap()
    {
        w.write(topics::TF, t, &m).unwrap();
    }
    let frames = r
        .read::<CompressedImage>(topics::CAMERA_FRONT, &ReadFilter::default())
        .unwrap();
    let mut bad_times = Vec::new();
    for (i, (t, mut m)) in frames.into_iter().enumerate() {
        if i == 5 {
            m.data = b"definitely not an image".to_vec();
            bad_times.push(t);
        }
        if i == 17 {
            m.data.truncate(m.data.len() / 3);
            bad_times.push(t);
        }
        w.write(topics::CAMERA_FRONT, t, &m).unwrap();
    }
    w.finish().unwrap();
    let out = dir.path().join("out.mcap");
    let o = infer(&bad, &out, &fixture("tiny.onnx"), &["--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["processed"], 38);
    let skipped: Vec<u64> = report["skipped"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["log_time"].as_u64().unwrap())
        .collect();
    assert_eq!(skipped, bad_times);
    assert!(report["skipped"][0]["error"]
        .as_str()
        .unwrap()
        .contains("not a JPEG or PNG"));
    let lanes = LogReader::open(&out)
        .unwrap()
        .read::<LaneEstimate>(topics::PERCEPTION_LANES, &ReadFilter::default())
        .unwrap();
    assert_eq!(lanes.len(), 38);
    assert!(lanes.iter().all(|(t, _)| !bad_times.contains(t)));
    // --strict turns a skipped frame into exit code 3.
    let o = infer(
        &bad,
        &dir.path().join("out2.mcap"),
        &fixture("tiny.onnx"),
        &["--strict"],
    );
    assert_eq!(o.status.code(), Some(3));
}

struct E2e {
    valid: f64,
    /// What the controllers get (LaneEstimate.offset_m / heading_rad, the lane estimator's).
    offset: f64,
    heading: f64,
    /// The pose head's own heading, and the fitted lines'.
    heading_pose: f64,
    heading_lines: f64,
}

/// `vpd infer` with `model` on a held-out synthetic log; MAE against the ground truth.
fn end_to_end(model: &Path) -> E2e {
    let dir = tempfile::tempdir().unwrap();
    // Track B is held out of the shipped model's training (training/make_model.sh).
    let log = synth(
        dir.path(),
        "e2e.mcap",
        &[
            "--track",
            "track-b",
            "--duration",
            "15",
            "--seed",
            "5",
            "--weave",
            "1.0",
        ],
    );
    let out = dir.path().join("e2e.inf.mcap");
    let o = infer(&log, &out, model, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = LogReader::open(&out).unwrap();
    let gts = r
        .read::<GroundTruth>(topics::GROUND_TRUTH_STATE, &ReadFilter::default())
        .unwrap();
    let lanes = r
        .read::<LaneEstimate>(topics::PERCEPTION_LANES, &ReadFilter::default())
        .unwrap();
    assert_eq!(gts.len(), lanes.len());
    let (mut eo, mut ehl, mut eh, mut ehp, mut n) = (0.0, 0.0, 0.0, 0.0, 0usize);
    for ((tg, g), (tl, l)) in gts.iter().zip(&lanes) {
        assert_eq!(tg, tl);
        eh += (l.heading_rad - g.heading_rad).abs();
        ehp += (l.heading_pose_rad - g.heading_rad).abs();
        if l.valid {
            eo += (l.offset_m - g.offset_m).abs();
            ehl += (l.heading_lines_rad - g.heading_rad).abs();
            n += 1;
        }
    }
    let nn = n.max(1) as f64;
    let e = E2e {
        valid: n as f64 / lanes.len() as f64,
        offset: eo / nn,
        heading: eh / lanes.len() as f64,
        heading_pose: ehp / lanes.len() as f64,
        heading_lines: ehl / nn,
    };
    eprintln!(
        "{} on track-b: lanes found in {:.1}% of frames; the controllers' offset MAE {:.3} m and heading MAE {:.4} rad (lane estimator); pose head {:.4} rad, lines {:.4} rad",
        model.file_name().unwrap().to_string_lossy(),
        e.valid * 100.0,
        e.offset,
        e.heading,
        e.heading_pose,
        e.heading_lines
    );
    e
}

#[test]
fn shipped_model_end_to_end_on_a_synthetic_log() {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mtunet-compact.onnx");
    let e = end_to_end(&model);
    let trained = vpd_perception::Model::load(&model, &Default::default())
        .unwrap()
        .metadata("vpd.trained");
    if trained.as_deref() != Some("true") {
        eprintln!("models/mtunet-compact.onnx is not trained (vpd.trained = {trained:?}): accuracy bounds not checked");
        return;
    }
    // The issue's goals are 0.08 m and 0.006 rad over held-out roads (models/mtunet-compact.md:
    // 0.048 m and 0.0070 rad); this 15 s of track B measured 0.017 m and 0.0043 rad.
    assert!(e.valid > 0.95, "lanes found in {}", e.valid);
    assert!(e.offset <= 0.04, "offset MAE {}", e.offset);
    assert!(e.heading <= 0.007, "heading MAE {}", e.heading);
    assert!(e.heading_pose <= 0.03, "pose-head heading MAE {}", e.heading_pose);
}

/// The runtime's own error, end to end on rendered frames, with a segmentation that needs no
/// training (classical.onnx: paint is the brightest thing on the road): pre-processing, BEV,
/// ego-lane selection among all the painted lines, fit and 8-frame average.
#[test]
fn classical_segmentation_end_to_end() {
    let e = end_to_end(&fixture("classical.onnx"));
    assert!(e.valid > 0.7, "lanes found in {}", e.valid);
    assert!(e.offset <= 0.15, "offset MAE {}", e.offset);
    assert!(e.heading_lines <= 0.05, "heading MAE {}", e.heading_lines);
}

/// Two of the Udacity highway frames are committed; all six are in the external corpus.
#[test]
fn udacity_highway_frames_go_through_ingest_and_infer() {
    let rel = "images/udacity-lanelines/test_images";
    udacity_frames(&fixture_paths::fixtures().join(rel), 2);
    if let Some(ext) = fixture_paths::external("all six Udacity frames") {
        udacity_frames(&ext.join(rel), 6);
    }
}

fn udacity_frames(src: &Path, n: usize) {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let mut names: Vec<_> = std::fs::read_dir(src)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    names.sort();
    assert_eq!(names.len(), n, "{}", src.display());
    let mut index = String::from("file,timestamp_ns\n");
    for (i, n) in names.iter().enumerate() {
        std::fs::copy(src.join(n), frames.join(n)).unwrap();
        index += &format!("{},{}\n", n.to_string_lossy(), i as u64 * 50_000_000);
    }
    std::fs::write(frames.join("index.csv"), index).unwrap();
    // The frames come without calibration: a guess for a 960 x 540 dash camera (about 60 degrees
    // horizontal field of view, 1.2 m high, level). The lane geometry is only as good as the guess.
    let calib = dir.path().join("calib.json");
    std::fs::write(&calib, r#"{"width": 960, "height": 540, "fx": 830, "fy": 830, "cx": 479.5, "cy": 300, "camera_height_m": 1.2, "pitch_rad": 0.03}"#).unwrap();
    let log = dir.path().join("udacity.mcap");
    let st = vpd()
        .args(["-q", "ingest", "--images"])
        .arg(&frames)
        .arg("--calib")
        .arg(&calib)
        .arg("-o")
        .arg(&log)
        .status()
        .unwrap();
    assert!(st.success());
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mtunet-compact.onnx");
    let out = dir.path().join("udacity.inf.mcap");
    let o = infer(&log, &out, &model, &["--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["processed"], n);
    assert_eq!(report["skipped"].as_array().unwrap().len(), 0);
    let r = LogReader::open(&out).unwrap();
    let boxes = r
        .read::<vpd_msgs::vpd::Boxes2D>(topics::PERCEPTION_BOXES, &ReadFilter::default())
        .unwrap();
    assert!(boxes
        .iter()
        .all(|(_, b)| b.image_width == 960 && b.image_height == 540));
    let lanes = r
        .read::<LaneEstimate>(topics::PERCEPTION_LANES, &ReadFilter::default())
        .unwrap();
    assert_eq!(lanes.len(), n);
    for ((name, (_, l)), (_, b)) in names.iter().zip(&lanes).zip(&boxes) {
        eprintln!(
            "udacity {}: valid {} offset {:.2} m width {:.2} m curvature {:.4} heading {:.3} (pose) {:.3} (lines), {} clusters, {} boxes",
            name.to_string_lossy(),
            l.valid,
            l.offset_m,
            l.lane_width_m,
            l.curvature_0,
            l.heading_rad,
            l.heading_lines_rad,
            l.clusters,
            b.boxes.len()
        );
    }
}

#[test]
fn missing_camera_topic_or_model_file_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("nocam.mcap");
    let mut w = vpd_log::LogWriter::create(&log).unwrap();
    w.write(topics::GROUND_TRUTH_STATE, 0, &GroundTruth::default())
        .unwrap();
    w.finish().unwrap();
    let o = infer(&log, &dir.path().join("o.mcap"), &fixture("tiny.onnx"), &[]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("nocam.mcap") && err.contains("/camera/front"),
        "{err}"
    );
    let small = small_log(dir.path());
    let o = infer(
        &small,
        &dir.path().join("o.mcap"),
        &dir.path().join("none.onnx"),
        &[],
    );
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("none.onnx"), "{err}");
    // Not an ONNX file at all.
    let junk = dir.path().join("junk.onnx");
    std::fs::write(&junk, b"not a model").unwrap();
    let o = infer(&small, &dir.path().join("o.mcap"), &junk, &[]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("junk.onnx") && err.contains("not a loadable ONNX model"),
        "{err}"
    );
}

/// The lead car's ground-truth box and the simulated radar agree through `detect::associate`: the
/// azimuth conventions of camera and radar (positive left) line up.
#[test]
fn ground_truth_lead_box_associates_with_its_radar_target() {
    use vpd_msgs::vpd::{Boxes2D, RadarScan};
    use vpd_perception::detect::{associate, DetectParams, Detection};
    let dir = tempfile::tempdir().unwrap();
    let log = synth(
        dir.path(),
        "follow.mcap",
        &[
            "--track",
            "track-b",
            "--scenario",
            "car-following",
            "--duration",
            "10",
        ],
    );
    let r = LogReader::open(&log).unwrap();
    let (cam, _) = vpd_perception::pipeline::log_camera(&r).unwrap();
    let geom = LaneGeometry::new(&cam, LaneParams::default());
    let boxes = r
        .read::<Boxes2D>(topics::GROUND_TRUTH_BOXES, &ReadFilter::default())
        .unwrap();
    let scans = r
        .read::<RadarScan>(topics::RADAR_FRONT, &ReadFilter::default())
        .unwrap();
    let gts = r
        .read::<GroundTruth>(topics::GROUND_TRUTH_STATE, &ReadFilter::default())
        .unwrap();
    let (mut with_box, mut matched, mut range_err) = (0usize, 0usize, 0.0);
    for ((t, b), (_, gt)) in boxes.iter().zip(&gts) {
        let Some(b0) = b.boxes.first() else { continue };
        let Some((_, scan)) = scans.iter().find(|(ts, _)| ts == t) else {
            continue;
        };
        if scan.targets.is_empty() {
            continue;
        }
        with_box += 1;
        let s = 228.0 / b.image_width as f64;
        let d = Detection {
            x: b0.x * s,
            y: b0.y * s,
            w: b0.w * s,
            h: b0.h * s,
            score: 1.0,
            class_id: 0,
        };
        if let Some(i) = associate(&[d], &geom.camera, &scan.targets, &DetectParams::default())[0] {
            matched += 1;
            range_err += (scan.targets[i].range_m - gt.lead_distance_m).abs();
        }
    }
    assert!(with_box > 50, "{with_box} frames with a box and a radar return");
    let share = matched as f64 / with_box as f64;
    eprintln!("lead box matched to a radar target in {:.1}% of {with_box} frames, range vs ground truth MAE {:.2} m", share * 100.0, range_err / matched.max(1) as f64);
    assert!(share > 0.9, "matched {share}");
    assert!(range_err / (matched.max(1) as f64) < 3.0);
}

/// `--start/--end` infer only the frames in the range; `--topic/--exclude-topic` choose what is
/// copied (the camera frames are inferred whether or not they are copied); the output is in
/// log-time order (doctor clean); an empty range is an error with no output.
#[test]
fn infer_a_time_range_and_a_topic_selection() {
    let dir = tempfile::tempdir().unwrap();
    let log = small_log(dir.path());
    let t0 = vpd_log::copy::first_log_time(&log).unwrap().unwrap();
    let out = dir.path().join("part.mcap");
    let o = infer(
        &log,
        &out,
        &fixture("tiny.onnx"),
        &[
            "--json",
            "--start",
            "0.5",
            "--end",
            "1",
            "--exclude-topic",
            "/camera/front",
            "-x",
            "/ground_truth/*",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["processed"], 10, "0.5 s at 20 Hz");
    let r = LogReader::open(&out).unwrap();
    let names: Vec<String> = r.topics().unwrap().into_iter().map(|(t, _)| t).collect();
    assert!(
        !names
            .iter()
            .any(|t| t == topics::CAMERA_FRONT || t.starts_with("/ground_truth")),
        "{names:?}"
    );
    assert!(names.iter().any(|t| t == topics::EGO_STATE), "{names:?}");
    let lanes = raw(&out, topics::PERCEPTION_LANES);
    assert_eq!(lanes.len(), 10);
    let (lo, hi) = (t0 + 500_000_000, t0 + 1_000_000_000);
    for t in names.iter() {
        assert!(
            raw(&out, t).iter().all(|(lt, _)| (lo..hi).contains(lt)),
            "{t} in [{lo}, {hi})"
        );
    }
    let meta = r.metadata().unwrap();
    let p = meta.iter().find(|m| m.name == "perception").unwrap();
    assert_eq!(p.metadata["start_ns"], lo.to_string());
    // The whole log's output is in log-time order too.
    let whole = dir.path().join("whole.mcap");
    assert!(infer(&log, &whole, &fixture("tiny.onnx"), &[]).status.success());
    for f in [&out, &whole] {
        let d = vpd().arg("doctor").arg(f).output().unwrap();
        assert_eq!(d.status.code(), Some(0), "{}", String::from_utf8_lossy(&d.stdout));
    }
    // Past the end of the log, or past the end of time: an error naming the log, no output.
    for start in ["100", "18446744073709551615ns"] {
        let none = dir.path().join("none.mcap");
        let o = infer(&log, &none, &fixture("tiny.onnx"), &["--start", start]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(
            err.contains("small.mcap") && err.contains("no /camera/front frame"),
            "{err}"
        );
        assert!(!none.exists());
    }
    let o = infer(
        &log,
        &dir.path().join("x.mcap"),
        &fixture("tiny.onnx"),
        &["--start", "18446744073709551616ns"],
    );
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
}
