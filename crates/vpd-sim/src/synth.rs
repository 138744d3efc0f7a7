//! `vpd synth`: drive the world with the data-generation driver and write every topic of a
//! synthetic log. The world steps sequentially; frames are rendered and encoded in parallel
//! batches (rayon) and written in order, so the output is identical whatever the thread count.

use crate::camera::{Camera, CameraMsgs};
use crate::driver::{Driver, DriverParams};
use crate::render::{Frame, Renderer, Scene};
use crate::rng::Rng;
use crate::track::Track;
use crate::world::{SpeedProfile, World, WorldConfig};
use crate::{Error, Result};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use vpd_log::{LogWriter, WriterOptions};
use vpd_msgs::foxglove::{CompressedImage, RawImage};
use vpd_msgs::topics;
use vpd_msgs::vpd::{Box2D, BoxSource, Boxes2D, EgoState, GroundTruth};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scenario {
    /// Lane keeping on an empty road.
    #[default]
    Free,
    /// The paper's Fig. 14: a slower lead car (63-64 km/h) ahead of the ego car (76 km/h).
    CarFollowing,
}

impl Scenario {
    /// The name on the command line and in the metadata.
    pub fn name(self) -> &'static str {
        match self {
            Scenario::Free => "free",
            Scenario::CarFollowing => "car-following",
        }
    }
}

impl std::fmt::Display for Scenario {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Scenario {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        // Logs of older vpd synth spell them as the Rust variants.
        match s {
            "free" | "Free" => Ok(Scenario::Free),
            "car-following" | "CarFollowing" => Ok(Scenario::CarFollowing),
            _ => Err(Error::Config(format!(
                "unknown scenario '{s}' (expected free or car-following)"
            ))),
        }
    }
}

/// Log time of a synthetic log's first message unless `--start-time` says otherwise:
/// 2024-01-01T00:00:00Z, in ns since the Unix epoch. Fixed, so that a seed gives the same bytes on
/// any day; not 0, so that viewers (Foxglove) and tables show a plausible date, not 1970.
pub const SYNTH_EPOCH_NS: u64 = 1_704_067_200_000_000_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum ImageFormat {
    Jpeg,
    Png,
}

/// Everything `vpd synth` needs.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub track: Arc<Track>,
    pub scenario: Scenario,
    /// Cruise speed, km/h.
    pub speed_kmh: f64,
    pub duration_s: f64,
    pub seed: u64,
    pub camera: Camera,
    pub camera_rate_hz: f64,
    pub radar_rate_hz: f64,
    pub format: ImageFormat,
    pub jpeg_quality: u8,
    /// Start arc length; None: 0, or 1075 m on track-b in car following (Fig. 14).
    pub start_s: Option<f64>,
    /// Weaving amplitude, m; None: 1.5 m in free driving, 0 in car following.
    pub weave: Option<f64>,
    /// The driver's weave wavelength scale and bend damping (DriverParams).
    pub weave_wavelength: f64,
    pub bend_damping: f64,
    /// Lead car speed (km/h) and initial gap (m) in car following.
    pub lead_speed_kmh: f64,
    pub lead_gap_m: f64,
    /// The command line, recorded in the metadata.
    pub command_line: String,
    /// Log time of the first message, ns since the Unix epoch ([`SYNTH_EPOCH_NS`] by default);
    /// every message is stamped this plus the simulated time.
    pub start_time_ns: u64,
}

