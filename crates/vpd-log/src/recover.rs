//! `vpd recover`: every readable message of a damaged or truncated MCAP file into a new, valid,
//! indexed one (summary, chunk and message indexes, statistics), with what was lost reported by
//! byte offset.
//!
//! The input is walked record by record from its start, never through its summary (which a
//! damaged file may not have, or may have wrong). A Chunk record is streamed: its records are
//! decompressed one after another, so a chunk cut by a truncation still gives every message whose
//! bytes (compressed, for a zstd or lz4 chunk) lie before the cut; a chunk that fails part way
//! gives the messages before the failure. A record whose framing is unreadable in a file that
//! still ends with the closing magic (a damaged length, not a truncation) is skipped by searching
//! forward for the next plausible record. Schema and Channel records are taken from wherever they
//! are (data section, chunks, summary); messages whose channel has not been seen yet wait for it.
//! Every length is checked against what the file holds before anything is allocated.

use crate::scan::{self, ChunkEnd, Head};
use crate::{ChannelId, Error, LogWriter, Result, WriterOptions, MAX_RECORD_BYTES};
use mcap::records::{op, MessageHeader, Record};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// One stretch of the input that gave nothing (or less than all it held).
#[derive(Debug, Clone, Serialize)]
pub struct Loss {
    /// Byte offset in the input where the stretch starts.
    pub offset: u64,
    /// Bytes of the input the loss covers.
    pub bytes: u64,
    /// What was there and why it was not read.
    pub what: String,
}

/// What [`recover`] read and wrote, and what it lost.
#[derive(Debug, Clone, Serialize)]
pub struct RecoverReport {
    pub input: PathBuf,
    pub output: PathBuf,
    pub input_bytes: u64,
    pub output_bytes: u64,
    /// Messages written, in all and per topic.
    pub messages: u64,
    pub topics: BTreeMap<String, u64>,
    pub schemas: u64,
    pub channels: u64,
    pub attachments: u64,
    pub metadata: u64,
    /// Chunk records met, and those of them damaged (cut, failing part way, or a CRC mismatch).
    pub chunks: u64,
    pub chunks_damaged: u64,
    /// Records found but not usable (unparseable, or of a kind that does not belong there).
    pub records_skipped: u64,
    /// Input bytes in the losses.
    pub bytes_unreadable: u64,
    /// Messages read but not written (their channel never appeared).
    pub messages_dropped: u64,
    /// Messages that waited for their channel until the walk's end (its records lost from the
    /// data section and the summary unreadable), then written or dropped.
    pub messages_held: u64,
    /// Whether the input ended with a Footer and the closing magic.
    pub input_had_footer: bool,
    pub losses: Vec<Loss>,
    /// Things kept that may not be as written (a chunk whose CRC differs, a channel whose schema
    /// was never found).
    pub warnings: Vec<String>,
}

impl RecoverReport {
    /// Whether the whole input was read (no loss, nothing dropped).
    pub fn complete(&self) -> bool {
        self.losses.is_empty() && self.messages_dropped == 0 && self.records_skipped == 0
    }

    /// A human-readable account.
    pub fn to_text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} -> {}: {} messages on {} topics ({} schemas, {} attachments, {} metadata), {} bytes",
            self.input.display(),
            self.output.display(),
            self.messages,
            self.topics.len(),
            self.schemas,
            self.attachments,
            self.metadata,
            self.output_bytes
        );
        for (t, n) in &self.topics {
            let _ = writeln!(s, "  {t:<32} {n:>8} messages");
        }
        if self.complete() {
            let _ = writeln!(
                s,
                "nothing lost: every record of the input was read{}",
                if self.input_had_footer {
                    ""
                } else {
                    " (it has no Footer: it was not closed, but ends at a record boundary)"
                }
            );
        } else {
            let _ = writeln!(
                s,
                "lost: {} bytes unreadable, {} records skipped, {} messages dropped; {} of {} chunks damaged{}",
                self.bytes_unreadable,
                self.records_skipped,
                self.messages_dropped,
                self.chunks_damaged,
                self.chunks,
                if self.input_had_footer {
                    ""
                } else {
                    "; the input has no Footer (not closed, or truncated)"
                }
            );
        }
        for l in &self.losses {
            let _ = writeln!(s, "  offset {}: {} bytes: {}", l.offset, l.bytes, l.what);
        }
        for w in &self.warnings {
            let _ = writeln!(s, "warning: {w}");
        }
        s
    }
}

