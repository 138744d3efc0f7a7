//! The paper-style summary of runs: Table VIII (MAE of heading and offset for lane keeping,
//! of speed and gap for car following) and Table IX (average computation times), with the
//! paper's numbers beside ours, as Markdown and JSON.
//!
//! MAE follows the paper's figures: the error of the true trajectory from its reference, that
//! is |heading| and |offset| from the lane centre for lane keeping, |v - v_lead| and |D - D_r|
//! for car following (D_r = 11 m, Table VII), over the paper's window of 1150-1550 m
//! (Table VIII, note a). Where a run has no ground truth (open loop on a recorded log) the
//! estimate stands in for the truth, and the row says so.

use crate::latency::paper as table_ix;
use crate::runs::{fmt_num, Run};
use crate::EndReason;
use serde::Serialize;

/// Reference gap of the longitudinal controller, m (Table VII).
pub const REF_GAP_M: f64 = 11.0;
/// The paper's car-following window, m of distance driven (Table VIII, note a).
pub const CAR_FOLLOWING_WINDOW_M: (f64, f64) = (1150.0, 1550.0);

/// The paper's Table VIII: (track, speed km/h, controller) -> (heading MAE rad, offset MAE m);
/// None where the paper has "-" (the car left the lane).
pub fn paper_lane_keeping(track: &str, speed: f64, controller: &str) -> Option<Option<(f64, f64)>> {
    let t = match track {
        "track-a" => "A",
        "track-b" => "B",
        _ => return None,
    };
    let row: [Option<(f64, f64)>; 4] = match (t, speed as i64) {
        ("A", 76) => [
            Some((0.0086, 0.0980)),
            Some((0.0083, 0.1058)),
            Some((0.0122, 0.1071)),
            Some((0.0118, 0.1187)),
        ],
        ("A", 80) => [Some((0.0099, 0.1091)), Some((0.0098, 0.1097)), None, None],
        ("B", 50) => [
            Some((0.0079, 0.0748)),
            Some((0.0074, 0.0775)),
            Some((0.0099, 0.1286)),
            Some((0.0121, 0.1470)),
        ],
        ("B", 60) => [
            Some((0.0078, 0.0779)),
            Some((0.0079, 0.0783)),
            Some((0.0099, 0.1083)),
            Some((0.0112, 0.1147)),
        ],
        _ => return None,
    };
    let i = match controller {
        "vpc-cilqr" => 0,
        "cilqr" => 1,
        "vpc-sqp" => 2,
        "sqp" => 3,
        _ => return None,
    };
    Some(row[i])
}

/// The paper's car-following MAE on track B: (v MAE m/s, D MAE m), for the longitudinal CILQR
/// and SQP.
pub fn paper_car_following(controller: &str) -> Option<(f64, f64)> {
    match controller {
        "cilqr" | "vpc-cilqr" => Some((0.1971, 0.4201)),
        "sqp" | "vpc-sqp" => Some((0.2629, 0.4930)),
        _ => None,
    }
}

/// One run's row of Table VIII.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyRow {
    pub maneuver: String,
    pub track: String,
    pub speed_kmh: f64,
    pub controller: String,
    pub latency: String,
    /// Closed loop: where the latency's delays sit (sync, physical, chain); empty for open loop.
    pub timing: String,
    pub perception: String,
    pub frames: usize,
    /// Lane keeping: heading MAE (rad) and offset MAE (m). Car following: speed MAE (m/s) and
    /// gap MAE (m).
    pub mae_a: Option<f64>,
    pub mae_b: Option<f64>,
    /// Largest |offset|, m, and where, m.
    pub max_abs_offset_m: Option<f64>,
    pub max_abs_offset_at_m: Option<f64>,
    /// Perception error: MAE of estimated minus true heading (rad) and offset (m).
    pub est_heading_err_mae: Option<f64>,
    pub est_offset_err_mae: Option<f64>,
    /// Whether the truth came from ground truth (false: estimates stood in).
    pub ground_truth: bool,
    pub end: Option<EndReason>,
    pub end_s_m: Option<f64>,
    pub paper_a: Option<f64>,
    pub paper_b: Option<f64>,
    /// True where the paper reports that the car left the lane ("-").
    pub paper_departed: bool,
}

impl AccuracyRow {
    /// The latency profile with the timing in closed loop ("paper sync").
    pub fn latency_label(&self) -> String {
        if self.timing.is_empty() {
            self.latency.clone()
        } else {
            format!("{} {}", self.latency, self.timing)
        }
    }
}

