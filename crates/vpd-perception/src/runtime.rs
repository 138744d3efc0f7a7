//! ONNX Runtime: finding and loading the shared library, opening a model with explicit session
//! options, checking DESIGN.md's model contract, and running batches into reusable buffers.
use crate::{Error, Result};
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{TensorRef, ValueType};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Input side of the model contract.
pub const INPUT_SIZE: usize = 228;
/// Detection grid of the model contract (15 x 15 cells, 3 anchors x 6 values).
pub const GRID: usize = 15;
pub const ANCHORS: usize = 3;
pub const DET_CHANNELS: usize = ANCHORS * 6;
pub const ROAD_TYPES: usize = 3;
const PIXELS: usize = INPUT_SIZE * INPUT_SIZE;

/// Where libonnxruntime.so is: `ORT_DYLIB_PATH`, else the onnxruntime wheel in the project venv that
/// `scripts/setup` makes (`$VPD_VENV`, else `~/.cache/vpd/venv-*`).
pub fn find_library() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(Error::LibraryMissing {
                why: format!("ORT_DYLIB_PATH={} is not a file", p.display()),
            })
        };
    }
    let mut venvs = Vec::new();
    if let Some(v) = std::env::var_os("VPD_VENV") {
        venvs.push(PathBuf::from(v));
    }
    let cache = std::env::var_os("VPD_CACHE").map(PathBuf::from).or_else(|| {
        std::env::var_os("XDG_CACHE_HOME")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
            .map(|c| c.join("vpd"))
    });
    if let Some(cache) = cache {
        if let Ok(rd) = std::fs::read_dir(&cache) {
            let mut found: Vec<PathBuf> = rd
                .flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with("venv-"))
                })
                .collect();
            found.sort();
            venvs.extend(found);
        }
    }
    for venv in &venvs {
        let Ok(libs) = std::fs::read_dir(venv.join("lib")) else {
            continue;
        };
        for py in libs.flatten() {
            let capi = py.path().join("site-packages/onnxruntime/capi");
            let Ok(files) = std::fs::read_dir(&capi) else {
                continue;
            };
            let mut so: Vec<PathBuf> = files
                .flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with("libonnxruntime.so"))
                })
                .collect();
            so.sort();
            if let Some(p) = so.pop() {
                return Ok(p);
            }
        }
    }
    Err(Error::LibraryMissing {
        why: "ORT_DYLIB_PATH is unset and no project venv holds onnxruntime".into(),
    })
}

static ENV: OnceLock<std::result::Result<ort::environment::Environment, String>> = OnceLock::new();

/// The process-wide ONNX Runtime environment (the library can be loaded only once per process).
fn environment() -> Result<&'static ort::environment::Environment> {
    let r = ENV.get_or_init(|| {
        let path = find_library().map_err(|e| e.to_string())?;
        let b = ort::init_from(&path).map_err(|e| {
            Error::LibraryLoad {
                path: path.clone(),
                message: e.to_string(),
            }
            .to_string()
        })?;
        b.with_name("vpd")
            .with_telemetry(false)
            .build()
            .map_err(|e| e.to_string())
    });
    r.as_ref().map_err(|e| Error::Runtime(e.clone()))
}

/// Session options, all set explicitly (ONNX Runtime's defaults spin idle threads, which on a
/// shared 2-core machine costs more than it gains).
#[derive(Debug, Clone)]
pub struct SessionOptions {
    /// Intra-op threads (0 = one per available core).
    pub intra_threads: usize,
    /// Graph optimisation level, 0 (none) to 3 (all, layout included).
    pub optimization: u8,
}

impl Default for SessionOptions {
    fn default() -> Self {
        SessionOptions {
            intra_threads: 0,
            optimization: 3,
        }
    }
}

/// Decoding conventions of a model (training/README.md, "Model contract"), read from its ONNX
/// metadata_props where the exporter wrote them, else the contract's defaults.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelConventions {
    /// `vpd.heading_scale_rad`: the `heading` output h is a sigmoid; heading_rad = s * ln(h/(1-h)).
    pub heading_scale: f64,
    /// How the `heading` output maps to radians.
    pub heading_activation: HeadingActivation,
    /// Whether `road_type` still needs a softmax.
    pub road_type_activation: RoadTypeActivation,
    /// `vpd.anchors_px`: JSON [[w,h],[w,h],[w,h]] in input pixels (228 x 228).
    pub anchors: [[f64; 2]; ANCHORS],
    /// `vpd.cell_px`: detection cell size, pixels (228 / 15).
    pub cell_px: f64,
    /// Threshold on the lane logit (0: probability 0.5, the contract).
    pub lane_threshold: f32,
    /// `vpd.classes`: comma-separated detection class names.
    pub class_names: Vec<String>,
    /// `vpd.lane_estimator`: the Kalman estimator's noise and gains measured for this model.
    pub lane_estimator: Option<crate::perceiver::KalmanParams>,
    /// `vpd.precision`: the weights' and activations' arithmetic, "fp32" (the default, what
    /// training/export.py writes) or "int8" (training/quantize.py).
    pub precision: String,
}

