//! The ceiling of the lane post-processing and of the lane estimators: runs them on a synthetic
//! log's ground-truth lane masks (/ground_truth/lane_mask, a perfect model's) and prints the
//! offset and heading errors against /ground_truth/state, per frame (the fit alone) and after
//! each estimator (the pose heading is taken as the true heading plus `--pose-noise` rad of
//! seeded noise, 0 by default: the estimators then see only the lines).
//!
//!     cargo run --release -p vpd-perception --example gt_lanes -- LOG.mcap [POSE_NOISE_RAD] [--frames]
//!
//! `--frames` also prints each frame: the truth, the fit and the Kalman estimate.
use vpd_log::{LogReader, ReadFilter};
use vpd_msgs::foxglove::RawImage;
use vpd_msgs::vpd::{EgoState, GroundTruth};
use vpd_perception::lanes::{process_mask, LaneGeometry, LaneParams, LaneScratch};
use vpd_perception::perceiver::{EgoMotion, KalmanParams, LaneEstimator, Perceiver};
use vpd_perception::pipeline::log_camera;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .ok_or("usage: gt_lanes LOG.mcap [POSE_NOISE_RAD] [--frames]")?;
    let frames = std::env::args().any(|a| a == "--frames");
    let pose_noise: f64 = std::env::args()
        .nth(2)
        .filter(|a| a != "--frames")
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(f64::NAN);
    let r = LogReader::open(&path)?;
    let (camera, _) = log_camera(&r)?;
    let geom = LaneGeometry::new(&camera, LaneParams::default());
    let mut s = LaneScratch::new(&geom.params);
    let gts: std::collections::HashMap<u64, GroundTruth> = r
        .read::<GroundTruth>("/ground_truth/state", &ReadFilter::default())?
        .into_iter()
        .collect();
    let ego: std::collections::HashMap<u64, EgoState> = r
        .read::<EgoState>("/ego/state", &ReadFilter::default())?
        .into_iter()
        .collect();
    let masks = r.read::<RawImage>("/ground_truth/lane_mask", &ReadFilter::default())?;
    let mut per = [
        Perceiver::new(LaneEstimator::Paper, 8, KalmanParams::default()),
        Perceiver::new(LaneEstimator::Kalman, 8, KalmanParams::default()),
    ];
    let (mut n, mut raw_o, mut raw_h) = (0.0, 0.0, 0.0);
    let mut est = [[0.0; 2]; 2];
    let mut rng = 0x9E37_79B9_7F4A_7C15u64;
    for (t, m) in masks {
        let (Some(gt), Some(e)) = (gts.get(&t), ego.get(&t)) else {
            continue;
        };
        if (m.width, m.height) != (228, 228) {
            return Err(format!(
                "{path}: mask at {t} is {}x{}, expected 228x228",
                m.width, m.height
            )
            .into());
        }
        let f = process_mask(&geom, &mut s, &m.data);
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let u = (rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
        let pose = gt.heading_rad + pose_noise * u * 12f64.sqrt();
        let motion = EgoMotion::from(e);
        n += 1.0;
        if f.valid {
            raw_o += (f.offset_m - gt.offset_m).abs();
            raw_h += (f.heading_lines_rad - gt.heading_rad).abs();
        }
        let mut last = None;
        for (p, acc) in per.iter_mut().zip(est.iter_mut()) {
            let o = p.update(t, &f, pose, Some(&motion));
            acc[0] += (o.offset_m - gt.offset_m).abs();
            acc[1] += (o.heading_rad - gt.heading_rad).abs();
            last = Some(o);
        }
        if let (true, Some(o)) = (frames, last) {
            println!(
                "s {:7.1} | true k0 {:+.4} k10 {:+.4} heading {:+.4} offset {:+.3} | fit {} k0 {:+.4} k10 {:+.4} heading {:+.4} offset {:+.3} width {:.2} | kalman heading {:+.4} offset {:+.3}",
                gt.s_m, gt.curvature_0, gt.curvature_10, gt.heading_rad, gt.offset_m,
                u8::from(f.valid), f.curvature_0, f.curvature_10, f.heading_lines_rad, f.offset_m, f.lane_width_m,
                o.heading_rad, o.offset_m
            );
        }
    }
    println!(
        "{path}: {n} frames; fit alone: offset {:.4} m, line heading {:.4} rad; paper: offset {:.4} m, heading {:.4} rad; kalman: offset {:.4} m, heading {:.4} rad",
        raw_o / n,
        raw_h / n,
        est[0][0] / n,
        est[0][1] / n,
        est[1][0] / n,
        est[1][1] / n
    );
    Ok(())
}
