//! The closed-loop engine: the synthetic world drives the car.
//!
//! Each control tick (150 Hz, the paper's 6.66 ms) the controllers see the latest perception
//! estimate, the ego state and the latest radar target; their commands enter the latency model's
//! delay queues and reach the actuator when due (the plant adds its own steering delay and rate
//! limit). At each camera frame the estimate is renewed: from the model on a frame rendered from
//! the car's true pose, or (oracle) from the ground truth plus seeded Gaussian noise, in which case
//! nothing is rendered unless the run is recorded. The run ends at the finish line, at a lane
//! departure (|offset| > 2 m, the row says where) or at a collision with the lead car.
//!
//! The tick allocates nothing of its own: the delay queues, the frame and the metrics buffer are
//! allocated once (a row group is built every 4096 ticks). What allocates is outside the loop's
//! control: a radar scan (20 Hz, vpd-sim's message), the SQP baselines' QP workspace, and
//! `--record`'s messages.
//!
//! Everything is seeded: the same configuration gives the same rows, timing columns aside (and
//! with `--latency measured`, whose delays are this machine's compute times).

use crate::latency::{ms_to_ns, DelayQueue, LatencyModel, LatencyProfile, StepTimes};
use crate::metrics::{MetricsWriter, TruthAt};
use crate::{outcome_metadata, run_metadata, EndReason, Error, FrameRow, Outcome, Result, RunConfig};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use vpd_control::controller::{ControlInput, LateralController, LeadObservation, LongitudinalController};
use vpd_control::params::ControlParams;
use vpd_perception::perceiver::EgoMotion;
use vpd_sim::render::Frame;
use vpd_sim::rng::Rng;
use vpd_sim::synth::SynthConfig;
use vpd_sim::CameraMsgs;
use vpd_sim::{ActuatorCommand, Track, World};

/// One perception estimate of the ego lane.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Estimate {
    pub valid: bool,
    pub heading_rad: f64,
    pub offset_m: f64,
    pub curvature_0: f64,
    pub curvature_10: f64,
    /// The sharpest curvature within the view ahead, for the curve-speed limit (NaN: none
    /// beyond the two above; see `ControlInput::curvature_ahead`).
    pub curvature_ahead: f64,
    pub inference_ms: f64,
    pub postprocess_ms: f64,
    /// The model's outputs for this frame held a non-finite value (the lane fit and the
    /// estimator leave it out; the run counts such frames).
    pub non_finite: bool,
}

/// Perception from camera frames (the model). Oracle perception needs no frame and is built in.
pub trait FramePerception: Send {
    /// The estimate of one rendered frame taken at `t_ns`, with the ego's motion then (what the
    /// car's /ego/state would say: the plant's speed, yaw rate and lateral speed).
    fn perceive(
        &mut self,
        frame: &Frame,
        t_ns: u64,
        ego: &EgoMotion,
    ) -> std::result::Result<Estimate, String>;
    /// sha256 of the model, for the metadata.
    fn model_sha256(&self) -> Option<String>;
    /// The `/perception/lanes` message of the last perceived frame for `--record`, as `vpd
    /// infer` writes it (the frame's own fit beside the estimate). Asked once per frame, in order.
    fn lane_message(&mut self, t_ns: u64) -> Option<vpd_msgs::vpd::LaneEstimate>;
}

/// Ground truth plus seeded white Gaussian noise, one draw per camera frame.
#[derive(Debug, Clone)]
pub struct Oracle {
    rng: Rng,
    sigma_heading: f64,
    sigma_offset: f64,
    sigma_curvature: f64,
    view_m: f64,
}

impl Oracle {
    pub fn new(cfg: &RunConfig) -> Self {
        // A stream of its own, so the radar's draws do not shift the perception noise.
        Oracle {
            rng: Rng::new(vpd_sim::rng::mix(cfg.seed ^ 0x0AC1_E000)),
            sigma_heading: cfg.noise_heading_rad,
            sigma_offset: cfg.noise_offset_m,
            sigma_curvature: cfg.noise_curvature,
            view_m: cfg.oracle_view_m,
        }
    }

    /// Ground truth with noise; the curvature ahead is the track's sharpest within `view_m`
    /// (noise-free: one more draw would shift every later frame's noise).
    pub fn estimate(&mut self, gt: &vpd_sim::GroundTruthState, track: &Track) -> Estimate {
        Estimate {
            valid: true,
            heading_rad: gt.heading + self.sigma_heading * self.rng.normal(),
            offset_m: gt.offset + self.sigma_offset * self.rng.normal(),
            curvature_0: gt.curvature_0 + self.sigma_curvature * self.rng.normal(),
            curvature_10: gt.curvature_10 + self.sigma_curvature * self.rng.normal(),
            curvature_ahead: if self.view_m > 0.0 {
                track.sharpest_curvature(gt.s, self.view_m)
            } else {
                f64::NAN
            },
            inference_ms: 0.0,
            postprocess_ms: 0.0,
            non_finite: false,
        }
    }
}

