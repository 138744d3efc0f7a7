//! A summary of any MCAP file, vpd's or not: profile, library, time range; per topic its schema,
//! encodings, message count, rate and gaps; chunks and compression.
//!
//! It walks the file record by record rather than trusting the summary section, so it also
//! describes files without one, and a damaged file gets an error naming the byte offset of the
//! record that is cut or unreadable.

use crate::{Error, Result};
use mcap::records::{op, Record};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Serialize)]
pub struct McapInfo {
    pub path: PathBuf,
    pub file_bytes: u64,
    pub profile: String,
    pub library: String,
    /// Whether the file has a summary section (statistics, indexes).
    pub has_summary: bool,
    pub message_count: u64,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    pub duration_s: f64,
    pub topics: Vec<TopicInfo>,
    pub chunks: ChunkInfo,
    pub attachments: u64,
    pub metadata: Vec<String>,
    pub schemas: u64,
    /// Things a reader should know (no footer, unknown channel ids, ...).
    pub warnings: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TopicInfo {
    pub topic: String,
    pub schema: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub count: u64,
    pub first_ns: Option<u64>,
    pub last_ns: Option<u64>,
    /// Mean rate over the topic's span, Hz (0 for fewer than two messages).
    pub rate_hz: f64,
    pub median_period_s: f64,
    /// Gaps longer than 3x the median period.
    pub gaps: Vec<Gap>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Gap {
    pub start_ns: u64,
    pub end_ns: u64,
    pub seconds: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct ChunkInfo {
    pub count: u64,
    pub compressed_bytes: u64,
    pub uncompressed_bytes: u64,
    /// Chunks per compression (`""` = none).
    pub compression: BTreeMap<String, u64>,
}

#[derive(Default)]
struct Walk {
    schemas: HashMap<u16, (String, String)>,
    channels: HashMap<u16, (String, u16, String)>,
    times: HashMap<u16, Vec<u64>>,
    info_chunks: ChunkInfo,
    attachments: u64,
    metadata: Vec<String>,
    profile: String,
    library: String,
    has_summary: bool,
    warnings: Vec<String>,
}

impl Walk {
    fn record(&mut self, r: Record<'_>, in_summary: bool) {
        match r {
            Record::Header(h) => {
                self.profile = h.profile;
                self.library = h.library;
            }
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, (header.name, header.encoding));
            }
            Record::Channel(c) => {
                self.channels
                    .insert(c.id, (c.topic, c.schema_id, c.message_encoding));
            }
            Record::Message { header, .. } => self
                .times
                .entry(header.channel_id)
                .or_default()
                .push(header.log_time),
            Record::Attachment { .. } if !in_summary => self.attachments += 1,
            Record::Metadata(m) if !in_summary => self.metadata.push(m.name),
            Record::Statistics(_) | Record::ChunkIndex(_) | Record::SummaryOffset(_) => {
                self.has_summary = true
            }
            _ => {}
        }
    }
}

/// Streams the records inside one Chunk record (`record`: opcode, length and body, at file offset
/// `pos`), decompressing at most the chunk's declared uncompressed size, which must be under
/// [`crate::MAX_RECORD_BYTES`]; the chunk CRC is checked. No length read from the chunk can make
/// it allocate more than that.
fn chunk_records(
    path: &Path,
    pos: usize,
    record: &[u8],
    uncompressed_size: u64,
    mut f: impl FnMut(Record<'_>),
) -> Result<()> {
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    if uncompressed_size > crate::MAX_RECORD_BYTES as u64 {
        return Err(Error::invalid(
            path,
            format!(
                "offset {pos}: Chunk record declares {uncompressed_size} uncompressed bytes, expected at most {} (the limit vpd reads)",
                crate::MAX_RECORD_BYTES
            ),
        ));
    }
    let limit = (uncompressed_size as usize).max(record.len());
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_validate_chunk_crcs(true)
            .with_record_length_limit(limit),
    );
    let mut rest = record;
    while let Some(ev) = reader.next_event() {
        let ev =
            ev.map_err(|e| Error::invalid(path, format!("offset {pos}: inside the Chunk record: {e}")))?;
        match ev {
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
            }
            LinearReadEvent::Record { opcode, data } => {
                crate::bounds::check_record_body(opcode, data).map_err(|e| {
                    Error::invalid(
                        path,
                        format!(
                            "offset {pos}: inside the Chunk record, a {} record (opcode 0x{opcode:02x}): {e}",
                            crate::scan::op_name(opcode)
                        ),
                    )
                })?;
                let r = mcap::parse_record(opcode, data).map_err(|e| {
                    Error::invalid(
                        path,
                        format!(
                            "offset {pos}: inside the Chunk record, a {} record (opcode 0x{opcode:02x}) does not parse: {e}",
                            crate::scan::op_name(opcode)
                        ),
                    )
                })?;
                f(r);
            }
        }
    }
    Ok(())
}

