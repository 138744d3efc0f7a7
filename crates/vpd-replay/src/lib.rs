//! vpd-replay owns replay and its results: the open-loop engine (a recorded log drives the
//! controllers frame by frame), the closed-loop engine (the synthetic world drives the car, with a
//! latency model between the controllers and the actuator), the per-frame metrics table written
//! as zstd Parquet as a run goes, the comparison of a run with a reference (`--against`), sweeps
//! over grids of runs in Hive-partitioned folders, and the paper-style report (Tables VIII and IX,
//! figures of heading and offset against distance).

pub mod claims;
pub mod closed;
pub mod compare;
mod error;
pub mod latency;
pub mod metrics;
pub mod model;
pub mod open;
pub mod plot;
pub mod report;
pub mod runs;
pub mod sweep;

pub use error::{Error, Result};
pub use latency::{LatencyModel, LatencyProfile};
pub use metrics::{FrameRow, MetricsFile, MetricsWriter, COLUMNS};

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The git commit this build came from ("unknown" outside a clone).
pub const GIT_SHA: &str = env!("VPD_GIT_SHA");

/// Open or closed loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Open,
    Closed,
}

/// Where the controllers' lane estimate comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Perception {
    /// Ground truth plus seeded noise (closed loop; nothing rendered).
    #[default]
    Oracle,
    /// Rendered frames through MTUNet and the lane post-processing (closed loop).
    Model,
    /// The rendered frames' ground-truth lane masks through the same lane post-processing and
    /// estimator, no model (closed loop): a perfect segmentation, which separates what the
    /// model misses from what the lane fit and the estimator do.
    Mask,
    /// The log's own /perception/lanes (open loop).
    Log,
    /// The log's /ground_truth/state, for a log without perception (open loop).
    #[serde(rename = "ground_truth")]
    GroundTruth,
}

impl Perception {
    pub fn name(self) -> &'static str {
        match self {
            Perception::Oracle => "oracle",
            Perception::Model => "model",
            Perception::Mask => "mask",
            Perception::Log => "log",
            Perception::GroundTruth => "ground_truth",
        }
    }
}

impl std::fmt::Display for Perception {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Perception {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        [
            Perception::Oracle,
            Perception::Model,
            Perception::Mask,
            Perception::Log,
            Perception::GroundTruth,
        ]
        .into_iter()
        .find(|p| p.name() == s)
        .ok_or_else(|| {
            Error::Config(format!(
                "perception {s:?}: expected oracle, model, mask, log or ground_truth"
            ))
        })
    }
}

