//! `vpd bench perception`: frames per second end to end (decode + inference + post-processing)
//! at batch 1 and 8, per model, beside the paper's Table VI and this machine's roofline (its
//! measured fp32 and int8 matrix-multiply rates through the same ONNX Runtime, in the same run).
use crate::camera::Camera;
use crate::detect::DetectParams;
use crate::engine::Engine;
use crate::lanes::{LaneGeometry, LaneParams};
use crate::pipeline::Parallelism;
use crate::render::{render_mask, Road};
use crate::runtime::{open_session, Model, SessionOptions, INPUT_SIZE};
use crate::{Error, Result};
use std::path::PathBuf;
use std::time::Instant;

/// The paper's Table VI (Det + Seg + Pose, RTX 2080 Ti): name, parameters (M), MACs (G), FPS.
pub const PAPER_TABLE_VI: [(&str, f64, f64, f64); 3] = [
    ("MTUNet_2x", 83.31, 50.55, 23.28),
    ("MTUNet_1x", 25.50, 13.69, 40.77),
    ("MTMResUNet", 26.56, 16.95, 27.30),
];

#[derive(Debug, Clone, serde::Serialize)]
pub struct ModelBench {
    pub name: String,
    pub path: PathBuf,
    pub sha256: String,
    /// The model's `vpd.precision`: "fp32" or "int8" (training/quantize.py).
    pub precision: String,
    /// MACs per frame from the model's metadata (`vpd.macs`), when present.
    pub macs_g: Option<f64>,
    /// End to end: decode + inference + post-processing, frames/s (median over windows of 8
    /// frames; `_best`: the fastest window).
    pub fps_b1: f64,
    pub fps_b8: f64,
    pub fps_b1_best: f64,
    pub fps_b8_best: f64,
    /// Inference alone, frames/s of one session (the model run time per frame).
    pub inference_fps_b1: f64,
    pub inference_fps_b8: f64,
    /// CPU time per frame at batch 1 and 8 (all threads), ms: on a machine shared with other work
    /// the wall-clock FPS understates what the cores deliver; frames / CPU-second does not.
    pub cpu_ms_b1: f64,
    pub cpu_ms_b8: f64,
    /// Mean per-frame stage times at batch 8, ms.
    pub decode_ms: f64,
    pub postprocess_ms: f64,
    /// The roofline bound: matmul rate of the model's precision / (2 x MACs).
    pub roofline_fps: Option<f64>,
    /// The paper's Table VI for the same architecture (GPU), when it is one of the three.
    pub paper_fps: Option<f64>,
    pub paper_macs_g: Option<f64>,
    pub frames: usize,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Scaling {
    pub model: String,
    /// Best-window FPS (the least disturbed by other work on the machine).
    pub fps_1_thread: f64,
    /// One session with 2 intra-op threads.
    pub fps_2_threads: f64,
    pub speedup: f64,
    /// Two sessions of 1 thread each, frames split between them.
    pub fps_2_sessions: f64,
    pub speedup_sessions: f64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    pub cores: usize,
    pub threads: usize,
    /// How the models were run (as `vpd infer` runs them with the same --threads).
    pub parallelism: Parallelism,
    /// fp32 matrix multiply (1024 x 1024 x 1024) through ONNX Runtime, GFLOP/s.
    pub matmul_gflops: f64,
    /// int8 matrix multiply (MatMulInteger, uint8 x int8 -> int32, 1024^3), GOP/s.
    pub matmul_int8_gops: f64,
    pub models: Vec<ModelBench>,
    /// Post-processing alone on rendered ground-truth masks (DBSCAN, BEV, fit), ms per frame.
    pub lane_postprocess_ms: f64,
    pub scaling: Option<Scaling>,
    pub skipped: Vec<String>,
}

#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// (name, ONNX file, paper row name if any).
    pub models: Vec<(String, PathBuf, Option<String>)>,
    /// Seconds spent per measurement (at least one window is always run).
    pub seconds: f64,
    /// Intra-op threads per session (0 = as `vpd infer` chooses: one single-threaded session per core).
    pub threads: usize,
    /// Measure 1 vs 2 threads on the first model.
    pub scaling: bool,
    /// Take the frames from this log's /camera/front instead of rendering them.
    pub log: Option<PathBuf>,
}

