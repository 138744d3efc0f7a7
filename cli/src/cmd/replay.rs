use anyhow::Context;
use clap::Args as ClapArgs;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use vpd_replay::compare::{compare, Tolerances};
use vpd_replay::{LatencyProfile, Mode, RunConfig};

/// Settings of a closed-loop run, shared by `vpd replay --mode closed` and `vpd sweep`.
#[derive(ClapArgs, Clone)]
#[command(next_help_heading = "Run settings")]
pub struct ClosedArgs {
    /// free (lane keeping) or car-following (the paper's Fig. 14: from 1075 m on track-b behind a
    /// lead car at 63-64 km/h).
    #[arg(long, default_value = "free", value_parser = scenario_names())]
    pub scenario: vpd_sim::synth::Scenario,
    /// ONNX model for --perception model [default: $VPD_MODEL, else the shipped
    /// models/mtunet-compact.onnx].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Seed of the perception noise (oracle), the radar noise and the scene style.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Control rate, Hz (the paper's 150 Hz = 6.66 ms).
    #[arg(long, default_value_t = 150.0)]
    pub control_hz: f64,
    /// Camera (perception) rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    pub camera_hz: f64,
    /// Laps to drive.
    #[arg(long, default_value_t = 1)]
    pub laps: u32,
    /// Stop after this many metres (default: the laps; 600 m in car following).
    #[arg(long)]
    pub distance: Option<f64>,
    /// Oracle noise: standard deviation of the heading, rad.
    #[arg(long, default_value_t = 0.005)]
    pub noise_heading: f64,
    /// Oracle noise: standard deviation of the offset, m.
    #[arg(long, default_value_t = 0.03)]
    pub noise_offset: f64,
    /// Oracle noise: standard deviation of the curvatures, 1/m.
    #[arg(long, default_value_t = 0.0005)]
    pub noise_curvature: f64,
    /// Steering rate limit of the actuator, rad/s [default: 2 pi = 6.2832, TORCS car1-trb1's max
    /// steer speed of 360 deg/s].
    #[arg(long, default_value_t = vpd_sim::plant::TORCS_MAX_STEER_RATE_RADPS, hide_default_value = true)]
    pub steer_rate: f64,
    /// Steering actuator delay, ms (default vpd-sim's 6.66 ms, the paper's T_act).
    #[arg(long)]
    pub steer_delay: Option<f64>,
    /// Wheel angle at a full steering command, rad [default: 0.3665, TORCS car1-trb1's steer lock
    /// of 21 deg]; pi/6 = 0.5236 turns the wheels by eq. 22's delta* exactly.
    #[arg(long, default_value_t = vpd_sim::plant::TORCS_STEER_LOCK_RAD, hide_default_value = true)]
    pub steer_lock: f64,
    /// Tyre-road friction coefficient (default: TORCS car1-trb1 on asphalt, its tyres' 1.6 times
    /// the surface's 1.2).
    #[arg(long, default_value_t = vpd_sim::plant::TORCS_ASPHALT_MU)]
    pub tyre_mu: f64,
    /// Where the latency's delays sit: physical (a frame's estimate waits for perception and the
    /// lane fit, a command for its solve), chain (the whole chain delays the command, the
    /// controllers see the latest frame at once) or sync (the world waits: no compute delay).
    #[arg(long, default_value = "sync")]
    pub timing: vpd_replay::latency::LatencyTiming,
    /// VPC's correction sign: as-printed (eq. 34: |Δδ| by the command's sign) or curvature
    /// (Δδ's own sign: less steering where the road straightens).
    #[arg(long, default_value = "as-printed")]
    pub vpc_sign: vpd_control::params::VpcSign,
    /// Curve-speed limit: in a perceived curve of curvature kappa the cruise speed is held to
    /// sqrt(A / |kappa|), A in m/s^2 (0: off, one speed throughout as in the paper's laps). The
    /// default is 0.75 of TORCS's grip (above it the tyres saturate); it slows Track A's
    /// curviest part at 76 and 80 km/h a little, never Track B at 50 and 60 km/h.
    #[arg(long, value_name = "A", default_value_t = vpd_control::params::CurveSpeedParams::default().max_lateral_accel_mps2)]
    pub curve_accel: f64,
    /// Curve brake: BrakeCmd per m/s of speed above a curve's limit (full brake, about 8 m/s^2,
    /// at 2 m/s over by default; 0: coast down to the limit, as before 2026-12-22). Acts only
    /// above a perceived curve's limit (--curve-accel), never for a lead or on a straight.
    #[arg(long, value_name = "GAIN", default_value_t = vpd_control::params::CurveSpeedParams::default().brake_per_mps)]
    pub curve_brake: f64,
    /// Oracle perception: how far ahead the curve-speed limit sees the road's curvature, m (the
    /// default is the lane fit's range; 0: only at the car and 10 m ahead).
    #[arg(long, value_name = "M", default_value_t = vpd_perception::lanes::LaneParams::default().x_max_m)]
    pub oracle_view: f64,
    /// Hold the steering at 0 (checks lane-departure detection).
    #[arg(long, hide = true)]
    pub disable_steering: bool,
    /// Give the lateral controller measured offset and heading rates (v sin(heading) and the
    /// IMU's yaw rate minus v*curvature) instead of the paper's zero-rate assumption.
    #[arg(long)]
    pub measured_rates: bool,
    /// Model perception: give the controllers the heading of the fitted lane lines (when two were
    /// found) instead of the pose head's.
    #[arg(long)]
    pub line_heading: bool,
    /// Model perception: the offset and heading the controllers get. kalman: a Kalman filter over
    /// the frame's lane fit and pose head with the ego's speed and yaw rate (no lag, less noise);
    /// paper: the pose head's heading and the 8-frame average offset (section II-C).
    #[arg(long, default_value = "kalman", value_parser = parse_estimator)]
    pub lane_estimator: vpd_perception::perceiver::LaneEstimator,
    /// Model perception: change Kalman estimator parameters, KEY=VALUE,... (KalmanParams' fields,
    /// e.g. curvature_preview=false,single_line=false,r_offset=0.2), over the model's or the
    /// defaults
    #[arg(long, value_name = "KEY=VALUE,...", default_value = "")]
    pub kalman: vpd_perception::perceiver::KalmanSettings,
}

