//! The world: a track, the ego plant, an optional lead car, the camera and the radar, stepped
//! together. This is the API the closed loop drives.

use crate::camera::Camera;
use crate::plant::{ActuatorCommand, Plant, PlantParams, PlantState};
use crate::render::{CarPose, Frame, Renderer, Scene, Style};
use crate::rng::Rng;
use crate::track::{wrap, Pose2, Track};
use std::sync::Arc;
use vpd_msgs::vpd::{EgoState, GroundTruth, RadarScan, RadarTarget, RoadType};

/// Road type threshold: |curvature at the car| above this (1/m, a radius under 333 m) is a curve.
pub const ROAD_TYPE_THRESHOLD: f64 = 0.003;

/// |offset| from the ego-lane centre beyond which the car has left its lane, m.
pub const DEPARTURE_OFFSET: f64 = 2.0;

/// Road type of a curvature (see [`ROAD_TYPE_THRESHOLD`]).
pub fn road_type(curvature: f64) -> RoadType {
    if curvature > ROAD_TYPE_THRESHOLD {
        RoadType::Left
    } else if curvature < -ROAD_TYPE_THRESHOLD {
        RoadType::Right
    } else {
        RoadType::Straight
    }
}

/// A speed profile for the lead car: base speed plus a slow sinusoid, m/s.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SpeedProfile {
    pub base: f64,
    pub amplitude: f64,
    pub period: f64,
}

impl SpeedProfile {
    pub fn at(&self, t: f64) -> f64 {
        if self.period > 0.0 {
            self.base + self.amplitude * (2.0 * std::f64::consts::PI * t / self.period).sin()
        } else {
            self.base
        }
    }
}

/// A lead car that follows a lane at a speed profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeadCar {
    pub s: f64,
    pub lateral: f64,
    pub speed: f64,
    pub profile: SpeedProfile,
    pub length: f64,
    pub width: f64,
}

/// The front radar: noise, dropouts, range and field of view.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RadarParams {
    /// Mounting ahead of base_link, m (the front bumper).
    pub mount_x: f64,
    pub max_range: f64,
    /// Half field of view of the far-range beam, rad.
    pub half_fov: f64,
    /// The near-range beam: automotive radars (e.g. Continental's ARS408: +-9 deg far, +-45 deg
    /// to 70 m) see wide up close, which keeps a lead car in view on a bend.
    pub near_range: f64,
    pub near_half_fov: f64,
    pub range_sigma: f64,
    pub range_rate_sigma: f64,
    pub azimuth_sigma: f64,
    /// Probability that a scan misses the target.
    pub dropout: f64,
    pub rate_hz: f64,
}

impl Default for RadarParams {
    fn default() -> Self {
        RadarParams {
            mount_x: 2.25,
            max_range: 150.0,
            half_fov: 10f64.to_radians(),
            near_range: 70.0,
            near_half_fov: 45f64.to_radians(),
            range_sigma: 0.1,
            range_rate_sigma: 0.1,
            azimuth_sigma: 0.003,
            dropout: 0.05,
            rate_hz: 20.0,
        }
    }
}

/// Ground truth of one instant (what /ground_truth/state carries, in Rust).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundTruthState {
    pub s: f64,
    pub offset: f64,
    pub heading: f64,
    pub curvature_0: f64,
    pub curvature_10: f64,
    pub road_type: RoadType,
    pub lead_present: bool,
    pub lead_distance: f64,
    pub lead_speed: f64,
    pub speed: f64,
    pub lane_index: u32,
    pub lane_width: f64,
}