/// Up to `n` encoded frames of a log's /camera/front.
pub fn log_frames(path: &std::path::Path, n: usize) -> Result<Vec<Vec<u8>>> {
    let r = vpd_log::LogReader::open(path)?;
    let mut v = Vec::new();
    r.for_each_decoded::<vpd_msgs::foxglove::CompressedImage, _>(
        &vpd_log::ReadFilter::topic(vpd_msgs::topics::CAMERA_FRONT),
        |_, m| {
            if v.len() < n {
                v.push(m.data);
            }
            Ok(())
        },
    )?;
    if v.is_empty() {
        return Err(Error::Input {
            path: path.to_path_buf(),
            message: "no /camera/front frames".into(),
        });
    }
    Ok(v)
}

/// Synthetic 228 x 228 road frames (grey asphalt, white ego-lane lines, sky) as JPEG, deterministic.
pub fn synthetic_frames(n: usize) -> Vec<Vec<u8>> {
    let cam = Camera::default_front();
    let s = INPUT_SIZE;
    let mut mask = vec![0u8; s * s];
    (0..n)
        .map(|i| {
            let road = Road {
                offset_m: 0.4 * ((i as f64) * 0.3).sin(),
                heading_rad: 0.02 * ((i as f64) * 0.2).cos(),
                curvature: 0.02 * ((i as f64) * 0.1).sin(),
                ..Default::default()
            };
            render_mask(&cam, &road, &mut mask);
            let img = image::RgbImage::from_fn(s as u32, s as u32, |x, y| {
                let m = mask[y as usize * s + x as usize];
                let horizon = cam.image_to_ground(x as f64, y as f64).is_none();
                let noise = ((x * 7 + y * 13 + i as u32 * 3) % 17) as u8;
                if m > 0 {
                    image::Rgb([235, 235, 225])
                } else if horizon {
                    image::Rgb([140, 170, 210])
                } else {
                    image::Rgb([85 + noise, 85 + noise, 90 + noise])
                }
            });
            let mut v = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut v, 90)
                .encode_image(&img)
                .expect("JPEG encoding into memory does not fail");
            v
        })
        .collect()
}

/// The size of the roofline's square matrix multiply.
const MATMUL_N: usize = 1024;

/// fp32 GFLOP/s of a 1024^3 matrix multiply through ONNX Runtime.
pub fn matmul_gflops(threads: usize) -> Result<f64> {
    let n = MATMUL_N;
    let a: Vec<f32> = (0..n * n).map(|i| ((i % 97) as f32) * 0.01).collect();
    matmul_rate(include_bytes!("../tests/fixtures/matmul.onnx"), threads, &a, &a)
}

/// int8 GOP/s (a multiply-add counted as 2) of a 1024^3 MatMulInteger (uint8 x int8 -> int32)
/// through ONNX Runtime: the kernel family of a statically quantized model's Conv and MatMul.
pub fn matmul_int8_gops(threads: usize) -> Result<f64> {
    let n = MATMUL_N;
    let a: Vec<u8> = (0..n * n).map(|i| (i % 97) as u8).collect();
    let b: Vec<i8> = (0..n * n).map(|i| (i % 97) as i8 - 48).collect();
    matmul_rate(
        include_bytes!("../tests/fixtures/matmul_int8.onnx"),
        threads,
        &a,
        &b,
    )
}

/// Best of 5 runs (after one warm-up) of `c = a @ b`, square `MATMUL_N`, in G(FL)OP/s.
fn matmul_rate<A, B>(bytes: &[u8], threads: usize, a: &[A], b: &[B]) -> Result<f64>
where
    A: ort::value::PrimitiveTensorElementType + Clone + std::fmt::Debug + 'static,
    B: ort::value::PrimitiveTensorElementType + Clone + std::fmt::Debug + 'static,
{
    let mut s = open_session(
        bytes,
        &SessionOptions {
            intra_threads: threads,
            optimization: 3,
        },
    )?;
    let n = MATMUL_N as i64;
    let mut run = || -> Result<f64> {
        let ta = ort::value::TensorRef::from_array_view(([n, n], a)).map_err(Error::runtime)?;
        let tb = ort::value::TensorRef::from_array_view(([n, n], b)).map_err(Error::runtime)?;
        let t = Instant::now();
        let out = s
            .run(ort::inputs!["a" => ta, "b" => tb])
            .map_err(Error::runtime)?;
        let el = t.elapsed().as_secs_f64();
        drop(out);
        Ok(el)
    };
    run()?;
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        best = best.min(run()?);
    }
    Ok(2.0 * (MATMUL_N as f64).powi(3) / best / 1e9)
}