/// One controller's row of Table IX, milliseconds.
#[derive(Debug, Clone, Serialize)]
pub struct TimingRow {
    pub controller: String,
    pub runs: usize,
    pub lateral_ms: Option<f64>,
    pub lateral_p99_ms: Option<f64>,
    /// Medians: robust to the preemptions of a shared machine, which the means are not.
    pub lateral_median_ms: Option<f64>,
    pub longitudinal_median_ms: Option<f64>,
    pub longitudinal_ms: Option<f64>,
    pub longitudinal_p99_ms: Option<f64>,
    /// Lane post-processing (the lane fit VPC needs), per camera frame.
    pub postprocess_ms: Option<f64>,
    pub inference_ms: Option<f64>,
    pub render_ms: Option<f64>,
    pub perception_ms: Option<f64>,
    pub paper_lateral_ms: Option<f64>,
    pub paper_longitudinal_ms: Option<f64>,
    pub paper_vpc_ms: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub accuracy: Vec<AccuracyRow>,
    pub timing: Vec<TimingRow>,
    /// The paper's claims these runs test, each marked agree, disagree or untested.
    pub claims: Vec<crate::claims::Claim>,
}

fn mean(it: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for v in it {
        if v.is_finite() {
            s += v;
            n += 1;
        }
    }
    (n > 0).then(|| s / n as f64)
}

fn quantile(v: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Some(v[((v.len() as f64 * q) as usize).min(v.len() - 1)])
}

/// The Table VIII row of one run.
pub fn accuracy_row(run: &Run) -> AccuracyRow {
    let rows = &run.file.rows;
    let scenario = run.scenario();
    let controller = run.controller();
    let track = run.track();
    let speed = run.speed_kmh();
    let gt = rows.iter().any(|r| r.true_offset_m.is_some());
    let heading = |r: &crate::FrameRow| r.true_heading_rad.unwrap_or(r.est_heading_rad);
    let offset = |r: &crate::FrameRow| r.true_offset_m.unwrap_or(r.est_offset_m);
    let (maneuver, mae_a, mae_b, paper_a, paper_b, paper_departed);
    if scenario == "car-following" {
        maneuver = "car-following";
        let (lo, hi) = CAR_FOLLOWING_WINDOW_M;
        let mut window: Vec<&crate::FrameRow> = rows.iter().filter(|r| r.s_m >= lo && r.s_m <= hi).collect();
        if window
            .iter()
            .all(|r| r.lead_gap_m.is_none() && r.radar_gap_m.is_none())
        {
            // Not the paper's track or lead: fall back to the ticks spent following.
            window = rows.iter().filter(|r| r.following).collect();
        }
        mae_a = mean(window.iter().filter_map(|r| {
            r.lead_speed_mps
                .or(r.radar_lead_speed_mps)
                .map(|l| (r.speed_mps - l).abs())
        }));
        mae_b = mean(
            window
                .iter()
                .filter_map(|r| r.lead_gap_m.or(r.radar_gap_m).map(|g| (g - REF_GAP_M).abs())),
        );
        let p = if track == "track-b" {
            paper_car_following(&controller)
        } else {
            None
        };
        paper_a = p.map(|p| p.0);
        paper_b = p.map(|p| p.1);
        paper_departed = false;
    } else {
        maneuver = "lane-keeping";
        mae_a = mean(rows.iter().map(|r| heading(r).abs()));
        mae_b = mean(rows.iter().map(|r| offset(r).abs()));
        let p = paper_lane_keeping(&track, speed, &controller);
        paper_a = p.flatten().map(|p| p.0);
        paper_b = p.flatten().map(|p| p.1);
        paper_departed = matches!(p, Some(None));
    }
    let max = rows
        .iter()
        .map(|r| (offset(r).abs(), r.s_m))
        .filter(|(o, _)| o.is_finite())
        .max_by(|a, b| a.0.total_cmp(&b.0));
    AccuracyRow {
        maneuver: maneuver.into(),
        track,
        speed_kmh: speed,
        controller,
        latency: run.latency(),
        timing: run.timing(),
        perception: run.perception(),
        frames: rows.len(),
        mae_a,
        mae_b,
        max_abs_offset_m: max.map(|m| m.0),
        max_abs_offset_at_m: max.map(|m| m.1),
        est_heading_err_mae: mean(
            rows.iter()
                .filter_map(|r| r.true_heading_rad.map(|t| (r.est_heading_rad - t).abs())),
        ),
        est_offset_err_mae: mean(
            rows.iter()
                .filter_map(|r| r.true_offset_m.map(|t| (r.est_offset_m - t).abs())),
        ),
        ground_truth: gt,
        end: run.outcome.map(|o| o.end),
        end_s_m: run.outcome.map(|o| o.s_m),
        paper_a,
        paper_b,
        paper_departed,
    }
}

