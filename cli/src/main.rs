//! The `vpd` binary: argument parsing, progress bars, logging and exit codes. Every piece of domain
//! logic lives in the library crates under `crates/`; a subcommand here only turns flags into a
//! call and a result into output.
//!
//! Exit codes: 0 success; 1 error (bad input, I/O, a failed solve); 2 usage error (from clap, and
//! an output refused by `outputs`: one of the inputs, or an existing file without `--force`);
//! 3 a check failed (`vpd replay --against` drifted, `vpd infer --strict` skipped a frame,
//! `vpd doctor` found errors, `vpd recover` lost part of its input); 4 `vpd doctor` found
//! warnings only.
//! `vpd ingest --strict` fails (1) on the first bad item and writes nothing.

mod cmd;
mod outputs;
mod paths;
mod progress;

use clap::{CommandFactory, Parser, Subcommand};
use std::process::ExitCode;

/// vpd: offline log replay and data engineering for a vision-based driving stack (MTUNet, lane
/// post-processing, VPC and CILQR), with MCAP at its core.
#[derive(Parser)]
#[command(name = "vpd", version, propagate_version = true, max_term_width = 100)]
struct Cli {
    /// More log output (-v info, -vv debug, -vvv trace). RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true, help_heading = "Global options")]
    verbose: u8,
    /// No progress bars and no log output below errors.
    #[arg(short, long, global = true, help_heading = "Global options")]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Convert image folders, radar CSV and ROS 2 bags into a vpd MCAP log.
    Ingest(cmd::ingest::Args),
    /// Summarise any MCAP file: profile, time range, topics, rates, gaps, chunks.
    Info(cmd::info::Args),
    /// Solve one lateral or longitudinal control problem (CILQR or SQP) and state it exactly.
    Control(cmd::control::Args),
    /// Run the perception model and lane post-processing over a log's camera frames.
    Infer(cmd::infer::Args),
    /// Training datasets: `vpd dataset export LOG... --out DIR`.
    Dataset(cmd::dataset::Args),
    /// Check MCAP files: CRCs, indexes, statistics, time order (exit 0 clean, 4 warnings, 3 errors).
    Doctor(cmd::logtools::DoctorArgs),
    /// Recover every readable message of a damaged or truncated MCAP file into a valid one.
    Recover(cmd::logtools::RecoverArgs),
    /// Print messages as JSON lines, decoded from the schemas in the log.
    Cat(cmd::logtools::CatArgs),
    /// Copy chosen topics and a time range of an MCAP file into a new one.
    Filter(cmd::logtools::FilterArgs),
    /// Merge MCAP files into one by log time, identical channels once.
    Merge(cmd::logtools::MergeArgs),
    /// Decode topics of MCAP logs into Parquet tables (Hive-partitioned by log).
    Export(cmd::export::Args),
    /// Drive the synthetic world and write a log (camera, radar, ego, ground truth).
    Synth(cmd::synth::Args),
    /// Inspect tracks of the synthetic world.
    Track(cmd::track::Args),
    /// Measure speed: the renderer, perception, the controllers.
    Bench(cmd::bench::Args),
    /// Replay a log through the controllers (open loop) or drive the synthetic world (closed loop).
    Replay(cmd::replay::Args),
    /// Run a grid of closed-loop runs in parallel into Hive-partitioned Parquet.
    Sweep(cmd::sweep::Args),
    /// Paper-style tables (VIII, IX) and figures of a run or a sweep.
    Report(cmd::report::Args),
    /// Label bounding boxes: store, review page, COCO/YOLO/VOC/CVAT, writeback, anchors, eval.
    Label(cmd::label::Args),
    /// Print a shell completion script (bash, zsh, fish, elvish or powershell).
    ///
    /// For example `vpd completions bash > ~/.local/share/bash-completion/completions/vpd`,
    /// `vpd completions zsh > ~/.zfunc/_vpd` (with ~/.zfunc in $fpath) or
    /// `vpd completions fish > ~/.config/fish/completions/vpd.fish`.
    Completions {
        /// The shell.
        shell: clap_complete::Shell,
    },
}

fn main() -> ExitCode {
    default_sigpipe();
    let cli = Cli::parse();
    init_logging(cli.verbose, cli.quiet);
    progress::set_quiet(cli.quiet);
    let result = match cli.command {
        Command::Ingest(a) => cmd::ingest::run(a),
        Command::Info(a) => cmd::info::run(a),
        Command::Control(a) => cmd::control::run(a),
        Command::Infer(a) => cmd::infer::run(a),
        Command::Dataset(a) => cmd::dataset::run(a),
        Command::Doctor(a) => cmd::logtools::doctor(a),
        Command::Recover(a) => cmd::logtools::recover(a),
        Command::Cat(a) => cmd::logtools::cat(a),
        Command::Filter(a) => cmd::logtools::filter(a),
        Command::Merge(a) => cmd::logtools::merge(a),
        Command::Export(a) => cmd::export::run(a),
        Command::Synth(a) => cmd::synth::run(a),
        Command::Track(a) => cmd::track::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Replay(a) => cmd::replay::run(a),
        Command::Sweep(a) => cmd::sweep::run(a),
        Command::Report(a) => cmd::report::run(a),
        Command::Label(a) => cmd::label::run(a),
        Command::Completions { shell } => completions(shell),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", message(&e));
            if e.downcast_ref::<outputs::UsageError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

/// Rust ignores SIGPIPE, so a write to a closed pipe (`vpd info LOG | head -1`) is an error, and
/// in `println!` a panic. A command-line tool should end quietly there, as `cat` does: the signal's
/// default action. Sockets are unaffected (the standard library sends with MSG_NOSIGNAL).
fn default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called first in main, before any other thread exists; SIG_DFL is a valid disposition.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn completions(shell: clap_complete::Shell) -> anyhow::Result<ExitCode> {
    use std::io::Write;
    let mut script = Vec::new();
    clap_complete::generate(shell, &mut Cli::command(), "vpd", &mut script);
    match std::io::stdout().lock().write_all(&script) {
        // `vpd completions bash | head` is no error.
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(ExitCode::SUCCESS),
    }
}

/// The error and its causes, joined by ": ", each said once: the library errors name their file
/// and include their source (`"{path}: {source}"`), which anyhow's chain would repeat.
fn message(e: &anyhow::Error) -> String {
    let mut s = String::new();
    for cause in e.chain() {
        let c = cause.to_string();
        if s.contains(&c) {
            continue;
        }
        if !s.is_empty() {
            s.push_str(": ");
        }
        s.push_str(&c);
    }
    s
}

fn init_logging(verbose: u8, quiet: bool) {
    use tracing_subscriber::EnvFilter;
    let level = match (quiet, verbose) {
        (true, _) => "error",
        (false, 0) => "warn",
        (false, 1) => "info",
        (false, 2) => "debug",
        _ => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(level));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}