struct Measured {
    cpu_ms: f64,
    /// Median and best of the per-window rates: on a machine shared with other work the mean
    /// mostly measures the neighbours; the median is the typical rate, the best the machine's.
    fps: f64,
    fps_best: f64,
    inference_fps: f64,
    decode_ms: f64,
    post_ms: f64,
    frames: usize,
}

fn measure(model: Model, frames: &[Vec<u8>], batch: usize, seconds: f64) -> Result<Measured> {
    measure_sessions(model, Vec::new(), frames, batch, seconds)
}

/// `plan.sessions` sessions of the model at `path`, measured together.
fn measure_plan(
    path: &std::path::Path,
    plan: Parallelism,
    frames: &[Vec<u8>],
    batch: usize,
    seconds: f64,
) -> Result<Measured> {
    let (model, extra) = plan.load(
        path,
        &SessionOptions {
            intra_threads: 0,
            optimization: 3,
        },
    )?;
    measure_sessions(model, extra, frames, batch, seconds)
}

fn measure_sessions(
    model: Model,
    extra: Vec<Model>,
    frames: &[Vec<u8>],
    batch: usize,
    seconds: f64,
) -> Result<Measured> {
    let geom = LaneGeometry::new(&Camera::default_front(), LaneParams::default());
    // Every session gets at least 8 frames of a window (and a whole batch).
    let window = batch.max(8) * (extra.len() + 1);
    let mut eng = Engine::new(model, geom, DetectParams::default(), batch).with_sessions(extra);
    let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    // Warm-up: the first run pays for ONNX Runtime's allocations and kernel selection.
    eng.run(&refs[..window.min(refs.len())])?;
    let t = Instant::now();
    let cpu0 = cpu_seconds();
    let (mut n, mut dec, mut post) = (0usize, 0.0, 0.0);
    let mut rates = Vec::new();
    let mut inf_rates = Vec::new();
    let mut k = 0;
    while rates.len() < 3 || t.elapsed().as_secs_f64() < seconds {
        let start = (k * window) % refs.len();
        let end = (start + window).min(refs.len());
        let tw = Instant::now();
        let mut inf = 0.0;
        let res = eng.run(&refs[start..end])?;
        let el = tw.elapsed().as_secs_f64();
        for r in &res {
            let r = r.as_ref().map_err(|e| Error::Runtime(e.clone()))?;
            inf += r.inference_ms;
            dec += r.decode_ms;
            post += r.postprocess_ms;
        }
        n += res.len();
        rates.push(res.len() as f64 / el);
        inf_rates.push(1e3 * res.len() as f64 / inf);
        k += 1;
        if t.elapsed().as_secs_f64() > 20.0 * seconds {
            break;
        }
    }
    let cpu_ms = (cpu_seconds() - cpu0) * 1e3 / n as f64;
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let fps_best = rates.iter().cloned().fold(0.0, f64::max);
    Ok(Measured {
        cpu_ms,
        fps: median(&mut rates),
        fps_best,
        inference_fps: median(&mut inf_rates),
        decode_ms: dec / n as f64,
        post_ms: post / n as f64,
        frames: n,
    })
}

