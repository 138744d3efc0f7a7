//! The log tools: `vpd recover`, `vpd doctor`, `vpd cat`, `vpd filter`, `vpd merge`. Each parses
//! its flags, checks its output with `outputs`, and calls `vpd_log` (`vpd_table` for cat).
pub use crate::cmd::select::SelectArgs;
use clap::Args as ClapArgs;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

fn bar_progress(what: &str) -> (indicatif::ProgressBar, impl Fn(u64, u64)) {
    let bar = crate::progress::bar(0, what);
    let b = bar.clone();
    (bar, move |done: u64, total: u64| {
        b.set_length(total.max(done));
        b.set_position(done);
    })
}

/// Recover the messages of a damaged or truncated MCAP file into a new, valid, indexed one.
///
/// The input is read record by record from its start (its summary is not trusted). Chunks are
/// streamed, so a chunk cut by a truncation still gives every message before the cut; a damaged
/// record is skipped to the next readable one. Schemas, channels, metadata and attachments are
/// kept. The output gets zstd chunks, message and chunk indexes, statistics and a summary. What
/// was lost is reported by byte offset.
///
/// Exit codes: 0 every record was read; 3 the output was written but something was lost (see the
/// report); 1 nothing could be written (the input unreadable); 2 usage (an output that is the
/// input, or exists without --force).
#[derive(ClapArgs)]
pub struct RecoverArgs {
    /// The damaged MCAP file.
    pub input: PathBuf,
    /// The recovered MCAP file (never the input).
    #[arg(short, long, value_name = "OUT")]
    pub output: PathBuf,
    /// Overwrite an existing output.
    #[arg(long)]
    pub force: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn recover(a: RecoverArgs) -> anyhow::Result<ExitCode> {
    crate::outputs::file(&a.output, &[&a.input], a.force)?;
    let (bar, progress) = bar_progress("bytes");
    let r = vpd_log::recover::recover(&a.input, &a.output, &vpd_log::WriterOptions::default(), &progress)?;
    bar.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{}", r.to_text());
    }
    Ok(if r.complete() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(3)
    })
}

/// Check the structure of MCAP files, as the mcap CLI's doctor does.
///
/// Checks: magic and record framing; Header; Schema and Channel records (reserved ids, schema
/// references, duplicates that differ, summary copies missing from the data section); every chunk
/// decompressed, its CRC, sizes and message time range checked, overlaps with the chunk before;
/// message log-time order; message indexes against their chunk's messages; chunk, attachment and
/// metadata indexes against their records; Statistics against the counted records; data section,
/// summary and attachment CRCs; summary offsets.
///
/// Exit codes: 0 clean; 4 warnings only (legal but worth knowing: messages out of log-time order,
/// overlapping chunks, channels not repeated in the summary); 3 errors (the file is wrong: readers
/// may fail or miss data); 1 a file could not be read at all (missing, a folder); 2 usage. With
/// several files: 1 if one could not be read, else 3 if one has errors, else 4 if one has
/// warnings.
#[derive(ClapArgs)]
pub struct DoctorArgs {
    /// MCAP files to check.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Messages going back in log time are an error, not a warning.
    #[arg(long)]
    pub strict_message_order: bool,
    /// Print JSON (one object per file, in an array when several).
    #[arg(long)]
    pub json: bool,
}

pub fn doctor(a: DoctorArgs) -> anyhow::Result<ExitCode> {
    let opts = vpd_log::doctor::DoctorOptions {
        strict_message_order: a.strict_message_order,
    };
    let mut out = Vec::new();
    let mut unreadable = false;
    for f in &a.files {
        match vpd_log::doctor::doctor_with(f, opts) {
            Ok(d) => {
                if !a.json {
                    print!("{}", d.to_text());
                }
                out.push(d);
            }
            Err(e) if a.files.len() == 1 => return Err(e.into()),
            Err(e) => {
                eprintln!("error: {e}");
                unreadable = true;
            }
        }
    }
    let code = if unreadable {
        1
    } else if out.iter().any(|d| !d.errors.is_empty()) {
        3
    } else if out.iter().any(|d| !d.warnings.is_empty()) {
        4
    } else {
        0
    };
    if a.json {
        if out.len() == 1 && a.files.len() == 1 {
            println!("{}", serde_json::to_string_pretty(&out[0])?);
        } else {
            println!("{}", serde_json::to_string_pretty(&out)?);
        }
    }
    Ok(ExitCode::from(code))
}