pub fn parse_estimator(s: &str) -> Result<vpd_perception::perceiver::LaneEstimator, String> {
    s.parse()
}

impl ClosedArgs {
    pub fn base_config(&self) -> RunConfig {
        let distance = self
            .distance
            .unwrap_or(if self.scenario == vpd_sim::synth::Scenario::CarFollowing {
                600.0
            } else {
                0.0
            });
        RunConfig {
            mode: Mode::Closed,
            scenario: self.scenario,
            seed: self.seed,
            model: self.model.as_ref().map(|p| p.display().to_string()),
            control_hz: self.control_hz,
            camera_hz: self.camera_hz,
            laps: self.laps,
            max_distance_m: distance,
            noise_heading_rad: self.noise_heading,
            noise_offset_m: self.noise_offset,
            noise_curvature: self.noise_curvature,
            steering_disabled: self.disable_steering,
            measured_rates: self.measured_rates,
            line_heading: self.line_heading,
            lane_estimator: self.lane_estimator,
            kalman: self.kalman.clone(),
            steer_rate_radps: Some(self.steer_rate),
            steer_delay_ms: self.steer_delay,
            steer_lock_rad: Some(self.steer_lock),
            tyre_mu: Some(self.tyre_mu),
            vpc_sign: self.vpc_sign,
            curve_accel_mps2: self.curve_accel,
            curve_brake_per_mps: self.curve_brake,
            oracle_view_m: self.oracle_view,
            timing: self.timing,
            ..Default::default()
        }
    }
}