/// The `heading` output's form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HeadingActivation {
    /// The contract: h is a sigmoid output, heading_rad = s * ln(h / (1 - h)).
    Logit,
    /// h is radians / s.
    None,
}

/// The `road_type` output's form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RoadTypeActivation {
    /// The contract: softmax probabilities (left, straight, right).
    None,
    /// Logits: apply a softmax.
    Softmax,
}

impl ModelConventions {
    /// Radians from one `heading` output. A saturated sigmoid (0 or 1) gives a large finite angle
    /// rather than infinity; a non-finite output stays non-finite, for the caller to reject.
    pub fn heading_rad(&self, h: f32) -> f64 {
        match self.heading_activation {
            HeadingActivation::Logit => {
                let h = (h as f64).clamp(1e-7, 1.0 - 1e-7);
                self.heading_scale * (h / (1.0 - h)).ln()
            }
            HeadingActivation::None => self.heading_scale * h as f64,
        }
    }

    /// Probabilities (left, straight, right) from one frame's `road_type` output (its first
    /// ROAD_TYPES values; missing ones read 0).
    pub fn road_type_probs(&self, raw: &[f32]) -> [f64; ROAD_TYPES] {
        let rt = &raw[..raw.len().min(ROAD_TYPES)];
        let mut out = [0.0; ROAD_TYPES];
        if self.road_type_activation == RoadTypeActivation::Softmax {
            let mx = rt.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)) as f64;
            let z: f64 = rt.iter().map(|&v| (v as f64 - mx).exp()).sum();
            for (o, &v) in out.iter_mut().zip(rt) {
                *o = (v as f64 - mx).exp() / z;
            }
        } else {
            for (o, &v) in out.iter_mut().zip(rt) {
                *o = v as f64;
            }
        }
        out
    }
}

impl Default for ModelConventions {
    fn default() -> Self {
        ModelConventions {
            heading_scale: 0.1,
            heading_activation: HeadingActivation::Logit,
            road_type_activation: RoadTypeActivation::None,
            anchors: [[20.0, 16.0], [45.0, 36.0], [90.0, 72.0]],
            cell_px: INPUT_SIZE as f64 / GRID as f64,
            lane_threshold: 0.0,
            class_names: vec!["car".into()],
            lane_estimator: None,
            precision: "fp32".into(),
        }
    }
}

/// The raw outputs of one batch, in reusable buffers (row-major, batch first).
#[derive(Debug, Default, Clone)]
pub struct Outputs {
    pub n: usize,
    pub lane_logits: Vec<f32>,
    pub heading: Vec<f32>,
    pub road_type: Vec<f32>,
    pub detections: Vec<f32>,
}

impl Outputs {
    pub fn lane(&self, i: usize) -> &[f32] {
        &self.lane_logits[i * PIXELS..(i + 1) * PIXELS]
    }
    pub fn det(&self, i: usize) -> &[f32] {
        let k = DET_CHANNELS * GRID * GRID;
        &self.detections[i * k..(i + 1) * k]
    }
}

/// A loaded model that follows the contract.
pub struct Model {
    session: Session,
    path: PathBuf,
    sha256: String,
    conventions: ModelConventions,
}

/// Output names and per-sample shapes of the model contract.
const OUTPUTS: [(&str, &[i64]); 4] = [
    ("lane_logits", &[1, INPUT_SIZE as i64, INPUT_SIZE as i64]),
    ("heading", &[1]),
    ("road_type", &[ROAD_TYPES as i64]),
    ("detections", &[DET_CHANNELS as i64, GRID as i64, GRID as i64]),
];

