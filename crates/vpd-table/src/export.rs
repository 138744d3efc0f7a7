//! Logs to Parquet: one file per topic, Hive-partitioned by log when there are several.
use crate::table::{LeftOut, TableOptions, TopicTable};
use crate::{Error, Result};
use arrow_array::RecordBatch;
use mcap::Channel;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use prost_reflect::{DescriptorPool, MessageDescriptor};
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use vpd_log::{LogReader, ReadFilter};

/// What to export.
#[derive(Debug, Clone, Default)]
pub struct ExportOptions {
    /// Topics to export; empty: every topic with a protobuf schema.
    pub topics: Vec<String>,
    /// Log-time range `[start, end)`, ns.
    pub start: Option<u64>,
    pub end: Option<u64>,
    pub table: TableOptions,
}

/// Rows per row group, at most.
pub const ROW_GROUP_ROWS: usize = 16 * 1024;
/// Encoded message bytes buffered per topic before a row group is written (images with
/// `--with-bytes` would otherwise hold a whole log in memory).
pub const ROW_GROUP_BYTES: usize = 64 << 20;

/// What an export wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExportSummary {
    pub out: PathBuf,
    /// `file` (one log: `OUT/<topic>.parquet`) or `hive` (`OUT/topic=<topic>/log=<log>/part.parquet`).
    pub layout: Layout,
    pub logs: Vec<LogSummary>,
    pub topics: Vec<TopicSummary>,
    /// Topics of the logs that were not exported, and why.
    pub skipped: Vec<Skipped>,
    /// Messages decoded and their encoded bytes, over all logs.
    pub messages: u64,
    pub message_bytes: u64,
    pub seconds: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    File,
    Hive,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct LogSummary {
    pub path: PathBuf,
    /// The `log` column's value (and the Hive partition's).
    pub name: String,
    pub messages: u64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct TopicSummary {
    pub topic: String,
    pub schema: String,
    /// The file, or the Hive folder, relative to the output folder.
    pub path: PathBuf,
    pub rows: u64,
    /// Logs holding the topic.
    pub logs: usize,
    pub columns: Vec<String>,
    pub left_out: Vec<LeftOut>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Skipped {
    pub log: PathBuf,
    pub topic: String,
    pub reason: String,
}

/// Messages of `opts.topics` (all topics when empty) in the logs, from their statistics, for a
/// progress bar (the time range is not counted; a log without statistics counts 0 rather than
/// being read an extra time).
fn count_messages(readers: &[LogReader], opts: &ExportOptions) -> u64 {
    let mut n = 0;
    for r in readers {
        let Some(summary) = r.summary() else {
            continue;
        };
        let Some(stats) = &summary.stats else {
            continue;
        };
        n += summary
            .channels
            .values()
            .filter(|c| opts.topics.is_empty() || opts.topics.contains(&c.topic))
            .map(|c| stats.channel_message_counts.get(&c.id).copied().unwrap_or(0))
            .sum::<u64>();
    }
    n
}

/// A file or folder name for `s`: kept as is where it is plain (`[A-Za-z0-9_.-]`), '/' as '.',
/// anything else percent-encoded, which Polars, pyarrow and DuckDB decode in Hive values.
fn path_part(s: &str, slash: bool) -> String {
    let mut out = String::with_capacity(s.len());
    let body = if slash { s.trim_start_matches('/') } else { s };
    for b in body.bytes() {
        match b {
            b'a'..=b'z' | b'A'..=b'Z' | b'0'..=b'9' | b'_' | b'-' => out.push(b as char),
            b'.' if !out.is_empty() => out.push('.'),
            b'/' if slash => out.push('.'),
            _ => out.push_str(&format!("%{b:02X}")),
        }
    }
    if out.is_empty() {
        out.push('_');
    }
    out
}

/// The file-system name of a topic (`/camera/front` -> `camera.front`).
pub fn topic_dir_name(topic: &str) -> String {
    path_part(topic, true)
}

/// One topic of one log, ready to decode.
struct Job {
    topic: String,
    schema: String,
    descriptor: MessageDescriptor,
    channels: Vec<u16>,
}

/// The channels of a log: from the summary, else from a scan of the messages.
fn channels(r: &LogReader) -> Result<Vec<Arc<Channel<'static>>>> {
    if let Some(s) = r.summary() {
        if !s.channels.is_empty() {
            return Ok(s.channels.values().cloned().collect());
        }
    }
    let mut seen: BTreeMap<u16, Arc<Channel<'static>>> = BTreeMap::new();
    r.for_each(&ReadFilter::default(), |m| {
        seen.entry(m.channel.id).or_insert_with(|| m.channel.clone());
        Ok(())
    })?;
    Ok(seen.into_values().collect())
}

/// The message descriptor of a protobuf channel, from the FileDescriptorSet in its schema.
pub fn descriptor(ch: &Channel<'_>) -> std::result::Result<MessageDescriptor, String> {
    let Some(schema) = &ch.schema else {
        return Err("no schema".into());
    };
    if schema.encoding != "protobuf" || ch.message_encoding != "protobuf" {
        return Err(format!(
            "schema encoding {:?}, message encoding {:?}: expected protobuf",
            schema.encoding, ch.message_encoding
        ));
    }
    let pool = DescriptorPool::decode(schema.data.as_ref()).map_err(|e| {
        format!(
            "schema {} (id {}): expected a FileDescriptorSet ({} bytes): {e}",
            schema.name,
            schema.id,
            schema.data.len()
        )
    })?;
    pool.get_message_by_name(&schema.name).ok_or_else(|| {
        format!(
            "schema {} (id {}): its FileDescriptorSet does not define the message {}",
            schema.name, schema.id, schema.name
        )
    })
}

/// What to export from one log: the jobs, and the topics skipped.
fn plan_log(path: &Path, r: &LogReader, opts: &ExportOptions) -> Result<(Vec<Job>, Vec<Skipped>)> {
    let mut by_topic: BTreeMap<String, Vec<Arc<Channel<'static>>>> = BTreeMap::new();
    for ch in channels(r)? {
        by_topic.entry(ch.topic.clone()).or_default().push(ch);
    }
    let mut jobs = Vec::new();
    let mut skipped = Vec::new();
    for (topic, chans) in by_topic {
        if !opts.topics.is_empty() && !opts.topics.contains(&topic) {
            continue;
        }
        let first = &chans[0];
        let d = match descriptor(first) {
            Ok(d) => d,
            Err(why) if opts.topics.is_empty() => {
                skipped.push(Skipped {
                    log: path.to_path_buf(),
                    topic,
                    reason: why,
                });
                continue;
            }
            Err(why) => {
                return Err(Error::Topic {
                    path: path.to_path_buf(),
                    topic,
                    message: why,
                })
            }
        };
        // Several channels of one topic share a table when they carry the same schema.
        if let Some(other) = chans.iter().find(|c| !same_schema(c, first)) {
            return Err(Error::Topic {
                path: path.to_path_buf(),
                topic,
                message: format!(
                    "channels {} and {} carry different schemas: expected one schema per topic",
                    first.id, other.id
                ),
            });
        }
        jobs.push(Job {
            topic,
            schema: d.full_name().to_string(),
            descriptor: d,
            channels: chans.iter().map(|c| c.id).collect(),
        });
    }
    Ok((jobs, skipped))
}

fn same_schema(a: &Channel<'_>, b: &Channel<'_>) -> bool {
    match (&a.schema, &b.schema) {
        (Some(x), Some(y)) => x.name == y.name && x.data == y.data,
        (None, None) => true,
        _ => false,
    }
}

fn writer_props(log: &Path, topic: &str, schema: &str) -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(1).expect("valid zstd level"),
        ))
        .set_max_row_group_size(ROW_GROUP_ROWS)
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .set_created_by(format!("vpd {}", env!("CARGO_PKG_VERSION")))
        .set_key_value_metadata(Some(vec![
            KeyValue::new("vpd.source_log".into(), log.display().to_string()),
            KeyValue::new("vpd.topic".into(), topic.to_string()),
            KeyValue::new("vpd.schema".into(), schema.to_string()),
        ]))
        .build()
}

