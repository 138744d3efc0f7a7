use clap::Args as ClapArgs;
use std::path::PathBuf;
use std::process::ExitCode;

/// Ingest camera images, radar CSV, calibration or a ROS 2 bag into a vpd MCAP log.
#[derive(ClapArgs)]
pub struct Args {
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: PathBuf,
}

pub fn run(_a: Args) -> anyhow::Result<ExitCode> {
    anyhow::bail!("vpd ingest is being built (issue 2)")
}
