use anyhow::Context;
use clap::{Args as ClapArgs, Subcommand};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use vpd_sim::Track;

/// Inspect tracks of the synthetic world.
#[derive(ClapArgs)]
pub struct Args {
    #[command(subcommand)]
    pub command: TrackCommand,
}

#[derive(Subcommand)]
pub enum TrackCommand {
    /// Length, curvature, closure and lanes of a track; optionally a top view as PNG.
    Show(ShowArgs),
}

#[derive(ClapArgs)]
pub struct ShowArgs {
    /// track-a, track-b, torcs:PATH (a TORCS track XML) or random:SEED[:MAX_CURVATURE[:arcs]].
    pub track: String,
    /// Length of a random track, m.
    #[arg(long, default_value_t = 3000.0)]
    pub length: f64,
    /// Maximum curvature of a random track, 1/m.
    #[arg(long, default_value_t = 0.04)]
    pub max_curvature: f64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Draw the track from above, curvature coloured (red left, blue right), to this PNG.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Size of the PNG, pixels.
    #[arg(long, default_value_t = 1024)]
    pub size: u32,
    /// Overwrite an existing --png file.
    #[arg(long)]
    pub force: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    match a.command {
        TrackCommand::Show(a) => show(a),
    }
}

fn show(a: ShowArgs) -> anyhow::Result<ExitCode> {
    if let Some(p) = &a.png {
        let inputs: Vec<&std::path::Path> = crate::outputs::track_file(&a.track).into_iter().collect();
        crate::outputs::file(p, &inputs, a.force)?;
    }
    let track = Track::parse_with(&a.track, a.length, a.max_curvature)?;
    let s = track.summary();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!("track          {}", s.name);
        println!("length         {:.2} m", s.length_m);
        println!(
            "max curvature  {:.5} 1/m (radius {:.1} m)",
            s.max_curvature, s.min_radius_m
        );
        println!(
            "closure error  {:.3} m, {:.5} rad ({})",
            s.closure_error_m,
            s.closure_heading_rad,
            if s.closed { "closed" } else { "open" }
        );
        println!(
            "direction      {}",
            if s.winding > 0.0 {
                "counter-clockwise"
            } else {
                "clockwise"
            }
        );
        println!("lanes          {} x {} m", s.lane_count, s.lane_width_m);
        println!("segments       {}", s.segments);
    }
    if let Some(path) = a.png {
        let png = vpd_sim::plot::track_png(&track, a.size)?;
        let (atomic, mut file) = vpd_log::AtomicFile::create(&path)?;
        file.write_all(&png)
            .with_context(|| format!("writing {}", path.display()))?;
        atomic.commit(file)?;
    }
    Ok(ExitCode::SUCCESS)
}
