//! `vpd filter` and `vpd merge`: messages of MCAP logs copied into a new one, as they are (same
//! bytes, sequence numbers and times; schemas, channels with their metadata, the files' Metadata
//! and Attachment records kept), by topic and log-time range, or several logs interleaved by log
//! time.
//!
//! Indexed inputs are read through their chunk indexes: a chunk outside the time range, or holding
//! no selected channel, is never read or decompressed. Files without usable indexes are scanned.
//! The output is written by [`LogWriter`] (zstd chunks, indexes, statistics, summary), beside its
//! target and renamed.

use crate::scan::{self, Head};
use crate::{ChannelId, Error, LogReader, LogWriter, ReadFilter, Result, WriterOptions};
use mcap::records::{op, Record};
use serde::Serialize;
use std::collections::{BTreeMap, BinaryHeap, HashMap};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A `--start` or `--end` value: seconds from the log's first message, or an absolute log time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TimeArg {
    /// Seconds after the first message's log time.
    FromStart(f64),
    /// Log time in nanoseconds.
    Absolute(u64),
}

/// Integers at least this large are log times in ns: as seconds they would be 31,700 years.
pub const ABSOLUTE_FROM: u64 = 1_000_000_000_000;

impl std::str::FromStr for TimeArg {
    type Err = String;
    /// `12.5` or `12.5s`: seconds from the log start; `1700000000000000000ns`, or any integer of
    /// at least 10^12 without a suffix: log time in ns.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let t = s.trim();
        // A log time is a u64: one past it is an error, never a wrap or a saturation.
        let ns = |digits: &str| {
            digits
                .parse::<u64>()
                .map(TimeArg::Absolute)
                .map_err(|e| match e.kind() {
                    std::num::IntErrorKind::PosOverflow => {
                        format!("{s:?}: log time beyond the largest, {} ns", u64::MAX)
                    }
                    _ => format!("{s:?}: expected a log time in ns (an integer) before \"ns\""),
                })
        };
        if let Some(digits) = t.strip_suffix("ns") {
            return ns(digits.trim());
        }
        let secs = t.strip_suffix('s').unwrap_or(t).trim();
        if !t.ends_with('s') && !secs.is_empty() && secs.bytes().all(|b| b.is_ascii_digit()) {
            // A bare integer of 13 digits or more is ns (also one too large for a u64).
            if secs.trim_start_matches('0').len() > 12
                || secs.parse::<u64>().is_ok_and(|n| n >= ABSOLUTE_FROM)
            {
                return ns(secs);
            }
        }
        match secs.parse::<f64>() {
            Ok(v) if v.is_finite() && v >= 0.0 => Ok(TimeArg::FromStart(v)),
            _ => Err(format!(
                "{s:?}: expected seconds from the log start (12.5), or a log time in ns (1700000000000000000ns)"
            )),
        }
    }
}

impl std::fmt::Display for TimeArg {
    /// As given on the command line: `12.5` (seconds from the start) or `1700000000000000000ns`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TimeArg::FromStart(s) => write!(f, "{s}"),
            TimeArg::Absolute(n) => write!(f, "{n}ns"),
        }
    }
}

impl TimeArg {
    /// The log time this names in a log whose first message is at `log_start` ns.
    pub fn resolve(self, log_start: u64) -> u64 {
        match self {
            TimeArg::Absolute(n) => n,
            TimeArg::FromStart(s) => log_start.saturating_add((s * 1e9).round() as u64),
        }
    }
}

/// Which messages to copy.
#[derive(Debug, Clone, Default)]
pub struct Selection {
    /// Topic names or globs (`*` any run of characters, `?` one); every topic when empty.
    pub topics: Vec<String>,
    /// Topic names or globs to leave out (after `topics`).
    pub exclude: Vec<String>,
    /// Log-time range `[start, end)`.
    pub start: Option<TimeArg>,
    pub end: Option<TimeArg>,
}