/// Everything the world needs to start.
#[derive(Debug, Clone)]
pub struct WorldConfig {
    pub plant: PlantParams,
    pub camera: Camera,
    pub radar: RadarParams,
    /// Lane of the ego car counted from the right (the lane it must keep).
    pub lane_index: u32,
    pub start_s: f64,
    pub start_offset: f64,
    pub start_heading: f64,
    pub start_speed: f64,
    /// Lead car: gap ahead of the ego car (centre to centre along s, m) and speed profile.
    pub lead: Option<(f64, SpeedProfile)>,
    /// Scene style seed (lighting, colours, texture, shadows).
    pub style_seed: u64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            plant: PlantParams::default(),
            camera: Camera::default(),
            radar: RadarParams::default(),
            lane_index: 1,
            start_s: 0.0,
            start_offset: 0.0,
            start_heading: 0.0,
            start_speed: 20.0,
            lead: None,
            style_seed: 0,
        }
    }
}

/// The synthetic world.
#[derive(Debug, Clone)]
pub struct World {
    pub track: Arc<Track>,
    pub plant: Plant,
    pub lead: Option<LeadCar>,
    /// The camera (change it through [`World::set_camera`] so the renderer follows).
    pub camera: Camera,
    pub radar: RadarParams,
    pub style: Style,
    pub renderer: Renderer,
    pub lane_index: u32,
    /// Unwrapped arc length of the ego car (laps add the track length).
    s: f64,
    start_s: f64,
    time: f64,
}

impl World {
    pub fn new(track: Arc<Track>, cfg: &WorldConfig) -> Self {
        let lane_n = track.layout.lane_centre(cfg.lane_index);
        let p = track.pose_at(cfg.start_s, lane_n + cfg.start_offset);
        let state = PlantState {
            x: p.x,
            y: p.y,
            psi: p.heading + cfg.start_heading,
            vx: cfg.start_speed,
            vy: 0.0,
            r: 0.0,
        };
        let lead = cfg.lead.map(|(gap, profile)| LeadCar {
            s: cfg.start_s + gap,
            lateral: lane_n,
            speed: profile.at(0.0),
            profile,
            length: cfg.plant.length,
            width: cfg.plant.width,
        });
        let style = Style::from_seed(cfg.style_seed);
        World {
            renderer: Renderer::new(track.clone(), cfg.camera, style),
            plant: Plant::new(cfg.plant, state),
            lead,
            camera: cfg.camera,
            radar: cfg.radar,
            style,
            lane_index: cfg.lane_index,
            s: cfg.start_s,
            start_s: cfg.start_s,
            time: 0.0,
            track,
        }
    }

    pub fn set_camera(&mut self, camera: Camera) {
        self.camera = camera;
        self.renderer.camera = camera;
    }

    /// Seconds since the start.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Unwrapped arc length travelled along the track by the ego car's projection.
    pub fn s(&self) -> f64 {
        self.s
    }

    /// Distance driven along the track since the start, m (a lap is `track.length()`).
    pub fn progress(&self) -> f64 {
        self.s - self.start_s
    }

    /// True once the car has driven one full lap (or reached the end of an open track).
    pub fn finished(&self) -> bool {
        if self.track.is_closed() {
            self.progress() >= self.track.length()
        } else {
            self.s >= self.track.length() - 1.0
        }
    }

    /// Advances the world by `dt` seconds with `cmd` held (the plant integrates at its own rate).
    pub fn step(&mut self, dt: f64, cmd: &ActuatorCommand) {
        self.plant.step(dt, cmd);
        let st = self.plant.state;
        let (s, _) = self.track.project_near(st.x, st.y, self.s);
        self.s = s;
        if let Some(l) = &mut self.lead {
            let v0 = l.speed;
            l.speed = l.profile.at(self.time + dt).max(0.0);
            l.s += 0.5 * (v0 + l.speed) * dt;
        }
        self.time += dt;
    }

    pub fn ego_pose(&self) -> Pose2 {
        let st = &self.plant.state;
        Pose2 {
            x: st.x,
            y: st.y,
            heading: st.psi,
        }
    }