pub fn run(opts: &BenchOptions, log: &mut dyn FnMut(&str)) -> Result<BenchReport> {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let plan = Parallelism::for_this_machine(opts.threads, 0);
    let threads = plan.sessions * plan.threads_per_session;
    log("matmul roofline (fp32, int8)");
    let gflops = matmul_gflops(threads)?;
    let int8_gops = matmul_int8_gops(threads)?;
    let frames = match &opts.log {
        Some(p) => log_frames(p, 64)?,
        None => synthetic_frames(64),
    };
    // Post-processing alone on ground-truth masks.
    let geom = LaneGeometry::new(&Camera::default_front(), LaneParams::default());
    let mut scratch = crate::lanes::LaneScratch::new(&geom.params);
    let masks: Vec<Vec<u8>> = (0..64)
        .map(|i| {
            let mut m = vec![0u8; INPUT_SIZE * INPUT_SIZE];
            let road = Road {
                offset_m: 0.3 * (i as f64 * 0.4).sin(),
                curvature: 0.03 * (i as f64 * 0.1).sin(),
                ..Default::default()
            };
            render_mask(&geom.camera, &road, &mut m);
            m
        })
        .collect();
    let t = Instant::now();
    let reps = 20;
    for _ in 0..reps {
        for m in &masks {
            std::hint::black_box(crate::lanes::process_mask(&geom, &mut scratch, m));
        }
    }
    let lane_postprocess_ms = t.elapsed().as_secs_f64() * 1e3 / (reps * masks.len()) as f64;

    let mut models = Vec::new();
    let mut skipped = Vec::new();
    for (name, path, paper) in &opts.models {
        if !path.exists() {
            skipped.push(format!("{name}: {} not found", path.display()));
            continue;
        }
        log(&format!("{name}: batch 1"));
        let m1 = measure_plan(path, plan, &frames, 1, opts.seconds)?;
        log(&format!("{name}: batch 8"));
        let (sha, precision, macs_g) = identity(path)?;
        let m8 = measure_plan(path, plan, &frames, 8, opts.seconds)?;
        let row = paper
            .as_deref()
            .and_then(|p| PAPER_TABLE_VI.iter().find(|r| r.0 == p));
        models.push(ModelBench {
            name: name.clone(),
            path: path.clone(),
            sha256: sha,
            precision: precision.clone(),
            macs_g,
            fps_b1: m1.fps,
            fps_b8: m8.fps,
            fps_b1_best: m1.fps_best,
            fps_b8_best: m8.fps_best,
            inference_fps_b1: m1.inference_fps,
            inference_fps_b8: m8.inference_fps,
            cpu_ms_b1: m1.cpu_ms,
            cpu_ms_b8: m8.cpu_ms,
            decode_ms: m8.decode_ms,
            postprocess_ms: m8.post_ms,
            roofline_fps: macs_g.map(|g| {
                let rate = if precision == "int8" { int8_gops } else { gflops };
                rate / (2.0 * g)
            }),
            paper_fps: row.map(|r| r.3),
            paper_macs_g: row.map(|r| r.2),
            frames: m1.frames + m8.frames,
        });
    }
    let scaling = match (opts.scaling, opts.models.iter().find(|m| m.1.exists())) {
        (true, Some((name, path, _))) => {
            let mut fps = [0.0; 3];
            let one = SessionOptions {
                intra_threads: 1,
                optimization: 3,
            };
            for (i, t) in [1usize, 2].into_iter().enumerate() {
                log(&format!("{name}: {t} thread(s)"));
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .map_err(Error::runtime)?;
                let model = Model::load(
                    path,
                    &SessionOptions {
                        intra_threads: t,
                        optimization: 3,
                    },
                )?;
                fps[i] = pool
                    .install(|| measure(model, &frames, 1, opts.seconds))?
                    .fps_best;
            }
            log(&format!("{name}: 2 sessions of 1 thread"));
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(2)
                .build()
                .map_err(Error::runtime)?;
            let (a, b) = (Model::load(path, &one)?, Model::load(path, &one)?);
            fps[2] = pool
                .install(|| measure_sessions(a, vec![b], &frames, 1, opts.seconds))?
                .fps_best;
            Some(Scaling {
                model: name.clone(),
                fps_1_thread: fps[0],
                fps_2_threads: fps[1],
                speedup: fps[1] / fps[0],
                fps_2_sessions: fps[2],
                speedup_sessions: fps[2] / fps[0],
            })
        }
        _ => None,
    };
    Ok(BenchReport {
        cores,
        threads,
        parallelism: plan,
        matmul_gflops: gflops,
        matmul_int8_gops: int8_gops,
        models,
        lane_postprocess_ms,
        scaling,
        skipped,
    })
}

/// The model file's sha256, its precision (`vpd.precision`, default fp32) and its MACs per frame
/// in G (`vpd.macs`, written by training/export.py and carried over by training/quantize.py).
fn identity(path: &std::path::Path) -> Result<(String, String, Option<f64>)> {
    let m = Model::load(
        path,
        &SessionOptions {
            intra_threads: 1,
            optimization: 0,
        },
    )?;
    let macs = m
        .metadata("vpd.macs")
        .and_then(|v| v.trim().parse::<f64>().ok())
        .map(|m| m / 1e9);
    Ok((m.sha256().to_string(), m.conventions().precision.clone(), macs))
}

/// CPU time of this process (user + system, all threads), seconds; 0 where /proc is missing.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the command name (which may hold spaces) start at ") ".
    let Some(rest) = stat.rsplit_once(") ").map(|r| r.1) else {
        return 0.0;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of stat(5), 12 and 13 after the name.
    let ticks: f64 = f.get(11).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0)
        + f.get(12).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // USER_HZ is 100 on every Linux ABI vpd targets.
    ticks / 100.0
}
