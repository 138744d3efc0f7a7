//! The per-window work of `vpd infer` and `vpd bench perception`: decode a window of frames in
//! parallel, run the model over them in batches, post-process them in parallel. Buffers are kept
//! across windows, so the steady state allocates only what the decoders and the PNG encoder do.
use crate::detect::{self, DetectParams, Detection};
use crate::lanes::{self, FrameLanes, LaneGeometry, LaneScratch};
use crate::preprocess::{self, FrameInfo};
use crate::runtime::{Model, ModelConventions, Outputs, INPUT_SIZE, ROAD_TYPES};
use crate::Result;
use rayon::prelude::*;
use std::sync::Arc;
use std::time::Instant;

const FRAME: usize = 3 * INPUT_SIZE * INPUT_SIZE;
const PIXELS: usize = INPUT_SIZE * INPUT_SIZE;

/// One frame's perception, before the 8-frame average.
#[derive(Debug, Clone)]
pub struct FrameOut {
    pub info: FrameInfo,
    pub lanes: FrameLanes,
    /// Heading from the pose head, rad, positive counter-clockwise.
    pub heading_rad: f64,
    /// Road-type probabilities: left, straight, right.
    pub road_type: [f64; ROAD_TYPES],
    /// Boxes in model-input pixels (228 x 228), best first.
    pub boxes: Vec<Detection>,
    /// The thresholded lane mask as PNG (when asked for).
    pub mask_png: Vec<u8>,
    pub decode_ms: f64,
    pub inference_ms: f64,
    pub postprocess_ms: f64,
    /// The model outputs of this frame that held a NaN or an infinity (what was done with each:
    /// [`NonFinite`]).
    pub non_finite: NonFinite,
}

/// Which of a frame's model outputs held a non-finite value. Such an output is never passed on:
/// a non-finite lane logit makes the frame's lane fit invalid, a non-finite heading is replaced
/// by the last finite one (the perceiver), non-finite road-type probabilities by the last finite
/// ones (the pipeline), and boxes with a non-finite value are dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NonFinite(u8);

impl NonFinite {
    pub const LANE_LOGITS: NonFinite = NonFinite(1);
    pub const HEADING: NonFinite = NonFinite(2);
    pub const ROAD_TYPE: NonFinite = NonFinite(4);
    pub const DETECTIONS: NonFinite = NonFinite(8);

    pub fn any(self) -> bool {
        self.0 != 0
    }
    pub fn contains(self, o: NonFinite) -> bool {
        self.0 & o.0 == o.0 && o.0 != 0
    }
    fn set(&mut self, o: NonFinite, on: bool) {
        if on {
            self.0 |= o.0;
        }
    }
    /// The outputs' names, comma-separated ("heading, road_type").
    pub fn names(self) -> String {
        [
            (Self::LANE_LOGITS, "lane_logits"),
            (Self::HEADING, "heading"),
            (Self::ROAD_TYPE, "road_type"),
            (Self::DETECTIONS, "detections"),
        ]
        .iter()
        .filter(|(f, _)| self.contains(*f))
        .map(|(_, n)| *n)
        .collect::<Vec<_>>()
        .join(", ")
    }
}

pub struct Engine {
    model: Model,
    /// Further sessions of the same model: with them a window's frames are split into contiguous
    /// parts inferred concurrently (one thread each), which scales a small model that one
    /// session's intra-op threads cannot.
    extra: Vec<Model>,
    geom: Arc<LaneGeometry>,
    detect: DetectParams,
    batch: usize,
    input: Vec<f32>,
    batch_out: Outputs,
    all: Outputs,
    /// Keep each window's model input and raw outputs (for `--dump-raw` and the parity test).
    pub keep_raw: bool,
    /// Encode the lane mask as PNG.
    pub encode_mask: bool,
}

impl Engine {
    pub fn new(model: Model, geom: LaneGeometry, detect: DetectParams, batch: usize) -> Engine {
        Engine {
            model,
            extra: Vec::new(),
            geom: Arc::new(geom),
            detect,
            batch: batch.max(1),
            input: Vec::new(),
            batch_out: Outputs::default(),
            all: Outputs::default(),
            keep_raw: false,
            encode_mask: true,
        }
    }

    /// Adds sessions for frame-parallel inference (see `extra`).
    pub fn with_sessions(mut self, extra: Vec<Model>) -> Engine {
        self.extra = extra;
        self
    }