    fn lead_pose(&self) -> Option<CarPose> {
        self.lead.map(|l| {
            let p = self.track.pose_at(l.s, l.lateral);
            CarPose {
                pose: p,
                length: l.length,
                width: l.width,
            }
        })
    }

    /// The scene the camera sees now.
    pub fn scene(&self) -> Scene {
        let lay = &self.track.layout;
        let c = lay.lane_centre(self.lane_index);
        Scene {
            ego: self.ego_pose(),
            ego_s: self.s,
            ego_lines: (c + 0.5 * lay.lane_width, c - 0.5 * lay.lane_width),
            lead: self.lead_pose(),
        }
    }

    /// Renders the camera frame, lane mask and lead box into `frame` (reused between calls).
    pub fn render(&self, frame: &mut Frame) {
        self.renderer.render(&self.scene(), frame);
    }

    pub fn ground_truth(&self) -> GroundTruthState {
        let st = &self.plant.state;
        let (s, n) = self.track.project_near(st.x, st.y, self.s);
        let lay = &self.track.layout;
        let offset = n - lay.lane_centre(self.lane_index);
        let heading = wrap(st.psi - self.track.heading(s));
        let k0 = self.track.curvature(s);
        let (lead_present, lead_distance, lead_speed) = match &self.lead {
            Some(l) => {
                let d = l.s - s - 0.5 * (l.length + self.plant.params.length);
                let same_lane = (l.lateral - lay.lane_centre(self.lane_index)).abs() < 0.5 * lay.lane_width;
                (same_lane && d > -l.length, d, l.speed)
            }
            None => (false, 0.0, 0.0),
        };
        GroundTruthState {
            s: self.track.wrap_s(s),
            offset,
            heading,
            curvature_0: k0,
            curvature_10: self.track.curvature(s + 10.0),
            road_type: road_type(k0),
            lead_present,
            lead_distance,
            lead_speed,
            speed: st.vx,
            lane_index: self.lane_index,
            lane_width: lay.lane_width,
        }
    }

    /// True when the car's centre is more than [`DEPARTURE_OFFSET`] from its lane's centre.
    pub fn departed(&self) -> bool {
        self.ground_truth().offset.abs() > DEPARTURE_OFFSET
    }

    /// True when the ego car's body touches the lead car's (along the lane, with lateral overlap).
    pub fn collided(&self) -> bool {
        let Some(l) = &self.lead else { return false };
        let gt = self.ground_truth();
        let lay = &self.track.layout;
        let ego_n = lay.lane_centre(self.lane_index) + gt.offset;
        let overlap = (ego_n - l.lateral).abs() < 0.5 * (l.width + self.plant.params.width);
        overlap && gt.lead_distance <= 0.0 && gt.lead_distance > -(l.length + self.plant.params.length)
    }

    pub fn ego_state(&self, t_ns: u64) -> EgoState {
        let p = &self.plant;
        EgoState {
            timestamp: Some(vpd_msgs::timestamp(t_ns)),
            speed_mps: p.state.vx,
            accel_mps2: p.accel,
            yaw_rate_rps: p.state.r,
            steering_rad: p.steer,
            odometer_m: p.odometer,
            lateral_speed_mps: p.state.vy,
        }
    }

    pub fn ground_truth_msg(&self, t_ns: u64) -> GroundTruth {
        let g = self.ground_truth();
        GroundTruth {
            timestamp: Some(vpd_msgs::timestamp(t_ns)),
            track: self.track.name().to_string(),
            s_m: g.s,
            offset_m: g.offset,
            heading_rad: g.heading,
            curvature_0: g.curvature_0,
            curvature_10: g.curvature_10,
            road_type: g.road_type as i32,
            lead_present: g.lead_present,
            lead_distance_m: if g.lead_present { g.lead_distance } else { 0.0 },
            lead_speed_mps: if g.lead_present { g.lead_speed } else { 0.0 },
            speed_mps: g.speed,
            lane_index: g.lane_index,
            lane_width_m: g.lane_width,
        }
    }