/// Messages waiting for their channel are held up to this many bytes; past it they are dropped
/// (and reported).
const PENDING_BYTES: usize = MAX_RECORD_BYTES;

struct SchemaDef {
    name: String,
    encoding: String,
    data: Vec<u8>,
}

struct State {
    w: LogWriter,
    schemas: HashMap<u16, SchemaDef>,
    channels: HashMap<u16, mcap::records::Channel>,
    out_schemas: HashMap<u16, u16>,
    out_channels: HashMap<u16, ChannelId>,
    /// The summary section's copies, for channels and schemas whose data-section records are
    /// lost: their messages are then written in place, not held until the end.
    summary: SummaryDefs,
    pending: Vec<(u64, MessageHeader, Vec<u8>)>,
    pending_bytes: usize,
    /// Channels whose messages went past the pending limit: id -> (count, first offset).
    overflow: BTreeMap<u16, (u64, u64)>,
    r: RecoverReport,
}

/// Schema and Channel records of the summary section (see `summary_defs`).
#[derive(Default)]
struct SummaryDefs {
    schemas: HashMap<u16, SchemaDef>,
    channels: HashMap<u16, mcap::records::Channel>,
}

/// The Schema and Channel records of the summary section of a closed file (`scan::summary_section`):
/// the copies an indexed writer repeats there. Any record that does not read ends the walk.
fn summary_defs(data: &[u8]) -> SummaryDefs {
    let mut d = SummaryDefs::default();
    let Some(Ok((mut pos, footer_pos))) = scan::summary_section(data) else {
        return d;
    };
    while pos < footer_pos {
        let Head::Record { opcode, body } = scan::head(data, pos, footer_pos) else {
            break;
        };
        let b = &data[body.clone()];
        if matches!(opcode, op::SCHEMA | op::CHANNEL) {
            let rec = crate::bounds::check_record_body(opcode, b)
                .ok()
                .and_then(|()| mcap::parse_record(opcode, b).ok());
            match rec {
                Some(Record::Schema { header, data: sd }) => {
                    d.schemas.entry(header.id).or_insert(SchemaDef {
                        name: header.name,
                        encoding: header.encoding,
                        data: sd.into_owned(),
                    });
                }
                Some(Record::Channel(c)) => {
                    d.channels.entry(c.id).or_insert(c);
                }
                _ => break,
            }
        }
        pos = body.end;
    }
    d
}

impl State {
    fn loss(&mut self, offset: usize, bytes: usize, what: String) {
        self.r.bytes_unreadable += bytes as u64;
        self.r.losses.push(Loss {
            offset: offset as u64,
            bytes: bytes as u64,
            what,
        });
    }

    fn schema(&mut self, id: u16, name: String, encoding: String, data: &[u8]) {
        match self.schemas.get(&id) {
            Some(s) if s.name != name || s.encoding != encoding || s.data != data => {
                self.r.warnings.push(format!(
                    "two Schema records with id {id} differ ({:?} and {name:?}): the first is kept",
                    s.name
                ));
            }
            Some(_) => {}
            None => {
                self.schemas.insert(
                    id,
                    SchemaDef {
                        name,
                        encoding,
                        data: data.to_vec(),
                    },
                );
            }
        }
    }

    fn channel(&mut self, c: mcap::records::Channel) {
        match self.channels.get(&c.id) {
            Some(old) if old != &c => self.r.warnings.push(format!(
                "two Channel records with id {} differ ({:?} and {:?}): the first is kept",
                c.id, old.topic, c.topic
            )),
            Some(_) => {}
            None => {
                self.channels.insert(c.id, c);
            }
        }
    }

    /// The output channel of input channel `id`, registering it (and its schema) on first use.
    /// None while the channel, or its schema, has not been seen (`final_pass`: a missing schema
    /// leaves the channel schemaless, with a warning).
    fn out_channel(&mut self, id: u16, final_pass: bool) -> Result<Option<ChannelId>> {
        if let Some(&c) = self.out_channels.get(&id) {
            return Ok(Some(c));
        }
        // The data section's record, else the summary's copy.
        let Some(c) = self.channels.get(&id).or_else(|| self.summary.channels.get(&id)) else {
            return Ok(None);
        };
        let schema_id = if c.schema_id == 0 {
            0
        } else if let Some(&s) = self.out_schemas.get(&c.schema_id) {
            s
        } else if let Some(s) = self
            .schemas
            .get(&c.schema_id)
            .or_else(|| self.summary.schemas.get(&c.schema_id))
        {
            let out = self.w.add_schema(&s.name, &s.encoding, &s.data)?;
            self.out_schemas.insert(c.schema_id, out);
            out
        } else if final_pass {
            self.r.warnings.push(format!(
                "channel {id} ({}) references schema {}, which no readable record defines: written without a schema",
                c.topic, c.schema_id
            ));
            0
        } else {
            return Ok(None);
        };
        let (topic, enc, meta) = (c.topic.clone(), c.message_encoding.clone(), c.metadata.clone());
        let out = self.w.add_channel(schema_id, &topic, &enc, &meta)?;
        self.out_channels.insert(id, out);
        Ok(Some(out))
    }

