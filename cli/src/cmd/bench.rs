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
}

#[derive(ClapArgs)]
pub struct ReplayBenchArgs {
    /// Controllers, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "vpc-cilqr,cilqr,stanley")]
    pub controllers: Vec<String>,
    #[arg(long, default_value = "track-a")]
    pub track: String,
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
    }
}

fn replay(a: ReplayBenchArgs) -> anyhow::Result<ExitCode> {
    let dir = tempfile_dir()?;
    let mut all = Vec::new();
    for c in &a.controllers {
        let cfg = vpd_replay::RunConfig {
            controller: c.clone(),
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
                "replay {c} on {} at {} km/h, oracle perception{}: {:.1} s simulated in {:.2} s = {:.0}x real time ({:?} at {:.0} m); control {:.2} s, world {:.2} s, render {:.2} s, metrics {:.2} s",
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