/// Where the wall time of a run went, seconds.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct TimeSplit {
    pub render_s: f64,
    pub inference_s: f64,
    pub postprocess_s: f64,
    /// Oracle perception (ground truth and noise).
    pub oracle_s: f64,
    pub control_s: f64,
    /// Plant integration, ground truth and radar.
    pub world_s: f64,
    pub metrics_s: f64,
    pub record_s: f64,
    pub total_s: f64,
}

/// What a closed-loop run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ClosedLoopStats {
    pub outcome: Outcome,
    pub frames_rendered: u64,
    pub camera_frames: u64,
    /// Camera frames whose model outputs held a non-finite value (metadata
    /// `vpd.non_finite_inputs`): left out by the lane fit and the estimator, so the
    /// controllers never see them.
    pub non_finite_frames: u64,
    pub split: TimeSplit,
    /// Simulated seconds per wall-clock second.
    pub real_time_factor: f64,
    pub output: PathBuf,
}

/// The world a configuration starts from (the synth scenarios: car following starts at 1075 m
/// on track B with a lead car at 63.5 km/h, as the paper's Fig. 14).
pub fn world_for(cfg: &RunConfig) -> Result<World> {
    let track = Track::parse(&cfg.track).map_err(|e| Error::Config(format!("--track {}: {e}", cfg.track)))?;
    let mut sc = SynthConfig::new(Arc::new(track));
    sc.scenario = cfg.scenario;
    sc.speed_kmh = cfg.speed_kmh;
    sc.seed = cfg.seed;
    let mut wc = sc.world_config();
    if let Some(r) = cfg.steer_rate_radps {
        wc.plant.max_steer_rate = r;
    }
    if let Some(d) = cfg.steer_delay_ms {
        wc.plant.steer_delay = d * 1e-3;
    }
    if let Some(l) = cfg.steer_lock_rad {
        wc.plant.max_steer = l;
    }
    if let Some(mu) = cfg.tyre_mu {
        wc.plant.mu = mu;
    }
    Ok(World::new(sc.track.clone(), &wc))
}

/// The ego motion the perceiver predicts with: the plant's, as /ego/state records it.
fn ego_motion(world: &World, t_ns: u64) -> EgoMotion {
    EgoMotion::from(&world.ego_state(t_ns))
}

fn check(cfg: &RunConfig) -> Result<()> {
    if !(cfg.speed_kmh > 0.0 && cfg.speed_kmh <= 250.0) {
        return Err(Error::Config(format!(
            "--speed: expected 0 < km/h <= 250, got {}",
            cfg.speed_kmh
        )));
    }
    if !(cfg.control_hz >= 10.0 && cfg.control_hz <= 2000.0) {
        return Err(Error::Config(format!(
            "--control-hz: expected 10..2000, got {}",
            cfg.control_hz
        )));
    }
    if !(cfg.camera_hz >= 1.0 && cfg.camera_hz <= cfg.control_hz) {
        return Err(Error::Config(format!(
            "--camera-hz: expected 1..control rate ({}), got {}",
            cfg.control_hz, cfg.camera_hz
        )));
    }
    if cfg.steer_rate_radps.is_some_and(|r| r.is_nan() || r <= 0.0)
        || cfg.steer_delay_ms.is_some_and(|d| d.is_nan() || d < 0.0)
        || cfg.steer_lock_rad.is_some_and(|l| !(l > 0.0 && l < 1.5))
        || cfg.tyre_mu.is_some_and(|m| !(m > 0.0 && m <= 5.0))
    {
        return Err(Error::Config(
            "--steer-rate must be > 0 rad/s, --steer-delay >= 0 ms, --steer-lock in (0, 1.5) rad and --tyre-mu in (0, 5]"
                .into(),
        ));
    }
    if !(cfg.curve_accel_mps2.is_finite() && cfg.curve_accel_mps2 >= 0.0) {
        return Err(Error::Config(format!(
            "--curve-accel: expected a lateral acceleration >= 0 m/s^2 (0: off), got {}",
            cfg.curve_accel_mps2
        )));
    }
    if !(cfg.curve_brake_per_mps.is_finite() && cfg.curve_brake_per_mps >= 0.0) {
        return Err(Error::Config(format!(
            "--curve-brake: expected a brake command per m/s >= 0 (0: coast), got {}",
            cfg.curve_brake_per_mps
        )));
    }
    if !(cfg.oracle_view_m.is_finite() && cfg.oracle_view_m >= 0.0) {
        return Err(Error::Config(format!(
            "--oracle-view: expected a distance >= 0 m (0: no view beyond 10 m), got {}",
            cfg.oracle_view_m
        )));
    }
    if cfg.laps == 0 {
        return Err(Error::Config("--laps: expected at least 1".into()));
    }
    Ok(())
}