/// Replay a log through the controllers (open loop) or drive the synthetic world with them
/// (closed loop), writing one Parquet row per frame (schema: crates/vpd-replay/SCHEMA.md).
///
/// Open loop: the frames are the log's /perception/lanes messages (else /ground_truth/state),
/// with /ego/state, /radar/front and /control/command looked up by name at each frame.
/// --start/--end replay only the frames in that log-time range. There is no --topic: the topics
/// read are fixed by their meaning (to replay a log without one, say its /perception/lanes so
/// that the ground truth drives, copy it without that topic first: `vpd filter LOG -o OUT -x
/// /perception/lanes`).
#[derive(ClapArgs)]
pub struct Args {
    /// The log to replay (open loop).
    pub log: Option<PathBuf>,
    /// Output metrics file (Parquet; never the log or the --against reference).
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
    /// Overwrite an existing output (-o, --record).
    #[arg(long)]
    pub force: bool,
    /// open: the recorded stream drives the controllers; closed: the synthetic world does.
    #[arg(long, default_value = "open", value_parser = ["open", "closed"])]
    pub mode: String,
    /// The controllers: vpc-cilqr and cilqr steer by the lateral CILQR with and without VPC,
    /// vpc-sqp and sqp by the SQP baselines, stanley by the Stanley law; the SQP pairs follow a
    /// lead car by the longitudinal SQP, the others by the longitudinal CILQR.
    #[arg(long, default_value = "vpc-cilqr", value_parser = controller_names())]
    pub controller: vpd_control::Controller,
    /// Track (closed loop): track-a, track-b, torcs:PATH or random:SEED[:MAX_CURVATURE[:arcs]] (arcs: corners without transitions, as TORCS builds them)
    #[arg(long, default_value = "track-a")]
    pub track: String,
    /// Cruise speed, km/h (open loop: default the log's first ego speed; closed loop: 76).
    #[arg(long)]
    pub speed: Option<f64>,
    /// Perception (closed loop): model (render, MTUNet, lane fit), oracle (ground truth plus
    /// seeded noise; nothing rendered) or mask (render, the frame's ground-truth lane mask through
    /// the same lane fit and estimator: a perfect segmentation).
    #[arg(long, default_value = "oracle", value_parser = perception_names())]
    pub perception: vpd_replay::Perception,
    /// Delay from camera frame to actuator: measured, paper (Table IX) or fixed:MS.
    #[arg(long, default_value = "paper")]
    pub latency: String,
    /// Also write the run as MCAP (camera, perception, commands, ground truth, radar) for
    /// Foxglove (closed loop).
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Compare with a reference run frame by frame; exit 3 when a column drifts.
    #[arg(long, value_name = "FILE")]
    pub against: Option<PathBuf>,
    /// Tolerance of one column for --against, COLUMN=ABS (repeatable).
    #[arg(long = "tol", value_name = "COLUMN=ABS")]
    pub tolerances: Vec<String>,
    /// Default absolute tolerance for --against.
    #[arg(long, default_value_t = 1e-6)]
    pub tol_default: f64,
    /// Print the run's summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Open loop: the frames replayed.
    #[command(flatten)]
    pub range: crate::cmd::select::RangeArgs,
    // Last: clap's help headings carry on past a flattened struct's.
    #[command(flatten)]
    pub closed: ClosedArgs,
}

/// `--controller`'s values: the names of [`vpd_control::Controller`].
pub fn controller_names() -> impl clap::builder::TypedValueParser<Value = vpd_control::Controller> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(vpd_control::controller::CONTROLLER_NAMES)
        .try_map(|s| s.parse::<vpd_control::Controller>())
}

/// `--scenario`'s values.
pub fn scenario_names() -> impl clap::builder::TypedValueParser<Value = vpd_sim::synth::Scenario> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(["free", "car-following"])
        .try_map(|s| s.parse::<vpd_sim::synth::Scenario>())
}

/// `--perception`'s values in closed loop (`log` is the open loop's own).
pub fn perception_names() -> impl clap::builder::TypedValueParser<Value = vpd_replay::Perception> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(["model", "oracle", "mask"])
        .try_map(|s| s.parse::<vpd_replay::Perception>())
}