/// Opens every Chunk record among the records of `data` from `start` to `end` (whose lengths and
/// strings [`crate::bounds::check_records`] has checked) and checks the records inside it: the
/// mcap crate's linear reader trusts their string lengths. Errors name the chunk's offset.
pub(crate) fn check_chunks(path: &Path, data: &[u8], start: usize, end: usize) -> Result<()> {
    let mut pos = start;
    while pos + 9 <= end {
        let opcode = data[pos];
        let len = u64::from_le_bytes(data[pos + 1..pos + 9].try_into().unwrap()) as usize;
        let next = pos + 9 + len;
        if opcode == op::CHUNK {
            if let Ok(Record::Chunk { header, .. }) = mcap::parse_record(opcode, &data[pos + 9..next]) {
                chunk_records(path, pos, &data[pos..next], header.uncompressed_size, |_| {})?;
            }
        }
        pos = next;
    }
    Ok(())
}

/// Describes the MCAP file at `path`.
pub fn info(path: &Path) -> Result<McapInfo> {
    let data = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let len = data.len();
    if len < 8 || &data[..8] != mcap::MAGIC {
        return Err(Error::invalid(
            path,
            "not an MCAP file: expected the magic bytes \\x89MCAP0\\r\\n at offset 0",
        ));
    }
    let mut w = Walk::default();
    let mut pos = 8usize;
    let mut in_summary = false;
    let mut footer = false;
    while pos < len {
        if footer {
            if len - pos == 8 && &data[pos..] == mcap::MAGIC {
                break;
            }
            return Err(Error::invalid(path, format!("offset {pos}: expected the closing magic bytes after the Footer record, found {} other bytes", len - pos)));
        }
        if len - pos < 9 {
            return Err(Error::invalid(
                path,
                format!(
                    "offset {pos}: file ends inside a record header ({} bytes left, 9 needed): truncated",
                    len - pos
                ),
            ));
        }
        let opcode = data[pos];
        let rlen = u64::from_le_bytes(data[pos + 1..pos + 9].try_into().unwrap());
        let body_start = pos + 9;
        let available = (len - body_start) as u64;
        if rlen > available {
            return Err(Error::invalid(
                path,
                format!(
                    "offset {pos}: {} record (opcode 0x{opcode:02x}) declares {rlen} bytes but only {available} remain: the file is truncated",
                    crate::scan::op_name(opcode)
                ),
            ));
        }
        let body = &data[body_start..body_start + rlen as usize];
        crate::bounds::check_record_body(opcode, body).map_err(|e| {
            Error::invalid(
                path,
                format!(
                    "offset {pos}: {} record (opcode 0x{opcode:02x}): {e}",
                    crate::scan::op_name(opcode)
                ),
            )
        })?;
        let rec = mcap::parse_record(opcode, body).map_err(|e| {
            Error::invalid(
                path,
                format!(
                    "offset {pos}: {} record (opcode 0x{opcode:02x}) does not parse: {e}",
                    crate::scan::op_name(opcode)
                ),
            )
        })?;
        match rec {
            Record::Chunk { header, .. } => {
                w.info_chunks.count += 1;
                w.info_chunks.compressed_bytes += header.compressed_size;
                w.info_chunks.uncompressed_bytes += header.uncompressed_size;
                *w.info_chunks
                    .compression
                    .entry(header.compression.clone())
                    .or_insert(0) += 1;
                let record = &data[pos..body_start + rlen as usize];
                chunk_records(path, pos, record, header.uncompressed_size, |r| {
                    w.record(r, false)
                })?;
            }
            Record::DataEnd(_) => in_summary = true,
            Record::Footer(f) => {
                footer = true;
                if f.summary_start != 0 {
                    w.has_summary = true;
                }
            }
            r => w.record(r, in_summary),
        }
        pos = body_start + rlen as usize;
    }
    if !footer {
        w.warnings
            .push("no Footer record: the file was not closed (a reader must scan it linearly)".into());
    }
    Ok(build(path, len as u64, w))
}