    pub fn model(&self) -> &Model {
        &self.model
    }
    /// The lane geometry, shared (the writing thread of `vpd infer` needs it too).
    pub fn geometry_shared(&self) -> Arc<LaneGeometry> {
        Arc::clone(&self.geom)
    }
    pub fn geometry(&self) -> &LaneGeometry {
        &self.geom
    }
    /// The model input of the valid frames of the last window (n x 3 x 228 x 228).
    pub fn last_input(&self) -> &[f32] {
        &self.input[..self.all.n * FRAME]
    }
    /// The raw outputs of the valid frames of the last window.
    pub fn last_outputs(&self) -> &Outputs {
        &self.all
    }

    /// Processes a window of encoded frames (JPEG/PNG bytes). A frame that does not decode gives
    /// its error (and is left out of the batches); the others are unaffected.
    pub fn run(&mut self, frames: &[&[u8]]) -> Result<Vec<std::result::Result<FrameOut, String>>> {
        let n = frames.len();
        if self.input.len() < n * FRAME {
            self.input.resize(n * FRAME, 0.0);
        }
        // 1. Decode, in parallel, each frame into its slot.
        let decoded: Vec<std::result::Result<(FrameInfo, f64), String>> = self.input[..n * FRAME]
            .par_chunks_mut(FRAME)
            .zip(frames.par_iter())
            .map(|(slot, data)| {
                let t = Instant::now();
                preprocess::decode_into(data, "", slot).map(|info| (info, t.elapsed().as_secs_f64() * 1e3))
            })
            .collect();
        // 2. Close the gaps that failed frames leave, keeping frame order.
        let mut valid = Vec::with_capacity(n);
        for (i, d) in decoded.iter().enumerate() {
            if d.is_ok() {
                let j = valid.len();
                if j != i {
                    self.input.copy_within(i * FRAME..(i + 1) * FRAME, j * FRAME);
                }
                valid.push(i);
            }
        }
        // 3. Inference in batches, outputs gathered in frame order.
        let m = valid.len();
        self.all.n = m;
        self.all.lane_logits.clear();
        self.all.heading.clear();
        self.all.road_type.clear();
        self.all.detections.clear();
        let mut infer_ms = vec![0.0; m];
        if self.extra.is_empty() {
            let mut j = 0;
            while j < m {
                let b = self.batch.min(m - j);
                let t = Instant::now();
                self.model
                    .run(&self.input[j * FRAME..(j + b) * FRAME], b, &mut self.batch_out)?;
                let per = t.elapsed().as_secs_f64() * 1e3 / b as f64;
                infer_ms[j..j + b].fill(per);
                append(&mut self.all, &self.batch_out);
                j += b;
            }
        } else {
            // Contiguous parts, one per session, gathered back in frame order.
            let k = self.extra.len() + 1;
            let part = m.div_ceil(k).max(1);
            let batch = self.batch;
            let input = &self.input[..m * FRAME];
            let mut sessions: Vec<&mut Model> = std::iter::once(&mut self.model)
                .chain(self.extra.iter_mut())
                .collect();
            let parts: Vec<Result<(Outputs, Vec<f64>)>> = sessions
                .par_iter_mut()
                .enumerate()
                .map(|(p, model)| {
                    let (lo, hi) = ((p * part).min(m), ((p + 1) * part).min(m));
                    let mut acc = Outputs::default();
                    let mut out = Outputs::default();
                    let mut ms = Vec::with_capacity(hi - lo);
                    let mut j = lo;
                    while j < hi {
                        let b = batch.min(hi - j);
                        let t = Instant::now();
                        model.run(&input[j * FRAME..(j + b) * FRAME], b, &mut out)?;
                        let per = t.elapsed().as_secs_f64() * 1e3 / b as f64;
                        ms.extend(std::iter::repeat_n(per, b));
                        append(&mut acc, &out);
                        j += b;
                    }
                    Ok((acc, ms))
                })
                .collect();
            let mut j = 0;
            for r in parts {
                let (o, ms) = r?;
                append(&mut self.all, &o);
                infer_ms[j..j + ms.len()].copy_from_slice(&ms);
                j += ms.len();
            }
        }
        // 4. Post-processing, in parallel (one scratch per rayon split, not per frame).
        let conv = self.model.conventions().clone();
        let geom = &self.geom;
        let detect = self.detect;
        let all = &self.all;
        let encode = self.encode_mask;
        let mut posts: Vec<FrameOut> = (0..m)
            .into_par_iter()
            .map_init(
                || LaneScratch::new(&geom.params),
                |scratch, k| {
                    let t = Instant::now();
                    let logits = all.lane(k);
                    let rt = &all.road_type[k * ROAD_TYPES..(k + 1) * ROAD_TYPES];
                    let (lanes, heading_rad, non_finite) = fit_frame(all, k, geom, scratch, &conv);
                    let road_type = conv.road_type_probs(rt);
                    let mut boxes = Vec::new();
                    detect::decode(all.det(k), &conv, &detect, &mut boxes);
                    if non_finite.contains(NonFinite::DETECTIONS) {
                        boxes.retain(|b: &Detection| {
                            [b.x, b.y, b.w, b.h, b.score].iter().all(|v| v.is_finite())
                        });
                    }
                    let mask_png = if encode {
                        mask_png(logits, conv.lane_threshold)
                    } else {
                        Vec::new()
                    };
                    FrameOut {
                        info: FrameInfo { width: 0, height: 0 },
                        lanes,
                        heading_rad,
                        road_type,
                        boxes,
                        mask_png,
                        decode_ms: 0.0,
                        inference_ms: 0.0,
                        postprocess_ms: t.elapsed().as_secs_f64() * 1e3,
                        non_finite,
                    }
                },
            )
            .collect();
        // 5. Back to one result per input frame.
        let mut out = Vec::with_capacity(n);
        let mut posts_iter = posts.drain(..).zip(infer_ms);
        for d in decoded {
            match d {
                Ok((info, ms)) => {
                    let (mut p, inf) = posts_iter.next().expect("one post-processing per decoded frame");
                    p.info = info;
                    p.decode_ms = ms;
                    p.inference_ms = inf;
                    out.push(Ok(p));
                }
                Err(e) => out.push(Err(e)),
            }
        }
        Ok(out)
    }
}

