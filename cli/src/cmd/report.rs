use clap::Args as ClapArgs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Summarise a run or a sweep as the paper's Table VIII (MAE of heading and offset; speed and
/// gap for car following) and Table IX (computation times), with the paper's numbers beside, and
/// draw heading and offset against distance per run (PNG), like the paper's Figs. 6-14.
#[derive(ClapArgs)]
pub struct Args {
    /// A metrics file of `vpd replay` or a folder of `vpd sweep`.
    pub input: PathBuf,
    /// Print JSON instead of Markdown.
    #[arg(long)]
    pub json: bool,
    /// Also write the Markdown (or JSON with --json) here.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Write one figure per run into this folder (RUN.png).
    #[arg(long)]
    pub figures: Option<PathBuf>,
    /// Overwrite an existing output (-o, and figures of the same names).
    #[arg(long)]
    pub force: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    // The inputs: the argument and, for a sweep, each of its metrics files.
    let found = vpd_replay::runs::find_runs(&a.input)?;
    let inputs: Vec<&Path> = std::iter::once(a.input.as_path())
        .chain(found.iter().map(|(p, _)| p.as_path()))
        .collect();
    if let Some(out) = &a.output {
        crate::outputs::file(out, &inputs, a.force)?;
    }
    if let Some(dir) = &a.figures {
        crate::outputs::folder(dir, &inputs, a.force, crate::outputs::Folder::Added)?;
    }
    let runs = vpd_replay::runs::load_runs(&a.input)?;
    let figures: Vec<PathBuf> = match &a.figures {
        Some(dir) => runs
            .iter()
            .map(|r| dir.join(format!("{}.png", r.label())))
            .collect(),
        None => Vec::new(),
    };
    for p in &figures {
        crate::outputs::file(p, &inputs, a.force)?;
    }

    let report = vpd_replay::report::build(&runs);
    let text = if a.json {
        report.to_json()
    } else {
        report.to_markdown()
    };
    println!("{text}");
    if let Some(out) = &a.output {
        let (atomic, mut file) = vpd_log::AtomicFile::create(out)?;
        file.write_all(text.as_bytes())
            .map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
        atomic.commit(file)?;
    }
    if let Some(dir) = &a.figures {
        std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        let pb = crate::progress::bar(runs.len() as u64, "figures");
        for (r, p) in runs.iter().zip(&figures) {
            vpd_replay::plot::run_figure(r, p)?;
            pb.inc(1);
        }
        pb.finish_and_clear();
        eprintln!("{} figures in {}", runs.len(), dir.display());
    }
    Ok(ExitCode::SUCCESS)
}
