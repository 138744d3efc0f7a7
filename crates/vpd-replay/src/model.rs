//! Model perception for the closed loop: MTUNet (through vpd-perception's ONNX Runtime session) on
//! each rendered frame, then the paper's lane post-processing and vpd-perception's [`Perceiver`]
//! (the 8-frame average or the Kalman filter with the plant's speed and yaw rate), as `vpd infer`
//! does for a log. The model must take 228 x 228 frames (the camera renders at that size).
//! `--perception mask` is the same path with the frame's ground-truth lane mask in place of the
//! model's.

use crate::closed::{Estimate, FramePerception};
use crate::{Error, Result};
use std::path::Path;
use std::time::Instant;
use vpd_perception::lanes::{self, LaneGeometry, LaneParams, LaneScratch};
use vpd_perception::perceiver::{
    EgoMotion, FrameTiming, KalmanSettings, LaneEstimator, LaneMessages, Perceived, Perceiver,
};
use vpd_perception::runtime::{Model, Outputs, SessionOptions, INPUT_SIZE};
use vpd_sim::render::Frame;
use vpd_sim::CameraMsgs;

pub struct ModelPerception {
    /// None: the frame's ground-truth mask is the segmentation (`--perception mask`).
    model: Option<Model>,
    geom: LaneGeometry,
    scratch: LaneScratch,
    perceiver: Perceiver,
    input: Vec<f32>,
    out: Outputs,
    /// The last frame, for `lane_message`.
    last: (lanes::FrameLanes, Perceived, FrameTiming),
    messages: LaneMessages,
    /// Give the controllers the heading of the fitted lane lines (when two lines were found)
    /// instead of the pose head's: for models whose pose head is weak.
    pub line_heading: bool,
}

impl ModelPerception {
    /// Loads `path` for frames of `camera` (the world's camera).
    /// `kalman`: changes to the estimator's parameters (the model's, else the defaults).
    pub fn load(
        path: &Path,
        camera: &vpd_sim::Camera,
        estimator: LaneEstimator,
        kalman: &KalmanSettings,
    ) -> Result<Self> {
        let model = Model::load(path, &SessionOptions::default())
            .map_err(|e| Error::Config(format!("--model {}: {e}", path.display())))?;
        Self::new(Some(model), camera, estimator, kalman)
    }

    /// The ground-truth lane mask of each frame in place of a model (`--perception mask`), with
    /// the estimator's default parameters changed by `kalman`.
    pub fn ground_truth_mask(
        camera: &vpd_sim::Camera,
        estimator: LaneEstimator,
        kalman: &KalmanSettings,
    ) -> Result<Self> {
        Self::new(None, camera, estimator, kalman)
    }

    fn new(
        model: Option<Model>,
        camera: &vpd_sim::Camera,
        estimator: LaneEstimator,
        kalman: &KalmanSettings,
    ) -> Result<Self> {
        if camera.intrinsics.width as usize != INPUT_SIZE || camera.intrinsics.height as usize != INPUT_SIZE {
            return Err(Error::Config(format!(
                "frame perception renders {INPUT_SIZE}x{INPUT_SIZE} frames; the camera is {}x{}",
                camera.intrinsics.width, camera.intrinsics.height
            )));
        }
        // Through the messages the recording writes (not Camera::mounted), so that `vpd infer` on
        // a record builds the same camera, to the bit, as the loop that recorded it.
        let cal = camera.calibration(0);
        let tf = camera.transform(0);
        let t = tf
            .transforms
            .first()
            .ok_or_else(|| Error::Config("camera has no transform".into()))?;
        let cam =
            vpd_perception::camera::from_msgs(&cal, t).map_err(|e| Error::Config(format!("camera: {e}")))?;
        let params = LaneParams::default();
        let base = model
            .as_ref()
            .and_then(|m| m.conventions().lane_estimator)
            .unwrap_or_default();
        let kalman = kalman.apply(base).map_err(Error::Config)?;
        let perceiver = Perceiver::new(estimator, params.average, kalman);
        Ok(ModelPerception {
            scratch: LaneScratch::new(&params),
            geom: LaneGeometry::new(&cam, params),
            model,
            perceiver,
            input: vec![0.0; 3 * INPUT_SIZE * INPUT_SIZE],
            out: Outputs::default(),
            last: Default::default(),
            messages: LaneMessages::default(),
            line_heading: false,
        })
    }
}

impl FramePerception for ModelPerception {
    fn perceive(
        &mut self,
        frame: &Frame,
        t_ns: u64,
        ego: &EgoMotion,
    ) -> std::result::Result<Estimate, String> {
        let t0 = Instant::now();
        let mut non_finite = false;
        let (l, pose, inference_ms) = match &mut self.model {
            Some(model) => {
                vpd_perception::preprocess::rgb_to_planar(&frame.rgb, &mut self.input);
                model
                    .run(&self.input, 1, &mut self.out)
                    .map_err(|e| e.to_string())?;
                let inference_ms = t0.elapsed().as_secs_f64() * 1e3;
                let (l, pose, nf) = vpd_perception::engine::fit_frame(
                    &self.out,
                    0,
                    &self.geom,
                    &mut self.scratch,
                    model.conventions(),
                );
                non_finite = nf.any();
                (l, pose, inference_ms)
            }
            // No pose head: the estimator goes by the lines alone.
            None => (
                lanes::process_mask(&self.geom, &mut self.scratch, &frame.mask),
                f64::NAN,
                0.0,
            ),
        };
        let p = self.perceiver.update(t_ns, &l, pose, Some(ego));
        // --line-heading: the fitted lines' heading of this frame for the paper's estimator
        // (the Kalman filter already uses both headings).
        let heading = if self.line_heading && self.perceiver.estimator == LaneEstimator::Paper && l.valid {
            l.heading_lines_rad
        } else {
            p.heading_rad
        };
        let postprocess_ms = t0.elapsed().as_secs_f64() * 1e3 - inference_ms;
        let timing = FrameTiming {
            decode_ms: 0.0,
            inference_ms,
            postprocess_ms,
        };
        // The message says what the controllers got.
        let got = Perceived {
            heading_rad: heading,
            ..p
        };
        self.last = (l, got, timing);
        Ok(Estimate {
            valid: p.valid,
            heading_rad: heading,
            offset_m: p.offset_m,
            curvature_0: p.curvature_0,
            curvature_10: p.curvature_10,
            // For the curve-speed limit: the sharpest corner seen ahead of the car (a corner
            // shows first at the lines' far end) and not yet reached; without the Kalman
            // estimator, this frame's lines at their far end (none from a frame without a lane).
            curvature_ahead: match (p.curvature_ahead, p.valid) {
                (k, _) if k.is_finite() => k,
                (_, true) => l.curvature_far,
                _ => f64::NAN,
            },
            inference_ms,
            postprocess_ms,
            non_finite,
        })
    }

    fn model_sha256(&self) -> Option<String> {
        self.model.as_ref().map(|m| m.sha256().to_string())
    }

    fn lane_message(&mut self, t_ns: u64) -> Option<vpd_msgs::vpd::LaneEstimate> {
        let (l, p, timing) = &self.last;
        let probs;
        let road_type: &[f64] = match &self.model {
            Some(m) => {
                probs = m.conventions().road_type_probs(&self.out.road_type);
                &probs
            }
            None => &[],
        };
        Some(self.messages.message(t_ns, l, p, road_type, *timing))
    }
}
