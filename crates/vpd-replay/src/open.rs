//! The open-loop engine: a recorded log drives the controllers frame by frame.
//!
//! The frames are the log's /perception/lanes messages (or, for a log that has not been through
//! `vpd infer`, its /ground_truth/state messages standing in for perception, which the metadata
//! records as `perception = ground_truth`). At each frame the controllers get that estimate, the
//! latest /ego/state and /radar/front at or before it, and their commands are compared with the
//! /control/command recorded nearest in time, where the log has one. Every solve is timed.

use crate::metrics::{MetricsWriter, TruthAt};
use crate::{outcome_metadata, run_metadata, EndReason, Error, FrameRow, Outcome, Result, RunConfig};
use std::path::Path;
use std::time::Instant;
use vpd_control::controller::{ControlInput, LeadObservation};
use vpd_control::params::ControlParams;
use vpd_log::{LogReader, ReadFilter};
use vpd_msgs::topics;
use vpd_msgs::vpd::{ControlCommand, EgoState, GroundTruth, LaneEstimate, RadarScan};

/// What an open-loop run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct OpenLoopStats {
    pub outcome: Outcome,
    /// `log` (perception topics) or `ground_truth` (ground truth standing in).
    pub perception_source: String,
    pub recorded_commands: usize,
    /// Mean |steer_cmd - recorded| over frames with a recorded command.
    pub steer_diff_mae: Option<f64>,
    /// Frames whose estimate, ego state or radar target held a NaN or an infinity: the
    /// controllers got the last finite value instead (the estimate's frames have
    /// perception_valid false), and the count is in the file's metadata.
    pub non_finite_inputs: usize,
    /// Frames whose command came back non-finite: the last finite command was written instead.
    pub non_finite_commands: usize,
    pub wall_s: f64,
}

/// The last finite inputs and commands, given in place of non-finite ones, and how often.
#[derive(Default)]
struct Held {
    est: (f64, f64, f64, f64),
    speed: f64,
    accel: f64,
    lat: Option<vpd_control::controller::LateralCommand>,
    lon: Option<vpd_control::controller::LongitudinalCommand>,
    inputs: usize,
    commands: usize,
}

/// Index of the last element with time <= t in a time-sorted list.
fn at_or_before<T>(v: &[(u64, T)], t: u64) -> Option<usize> {
    let i = v.partition_point(|(ti, _)| *ti <= t);
    i.checked_sub(1)
}

/// Index of the element nearest in time.
fn nearest<T>(v: &[(u64, T)], t: u64) -> Option<usize> {
    if v.is_empty() {
        return None;
    }
    let i = v.partition_point(|(ti, _)| *ti < t);
    match (i.checked_sub(1), (i < v.len()).then_some(i)) {
        (Some(a), Some(b)) => Some(if t - v[a].0 <= v[b].0 - t { a } else { b }),
        (Some(a), None) => Some(a),
        (None, b) => b,
    }
}