/// Table IX for a set of runs, one row per controller.
pub fn timing_rows(runs: &[Run]) -> Vec<TimingRow> {
    let mut names: Vec<String> = runs.iter().map(|r| r.controller()).collect();
    names.sort();
    names.dedup();
    names
        .into_iter()
        .map(|name| {
            let mine: Vec<&Run> = runs.iter().filter(|r| r.controller() == name).collect();
            let all = || mine.iter().flat_map(|r| r.file.rows.iter());
            let lat: Vec<f64> = all()
                .filter(|r| r.lat_iterations > 0 || r.lat_solve_time_us > 0.0)
                .map(|r| r.lat_solve_time_us / 1e3)
                .collect();
            let lon: Vec<f64> = all()
                .filter(|r| r.following)
                .map(|r| r.lon_solve_time_us / 1e3)
                .collect();
            let frames = || all().filter(|r| r.new_frame);
            let (family, vpc) = name
                .parse()
                .map(crate::latency::controller_family)
                .unwrap_or((crate::latency::SolverFamily::Closed, false));
            use crate::latency::SolverFamily;
            let (pl, plo) = match family {
                SolverFamily::Cilqr => (
                    Some(table_ix::CILQR_LATERAL_MS),
                    Some(table_ix::CILQR_LONGITUDINAL_MS),
                ),
                SolverFamily::Sqp => (
                    Some(table_ix::SQP_LATERAL_MS),
                    Some(table_ix::SQP_LONGITUDINAL_MS),
                ),
                SolverFamily::Closed => (None, Some(table_ix::CILQR_LONGITUDINAL_MS)),
            };
            TimingRow {
                controller: name.clone(),
                runs: mine.len(),
                lateral_ms: mean(lat.iter().copied()),
                lateral_p99_ms: quantile(&lat, 0.99),
                lateral_median_ms: quantile(&lat, 0.5),
                longitudinal_ms: mean(lon.iter().copied()),
                longitudinal_p99_ms: quantile(&lon, 0.99),
                longitudinal_median_ms: quantile(&lon, 0.5),
                postprocess_ms: mean(frames().map(|r| r.postprocess_ms)),
                inference_ms: mean(frames().map(|r| r.inference_ms)),
                render_ms: mean(frames().map(|r| r.render_time_ms)),
                perception_ms: mean(frames().map(|r| r.perception_time_ms)),
                paper_lateral_ms: pl,
                paper_longitudinal_ms: plo,
                paper_vpc_ms: vpc.then_some(table_ix::VPC_MS),
            }
        })
        .collect()
}

/// The report of a set of runs.
pub fn build(runs: &[Run]) -> Report {
    let mut accuracy: Vec<AccuracyRow> = runs.iter().map(accuracy_row).collect();
    let order = |c: &str| {
        ["vpc-cilqr", "cilqr", "vpc-sqp", "sqp", "stanley"]
            .iter()
            .position(|n| *n == c)
            .unwrap_or(9)
    };
    accuracy.sort_by(|a, b| {
        (
            a.maneuver.as_str(),
            a.latency.as_str(),
            a.timing.as_str(),
            a.perception.as_str(),
            a.track.as_str(),
        )
            .cmp(&(
                b.maneuver.as_str(),
                b.latency.as_str(),
                b.timing.as_str(),
                b.perception.as_str(),
                b.track.as_str(),
            ))
            .then(a.speed_kmh.total_cmp(&b.speed_kmh))
            .then(order(&a.controller).cmp(&order(&b.controller)))
    });
    let timing = timing_rows(runs);
    let claims = crate::claims::check(&accuracy, &timing);
    Report {
        accuracy,
        timing,
        claims,
    }
}

fn f4(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.4}")).unwrap_or_else(|| "-".into())
}

fn f3(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into())
}

fn f2(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.2}")).unwrap_or_else(|| "-".into())
}

fn ended(r: &AccuracyRow) -> String {
    match r.end {
        Some(EndReason::Departure) => format!("left the lane at {:.0} m", r.end_s_m.unwrap_or(f64::NAN)),
        Some(EndReason::Collision) => format!("collision at {:.0} m", r.end_s_m.unwrap_or(f64::NAN)),
        Some(EndReason::Finish) => "finished".into(),
        Some(EndReason::EndOfLog) => "end of log".into(),
        Some(EndReason::DistanceLimit) => format!("stopped at {:.0} m", r.end_s_m.unwrap_or(f64::NAN)),
        None => "unfinished file".into(),
    }
}