    /// One radar scan now: the lead car's rear, with noise and dropouts, within range and field
    /// of view. Range rate is the true rate of the range (relative velocity along the line of
    /// sight) plus noise.
    pub fn radar_scan(&mut self, rng: &mut Rng, t_ns: u64) -> RadarScan {
        let rp = self.radar;
        let mut scan = RadarScan {
            timestamp: Some(vpd_msgs::timestamp(t_ns)),
            frame_id: "radar_front".into(),
            targets: vec![],
            max_range_m: rp.max_range,
        };
        let Some(l) = self.lead else { return scan };
        let ego = self.ego_pose();
        let st = self.plant.state;
        let (sp, cp) = ego.heading.sin_cos();
        let rx = ego.x + rp.mount_x * cp;
        let ry = ego.y + rp.mount_x * sp;
        let lp = self.track.pose_at(l.s, l.lateral);
        let (lsp, lcp) = lp.heading.sin_cos();
        let tx = lp.x - 0.5 * l.length * lcp;
        let ty = lp.y - 0.5 * l.length * lsp;
        let (dx, dy) = (tx - rx, ty - ry);
        let range = (dx * dx + dy * dy).sqrt();
        let az = wrap(dy.atan2(dx) - ego.heading);
        // Velocities in the world: the lead along its lane, the radar with the ego body.
        let vxw = st.vx * cp - st.vy * sp - st.r * rp.mount_x * sp;
        let vyw = st.vx * sp + st.vy * cp + st.r * rp.mount_x * cp;
        let (lvx, lvy) = (l.speed * lcp, l.speed * lsp);
        let rate = ((lvx - vxw) * dx + (lvy - vyw) * dy) / range.max(1e-6);
        let dropped = rng.f64() < rp.dropout;
        let noise = (rng.normal(), rng.normal(), rng.normal(), rng.normal());
        let in_beam = (range <= rp.max_range && az.abs() <= rp.half_fov)
            || (range <= rp.near_range && az.abs() <= rp.near_half_fov);
        if in_beam && !dropped && range > 0.0 {
            scan.targets.push(RadarTarget {
                id: 1,
                range_m: (range + rp.range_sigma * noise.0).max(0.0),
                range_rate_mps: rate + rp.range_rate_sigma * noise.1,
                azimuth_rad: az + rp.azimuth_sigma * noise.2,
                strength: 20.0 - 20.0 * (range.max(1.0) / 10.0).log10() + 0.5 * noise.3,
            });
        }
        scan
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn world(track: &str, cfg: WorldConfig) -> World {
        World::new(Arc::new(Track::builtin(track).unwrap()), &cfg)
    }

    /// Sign conventions of GroundTruth.proto: offset + left, heading + CCW, curvature + left.
    #[test]
    fn ground_truth_signs() {
        let w = world(
            "track-a",
            WorldConfig {
                start_s: 20.0,
                start_offset: 0.5,
                start_heading: 0.02,
                ..Default::default()
            },
        );
        let g = w.ground_truth();
        assert!(
            (g.offset - 0.5).abs() < 1e-6 && (g.heading - 0.02).abs() < 1e-9,
            "{g:?}"
        );
        assert_eq!(g.road_type, RoadType::Straight);
        assert_eq!(g.lane_index, 1);
        // track-a's second segment turns right (R 40 m), its fifth left (R 40 m).
        let w = world(
            "track-a",
            WorldConfig {
                start_s: 60.0,
                ..Default::default()
            },
        );
        let g = w.ground_truth();
        assert!(
            (g.curvature_0 + 1.0 / 40.0).abs() < 1e-9 && g.road_type == RoadType::Right,
            "{g:?}"
        );
        let w = world(
            "track-a",
            WorldConfig {
                start_s: 250.0,
                ..Default::default()
            },
        );
        assert_eq!(w.ground_truth().road_type, RoadType::Left);
        // Curvature 10 m ahead sees the bend before the car is in it.
        let w = world(
            "track-a",
            WorldConfig {
                start_s: 35.0,
                ..Default::default()
            },
        );
        let g = w.ground_truth();
        assert_eq!(g.curvature_0, 0.0);
        assert!(g.curvature_10 < 0.0);
        // Steering left turns the car left of the lane centre.
        let mut w = world(
            "track-b",
            WorldConfig {
                start_s: 1640.0,
                ..Default::default()
            },
        );
        for _ in 0..100 {
            w.step(
                0.01,
                &ActuatorCommand {
                    steer_cmd: 0.02,
                    accel_cmd: 0.3,
                    brake_cmd: 0.0,
                },
            );
        }
        let g = w.ground_truth();
        assert!(g.offset > 0.05 && g.heading > 0.0, "{g:?}");
    }

    #[test]
    fn departure_and_collision() {
        let mut w = world(
            "track-b",
            WorldConfig {
                start_s: 1640.0,
                start_offset: 1.9,
                ..Default::default()
            },
        );
        assert!(!w.departed());
        for _ in 0..200 {
            w.step(
                0.01,
                &ActuatorCommand {
                    steer_cmd: 0.05,
                    ..Default::default()
                },
            );
        }
        assert!(w.departed());
        let lead = Some((
            10.0,
            SpeedProfile {
                base: 5.0,
                amplitude: 0.0,
                period: 0.0,
            },
        ));
        let mut w = world(
            "track-b",
            WorldConfig {
                start_s: 1640.0,
                start_speed: 20.0,
                lead,
                ..Default::default()
            },
        );
        assert!(!w.collided());
        let mut t = 0.0;
        while !w.collided() && t < 5.0 {
            w.step(0.01, &ActuatorCommand::default());
            t += 0.01;
        }
        assert!(
            w.collided(),
            "a 15 m/s closing speed closes 5.5 m in well under 5 s"
        );
        assert!(t > 0.2 && t < 1.0, "{t}");
    }

    #[test]
    fn radar_noise_dropouts_range_and_rate() {
        let lead = Some((
            40.0,
            SpeedProfile {
                base: 15.0,
                amplitude: 0.0,
                period: 0.0,
            },
        ));
        let mut w = world(
            "track-b",
            WorldConfig {
                start_s: 1640.0,
                start_speed: 20.0,
                lead,
                ..Default::default()
            },
        );
        let mut rng = Rng::new(9);
        let (mut hits, mut sum, mut rate) = (0, 0.0, 0.0);
        for _ in 0..2000 {
            let s = w.radar_scan(&mut rng, 0);
            assert_eq!(s.max_range_m, 150.0);
            if let Some(t) = s.targets.first() {
                hits += 1;
                sum += t.range_m - (40.0 - 4.5 + 0.0);
                rate += t.range_rate_mps;
            }
        }
        let drop = 1.0 - hits as f64 / 2000.0;
        assert!(drop > 0.03 && drop < 0.08, "dropout {drop}");
        // The radar sits at the front bumper: range is the bumper-to-bumper gap.
        assert!(
            (sum / hits as f64).abs() < 0.02,
            "range bias {}",
            sum / hits as f64
        );
        assert!(
            (rate / hits as f64 + 5.0).abs() < 0.02,
            "closing at 5 m/s: {}",
            rate / hits as f64
        );
        // Out of range: nothing.
        let lead = Some((
            200.0,
            SpeedProfile {
                base: 15.0,
                amplitude: 0.0,
                period: 0.0,
            },
        ));
        let mut w = world(
            "track-b",
            WorldConfig {
                start_s: 1640.0,
                lead,
                ..Default::default()
            },
        );
        assert!((0..50).all(|_| w.radar_scan(&mut rng, 0).targets.is_empty()));
    }
}
