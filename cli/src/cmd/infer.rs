use clap::Args as ClapArgs;
use std::path::PathBuf;
use std::process::ExitCode;
use vpd_perception::pipeline::{infer_log, InferOptions};

/// Run the perception model (MTUNet via ONNX Runtime) and the lane post-processing over every
/// camera frame of a log; write the log again with /perception/{lanes,lane_mask,boxes,overlay}.
///
/// --start/--end infer only the /camera/front frames in that log-time range, and the output holds
/// only the range. --topic/--exclude-topic choose the input topics copied into the output (as in
/// `vpd filter`); the camera frames are inferred whether or not /camera/front is copied, so
/// `--exclude-topic /camera/front` gives a log of the perception without the images.
#[derive(ClapArgs)]
pub struct Args {
    /// Input MCAP log (with /camera/front; calibration and /tf for the lane geometry).
    pub input: PathBuf,
    /// Output MCAP file (written beside, renamed when complete; never the input or the model).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Overwrite an existing output (-o, and the files in --dump-raw).
    #[arg(long)]
    pub force: bool,
    /// ONNX model following DESIGN.md's contract [default: $VPD_MODEL, else the shipped models/mtunet-compact.onnx, found in
    /// $VPD_ROOT, the working tree or beside the binary].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Frames per inference call. 1 by default: on CPU these UNets run slower in batches of 8
    /// (activations of 8 frames at 228 x 228 outgrow the caches; `vpd bench perception` shows it).
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// ONNX Runtime intra-op threads per session (0 = cores / sessions).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Model sessions inferring parts of each window concurrently (0 = cores / threads, so by
    /// default one single-threaded session per core: on 2 cores that runs 1.8-2x one core, one
    /// session of 2 threads 1.3x).
    #[arg(long, default_value_t = 0)]
    pub sessions: usize,
    /// Frames decoded and post-processed together (rayon).
    #[arg(long, default_value_t = 64)]
    pub window: usize,
    /// Write the model input and raw outputs of the first --dump-frames frames as .npy into this
    /// folder (one that is not empty needs --force).
    #[arg(long)]
    pub dump_raw: Option<PathBuf>,
    /// Frames written by --dump-raw.
    #[arg(long, default_value_t = 20)]
    pub dump_frames: usize,
    /// The offset and heading written as LaneEstimate.offset_m / heading_rad (what the controllers
    /// get): kalman (a filter over the lane fit and the pose head with /ego/state's speed and yaw
    /// rate) or paper (pose head, 8-frame average offset). Both are written beside it.
    #[arg(long, default_value = "kalman", value_parser = crate::cmd::replay::parse_estimator)]
    pub lane_estimator: vpd_perception::perceiver::LaneEstimator,
    /// Change Kalman estimator parameters, KEY=VALUE,... (KalmanParams' fields, e.g.
    /// curvature_preview=false,single_line=false), over the model's or the defaults
    #[arg(long, value_name = "KEY=VALUE,...", default_value = "")]
    pub kalman: vpd_perception::perceiver::KalmanSettings,
    /// Exit with 3 when a frame had to be skipped or a model output held NaN or infinity (named
    /// with its frame and log time; the output is still written, with those values replaced).
    #[arg(long)]
    pub strict: bool,
    /// Print the run's report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub select: crate::cmd::select::SelectArgs,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let model = crate::paths::model(a.model.as_deref())?;
    let inputs = [a.input.as_path(), model.as_path()];
    crate::outputs::file(&a.output, &inputs, a.force)?;
    if let Some(d) = &a.dump_raw {
        crate::outputs::folder(d, &inputs, a.force, crate::outputs::Folder::FilledUnlessEmpty)?;
    }
    let mut opts = InferOptions::new(&model);
    opts.batch = a.batch.max(1);
    opts.window = a.window.max(opts.batch);
    opts.session.intra_threads = a.threads;
    opts.sessions = a.sessions;
    opts.dump_raw = a.dump_raw.map(|d| (d, a.dump_frames));
    opts.estimator = a.lane_estimator;
    opts.select = a.select.selection()?;
    opts.kalman = a.kalman;
    // vpd_log's errors name the file.
    let total = vpd_log::LogReader::open(&a.input).and_then(|r| r.count(vpd_msgs::topics::CAMERA_FRONT))?;
    let pb = crate::progress::bar(total, "infer");
    let report = infer_log(&a.input, &a.output, &opts, &mut |n| pb.inc(n as u64))?;
    pb.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    eprintln!(
        "{} frames in {:.2} s: {:.1} FPS end to end (decode {:.2} ms, inference {:.2} ms, post-processing {:.3} ms per frame); \
         lanes found in {}/{}, {} skipped; {} session(s) x {} thread(s); model {} ({}); camera: {}",
        report.processed,
        report.seconds,
        report.fps,
        report.decode_ms,
        report.inference_ms,
        report.postprocess_ms,
        report.lanes_valid,
        report.processed,
        report.skipped.len(),
        report.parallelism.sessions,
        report.parallelism.threads_per_session,
        model.display(),
        &report.model_sha256[..12],
        report.camera
    );
    if let Some(first) = report.non_finite.first() {
        eprintln!(
            "{} of {} frames had non-finite model outputs (first: frame {}, log_time {}: {}); none was written: the last finite heading and road type were kept, lanes from non-finite logits marked invalid, such boxes dropped",
            report.non_finite.len(),
            report.processed,
            first.frame,
            first.log_time,
            first.outputs
        );
    }
    if a.strict && (!report.skipped.is_empty() || !report.non_finite.is_empty()) {
        if let Some(s) = report.skipped.first() {
            eprintln!(
                "error: --strict: {}: frame {} (log_time {}) skipped: {}",
                a.input.display(),
                s.frame,
                s.log_time,
                s.error
            );
        }
        if let Some(n) = report.non_finite.first() {
            eprintln!(
                "error: --strict: {}: frame {} (log_time {}): model output {} is not finite",
                a.input.display(),
                n.frame,
                n.log_time,
                n.outputs
            );
        }
        return Ok(ExitCode::from(3));
    }
    Ok(ExitCode::SUCCESS)
}