fn build(path: &Path, file_bytes: u64, mut w: Walk) -> McapInfo {
    let mut topics = Vec::new();
    let mut start = None::<u64>;
    let mut end = None::<u64>;
    let mut total = 0;
    let mut ids: Vec<u16> = w.channels.keys().chain(w.times.keys()).copied().collect();
    ids.sort_unstable();
    ids.dedup();
    for id in ids {
        let mut times = w.times.remove(&id).unwrap_or_default();
        let (topic, schema_id, enc) = match w.channels.get(&id) {
            Some(c) => c.clone(),
            None => {
                w.warnings.push(format!(
                    "{} messages reference channel {id}, which has no Channel record",
                    times.len()
                ));
                (format!("(channel {id})"), 0, String::new())
            }
        };
        let (schema, schema_encoding) = w.schemas.get(&schema_id).cloned().unwrap_or_default();
        times.sort_unstable();
        total += times.len() as u64;
        let first = times.first().copied();
        let last = times.last().copied();
        if let Some(f) = first {
            start = Some(start.map_or(f, |s| s.min(f)));
        }
        if let Some(l) = last {
            end = Some(end.map_or(l, |e| e.max(l)));
        }
        let mut periods: Vec<u64> = times.windows(2).map(|p| p[1] - p[0]).collect();
        let (rate_hz, median, gaps) = if periods.is_empty() {
            (0.0, 0.0, Vec::new())
        } else {
            let span = (last.unwrap() - first.unwrap()) as f64 / 1e9;
            let rate = if span > 0.0 {
                periods.len() as f64 / span
            } else {
                0.0
            };
            let mut sorted = periods.clone();
            sorted.sort_unstable();
            let median = sorted[sorted.len() / 2];
            let gaps = if median > 0 {
                times
                    .windows(2)
                    .filter(|p| p[1] - p[0] > 3 * median)
                    .map(|p| Gap {
                        start_ns: p[0],
                        end_ns: p[1],
                        seconds: (p[1] - p[0]) as f64 / 1e9,
                    })
                    .collect()
            } else {
                Vec::new()
            };
            periods.clear();
            (rate, median as f64 / 1e9, gaps)
        };
        topics.push(TopicInfo {
            topic,
            schema,
            schema_encoding,
            message_encoding: enc,
            count: times.len() as u64,
            first_ns: first,
            last_ns: last,
            rate_hz,
            median_period_s: median,
            gaps,
        });
    }
    topics.sort_by(|a, b| a.topic.cmp(&b.topic));
    McapInfo {
        path: path.to_path_buf(),
        file_bytes,
        profile: w.profile,
        library: w.library,
        has_summary: w.has_summary,
        message_count: total,
        start_ns: start,
        end_ns: end,
        duration_s: match (start, end) {
            (Some(s), Some(e)) => (e - s) as f64 / 1e9,
            _ => 0.0,
        },
        topics,
        chunks: w.info_chunks,
        attachments: w.attachments,
        metadata: w.metadata,
        schemas: w.schemas.len() as u64,
        warnings: w.warnings,
    }
}

impl McapInfo {
    /// A human-readable summary.
    pub fn to_text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "file:      {} ({} bytes)",
            self.path.display(),
            self.file_bytes
        );
        let _ = writeln!(
            s,
            "profile:   {}",
            if self.profile.is_empty() {
                "(none)"
            } else {
                &self.profile
            }
        );
        let _ = writeln!(s, "library:   {}", self.library);
        let _ = writeln!(
            s,
            "summary:   {}",
            if self.has_summary {
                "yes (indexed)"
            } else {
                "no (readers scan linearly)"
            }
        );
        let _ = writeln!(s, "messages:  {}", self.message_count);
        if let (Some(a), Some(b)) = (self.start_ns, self.end_ns) {
            // Dates too, for logs stamped in Unix time (from 2001 on; earlier ones are more
            // likely times since boot, as in a log that starts at 0).
            let date = |t: u64| (t >= 1_000_000_000_000_000_000).then(|| vpd_msgs::rfc3339(t));
            let dates = match (date(a), date(b)) {
                (Some(x), Some(y)) => format!(", {x} .. {y}"),
                _ => String::new(),
            };
            let _ = writeln!(s, "time:      {a} .. {b} ns ({:.3} s{dates})", self.duration_s);
        }
        let c = &self.chunks;
        if c.count > 0 {
            let comp: Vec<String> = c
                .compression
                .iter()
                .map(|(k, v)| format!("{}: {v}", if k.is_empty() { "none" } else { k }))
                .collect();
            let ratio = if c.compressed_bytes > 0 {
                c.uncompressed_bytes as f64 / c.compressed_bytes as f64
            } else {
                0.0
            };
            let _ = writeln!(
                s,
                "chunks:    {} ({}), {} -> {} bytes, ratio {ratio:.2}",
                c.count,
                comp.join(", "),
                c.uncompressed_bytes,
                c.compressed_bytes
            );
        } else {
            let _ = writeln!(s, "chunks:    none");
        }
        if self.attachments > 0 || !self.metadata.is_empty() {
            let _ = writeln!(
                s,
                "attachments: {}, metadata: {}",
                self.attachments,
                self.metadata.join(", ")
            );
        }
        let _ = writeln!(s, "topics:");
        let w = self
            .topics
            .iter()
            .map(|t| t.topic.len())
            .max()
            .unwrap_or(5)
            .max(5);
        for t in &self.topics {
            let _ = writeln!(
                s,
                "  {:w$}  {:>7} msgs  {:>8.2} Hz  {} [{}/{}]{}",
                t.topic,
                t.count,
                t.rate_hz,
                if t.schema.is_empty() {
                    "(no schema)"
                } else {
                    &t.schema
                },
                t.schema_encoding,
                t.message_encoding,
                if t.gaps.is_empty() {
                    String::new()
                } else {
                    format!(
                        "  {} gaps > 3x median period (longest {:.3} s)",
                        t.gaps.len(),
                        t.gaps.iter().map(|g| g.seconds).fold(0.0, f64::max)
                    )
                },
            );
        }
        for warn in &self.warnings {
            let _ = writeln!(s, "warning:   {warn}");
        }
        s
    }
}