/// What watches a closed-loop run: told of each camera frame, radar scan and finished tick, in
/// order, by [`ClosedLoop::tick`]. The metrics table ([`MetricsWriter`]) and `--record`'s log
/// ([`Recorder`]) are observers; the loop itself neither writes nor knows what is written.
pub trait Observer {
    /// Whether camera frames must be rendered for this observer even when the perception needs
    /// none (oracle perception).
    fn wants_frames(&self) -> bool {
        false
    }
    /// A camera frame and the estimate perceived from it; `lanes` is the frame perception's own
    /// `/perception/lanes` message when [`Observer::wants_frames`] asked for frames.
    fn camera_frame(&mut self, _e: &FrameEvent) -> Result<()> {
        Ok(())
    }
    fn radar_scan(&mut self, _t_ns: u64, _scan: &vpd_msgs::vpd::RadarScan) -> Result<()> {
        Ok(())
    }
    /// A control tick, its metrics row complete.
    fn tick(&mut self, _e: &TickEvent) -> Result<()> {
        Ok(())
    }
}

/// A perceived camera frame (see [`Observer::camera_frame`]).
pub struct FrameEvent<'a> {
    pub t_ns: u64,
    pub world: &'a World,
    pub frame: &'a Frame,
    pub estimate: &'a Estimate,
    pub lanes: Option<vpd_msgs::vpd::LaneEstimate>,
}

/// A finished control tick (see [`Observer::tick`]).
pub struct TickEvent<'a> {
    pub t_ns: u64,
    pub world: &'a World,
    pub row: &'a FrameRow,
    pub lateral: &'a vpd_control::controller::LateralCommand,
    pub longitudinal: &'a vpd_control::controller::LongitudinalCommand,
    pub controller: vpd_control::Controller,
}

impl Observer for MetricsWriter {
    fn tick(&mut self, e: &TickEvent) -> Result<()> {
        self.push(e.row)
    }
}

impl<O: Observer> Observer for Option<O> {
    fn wants_frames(&self) -> bool {
        self.as_ref().is_some_and(|o| o.wants_frames())
    }
    fn camera_frame(&mut self, e: &FrameEvent) -> Result<()> {
        self.as_mut().map_or(Ok(()), |o| o.camera_frame(e))
    }
    fn radar_scan(&mut self, t_ns: u64, scan: &vpd_msgs::vpd::RadarScan) -> Result<()> {
        self.as_mut().map_or(Ok(()), |o| o.radar_scan(t_ns, scan))
    }
    fn tick(&mut self, e: &TickEvent) -> Result<()> {
        self.as_mut().map_or(Ok(()), |o| o.tick(e))
    }
}

impl<A: Observer, B: Observer> Observer for (A, B) {
    fn wants_frames(&self) -> bool {
        self.0.wants_frames() || self.1.wants_frames()
    }
    fn camera_frame(&mut self, e: &FrameEvent) -> Result<()> {
        self.0.camera_frame(e)?;
        self.1.camera_frame(e)
    }
    fn radar_scan(&mut self, t_ns: u64, scan: &vpd_msgs::vpd::RadarScan) -> Result<()> {
        self.0.radar_scan(t_ns, scan)?;
        self.1.radar_scan(t_ns, scan)
    }
    fn tick(&mut self, e: &TickEvent) -> Result<()> {
        self.0.tick(e)?;
        self.1.tick(e)
    }
}

/// An observer and the wall time spent in it, s (the run's time split).
struct Timed<O> {
    inner: O,
    secs: f64,
}

impl<O: Observer> Timed<O> {
    fn new(inner: O) -> Self {
        Timed { inner, secs: 0.0 }
    }
    fn timed(&mut self, f: impl FnOnce(&mut O) -> Result<()>) -> Result<()> {
        let t = Instant::now();
        let r = f(&mut self.inner);
        self.secs += t.elapsed().as_secs_f64();
        r
    }
}

impl<O: Observer> Observer for Timed<O> {
    fn wants_frames(&self) -> bool {
        self.inner.wants_frames()
    }
    fn camera_frame(&mut self, e: &FrameEvent) -> Result<()> {
        self.timed(|o| o.camera_frame(e))
    }
    fn radar_scan(&mut self, t_ns: u64, scan: &vpd_msgs::vpd::RadarScan) -> Result<()> {
        self.timed(|o| o.radar_scan(t_ns, scan))
    }
    fn tick(&mut self, e: &TickEvent) -> Result<()> {
        self.timed(|o| o.tick(e))
    }
}

