//! `vpd bench`: solve-time percentiles measured on this machine.

use clap::{Args as ClapArgs, Subcommand};
use std::process::ExitCode;
use vpd_control::bench::BenchEntry;
use vpd_control::ControlParams;

#[derive(ClapArgs)]
pub struct Args {
    #[command(subcommand)]
    pub command: Cmd,
}

#[derive(Subcommand)]
pub enum Cmd {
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

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    match a.command {
        Cmd::Control(c) => control(c),
    }
}

fn control(a: ControlArgs) -> anyhow::Result<ExitCode> {
    if a.samples == 0 {
        anyhow::bail!("--samples must be at least 1");
    }
    let report = vpd_control::bench::run(&ControlParams::default(), a.samples, a.seed);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("{:<20} {:>10} {:>10} {:>10} {:>10} {:>8} {:>10}", "solver", "warm p50", "warm p99", "cold p50", "cold p99", "iters", "paper");
    let row = |name: &str, e: &BenchEntry| {
        let paper = e.paper_ms.map_or("-".to_string(), |ms| format!("{ms:.2} ms"));
        println!("{:<20} {:>8.2}us {:>8.2}us {:>8.2}us {:>8.2}us {:>8.1} {:>10}", name, e.warm.p50_us, e.warm.p99_us, e.cold.p50_us, e.cold.p99_us, e.mean_iterations, paper);
    };
    row("lateral_cilqr", &report.lateral_cilqr);
    row("longitudinal_cilqr", &report.longitudinal_cilqr);
    row("lateral_sqp", &report.lateral_sqp);
    row("longitudinal_sqp", &report.longitudinal_sqp);
    row("vpc", &report.vpc);
    println!("({} solves each, seed {}; paper: Table IX averages on an i9-9900K, SQP there is ACADO; its VPC time includes lane post-processing)", report.samples, report.seed);
    Ok(ExitCode::SUCCESS)
}
