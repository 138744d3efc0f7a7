use clap::Args as ClapArgs;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use vpd_log::copy::TimeArg;

/// Decode topics of MCAP logs into Parquet tables, from the protobuf schemas stored in the files.
///
/// One log: OUT/<topic>.parquet per topic (`/ego/state` -> `ego.state.parquet`). Several logs:
/// OUT/topic=<topic>/log=<log>/part.parquet, which Polars, pyarrow and DuckDB read as one table
/// with hive partitioning. Columns: `log` (the file's stem), `log_time` (timestamp, ns, UTC), then
/// the message's fields: nested messages flattened as `left.c0`, repeated fields as lists, enums
/// by name, google.protobuf.Timestamp as timestamps. Bytes fields (images, masks) are left out
/// unless --with-bytes.
#[derive(ClapArgs)]
pub struct Args {
    /// MCAP logs with protobuf topics (any writer's); their file names must differ.
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// A topic to export (repeatable). Default: every topic with a protobuf schema.
    #[arg(long = "topic", value_name = "TOPIC")]
    pub topics: Vec<String>,
    /// The time range, as in `vpd cat` and `vpd filter` (with several logs, seconds count from
    /// the earliest first message).
    #[command(flatten)]
    pub range: crate::cmd::select::RangeArgs,
    /// Only messages with log_time >= NS (the same as --start NSns).
    #[arg(long, value_name = "NS", conflicts_with = "start", hide = true)]
    pub start_ns: Option<u64>,
    /// Only messages with log_time < NS (the same as --end NSns).
    #[arg(long, value_name = "NS", conflicts_with = "end", hide = true)]
    pub end_ns: Option<u64>,
    /// Keep bytes fields (image data, masks) as binary columns.
    #[arg(long)]
    pub with_bytes: bool,
    /// The output folder (built beside it and renamed when complete; it may not hold a LOG).
    #[arg(short, long, value_name = "DIR")]
    pub out: PathBuf,
    /// Replace an existing output folder.
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let inputs: Vec<&Path> = a.logs.iter().map(PathBuf::as_path).collect();
    crate::outputs::folder(&a.out, &inputs, a.force, crate::outputs::Folder::Replaced)?;
    let (start, end) = a.range.checked()?;
    let (start, end) = (
        start.or(a.start_ns.map(TimeArg::Absolute)),
        end.or(a.end_ns.map(TimeArg::Absolute)),
    );
    // Seconds count from the earliest first message of the logs (as in `vpd merge`).
    let base = if matches!(start, Some(TimeArg::FromStart(_))) || matches!(end, Some(TimeArg::FromStart(_))) {
        let mut first = None::<u64>;
        for l in &a.logs {
            if let Some(t) = vpd_log::copy::first_log_time(l)? {
                first = Some(first.map_or(t, |f| f.min(t)));
            }
        }
        first.unwrap_or(0)
    } else {
        0
    };
    let (start, end) = (start.map(|t| t.resolve(base)), end.map(|t| t.resolve(base)));
    if let (Some(s), Some(e)) = (start, end) {
        if e <= s {
            return Err(crate::outputs::usage(format!(
                "the end {e} ns is not after the start {s} ns: expected a non-empty range"
            )));
        }
    }
    let opts = vpd_table::ExportOptions {
        topics: a.topics,
        start,
        end,
        table: vpd_table::TableOptions {
            with_bytes: a.with_bytes,
        },
    };
    let bar = crate::progress::bar(0, "messages");
    let progress = |done: u64, total: u64| {
        bar.set_length(total.max(done));
        bar.set_position(done);
    };
    let s = match vpd_table::export(&a.logs, &a.out, &opts, &progress) {
        Ok(s) => s,
        Err(vpd_table::Error::Usage(m)) => return Err(crate::outputs::usage(m)),
        Err(e) => return Err(e.into()),
    };
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{}: {} messages of {} logs in {:.2} s ({:.0} messages/s, {:.1} MB/s of messages)",
        s.out.display(),
        s.messages,
        s.logs.len(),
        s.seconds,
        s.messages as f64 / s.seconds.max(1e-9),
        s.message_bytes as f64 / 1e6 / s.seconds.max(1e-9)
    );
    for t in &s.topics {
        let left: Vec<String> = t
            .left_out
            .iter()
            .map(|l| format!("{} ({})", l.field, reason(l.reason)))
            .collect();
        println!(
            "  {:<28} {:>8} rows  {:>3} columns  {}  {}{}",
            t.topic,
            t.rows,
            t.columns.len(),
            t.schema,
            t.path.display(),
            if left.is_empty() {
                String::new()
            } else {
                format!("  left out: {}", left.join(", "))
            }
        );
    }
    for k in &s.skipped {
        println!("  skipped {} in {}: {}", k.topic, k.log.display(), k.reason);
    }
    Ok(ExitCode::SUCCESS)
}

fn reason(r: vpd_table::LeftOutReason) -> &'static str {
    match r {
        vpd_table::LeftOutReason::Bytes => "bytes; --with-bytes keeps it",
        vpd_table::LeftOutReason::Recursive => "recursive message",
        vpd_table::LeftOutReason::Empty => "no fields",
    }
}