/// Optional MCAP recording of the run.
pub struct Recorder {
    pub writer: vpd_log::LogWriter,
    jpeg: Vec<u8>,
}

impl Recorder {
    pub fn create(path: &Path) -> Result<Self> {
        Ok(Recorder {
            writer: vpd_log::LogWriter::create(path)?,
            jpeg: Vec::new(),
        })
    }
}

impl Observer for Recorder {
    fn wants_frames(&self) -> bool {
        true
    }
    fn camera_frame(&mut self, e: &FrameEvent) -> Result<()> {
        record_frame(self, e.world, e.frame, e.estimate, e.lanes.as_ref(), e.t_ns)
    }
    fn radar_scan(&mut self, t_ns: u64, scan: &vpd_msgs::vpd::RadarScan) -> Result<()> {
        Ok(self.writer.write(vpd_msgs::topics::RADAR_FRONT, t_ns, scan)?)
    }
    fn tick(&mut self, e: &TickEvent) -> Result<()> {
        record_tick(self, e.world, e.lateral, e.longitudinal, e.controller, e.t_ns)
    }
}

/// One closed-loop run, a control tick at a time: [`ClosedLoop::tick`] perceives (at camera
/// frames), controls, builds the tick's metrics row and steps the world; [`run`] drives it to
/// the end and writes the rows. Everything a tick needs lives here, allocated once.
pub struct ClosedLoop {
    cfg: RunConfig,
    world: World,
    model: Option<Box<dyn FramePerception>>,
    lat: Box<dyn LateralController>,
    lon: Box<dyn LongitudinalController>,
    latency: LatencyModel,
    dt_ns: u64,
    dt: f64,
    cam_ns: u64,
    radar_ns: u64,
    lat_q: DelayQueue<f64>,
    lon_q: DelayQueue<(f64, f64)>,
    /// Estimates on their way from the camera to the controllers (physical timing).
    est_q: DelayQueue<Estimate>,
    oracle: Oracle,
    radar_rng: Rng,
    render_needed: bool,
    frame: Frame,
    /// Cruise speed, m/s.
    target: f64,
    est: Estimate,
    lead: Option<LeadObservation>,
    lead_seen_ns: u64,
    act: ActuatorCommand,
    applied: (f64, f64, f64),
    split: TimeSplit,
    camera_frames: u64,
    rendered: u64,
    /// Camera frames whose model outputs held a non-finite value.
    non_finite_frames: u64,
    last_times: StepTimes,
    k: u64,
    next_cam_ns: u64,
    next_radar_ns: u64,
    start_s: f64,
    goal_m: f64,
}

/// What one tick did: its metrics row, how far the car has come, and whether the run ended.
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    pub row: FrameRow,
    /// Metres driven from the start, before this tick's step.
    pub travelled_m: f64,
    /// Set on the run's last tick (the world is then not stepped).
    pub end: Option<EndReason>,
}

impl ClosedLoop {
    /// The run's world, controllers and queues, checked: `model` is the frame perception of
    /// `--perception model`.
    pub fn new(cfg: &RunConfig, model: Option<Box<dyn FramePerception>>) -> Result<Self> {
        check(cfg)?;
        if matches!(cfg.perception, crate::Perception::Model | crate::Perception::Mask) && model.is_none() {
            return Err(Error::Config(format!(
                "--perception {} needs its frame perception",
                cfg.perception
            )));
        }
        let world = world_for(cfg)?;
        let track_len = world.track.length();
        let start_s = world.s();
        let goal_m = if cfg.max_distance_m > 0.0 {
            cfg.max_distance_m
        } else {
            track_len * cfg.laps as f64
        };
        let mut params = ControlParams::default();
        params.vpc.sign = cfg.vpc_sign;
        params.curve_speed.max_lateral_accel_mps2 = cfg.curve_accel_mps2;
        params.curve_speed.brake_per_mps = cfg.curve_brake_per_mps;
        let (lat, lon) = cfg.controller.pair(&params);
        let dt_ns = (1e9 / cfg.control_hz).round() as u64;
        // Room for a second of commands in flight: far more than any latency profile asks.
        let cap = (cfg.control_hz as usize).max(16);
        // Observers that want frames (a recording) have them rendered too: the renderer sizes
        // the frame at its first render.
        let render_needed = model.is_some() || cfg.render;
        let frame = if render_needed {
            Frame::new(world.camera.intrinsics.width, world.camera.intrinsics.height)
        } else {
            Frame::default()
        };
        Ok(ClosedLoop {
            latency: LatencyModel::new(cfg.latency, cfg.controller),
            dt_ns,
            dt: dt_ns as f64 * 1e-9,
            cam_ns: (1e9 / cfg.camera_hz).round() as u64,
            radar_ns: (1e9 / world.radar.rate_hz.max(1.0)).round() as u64,
            lat_q: DelayQueue::with_capacity(cap),
            lon_q: DelayQueue::with_capacity(cap),
            est_q: DelayQueue::with_capacity(cap),
            oracle: Oracle::new(cfg),
            radar_rng: Rng::new(vpd_sim::rng::mix(cfg.seed ^ 0x00AD_A000)),
            render_needed,
            frame,
            target: cfg.speed_kmh / 3.6,
            est: Estimate::default(),
            lead: None,
            lead_seen_ns: 0,
            act: ActuatorCommand::default(),
            applied: (0.0, 0.0, 0.0),
            split: TimeSplit::default(),
            camera_frames: 0,
            rendered: 0,
            non_finite_frames: 0,
            last_times: StepTimes::default(),
            k: 0,
            next_cam_ns: 0,
            next_radar_ns: 0,
            start_s,
            goal_m,
            cfg: cfg.clone(),
            world,
            model,
            lat,
            lon,
        })
    }