/// Whether `s` matches the glob `p` (`*`: any characters, including `/`; `?`: one character).
pub fn glob_match(p: &str, s: &str) -> bool {
    let (p, s): (Vec<char>, Vec<char>) = (p.chars().collect(), s.chars().collect());
    let (mut i, mut j) = (0, 0);
    let (mut star, mut mark) = (None::<usize>, 0);
    while j < s.len() {
        if i < p.len() && (p[i] == '?' || p[i] == s[j]) {
            i += 1;
            j += 1;
        } else if i < p.len() && p[i] == '*' {
            star = Some(i);
            mark = j;
            i += 1;
        } else if let Some(st) = star {
            i = st + 1;
            mark += 1;
            j = mark;
        } else {
            return false;
        }
    }
    p[i..].iter().all(|&c| c == '*')
}

impl Selection {
    pub fn wants(&self, topic: &str) -> bool {
        (self.topics.is_empty() || self.topics.iter().any(|p| glob_match(p, topic)))
            && !self.exclude.iter().any(|p| glob_match(p, topic))
    }
}

/// What a copy read and wrote.
#[derive(Debug, Clone, Serialize)]
pub struct CopyReport {
    pub inputs: Vec<PathBuf>,
    pub output: PathBuf,
    pub input_bytes: u64,
    pub output_bytes: u64,
    /// Messages written, in all and per topic.
    pub messages: u64,
    pub topics: BTreeMap<String, u64>,
    pub channels: u64,
    pub schemas: u64,
    pub attachments: u64,
    pub metadata: u64,
    /// The resolved log-time range, ns.
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    /// Chunks in the inputs' indexes, and those read; the rest were skipped by the index.
    pub chunks: u64,
    pub chunks_read: u64,
    /// Inputs read by a linear scan (no usable index).
    pub scanned: Vec<PathBuf>,
    pub seconds: f64,
    pub warnings: Vec<String>,
}

impl CopyReport {
    pub fn to_text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{}: {} messages on {} topics ({} schemas, {} metadata, {} attachments), {} bytes from {} bytes of input in {:.2} s ({:.0} MB/s of input)",
            self.output.display(),
            self.messages,
            self.topics.len(),
            self.schemas,
            self.metadata,
            self.attachments,
            self.output_bytes,
            self.input_bytes,
            self.seconds,
            self.input_bytes as f64 / 1e6 / self.seconds.max(1e-9)
        );
        if self.chunks > 0 {
            let _ = writeln!(
                s,
                "chunks: {} of {} read, {} skipped by the index",
                self.chunks_read,
                self.chunks,
                self.chunks - self.chunks_read
            );
        }
        for p in &self.scanned {
            let _ = writeln!(s, "{}: no usable index, read by a linear scan", p.display());
        }
        for (t, n) in &self.topics {
            let _ = writeln!(s, "  {t:<32} {n:>8} messages");
        }
        for w in &self.warnings {
            let _ = writeln!(s, "warning: {w}");
        }
        s
    }
}

/// The profile in the Header record of an MCAP file's bytes ("" when unreadable).
fn profile(data: &[u8]) -> String {
    if let Head::Record {
        opcode: op::HEADER,
        body,
    } = scan::head(data, 8, data.len())
    {
        let b = &data[body];
        if crate::bounds::check_record_body(op::HEADER, b).is_ok() {
            if let Ok(Record::Header(h)) = mcap::parse_record(op::HEADER, b) {
                return h.profile;
            }
        }
    }
    String::new()
}

/// Copies the Metadata and Attachment records of the data section (a walk over the top-level
/// records, jumping over chunks). A damaged record ends the walk: the messages are read
/// separately, and their errors are the reader's.
fn copy_extras(path: &Path, data: &[u8], w: &mut LogWriter, report: &mut CopyReport) -> Result<()> {
    let end = data.len();
    let mut pos = 8;
    while let Head::Record { opcode, body } = scan::head(data, pos, end) {
        match opcode {
            op::METADATA | op::ATTACHMENT => {
                let b = &data[body.clone()];
                crate::bounds::check_record_body(opcode, b)
                    .map_err(|e| Error::invalid(path, format!("offset {pos}: {e}")))?;
                match mcap::parse_record(opcode, b) {
                    Ok(Record::Metadata(m)) => {
                        w.metadata(&m.name, m.metadata)?;
                        report.metadata += 1;
                    }
                    Ok(Record::Attachment { header, data: d, .. }) => {
                        w.attach(&mcap::Attachment {
                            log_time: header.log_time,
                            create_time: header.create_time,
                            name: header.name,
                            media_type: header.media_type,
                            data: d,
                        })?;
                        report.attachments += 1;
                    }
                    Ok(_) => {}
                    Err(e) => {
                        return Err(Error::invalid(
                            path,
                            format!(
                                "offset {pos}: {} record does not parse: {e}",
                                scan::op_name(opcode)
                            ),
                        ))
                    }
                }
            }
            op::DATA_END | op::FOOTER => break,
            _ => {}
        }
        pos = body.end;
    }
    Ok(())
}