/// Everything that defines a run; stored as JSON in the metrics file's metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RunConfig {
    pub mode: Mode,
    pub controller: vpd_control::Controller,
    /// Track spec (`track-a`, `track-b`, `torcs:PATH`, `random:SEED`); open loop: from the log.
    pub track: String,
    /// Cruise speed, km/h.
    pub speed_kmh: f64,
    pub scenario: vpd_sim::synth::Scenario,
    pub perception: Perception,
    pub latency: LatencyProfile,
    /// Where the latency's delays sit: on the estimate and the command (physical), all on the
    /// command (chain) or nowhere (sync: the world waits).
    pub timing: latency::LatencyTiming,
    pub seed: u64,
    /// Open loop: the log replayed.
    pub log: Option<String>,
    /// Open loop: only the frames with log time in `[start_ns, end_ns)` are replayed (None: from
    /// the log's first frame, to its last).
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    /// The ONNX model (perception `model`).
    pub model: Option<String>,
    pub control_hz: f64,
    pub camera_hz: f64,
    /// Steering held at 0 (a test of departure detection).
    pub steering_disabled: bool,
    /// Feed the lateral controller measured offset and heading rates (v sin θ from perception,
    /// yaw rate minus v κ0 from the IMU) instead of the paper's zero-rate assumption (II-B).
    pub measured_rates: bool,
    /// Model perception: heading from the fitted lane lines when valid, not the pose head
    /// (with the paper's estimator; the Kalman filter uses both).
    pub line_heading: bool,
    /// Model perception: the estimate of offset and heading the controllers get.
    pub lane_estimator: vpd_perception::perceiver::LaneEstimator,
    /// Model perception: changes to the Kalman estimator's parameters (`--kalman`).
    #[serde(skip_serializing_if = "vpd_perception::perceiver::KalmanSettings::is_empty")]
    pub kalman: vpd_perception::perceiver::KalmanSettings,
    /// Oracle noise: standard deviations of heading (rad), offset (m) and curvature (1/m).
    pub noise_heading_rad: f64,
    pub noise_offset_m: f64,
    pub noise_curvature: f64,
    /// Laps to drive (closed loop).
    pub laps: u32,
    /// Stop after this many metres (0: the whole lap).
    pub max_distance_m: f64,
    /// Plant overrides: steering rate limit (rad/s) and actuator delay (ms); None: vpd-sim's.
    /// Default: TORCS car1-trb1's rate (360 deg/s) and vpd-sim's 6.66 ms delay (the paper's T_act).
    pub steer_rate_radps: Option<f64>,
    pub steer_delay_ms: Option<f64>,
    /// VPC's correction sign (eq. 34 as printed, or the curvature change's own sign).
    pub vpc_sign: vpd_control::params::VpcSign,
    /// Plant override: tyre-road friction coefficient. Default: TORCS car1-trb1 on asphalt.
    pub tyre_mu: Option<f64>,
    /// Plant override: the wheel angle at a full steering command (TORCS's steer lock), rad.
    /// None: vpd-sim's (pi/6, the normalisation of eq. 22, so the wheels turn by delta*).
    pub steer_lock_rad: Option<f64>,
    /// Lateral acceleration the cruise speed is held to in perceived curves, m/s^2 (0: off; see
    /// vpd_control::params::CurveSpeedParams).
    pub curve_accel_mps2: f64,
    /// BrakeCmd per m/s above a curve's limit (0: coast down to it; see
    /// vpd_control::params::CurveSpeedParams::brake_per_mps).
    pub curve_brake_per_mps: f64,
    /// How far ahead oracle perception sees the road's curvature for the curve-speed limit, m.
    /// Default: the lane fit's range (LaneParams::x_max_m, 25 m), what the camera shows a lane
    /// fit of; 0: only the curvatures at the car and at 10 m (before 2026-12-21).
    pub oracle_view_m: f64,
    /// Render camera frames even when nothing needs them (oracle perception, no recording): for
    /// measuring the renderer's share of a run.
    pub render: bool,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            mode: Mode::Closed,
            controller: vpd_control::Controller::VpcCilqr,
            track: "track-a".into(),
            speed_kmh: 76.0,
            scenario: vpd_sim::synth::Scenario::Free,
            perception: Perception::Oracle,
            latency: LatencyProfile::Paper,
            // TORCS steps the world and calls its drivers in turn: the world waits for them (see
            // crates/vpd-replay/results/latency-study.md for what the other timings do).
            timing: latency::LatencyTiming::Sync,
            seed: 0,
            log: None,
            start_ns: None,
            end_ns: None,
            model: None,
            control_hz: 150.0,
            camera_hz: 30.0,
            steering_disabled: false,
            measured_rates: false,
            line_heading: false,
            lane_estimator: Default::default(),
            kalman: Default::default(),
            // About the paper's MTUNet heading MAE (0.004-0.005 rad, Table V) and a few cm of
            // offset error from the lane fit.
            noise_heading_rad: 0.005,
            noise_offset_m: 0.03,
            noise_curvature: 0.0005,
            laps: 1,
            max_distance_m: 0.0,
            steer_rate_radps: Some(vpd_sim::plant::TORCS_MAX_STEER_RATE_RADPS),
            steer_delay_ms: None,
            steer_lock_rad: Some(vpd_sim::plant::TORCS_STEER_LOCK_RAD),
            tyre_mu: Some(vpd_sim::plant::TORCS_ASPHALT_MU),
            vpc_sign: Default::default(),
            curve_accel_mps2: vpd_control::params::CurveSpeedParams::default().max_lateral_accel_mps2,
            curve_brake_per_mps: vpd_control::params::CurveSpeedParams::default().brake_per_mps,
            oracle_view_m: vpd_perception::lanes::LaneParams::default().x_max_m,
            render: false,
        }
    }
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    Finish,
    Departure,
    Collision,
    EndOfLog,
    DistanceLimit,
}

impl std::fmt::Display for EndReason {
    /// In words, for summaries (`left the lane at 352 m`); the JSON keeps the snake_case names.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            EndReason::Finish => "finished",
            EndReason::Departure => "left the lane",
            EndReason::Collision => "collided",
            EndReason::EndOfLog => "end of log",
            EndReason::DistanceLimit => "reached the distance limit",
        })
    }
}

/// The end of a run; stored as JSON in the metadata when the file is finished.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    pub end: EndReason,
    pub frames: u64,
    pub t_s: f64,
    /// Distance driven when the run ended, m.
    pub s_m: f64,
    /// Offset at the end (at a departure: where the car left the lane), m.
    pub offset_m: f64,
}

/// The metadata a run writes before its first row.
pub fn run_metadata(config: &RunConfig, model_sha256: Option<&str>) -> BTreeMap<String, String> {
    use metrics::meta;
    let mut m = BTreeMap::new();
    m.insert(
        meta::CONFIG.into(),
        serde_json::to_string(config).expect("config serialises"),
    );
    m.insert(meta::VERSION.into(), env!("CARGO_PKG_VERSION").into());
    m.insert(meta::GIT_SHA.into(), GIT_SHA.into());
    m.insert(meta::MODEL_SHA256.into(), model_sha256.unwrap_or("").into());
    m.insert(meta::SEED.into(), config.seed.to_string());
    m
}

/// The trailer a finished run appends.
pub fn outcome_metadata(outcome: &Outcome) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert(
        metrics::meta::OUTCOME.into(),
        serde_json::to_string(outcome).expect("outcome serialises"),
    );
    m
}