    /// One control tick, told to `obs` as it happens; the world is stepped unless the run ended
    /// here.
    pub fn tick(&mut self, obs: &mut impl Observer) -> Result<Tick> {
        let t_ns = self.k * self.dt_ns;
        let t0 = Instant::now();
        let gt = self.world.ground_truth();
        let travelled = self.world.s() - self.start_s;
        // Time in the observers between t0 and t1, not the world's.
        let mut observed_s = 0.0;
        let mut row = FrameRow {
            frame: self.k,
            t_s: t_ns as f64 * 1e-9,
            log_time_ns: t_ns,
            s_m: self.world.s(),
            ..Default::default()
        };

        // Perception at camera frames.
        if t_ns >= self.next_cam_ns {
            self.next_cam_ns += self.cam_ns;
            self.camera_frames += 1;
            row.new_frame = true;
            if self.render_needed || obs.wants_frames() {
                let tr = Instant::now();
                self.world.render(&mut self.frame);
                self.rendered += 1;
                row.render_time_ms = tr.elapsed().as_secs_f64() * 1e3;
                self.split.render_s += row.render_time_ms * 1e-3;
            }
            let tp = Instant::now();
            let new = match self.model.as_mut() {
                Some(m) => m
                    .perceive(&self.frame, t_ns, &ego_motion(&self.world, t_ns))
                    .map_err(|e| {
                        Error::Config(format!(
                            "perception at frame {} (t = {:.3} s): {e}",
                            self.camera_frames, row.t_s
                        ))
                    })?,
                None => self.oracle.estimate(&gt, &self.world.track),
            };
            let p_ms = tp.elapsed().as_secs_f64() * 1e3;
            self.non_finite_frames += new.non_finite as u64;
            if self.model.is_some() {
                self.split.inference_s += new.inference_ms * 1e-3;
                self.split.postprocess_s += new.postprocess_ms * 1e-3;
            } else {
                self.split.oracle_s += p_ms * 1e-3;
            }
            row.inference_ms = new.inference_ms;
            row.postprocess_ms = new.postprocess_ms;
            row.perception_time_ms = p_ms;
            self.last_times.perception_ms = if self.model.is_some() {
                new.inference_ms
            } else {
                p_ms
            };
            self.last_times.vpc_ms = new.postprocess_ms;
            let est_ms = self.latency.delays(&self.last_times, self.cfg.timing).estimate_ms;
            self.est_q.push(t_ns + ms_to_ns(est_ms), new);
            let to = Instant::now();
            let lanes = if obs.wants_frames() {
                self.model.as_mut().and_then(|m| m.lane_message(t_ns))
            } else {
                None
            };
            obs.camera_frame(&FrameEvent {
                t_ns,
                world: &self.world,
                frame: &self.frame,
                estimate: &new,
                lanes,
            })?;
            observed_s += to.elapsed().as_secs_f64();
        }
        // Radar at its own rate; a target unseen for half a second is gone.
        if t_ns >= self.next_radar_ns {
            self.next_radar_ns += self.radar_ns;
            let scan = self.world.radar_scan(&mut self.radar_rng, t_ns);
            if let Some(tgt) = scan.targets.iter().min_by(|a, b| a.range_m.total_cmp(&b.range_m)) {
                self.lead = Some(LeadObservation {
                    gap_m: tgt.range_m,
                    speed_mps: gt.speed + tgt.range_rate_mps,
                    accel_mps2: 0.0,
                });
                self.lead_seen_ns = t_ns;
            } else if t_ns.saturating_sub(self.lead_seen_ns) > 500_000_000 {
                self.lead = None;
            }
            let to = Instant::now();
            obs.radar_scan(t_ns, &scan)?;
            observed_s += to.elapsed().as_secs_f64();
        }
        let t1 = Instant::now();
        self.split.world_s +=
            (t1 - t0).as_secs_f64() - row.render_time_ms * 1e-3 - row.perception_time_ms * 1e-3 - observed_s;

        // The estimate that has reached the controllers by now, whether or not its frame showed
        // two lines: the perceiver's estimate of a frame without them is still its best (the
        // Kalman filter predicts with the ego's motion; the paper's keeps the last average and
        // reads the pose head). Holding the last valid estimate instead froze the steering
        // where a hairpin took the lines out of view (Track B, 2743 m) and the car ran wide.
        if let Some(new) = self.est_q.pop_due(t_ns) {
            self.est = new;
        }

        // Control.
        let (offset_rate_mps, heading_rate_radps) = if self.cfg.measured_rates {
            (
                gt.speed * self.est.heading_rad.sin(),
                self.world.plant.state.r - gt.speed * self.est.curvature_0,
            )
        } else {
            (0.0, 0.0)
        };
        let input = ControlInput {
            offset_m: self.est.offset_m,
            heading_rad: self.est.heading_rad,
            offset_rate_mps,
            heading_rate_radps,
            curvature_0: self.est.curvature_0,
            curvature_10: self.est.curvature_10,
            curvature_ahead: self.est.curvature_ahead,
            speed_mps: gt.speed,
            accel_mps2: self.world.plant.accel,
            target_speed_mps: self.target,
            lead: self.lead,
            dt_s: self.dt,
        };
        let tc = Instant::now();
        let lc = if self.cfg.steering_disabled {
            Default::default()
        } else {
            self.lat.step(&input)
        };
        let gc = self.lon.step(&input);
        let control_us = tc.elapsed().as_secs_f64() * 1e6;
        self.split.control_s += control_us * 1e-6;
        let lat_us = lc.report.map(|r| r.solve_time_us).unwrap_or(0.0);
        let lon_us = gc.report.map(|r| r.solve_time_us).unwrap_or(0.0);
        self.last_times.lateral_ms = lat_us * 1e-3;
        self.last_times.longitudinal_ms = lon_us * 1e-3;
        let delays = self.latency.delays(&self.last_times, self.cfg.timing);
        let (lat_ms, lon_ms) = (delays.frame_to_steer_ms(), delays.lon_ms);
        self.lat_q.push(t_ns + ms_to_ns(delays.steer_ms), lc.steer_cmd);
        self.lon_q
            .push(t_ns + ms_to_ns(lon_ms), (gc.accel_cmd, gc.brake_cmd));
        if let Some(s) = self.lat_q.pop_due(t_ns) {
            self.applied.0 = s;
        }
        if let Some((a, b)) = self.lon_q.pop_due(t_ns) {
            self.applied.1 = a;
            self.applied.2 = b;
        }
        // The plant has throttle and brake; a negative acceleration command brakes in proportion
        // (the controllers ask for deceleration that way, eq. 28).
        self.act.steer_cmd = self.applied.0;
        self.act.accel_cmd = self.applied.1.max(0.0);
        self.act.brake_cmd = self.applied.2.max((-self.applied.1).max(0.0)).min(1.0);

        // The row: what this tick saw and did.
        row.camera_frame = self.camera_frames.saturating_sub(1);
        row.perception_valid = self.est.valid;
        let truth = TruthAt {
            heading_rad: gt.heading,
            offset_m: gt.offset,
            curvature_0: gt.curvature_0,
            curvature_10: gt.curvature_10,
            lead: gt.lead_present.then_some((gt.lead_distance, gt.lead_speed)),
        };
        row.set_inputs(&input, Some(&truth));
        row.set_commands(&lc, &gc);
        row.applied_steer_cmd = Some(self.act.steer_cmd);
        row.applied_accel_cmd = Some(self.act.accel_cmd);
        row.applied_brake_cmd = Some(self.act.brake_cmd);
        row.wheel_angle_rad = Some(self.world.plant.steer);
        row.control_time_us = control_us;
        row.lat_latency_ms = lat_ms;
        row.lon_latency_ms = lon_ms;
        row.collided = self.world.collided();

        obs.tick(&TickEvent {
            t_ns,
            world: &self.world,
            row: &row,
            lateral: &lc,
            longitudinal: &gc,
            controller: self.cfg.controller,
        })?;

        let end = if row.departed {
            Some(EndReason::Departure)
        } else if row.collided {
            Some(EndReason::Collision)
        } else if travelled >= self.goal_m {
            Some(if self.cfg.max_distance_m > 0.0 {
                EndReason::DistanceLimit
            } else {
                EndReason::Finish
            })
        } else if row.t_s > self.goal_m / self.target.max(1.0) * 3.0 + 600.0 {
            // A car that stopped will never finish: 10 minutes of simulated time past the
            // expected lap time end the run where it stands.
            Some(EndReason::DistanceLimit)
        } else {
            None
        };
        if end.is_none() {
            let tw = Instant::now();
            self.world.step(self.dt, &self.act);
            self.split.world_s += tw.elapsed().as_secs_f64();
            self.k += 1;
        }
        Ok(Tick {
            row,
            travelled_m: travelled,
            end,
        })
    }
}