/// Frame `k` of `all` through the lane post-processing and the pose head's decoding, with what
/// was non-finite in its outputs: `vpd infer` and the closed loop's model perception both read a
/// frame this way.
pub fn fit_frame(
    all: &Outputs,
    k: usize,
    geom: &LaneGeometry,
    scratch: &mut LaneScratch,
    conv: &ModelConventions,
) -> (FrameLanes, f64, NonFinite) {
    let logits = all.lane(k);
    let mut non_finite = NonFinite::default();
    non_finite.set(NonFinite::LANE_LOGITS, logits.iter().any(|v| !v.is_finite()));
    non_finite.set(NonFinite::HEADING, !all.heading[k].is_finite());
    non_finite.set(
        NonFinite::ROAD_TYPE,
        all.road_type[k * ROAD_TYPES..(k + 1) * ROAD_TYPES]
            .iter()
            .any(|v| !v.is_finite()),
    );
    non_finite.set(NonFinite::DETECTIONS, all.det(k).iter().any(|v| !v.is_finite()));
    let mut lanes = lanes::process_logits(geom, scratch, logits, conv.lane_threshold);
    // NaN logits read as background, so a fit from the rest would be of a part of the mask only.
    lanes.valid &= !non_finite.contains(NonFinite::LANE_LOGITS);
    // NaN, never a finite stand-in: an infinite sigmoid output would clamp to a large finite
    // angle, which the perceiver could not tell from a real one.
    let heading_rad = if non_finite.contains(NonFinite::HEADING) {
        f64::NAN
    } else {
        conv.heading_rad(all.heading[k])
    };
    (lanes, heading_rad, non_finite)
}

fn append(all: &mut Outputs, b: &Outputs) {
    all.lane_logits.extend_from_slice(&b.lane_logits);
    all.heading.extend_from_slice(&b.heading);
    all.road_type.extend_from_slice(&b.road_type);
    all.detections.extend_from_slice(&b.detections);
}

/// The thresholded mask as an 8-bit grey PNG (0 / 255).
fn mask_png(logits: &[f32], threshold: f32) -> Vec<u8> {
    use image::ImageEncoder;
    let mask: Vec<u8> = logits
        .iter()
        .map(|&l| if l > threshold { 255 } else { 0 })
        .collect();
    debug_assert_eq!(mask.len(), PIXELS);
    let mut png = Vec::new();
    let enc = image::codecs::png::PngEncoder::new_with_quality(
        &mut png,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::NoFilter,
    );
    enc.write_image(
        &mask,
        INPUT_SIZE as u32,
        INPUT_SIZE as u32,
        image::ExtendedColorType::L8,
    )
    .expect("encoding a PNG into memory does not fail");
    png
}
