//! `vpd infer`: one pass over a log. Every input message is copied through unchanged; each camera
//! frame gains /perception/lanes (vpd.LaneEstimate), /perception/lane_mask (PNG),
//! /perception/boxes (vpd.Boxes2D) and /perception/overlay (foxglove.ImageAnnotations), and the
//! model's sha256 goes into the output's metadata.
//!
//! Frames are taken in windows: decoded and post-processed in parallel (rayon), inferred in
//! batches (one model session per core by default), then averaged over 8 frames and written
//! strictly in frame order by a writing thread one window behind, so the output is the same for
//! the same input whatever the thread count.
use crate::camera::Camera;
use crate::detect::{self, DetectParams};
use crate::engine::{Engine, FrameOut};
use crate::lanes::{LaneGeometry, LaneParams};
use crate::perceiver::{EgoMotion, FrameTiming, KalmanSettings, LaneEstimator, LaneMessages, Perceiver};
use crate::runtime::{Model, ModelConventions, SessionOptions, INPUT_SIZE};
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use vpd_log::{ChannelId, LogReader, LogWriter, ReadFilter};
use vpd_msgs::foxglove::{
    points_annotation, CameraCalibration, Color, CompressedImage, FrameTransforms, ImageAnnotations, Point2,
    PointsAnnotation,
};
use vpd_msgs::topics;
use vpd_msgs::vpd::{Box2D, BoxSource, Boxes2D, EgoState, LaneEstimate, RadarScan};
use vpd_msgs::{timestamp, Schema};

#[derive(Debug, Clone)]
pub struct InferOptions {
    pub model: PathBuf,
    pub session: SessionOptions,
    /// Frames per inference call.
    pub batch: usize,
    /// Frames decoded and post-processed together.
    pub window: usize,
    /// Sessions of the model inferring parts of a window concurrently (each with
    /// `session.intra_threads` threads). 0 = chosen by [`Parallelism::plan`].
    pub sessions: usize,
    pub lanes: LaneParams,
    /// The estimate of offset and heading written as LaneEstimate.offset_m / heading_rad.
    pub estimator: LaneEstimator,
    /// Changes to the Kalman estimator's parameters, which are the model's `vpd.lane_estimator`,
    /// else KalmanParams' defaults.
    pub kalman: KalmanSettings,
    pub detect: DetectParams,
    /// Write the model input and raw outputs of the first `usize` frames as .npy files here.
    pub dump_raw: Option<(PathBuf, usize)>,
    /// The topics copied into the output and the log-time range of the run: only camera frames
    /// in the range are inferred, only messages of the chosen topics in the range are copied (the
    /// camera frames are read whether or not their topic is copied). Default: all of the log.
    pub select: vpd_log::copy::Selection,
}