/// Runs one closed-loop run and writes its metrics to `out`.
pub fn run(
    cfg: &RunConfig,
    out: &Path,
    model: Option<Box<dyn FramePerception>>,
    record: Option<Recorder>,
    mut progress: impl FnMut(f64),
) -> Result<ClosedLoopStats> {
    let wall0 = Instant::now();
    let model_sha = model.as_ref().and_then(|m| m.model_sha256());
    let mut lp = ClosedLoop::new(cfg, model)?;
    let writer = MetricsWriter::create(out, &run_metadata(cfg, model_sha.as_deref()))?;
    let mut obs = (Timed::new(writer), record.map(Timed::new));
    let (end, last) = loop {
        let tick = lp.tick(&mut obs)?;
        if let Some(end) = tick.end {
            break (end, tick.row);
        }
        if lp.k.is_multiple_of(1500) {
            progress((tick.travelled_m / lp.goal_m).clamp(0.0, 1.0));
        }
    };
    progress(1.0);
    let outcome = Outcome {
        end,
        frames: lp.k + 1,
        t_s: last.t_s,
        s_m: last.s_m,
        offset_m: last.true_offset_m.unwrap_or(0.0),
    };
    let (metrics, record) = obs;
    let (writer, mut metrics_s) = (metrics.inner, metrics.secs);
    let tm = Instant::now();
    let mut meta = outcome_metadata(&outcome);
    meta.insert(
        crate::metrics::meta::NON_FINITE_INPUTS.into(),
        lp.non_finite_frames.to_string(),
    );
    writer.finish(&meta)?;
    metrics_s += tm.elapsed().as_secs_f64();
    let mut split = lp.split;
    split.metrics_s += metrics_s;
    if let Some(r) = record {
        let tr = Instant::now();
        let mut w = r.inner.writer;
        w.metadata("vpd.replay", run_metadata(cfg, model_sha.as_deref()))?;
        w.finish()?;
        split.record_s += r.secs + tr.elapsed().as_secs_f64();
    }
    split.total_s = wall0.elapsed().as_secs_f64();
    Ok(ClosedLoopStats {
        outcome,
        frames_rendered: lp.rendered,
        camera_frames: lp.camera_frames,
        non_finite_frames: lp.non_finite_frames,
        split,
        real_time_factor: outcome.t_s / split.total_s.max(1e-9),
        output: out.to_path_buf(),
    })
}

