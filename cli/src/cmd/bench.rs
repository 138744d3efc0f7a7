use clap::{Args as ClapArgs, Subcommand};
use std::process::ExitCode;

/// Measure vpd's speed.
#[derive(ClapArgs)]
pub struct Args {
    #[command(subcommand)]
    pub command: BenchCommand,
}

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Frames per second of the synthetic camera renderer, on one core and on all.
    Render(RenderArgs),
    /// Closed-loop replay speed (simulated seconds per wall second) and where the time goes.
    Replay(ReplayBenchArgs),
    /// Perception FPS end to end (decode + inference + post-processing) at batch 1 and 8, per model
    /// (and its int8 sibling STEM.int8.onnx where there is one), beside the paper's Table VI and this
    /// machine's fp32 and int8 matmul rooflines.
    Perception(PerceptionArgs),
    /// Per-solve p50 and p99 of lateral and longitudinal CILQR, both SQP baselines and VPC, cold and
    /// warm-started, beside the paper's Table IX. p50_us/p99_us are the warm (closed-loop) figures.
    Control(ControlArgs),
}

#[derive(ClapArgs)]
pub struct ControlArgs {
    /// Solves per measurement.
    #[arg(long, default_value_t = 2000)]
    pub samples: usize,
    /// Seed of the random states.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(ClapArgs)]
pub struct ReplayBenchArgs {
    /// Controllers, comma separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "vpc-cilqr,cilqr,stanley",
        value_parser = crate::cmd::replay::controller_names()
    )]
    pub controllers: Vec<vpd_control::Controller>,
    /// Track of the runs: track-a, track-b, torcs:PATH or random:SEED[:MAX_CURVATURE[:arcs]].
    #[arg(long, default_value = "track-a")]
    pub track: String,
    /// Cruise speed, km/h.
    #[arg(long, default_value_t = 76.0)]
    pub speed: f64,
    /// Latency profile.
    #[arg(long, default_value = "fixed:0")]
    pub latency: String,
    /// Also render every camera frame (oracle perception needs none): the renderer's share.
    #[arg(long)]
    pub render: bool,
    /// Plant override for the steering rate limit, rad/s (fast by default so the lap finishes).
    #[arg(long, default_value_t = 100.0)]
    pub steer_rate: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(ClapArgs)]
pub struct PerceptionArgs {
    /// Models to time as NAME=PATH (repeatable) [default: the shipped model and the full-size
    /// MTUNet_1x, MTUNet_2x and MTMResUNet graphs in --models-dir, each followed by its int8
    /// sibling STEM.int8.onnx (training/quantize.py) where that file exists]. A NAME of the paper's
    /// Table VI (MTUNet_1x, MTUNet_2x, MTMResUNet, or one of them + "-int8") shows its paper row.
    #[arg(long = "model")]
    pub models: Vec<String>,
    /// Where the full-size graphs (random weights) are kept [default: ~/.cache/vpd/bench-models].
    #[arg(long)]
    pub models_dir: Option<std::path::PathBuf>,
    /// Export missing full-size graphs with training/export.py --untrained, and quantize each to
    /// its int8 sibling with training/quantize.py, calibrated on frames of a short `vpd synth`
    /// drive of track-a (the training venv of `scripts/setup --training` needed).
    #[arg(long)]
    pub export: bool,
    /// Seconds per measurement.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// ONNX Runtime intra-op threads per session (0 = as `vpd infer`: one single-threaded session per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Time on this log's camera frames instead of rendered ones.
    #[arg(long)]
    pub log: Option<std::path::PathBuf>,
    /// Skip the 1-vs-2-threads measurement.
    #[arg(long)]
    pub no_scaling: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(ClapArgs)]
pub struct RenderArgs {
    /// Frames to render (each pass).
    #[arg(long, default_value_t = 2000)]
    pub frames: u64,
    /// Frame size WxH.
    #[arg(long, default_value = "228x228")]
    pub size: String,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    match a.command {
        BenchCommand::Render(a) => render(a),
        BenchCommand::Replay(a) => replay(a),
        BenchCommand::Perception(a) => perception(a),
        BenchCommand::Control(a) => control(a),
    }
}

