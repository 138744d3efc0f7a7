//! Every message type written through LogWriter reads back equal through LogReader.
use vpd_log::{LogReader, LogWriter, ReadFilter};
use vpd_msgs::{foxglove as fg, timestamp, topics, vpd};

#[test]
fn every_message_type_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rt.mcap");
    let mut w = LogWriter::create(&path).unwrap();
    let n = 50u64;
    let img = |i: u64| fg::CompressedImage {
        timestamp: Some(timestamp(i)),
        frame_id: "camera_front".into(),
        data: vec![i as u8; 1000 + i as usize],
        format: "png".into(),
    };
    let radar = |i: u64| vpd::RadarScan {
        timestamp: Some(timestamp(i)),
        frame_id: "radar_front".into(),
        targets: vec![vpd::RadarTarget {
            id: 1,
            range_m: 30.0 + i as f64,
            range_rate_mps: -1.5,
            azimuth_rad: 0.01,
            strength: 12.0,
        }],
        max_range_m: 150.0,
    };
    let ego = |i: u64| vpd::EgoState {
        timestamp: Some(timestamp(i)),
        speed_mps: 21.1,
        accel_mps2: 0.1,
        yaw_rate_rps: 0.02,
        steering_rad: -0.01,
        odometer_m: i as f64,
        lateral_speed_mps: 0.0,
    };
    let gt = |i: u64| vpd::GroundTruth {
        timestamp: Some(timestamp(i)),
        track: "track-a".into(),
        s_m: i as f64,
        offset_m: 0.3,
        heading_rad: 0.01,
        curvature_0: 0.01,
        curvature_10: 0.02,
        road_type: vpd::RoadType::Left as i32,
        lead_present: true,
        lead_distance_m: 20.0,
        lead_speed_mps: 17.0,
        speed_mps: 21.0,
        lane_index: 1,
        lane_width_m: 4.0,
    };
    let mask = |i: u64| fg::RawImage {
        timestamp: Some(timestamp(i)),
        frame_id: "camera_front".into(),
        width: 4,
        height: 2,
        encoding: "mono8".into(),
        step: 4,
        data: vec![0, 255, 0, 255, 255, 0, 255, (i % 256) as u8],
    };
    let boxes = |i: u64| vpd::Boxes2D {
        timestamp: Some(timestamp(i)),
        frame_id: "camera_front".into(),
        image_width: 228,
        image_height: 228,
        boxes: vec![vpd::Box2D {
            x: 10.0,
            y: 20.0,
            w: 30.0,
            h: 15.0,
            class_id: 0,
            class_name: "car".into(),
            score: 0.9,
            source: vpd::BoxSource::Model as i32,
            track_id: 3,
            radar_target_id: 1,
            radar_range_m: 20.0,
        }],
        model_sha256: "ab".into(),
    };
    let lanes = |i: u64| vpd::LaneEstimate {
        timestamp: Some(timestamp(i)),
        valid: true,
        heading_rad: 0.01,
        offset_m: -0.2,
        road_type_probs: vec![0.1, 0.8, 0.1],
        left: Some(vpd::LanePolynomial {
            c0: 2.0,
            c1: 0.01,
            c2: 0.001,
            points: 100,
            x_min_m: 5.0,
            x_max_m: 30.0,
        }),
        ..Default::default()
    };
    let cmd = |i: u64| vpd::ControlCommand {
        timestamp: Some(timestamp(i)),
        controller: "vpc-cilqr".into(),
        steer_cmd: 0.1,
        steer_rad: 0.05,
        accel_cmd: 0.3,
        lateral: Some(vpd::SolverReport {
            iterations: 4,
            cost: 1.5,
            converged: true,
            max_constraint: -0.1,
            solve_time_us: 12.0,
            outer_iterations: 2,
        }),
        ..Default::default()
    };
    let plan = |i: u64| vpd::ControlPlan {
        timestamp: Some(timestamp(i)),
        controller: "cilqr".into(),
        lateral_dt_s: 0.05,
        steer_rad: vec![0.01; 30],
        lateral_states: vec![0.5; 124],
        ..Default::default()
    };
    let calib = |i: u64| fg::CameraCalibration {
        timestamp: Some(timestamp(i)),
        frame_id: "camera_front".into(),
        width: 228,
        height: 228,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: vec![1.0; 9],
        r: vec![1.0; 9],
        p: vec![1.0; 12],
    };
    let tf = |i: u64| fg::FrameTransforms {
        transforms: vec![fg::FrameTransform {
            timestamp: Some(timestamp(i)),
            parent_frame_id: "base_link".into(),
            child_frame_id: "camera_front".into(),
            translation: Some(fg::Vector3 {
                x: 1.0,
                y: 0.0,
                z: 1.2,
            }),
            rotation: Some(fg::Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            }),
        }],
    };
    let ann = |i: u64| fg::ImageAnnotations {
        points: vec![fg::PointsAnnotation {
            timestamp: Some(timestamp(i)),
            r#type: fg::points_annotation::Type::LineLoop as i32,
            points: vec![fg::Point2 { x: 1.0, y: 2.0 }],
            outline_color: Some(fg::Color {
                r: 1.0,
                g: 0.0,
                b: 0.0,
                a: 1.0,
            }),
            thickness: 2.0,
            ..Default::default()
        }],
        ..Default::default()
    };

    for i in 0..n {
        let t = 1_000_000_000 + i * 50_000_000;
        w.write(topics::CAMERA_FRONT, t, &img(i)).unwrap();
        w.write(topics::RADAR_FRONT, t, &radar(i)).unwrap();
        w.write(topics::EGO_STATE, t, &ego(i)).unwrap();
        w.write(topics::GROUND_TRUTH_STATE, t, &gt(i)).unwrap();
        w.write(topics::GROUND_TRUTH_LANE_MASK, t, &mask(i)).unwrap();
        w.write(topics::GROUND_TRUTH_BOXES, t, &boxes(i)).unwrap();
        w.write(topics::PERCEPTION_LANES, t, &lanes(i)).unwrap();
        w.write(topics::CONTROL_COMMAND, t, &cmd(i)).unwrap();
        w.write(topics::CONTROL_PLAN, t, &plan(i)).unwrap();
        w.write(topics::CAMERA_CALIBRATION, t, &calib(i)).unwrap();
        w.write(topics::TF, t, &tf(i)).unwrap();
        w.write(topics::PERCEPTION_OVERLAY, t, &ann(i)).unwrap();
    }
    let stats = w.finish().unwrap();
    assert_eq!(stats.messages[topics::CAMERA_FRONT], n);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(
            std::fs::metadata(&path).unwrap().permissions().mode() & 0o777,
            0o644,
            "outputs are ordinary files, not 0600 temporaries"
        );
    }

    let r = LogReader::open(&path).unwrap();
    assert!(r.is_indexed());
    macro_rules! check {
        ($topic:expr, $ty:ty, $f:expr) => {{
            let got = r.read::<$ty>($topic, &ReadFilter::default()).unwrap();
            assert_eq!(got.len() as u64, n, "{}", $topic);
            for (i, (t, m)) in got.into_iter().enumerate() {
                assert_eq!(t, 1_000_000_000 + i as u64 * 50_000_000);
                assert_eq!(m, $f(i as u64), "{} #{i}", $topic);
            }
        }};
    }
    check!(topics::CAMERA_FRONT, fg::CompressedImage, img);
    check!(topics::RADAR_FRONT, vpd::RadarScan, radar);
    check!(topics::EGO_STATE, vpd::EgoState, ego);
    check!(topics::GROUND_TRUTH_STATE, vpd::GroundTruth, gt);
    check!(topics::GROUND_TRUTH_LANE_MASK, fg::RawImage, mask);
    check!(topics::GROUND_TRUTH_BOXES, vpd::Boxes2D, boxes);
    check!(topics::PERCEPTION_LANES, vpd::LaneEstimate, lanes);
    check!(topics::CONTROL_COMMAND, vpd::ControlCommand, cmd);
    check!(topics::CONTROL_PLAN, vpd::ControlPlan, plan);
    check!(topics::CAMERA_CALIBRATION, fg::CameraCalibration, calib);
    check!(topics::TF, fg::FrameTransforms, tf);
    check!(topics::PERCEPTION_OVERLAY, fg::ImageAnnotations, ann);

    // Time range through the index.
    let some = r
        .read::<vpd::EgoState>(
            topics::EGO_STATE,
            &ReadFilter::default().between(
                Some(1_000_000_000 + 10 * 50_000_000),
                Some(1_000_000_000 + 20 * 50_000_000),
            ),
        )
        .unwrap();
    assert_eq!(some.len(), 10);
    assert_eq!(some[0].1.odometer_m, 10.0);
    // Wrong type is a clear error naming the topic.
    let err = r
        .read::<vpd::EgoState>(topics::RADAR_FRONT, &ReadFilter::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("/radar/front") && err.contains("vpd.EgoState"),
        "{err}"
    );
}

#[test]
fn failed_writer_leaves_no_file_and_missing_folder_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("never.mcap");
    {
        let mut w = LogWriter::create(&path).unwrap();
        w.write(topics::EGO_STATE, 1, &vpd::EgoState::default()).unwrap();
        // dropped without finish
    }
    assert!(!path.exists());
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "temporary file removed"
    );
    let err = LogWriter::create(dir.path().join("nope/out.mcap"))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("does not exist") && err.contains("nope"), "{err}");
}