impl InferOptions {
    pub fn new(model: impl Into<PathBuf>) -> InferOptions {
        InferOptions {
            model: model.into(),
            session: SessionOptions::default(),
            batch: 1,
            window: 64,
            sessions: 0,
            lanes: LaneParams::default(),
            estimator: LaneEstimator::default(),
            kalman: KalmanSettings::default(),
            detect: DetectParams::default(),
            dump_raw: None,
            select: vpd_log::copy::Selection::default(),
        }
    }
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct SkippedFrame {
    pub frame: usize,
    pub log_time: u64,
    pub error: String,
}

/// A frame whose model outputs held a NaN or an infinity (see [`crate::engine::NonFinite`] for
/// what replaced them).
#[derive(Debug, Clone, serde::Serialize)]
pub struct NonFiniteFrame {
    pub frame: usize,
    pub log_time: u64,
    /// The outputs, comma-separated: lane_logits, heading, road_type, detections.
    pub outputs: String,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct InferReport {
    pub frames: usize,
    pub processed: usize,
    pub skipped: Vec<SkippedFrame>,
    /// Frames with non-finite model outputs: processed, with those outputs replaced (the last
    /// finite heading and road type held, the lane fit invalid, such boxes dropped).
    pub non_finite: Vec<NonFiniteFrame>,
    /// Frames where two ego-lane lines were found.
    pub lanes_valid: usize,
    pub seconds: f64,
    pub fps: f64,
    /// Mean per-frame stage times, milliseconds.
    pub decode_ms: f64,
    pub inference_ms: f64,
    pub postprocess_ms: f64,
    /// Model sessions and intra-op threads each.
    pub parallelism: Parallelism,
    pub model_sha256: String,
    /// The model's `vpd.precision` ("fp32" unless the file says otherwise).
    pub model_precision: String,
    /// Where the camera model came from.
    pub camera: String,
    pub output: PathBuf,
}

/// The camera of a log: its first calibration and the base_link -> camera transform in /tf, or
/// vpd-sim's default camera when the log has none (then the lane geometry is only as good as
/// that guess).
pub fn log_camera(r: &LogReader) -> Result<(Camera, String)> {
    let names: Vec<String> = r.topics()?.into_iter().map(|(t, _)| t).collect();
    let has = |t: &str| names.iter().any(|n| n == t);
    if !has(topics::CAMERA_CALIBRATION) {
        return Ok((
            Camera::default_front(),
            "default (no /camera/front/calibration in the log)".into(),
        ));
    }
    let calib = r.read::<CameraCalibration>(topics::CAMERA_CALIBRATION, &ReadFilter::default())?;
    let Some((t_cal, calib)) = calib.into_iter().next() else {
        return Ok((
            Camera::default_front(),
            "default (empty /camera/front/calibration)".into(),
        ));
    };
    let mut tf = None;
    if has(topics::TF) {
        for (_, m) in r.read::<FrameTransforms>(topics::TF, &ReadFilter::default())? {
            for t in m.transforms {
                let matches = if calib.frame_id.is_empty() {
                    t.child_frame_id.contains("camera")
                } else {
                    t.child_frame_id == calib.frame_id
                };
                if matches && tf.is_none() {
                    tf = Some(t);
                }
            }
        }
    }
    let Some(tf) = tf else {
        return Err(Error::Input {
            path: r.path().to_path_buf(),
            message: format!(
                "/tf has no transform to the camera frame {:?} of /camera/front/calibration (log_time {t_cal}): expected base_link -> camera with height and pitch",
                calib.frame_id
            ),
        });
    };
    let cam = crate::camera::from_msgs(&calib, &tf).map_err(|m| Error::Input {
        path: r.path().to_path_buf(),
        message: format!("camera calibration at log_time {t_cal}: {m}"),
    })?;
    let src = format!(
        "{} + /tf {} -> {}",
        topics::CAMERA_CALIBRATION,
        tf.parent_frame_id,
        tf.child_frame_id
    );
    Ok((cam, src))
}

/// Registers a channel for an input topic by its schema name (None: not a vpd schema).
fn channel_like(w: &mut LogWriter, topic: &str, schema: &str) -> Result<Option<ChannelId>> {
    use vpd_msgs::foxglove as f;
    use vpd_msgs::vpd as v;
    macro_rules! by_name {
        ($($t:ty),*) => {
            $(if schema == <$t as Schema>::NAME { return Ok(Some(w.channel::<$t>(topic)?)); })*
        };
    }
    by_name!(
        f::CompressedImage,
        f::RawImage,
        f::CameraCalibration,
        f::FrameTransforms,
        f::ImageAnnotations,
        v::RadarScan,
        v::EgoState,
        v::GroundTruth,
        v::Boxes2D,
        v::LaneEstimate,
        v::ControlCommand,
        v::ControlPlan
    );
    Ok(None)
}

struct Pending {
    log_time: u64,
    ch: ChannelId,
    publish_time: u64,
    data: Vec<u8>,
}

struct Frame {
    index: usize,
    log_time: u64,
    msg: CompressedImage,
}

/// The writing side of `vpd infer`: it runs on its own thread, one window behind the inference,
/// so writing and compressing the output overlaps the next window's model runs.
struct Sink {
    input: PathBuf,
    writer: LogWriter,
    geom: Arc<LaneGeometry>,
    conventions: ModelConventions,
    ch_lanes: ChannelId,
    ch_mask: ChannelId,
    ch_boxes: ChannelId,
    ch_overlay: ChannelId,
    perceiver: Perceiver,
    messages: LaneMessages,
    /// The last finite road-type probabilities (uniform before the first).
    last_road_type: [f64; crate::runtime::ROAD_TYPES],
    radar: Vec<(u64, RadarScan)>,
    /// /ego/state, in log-time order (the Kalman estimator predicts with it).
    ego: Vec<(u64, EgoMotion)>,
    report: InferReport,
    size_checked: bool,
}

/// One window, from the inference to the sink: the other topics' messages up to its last frame,
/// its frames and their results.
struct Window {
    pending: Vec<Pending>,
    frames: Vec<Frame>,
    results: Vec<std::result::Result<FrameOut, String>>,
}

#[derive(Default)]
struct Dump {
    dir: PathBuf,
    max: usize,
    n: usize,
    image: Vec<f32>,
    lane_logits: Vec<f32>,
    heading: Vec<f32>,
    road_type: Vec<f32>,
    detections: Vec<f32>,
    log_time: Vec<u64>,
}

/// How the cores are shared between model sessions and each session's intra-op threads.
///
/// Batch work wants throughput, and these models are small: one session per core with one thread
/// each (frames split between them) runs 1.9-2x one core, while one session with two intra-op
/// threads runs 1.3x (the per-operator work is too short to split well; `vpd bench perception`
/// measures both). So by default every core gets its own single-threaded session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Parallelism {
    pub sessions: usize,
    pub threads_per_session: usize,
}

impl Parallelism {
    /// `threads` and `sessions` as the user gave them (0 = choose) on a machine of `cores`.
    pub fn plan(threads: usize, sessions: usize, cores: usize) -> Parallelism {
        let cores = cores.max(1);
        let (sessions, threads_per_session) = match (sessions, threads) {
            (0, 0) => (cores, 1),
            (0, t) => ((cores / t).max(1), t),
            (s, 0) => (s, (cores / s).max(1)),
            (s, t) => (s, t),
        };
        Parallelism {
            sessions,
            threads_per_session,
        }
    }