/// The first message's log time of a log: from its statistics or chunk indexes, else a scan.
fn log_start(r: &LogReader) -> Result<Option<u64>> {
    if let Some(s) = r.summary().filter(|_| r.is_indexed()) {
        if let Some(st) = &s.stats {
            if st.message_count > 0 {
                return Ok(Some(st.message_start_time));
            }
        }
        if let Some(t) = s.chunk_indexes.iter().map(|c| c.message_start_time).min() {
            return Ok(Some(t));
        }
    }
    let mut first = None::<u64>;
    r.for_each(&ReadFilter::default(), |m| {
        first = Some(first.map_or(m.log_time, |f| f.min(m.log_time)));
        Ok(())
    })?;
    Ok(first)
}

/// Maps the channels of the inputs onto the output's (schemas and channels registered once: the
/// writer gives identical ones one id).
struct Channels {
    map: HashMap<(usize, u16), ChannelId>,
}

impl Channels {
    fn get(&mut self, w: &mut LogWriter, input: usize, c: &mcap::Channel<'_>) -> Result<ChannelId> {
        if let Some(&id) = self.map.get(&(input, c.id)) {
            return Ok(id);
        }
        let schema = match &c.schema {
            Some(s) => w.add_schema(&s.name, &s.encoding, &s.data)?,
            None => 0,
        };
        let id = w.add_channel(schema, &c.topic, &c.message_encoding, &c.metadata)?;
        self.map.insert((input, c.id), id);
        Ok(id)
    }
}

/// The channels of an input: from its summary when the reads go through it, else none known yet
/// (each is registered at its first message).
fn summary_channels(r: &LogReader) -> Vec<Arc<mcap::Channel<'static>>> {
    match r.summary().filter(|_| r.is_indexed()) {
        Some(s) => {
            let mut v: Vec<_> = s.channels.values().cloned().collect();
            v.sort_by_key(|c| c.id);
            v
        }
        None => Vec::new(),
    }
}

fn empty_report(inputs: &[PathBuf], output: &Path) -> CopyReport {
    CopyReport {
        inputs: inputs.to_vec(),
        output: output.to_path_buf(),
        input_bytes: 0,
        output_bytes: 0,
        messages: 0,
        topics: BTreeMap::new(),
        channels: 0,
        schemas: 0,
        attachments: 0,
        metadata: 0,
        start_ns: None,
        end_ns: None,
        chunks: 0,
        chunks_read: 0,
        scanned: Vec::new(),
        seconds: 0.0,
        warnings: Vec::new(),
    }
}

/// The read filter of a selection on one input, with the range resolved against `start`; None
/// when the selection names topics and none of the input's matches.
fn read_filter(
    r: &LogReader,
    sel: &Selection,
    start: Option<u64>,
) -> Result<(Option<ReadFilter>, Vec<String>)> {
    let topics: Vec<String> = r.topics()?.into_iter().map(|(t, _)| t).collect();
    let mut chosen: Vec<String> = topics.iter().filter(|t| sel.wants(t)).cloned().collect();
    chosen.dedup();
    if chosen.is_empty() && !topics.is_empty() {
        return Ok((None, topics));
    }
    let base = start.unwrap_or(0);
    let f = ReadFilter {
        // All topics: no topic list, so that channels only inside chunks count too.
        topics: if chosen.len() == topics.len() {
            Vec::new()
        } else {
            chosen
        },
        start: sel.start.map(|t| t.resolve(base)),
        end: sel.end.map(|t| t.resolve(base)),
    };
    Ok((Some(f), topics))
}

