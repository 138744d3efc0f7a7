use clap::{Args as ClapArgs, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

/// Build training datasets from logs.
#[derive(ClapArgs)]
pub struct Args {
    #[command(subcommand)]
    pub command: DatasetCommand,
}

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Export frames (PNG), ego-lane masks, heading, road type and boxes of synthetic logs into a
    /// folder with a manifest.json, split into train and test by track (training/ reads it).
    Export(ExportArgs),
}

#[derive(ClapArgs)]
pub struct ExportArgs {
    /// Logs with /camera/front, /ground_truth/state, /ground_truth/lane_mask (and /ground_truth/boxes).
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// The output folder (built beside it and renamed when complete; it may not hold a LOG).
    #[arg(long)]
    pub out: PathBuf,
    /// A track whose frames all go to the test split (repeatable). Default: whole tracks holding
    /// about --test-fraction of the frames.
    #[arg(long = "test-track")]
    pub test_tracks: Vec<String>,
    /// Share of frames to hold out, in whole tracks, when no --test-track is given.
    #[arg(long, default_value_t = 0.1)]
    pub test_fraction: f64,
    /// Keep every n-th usable frame of each log.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Replace an existing output folder.
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    match a.command {
        DatasetCommand::Export(e) => export(e),
    }
}

fn export(a: ExportArgs) -> anyhow::Result<ExitCode> {
    let inputs: Vec<&std::path::Path> = a.logs.iter().map(PathBuf::as_path).collect();
    crate::outputs::folder(&a.out, &inputs, a.force, crate::outputs::Folder::Replaced)?;
    let total = vpd_dataset::count_frames(&a.logs)?;
    let bar = crate::progress::bar(total, "frames");
    let opts = vpd_dataset::ExportOptions {
        test_tracks: a.test_tracks,
        test_fraction: a.test_fraction,
        every: a.every,
        force: a.force,
    };
    let s = vpd_dataset::export(&a.logs, &a.out, &opts, &|n| bar.set_position(n))?;
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!(
            "{}: train {} frames ({}), test {} frames ({}), {} boxes, {} incomplete frames skipped",
            s.out.display(),
            s.train_frames,
            s.train_tracks.join(", "),
            s.test_frames,
            s.test_tracks.join(", "),
            s.boxes,
            s.skipped_incomplete
        );
    }
    Ok(ExitCode::SUCCESS)
}
