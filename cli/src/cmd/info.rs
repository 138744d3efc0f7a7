use clap::Args as ClapArgs;
use std::path::PathBuf;
use std::process::ExitCode;

/// Summarise an MCAP file.
#[derive(ClapArgs)]
pub struct Args {
    /// The MCAP file.
    pub file: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(_a: Args) -> anyhow::Result<ExitCode> {
    anyhow::bail!("vpd info is being built (issue 2)")
}