impl SynthConfig {
    pub fn new(track: Arc<Track>) -> Self {
        SynthConfig {
            track,
            scenario: Scenario::Free,
            speed_kmh: 76.0,
            duration_s: 60.0,
            seed: 1,
            camera: Camera::default(),
            camera_rate_hz: 20.0,
            radar_rate_hz: 20.0,
            format: ImageFormat::Jpeg,
            jpeg_quality: 90,
            start_s: None,
            weave: None,
            weave_wavelength: 1.0,
            bend_damping: 25.0,
            lead_speed_kmh: 63.5,
            lead_gap_m: 60.0,
            command_line: String::new(),
            start_time_ns: SYNTH_EPOCH_NS,
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        if !(self.speed_kmh > 0.0 && self.speed_kmh <= 250.0) {
            return bad(format!(
                "--speed: expected 0 < km/h <= 250, got {}",
                self.speed_kmh
            ));
        }
        if !(self.duration_s > 0.0 && self.duration_s <= 36_000.0) {
            return bad(format!(
                "--duration: expected 0 < s <= 36000, got {}",
                self.duration_s
            ));
        }
        if !(self.camera_rate_hz >= 1.0 && self.camera_rate_hz <= 100.0) {
            return bad(format!("--rate: expected 1..100 Hz, got {}", self.camera_rate_hz));
        }
        if !(self.radar_rate_hz >= 1.0 && self.radar_rate_hz <= 100.0) {
            return bad(format!(
                "--radar-rate: expected 1..100 Hz, got {}",
                self.radar_rate_hz
            ));
        }
        if self.camera.intrinsics.width < 16
            || self.camera.intrinsics.height < 16
            || self.camera.intrinsics.width > 4096
            || self.camera.intrinsics.height > 4096
        {
            return bad(format!(
                "--size: expected 16..4096 pixels a side, got {}x{}",
                self.camera.intrinsics.width, self.camera.intrinsics.height
            ));
        }
        let span_ns = (self.duration_s * 1e9).round() as u64 + CONTROL_NS;
        if self.start_time_ns.checked_add(span_ns).is_none() {
            return bad(format!(
                "--start-time: {} ns plus the {} s duration is past the largest log time ({} ns)",
                self.start_time_ns,
                self.duration_s,
                u64::MAX
            ));
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return bad(format!(
                "--jpeg-quality: expected 1..100, got {}",
                self.jpeg_quality
            ));
        }
        Ok(())
    }

    /// The world this run starts from.
    pub fn world_config(&self) -> WorldConfig {
        let v = self.speed_kmh / 3.6;
        let start_s = self.start_s.unwrap_or(match (self.scenario, self.track.name()) {
            (Scenario::CarFollowing, "track-b") => 1075.0,
            _ => 0.0,
        });
        let lead = match self.scenario {
            Scenario::Free => None,
            Scenario::CarFollowing => Some((
                self.lead_gap_m,
                SpeedProfile {
                    base: self.lead_speed_kmh / 3.6,
                    amplitude: 0.5 / 3.6,
                    period: 20.0,
                },
            )),
        };
        WorldConfig {
            camera: self.camera,
            start_s,
            start_speed: v,
            lead,
            style_seed: self.seed,
            ..Default::default()
        }
    }

    pub fn driver(&self) -> Driver {
        let weave = self.weave.unwrap_or(match self.scenario {
            Scenario::Free => 1.5,
            Scenario::CarFollowing => 0.0,
        });
        let params = DriverParams {
            speed: self.speed_kmh / 3.6,
            weave,
            speed_variation: if self.scenario == Scenario::Free { 0.1 } else { 0.0 },
            weave_wavelength: self.weave_wavelength,
            bend_damping: self.bend_damping,
            ..Default::default()
        };
        Driver::new(params, self.seed)
    }
}

/// What a synth run wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SynthStats {
    pub frames: u64,
    pub radar_scans: u64,
    pub bytes: u64,
    pub departed_at_s: Option<f64>,
    pub collided_at_s: Option<f64>,
}

struct Snapshot {
    t_ns: u64,
    scene: Scene,
    gt: GroundTruth,
    ego: EgoState,
}

struct Encoded {
    image: CompressedImage,
    mask: RawImage,
    boxes: Boxes2D,
}

/// Control period of the driver, ns.
const CONTROL_NS: u64 = 10_000_000;
/// Frames rendered per parallel batch.
const BATCH: usize = 32;

