use crate::cmd::replay::ClosedArgs;
use clap::Args as ClapArgs;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use vpd_replay::sweep::{plan, run_cells, CellState, Grid};
use vpd_replay::LatencyProfile;

/// Run a grid of closed-loop runs (controllers x tracks x speeds x latency profiles x perception)
/// in parallel into Hive-partitioned Parquet that Polars reads as one table
/// (OUT/controller=…/track=…/speed=…/latency=…/perception=…/part-0.parquet). A finished cell is
/// not run again while the configuration recorded in its file is the cell's; a cell whose settings
/// changed runs again, and the sweep says which setting differed.
///
/// `--plan` lists the cells (index, partition, state) and runs nothing; `--cell` runs only the
/// cells of those indices, with the same resume rules: how `python -m vpd_fleet sweep` runs one
/// cell per Ray task with this binary's own naming and resume.
#[derive(ClapArgs)]
pub struct Args {
    /// Output folder: created, or continued (cells finished with the same settings are kept).
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// Controllers, comma separated (see `vpd replay --help`).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "vpc-cilqr,cilqr,vpc-sqp,sqp",
        value_parser = crate::cmd::replay::controller_names()
    )]
    pub controllers: Vec<vpd_control::Controller>,
    /// Tracks, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "track-a")]
    pub tracks: Vec<String>,
    /// Speeds, km/h, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "76")]
    pub speeds: Vec<f64>,
    /// Latency profiles, comma separated (measured, paper, fixed:MS).
    #[arg(long, value_delimiter = ',', default_value = "paper")]
    pub latency: Vec<String>,
    /// Perception sources, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "oracle", value_parser = crate::cmd::replay::perception_names())]
    pub perception: Vec<vpd_replay::Perception>,
    /// Cells run at once (default: the cores).
    #[arg(short = 'j', long)]
    pub jobs: Option<usize>,
    /// Print the grid's cells as JSON on stdout (index, file, state and what changed) and run
    /// nothing.
    #[arg(long)]
    pub plan: bool,
    /// Run only the cells of these indices (comma separated, as `--plan` numbers them: grid order,
    /// controllers outermost); the other cells are neither read nor run.
    #[arg(long, value_delimiter = ',', value_name = "INDEX")]
    pub cell: Vec<usize>,
    /// Print what the sweep did as JSON on stdout (cells, skipped, ran with outcomes, failed).
    #[arg(long)]
    pub json: bool,
    // Last: clap's help headings carry on past a flattened struct's.
    #[command(flatten)]
    pub closed: ClosedArgs,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let latencies = a
        .latency
        .iter()
        .map(|l| l.parse::<LatencyProfile>())
        .collect::<Result<Vec<_>, _>>()?;
    let grid = Grid {
        controllers: a.controllers.clone(),
        tracks: a.tracks.clone(),
        speeds_kmh: a.speeds.clone(),
        latencies,
        perceptions: a.perception.clone(),
        base: a.closed.base_config(),
    };
    let inputs = crate::cmd::replay::run_inputs(
        &a.closed,
        &a.tracks,
        a.perception.contains(&vpd_replay::Perception::Model),
    );
    let inputs: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
    crate::outputs::folder(&a.output, &inputs, false, crate::outputs::Folder::Added)?;
    let mut cells = grid.cells(&a.output)?;
    let mut index: Vec<usize> = (0..cells.len()).collect();
    if !a.cell.is_empty() {
        if let Some(i) = a.cell.iter().find(|&&i| i >= cells.len()) {
            return Err(crate::outputs::usage(format!(
                "--cell {i}: the grid has {} cells (0 to {})",
                cells.len(),
                cells.len() - 1
            )));
        }
        index = a.cell.clone();
        index.sort_unstable();
        index.dedup();
        cells = index.iter().map(|&i| cells[i].clone()).collect();
    }
    let states = plan(&cells);
    if a.plan {
        let listed: Vec<serde_json::Value> = cells
            .iter()
            .zip(&states)
            .zip(&index)
            .map(|((c, s), i)| {
                let (state, changes) = match s {
                    CellState::Missing => ("missing", vec![]),
                    CellState::Finished => ("finished", vec![]),
                    CellState::Changed(d) => ("changed", d.clone()),
                };
                serde_json::json!({
                    "index": i,
                    "path": c.path,
                    "partition": c.path.parent().and_then(|p| p.strip_prefix(&a.output).ok()),
                    "state": state,
                    "changes": changes,
                    "config": c.config,
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "output": a.output,
                "version": env!("CARGO_PKG_VERSION"),
                "inputs": inputs,
                "cells": listed,
            }))?
        );
        return Ok(ExitCode::SUCCESS);
    }
    std::fs::create_dir_all(&a.output).map_err(|e| anyhow::anyhow!("{}: {e}", a.output.display()))?;
    let jobs = a
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let pb = crate::progress::bar(cells.len() as u64, "sweep");
    pb.set_position(states.iter().filter(|s| !s.runs()).count() as u64);
    for (cell, state) in cells.iter().zip(&states) {
        if let CellState::Changed(d) = state {
            pb.suspend(|| {
                eprintln!(
                    "{}: changed ({}): running it again",
                    cell.path.display(),
                    d.join(", ")
                )
            });
        }
    }
    let s = run_cells(
        &cells,
        &states,
        jobs,
        |cell| {
            let model = crate::cmd::replay::model_perception(&cell.config)
                .map_err(|e| vpd_replay::Error::Config(e.to_string()))?;
            vpd_replay::closed::run(&cell.config, &cell.path, model, None, |_| {}).map(|st| st.outcome)
        },
        |cell, r| {
            pb.inc(1);
            match r {
                Ok(o) => pb.println(format!("{}: {} at {:.0} m", cell.path.display(), o.end, o.s_m)),
                Err(e) => pb.println(format!("{}: FAILED: {e}", cell.path.display())),
            }
        },
    )?;
    pb.finish_and_clear();
    eprintln!(
        "sweep: {} cells, {} already finished, {} run, {} failed{}: {}",
        s.cells,
        s.skipped,
        s.ran.len(),
        s.failed.len(),
        match s.changed.len() {
            0 => String::new(),
            n => format!(" ({n} of them run again for changed settings)"),
        },
        a.output.display()
    );
    for (p, e) in &s.failed {
        eprintln!("failed: {}: {e}", p.display());
    }
    if a.json {
        let ran: Vec<serde_json::Value> = s
            .ran
            .iter()
            .map(|(p, o)| serde_json::json!({"path": p, "outcome": o}))
            .collect();
        let failed: Vec<serde_json::Value> = s
            .failed
            .iter()
            .map(|(p, e)| serde_json::json!({"path": p, "error": e}))
            .collect();
        let changed: Vec<serde_json::Value> = s
            .changed
            .iter()
            .map(|(p, d)| serde_json::json!({"path": p, "changes": d}))
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({
                "cells": s.cells,
                "skipped": s.skipped,
                "ran": ran,
                "failed": failed,
                "changed": changed,
            }))?
        );
    }
    Ok(if s.failed.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