/// Copy the messages of chosen topics and a log-time range of an MCAP file into a new one.
///
/// Messages are copied as they are (bytes, sequence numbers, times), with the schemas and channels
/// of the chosen topics and every Metadata and Attachment record. An indexed input is read through
/// its chunk indexes: chunks outside the range, or without a chosen topic, are not read or
/// decompressed. The output gets zstd chunks, indexes, statistics and a summary.
#[derive(ClapArgs)]
pub struct FilterArgs {
    /// The MCAP file to filter.
    pub input: PathBuf,
    /// The new MCAP file (never the input).
    #[arg(short, long, value_name = "OUT")]
    pub output: PathBuf,
    #[command(flatten)]
    pub select: SelectArgs,
    /// Overwrite an existing output.
    #[arg(long)]
    pub force: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

fn report(r: &vpd_log::copy::CopyReport, json: bool) -> anyhow::Result<ExitCode> {
    if json {
        println!("{}", serde_json::to_string_pretty(r)?);
    } else {
        print!("{}", r.to_text());
    }
    Ok(ExitCode::SUCCESS)
}

pub fn filter(a: FilterArgs) -> anyhow::Result<ExitCode> {
    crate::outputs::file(&a.output, &[&a.input], a.force)?;
    let sel = a.select.selection()?;
    let (bar, progress) = bar_progress("messages");
    let r = vpd_log::copy::filter(
        &a.input,
        &a.output,
        &sel,
        &vpd_log::WriterOptions::default(),
        &progress,
    )?;
    bar.finish_and_clear();
    report(&r, a.json)
}

/// Merge MCAP files into one, messages in log-time order.
///
/// Schemas and channels that are the same in several inputs (same topic, schema, message encoding
/// and metadata) become one; the others stay apart (two channels of one topic if they differ).
/// Messages of equal log time come in the order of the inputs. Metadata and attachments of every
/// input are kept. Topic and time selection as in `vpd filter` (times from the earliest input's
/// first message).
#[derive(ClapArgs)]
pub struct MergeArgs {
    /// The MCAP files to merge.
    #[arg(required = true, num_args = 1..)]
    pub inputs: Vec<PathBuf>,
    /// The merged MCAP file (none of the inputs).
    #[arg(short, long, value_name = "OUT")]
    pub output: PathBuf,
    #[command(flatten)]
    pub select: SelectArgs,
    /// Overwrite an existing output.
    #[arg(long)]
    pub force: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn merge(a: MergeArgs) -> anyhow::Result<ExitCode> {
    let inputs: Vec<&Path> = a.inputs.iter().map(PathBuf::as_path).collect();
    crate::outputs::file(&a.output, &inputs, a.force)?;
    let sel = a.select.selection()?;
    let (bar, progress) = bar_progress("messages");
    let r = vpd_log::copy::merge(
        &a.inputs,
        &a.output,
        &sel,
        &vpd_log::WriterOptions::default(),
        &progress,
    )?;
    bar.finish_and_clear();
    report(&r, a.json)
}

/// How `vpd cat` shows bytes fields.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum BytesArg {
    /// `{"bytes": N}` in place of the data.
    Elide,
    /// The data in standard base64.
    Base64,
}

/// Print the messages of an MCAP log as JSON lines, decoded from the schemas stored in it.
///
/// One object per line: topic, log_time, publish_time (ns), sequence, schema, and message (the
/// decoded fields; enums by name; bytes fields elided to their length unless --bytes base64).
/// Protobuf channels are decoded from the FileDescriptorSet of their schema (any writer's); a
/// message that does not decode, or another encoding, gives `error` and its `data` instead. In
/// log-time order for an indexed log.
#[derive(ClapArgs)]
pub struct CatArgs {
    /// The MCAP log.
    pub log: PathBuf,
    #[command(flatten)]
    pub select: SelectArgs,
    /// How bytes fields (image data, masks) are shown.
    #[arg(long, value_enum, default_value = "elide")]
    pub bytes: BytesArg,
}

pub fn cat(a: CatArgs) -> anyhow::Result<ExitCode> {
    let sel = a.select.selection()?;
    let mode = match a.bytes {
        BytesArg::Elide => vpd_table::json::BytesMode::Elide,
        BytesArg::Base64 => vpd_table::json::BytesMode::Base64,
    };
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::with_capacity(1 << 16, stdout.lock());
    match vpd_table::json::cat(&a.log, &sel, mode, &mut out) {
        Ok(_) => Ok(ExitCode::SUCCESS),
        // `vpd cat LOG | head` is no error.
        Err(vpd_table::Error::Io { source, .. }) if source.kind() == std::io::ErrorKind::BrokenPipe => {
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => Err(e.into()),
    }
}