/// Replays `cfg.log` into `out`.
pub fn run(cfg: &RunConfig, out: &Path, mut progress: impl FnMut(f64)) -> Result<OpenLoopStats> {
    let wall0 = Instant::now();
    let log = cfg
        .log
        .as_deref()
        .ok_or_else(|| Error::Config("open loop needs a LOG.mcap".into()))?;
    let reader = LogReader::open(log)?;
    let all = ReadFilter::default();
    // The frames (estimates or ground truth) in the range; ego state, radar and recorded commands
    // whole, for the lookups at or before a frame.
    let range = ReadFilter::default().between(cfg.start_ns, cfg.end_ns);
    let has = |t: &str| reader.count(t).map(|n| n > 0);
    let lanes: Vec<(u64, LaneEstimate)> = if has(topics::PERCEPTION_LANES)? {
        reader.read(topics::PERCEPTION_LANES, &range)?
    } else {
        Vec::new()
    };
    let gts: Vec<(u64, GroundTruth)> = if has(topics::GROUND_TRUTH_STATE)? {
        reader.read(topics::GROUND_TRUTH_STATE, &range)?
    } else {
        Vec::new()
    };
    let egos: Vec<(u64, EgoState)> = if has(topics::EGO_STATE)? {
        reader.read(topics::EGO_STATE, &all)?
    } else {
        Vec::new()
    };
    let radars: Vec<(u64, RadarScan)> = if has(topics::RADAR_FRONT)? {
        reader.read(topics::RADAR_FRONT, &all)?
    } else {
        Vec::new()
    };
    let cmds: Vec<(u64, ControlCommand)> = if has(topics::CONTROL_COMMAND)? {
        reader.read(topics::CONTROL_COMMAND, &all)?
    } else {
        Vec::new()
    };
    let (source, frame_times): (crate::Perception, Vec<u64>) = if !lanes.is_empty() {
        (crate::Perception::Log, lanes.iter().map(|(t, _)| *t).collect())
    } else if !gts.is_empty() {
        (
            crate::Perception::GroundTruth,
            gts.iter().map(|(t, _)| *t).collect(),
        )
    } else if (cfg.start_ns.is_some() || cfg.end_ns.is_some())
        && (has(topics::PERCEPTION_LANES)? || has(topics::GROUND_TRUTH_STATE)?)
    {
        let t = |v: Option<u64>, open: &str| v.map_or(open.to_string(), |t| t.to_string());
        return Err(Error::invalid(
            log,
            format!(
                "no {} or {} message in log time [{}, {}) ns: expected a range that holds frames",
                topics::PERCEPTION_LANES,
                topics::GROUND_TRUTH_STATE,
                t(cfg.start_ns, "start"),
                t(cfg.end_ns, "end")
            ),
        ));
    } else {
        return Err(Error::invalid(
            log,
            format!(
                "no {} or {} messages to drive the controllers (run `vpd infer` on it first)",
                topics::PERCEPTION_LANES,
                topics::GROUND_TRUTH_STATE
            ),
        ));
    };
    let mut cfg = cfg.clone();
    cfg.perception = source;
    if let Some((_, g)) = gts.first() {
        if !g.track.is_empty() {
            cfg.track = g.track.clone();
        }
    }
    let params = ControlParams::default();
    let (mut lat, mut lon) = cfg.controller.pair(&params);
    let metas = reader.metadata()?;
    let model_sha = metas.iter().find_map(|m| m.metadata.get("model_sha256").cloned());
    // vpd synth records its scenario; the report needs it.
    if let Some(sc) = metas.iter().find_map(|m| m.metadata.get("scenario")) {
        cfg.scenario = sc.parse().unwrap_or_else(|e| {
            tracing::warn!("{log}: metadata: {e}; replayed as free");
            vpd_sim::synth::Scenario::Free
        });
    }
    let mut writer = MetricsWriter::create(out, &run_metadata(&cfg, model_sha.as_deref()))?;
    let target = if cfg.speed_kmh > 0.0 {
        cfg.speed_kmh / 3.6
    } else {
        egos.first().map(|e| e.1.speed_mps).unwrap_or(0.0)
    };
    let t_first = frame_times[0];
    let n = frame_times.len();
    let (mut diff_sum, mut diff_n) = (0.0, 0usize);
    let mut last = FrameRow::default();
    let mut held = Held::default();
    for (k, &t) in frame_times.iter().enumerate() {
        let gt = nearest(&gts, t)
            .filter(|&i| gts[i].0.abs_diff(t) <= 50_000_000)
            .map(|i| &gts[i].1);
        let (mut est, mut valid, p_ms) = match source {
            crate::Perception::Log => {
                let l = &lanes[k].1;
                (
                    (l.heading_rad, l.offset_m, l.curvature_0, l.curvature_10),
                    l.valid,
                    (l.inference_ms, l.postprocess_ms, l.decode_ms),
                )
            }
            _ => {
                let g = &gts[k].1;
                (
                    (g.heading_rad, g.offset_m, g.curvature_0, g.curvature_10),
                    true,
                    (0.0, 0.0, 0.0),
                )
            }
        };
        let ego = at_or_before(&egos, t).map(|i| &egos[i].1);
        let mut speed = ego
            .map(|e| e.speed_mps)
            .or(gt.map(|g| g.speed_mps))
            .unwrap_or(0.0);
        let mut accel = ego.map(|e| e.accel_mps2).unwrap_or(0.0);
        // The controllers never get a NaN: a non-finite value is replaced by the last finite one.
        let mut bad = Vec::new();
        if [est.0, est.1, est.2, est.3].iter().all(|v| v.is_finite()) {
            held.est = est;
        } else {
            est = held.est;
            valid = false;
            bad.push("lane estimate");
        }
        if speed.is_finite() && accel.is_finite() {
            (held.speed, held.accel) = (speed, accel);
        } else {
            (speed, accel) = (held.speed, held.accel);
            bad.push("ego state");
        }
        let radar_bad = at_or_before(&radars, t).is_some_and(|i| {
            radars[i]
                .1
                .targets
                .iter()
                .any(|tg| !(tg.range_m.is_finite() && tg.range_rate_mps.is_finite()))
        });
        if radar_bad {
            bad.push("radar target (ignored)");
        }
        if !bad.is_empty() {
            if held.inputs == 0 {
                tracing::warn!(
                    "{}: frame {k} (log_time {t}): non-finite {}; the controllers get the last finite values",
                    log,
                    bad.join(", ")
                );
            }
            held.inputs += 1;
        }
        let lead = at_or_before(&radars, t)
            .and_then(|i| {
                radars[i]
                    .1
                    .targets
                    .iter()
                    .filter(|tg| tg.range_m.is_finite() && tg.range_rate_mps.is_finite())
                    .min_by(|a, b| a.range_m.total_cmp(&b.range_m))
            })
            .map(|tg| LeadObservation {
                gap_m: tg.range_m,
                speed_mps: speed + tg.range_rate_mps,
                accel_mps2: 0.0,
            });
        let dt = if k > 0 {
            (t - frame_times[k - 1]) as f64 * 1e-9
        } else {
            0.0
        };
        let input = ControlInput {
            offset_m: est.1,
            heading_rad: est.0,
            curvature_0: est.2,
            curvature_10: est.3,
            speed_mps: speed,
            accel_mps2: accel,
            target_speed_mps: target,
            lead,
            dt_s: dt,
            ..Default::default()
        };
        let tc = Instant::now();
        let mut lc = lat.step(&input);
        let mut gc = lon.step(&input);
        let control_us = tc.elapsed().as_secs_f64() * 1e6;
        let lat_ok = [lc.steer_cmd, lc.steer_rad, lc.vpc_correction]
            .iter()
            .all(|v| v.is_finite());
        let lon_ok = [gc.accel_cmd, gc.brake_cmd, gc.jerk_mps3, gc.cruise_speed_mps]
            .iter()
            .all(|v| v.is_finite());
        if !(lat_ok && lon_ok) {
            if held.commands == 0 {
                tracing::warn!(
                    "{}: frame {k} (log_time {t}): the {} controller returned a non-finite command; the last finite one is written",
                    log,
                    if lat_ok { "longitudinal" } else { "lateral" }
                );
            }
            held.commands += 1;
        }
        if lat_ok {
            held.lat = Some(lc);
        } else if let Some(h) = &held.lat {
            lc = *h;
        } else {
            (lc.steer_cmd, lc.steer_rad, lc.vpc_correction) = (0.0, 0.0, 0.0);
        }
        if lon_ok {
            held.lon = Some(gc);
        } else if let Some(h) = &held.lon {
            gc = *h;
        } else {
            (gc.accel_cmd, gc.brake_cmd, gc.jerk_mps3) = (0.0, 0.0, 0.0);
            gc.cruise_speed_mps = target;
        }
        let rec = nearest(&cmds, t).map(|i| &cmds[i].1);
        let mut row = FrameRow {
            frame: k as u64,
            t_s: (t - t_first) as f64 * 1e-9,
            log_time_ns: t,
            s_m: gt.map(|g| g.s_m).or(ego.map(|e| e.odometer_m)).unwrap_or(0.0),
            camera_frame: k as u64,
            new_frame: true,
            perception_valid: valid,
            control_time_us: control_us,
            inference_ms: p_ms.0,
            postprocess_ms: p_ms.1,
            perception_time_ms: p_ms.0 + p_ms.1 + p_ms.2,
            rec_steer_cmd: rec.map(|c| c.steer_cmd),
            rec_accel_cmd: rec.map(|c| c.accel_cmd),
            rec_brake_cmd: rec.map(|c| c.brake_cmd),
            steer_diff: rec.map(|c| lc.steer_cmd - c.steer_cmd),
            accel_diff: rec.map(|c| gc.accel_cmd - c.accel_cmd),
            ..Default::default()
        };
        let truth = gt.map(|g| TruthAt {
            heading_rad: g.heading_rad,
            offset_m: g.offset_m,
            curvature_0: g.curvature_0,
            curvature_10: g.curvature_10,
            lead: g.lead_present.then_some((g.lead_distance_m, g.lead_speed_mps)),
        });
        row.set_inputs(&input, truth.as_ref());
        row.set_commands(&lc, &gc);
        if let Some(d) = row.steer_diff {
            diff_sum += d.abs();
            diff_n += 1;
        }
        writer.push(&row)?;
        last = row;
        if k % 256 == 0 {
            progress(k as f64 / n as f64);
        }
    }
    progress(1.0);
    let outcome = Outcome {
        end: EndReason::EndOfLog,
        frames: n as u64,
        t_s: last.t_s,
        s_m: last.s_m,
        offset_m: last.true_offset_m.unwrap_or(last.est_offset_m),
    };
    let mut meta = outcome_metadata(&outcome);
    meta.insert(
        crate::metrics::meta::NON_FINITE_INPUTS.into(),
        held.inputs.to_string(),
    );
    meta.insert(
        crate::metrics::meta::NON_FINITE_COMMANDS.into(),
        held.commands.to_string(),
    );
    writer.finish(&meta)?;
    Ok(OpenLoopStats {
        outcome,
        perception_source: source.to_string(),
        recorded_commands: cmds.len(),
        steer_diff_mae: (diff_n > 0).then(|| diff_sum / diff_n as f64),
        non_finite_inputs: held.inputs,
        non_finite_commands: held.commands,
        wall_s: wall0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_lookups() {
        let v: Vec<(u64, ())> = vec![(10, ()), (20, ()), (30, ())];
        assert_eq!(at_or_before(&v, 5), None);
        assert_eq!(at_or_before(&v, 20), Some(1));
        assert_eq!(at_or_before(&v, 29), Some(1));
        assert_eq!(nearest(&v, 5), Some(0));
        assert_eq!(nearest(&v, 24), Some(1));
        assert_eq!(nearest(&v, 26), Some(2));
        assert_eq!(nearest(&v, 99), Some(2));
        assert_eq!(nearest::<()>(&[], 1), None);
    }
}
