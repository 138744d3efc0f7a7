//! Re-runs the lane estimators over the per-frame values that `vpd infer` wrote (the raw offset,
//! the line and pose headings, the raw curvature, with /ego/state), under given Kalman noise
//! parameters, and prints the heading and offset MAE against /ground_truth/state: how the
//! defaults of `KalmanParams` were chosen on held-out logs.
//!
//!     cargo run --release -p vpd-perception --example kalman_replay -- OUT.mcap... \
//!         [--set q_offset=0.05,r_offset=0.1,...]
use std::collections::HashMap;
use vpd_log::{LogReader, ReadFilter};
use vpd_msgs::vpd::{EgoState, GroundTruth, LaneEstimate};
use vpd_perception::lanes::{FrameLanes, LaneNear};
use vpd_perception::perceiver::{EgoMotion, KalmanParams, KalmanSettings, LaneEstimator, Perceiver};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut p = KalmanParams::default();
    let mut logs = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if a == "--set" {
            // KEY=VALUE,... over the defaults (vpd infer's --kalman).
            let kv = it.next().ok_or("--set needs KEY=VALUE,...")?;
            p = kv.parse::<KalmanSettings>()?.apply(p)?;
        } else {
            logs.push(a.clone());
        }
    }
    let (mut n, mut acc) = (0.0, [[0.0; 2]; 2]);
    // Curvature MAE: at the car (8-frame average, the filter's state), 10 m ahead (8-frame
    // average, this frame's fit).
    let mut kap = [0.0; 4];
    for path in &logs {
        let r = LogReader::open(path)?;
        let f = ReadFilter::default();
        let gt: HashMap<u64, GroundTruth> = r
            .read::<GroundTruth>("/ground_truth/state", &f)?
            .into_iter()
            .collect();
        let ego: HashMap<u64, EgoState> = r.read::<EgoState>("/ego/state", &f)?.into_iter().collect();
        let mut per = [
            Perceiver::new(LaneEstimator::Paper, 8, p),
            Perceiver::new(LaneEstimator::Kalman, 8, p),
        ];
        for (t, l) in r.read::<LaneEstimate>("/perception/lanes", &f)? {
            let (Some(g), Some(e)) = (gt.get(&t), ego.get(&t)) else {
                continue;
            };
            let frame = FrameLanes {
                valid: l.valid,
                offset_m: l.offset_raw_m,
                heading_lines_rad: l.heading_lines_rad,
                curvature_0: l.curvature_0_raw,
                curvature_10: l.curvature_10_raw,
                lane_width_m: l.lane_width_m,
                near: LaneNear {
                    d_m: l.near_m,
                    offset_m: l.offset_near_m,
                    heading_rad: l.heading_near_rad,
                    curvature: l.curvature_near,
                },
                ..Default::default()
            };
            let m = EgoMotion::from(e);
            n += 1.0;
            for (j, (q, a)) in per.iter_mut().zip(acc.iter_mut()).enumerate() {
                let o = q.update(t, &frame, l.heading_pose_rad, Some(&m));
                a[0] += (o.offset_m - g.offset_m).abs();
                a[1] += (o.heading_rad - g.heading_rad).abs();
                // The paper's estimator gives the 8-frame averages; the Kalman one the filter's
                // curvature at the car.
                if j == 0 {
                    kap[0] += (o.curvature_0 - g.curvature_0).abs();
                    kap[2] += (o.curvature_10 - g.curvature_10).abs();
                    kap[3] += (l.curvature_10_raw - g.curvature_10).abs();
                } else {
                    kap[1] += (o.curvature_0 - g.curvature_0).abs();
                }
            }
        }
    }
    println!(
        "{n} frames; paper: offset {:.4} m heading {:.4} rad; kalman: offset {:.4} m heading {:.4} rad",
        acc[0][0] / n,
        acc[0][1] / n,
        acc[1][0] / n,
        acc[1][1] / n
    );
    println!(
        "curvature MAE: at the car {:.5} (8-frame average) {:.5} (filter); 10 m ahead {:.5} (8-frame average) {:.5} (this frame)",
        kap[0] / n,
        kap[1] / n,
        kap[2] / n,
        kap[3] / n
    );
    Ok(())
}