/// Runs the scenario and writes the log to `out` (atomically). `progress` gets the number of
/// frames written so far; `total_frames` says how many there will be.
pub fn run(cfg: &SynthConfig, out: &Path, progress: &mut dyn FnMut(u64)) -> Result<SynthStats> {
    cfg.validate()?;
    let mut world = World::new(cfg.track.clone(), &cfg.world_config());
    let mut driver = cfg.driver();
    let mut radar_rng = Rng::new(cfg.seed ^ 0x0052_4144_4152);
    let mut w = LogWriter::with_options(
        out,
        WriterOptions {
            chunk_size: 4 << 20,
            ..Default::default()
        },
    )?;
    let mut meta = BTreeMap::new();
    meta.insert("track".to_string(), cfg.track.name().to_string());
    meta.insert("seed".to_string(), cfg.seed.to_string());
    meta.insert("vpd_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    meta.insert("command".to_string(), cfg.command_line.clone());
    meta.insert("scenario".to_string(), cfg.scenario.name().to_string());
    meta.insert("speed_kmh".to_string(), cfg.speed_kmh.to_string());
    meta.insert("duration_s".to_string(), cfg.duration_s.to_string());
    meta.insert("track_length_m".to_string(), cfg.track.length().to_string());
    meta.insert("camera".to_string(), serde_json_like(&cfg.camera));
    meta.insert("start_time_ns".to_string(), cfg.start_time_ns.to_string());
    meta.insert("start_time".to_string(), vpd_msgs::rfc3339(cfg.start_time_ns));
    w.metadata("vpd.source", meta)?;
    let ch_img = w.channel::<CompressedImage>(topics::CAMERA_FRONT)?;
    let ch_cal = w.channel::<vpd_msgs::foxglove::CameraCalibration>(topics::CAMERA_CALIBRATION)?;
    let ch_tf = w.channel::<vpd_msgs::foxglove::FrameTransforms>(topics::TF)?;
    let ch_radar = w.channel::<vpd_msgs::vpd::RadarScan>(topics::RADAR_FRONT)?;
    let ch_ego = w.channel::<EgoState>(topics::EGO_STATE)?;
    let ch_gt = w.channel::<GroundTruth>(topics::GROUND_TRUTH_STATE)?;
    let ch_mask = w.channel::<RawImage>(topics::GROUND_TRUTH_LANE_MASK)?;
    let ch_box = w.channel::<Boxes2D>(topics::GROUND_TRUTH_BOXES)?;

    let total_ns = (cfg.duration_s * 1e9).round() as u64;
    let cam_ns = (1e9 / cfg.camera_rate_hz).round() as u64;
    let radar_ns = (1e9 / cfg.radar_rate_hz).round() as u64;
    let (mut next_cam, mut next_radar) = (0u64, 0u64);
    let mut stats = SynthStats::default();
    let mut pending: Vec<Snapshot> = Vec::with_capacity(BATCH);
    // Radar scans wait with the frames of their batch, so that the log is in log-time order (a
    // scan is written before the frame of its instant, as it is taken first).
    let mut pending_radar: std::collections::VecDeque<(u64, vpd_msgs::vpd::RadarScan)> = Default::default();
    let t0 = cfg.start_time_ns;
    let renderer = world.renderer.clone();
    let cal = cfg.camera.calibration(0);
    let tf = cfg.camera.transform(0);
    let mut t: u64 = 0;
    let dt = CONTROL_NS as f64 * 1e-9;
    loop {
        if t >= next_radar && t < total_ns {
            pending_radar.push_back((t0 + t, world.radar_scan(&mut radar_rng, t0 + t)));
            stats.radar_scans += 1;
            next_radar += radar_ns;
        }
        if t >= next_cam && t < total_ns {
            pending.push(Snapshot {
                t_ns: t0 + t,
                scene: world.scene(),
                gt: world.ground_truth_msg(t0 + t),
                ego: world.ego_state(t0 + t),
            });
            next_cam += cam_ns;
        }
        if pending.len() == BATCH || (t >= total_ns && !pending.is_empty()) {
            let enc = encode_batch(&renderer, cfg, &pending)?;
            for (snap, e) in pending.iter().zip(enc) {
                while pending_radar.front().is_some_and(|(rt, _)| *rt <= snap.t_ns) {
                    if let Some((rt, scan)) = pending_radar.pop_front() {
                        w.write_to(ch_radar, rt, &scan)?;
                    }
                }
                let ts = Some(vpd_msgs::timestamp(snap.t_ns));
                w.write_to(ch_img, snap.t_ns, &e.image)?;
                w.write_to(
                    ch_cal,
                    snap.t_ns,
                    &vpd_msgs::foxglove::CameraCalibration {
                        timestamp: ts,
                        ..cal.clone()
                    },
                )?;
                let mut tf = tf.clone();
                tf.transforms[0].timestamp = ts;
                w.write_to(ch_tf, snap.t_ns, &tf)?;
                w.write_to(ch_mask, snap.t_ns, &e.mask)?;
                w.write_to(ch_box, snap.t_ns, &e.boxes)?;
                w.write_to(ch_gt, snap.t_ns, &snap.gt)?;
                w.write_to(ch_ego, snap.t_ns, &snap.ego)?;
                stats.frames += 1;
            }
            pending.clear();
            progress(stats.frames);
        }
        if t >= total_ns {
            for (rt, scan) in pending_radar.drain(..) {
                w.write_to(ch_radar, rt, &scan)?;
            }
            break;
        }
        let cmd = driver.command(&world, dt);
        world.step(dt, &cmd);
        t += CONTROL_NS;
        let secs = t as f64 * 1e-9;
        if stats.departed_at_s.is_none() && world.departed() {
            stats.departed_at_s = Some(secs);
        }
        if stats.collided_at_s.is_none() && world.collided() {
            stats.collided_at_s = Some(secs);
        }
    }
    let ws = w.finish()?;
    stats.bytes = ws.bytes;
    Ok(stats)
}

/// Frames a run of `cfg` writes.
pub fn total_frames(cfg: &SynthConfig) -> u64 {
    let cam_ns = (1e9 / cfg.camera_rate_hz).round() as u64;
    let total_ns = (cfg.duration_s * 1e9).round() as u64;
    total_ns.div_ceil(cam_ns.max(1)).max(1)
}

fn serde_json_like(c: &Camera) -> String {
    format!(
        "{{\"width\":{},\"height\":{},\"fx\":{},\"fy\":{},\"cx\":{},\"cy\":{},\"mount_x\":{},\"mount_height\":{},\"pitch\":{}}}",
        c.intrinsics.width, c.intrinsics.height, c.intrinsics.fx, c.intrinsics.fy, c.intrinsics.cx, c.intrinsics.cy, c.mount_x, c.mount_height, c.pitch
    )
}

fn encode_batch(renderer: &Renderer, cfg: &SynthConfig, snaps: &[Snapshot]) -> Result<Vec<Encoded>> {
    let (w, h) = (cfg.camera.intrinsics.width, cfg.camera.intrinsics.height);
    snaps
        .par_iter()
        .map_init(
            || (Frame::new(w, h), Vec::with_capacity(64 << 10)),
            |(frame, buf), snap| {
                renderer.render(&snap.scene, frame);
                let ts = Some(vpd_msgs::timestamp(snap.t_ns));
                buf.clear();
                let format = encode_image(frame, cfg.format, cfg.jpeg_quality, buf)?;
                let image = CompressedImage {
                    timestamp: ts,
                    frame_id: crate::camera::CAMERA_FRAME.into(),
                    data: buf.clone(),
                    format: format.into(),
                };
                let lead = snap.gt.lead_present || snap.scene.lead.is_some();
                let (mask, boxes) = frame_ground_truth(frame, snap.t_ns, lead);
                Ok(Encoded { image, mask, boxes })
            },
        )
        .collect()
}

/// A rendered frame's ground truth as messages: the lane mask (mono8) and the lead car's box
/// (when `lead`: the lead is on the road). One home for synth's logs and the closed loop's
/// `--record`, so a recorded run is a training log too.
pub fn frame_ground_truth(frame: &Frame, t_ns: u64, lead: bool) -> (RawImage, Boxes2D) {
    let ts = Some(vpd_msgs::timestamp(t_ns));
    let (w, h) = (frame.width, frame.height);
    let mask = RawImage {
        timestamp: ts,
        frame_id: crate::camera::CAMERA_FRAME.into(),
        width: w,
        height: h,
        encoding: "mono8".into(),
        step: w,
        data: frame.mask.clone(),
    };
    let boxes = Boxes2D {
        timestamp: ts,
        frame_id: crate::camera::CAMERA_FRAME.into(),
        image_width: w,
        image_height: h,
        boxes: frame
            .lead_box
            .filter(|_| lead)
            .map(|b| Box2D {
                x: b[0],
                y: b[1],
                w: b[2],
                h: b[3],
                class_id: 0,
                class_name: "car".into(),
                score: 1.0,
                source: BoxSource::GroundTruth as i32,
                track_id: 1,
                ..Default::default()
            })
            .into_iter()
            .collect(),
        model_sha256: String::new(),
    };
    (mask, boxes)
}

/// Encodes the frame's RGB as JPEG or PNG into `out`; returns the foxglove format string.
pub fn encode_image(
    frame: &Frame,
    format: ImageFormat,
    quality: u8,
    out: &mut Vec<u8>,
) -> Result<&'static str> {
    use image::ImageEncoder;
    match format {
        ImageFormat::Jpeg => {
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut *out, quality)
                .write_image(
                    &frame.rgb,
                    frame.width,
                    frame.height,
                    image::ExtendedColorType::Rgb8,
                )
                .map_err(|e| Error::Image(e.to_string()))?;
            Ok("jpeg")
        }
        ImageFormat::Png => {
            image::codecs::png::PngEncoder::new(&mut *out)
                .write_image(
                    &frame.rgb,
                    frame.width,
                    frame.height,
                    image::ExtendedColorType::Rgb8,
                )
                .map_err(|e| Error::Image(e.to_string()))?;
            Ok("png")
        }
    }
}