    fn message(&mut self, offset: usize, header: MessageHeader, data: &[u8]) -> Result<()> {
        match self.out_channel(header.channel_id, false)? {
            Some(ch) => self
                .w
                .write_message(ch, header.sequence, header.log_time, header.publish_time, data),
            None if self.pending_bytes + data.len() <= PENDING_BYTES => {
                self.pending_bytes += data.len();
                self.pending.push((offset as u64, header, data.to_vec()));
                Ok(())
            }
            None => {
                let e = self
                    .overflow
                    .entry(header.channel_id)
                    .or_insert((0, offset as u64));
                e.0 += 1;
                Ok(())
            }
        }
    }

    /// One record inside a chunk (or at the top level): Schema, Channel or Message. `at` is the
    /// offset to name in a report (the record's, or its chunk's).
    fn inner(&mut self, at: usize, where_: &str, opcode: u8, body: &[u8]) -> Result<()> {
        if let Err(e) = crate::bounds::check_record_body(opcode, body) {
            self.r.records_skipped += 1;
            self.loss(
                at,
                0,
                format!("{where_}: a {} record: {e}", scan::op_name(opcode)),
            );
            return Ok(());
        }
        match mcap::parse_record(opcode, body) {
            Ok(Record::Schema { header, data }) => {
                self.schema(header.id, header.name, header.encoding, &data)
            }
            Ok(Record::Channel(c)) => self.channel(c),
            Ok(Record::Message { header, data }) => self.message(at, header, &data)?,
            Ok(_) => self.r.records_skipped += 1,
            Err(e) => {
                self.r.records_skipped += 1;
                self.loss(
                    at,
                    0,
                    format!("{where_}: a {} record does not parse: {e}", scan::op_name(opcode)),
                );
            }
        }
        Ok(())
    }

    /// A Chunk record at `pos`: `record` from its opcode on, whole or cut.
    fn chunk(&mut self, data: &[u8], pos: usize, record: &[u8], cut: bool) -> Result<()> {
        self.r.chunks += 1;
        let Some((header, _)) = scan::chunk_header(&record[9.min(record.len())..]) else {
            self.r.chunks_damaged += 1;
            self.loss(
                pos,
                record.len(),
                "Chunk record whose header is cut or unreadable".into(),
            );
            return Ok(());
        };
        let _ = data;
        let mut failure: Option<Error> = None;
        let mut messages = 0u64;
        let (n, end) = scan::chunk_records(record, &header, true, |_, opcode, body| {
            if opcode == op::MESSAGE {
                messages += 1;
            }
            match self.inner(pos, &format!("inside the Chunk at offset {pos}"), opcode, body) {
                Ok(()) => true,
                Err(e) => {
                    failure = Some(e);
                    false
                }
            }
        });
        if let Some(e) = failure {
            return Err(e);
        }
        let end = match end {
            ChunkEnd::Complete if cut => ChunkEnd::Cut,
            e => e,
        };
        match end {
            ChunkEnd::Complete => {}
            ChunkEnd::Cut => {
                self.r.chunks_damaged += 1;
                self.loss(
                    pos,
                    record.len(),
                    format!(
                        "Chunk record cut by the end of the file ({} of its declared {} bytes present); {n} records ({messages} messages) before the cut were read",
                        record.len(),
                        9 + u64::from_le_bytes(record[1..9].try_into().unwrap())
                    ),
                );
            }
            ChunkEnd::BadCrc(why) => {
                self.r.chunks_damaged += 1;
                self.r.warnings.push(format!(
                    "the Chunk at offset {pos}: {why}; its {messages} messages were kept as read and may be damaged"
                ));
            }
            ChunkEnd::Failed(why) => {
                self.r.chunks_damaged += 1;
                self.loss(
                    pos,
                    record.len(),
                    format!(
                        "Chunk record ({} compression): {why}; {n} records ({messages} messages) before the failure were read",
                        if header.compression.is_empty() {
                            "no"
                        } else {
                            &header.compression
                        }
                    ),
                );
            }
        }
        Ok(())
    }
}