fn replay(a: ReplayBenchArgs) -> anyhow::Result<ExitCode> {
    let dir = tempfile_dir()?;
    let mut all = Vec::new();
    for c in &a.controllers {
        let cfg = vpd_replay::RunConfig {
            controller: *c,
            track: a.track.clone(),
            speed_kmh: a.speed,
            latency: a.latency.parse()?,
            render: a.render,
            steer_rate_radps: Some(a.steer_rate),
            ..Default::default()
        };
        let out = dir.join(format!("{c}.parquet"));
        let st = vpd_replay::closed::run(&cfg, &out, None, None, |_| {})?;
        let _ = std::fs::remove_file(&out);
        if !a.json {
            let s = &st.split;
            println!(
                "replay {c} on {} at {} km/h, oracle perception{}: {:.1} s simulated in {:.2} s = {:.0}x real time ({} at {:.0} m); control {:.2} s, world {:.2} s, render {:.2} s, metrics {:.2} s",
                a.track, a.speed, if a.render { " + rendering" } else { "" }, st.outcome.t_s, s.total_s, st.real_time_factor, st.outcome.end, st.outcome.s_m,
                s.control_s, s.world_s, s.render_s, s.metrics_s
            );
        }
        all.push(serde_json::json!({"controller": c, "stats": st}));
    }
    let _ = std::fs::remove_dir(&dir);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&all)?);
    }
    Ok(ExitCode::SUCCESS)
}

fn tempfile_dir() -> anyhow::Result<std::path::PathBuf> {
    let d = std::env::temp_dir().join(format!("vpd-bench-replay-{}", std::process::id()));
    std::fs::create_dir_all(&d).map_err(|e| anyhow::anyhow!("{}: {e}", d.display()))?;
    Ok(d)
}

fn render(a: RenderArgs) -> anyhow::Result<ExitCode> {
    let (w, h) = crate::cmd::synth::parse_size(&a.size)?;
    anyhow::ensure!(a.frames >= 1, "--frames: expected at least 1");
    let r = vpd_sim::synth::bench_render(vpd_sim::Camera::with_size(w, h), a.frames)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "render {}x{}: {:.0} frames/s per core, {:.0} frames/s on {} threads ({} frames, lead car in view)",
            r.width, r.height, r.frames_per_s_per_core, r.frames_per_s, r.threads, r.frames
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// Full-size graphs of the paper's Table VI: file stem, training/export.py backbone, paper row.
const FULL_SIZE: [(&str, &str, &str); 3] = [
    ("mtunet_1x", "unet1x", "MTUNet_1x"),
    ("mtunet_2x", "unet2x", "MTUNet_2x"),
    ("mtmresunet", "mresunet", "MTMResUNet"),
];

fn perception(a: PerceptionArgs) -> anyhow::Result<ExitCode> {
    use vpd_perception::bench;
    let mut models: Vec<(String, std::path::PathBuf, Option<String>)> = Vec::new();
    if a.models.is_empty() {
        let shipped = crate::paths::model(None)?;
        models.push(("shipped".into(), shipped.clone(), None));
        push_int8_sibling(&mut models, "shipped", &shipped, None);
        let dir = a.models_dir.clone().unwrap_or_else(|| {
            let cache = std::env::var_os("XDG_CACHE_HOME")
                .map(std::path::PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".cache")))
                .unwrap_or_else(|| ".".into());
            cache.join("vpd/bench-models")
        });
        let mut calibration = None;
        for (stem, backbone, paper) in FULL_SIZE {
            let path = dir.join(format!("{stem}.onnx"));
            if a.export {
                if !path.exists() {
                    export_full_size(backbone, &path)?;
                }
                let int8 = path.with_extension("int8.onnx");
                if !int8.exists() {
                    let data = match &calibration {
                        Some(c) => c,
                        None => calibration.insert(CalibrationFrames::make(&dir)?),
                    };
                    quantize_full_size(&path, &int8, &data.dir.join("data"))?;
                }
            }
            models.push((paper.to_string(), path.clone(), Some(paper.to_string())));
            push_int8_sibling(&mut models, paper, &path, Some(paper.to_string()));
        }
    } else {
        for m in &a.models {
            let (name, path) = m
                .split_once('=')
                .ok_or_else(|| anyhow::anyhow!("--model {m:?}: expected NAME=PATH"))?;
            let paper = bench::PAPER_TABLE_VI
                .iter()
                .find(|r| r.0 == name.trim_end_matches("-int8"))
                .map(|r| r.0.to_string());
            models.push((name.to_string(), path.into(), paper));
        }
    }
    let opts = bench::BenchOptions {
        models,
        seconds: a.seconds,
        threads: a.threads,
        scaling: !a.no_scaling,
        log: a.log.clone(),
    };
    let quiet = a.json;
    let r = bench::run(&opts, &mut |what| {
        if !quiet {
            eprintln!("bench perception: {what}");
        }
    })?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "perception on {} cores: {} session(s) x {} thread(s) (as vpd infer); matmul fp32 {:.1} GFLOP/s, int8 {:.1} GOP/s (ONNX Runtime, 1024^3, {} threads)",
        r.cores, r.parallelism.sessions, r.parallelism.threads_per_session, r.matmul_gflops, r.matmul_int8_gops, r.threads
    );
    println!(
        "{:<17} {:>5} {:>7} {:>8} {:>8} {:>9} {:>9} {:>9} {:>9} {:>10} {:>10} {:>9} {:>10} {:>11}",
        "model",
        "prec",
        "GMACs",
        "FPS b1",
        "FPS b8",
        "best b1",
        "best b8",
        "infer b1",
        "infer b8",
        "cpu ms b1",
        "cpu ms b8",
        "roofline",
        "paper FPS",
        "paper GMACs"
    );
    for m in &r.models {
        let o = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |v| format!("{v:.p$}"));
        println!(
            "{:<17} {:>5} {:>7} {:>8.2} {:>8.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>10.1} {:>10.1} {:>9} {:>10} {:>11}",
            m.name, m.precision, o(m.macs_g, 2), m.fps_b1, m.fps_b8, m.fps_b1_best, m.fps_b8_best, m.inference_fps_b1, m.inference_fps_b8, m.cpu_ms_b1, m.cpu_ms_b8, o(m.roofline_fps, 1), o(m.paper_fps, 2), o(m.paper_macs_g, 2)
        );
    }
    println!("(paper: RTX 2080 Ti GPU, Det + Seg + Pose; here: this CPU, FPS end to end incl. JPEG decode and post-processing,");
    println!(" median and best of windows of 8 frames per session; roofline = matmul rate of the model's precision / (2 x MACs))");
    println!(
        "lane post-processing alone: {:.3} ms per frame",
        r.lane_postprocess_ms
    );
    if let Some(s) = &r.scaling {
        println!(
            "threads (batch 1, best window): {} {:.2} FPS on 1; on 2: {:.2} FPS as one session ({:.2}x), {:.2} FPS as two sessions of one thread ({:.2}x)",
            s.model, s.fps_1_thread, s.fps_2_threads, s.speedup, s.fps_2_sessions, s.speedup_sessions
        );
    }
    for s in &r.skipped {
        println!("skipped: {s}");
    }
    Ok(ExitCode::SUCCESS)
}