/// The read filter of `sel` on the log `r` (read from `path`): the topics it selects and its
/// time range resolved against the log's first message. Err, naming the log's topics, when the
/// selection names topics and none of the log's matches, or when the range ends before it starts.
pub fn resolve(path: &Path, r: &LogReader, sel: &Selection) -> Result<ReadFilter> {
    let start = if sel.start.is_some() || sel.end.is_some() {
        log_start(r)?
    } else {
        None
    };
    let (f, topics) = read_filter(r, sel, start)?;
    let Some(f) = f else {
        return Err(Error::invalid(
            path,
            format!(
                "no topic matches {}: the log's topics are {}",
                sel.topics.join(", "),
                topics.join(", ")
            ),
        ));
    };
    if let (Some(s), Some(e)) = (f.start, f.end) {
        if e < s {
            return Err(Error::invalid(
                path,
                format!("the end {e} ns is before the start {s} ns: expected a range"),
            ));
        }
    }
    Ok(f)
}

/// The log time of the first message of the log at `path` (None for a log without messages):
/// what `--start 12.5` counts from.
pub fn first_log_time(path: &Path) -> Result<Option<u64>> {
    log_start(&LogReader::open(path)?)
}

/// The log-time range `[start, end)` that `start` and `end` name in the log at `path` (seconds
/// counted from its first message). Err when the log cannot be read, or the range ends before it
/// starts; a range past the log's end is empty, not an error.
pub fn resolve_range(
    path: &Path,
    start: Option<TimeArg>,
    end: Option<TimeArg>,
) -> Result<(Option<u64>, Option<u64>)> {
    let r = LogReader::open(path)?;
    let f = resolve(
        path,
        &r,
        &Selection {
            start,
            end,
            ..Default::default()
        },
    )?;
    Ok((f.start, f.end))
}

/// How many of the input's indexed chunks a read with `f` opens (the same test as the indexed
/// reader's: the time range overlaps, and a selected channel is in the chunk's message indexes,
/// or it has none).
fn chunks_read(r: &LogReader, f: &ReadFilter) -> (u64, u64) {
    let Some(s) = r.summary().filter(|_| r.is_indexed()) else {
        return (0, 0);
    };
    let ids: Vec<u16> = s
        .channels
        .values()
        .filter(|c| f.topics.is_empty() || f.topics.contains(&c.topic))
        .map(|c| c.id)
        .collect();
    let read = s
        .chunk_indexes
        .iter()
        .filter(|ci| {
            f.start.is_none_or(|st| ci.message_end_time >= st)
                && f.end.is_none_or(|e| ci.message_start_time < e)
                && (f.topics.is_empty()
                    || ci.message_index_offsets.is_empty()
                    || ci.message_index_offsets.keys().any(|k| ids.contains(k)))
        })
        .count();
    (s.chunk_indexes.len() as u64, read as u64)
}

/// Copies the messages of `input` that `sel` selects into a new log at `output`, with the
/// schemas and channels of the selected topics (also those without a message in the range) and
/// every Metadata and Attachment record.
pub fn filter(
    input: &Path,
    output: &Path,
    sel: &Selection,
    opts: &WriterOptions,
    progress: &dyn Fn(u64, u64),
) -> Result<CopyReport> {
    let t0 = std::time::Instant::now();
    let r = LogReader::open(input)?;
    let f = resolve(input, &r, sel)?;
    let mut report = empty_report(&[input.to_path_buf()], output);
    report.input_bytes = r.bytes().len() as u64;
    (report.start_ns, report.end_ns) = (f.start, f.end);
    (report.chunks, report.chunks_read) = chunks_read(&r, &f);
    if !r.is_indexed() {
        report.scanned.push(input.to_path_buf());
    }
    let mut opts = opts.clone();
    opts.profile = profile(r.bytes());
    let mut w = LogWriter::with_options(output, opts)?;
    let mut chans = Channels { map: HashMap::new() };
    for c in summary_channels(&r) {
        if sel.wants(&c.topic) {
            chans.get(&mut w, 0, &c)?;
        }
    }
    copy_extras(input, r.bytes(), &mut w, &mut report)?;
    let total = r
        .summary()
        .and_then(|s| s.stats.as_ref())
        .map(|s| s.message_count)
        .unwrap_or(0);
    let mut n = 0u64;
    // The indexed read already applies the filter; a scan is filtered here.
    let flow = r.visit(&f, |m| {
        if !sel.wants(m.topic()) {
            return ControlFlow::Continue(());
        }
        let r = chans
            .get(&mut w, 0, m.channel)
            .and_then(|ch| w.write_message(ch, m.sequence, m.log_time, m.publish_time, m.data));
        if let Err(e) = r {
            return ControlFlow::Break(e);
        }
        n += 1;
        if n.is_multiple_of(4096) {
            progress(n, total.max(n));
        }
        ControlFlow::Continue(())
    })?;
    if let ControlFlow::Break(e) = flow {
        return Err(e);
    }
    finish(w, chans, report, t0)
}

