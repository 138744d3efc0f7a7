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
    }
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
