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

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../crates/vpd-perception/tests/fixtures").join(name)
}

fn synth(dir: &Path, name: &str, args: &[&str]) -> PathBuf {
    let out = dir.join(name);
    let st = vpd().arg("-q").arg("synth").args(args).arg("-o").arg(&out).status().unwrap();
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
    valid: f64,
}

/// Errors of the post-processing alone on every ground-truth mask of `log`.
fn gt_mask_errors(log: &Path) -> GtErrors {
    let r = LogReader::open(log).unwrap();
    let (cam, _) = vpd_perception::pipeline::log_camera(&r).unwrap();
    let geom = LaneGeometry::new(&cam, LaneParams::default());
    let mut s = LaneScratch::new(&geom.params);
    let gts = r.read::<GroundTruth>(topics::GROUND_TRUTH_STATE, &ReadFilter::default()).unwrap();
    let masks = r.read::<RawImage>(topics::GROUND_TRUTH_LANE_MASK, &ReadFilter::default()).unwrap();
    assert_eq!(gts.len(), masks.len());
    let (mut eo, mut e0, mut e10, mut valid, mut worst) = (0.0, 0.0, 0.0, 0usize, 0.0f64);
    let (mut es, mut ns) = (0.0, 0usize);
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
        if (gt.curvature_0 - gt.curvature_10).abs() < 1e-4 {
            es += (f.curvature_0 - gt.curvature_0).abs();
            ns += 1;
        }
        if std::env::var_os("VPD_TEST_VERBOSE").is_some() && ((f.curvature_0 - gt.curvature_0).abs() > 0.004 || (f.offset_m - gt.offset_m).abs() > 0.1) {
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
        valid: valid as f64 / gts.len() as f64,
    }
}

#[test]
fn post_processing_recovers_ground_truth_on_track_a_and_b() {
    let dir = tempfile::tempdir().unwrap();
    for track in ["track-a", "track-b"] {
        // A whole lap at 2 frames/s: straights, every bend, the driver weaving across the lane.
        let log = synth(dir.path(), &format!("{track}.mcap"), &["--track", track, "--duration", "190", "--rate", "2", "--format", "png"]);
        let e = gt_mask_errors(&log);
        eprintln!(
            "{track}: offset MAE {:.4} m (max {:.3}), curvature_0 MAE {:.5} 1/m ({:.5} where the curvature is steady over 10 m), curvature_10 MAE {:.5} 1/m, lanes found in {:.1}% of frames",
            e.offset, e.offset_max, e.curvature_0, e.curvature_0_steady, e.curvature_10, e.valid * 100.0
        );
        assert!(e.valid > 0.95, "{track}: lanes found in {}", e.valid);
        assert!(e.offset <= 0.05, "{track}: offset MAE {}", e.offset);
        assert!(e.curvature_10 <= 0.002, "{track}: curvature_10 MAE {}", e.curvature_10);
        assert!(e.curvature_0_steady <= 0.002, "{track}: curvature_0 MAE {}", e.curvature_0_steady);
        // Where the curvature steps (TORCS tracks are straights and arcs) the road at the car is
        // out of the camera's view (the nearest visible road is ~4 m ahead of base_link), so the
        // step shows up a few metres early: bounded, not within 0.002.
        assert!(e.curvature_0 <= 0.004, "{track}: curvature_0 MAE {}", e.curvature_0);
    }
}