/// One topic of one log being written.
struct Sink {
    topic: String,
    schema: String,
    writer: ArrowWriter<File>,
    path: PathBuf,
    rows: u64,
    columns: Vec<String>,
    left_out: Vec<LeftOut>,
}

impl Sink {
    fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        self.rows += batch.num_rows() as u64;
        self.writer
            .write(batch)
            .map_err(|e| Error::parquet(&self.path, e))?;
        // The writer closes a row group at ROW_GROUP_ROWS; large rows (images) close it earlier.
        if self.writer.in_progress_size() >= ROW_GROUP_BYTES {
            self.writer.flush().map_err(|e| Error::parquet(&self.path, e))?;
        }
        Ok(())
    }
}

/// The Parquet file of one job, created (or truncated) under `root`.
fn open_sink(
    path: &Path,
    name: &str,
    job: &Job,
    root: &Path,
    layout: Layout,
    opts: &ExportOptions,
) -> Result<Sink> {
    let table = TopicTable::new(job.descriptor.clone(), name, opts.table);
    let file = match layout {
        Layout::File => root.join(format!("{}.parquet", topic_dir_name(&job.topic))),
        Layout::Hive => {
            let dir = root
                .join(format!("topic={}", topic_dir_name(&job.topic)))
                .join(format!("log={}", path_part(name, false)));
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
            dir.join("part.parquet")
        }
    };
    let f = File::create(&file).map_err(|e| Error::io(&file, e))?;
    let writer = ArrowWriter::try_new(
        f,
        table.schema(),
        Some(writer_props(path, &job.topic, &job.schema)),
    )
    .map_err(|e| Error::parquet(&file, e))?;
    Ok(Sink {
        topic: job.topic.clone(),
        schema: job.schema.clone(),
        writer,
        path: file,
        rows: 0,
        columns: table.schema().fields().iter().map(|f| f.name().clone()).collect(),
        left_out: table.left_out().to_vec(),
    })
}