impl Report {
    /// Markdown: Table VIII (ours, the paper's in brackets) and Table IX.
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        s.push_str("## Table VIII: mean absolute error (ours, the paper's in brackets)\n\n");
        s.push_str("Lane keeping: MAE of the true heading (rad) and offset (m) from the lane centre. Car following: MAE of speed from the lead's (m/s) and of the gap from D_r = 11 m (m), 1150-1550 m.\n\n");
        s.push_str("| maneuver | track | km/h | controller | latency | perception | θ or v MAE | Δ or D MAE | max abs Δ (m) at (m) | est. error θ / Δ | run |\n");
        s.push_str("|---|---|---|---|---|---|---|---|---|---|---|\n");
        for r in &self.accuracy {
            let paper = |ours: Option<f64>, p: Option<f64>| {
                let o = f4(ours);
                match (p, r.paper_departed) {
                    (Some(p), _) => format!("{o} ({p:.4})"),
                    (None, true) => format!("{o} (left lane)"),
                    _ => o,
                }
            };
            let gt = if r.ground_truth {
                ""
            } else {
                " (no ground truth: estimates)"
            };
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} at {} | {} / {} | {}{} |\n",
                r.maneuver,
                r.track,
                fmt_num(r.speed_kmh),
                r.controller,
                r.latency_label(),
                r.perception,
                paper(r.mae_a, r.paper_a),
                paper(r.mae_b, r.paper_b),
                f2(r.max_abs_offset_m),
                r.max_abs_offset_at_m
                    .map(|v| format!("{v:.0}"))
                    .unwrap_or_else(|| "-".into()),
                f4(r.est_heading_err_mae),
                f4(r.est_offset_err_mae),
                ended(r),
                gt
            ));
        }
        s.push_str(
            "\n## Table IX: average computation time, ms (ours on this machine; the paper's in brackets)\n\n",
        );
        s.push_str("Means with the paper's in brackets, then median / p99 (the means of a shared machine carry its preemptions).\n\n");
        s.push_str("| controller | runs | lateral solve | lateral median / p99 | longitudinal solve | longitudinal median / p99 | lane post-processing (VPC) | inference | render | perception |\n");
        s.push_str("|---|---|---|---|---|---|---|---|---|---|\n");
        for t in &self.timing {
            let with = |ours: Option<f64>, p: Option<f64>| match p {
                Some(p) => format!(
                    "{} ({p:.2})",
                    ours.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into())
                ),
                None => ours.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into()),
            };
            s.push_str(&format!(
                "| {} | {} | {} | {} / {} | {} | {} / {} | {} | {} | {} | {} |\n",
                t.controller,
                t.runs,
                with(t.lateral_ms, t.paper_lateral_ms),
                f3(t.lateral_median_ms),
                f3(t.lateral_p99_ms),
                with(t.longitudinal_ms, t.paper_longitudinal_ms),
                f3(t.longitudinal_median_ms),
                f3(t.longitudinal_p99_ms),
                with(t.postprocess_ms, t.paper_vpc_ms),
                with(t.inference_ms, Some(table_ix::MTUNET_MS)),
                t.render_ms
                    .map(|v| format!("{v:.3}"))
                    .unwrap_or_else(|| "-".into()),
                t.perception_ms
                    .map(|v| format!("{v:.3}"))
                    .unwrap_or_else(|| "-".into()),
            ));
        }
        s.push_str("\n## The paper's claims against these runs\n\n");
        s.push_str("Each claim compares controllers on the same track, speed, latency and perception; untested: no runs here that hold the controllers it names.\n\n");
        s.push_str("| claim | verdict | evidence |\n|---|---|---|\n");
        for c in &self.claims {
            let ev = if c.evidence.is_empty() {
                "-".to_string()
            } else {
                c.evidence.join("; ")
            };
            s.push_str(&format!(
                "| {} | **{}** | {} |\n",
                c.claim,
                c.verdict.as_str(),
                ev
            ));
        }
        s
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("report serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::MetricsFile;
    use crate::{FrameRow, Mode, Outcome, RunConfig};
    use std::collections::BTreeMap;

    fn run(controller: &str, offsets: &[f64]) -> Run {
        let rows = offsets
            .iter()
            .enumerate()
            .map(|(i, o)| FrameRow {
                frame: i as u64,
                s_m: i as f64,
                true_offset_m: Some(*o),
                true_heading_rad: Some(-0.01),
                est_offset_m: o + 0.1,
                est_heading_rad: -0.01,
                lat_iterations: 3,
                lat_solve_time_us: 500.0,
                new_frame: true,
                ..Default::default()
            })
            .collect();
        Run {
            file: MetricsFile {
                path: "x.parquet".into(),
                rows,
                metadata: BTreeMap::new(),
            },
            config: Some(RunConfig {
                mode: Mode::Closed,
                controller: controller.parse().unwrap(),
                track: "track-a".into(),
                speed_kmh: 76.0,
                ..Default::default()
            }),
            outcome: Some(Outcome {
                end: EndReason::Finish,
                frames: 3,
                t_s: 1.0,
                s_m: 2.0,
                offset_m: 0.0,
            }),
            partition: BTreeMap::new(),
        }
    }

    #[test]
    fn lane_keeping_mae_and_paper_values() {
        let r = build(&[run("vpc-cilqr", &[0.1, -0.3, 0.2]), run("sqp", &[0.5, 0.5, 0.5])]);
        let a = &r.accuracy[0];
        assert_eq!(a.controller, "vpc-cilqr");
        assert!((a.mae_b.unwrap() - 0.2).abs() < 1e-12);
        assert!((a.mae_a.unwrap() - 0.01).abs() < 1e-12);
        assert!((a.est_offset_err_mae.unwrap() - 0.1).abs() < 1e-12);
        assert_eq!(a.paper_b, Some(0.0980));
        assert_eq!(a.max_abs_offset_at_m, Some(1.0));
        let md = r.to_markdown();
        assert!(md.contains("0.2000 (0.0980)"), "{md}");
        assert!(md.contains("| sqp |"));
        let t = &r.timing;
        assert_eq!(t.len(), 2);
        assert!((t[0].lateral_ms.unwrap() - 0.5).abs() < 1e-12);
        assert!(r.to_json().contains("\"paper_lateral_ms\": 9.7"));
    }

    #[test]
    fn claims_are_marked_from_the_runs() {
        use crate::claims::Verdict;
        let verdict = |r: &Report, id: &str| r.claims.iter().find(|c| c.id == id).unwrap().verdict;
        // VPC-CILQR below SQP on offset: agree; CILQR absent: its heading claim is untested.
        let r = build(&[run("vpc-cilqr", &[0.1, -0.3, 0.2]), run("sqp", &[0.5, 0.5, 0.5])]);
        assert_eq!(verdict(&r, "vpc-cilqr-lowest-offset"), Verdict::Agree);
        assert_eq!(
            verdict(&r, "cilqr-lower-heading-than-vpc-cilqr"),
            Verdict::Untested
        );
        assert_eq!(verdict(&r, "vpc-improves-sqp"), Verdict::Untested);
        let md = r.to_markdown();
        assert!(md.contains("| **agree** | track-a 76 km/h"), "{md}");
        // ... and the other way round: disagree, with the numbers.
        let r = build(&[run("vpc-cilqr", &[0.5, 0.5, 0.5]), run("cilqr", &[0.1, 0.1, 0.1])]);
        let c = r
            .claims
            .iter()
            .find(|c| c.id == "vpc-cilqr-lowest-offset")
            .unwrap();
        assert_eq!(c.verdict, Verdict::Disagree);
        assert!(
            c.evidence[0].contains("vpc-cilqr 0.5000 m vs cilqr 0.1000"),
            "{:?}",
            c.evidence
        );
        // A controller that left the lane loses to one that finished, whatever its MAE so far.
        let left = |c: &str| {
            let mut r = run(c, &[0.0, 0.0, 0.0]);
            r.outcome.as_mut().unwrap().end = EndReason::Departure;
            r
        };
        let r = build(&[left("vpc-cilqr"), run("cilqr", &[0.1, 0.1, 0.1])]);
        assert_eq!(verdict(&r, "vpc-cilqr-lowest-offset"), Verdict::Disagree);
        let r = build(&[run("vpc-cilqr", &[0.5, 0.5, 0.5]), left("cilqr")]);
        assert_eq!(verdict(&r, "vpc-cilqr-lowest-offset"), Verdict::Agree);
        let r = build(&[left("vpc-cilqr"), left("cilqr")]);
        assert_eq!(verdict(&r, "vpc-cilqr-lowest-offset"), Verdict::Untested);
        assert!(r.to_json().contains("\"verdict\": \"untested\""));
    }

    #[test]
    fn paper_departures_are_marked() {
        assert_eq!(paper_lane_keeping("track-a", 80.0, "sqp"), Some(None));
        assert_eq!(
            paper_lane_keeping("track-b", 50.0, "cilqr"),
            Some(Some((0.0074, 0.0775)))
        );
        assert_eq!(paper_lane_keeping("random:1", 50.0, "cilqr"), None);
    }
}