    /// Loads the plan's sessions of the model at `path`: the first and the others, each with
    /// `threads_per_session` intra-op threads (the rest of `session` as given).
    pub fn load(&self, path: &Path, session: &SessionOptions) -> Result<(Model, Vec<Model>)> {
        let session = SessionOptions {
            intra_threads: self.threads_per_session,
            ..session.clone()
        };
        let first = Model::load(path, &session)?;
        let extra = (1..self.sessions)
            .map(|_| Model::load(path, &session))
            .collect::<Result<Vec<_>>>()?;
        Ok((first, extra))
    }

    /// The plan for this machine.
    pub fn for_this_machine(threads: usize, sessions: usize) -> Parallelism {
        Parallelism::plan(
            threads,
            sessions,
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        )
    }
}

/// Runs the model over every camera frame of `input` and writes `output`.
pub fn infer_log(
    input: &Path,
    output: &Path,
    opts: &InferOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<InferReport> {
    let t_start = Instant::now();
    let plan = Parallelism::for_this_machine(opts.session.intra_threads, opts.sessions);
    let (model, extra) = plan.load(&opts.model, &opts.session)?;
    let r = LogReader::open(input)?;
    let topic_list = r.topics()?;
    if !topic_list.iter().any(|(t, _)| t == topics::CAMERA_FRONT) {
        return Err(Error::Input {
            path: input.to_path_buf(),
            message: format!(
                "no {} topic: expected camera frames (foxglove.CompressedImage)",
                topics::CAMERA_FRONT
            ),
        });
    }
    // The topics to copy and the range, resolved against the log's first message.
    let mut read_filter = vpd_log::copy::resolve(input, &r, &opts.select)?;
    let range = (read_filter.start, read_filter.end);
    if !read_filter.topics.is_empty() && !read_filter.topics.iter().any(|t| t == topics::CAMERA_FRONT) {
        read_filter.topics.push(topics::CAMERA_FRONT.to_string());
    }
    let (camera, camera_src) = log_camera(&r)?;
    let radar = if topic_list.iter().any(|(t, _)| t == topics::RADAR_FRONT) {
        r.read::<RadarScan>(topics::RADAR_FRONT, &ReadFilter::default())?
    } else {
        Vec::new()
    };
    let mut ego: Vec<(u64, EgoMotion)> = if topic_list.iter().any(|(t, _)| t == topics::EGO_STATE) {
        r.read::<EgoState>(topics::EGO_STATE, &ReadFilter::default())?
            .into_iter()
            .map(|(t, e)| (t, EgoMotion::from(&e)))
            .collect()
    } else {
        Vec::new()
    };
    ego.sort_by_key(|(t, _)| *t);
    let estimator = if opts.estimator == LaneEstimator::Kalman && ego.is_empty() {
        tracing::warn!(
            "{}: no {} topic: the lane estimate falls back from kalman to the paper's 8-frame average",
            input.display(),
            topics::EGO_STATE
        );
        "paper (no /ego/state)".to_string()
    } else {
        opts.estimator.to_string()
    };
    let kalman = opts
        .kalman
        .apply(model.conventions().lane_estimator.unwrap_or_default())
        .map_err(|message| Error::Model {
            path: opts.model.clone(),
            message,
        })?;
    let sha = model.sha256().to_string();
    let precision = model.conventions().precision.clone();
    let conventions = serde_json::to_string(model.conventions()).unwrap_or_default();
    let geom = LaneGeometry::new(&camera, opts.lanes.clone());
    let mut engine = Engine::new(model, geom, opts.detect, opts.batch).with_sessions(extra);
    engine.keep_raw = opts.dump_raw.is_some();

    let mut writer = LogWriter::create(output)?;
    let mut channels: BTreeMap<String, Option<ChannelId>> = BTreeMap::new();
    for (t, schema) in topic_list.iter().filter(|(t, _)| opts.select.wants(t)) {
        let ch = channel_like(&mut writer, t, schema)?;
        if ch.is_none() {
            tracing::warn!(
                "{}: topic {t} has schema {schema:?}, which vpd does not know; not copied",
                input.display()
            );
        }
        channels.insert(t.clone(), ch);
    }
    for m in r.metadata()? {
        writer.metadata(&m.name, m.metadata)?;
    }
    let mut meta = BTreeMap::new();
    meta.insert("model_path".to_string(), opts.model.display().to_string());
    meta.insert("model_sha256".to_string(), sha.clone());
    meta.insert("precision".to_string(), precision.clone());
    meta.insert("model_conventions".to_string(), conventions);
    meta.insert("camera".to_string(), camera_src.clone());
    meta.insert("input".to_string(), input.display().to_string());
    meta.insert("vpd_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    meta.insert("lane_params".to_string(), format!("{:?}", opts.lanes));
    meta.insert("lane_estimator".to_string(), estimator);
    if opts.estimator == LaneEstimator::Kalman {
        meta.insert(
            "kalman_params".to_string(),
            serde_json::to_string(&kalman).unwrap_or_default(),
        );
    }
    if let Some(s) = range.0 {
        meta.insert("start_ns".to_string(), s.to_string());
    }
    if let Some(e) = range.1 {
        meta.insert("end_ns".to_string(), e.to_string());
    }
    if !opts.select.topics.is_empty() || !opts.select.exclude.is_empty() {
        meta.insert("topics".to_string(), opts.select.topics.join(","));
        meta.insert("exclude_topics".to_string(), opts.select.exclude.join(","));
    }
    meta.insert("batch".to_string(), opts.batch.to_string());
    meta.insert("sessions".to_string(), plan.sessions.to_string());
    meta.insert(
        "threads_per_session".to_string(),
        plan.threads_per_session.to_string(),
    );
    writer.metadata("perception", meta)?;
    let ch_lanes = writer.channel::<LaneEstimate>(topics::PERCEPTION_LANES)?;
    let ch_mask = writer.channel::<CompressedImage>(topics::PERCEPTION_LANE_MASK)?;
    let ch_boxes = writer.channel::<Boxes2D>(topics::PERCEPTION_BOXES)?;
    let ch_overlay = writer.channel::<ImageAnnotations>(topics::PERCEPTION_OVERLAY)?;

    let mut sink = Sink {
        input: input.to_path_buf(),
        geom: engine.geometry_shared(),
        conventions: engine.model().conventions().clone(),
        writer,
        ch_lanes,
        ch_mask,
        ch_boxes,
        ch_overlay,
        perceiver: Perceiver::new(opts.estimator, opts.lanes.average, kalman),
        messages: LaneMessages::default(),
        last_road_type: [1.0 / crate::runtime::ROAD_TYPES as f64; crate::runtime::ROAD_TYPES],
        radar,
        ego,
        report: InferReport {
            frames: 0,
            processed: 0,
            skipped: Vec::new(),
            non_finite: Vec::new(),
            lanes_valid: 0,
            seconds: 0.0,
            fps: 0.0,
            decode_ms: 0.0,
            inference_ms: 0.0,
            postprocess_ms: 0.0,
            parallelism: plan,
            model_sha256: sha,
            model_precision: precision,
            camera: camera_src,
            output: output.to_path_buf(),
        },
        size_checked: false,
    };
    let mut dump = opts.dump_raw.as_ref().map(|(d, n)| Dump {
        dir: d.clone(),
        max: *n,
        ..Default::default()
    });
    let window = opts.window.max(1);
    let (mut frames_seen, mut unreadable) = (0usize, Vec::<SkippedFrame>::new());
    // One window in flight: the sink writes window k while the engine runs window k + 1.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Window>(1);
    let (sink, read) = std::thread::scope(|scope| {
        let writer_thread = scope.spawn(move || -> Result<Sink> {
            for w in rx {
                sink.write_window(w)?;
            }
            Ok(sink)
        });
        let mut pending: Vec<Pending> = Vec::new();
        let mut frames: Vec<Frame> = Vec::new();
        let mut run_window = |pending: &mut Vec<Pending>, frames: &mut Vec<Frame>| -> Result<bool> {
            let data: Vec<&[u8]> = frames.iter().map(|f| f.msg.data.as_slice()).collect();
            let results = if data.is_empty() {
                Vec::new()
            } else {
                engine.run(&data)?
            };
            if let Some(d) = &mut dump {
                d.take(&engine, frames, &results);
            }
            progress(results.len());
            let w = Window {
                pending: std::mem::take(pending),
                frames: std::mem::take(frames),
                results,
            };
            // A closed channel means the sink stopped on an error, which its join reports.
            Ok(tx.send(w).is_ok())
        };
        let read = r
            .visit(&read_filter, |m| {
                if let Some(Some(ch)) = channels.get(m.topic()) {
                    pending.push(Pending {
                        log_time: m.log_time,
                        ch: *ch,
                        publish_time: m.publish_time,
                        data: m.data.to_vec(),
                    });
                }
                if m.topic() == topics::CAMERA_FRONT {
                    let index = frames_seen;
                    frames_seen += 1;
                    match <CompressedImage as prost::Message>::decode(m.data) {
                        Ok(msg) => frames.push(Frame {
                            index,
                            log_time: m.log_time,
                            msg,
                        }),
                        Err(e) => {
                            let error = format!("not a foxglove.CompressedImage: {e}");
                            tracing::warn!(
                                "{}: frame {index} (log_time {}): {error}; frame skipped",
                                input.display(),
                                m.log_time
                            );
                            unreadable.push(SkippedFrame {
                                frame: index,
                                log_time: m.log_time,
                                error,
                            });
                        }
                    }
                    if frames.len() >= window {
                        match run_window(&mut pending, &mut frames) {
                            Ok(true) => {}
                            // The sink has stopped: its join below says why.
                            Ok(false) => return ControlFlow::Break(None),
                            Err(e) => return ControlFlow::Break(Some(e)),
                        }
                    }
                }
                ControlFlow::Continue(())
            })
            .map_err(Error::Log)
            .and_then(|flow| match flow {
                ControlFlow::Continue(()) => run_window(&mut pending, &mut frames).map(|_| ()),
                ControlFlow::Break(None) => Ok(()),
                ControlFlow::Break(Some(e)) => Err(e),
            });
        drop(tx);
        let sink = writer_thread
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
        (sink, read)
    });
    // The sink's error first: a read that stopped early stopped because of it.
    let sink = sink?;
    read?;
    if frames_seen == 0 && (range.0.is_some() || range.1.is_some()) {
        // Nothing to infer: an error, and the unfinished output is removed with the writer.
        return Err(Error::Input {
            path: input.to_path_buf(),
            message: format!(
                "no {} frame in log time [{}, {}) ns: expected a range that holds camera frames",
                topics::CAMERA_FRONT,
                range.0.map_or("start".to_string(), |t| t.to_string()),
                range.1.map_or("end".to_string(), |t| t.to_string()),
            ),
        });
    }
    if let Some(d) = &dump {
        d.write()?;
    }
    let Sink {
        writer, mut report, ..
    } = sink;
    writer.finish()?;
    report.frames = frames_seen;
    report.skipped.extend(unreadable);
    report.skipped.sort_by_key(|s| s.frame);
    let p = report.processed.max(1) as f64;
    report.decode_ms /= p;
    report.inference_ms /= p;
    report.postprocess_ms /= p;
    report.seconds = t_start.elapsed().as_secs_f64();
    report.fps = report.processed as f64 / report.seconds;
    Ok(report)
}

impl Dump {
    /// Keeps the model input and raw outputs of the window's valid frames, up to `max` in all.
    fn take(&mut self, engine: &Engine, frames: &[Frame], results: &[std::result::Result<FrameOut, String>]) {
        let outs = engine.last_outputs();
        let take = outs.n.min(self.max - self.n);
        if take == 0 {
            return;
        }
        const F: usize = 3 * INPUT_SIZE * INPUT_SIZE;
        const P: usize = INPUT_SIZE * INPUT_SIZE;
        self.image.extend_from_slice(&engine.last_input()[..take * F]);
        self.lane_logits.extend_from_slice(&outs.lane_logits[..take * P]);
        self.heading.extend_from_slice(&outs.heading[..take]);
        self.road_type.extend_from_slice(&outs.road_type[..take * 3]);
        self.detections
            .extend_from_slice(&outs.detections[..take * 18 * 225]);
        self.log_time.extend(
            frames
                .iter()
                .zip(results)
                .filter(|(_, r)| r.is_ok())
                .map(|(f, _)| f.log_time)
                .take(take),
        );
        self.n += take;
    }
}

impl Sink {
    fn skip(&mut self, frame: usize, log_time: u64, error: String) {
        tracing::warn!(
            "{}: frame {frame} (log_time {log_time}): {error}; frame skipped",
            self.input.display()
        );
        self.report.skipped.push(SkippedFrame {
            frame,
            log_time,
            error,
        });
    }

    fn write_window(&mut self, w: Window) -> Result<()> {
        // The copied messages interleaved with each frame's outputs, so that the output is in
        // log-time order as the input is (`vpd doctor` warns on a file that is not).
        let mut pending = w.pending.into_iter().peekable();
        for (f, res) in w.frames.iter().zip(w.results) {
            while let Some(p) = pending.next_if(|p| p.log_time <= f.log_time) {
                self.writer.write_raw(p.ch, p.log_time, p.publish_time, &p.data)?;
            }
            match res {
                Ok(out) => self.write_frame(f, &out)?,
                Err(e) => self.skip(f.index, f.log_time, e),
            }
        }
        for p in pending {
            self.writer.write_raw(p.ch, p.log_time, p.publish_time, &p.data)?;
        }
        Ok(())
    }

    fn write_frame(&mut self, f: &Frame, out: &FrameOut) -> Result<()> {
        let t = f.log_time;
        let cam = &self.geom.camera_source_size;
        if !self.size_checked {
            self.size_checked = true;
            if (out.info.width, out.info.height) != *cam {
                tracing::warn!(
                    "{}: frame {} (log_time {t}) is {}x{} but the calibration is for {}x{}: the lane geometry assumes the calibration describes the frames",
                    self.input.display(), f.index, out.info.width, out.info.height, cam.0, cam.1
                );
            }
        }
        let ts = Some(timestamp(t));
        let geom = Arc::clone(&self.geom);
        let l = &out.lanes;
        self.report.processed += 1;
        self.report.decode_ms += out.decode_ms;
        self.report.inference_ms += out.inference_ms;
        self.report.postprocess_ms += out.postprocess_ms;
        if out.non_finite.any() {
            if self.report.non_finite.is_empty() {
                tracing::warn!(
                    "{}: frame {} (log_time {t}): the model's {} held NaN or infinity; not written (the last finite heading and road type are kept, lanes from such logits are invalid, such boxes dropped)",
                    self.input.display(),
                    f.index,
                    out.non_finite.names()
                );
            }
            self.report.non_finite.push(NonFiniteFrame {
                frame: f.index,
                log_time: t,
                outputs: out.non_finite.names(),
            });
        }
        if out.road_type.iter().all(|v| v.is_finite()) {
            self.last_road_type = out.road_type;
        }
        let ego = latest_before(&self.ego, t);
        let p = self.perceiver.update(t, l, out.heading_rad, ego);
        if p.valid {
            self.report.lanes_valid += 1;
        }
        let timing = FrameTiming {
            decode_ms: out.decode_ms,
            inference_ms: out.inference_ms,
            postprocess_ms: out.postprocess_ms,
        };
        let est = self.messages.message(t, l, &p, &self.last_road_type, timing);
        self.writer.write_to(self.ch_lanes, t, &est)?;

        let frame_id = f.msg.frame_id.clone();
        self.writer.write_to(
            self.ch_mask,
            t,
            &CompressedImage {
                timestamp: ts,
                frame_id: frame_id.clone(),
                data: out.mask_png.clone(),
                format: "png".into(),
            },
        )?;

        // Boxes in the original frame's pixels.
        let (w, h) = (out.info.width as f64, out.info.height as f64);
        let (sx, sy) = (w / INPUT_SIZE as f64, h / INPUT_SIZE as f64);
        let scan = nearest_scan(&self.radar, t, 100_000_000);
        let assoc = match scan {
            Some(s) => detect::associate(&out.boxes, &geom.camera, &s.targets, &DetectParams::default()),
            None => vec![None; out.boxes.len()],
        };
        let conv = &self.conventions;
        let boxes: Vec<Box2D> = out
            .boxes
            .iter()
            .zip(&assoc)
            .map(|(b, a)| {
                let target = a.and_then(|i| scan.map(|s| &s.targets[i]));
                Box2D {
                    x: b.x * sx,
                    y: b.y * sy,
                    w: b.w * sx,
                    h: b.h * sy,
                    class_id: b.class_id,
                    class_name: conv
                        .class_names
                        .get(b.class_id as usize)
                        .cloned()
                        .unwrap_or_default(),
                    score: b.score,
                    source: BoxSource::Model as i32,
                    track_id: 0,
                    radar_target_id: target.map_or(0, |t| t.id),
                    radar_range_m: target.map_or(0.0, |t| t.range_m),
                }
            })
            .collect();
        let sha = self.report.model_sha256.clone();
        let mut ann = ImageAnnotations::default();
        let box_color = Color {
            r: 1.0,
            g: 0.3,
            b: 0.1,
            a: 1.0,
        };
        for b in &boxes {
            let pts = [
                (b.x, b.y),
                (b.x + b.w, b.y),
                (b.x + b.w, b.y + b.h),
                (b.x, b.y + b.h),
            ];
            ann.points.push(PointsAnnotation {
                timestamp: ts,
                r#type: points_annotation::Type::LineLoop as i32,
                points: pts.iter().map(|&(x, y)| Point2 { x, y }).collect(),
                outline_color: Some(box_color),
                thickness: 2.0,
                ..Default::default()
            });
        }
        if l.valid {
            let lane_color = Color {
                r: 0.1,
                g: 1.0,
                b: 0.3,
                a: 1.0,
            };
            for line in [&l.left, &l.right] {
                let mut pts = Vec::new();
                let mut x = line.x_min.max(geom.params.x_min_m);
                while x <= line.x_max {
                    if let Some((u, v)) = geom.camera.ground_to_image(x, line.y(x)) {
                        pts.push(Point2 {
                            x: (u + 0.5) * sx - 0.5,
                            y: (v + 0.5) * sy - 0.5,
                        });
                    }
                    x += 0.5;
                }
                ann.points.push(PointsAnnotation {
                    timestamp: ts,
                    r#type: points_annotation::Type::LineStrip as i32,
                    points: pts,
                    outline_color: Some(lane_color),
                    thickness: 2.0,
                    ..Default::default()
                });
            }
        }
        self.writer.write_to(
            self.ch_boxes,
            t,
            &Boxes2D {
                timestamp: ts,
                frame_id,
                image_width: w as u32,
                image_height: h as u32,
                boxes,
                model_sha256: sha,
            },
        )?;
        self.writer.write_to(self.ch_overlay, t, &ann)?;
        Ok(())
    }
}

/// The last entry at or before `t` of a time-sorted list (the ego state a frame was taken in).
fn latest_before<T>(v: &[(u64, T)], t: u64) -> Option<&T> {
    let i = v.partition_point(|(ti, _)| *ti <= t);
    (i > 0).then(|| &v[i - 1].1)
}

fn nearest_scan(scans: &[(u64, RadarScan)], t: u64, max_dt: u64) -> Option<&RadarScan> {
    let i = scans.partition_point(|(st, _)| *st < t);
    [i.checked_sub(1), Some(i)]
        .into_iter()
        .flatten()
        .filter_map(|j| scans.get(j))
        .filter(|(st, _)| st.abs_diff(t) <= max_dt)
        .min_by_key(|(st, _)| st.abs_diff(t))
        .map(|(_, s)| s)
}

impl Dump {
    fn write(&self) -> Result<()> {
        std::fs::create_dir_all(&self.dir).map_err(|source| Error::Io {
            path: self.dir.clone(),
            source,
        })?;
        let n = self.n;
        let s = INPUT_SIZE;
        write_npy(
            &self.dir.join("image.npy"),
            "<f4",
            &[n, 3, s, s],
            bytes_f32(&self.image),
        )?;
        write_npy(
            &self.dir.join("lane_logits.npy"),
            "<f4",
            &[n, 1, s, s],
            bytes_f32(&self.lane_logits),
        )?;
        write_npy(
            &self.dir.join("heading.npy"),
            "<f4",
            &[n, 1],
            bytes_f32(&self.heading),
        )?;
        write_npy(
            &self.dir.join("road_type.npy"),
            "<f4",
            &[n, 3],
            bytes_f32(&self.road_type),
        )?;
        write_npy(
            &self.dir.join("detections.npy"),
            "<f4",
            &[n, 18, 15, 15],
            bytes_f32(&self.detections),
        )?;
        let lt: Vec<u8> = self.log_time.iter().flat_map(|t| t.to_le_bytes()).collect();
        write_npy(&self.dir.join("log_time.npy"), "<u8", &[n], lt)
    }
}

fn bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A NumPy .npy file (format 1.0), written atomically.
pub fn write_npy(path: &Path, descr: &str, shape: &[usize], data: Vec<u8>) -> Result<()> {
    use std::io::Write;
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let (atomic, mut file) = vpd_log::AtomicFile::create(path)?;
    file.write_all(b"\x93NUMPY\x01\x00").map_err(io)?;
    file.write_all(&(header.len() as u16).to_le_bytes()).map_err(io)?;
    file.write_all(header.as_bytes()).map_err(io)?;
    file.write_all(&data).map_err(io)?;
    atomic.commit(file)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_radar_scan_within_tolerance() {
        let scans: Vec<(u64, RadarScan)> = [100u64, 200, 300]
            .iter()
            .map(|&t| {
                (
                    t,
                    RadarScan {
                        frame_id: t.to_string(),
                        ..Default::default()
                    },
                )
            })
            .collect();
        let id = |t, dt| nearest_scan(&scans, t, dt).map(|s| s.frame_id.clone());
        assert_eq!(id(190, 50), Some("200".into()));
        assert_eq!(id(260, 50), Some("300".into()));
        assert_eq!(id(100, 0), Some("100".into()));
        assert_eq!(id(500, 50), None);
        assert_eq!(nearest_scan(&[], 5, 50).map(|_| ()), None);
    }

    #[test]
    fn npy_header_is_aligned() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npy");
        write_npy(&p, "<f4", &[2, 3], bytes_f32(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0])).unwrap();
        let b = std::fs::read(&p).unwrap();
        assert_eq!(&b[..6], b"\x93NUMPY");
        let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        assert!(std::str::from_utf8(&b[10..10 + hlen])
            .unwrap()
            .contains("'shape': (2, 3)"));
        assert_eq!(b.len(), 10 + hlen + 24);
    }
}