struct LogResult {
    name: String,
    messages: u64,
    bytes: u64,
    topics: Vec<TopicResult>,
}

/// One topic of one log, written.
struct TopicResult {
    topic: String,
    schema: String,
    rows: u64,
    columns: Vec<String>,
    left_out: Vec<LeftOut>,
}

/// Log-time windows `[start, end)` that together cover the requested range, a few chunks each,
/// decoded in parallel. One window when the file has no usable chunk index.
fn windows(reader: &LogReader, opts: &ExportOptions) -> Vec<(Option<u64>, Option<u64>)> {
    let Some(summary) = reader.summary().filter(|_| reader.is_indexed()) else {
        return vec![(opts.start, opts.end)];
    };
    let mut starts: Vec<u64> = summary
        .chunk_indexes
        .iter()
        .map(|c| c.message_start_time)
        .collect();
    starts.sort_unstable();
    starts.dedup();
    let threads = rayon::current_num_threads().max(1);
    // About 8 windows per thread: enough to balance, few enough that each covers several chunks.
    let per = starts.len().div_ceil(threads * 8).max(1);
    let mut bounds: Vec<u64> = starts
        .iter()
        .step_by(per)
        .skip(1)
        .copied()
        .filter(|&b| opts.start.is_none_or(|s| b > s) && opts.end.is_none_or(|e| b < e))
        .collect();
    bounds.dedup();
    let mut out = Vec::with_capacity(bounds.len() + 1);
    let mut from = opts.start;
    for b in bounds {
        out.push((from, Some(b)));
        from = Some(b);
    }
    out.push((from, opts.end));
    out
}

/// What one window decoded: per sink, its batches; the messages and their bytes.
struct Window {
    batches: Vec<Vec<RecordBatch>>,
    messages: u64,
    bytes: u64,
    /// Per sink, the log times of its first and last message in the window.
    times: Vec<Option<(u64, u64)>>,
    /// Whether each sink's messages came in log-time order within the window.
    ordered: bool,
}