/// `STEM.int8.onnx` beside `STEM.onnx`, as NAME-int8, when that file exists (training/quantize.py
/// writes it there).
fn push_int8_sibling(
    models: &mut Vec<(String, std::path::PathBuf, Option<String>)>,
    name: &str,
    fp32: &std::path::Path,
    paper: Option<String>,
) {
    let sibling = fp32.with_extension("int8.onnx");
    if sibling != fp32 && sibling.is_file() {
        models.push((format!("{name}-int8"), sibling, paper));
    }
}

/// The Python with PyTorch and onnx: the training venv (`scripts/setup --training`, named by
/// scripts/env.sh), else the main venv, else `python3`.
fn training_python() -> std::path::PathBuf {
    ["VPD_TRAIN_VENV", "VPD_VENV"]
        .iter()
        .filter_map(std::env::var_os)
        .map(|v| std::path::PathBuf::from(v).join("bin/python"))
        .find(|p| p.is_file())
        .unwrap_or_else(|| "python3".into())
}

/// Training frames to calibrate the int8 graphs on: a `vpd dataset export` of a 12 s drive of
/// track-a (and one of random:1 as its test split), in a hidden folder of the models directory that is removed when dropped.
struct CalibrationFrames {
    dir: std::path::PathBuf,
}

impl CalibrationFrames {
    fn make(models_dir: &std::path::Path) -> anyhow::Result<CalibrationFrames> {
        let dir = models_dir.join(format!(".calibration-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        let me = CalibrationFrames { dir };
        let exe = std::env::current_exe()?;
        // The split of `dataset export` is by track: track-a trains (calibrates), random:1 is
        // the test split (quantize.py's check, off here).
        let (train, test) = (me.dir.join("track-a.mcap"), me.dir.join("random-1.mcap"));
        let os = |v: &[&str]| v.iter().map(std::ffi::OsString::from).collect::<Vec<_>>();
        let mut steps = Vec::new();
        for (track, log) in [("track-a", &train), ("random:1", &test)] {
            let mut args = os(&[
                "-q",
                "synth",
                "--track",
                track,
                "--duration",
                "12",
                "--seed",
                "1",
                "-o",
            ]);
            args.push(log.into());
            steps.push(args);
        }
        let mut export = os(&["-q", "dataset", "export"]);
        export.extend([
            train.into(),
            test.into(),
            "--out".into(),
            me.dir.join("data").into(),
        ]);
        export.extend(os(&["--every", "5", "--test-track", "random:1"]));
        steps.push(export);
        eprintln!("making calibration frames in {}", me.dir.display());
        for args in steps {
            let st = std::process::Command::new(&exe)
                .args(&args)
                .stdout(std::process::Stdio::null())
                .status()?;
            anyhow::ensure!(st.success(), "vpd {args:?} failed ({st})");
        }
        Ok(me)
    }
}

impl Drop for CalibrationFrames {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Runs `training/SCRIPT` with `args` in the training Python, its report on stdout dropped (it
/// would corrupt --json); `needs` says what a failure is likely missing.
fn run_training_script(script: &str, args: &[&std::ffi::OsStr], needs: &str) -> anyhow::Result<()> {
    let rel = format!("training/{script}");
    let path = crate::paths::find(&rel)
        .map_err(|e| anyhow::anyhow!("{e}: the full-size graphs are made by the training code"))?;
    let py = training_python();
    let st = std::process::Command::new(&py)
        .arg(&path)
        .args(args)
        .stdout(std::process::Stdio::null())
        .status()
        .map_err(|e| anyhow::anyhow!("running {}: {e}", py.display()))?;
    anyhow::ensure!(st.success(), "{rel} {args:?} failed ({st}; it needs {needs})");
    Ok(())
}

fn quantize_full_size(
    fp32: &std::path::Path,
    out: &std::path::Path,
    data: &std::path::Path,
) -> anyhow::Result<()> {
    eprintln!("quantizing {} to {}", fp32.display(), out.display());
    let os = std::ffi::OsStr::new;
    run_training_script(
        "quantize.py",
        &[
            os("--model"),
            fp32.as_os_str(),
            os("--data"),
            data.as_os_str(),
            os("--out"),
            out.as_os_str(),
            os("--frames"),
            os("16"),
            os("--check-frames"),
            os("0"),
        ],
        "the training venv: scripts/setup --training",
    )
}

fn export_full_size(backbone: &str, out: &std::path::Path) -> anyhow::Result<()> {
    eprintln!(
        "exporting {backbone} (width 1, random weights) to {}",
        out.display()
    );
    let os = std::ffi::OsStr::new;
    run_training_script(
        "export.py",
        &[
            os("--untrained"),
            os("--backbone"),
            os(backbone),
            os("--width"),
            os("1"),
            os("--out"),
            out.as_os_str(),
        ],
        "PyTorch: scripts/setup --training",
    )
}

fn control(a: ControlArgs) -> anyhow::Result<ExitCode> {
    if a.samples == 0 {
        anyhow::bail!("--samples must be at least 1");
    }
    let report = vpd_control::bench::run(&vpd_control::ControlParams::default(), a.samples, a.seed);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{:<20} {:>10} {:>10} {:>10} {:>10} {:>8} {:>10}",
        "solver", "warm p50", "warm p99", "cold p50", "cold p99", "iters", "paper"
    );
    let row = |name: &str, e: &vpd_control::bench::BenchEntry| {
        let paper = e.paper_ms.map_or("-".to_string(), |ms| format!("{ms:.2} ms"));
        println!(
            "{:<20} {:>8.2}us {:>8.2}us {:>8.2}us {:>8.2}us {:>8.1} {:>10}",
            name, e.warm.p50_us, e.warm.p99_us, e.cold.p50_us, e.cold.p99_us, e.mean_iterations, paper
        );
    };
    row("lateral_cilqr", &report.lateral_cilqr);
    row("longitudinal_cilqr", &report.longitudinal_cilqr);
    row("lateral_sqp", &report.lateral_sqp);
    row("longitudinal_sqp", &report.longitudinal_sqp);
    row("  clarabel only", &report.lateral_sqp_clarabel);
    row("  clarabel only", &report.longitudinal_sqp_clarabel);
    row("vpc", &report.vpc);
    println!(
        "(SQP: the active-set iteration settled {:.0}% of the warm lateral and {:.0}% of the warm longitudinal solves; \"clarabel only\": every solve through the QP solver, lateral then longitudinal)",
        100.0 * report.lateral_sqp_guess_share,
        100.0 * report.longitudinal_sqp_guess_share
    );
    println!("({} solves each, seed {}; paper: Table IX averages on an i9-9900K, SQP there is ACADO; its VPC time includes lane post-processing)", report.samples, report.seed);
    Ok(ExitCode::SUCCESS)
}