/// `lanes`: the perception's own message (model perception); without one (the oracle) the
/// estimate alone, its raw fields equal to the estimate.
fn record_frame(
    r: &mut Recorder,
    world: &World,
    frame: &Frame,
    est: &Estimate,
    lanes: Option<&vpd_msgs::vpd::LaneEstimate>,
    t_ns: u64,
) -> Result<()> {
    use vpd_msgs::topics;
    r.jpeg.clear();
    let fmt = vpd_sim::synth::encode_image(frame, vpd_sim::synth::ImageFormat::Jpeg, 90, &mut r.jpeg)
        .map_err(|e| Error::Config(format!("--record: {e}")))?;
    let ts = Some(vpd_msgs::timestamp(t_ns));
    r.writer.write(
        topics::CAMERA_FRONT,
        t_ns,
        &vpd_msgs::foxglove::CompressedImage {
            timestamp: ts,
            frame_id: "camera_front".into(),
            data: r.jpeg.clone(),
            format: fmt.into(),
        },
    )?;
    // The camera's calibration and mount, and the frame's true mask and lead box, as `vpd synth`
    // writes them: `vpd infer` reads the record with the world's camera, and `vpd dataset
    // export` makes training data of it (frames the closed loop met).
    r.writer
        .write(topics::CAMERA_CALIBRATION, t_ns, &world.camera.calibration(t_ns))?;
    r.writer.write(topics::TF, t_ns, &world.camera.transform(t_ns))?;
    let gt = world.ground_truth_msg(t_ns);
    let (mask, boxes) = vpd_sim::synth::frame_ground_truth(frame, t_ns, gt.lead_present);
    r.writer.write(topics::GROUND_TRUTH_LANE_MASK, t_ns, &mask)?;
    r.writer.write(topics::GROUND_TRUTH_BOXES, t_ns, &boxes)?;
    r.writer.write(topics::GROUND_TRUTH_STATE, t_ns, &gt)?;
    let oracle_lanes;
    let lanes = match lanes {
        Some(l) => l,
        None => {
            oracle_lanes = vpd_msgs::vpd::LaneEstimate {
                timestamp: ts,
                valid: est.valid,
                heading_rad: est.heading_rad,
                heading_lines_rad: est.heading_rad,
                offset_m: est.offset_m,
                curvature_0: est.curvature_0,
                curvature_10: est.curvature_10,
                offset_raw_m: est.offset_m,
                curvature_0_raw: est.curvature_0,
                curvature_10_raw: est.curvature_10,
                inference_ms: est.inference_ms,
                postprocess_ms: est.postprocess_ms,
                estimator: "oracle".into(),
                ..Default::default()
            };
            &oracle_lanes
        }
    };
    r.writer.write(topics::PERCEPTION_LANES, t_ns, lanes)?;
    Ok(())
}