/// Whether a record at `p` looks real: a defined opcode other than Header, a length that fits,
/// strings that fit, a body that parses, and a next record (or the end) right after it.
fn plausible(data: &[u8], p: usize, end: usize) -> bool {
    let Head::Record { opcode, body } = scan::head(data, p, end) else {
        return false;
    };
    if !(op::FOOTER..=op::DATA_END).contains(&opcode) {
        return false;
    }
    let b = &data[body.clone()];
    if crate::bounds::check_record_body(opcode, b).is_err() {
        return false;
    }
    if opcode != op::CHUNK && mcap::parse_record(opcode, b).is_err() {
        return false;
    }
    if opcode == op::CHUNK && scan::chunk_header(b).is_none() {
        return false;
    }
    body.end == end
        || matches!(scan::head(data, body.end, end), Head::Record { opcode, .. } if scan::known_opcode(opcode))
}

/// The next offset after `from` where a plausible record starts, if any.
fn resync(data: &[u8], from: usize, end: usize) -> Option<usize> {
    (from..end.saturating_sub(8)).find(|&p| plausible(data, p, end))
}

/// Recovers the messages of `input` into a new indexed MCAP file at `output` (written beside it
/// and renamed; nothing is written over `input` by this function, the caller checks the paths).
/// `progress` gets the input bytes walked and the total.
pub fn recover(
    input: &Path,
    output: &Path,
    opts: &WriterOptions,
    progress: &dyn Fn(u64, u64),
) -> Result<RecoverReport> {
    let file = std::fs::File::open(input).map_err(|e| Error::io(input, e))?;
    // SAFETY: read-only map of an input vpd never writes (outputs are renamed into place).
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(input, e))?;
    let data: &[u8] = &map;
    let len = data.len();
    let mut opts = opts.clone();
    if let Head::Record {
        opcode: op::HEADER,
        body,
    } = scan::head(data, 8, len)
    {
        if let Ok(Record::Header(h)) = crate::bounds::check_record_body(op::HEADER, &data[body.clone()])
            .map_err(|_| ())
            .and_then(|()| mcap::parse_record(op::HEADER, &data[body]).map_err(|_| ()))
        {
            opts.profile = h.profile;
        }
    }
    let mut s = State {
        w: LogWriter::with_options(output, opts)?,
        schemas: HashMap::new(),
        channels: HashMap::new(),
        out_schemas: HashMap::new(),
        out_channels: HashMap::new(),
        summary: summary_defs(data),
        pending: Vec::new(),
        pending_bytes: 0,
        overflow: BTreeMap::new(),
        r: RecoverReport {
            input: input.to_path_buf(),
            output: output.to_path_buf(),
            input_bytes: len as u64,
            output_bytes: 0,
            messages: 0,
            topics: BTreeMap::new(),
            schemas: 0,
            channels: 0,
            attachments: 0,
            metadata: 0,
            chunks: 0,
            chunks_damaged: 0,
            records_skipped: 0,
            bytes_unreadable: 0,
            messages_dropped: 0,
            messages_held: 0,
            input_had_footer: false,
            losses: Vec::new(),
            warnings: Vec::new(),
        },
    };
    if len < 8 || &data[..8] != mcap::MAGIC {
        s.loss(
            0,
            len.min(8),
            "expected the MCAP magic bytes \\x89MCAP0\\r\\n at offset 0".into(),
        );
    }
    // A file that still ends with the magic was not truncated: a record that runs past the end
    // has a damaged length, and the walk searches on for the next record.
    let closed = len >= 16 && data.ends_with(mcap::MAGIC);
    let end = if closed { len - 8 } else { len };
    let mut pos = 8.min(len);
    let mut last_progress = 0;
    while pos < end {
        if pos - last_progress > 64 << 20 {
            progress(pos as u64, len as u64);
            last_progress = pos;
        }
        match scan::head(data, pos, end) {
            Head::Short { left } => {
                s.loss(
                    pos,
                    left,
                    format!("the file ends inside a record header ({left} bytes left, 9 needed): truncated"),
                );
                break;
            }
            Head::Cut {
                opcode,
                declared,
                available,
            } => {
                if !closed && scan::known_opcode(opcode) {
                    if opcode == op::CHUNK {
                        s.chunk(data, pos, &data[pos..end], true)?;
                    } else {
                        s.loss(
                            pos,
                            end - pos,
                            format!(
                                "{} record (opcode 0x{opcode:02x}) declares {declared} bytes but only {available} remain: truncated",
                                scan::op_name(opcode)
                            ),
                        );
                    }
                    break;
                }
                match resync(data, pos + 1, end) {
                    Some(next) => {
                        s.loss(pos, next - pos, format!("a {} record (opcode 0x{opcode:02x}) declaring {declared} bytes, more than the {available} that remain: skipped to the next readable record", scan::op_name(opcode)));
                        pos = next;
                    }
                    None => {
                        s.loss(pos, end - pos, format!("a {} record (opcode 0x{opcode:02x}) declaring {declared} bytes, more than the {available} that remain, and no readable record after it", scan::op_name(opcode)));
                        break;
                    }
                }
            }
            Head::Record { opcode, body } => {
                if !scan::known_opcode(opcode) {
                    let next = resync(data, pos + 1, end).unwrap_or(end);
                    s.loss(
                        pos,
                        next - pos,
                        format!("no record starts here (opcode 0x{opcode:02x} is not one MCAP defines): skipped to the next readable record"),
                    );
                    pos = next;
                    continue;
                }
                let b = &data[body.clone()];
                if opcode == op::CHUNK {
                    s.chunk(data, pos, &data[pos..body.end], false)?;
                    pos = body.end;
                    continue;
                }
                if opcode >= 0x80 {
                    pos = body.end; // a private record: nothing of it to recover
                    continue;
                }
                let parsed = crate::bounds::check_record_body(opcode, b)
                    .and_then(|()| mcap::parse_record(opcode, b).map_err(|e| e.to_string()));
                let rec = match parsed {
                    Ok(r) => r,
                    Err(e) => {
                        s.r.records_skipped += 1;
                        s.loss(
                            pos,
                            body.end - pos,
                            format!(
                                "{} record (opcode 0x{opcode:02x}) does not parse: {e}",
                                scan::op_name(opcode)
                            ),
                        );
                        pos = body.end;
                        continue;
                    }
                };
                match rec {
                    Record::Footer(_) => {
                        s.r.input_had_footer = closed;
                        pos = body.end;
                        break;
                    }
                    Record::Schema { .. } | Record::Channel(_) | Record::Message { .. } => {
                        s.inner(pos, "in the data section", opcode, b)?
                    }
                    Record::Attachment { header, data: d, .. } => {
                        s.w.attach(&mcap::Attachment {
                            log_time: header.log_time,
                            create_time: header.create_time,
                            name: header.name,
                            media_type: header.media_type,
                            data: d,
                        })?;
                        s.r.attachments += 1;
                    }
                    Record::Metadata(m) => {
                        s.w.metadata(&m.name, m.metadata)?;
                        s.r.metadata += 1;
                    }
                    // Indexes, statistics and the like are rebuilt by the writer.
                    _ => {}
                }
                pos = body.end;
            }
        }
    }
    if pos < end && s.r.input_had_footer {
        // Bytes between the Footer and the closing magic.
        s.loss(pos, end - pos, "bytes after the Footer record".into());
    }
    // Messages that waited for their channel.
    let pending = std::mem::take(&mut s.pending);
    s.r.messages_held = (pending.len() as u64) + s.overflow.values().map(|v| v.0).sum::<u64>();
    let mut dropped: BTreeMap<u16, (u64, u64)> = std::mem::take(&mut s.overflow);
    for (offset, header, d) in pending {
        match s.out_channel(header.channel_id, true)? {
            Some(ch) => {
                s.w.write_message(ch, header.sequence, header.log_time, header.publish_time, &d)?
            }
            None => {
                dropped.entry(header.channel_id).or_insert((0, offset)).0 += 1;
            }
        }
    }
    for (id, (n, offset)) in dropped {
        s.r.messages_dropped += n;
        s.r.losses.push(Loss {
            offset,
            bytes: 0,
            what: format!("{n} messages on channel {id}, which no readable Channel record defines (the first at offset {offset}): dropped"),
        });
    }
    progress(len as u64, len as u64);
    s.r.schemas = s.out_schemas.len() as u64;
    s.r.channels = s.out_channels.len() as u64;
    let stats = s.w.finish()?;
    s.r.output_bytes = stats.bytes;
    s.r.messages = stats.messages.values().sum();
    s.r.topics = stats.messages;
    s.r.losses.sort_by_key(|l| l.offset);
    Ok(s.r)
}