/// The files closed-loop runs read: the model (when given, or when the perception is the model),
/// TORCS tracks.
pub fn run_inputs<'a>(
    closed: &ClosedArgs,
    tracks: impl IntoIterator<Item = &'a String>,
    model_perception: bool,
) -> Vec<PathBuf> {
    let mut v = Vec::new();
    match &closed.model {
        Some(m) => v.push(m.clone()),
        None if model_perception => v.extend(crate::paths::model(None).ok()),
        None => {}
    }
    v.extend(
        tracks
            .into_iter()
            .filter_map(|t| crate::outputs::track_file(t))
            .map(Path::to_path_buf),
    );
    v
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let latency: LatencyProfile = a.latency.parse()?;
    let mut tol = Tolerances {
        default_abs: a.tol_default,
        ..Default::default()
    };
    for t in &a.tolerances {
        tol.set(t).map_err(anyhow::Error::msg)?;
    }
    let mut inputs = a.against.clone().into_iter().collect::<Vec<_>>();
    // Flags that do not fit the mode are usage errors (exit 2), checked before anything runs.
    if a.mode == "open" {
        let Some(log) = a.log.as_ref() else {
            return Err(crate::outputs::usage(
                "--mode open needs a LOG.mcap (or --mode closed to drive the synthetic world)",
            ));
        };
        if a.record.is_some() {
            return Err(crate::outputs::usage(
                "--record is for closed loop (an open-loop run replays a log that exists)",
            ));
        }
        inputs.push(log.clone());
    } else {
        if a.log.is_some() {
            return Err(crate::outputs::usage(
                "--mode closed drives the synthetic world: give --track, not a log",
            ));
        }
        if a.range.is_set() {
            return Err(crate::outputs::usage(
                "--start/--end choose the frames of an open-loop replay; a closed-loop run has no log (--distance and --laps bound it)",
            ));
        }
        inputs.extend(run_inputs(
            &a.closed,
            [&a.track],
            a.perception == vpd_replay::Perception::Model,
        ));
    }
    let inputs: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
    crate::outputs::file(&a.output, &inputs, a.force)?;
    if let Some(r) = &a.record {
        crate::outputs::file(r, &inputs, a.force)?;
        crate::outputs::distinct(&[&a.output, r])?;
    }
    let pb = crate::progress::bar(1000, "replay");
    let summary = if a.mode == "open" {
        let log = a.log.as_ref().context("--mode open needs a LOG.mcap")?;
        let (start_ns, end_ns) = a.range.resolve(log)?;
        let cfg = RunConfig {
            mode: Mode::Open,
            controller: a.controller,
            track: String::new(),
            speed_kmh: a.speed.unwrap_or(0.0),
            perception: vpd_replay::Perception::Log,
            latency,
            log: Some(log.display().to_string()),
            start_ns,
            end_ns,
            seed: a.closed.seed,
            ..Default::default()
        };
        let st = vpd_replay::open::run(&cfg, &a.output, |f| pb.set_position((f * 1000.0) as u64))?;
        pb.finish_and_clear();
        if !a.json {
            eprintln!(
                "replayed {} frames of {} ({} perception) through {}: {}{}",
                st.outcome.frames,
                log.display(),
                st.perception_source,
                a.controller,
                a.output.display(),
                st.steer_diff_mae
                    .map(|d| format!("; steer MAE vs recorded {d:.4}"))
                    .unwrap_or_default()
            );
        }
        if st.non_finite_inputs > 0 || st.non_finite_commands > 0 {
            eprintln!(
                "warning: {} frames had a non-finite estimate, ego state or radar target and {} a non-finite command: the last finite values were used (perception_valid is false on those estimates; counts in the Parquet metadata {} and {})",
                st.non_finite_inputs,
                st.non_finite_commands,
                vpd_replay::metrics::meta::NON_FINITE_INPUTS,
                vpd_replay::metrics::meta::NON_FINITE_COMMANDS
            );
        }
        serde_json::to_value(&st)?
    } else {
        let mut cfg = a.closed.base_config();
        cfg.controller = a.controller;
        cfg.track = a.track.clone();
        cfg.speed_kmh = a.speed.unwrap_or(76.0);
        cfg.perception = a.perception;
        cfg.latency = latency;
        let model = crate::cmd::replay::model_perception(&cfg)?;
        let record = match &a.record {
            Some(p) => Some(vpd_replay::closed::Recorder::create(p)?),
            None => None,
        };
        let st = vpd_replay::closed::run(&cfg, &a.output, model, record, |f| {
            pb.set_position((f * 1000.0) as u64)
        })?;
        pb.finish_and_clear();
        if !a.json {
            let o = &st.outcome;
            eprintln!(
                "{} on {} at {} km/h: {} at {:.0} m after {:.1} s ({} ticks, {:.0}x real time): {}",
                cfg.controller,
                cfg.track,
                cfg.speed_kmh,
                o.end,
                o.s_m,
                o.t_s,
                o.frames,
                st.real_time_factor,
                a.output.display()
            );
        }
        if st.non_finite_frames > 0 {
            eprintln!(
                "warning: {} of {} camera frames had non-finite model outputs; the lane fit and the estimator left them out (perception_valid is false there; the count is in the Parquet metadata {})",
                st.non_finite_frames,
                st.camera_frames,
                vpd_replay::metrics::meta::NON_FINITE_INPUTS
            );
        }
        serde_json::to_value(&st)?
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    if let Some(reference) = &a.against {
        let run = vpd_replay::metrics::read_metrics(&a.output)?;
        let refr = vpd_replay::metrics::read_metrics(reference)?;
        if latency == LatencyProfile::Measured {
            eprintln!("warning: --latency measured is not deterministic; expect drift against any reference");
        }
        let c = compare(&run.rows, &refr.rows, &tol);
        eprint!("{}", c.to_text());
        if !c.passed() {
            return Ok(ExitCode::from(3));
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The frame perception of a configuration: the model, or the ground-truth masks (None for
/// oracle).
pub fn model_perception(
    cfg: &RunConfig,
) -> anyhow::Result<Option<Box<dyn vpd_replay::closed::FramePerception>>> {
    use vpd_replay::model::ModelPerception;
    let camera = || vpd_replay::closed::world_for(cfg).map(|w| w.camera);
    let mut m = match cfg.perception {
        vpd_replay::Perception::Model => {
            let path = crate::paths::model(cfg.model.as_deref().map(std::path::Path::new))?;
            ModelPerception::load(&path, &camera()?, cfg.lane_estimator, &cfg.kalman)?
        }
        vpd_replay::Perception::Mask => {
            ModelPerception::ground_truth_mask(&camera()?, cfg.lane_estimator, &cfg.kalman)?
        }
        _ => return Ok(None),
    };
    m.line_heading = cfg.line_heading;
    Ok(Some(Box::new(m)))
}