/// Render throughput at the camera's resolution: frames/s on one thread and on all of rayon's.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RenderBench {
    pub width: u32,
    pub height: u32,
    pub frames: u64,
    pub threads: usize,
    /// Frames per second of CPU time on one thread (the single-thread pass's own CPU time, so
    /// a busy machine does not skew it).
    pub frames_per_s_per_core: f64,
    /// Frames per wall-clock second of the single-thread pass.
    pub frames_per_s_single_wall: f64,
    /// Frames per wall-clock second with all of rayon's threads.
    pub frames_per_s: f64,
    pub with_lead_car: bool,
}

/// CPU time of the calling thread, ns (Linux: /proc/thread-self/schedstat), if known.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// Renders `frames` frames along track-a's first kilometre, once on this thread and once in
/// parallel.
pub fn bench_render(camera: Camera, frames: u64) -> Result<RenderBench> {
    let track = Arc::new(Track::builtin("track-a")?);
    let cfg = WorldConfig {
        camera,
        lead: Some((
            25.0,
            SpeedProfile {
                base: 18.0,
                amplitude: 0.0,
                period: 0.0,
            },
        )),
        ..Default::default()
    };
    let world = World::new(track.clone(), &cfg);
    let renderer = world.renderer.clone();
    let scenes: Vec<Scene> = (0..frames)
        .map(|i| {
            let s = (i as f64 * 7.3) % 1000.0;
            let p = track.pose_at(s, track.layout.lane_centre(1) + 0.5 * (i as f64 * 0.1).sin());
            let mut sc = world.scene();
            sc.ego = p;
            sc.ego_s = s;
            if let Some(l) = &mut sc.lead {
                l.pose = track.pose_at(s + 25.0, track.layout.lane_centre(1));
            }
            sc
        })
        .collect();
    let mut frame = Frame::new(camera.intrinsics.width, camera.intrinsics.height);
    renderer.render(&scenes[0], &mut frame);
    let t0 = std::time::Instant::now();
    let c0 = thread_cpu_ns();
    for sc in &scenes {
        renderer.render(sc, &mut frame);
    }
    let single = t0.elapsed().as_secs_f64();
    let cpu = match (c0, thread_cpu_ns()) {
        (Some(a), Some(b)) if b > a => (b - a) as f64 * 1e-9,
        _ => single,
    };
    let t1 = std::time::Instant::now();
    scenes.par_iter().for_each_init(
        || Frame::new(camera.intrinsics.width, camera.intrinsics.height),
        |f, sc| renderer.render(sc, f),
    );
    let par = t1.elapsed().as_secs_f64();
    Ok(RenderBench {
        width: camera.intrinsics.width,
        height: camera.intrinsics.height,
        frames,
        threads: rayon::current_num_threads(),
        frames_per_s_per_core: frames as f64 / cpu,
        frames_per_s_single_wall: frames as f64 / single,
        frames_per_s: frames as f64 / par,
        with_lead_car: true,
    })
}

#[cfg(test)]
mod tests {
    use super::Scenario;

    #[test]
    fn scenarios_parse_from_their_names_and_older_logs_spelling() {
        for s in [Scenario::Free, Scenario::CarFollowing] {
            assert_eq!(s.name().parse::<Scenario>().unwrap(), s);
        }
        assert_eq!(
            "CarFollowing".parse::<Scenario>().unwrap(),
            Scenario::CarFollowing
        );
        assert_eq!("Free".parse::<Scenario>().unwrap(), Scenario::Free);
        let e = "carfollowing".parse::<Scenario>().unwrap_err().to_string();
        assert!(e.contains("expected free or car-following"), "{e}");
    }
}
