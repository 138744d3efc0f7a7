//! Model perception for the closed loop: MTUNet (through vpd-perception's ONNX Runtime session) on
//! each rendered frame, then the paper's lane post-processing and 8-frame average, as `vpd infer`
//! does for a log. The model must take 228 x 228 frames (the camera renders at that size).

use crate::closed::{Estimate, FramePerception};
use crate::{Error, Result};
use std::path::Path;
use std::time::Instant;
use vpd_perception::lanes::{self, LaneAverager, LaneGeometry, LaneParams, LaneScratch};
use vpd_perception::runtime::{Model, Outputs, SessionOptions, INPUT_SIZE};
use vpd_sim::render::Frame;

pub struct ModelPerception {
    model: Model,
    geom: LaneGeometry,
    scratch: LaneScratch,
    avg: LaneAverager,
    input: Vec<f32>,
    out: Outputs,
    last: Estimate,
    /// Give the controllers the heading of the fitted lane lines (when two lines were found)
    /// instead of the pose head's: for models whose pose head is weak.
    pub line_heading: bool,
}

impl ModelPerception {
    /// Loads `path` for frames of `camera` (the world's camera).
    pub fn load(path: &Path, camera: &vpd_sim::Camera) -> Result<Self> {
        if camera.width as usize != INPUT_SIZE || camera.height as usize != INPUT_SIZE {
            return Err(Error::Config(format!(
                "--perception model renders {INPUT_SIZE}x{INPUT_SIZE} frames; the camera is {}x{}",
                camera.width, camera.height
            )));
        }
        let model = Model::load(path, &SessionOptions::default())
            .map_err(|e| Error::Config(format!("--model {}: {e}", path.display())))?;
        let cal = camera.calibration(0);
        let tf = camera.transform(0);
        let t = tf
            .transforms
            .first()
            .ok_or_else(|| Error::Config("camera has no transform".into()))?;
        let cam = vpd_perception::camera::Camera::from_msgs(&cal, t)
            .map_err(|e| Error::Config(format!("camera: {e}")))?;
        let params = LaneParams::default();
        let avg = LaneAverager::new(params.average);
        Ok(ModelPerception {
            scratch: LaneScratch::new(&params),
            geom: LaneGeometry::new(&cam, params),
            model,
            avg,
            input: vec![0.0; 3 * INPUT_SIZE * INPUT_SIZE],
            out: Outputs::default(),
            last: Estimate::default(),
            line_heading: false,
        })
    }
}

impl FramePerception for ModelPerception {
    fn perceive(&mut self, frame: &Frame, _t_ns: u64) -> std::result::Result<Estimate, String> {
        let t0 = Instant::now();
        vpd_perception::preprocess::rgb_to_planar(&frame.rgb, &mut self.input);
        self.model
            .run(&self.input, 1, &mut self.out)
            .map_err(|e| e.to_string())?;
        let inference_ms = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        let conv = self.model.conventions();
        let l = lanes::process_logits(
            &self.geom,
            &mut self.scratch,
            self.out.lane(0),
            conv.lane_threshold,
        );
        let h = self.out.heading.first().copied().unwrap_or(0.5);
        let heading = match conv.heading_activation.as_str() {
            "logit" => {
                let h = (h as f64).clamp(1e-7, 1.0 - 1e-7);
                conv.heading_scale * (h / (1.0 - h)).ln()
            }
            _ => conv.heading_scale * h as f64,
        };
        let heading = if self.line_heading && l.valid {
            l.heading_lines_rad
        } else {
            heading
        };
        let avg = self.avg.push(&l);
        let postprocess_ms = t1.elapsed().as_secs_f64() * 1e3;
        // Without two lane lines the geometry keeps its last valid values (LaneEstimate's rule).
        let (offset, k0, k10) = avg.map(|a| (a[0], a[1], a[2])).unwrap_or((
            self.last.offset_m,
            self.last.curvature_0,
            self.last.curvature_10,
        ));
        self.last = Estimate {
            valid: l.valid,
            heading_rad: heading,
            offset_m: offset,
            curvature_0: k0,
            curvature_10: k10,
            inference_ms,
            postprocess_ms,
        };
        Ok(self.last)
    }

    fn model_sha256(&self) -> Option<String> {
        Some(self.model.sha256().to_string())
    }
}