/// Where a window's messages come from: a time range read through the indexed reader, or a run
/// of chunks read one by one ([`LogReader::chunks`]).
#[derive(Clone, Copy)]
enum Span<'a> {
    Time(Option<u64>, Option<u64>),
    Chunks(&'a vpd_log::ChunkPlan<'a>, &'a [&'a mcap::records::ChunkIndex]),
}

/// The topics of one log being decoded: what [`decode_window`] needs besides its window.
struct Decode<'a> {
    path: &'a Path,
    reader: &'a LogReader,
    name: &'a str,
    sinks: &'a [(String, MessageDescriptor)],
    by_channel: &'a HashMap<u16, usize>,
    opts: &'a ExportOptions,
    done: &'a AtomicU64,
    progress: &'a (dyn Fn(u64) + Sync),
}

/// Decodes the messages of one window into batches per sink. A message's index in an error
/// counts from the window's start (the caller adds the rows before it).
fn decode_window(job: &Decode<'_>, span: Span<'_>, scratch: &mut vpd_log::ChunkScratch) -> Result<Window> {
    let Decode {
        path,
        reader,
        name,
        sinks,
        by_channel,
        opts,
        done,
        progress,
    } = *job;
    let mut tables: Vec<TopicTable> = sinks
        .iter()
        .map(|(_, d)| TopicTable::new(d.clone(), name, opts.table))
        .collect();
    let mut batches: Vec<Vec<RecordBatch>> = vec![Vec::new(); sinks.len()];
    let mut rows = vec![0u64; sinks.len()];
    let (mut messages, mut bytes) = (0u64, 0u64);
    let mut times: Vec<Option<(u64, u64)>> = vec![None; sinks.len()];
    let mut ordered = true;
    let mut each = |m: vpd_log::MessageRef<'_>| -> std::ops::ControlFlow<Error> {
        let Some(&i) = by_channel.get(&m.channel.id) else {
            return std::ops::ControlFlow::Continue(());
        };
        match &mut times[i] {
            Some((_, last)) => {
                ordered &= m.log_time >= *last;
                *last = m.log_time;
            }
            t @ None => *t = Some((m.log_time, m.log_time)),
        }
        let table = &mut tables[i];
        if let Err(e) = table.push(m.log_time, m.data) {
            return std::ops::ControlFlow::Break(Error::Message {
                path: path.to_path_buf(),
                topic: sinks[i].0.clone(),
                index: rows[i],
                log_time: m.log_time,
                message: e.0,
            });
        }
        rows[i] += 1;
        messages += 1;
        bytes += m.data.len() as u64;
        if table.rows() >= ROW_GROUP_ROWS || table.bytes() >= ROW_GROUP_BYTES {
            batches[i].push(table.finish());
        }
        if messages.is_multiple_of(1024) {
            progress(done.fetch_add(1024, Ordering::Relaxed) + 1024);
        }
        std::ops::ControlFlow::Continue(())
    };
    let flow = match span {
        Span::Chunks(plan, chunks) => {
            let mut flow = std::ops::ControlFlow::Continue(());
            for ci in chunks {
                flow = reader.read_chunk(plan, ci, scratch, &mut each)?;
                if flow.is_break() {
                    break;
                }
            }
            flow
        }
        Span::Time(start, end) => {
            let topics: Vec<String> = sinks.iter().map(|(t, _)| t.clone()).collect();
            reader.visit(&ReadFilter::topics(topics).between(start, end), &mut each)?
        }
    };
    if let std::ops::ControlFlow::Break(e) = flow {
        return Err(e);
    }
    progress(done.fetch_add(messages % 1024, Ordering::Relaxed) + messages % 1024);
    for (i, t) in tables.iter_mut().enumerate() {
        if t.rows() > 0 {
            batches[i].push(t.finish());
        }
    }
    Ok(Window {
        batches,
        messages,
        bytes,
        times,
        ordered,
    })
}