fn finish(
    w: LogWriter,
    chans: Channels,
    mut report: CopyReport,
    t0: std::time::Instant,
) -> Result<CopyReport> {
    let ids: std::collections::HashSet<ChannelId> = chans.map.values().copied().collect();
    report.channels = ids.len() as u64;
    let stats = w.finish()?;
    report.schemas = stats.schemas;
    report.output_bytes = stats.bytes;
    report.messages = stats.messages.values().sum();
    report.topics = stats.messages;
    report.seconds = t0.elapsed().as_secs_f64();
    Ok(report)
}

/// One input's next message, for the merge's heap: ordered by log time, then input.
struct Head1 {
    log_time: u64,
    input: usize,
    msg: crate::Message,
}

impl PartialEq for Head1 {
    fn eq(&self, o: &Self) -> bool {
        (self.log_time, self.input) == (o.log_time, o.input)
    }
}
impl Eq for Head1 {}
impl PartialOrd for Head1 {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Head1 {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        // BinaryHeap is a max-heap: reversed, the earliest comes first.
        (o.log_time, o.input).cmp(&(self.log_time, self.input))
    }
}

/// Merges `inputs` into one log at `output`, messages in log-time order (equal times: in the
/// order of the inputs). Schemas and channels that are the same in several inputs (same topic,
/// schema, encoding and metadata) become one; Metadata and Attachment records of every input are
/// kept. Each input is read on its own thread, a few hundred messages ahead.
pub fn merge(
    inputs: &[PathBuf],
    output: &Path,
    sel: &Selection,
    opts: &WriterOptions,
    progress: &dyn Fn(u64, u64),
) -> Result<CopyReport> {
    let t0 = std::time::Instant::now();
    let readers: Vec<LogReader> = inputs.iter().map(LogReader::open).collect::<Result<_>>()?;
    let mut report = empty_report(inputs, output);
    let mut start = None::<u64>;
    if sel.start.is_some() || sel.end.is_some() {
        for r in &readers {
            if let Some(s) = log_start(r)? {
                start = Some(start.map_or(s, |x: u64| x.min(s)));
            }
        }
    }
    let mut filters = Vec::new();
    for (r, p) in readers.iter().zip(inputs) {
        let (f, _) = read_filter(r, sel, start)?;
        if let Some(f) = &f {
            let (c, k) = chunks_read(r, f);
            report.chunks += c;
            report.chunks_read += k;
            (report.start_ns, report.end_ns) = (f.start, f.end);
        }
        if !r.is_indexed() {
            report.scanned.push(p.clone());
        }
        report.input_bytes += r.bytes().len() as u64;
        filters.push(f);
    }
    if filters.iter().all(Option::is_none) {
        return Err(Error::invalid(
            &inputs[0],
            format!("no topic of the inputs matches {}", sel.topics.join(", ")),
        ));
    }
    let profiles: Vec<String> = readers.iter().map(|r| profile(r.bytes())).collect();
    let mut opts = opts.clone();
    opts.profile = profiles[0].clone();
    if profiles.iter().any(|p| *p != profiles[0]) {
        report.warnings.push(format!(
            "the inputs have different profiles ({profiles:?}): the output has {:?}",
            profiles[0]
        ));
    }
    let mut w = LogWriter::with_options(output, opts)?;
    let mut chans = Channels { map: HashMap::new() };
    for (i, r) in readers.iter().enumerate() {
        for c in summary_channels(r) {
            if sel.wants(&c.topic) {
                chans.get(&mut w, i, &c)?;
            }
        }
    }
    for (r, p) in readers.iter().zip(inputs) {
        copy_extras(p, r.bytes(), &mut w, &mut report)?;
    }
    let total: u64 = readers
        .iter()
        .filter_map(|r| {
            r.summary()
                .and_then(|s| s.stats.as_ref())
                .map(|s| s.message_count)
        })
        .sum();
    std::thread::scope(|scope| -> Result<CopyReport> {
        let mut rxs = Vec::new();
        let mut handles = Vec::new();
        for (r, f) in readers.iter().zip(&filters) {
            let (tx, rx) = std::sync::mpsc::sync_channel::<crate::Message>(256);
            rxs.push(rx);
            let Some(f) = f.clone() else {
                handles.push(None);
                continue;
            };
            handles.push(Some(scope.spawn(move || {
                r.visit(&f, |m| {
                    if !sel.wants(m.topic()) {
                        return ControlFlow::Continue(());
                    }
                    match tx.send(m.to_owned()) {
                        Ok(()) => ControlFlow::Continue(()),
                        Err(_) => ControlFlow::Break(()),
                    }
                })
                .map(|_| ())
            })));
        }
        let mut heap = BinaryHeap::new();
        for (i, rx) in rxs.iter().enumerate() {
            if let Ok(msg) = rx.recv() {
                heap.push(Head1 {
                    log_time: msg.log_time,
                    input: i,
                    msg,
                });
            }
        }
        let mut n = 0u64;
        let mut failed = None;
        while let Some(Head1 { input, msg, .. }) = heap.pop() {
            let r = chans
                .get(&mut w, input, &msg.channel)
                .and_then(|ch| w.write_message(ch, msg.sequence, msg.log_time, msg.publish_time, &msg.data));
            if let Err(e) = r {
                failed = Some(e);
                break;
            }
            n += 1;
            if n.is_multiple_of(4096) {
                progress(n, total.max(n));
            }
            if let Ok(next) = rxs[input].recv() {
                heap.push(Head1 {
                    log_time: next.log_time,
                    input,
                    msg: next,
                });
            }
        }
        drop(rxs);
        for h in handles.into_iter().flatten() {
            h.join().expect("a merge reader thread panicked")?;
        }
        if let Some(e) = failed {
            return Err(e);
        }
        finish(w, chans, report, t0)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn globs() {
        assert!(glob_match("/camera/*", "/camera/front"));
        assert!(glob_match("/camera/*", "/camera/front/calibration"));
        assert!(glob_match("*lane*", "/perception/lane_mask"));
        assert!(glob_match("/ego/stat?", "/ego/state"));
        assert!(!glob_match("/ego/stat?", "/ego/states"));
        assert!(!glob_match("/camera", "/camera/front"));
        assert!(glob_match("*", ""));
    }

    #[test]
    fn times() {
        let p = |s: &str| s.parse::<TimeArg>();
        assert_eq!(p("12.5"), Ok(TimeArg::FromStart(12.5)));
        assert_eq!(p("3s"), Ok(TimeArg::FromStart(3.0)));
        assert_eq!(p("10"), Ok(TimeArg::FromStart(10.0)));
        assert_eq!(
            p("1700000000000000000"),
            Ok(TimeArg::Absolute(1_700_000_000_000_000_000))
        );
        assert_eq!(p("5ns"), Ok(TimeArg::Absolute(5)));
        assert!(p("-1").is_err() && p("abc").is_err() && p("1.5ns").is_err());
        assert_eq!(TimeArg::FromStart(1.5).resolve(100), 1_500_000_100);
        // The largest log time is one; one more is an error, as ns or as a bare integer.
        assert_eq!(p("18446744073709551615ns"), Ok(TimeArg::Absolute(u64::MAX)));
        assert_eq!(p("18446744073709551615"), Ok(TimeArg::Absolute(u64::MAX)));
        for big in [
            "18446744073709551616ns",
            "18446744073709551616",
            "99999999999999999999999",
        ] {
            let e = p(big).unwrap_err();
            assert!(e.contains("beyond the largest"), "{big}: {e}");
        }
        // Seconds past the end of time saturate: an empty range, not a wrap to the log's start.
        assert_eq!(TimeArg::FromStart(1e300).resolve(5), u64::MAX);
        assert_eq!(TimeArg::FromStart(20.0).resolve(u64::MAX - 1), u64::MAX);
        assert_eq!(TimeArg::FromStart(12.5).to_string(), "12.5");
        assert_eq!(TimeArg::Absolute(7).to_string(), "7ns");
    }
}