impl Model {
    /// Opens `path`, checks the contract and reads the decoding conventions.
    pub fn load(path: impl AsRef<Path>, opts: &SessionOptions) -> Result<Model> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|source| Error::Io {
            path: path.clone(),
            source,
        })?;
        let sha256 = hex::encode(Sha256::digest(&bytes));
        let env = environment()?;
        let level = match opts.optimization {
            0 => GraphOptimizationLevel::Disable,
            1 => GraphOptimizationLevel::Level1,
            2 => GraphOptimizationLevel::Level2,
            _ => GraphOptimizationLevel::All,
        };
        let threads = if opts.intra_threads == 0 {
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
        } else {
            opts.intra_threads
        };
        let model_err = |e: &dyn std::fmt::Display| Error::Model {
            path: path.clone(),
            message: e.to_string(),
        };
        let session = Session::builder(env)
            .map_err(|e| model_err(&e))?
            .with_intra_threads(threads)
            .map_err(|e| model_err(&e))?
            .with_inter_threads(1)
            .map_err(|e| model_err(&e))?
            .with_intra_op_spinning(false)
            .map_err(|e| model_err(&e))?
            .with_inter_op_spinning(false)
            .map_err(|e| model_err(&e))?
            .with_optimization_level(level)
            .map_err(|e| model_err(&e))?
            .commit_from_memory(&bytes)
            .map_err(|e| Error::Model {
                path: path.clone(),
                message: format!("not a loadable ONNX model: {e}"),
            })?;
        check_contract(&session, &path)?;
        let conventions = read_conventions(&session, &path)?;
        Ok(Model {
            session,
            path,
            sha256,
            conventions,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
    /// sha256 of the model file, hex.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }
    pub fn conventions(&self) -> &ModelConventions {
        &self.conventions
    }
    /// One entry of the model's metadata_props.
    pub fn metadata(&self, key: &str) -> Option<String> {
        self.session.metadata().ok()?.custom(key)
    }

    /// Runs `n` images (`input` = n x 3 x 228 x 228, RGB in [0,1]) and copies the outputs into `out`.
    pub fn run(&mut self, input: &[f32], n: usize, out: &mut Outputs) -> Result<()> {
        let s = INPUT_SIZE as i64;
        if input.len() != n * 3 * PIXELS {
            return Err(Error::Runtime(format!(
                "input holds {} floats, expected {n} x 3 x 228 x 228",
                input.len()
            )));
        }
        let tensor = TensorRef::from_array_view(([n as i64, 3, s, s], input)).map_err(Error::runtime)?;
        let outputs = self
            .session
            .run(ort::inputs!["image" => tensor])
            .map_err(Error::runtime)?;
        out.n = n;
        for (name, per) in OUTPUTS {
            let (shape, data) = outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(Error::runtime)?;
            let want: i64 = per.iter().product::<i64>() * n as i64;
            if data.len() as i64 != want || shape.first().copied() != Some(n as i64) {
                return Err(Error::Contract {
                    path: self.path.clone(),
                    message: format!("output {name} came back with shape {shape}, expected [{n}, {per:?}]"),
                });
            }
            let buf = match name {
                "lane_logits" => &mut out.lane_logits,
                "heading" => &mut out.heading,
                "road_type" => &mut out.road_type,
                _ => &mut out.detections,
            };
            buf.clear();
            buf.extend_from_slice(data);
        }
        Ok(())
    }
}

fn dims_match(got: &[i64], want: &[i64]) -> bool {
    got.len() == want.len() && got.iter().zip(want).all(|(g, w)| *g < 0 || g == w)
}

fn check_contract(session: &Session, path: &Path) -> Result<()> {
    let mut problems = Vec::new();
    let s = INPUT_SIZE as i64;
    match session.inputs() {
        [inp] => {
            if inp.name() != "image" {
                problems.push(format!("input is named {:?}, expected \"image\"", inp.name()));
            }
            check_tensor(inp.dtype(), "image", &[3, s, s], &mut problems);
        }
        ins => problems.push(format!(
            "expected one input `image`, found {}: {:?}",
            ins.len(),
            ins.iter().map(|i| i.name()).collect::<Vec<_>>()
        )),
    }
    for (name, per) in OUTPUTS {
        match session.outputs().iter().find(|o| o.name() == name) {
            Some(o) => check_tensor(o.dtype(), name, per, &mut problems),
            None => problems.push(format!(
                "output `{name}` missing (outputs: {:?})",
                session.outputs().iter().map(|o| o.name()).collect::<Vec<_>>()
            )),
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(Error::Contract {
            path: path.to_path_buf(),
            message: problems.join("; "),
        })
    }
}

fn check_tensor(t: &ValueType, name: &str, per: &[i64], problems: &mut Vec<String>) {
    match t {
        ValueType::Tensor { ty, shape, .. } => {
            if *ty != ort::value::TensorElementType::Float32 {
                problems.push(format!("`{name}` is {ty:?}, expected float32"));
            }
            let mut want = vec![-1i64];
            want.extend_from_slice(per);
            if !dims_match(shape, &want) {
                problems.push(format!(
                    "`{name}` has shape {shape}, expected [N, {}]",
                    fmt_dims(per)
                ));
            }
        }
        other => problems.push(format!("`{name}` is {other:?}, expected a float32 tensor")),
    }
}

fn fmt_dims(d: &[i64]) -> String {
    d.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", ")
}

fn read_conventions(session: &Session, path: &Path) -> Result<ModelConventions> {
    let mut c = ModelConventions::default();
    let meta = session.metadata().map_err(Error::runtime)?;
    let bad = |key: &str, v: &str, want: &str| Error::Model {
        path: path.to_path_buf(),
        message: format!("metadata_props `{key}` = {v:?}: expected {want}"),
    };
    if let Some(v) = meta.custom("vpd.heading_scale_rad") {
        c.heading_scale = v
            .trim()
            .parse()
            .map_err(|_| bad("vpd.heading_scale_rad", &v, "a number"))?;
    }
    if let Some(v) = meta.custom("vpd.anchors_px") {
        let a: Vec<[f64; 2]> = serde_json::from_str(&v)
            .map_err(|_| bad("vpd.anchors_px", &v, "JSON [[w,h],[w,h],[w,h]] in pixels"))?;
        c.anchors = a
            .try_into()
            .map_err(|_| bad("vpd.anchors_px", &v, "exactly 3 anchors"))?;
    }
    if let Some(v) = meta.custom("vpd.cell_px") {
        c.cell_px = v.trim().parse().map_err(|_| bad("vpd.cell_px", &v, "a number"))?;
    }
    if let Some(v) = meta.custom("vpd.grid") {
        if v.trim() != GRID.to_string() {
            return Err(bad("vpd.grid", &v, "15"));
        }
    }
    if let Some(v) = meta.custom("vpd.road_type_order") {
        if v.trim() != "left,straight,right" {
            return Err(bad("vpd.road_type_order", &v, "left,straight,right"));
        }
    }
    if let Some(v) = meta.custom("vpd.classes") {
        c.class_names = v.split(',').map(|s| s.trim().to_string()).collect();
    }
    if let Some(v) = meta.custom("vpd.lane_estimator") {
        let k: crate::perceiver::KalmanParams = serde_json::from_str(&v).map_err(|e| {
            bad(
                "vpd.lane_estimator",
                &v,
                &format!("JSON of the Kalman estimator's parameters ({e})"),
            )
        })?;
        let finite = [
            k.q_offset,
            k.q_heading,
            k.q_curvature,
            k.r_offset,
            k.r_heading_pose,
            k.r_heading_lines,
        ]
        .iter()
        .chain(&[
            k.r_curvature,
            k.gain_offset,
            k.gain_heading_pose,
            k.gain_heading_lines,
            k.gate_sigma,
        ])
        .all(|x| x.is_finite() && *x > 0.0);
        if !finite {
            return Err(bad(
                "vpd.lane_estimator",
                &v,
                "finite, positive noise levels and gains",
            ));
        }
        c.lane_estimator = Some(k);
    }
    if let Some(v) = meta.custom("vpd.precision") {
        let v = v.trim();
        if v.is_empty() || !v.chars().all(|ch| ch.is_ascii_alphanumeric()) {
            return Err(bad("vpd.precision", v, "a precision name such as fp32 or int8"));
        }
        c.precision = v.to_ascii_lowercase();
    }
    Ok(c)
}

/// Opens any ONNX model (no contract) with the same options: for the roofline of `vpd bench`.
pub fn open_session(bytes: &[u8], opts: &SessionOptions) -> Result<Session> {
    let env = environment()?;
    let threads = if opts.intra_threads == 0 {
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    } else {
        opts.intra_threads
    };
    Session::builder(env)
        .map_err(Error::runtime)?
        .with_intra_threads(threads)
        .map_err(Error::runtime)?
        .with_intra_op_spinning(false)
        .map_err(Error::runtime)?
        .with_optimization_level(GraphOptimizationLevel::All)
        .map_err(Error::runtime)?
        .commit_from_memory(bytes)
        .map_err(Error::runtime)
}