/// Decodes the topics `decoders` of one log (`by_channel`: channel id to index in `decoders`),
/// handing each batch to `sink` with its topic's index, in the log's order. The log is cut into
/// windows decoded in parallel (`bounded`: a few per thread at a time, so memory stays bounded by
/// what they hold; else all at once): runs of chunks read one by one when `chunks` and the log
/// allow (each thread decompresses into its own reused buffer), else time windows read through
/// the indexed reader, which merges chunks that overlap in time. Returns the messages decoded and
/// their bytes; None when the run of chunks met a topic out of log-time order (file order is then
/// not the order wanted: the caller starts again without `chunks`, and drops what `sink` got).
#[allow(clippy::too_many_arguments)]
fn decode_log(
    path: &Path,
    reader: &LogReader,
    name: &str,
    decoders: &[(String, MessageDescriptor)],
    by_channel: &HashMap<u16, usize>,
    opts: &ExportOptions,
    done: &AtomicU64,
    progress: &(dyn Fn(u64) + Sync),
    chunks: bool,
    bounded: bool,
    mut sink: impl FnMut(usize, &RecordBatch) -> Result<()>,
) -> Result<Option<(u64, u64)>> {
    let threads = rayon::current_num_threads().max(1);
    let topics: Vec<String> = decoders.iter().map(|(t, _)| t.clone()).collect();
    let plan = if chunks {
        reader.chunks(&ReadFilter::topics(topics).between(opts.start, opts.end))
    } else {
        None
    };
    let time_windows;
    let spans: Vec<Span<'_>> = match &plan {
        Some(plan) => {
            // About 8 windows per thread: enough to balance, few enough that each covers several chunks.
            let per = plan.chunks.len().div_ceil(threads * 8).max(1);
            plan.chunks.chunks(per).map(|c| Span::Chunks(plan, c)).collect()
        }
        None => {
            time_windows = windows(reader, opts);
            time_windows.iter().map(|&(s, e)| Span::Time(s, e)).collect()
        }
    };
    let job = Decode {
        path,
        reader,
        name,
        sinks: decoders,
        by_channel,
        opts,
        done,
        progress,
    };
    let (mut messages, mut bytes) = (0u64, 0u64);
    let mut rows = vec![0u64; decoders.len()];
    let mut last: Vec<Option<u64>> = vec![None; decoders.len()];
    let mut counted = 0u64;
    // A streaming sink (export) takes the windows a few per thread at a time, so memory stays
    // bounded; one that keeps everything (read) takes them all at once, so no thread waits at a
    // group's end for another's last window (on a loaded machine that wait was most of the time).
    let group = if bounded { threads * 2 } else { spans.len().max(1) };
    for group in spans.chunks(group) {
        let decoded: Vec<Result<Window>> = group
            .par_iter()
            .map_init(vpd_log::ChunkScratch::default, |scratch, span| {
                decode_window(&job, *span, scratch)
            })
            .collect();
        counted += decoded.iter().flatten().map(|w| w.messages).sum::<u64>();
        for w in decoded {
            let w = match w {
                Ok(w) => w,
                // The window counted from its own start: add the rows before it.
                Err(Error::Message {
                    path,
                    topic,
                    index,
                    log_time,
                    message,
                }) => {
                    let before = decoders
                        .iter()
                        .position(|(t, _)| *t == topic)
                        .map_or(0, |i| rows[i]);
                    return Err(Error::Message {
                        path,
                        topic,
                        index: before + index,
                        log_time,
                        message,
                    });
                }
                Err(e) => return Err(e),
            };
            if plan.is_some() {
                let joins = w.times.iter().zip(&last).all(|(t, l)| match (t, l) {
                    (Some((first, _)), Some(l)) => first >= l,
                    _ => true,
                });
                if !w.ordered || !joins {
                    // The progress counted so far is counted again by the caller's next read.
                    done.fetch_sub(counted, Ordering::Relaxed);
                    return Ok(None);
                }
                for (l, t) in last.iter_mut().zip(&w.times) {
                    if let Some((_, end)) = t {
                        *l = Some(*end);
                    }
                }
            }
            for (i, batches) in w.batches.iter().enumerate() {
                for b in batches {
                    rows[i] += b.num_rows() as u64;
                    sink(i, b)?;
                }
            }
            messages += w.messages;
            bytes += w.bytes;
        }
    }
    Ok(Some((messages, bytes)))
}