fn record_tick(
    r: &mut Recorder,
    world: &World,
    lc: &vpd_control::controller::LateralCommand,
    gc: &vpd_control::controller::LongitudinalCommand,
    controller: vpd_control::Controller,
    t_ns: u64,
) -> Result<()> {
    use vpd_msgs::topics;
    use vpd_msgs::vpd::{ControlCommand, SolverReport};
    let rep = |r: Option<vpd_control::cilqr::SolveReport>| {
        r.map(|r| SolverReport {
            iterations: r.iterations,
            cost: r.cost,
            converged: r.converged,
            max_constraint: r.max_constraint,
            solve_time_us: r.solve_time_us,
            outer_iterations: r.outer_iterations,
        })
    };
    r.writer.write(
        topics::CONTROL_COMMAND,
        t_ns,
        &ControlCommand {
            timestamp: Some(vpd_msgs::timestamp(t_ns)),
            controller: controller.to_string(),
            steer_cmd: lc.steer_cmd,
            steer_rad: lc.steer_rad,
            accel_cmd: gc.accel_cmd,
            brake_cmd: gc.brake_cmd,
            vpc_correction: lc.vpc_correction,
            lateral: rep(lc.report),
            longitudinal: rep(gc.report),
            jerk_mps3: gc.jerk_mps3,
            following: gc.following,
        },
    )?;
    r.writer.write(topics::EGO_STATE, t_ns, &world.ego_state(t_ns))?;
    Ok(())
}

/// The latency profile of a configuration is deterministic unless measured.
pub fn deterministic(cfg: &RunConfig) -> bool {
    cfg.latency != LatencyProfile::Measured
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sees two lines in its first frame only; afterwards its estimate moves on (as the Kalman
    /// filter's prediction does) while `valid` says no lines were found.
    struct LinesLost {
        frames: u32,
    }

    impl FramePerception for LinesLost {
        fn perceive(&mut self, _: &Frame, _: u64, _: &EgoMotion) -> std::result::Result<Estimate, String> {
            self.frames += 1;
            Ok(Estimate {
                valid: self.frames == 1,
                offset_m: 0.01 * self.frames as f64,
                ..Default::default()
            })
        }

        fn model_sha256(&self) -> Option<String> {
            None
        }

        fn lane_message(&mut self, _: u64) -> Option<vpd_msgs::vpd::LaneEstimate> {
            None
        }
    }

    #[test]
    fn the_controllers_get_the_estimate_of_a_frame_without_lines() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run.parquet");
        let cfg = RunConfig {
            perception: crate::Perception::Model,
            max_distance_m: 15.0,
            ..Default::default()
        };
        run(&cfg, &out, Some(Box::new(LinesLost { frames: 0 })), None, |_| {}).unwrap();
        let m = crate::metrics::read_metrics(&out).unwrap();
        let frames: Vec<_> = m.rows.iter().filter(|r| r.new_frame).collect();
        assert!(frames.len() > 10);
        assert!(frames.iter().skip(1).all(|r| !r.perception_valid));
        // Not held at the first frame's 0.01 m: the last estimate reached the controllers.
        let last = m.rows.last().unwrap().est_offset_m;
        assert!(last > 0.05, "offset given to the controllers at the end: {last}");
    }
}