/// Decodes the jobs of one log, writing each topic's file under `root` (the temporary output
/// folder). The log is cut into windows decoded in parallel and written in order, so rows keep
/// the log's order.
#[allow(clippy::too_many_arguments)]
fn export_log(
    path: &Path,
    reader: &LogReader,
    name: &str,
    jobs: Vec<Job>,
    root: &Path,
    layout: Layout,
    opts: &ExportOptions,
    done: &AtomicU64,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<LogResult> {
    let decoders: Vec<(String, MessageDescriptor)> = jobs
        .iter()
        .map(|j| (j.topic.clone(), j.descriptor.clone()))
        .collect();
    let mut by_channel: HashMap<u16, usize> = HashMap::new();
    for (i, job) in jobs.iter().enumerate() {
        for c in &job.channels {
            by_channel.insert(*c, i);
        }
    }
    // Chunk by chunk first; when a topic turns out not to be in log-time order in the file, once
    // more through the indexed reader into fresh files.
    let attempt = |chunks: bool| -> Result<Option<(Vec<Sink>, u64, u64)>> {
        let mut sinks = Vec::with_capacity(jobs.len());
        for job in &jobs {
            sinks.push(open_sink(path, name, job, root, layout, opts)?);
        }
        let got = decode_log(
            path,
            reader,
            name,
            &decoders,
            &by_channel,
            opts,
            done,
            progress,
            chunks,
            true,
            |i, b| sinks[i].write(b),
        )?;
        Ok(got.map(|(m, b)| (sinks, m, b)))
    };
    let (sinks, messages, bytes) = match attempt(true)? {
        Some(done) => done,
        None => attempt(false)?.ok_or_else(|| Error::Topic {
            path: path.to_path_buf(),
            topic: String::new(),
            message: "the indexed reader gave messages out of log-time order".into(),
        })?,
    };
    let mut out = Vec::with_capacity(sinks.len());
    for sink in sinks {
        let f = sink
            .writer
            .into_inner()
            .map_err(|e| Error::parquet(&sink.path, e))?;
        f.sync_all().map_err(|e| Error::io(&sink.path, e))?;
        out.push(TopicResult {
            topic: sink.topic,
            schema: sink.schema,
            rows: sink.rows,
            columns: sink.columns,
            left_out: sink.left_out,
        });
    }
    Ok(LogResult {
        name: name.to_string(),
        messages,
        bytes,
        topics: out,
    })
}

/// The `log` column's value of each log: its file stem. Two logs of one name are refused.
fn log_names(logs: &[PathBuf]) -> Result<Vec<String>> {
    let mut names: Vec<String> = Vec::with_capacity(logs.len());
    for (i, p) in logs.iter().enumerate() {
        let name = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .filter(|s| !s.is_empty())
            .ok_or_else(|| Error::Usage(format!("{}: expected a log file name", p.display())))?;
        if let Some(j) = names.iter().position(|n| *n == name) {
            return Err(Error::Usage(format!(
                "{} and {} are both named {name:?}: the `log` column and its Hive partition need one name per log; rename or link one",
                logs[j].display(),
                logs[i].display()
            )));
        }
        names.push(name);
    }
    Ok(names)
}

/// Exports `logs` into the folder `out`, which is built beside itself under a temporary name and
/// renamed into place when complete (an existing `out` is replaced: the caller checks `--force`).
/// One log: `out/<topic>.parquet`; several: `out/topic=<topic>/log=<log>/part.parquet`. Logs are
/// decoded in parallel, each cut into time windows decoded in parallel. `progress` gets the number
/// of messages done so far and the number expected (from the logs' statistics; 0 without them).
pub fn export(
    logs: &[PathBuf],
    out: &Path,
    opts: &ExportOptions,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<ExportSummary> {
    let started = std::time::Instant::now();
    if logs.is_empty() {
        return Err(Error::Usage("no log to export".into()));
    }
    if let Some(d) = logs.iter().find(|p| p.is_dir()) {
        return Err(Error::Usage(format!(
            "{} is a folder: expected an MCAP file",
            d.display()
        )));
    }
    let names = log_names(logs)?;
    let layout = if logs.len() == 1 {
        Layout::File
    } else {
        Layout::Hive
    };
    let readers: Vec<LogReader> = logs.iter().map(LogReader::open).collect::<vpd_log::Result<_>>()?;
    let mut plans = Vec::with_capacity(logs.len());
    let mut skipped = Vec::new();
    for (p, r) in logs.iter().zip(&readers) {
        let (jobs, s) = plan_log(p, r, opts)?;
        skipped.extend(s);
        plans.push(jobs);
    }
    // Every asked-for topic must be somewhere; each topic must map to its own file name.
    let found: BTreeMap<&str, &str> = plans
        .iter()
        .flatten()
        .map(|j| (j.topic.as_str(), j.schema.as_str()))
        .collect();
    if let Some(t) = opts.topics.iter().find(|t| !found.contains_key(t.as_str())) {
        let mut all: Vec<String> = Vec::new();
        for r in &readers {
            all.extend(r.topics()?.into_iter().map(|(t, _)| t));
        }
        all.sort();
        all.dedup();
        return Err(Error::Usage(format!(
            "topic {t} is in none of the logs ({}); their topics: {}",
            logs.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            all.join(", ")
        )));
    }
    if found.is_empty() {
        return Err(Error::Usage(format!(
            "no topic with a protobuf schema in {}{}",
            logs.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            skipped
                .first()
                .map(|s| format!(" ({}: {})", s.topic, s.reason))
                .unwrap_or_default()
        )));
    }
    let mut dirs: BTreeMap<String, &str> = BTreeMap::new();
    for t in found.keys() {
        if let Some(other) = dirs.insert(topic_dir_name(t), t) {
            return Err(Error::Usage(format!(
                "topics {other} and {t} have the same file name {}: export them separately",
                topic_dir_name(t)
            )));
        }
    }

    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !parent.is_dir() {
        return Err(Error::Usage(format!(
            "the folder of the output {} does not exist",
            out.display()
        )));
    }
    let base = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| Error::Usage(format!("{}: expected a folder name", out.display())))?;
    // Removed when dropped: an error anywhere leaves no partial output behind.
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".{base}."))
        .suffix(".tmp")
        .tempdir_in(&parent)
        .map_err(|e| Error::io(&parent, e))?;

    let done = AtomicU64::new(0);
    let total = count_messages(&readers, opts);
    progress(0, total);
    let progress = &|n| progress(n, total);
    let results: Vec<LogResult> = plans
        .into_par_iter()
        .enumerate()
        .map(|(i, jobs)| {
            export_log(
                &logs[i],
                &readers[i],
                &names[i],
                jobs,
                tmp.path(),
                layout,
                opts,
                &done,
                progress,
            )
        })
        .collect::<Result<_>>()?;

    let mut topics: BTreeMap<String, TopicSummary> = BTreeMap::new();
    for r in &results {
        for TopicResult {
            topic,
            schema,
            rows,
            columns,
            left_out,
        } in &r.topics
        {
            let path = match layout {
                Layout::File => PathBuf::from(format!("{}.parquet", topic_dir_name(topic))),
                Layout::Hive => PathBuf::from(format!("topic={}", topic_dir_name(topic))),
            };
            let e = topics.entry(topic.clone()).or_insert_with(|| TopicSummary {
                topic: topic.clone(),
                schema: schema.clone(),
                path,
                rows: 0,
                logs: 0,
                columns: columns.clone(),
                left_out: left_out.clone(),
            });
            e.rows += rows;
            e.logs += 1;
        }
    }

    replace_folder(tmp, out)?;
    Ok(ExportSummary {
        out: out.to_path_buf(),
        layout,
        logs: logs
            .iter()
            .zip(&results)
            .map(|(p, r)| LogSummary {
                path: p.clone(),
                name: r.name.clone(),
                messages: r.messages,
            })
            .collect(),
        topics: topics.into_values().collect(),
        skipped,
        messages: results.iter().map(|r| r.messages).sum(),
        message_bytes: results.iter().map(|r| r.bytes).sum(),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Renames the finished temporary folder onto `out`, moving an existing `out` aside first and
/// removing it after.
fn replace_folder(tmp: tempfile::TempDir, out: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        // tempdir creates 0700; an output folder is as readable as any the user makes.
        std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o755))
            .map_err(|e| Error::io(tmp.path(), e))?;
    }
    if std::fs::symlink_metadata(out).is_ok() {
        let old = out.with_file_name(format!(
            ".{}.old-{}",
            out.file_name().map(|n| n.to_string_lossy()).unwrap_or_default(),
            std::process::id()
        ));
        std::fs::rename(out, &old).map_err(|e| Error::io(out, e))?;
        let kept = tmp.keep();
        if let Err(e) = std::fs::rename(&kept, out) {
            // Put the old output back and drop the new one.
            let _ = std::fs::rename(&old, out);
            let _ = std::fs::remove_dir_all(&kept);
            return Err(Error::io(out, e));
        }
        let removed = if old.is_dir() {
            std::fs::remove_dir_all(&old)
        } else {
            std::fs::remove_file(&old)
        };
        removed.map_err(|e| Error::io(&old, e))?;
    } else {
        let kept = tmp.keep();
        if let Err(e) = std::fs::rename(&kept, out) {
            let _ = std::fs::remove_dir_all(&kept);
            return Err(Error::io(out, e));
        }
    }
    Ok(())
}

/// One topic of a log read into memory by [`read`].
pub struct TopicBatches {
    pub topic: String,
    pub schema_name: String,
    pub schema: arrow_schema::SchemaRef,
    pub batches: Vec<RecordBatch>,
    pub left_out: Vec<LeftOut>,
}

/// Decodes the topics of one log into memory, as [`export()`] would write them (the same columns
/// and rows), for callers that hand the batches on (the Python package). Topics in name order.
pub fn read(log: &Path, opts: &ExportOptions) -> Result<Vec<TopicBatches>> {
    if log.is_dir() {
        return Err(Error::Usage(format!(
            "{} is a folder: expected an MCAP file",
            log.display()
        )));
    }
    let name = log_names(std::slice::from_ref(&log.to_path_buf()))?.remove(0);
    let reader = LogReader::open(log)?;
    let (jobs, _skipped) = plan_log(log, &reader, opts)?;
    if let Some(t) = opts.topics.iter().find(|t| !jobs.iter().any(|j| j.topic == **t)) {
        let all: Vec<String> = reader.topics()?.into_iter().map(|(t, _)| t).collect();
        return Err(Error::Usage(format!(
            "topic {t} is not in {}; its topics: {}",
            log.display(),
            all.join(", ")
        )));
    }
    let mut by_channel = HashMap::new();
    let mut out = Vec::with_capacity(jobs.len());
    let mut decoders = Vec::with_capacity(jobs.len());
    for (i, job) in jobs.into_iter().enumerate() {
        let table = TopicTable::new(job.descriptor.clone(), &name, opts.table);
        for c in &job.channels {
            by_channel.insert(*c, i);
        }
        out.push(TopicBatches {
            topic: job.topic.clone(),
            schema_name: job.schema,
            schema: table.schema(),
            batches: Vec::new(),
            left_out: table.left_out().to_vec(),
        });
        decoders.push((job.topic, job.descriptor));
    }
    let done = AtomicU64::new(0);
    for chunks in [true, false] {
        for t in &mut out {
            t.batches.clear();
        }
        let got = decode_log(
            log,
            &reader,
            &name,
            &decoders,
            &by_channel,
            opts,
            &done,
            &|_| {},
            chunks,
            false,
            |i, b| {
                out[i].batches.push(b.clone());
                Ok(())
            },
        )?;
        if got.is_some() {
            return Ok(out);
        }
    }
    Err(Error::Topic {
        path: log.to_path_buf(),
        topic: String::new(),
        message: "the indexed reader gave messages out of log-time order".into(),
    })
}
