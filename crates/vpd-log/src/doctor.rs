//! `vpd doctor`: the structural checks of the mcap CLI's `doctor`, and a few more, on any MCAP
//! file: framing and magic; Schema and Channel records (reserved ids, references, duplicates that
//! differ, summary copies that the data section lacks); every chunk decompressed with its CRC and
//! sizes checked, its message time range against its messages, overlaps with the chunk before;
//! message time order; message indexes against the messages of their chunk; chunk, attachment and
//! metadata indexes against the records they point at; the Statistics against the counted
//! records; the data section and summary CRCs; summary offsets. Each finding is an error (the file
//! is wrong: a reader may fail or miss data) or a warning (legal but worth knowing), with the byte
//! offset it concerns.

use crate::scan::{self, ChunkEnd, Head};
use crate::{Error, Result};
use mcap::records::{op, Record};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

/// One thing doctor found.
#[derive(Debug, Clone, Serialize)]
pub struct Finding {
    /// Byte offset of the record concerned, when there is one.
    pub offset: Option<u64>,
    pub message: String,
}

/// What [`doctor`] found in one file.
#[derive(Debug, Clone, Serialize)]
pub struct Diagnosis {
    pub path: PathBuf,
    pub file_bytes: u64,
    pub messages: u64,
    pub chunks: u64,
    pub errors: Vec<Finding>,
    pub warnings: Vec<Finding>,
}

impl Diagnosis {
    pub fn to_text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let at = |f: &Finding| f.offset.map(|o| format!("offset {o}: ")).unwrap_or_default();
        for f in &self.errors {
            let _ = writeln!(s, "error: {}{}", at(f), f.message);
        }
        for f in &self.warnings {
            let _ = writeln!(s, "warning: {}{}", at(f), f.message);
        }
        let _ = writeln!(
            s,
            "{}: {} ({} errors, {} warnings; {} messages in {} chunks, {} bytes)",
            self.path.display(),
            if !self.errors.is_empty() {
                "errors"
            } else if !self.warnings.is_empty() {
                "warnings"
            } else {
                "clean"
            },
            self.errors.len(),
            self.warnings.len(),
            self.messages,
            self.chunks,
            self.file_bytes
        );
        s
    }
}

/// Options of [`doctor`].
#[derive(Debug, Clone, Copy, Default)]
pub struct DoctorOptions {
    /// Messages going back in log time are an error, not a warning.
    pub strict_message_order: bool,
}

struct Chunk {
    length: u64,
    header: mcap::records::ChunkHeader,
    /// Per channel, the (log_time, offset in the uncompressed data) of its messages; emptied
    /// (the channels kept) once the message indexes after the chunk have been checked, so that
    /// memory holds one chunk's messages, not the file's.
    messages: BTreeMap<u16, Vec<(u64, u64)>>,
    /// Messages in the chunk.
    count: u64,
    /// Message index records after the chunk: channel -> (offset, record length).
    indexes: BTreeMap<u16, (u64, u64)>,
}

/// Messages out of log-time order reported one by one; the rest are counted in one finding.
const SHOWN_OUT_OF_ORDER: u64 = 5;

#[derive(Default)]
struct Doctor {
    errors: Vec<Finding>,
    warnings: Vec<Finding>,
    strict: bool,
    in_summary: bool,
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, mcap::records::Channel>,
    summary_schemas: BTreeSet<u16>,
    summary_channels: BTreeSet<u16>,
    chunks: BTreeMap<u64, Chunk>,
    last_chunk: Option<u64>,
    chunk_indexes: BTreeMap<u64, (u64, mcap::records::ChunkIndex)>,
    attachments: BTreeMap<u64, (u64, String)>,
    attachment_indexes: Vec<(u64, mcap::records::AttachmentIndex)>,
    metadata: BTreeMap<u64, (u64, String)>,
    metadata_indexes: Vec<(u64, mcap::records::MetadataIndex)>,
    statistics: Option<(u64, mcap::records::Statistics)>,
    channel_counts: BTreeMap<u16, u64>,
    message_count: u64,
    min_time: Option<u64>,
    max_time: u64,
    messages_outside_chunks: bool,
    /// Messages before the latest log time so far (the first few are findings of their own).
    out_of_order: u64,
    /// Offsets of the summary section's records, by opcode (for the SummaryOffset check).
    summary_groups: BTreeMap<u8, (u64, u64)>,
}

impl Doctor {
    fn error(&mut self, offset: impl Into<Option<usize>>, m: String) {
        self.errors.push(Finding {
            offset: offset.into().map(|o| o as u64),
            message: m,
        });
    }
    fn warn(&mut self, offset: impl Into<Option<usize>>, m: String) {
        self.warnings.push(Finding {
            offset: offset.into().map(|o| o as u64),
            message: m,
        });
    }

    fn schema(&mut self, at: usize, id: u16, name: String, encoding: String, data: &[u8]) {
        if id == 0 {
            self.error(
                at,
                "Schema record with id 0, which is reserved (no schema)".into(),
            );
        }
        if encoding.is_empty() && !data.is_empty() {
            self.error(
                at,
                format!(
                    "Schema {id} ({name:?}) has an empty encoding but {} bytes of data",
                    data.len()
                ),
            );
        }
        let previous = self.schemas.get(&id).cloned();
        if let Some((n, e, d)) = &previous {
            if n != &name || e != &encoding || d != data {
                self.error(
                    at,
                    format!("two Schema records with id {id} differ ({n:?} and {name:?})"),
                );
            }
        }
        if self.in_summary {
            if previous.is_none() {
                self.error(
                    at,
                    format!("Schema {id} in the summary section is not in the data section"),
                );
            }
            self.summary_schemas.insert(id);
        } else if previous.is_none() {
            self.schemas.insert(id, (name, encoding, data.to_vec()));
        }
    }

    fn channel(&mut self, at: usize, c: mcap::records::Channel) {
        if let Some(p) = self.channels.get(&c.id) {
            if p != &c {
                let m = format!(
                    "two Channel records with id {} differ ({:?} schema {} and {:?} schema {})",
                    c.id, p.topic, p.schema_id, c.topic, c.schema_id
                );
                self.error(at, m);
            }
        }
        if c.schema_id != 0 && !self.schemas.contains_key(&c.schema_id) {
            self.error(
                at,
                format!(
                    "Channel {} ({:?}) references schema {}, which no Schema record before it defines",
                    c.id, c.topic, c.schema_id
                ),
            );
        }
        if self.in_summary {
            if !self.channels.contains_key(&c.id) {
                self.error(
                    at,
                    format!(
                        "Channel {} in the summary section is not in the data section",
                        c.id
                    ),
                );
            }
            self.summary_channels.insert(c.id);
        } else {
            self.channels.entry(c.id).or_insert(c);
        }
    }

    fn message(&mut self, at: usize, h: &mcap::records::MessageHeader, in_chunk: bool) {
        let topic = match self.channels.get(&h.channel_id) {
            Some(c) => c.topic.clone(),
            None => {
                self.error(
                    at,
                    format!(
                        "a Message on channel {} before any Channel record with that id",
                        h.channel_id
                    ),
                );
                format!("(channel {})", h.channel_id)
            }
        };
        if !in_chunk {
            self.messages_outside_chunks = true;
        }
        if h.log_time < self.max_time {
            self.out_of_order += 1;
        }
        if h.log_time < self.max_time && self.out_of_order <= SHOWN_OUT_OF_ORDER {
            let m = format!(
                "Message log_time {} on {topic:?} is before the latest log time so far, {}",
                h.log_time, self.max_time
            );
            if self.strict {
                self.error(at, m);
            } else {
                self.warn(at, m);
            }
        }
        self.max_time = self.max_time.max(h.log_time);
        self.min_time = Some(self.min_time.map_or(h.log_time, |m| m.min(h.log_time)));
        self.message_count += 1;
        *self.channel_counts.entry(h.channel_id).or_insert(0) += 1;
    }

    fn chunk(&mut self, pos: usize, record: &[u8]) {
        let Some((header, _)) = scan::chunk_header(&record[9..]) else {
            self.error(pos, "Chunk record whose header does not parse".into());
            return;
        };
        if !header.compression.is_empty() && header.compression != "zstd" && header.compression != "lz4" {
            self.error(
                pos,
                format!("Chunk with unsupported compression {:?}", header.compression),
            );
            return;
        }
        if let Some((prev_at, prev)) = self.chunks.iter().next_back() {
            let p = &prev.header;
            // Chunks that only touch (the last instant of one is the first of the next, as when
            // a writer cuts a chunk between messages of one instant) do not overlap: a reader in
            // log-time order finishes the first before it needs the second.
            if header.message_start_time < p.message_end_time
                && p.message_start_time < header.message_end_time
                && prev.count > 0
                && header.message_end_time >= header.message_start_time
            {
                let m = format!(
                    "Chunk log times {}..{} overlap those of the Chunk at offset {prev_at} ({}..{}): a reader in log-time order must hold both",
                    header.message_start_time, header.message_end_time, p.message_start_time, p.message_end_time
                );
                self.warn(pos, m);
            }
        }
        let mut messages: BTreeMap<u16, Vec<(u64, u64)>> = BTreeMap::new();
        let mut findings: Vec<(bool, String)> = Vec::new();
        let (mut lo, mut hi, mut count) = (u64::MAX, 0u64, 0u64);
        let mut inner: Vec<(u64, u8, Vec<u8>)> = Vec::new();
        let (_, end) = scan::chunk_records(record, &header, true, |off, opcode, body| {
            match opcode {
                op::SCHEMA | op::CHANNEL => inner.push((off, opcode, body.to_vec())),
                op::MESSAGE => {
                    if let Ok(Record::Message { header: h, .. }) = mcap::parse_record(opcode, body) {
                        messages.entry(h.channel_id).or_default().push((h.log_time, off));
                        lo = lo.min(h.log_time);
                        hi = hi.max(h.log_time);
                        count += 1;
                        inner.push((off, opcode, body[..body.len().min(22)].to_vec()));
                    } else {
                        findings.push((true, format!("a Message record at offset {off} of the chunk's data does not parse")));
                    }
                }
                o => findings.push((true, format!("a {} record (opcode 0x{o:02x}) inside the chunk, where only Schema, Channel and Message belong", scan::op_name(o)))),
            }
            true
        });
        for (off, opcode, body) in inner {
            match crate::bounds::check_record_body(opcode, &body)
                .map_err(|e| e.to_string())
                .and_then(|()| mcap::parse_record(opcode, &body).map_err(|e| e.to_string()))
            {
                Ok(Record::Schema { header: h, data }) => self.schema(pos, h.id, h.name, h.encoding, &data),
                Ok(Record::Channel(c)) => self.channel(pos, c),
                Ok(Record::Message { header: h, .. }) => self.message(pos, &h, true),
                Ok(_) => {}
                Err(e) => self.error(
                    pos,
                    format!(
                        "inside the chunk, at offset {off} of its data: a {} record: {e}",
                        scan::op_name(opcode)
                    ),
                ),
            }
        }
        for (_, m) in findings {
            self.error(pos, m);
        }
        match end {
            ChunkEnd::Complete => {}
            ChunkEnd::Cut => self.error(pos, "Chunk record cut short by the end of the file".into()),
            ChunkEnd::BadCrc(why) => self.error(pos, format!("Chunk: {why}")),
            ChunkEnd::Failed(why) => self.error(pos, format!("Chunk data unreadable: {why}")),
        }
        if count > 0 {
            if lo != header.message_start_time {
                self.error(
                    pos,
                    format!(
                        "Chunk message_start_time {} differs from its earliest message's log time {lo}",
                        header.message_start_time
                    ),
                );
            }
            if hi != header.message_end_time {
                self.error(
                    pos,
                    format!(
                        "Chunk message_end_time {} differs from its latest message's log time {hi}",
                        header.message_end_time
                    ),
                );
            }
        }
        self.close_chunk();
        self.chunks.insert(
            pos as u64,
            Chunk {
                length: record.len() as u64,
                header,
                messages,
                count,
                indexes: BTreeMap::new(),
            },
        );
        self.last_chunk = Some(pos as u64);
    }

    /// Done with the chunk whose message indexes were being read: its messages' positions go.
    fn close_chunk(&mut self) {
        if let Some(at) = self.last_chunk.take() {
            if let Some(c) = self.chunks.get_mut(&at) {
                for v in c.messages.values_mut() {
                    *v = Vec::new();
                }
            }
        }
    }

    fn message_index(&mut self, pos: usize, len: usize, mi: mcap::records::MessageIndex) {
        let Some(at) = self.last_chunk else {
            self.error(pos, "MessageIndex record with no Chunk before it".into());
            return;
        };
        let chunk = self.chunks.get_mut(&at).expect("last chunk recorded");
        chunk.indexes.insert(mi.channel_id, (pos as u64, len as u64));
        let mut want = chunk.messages.get(&mi.channel_id).cloned().unwrap_or_default();
        let mut got: Vec<(u64, u64)> = mi.records.iter().map(|e| (e.log_time, e.offset)).collect();
        want.sort_unstable();
        got.sort_unstable();
        if want != got {
            let m = format!(
                "MessageIndex for channel {} of the Chunk at offset {at} lists {} messages, the chunk holds {} on that channel{}",
                mi.channel_id,
                got.len(),
                want.len(),
                if want.len() == got.len() { " at other offsets or times" } else { "" }
            );
            self.error(pos, m);
        }
    }

    fn finish(&mut self, data: &[u8]) {
        if self.out_of_order > SHOWN_OUT_OF_ORDER {
            let m = format!(
                "{} messages in all come before the latest log time read before them ({} more than shown): the file is not in log-time order",
                self.out_of_order,
                self.out_of_order - SHOWN_OUT_OF_ORDER
            );
            if self.strict {
                self.error(None, m);
            } else {
                self.warn(None, m);
            }
        }
        // Chunks without message indexes for channels they hold (only when the file indexes some).
        let any_index = self.chunks.values().any(|c| !c.indexes.is_empty());
        let mut missing = Vec::new();
        for (at, c) in &self.chunks {
            if any_index {
                for id in c.messages.keys() {
                    if !c.indexes.contains_key(id) {
                        missing.push((*at, *id));
                    }
                }
            }
        }
        for (at, id) in missing {
            self.error(
                at as usize,
                format!("the Chunk holds messages on channel {id} but no MessageIndex for it follows"),
            );
        }
        let cis = std::mem::take(&mut self.chunk_indexes);
        let mut errs: Vec<(usize, String)> = Vec::new();
        let mut warns: Vec<(usize, String)> = Vec::new();
        for (at, (ci_pos, ci)) in &cis {
            let ci_pos = *ci_pos as usize;
            let Some(c) = self.chunks.get(at) else {
                errs.push((
                    ci_pos,
                    format!("ChunkIndex points at offset {at}, where no Chunk record starts"),
                ));
                continue;
            };
            let h = &c.header;
            let mut diffs = Vec::new();
            if ci.chunk_length != c.length {
                diffs.push(format!(
                    "length {} (the chunk's is {})",
                    ci.chunk_length, c.length
                ));
            }
            if ci.message_start_time != h.message_start_time || ci.message_end_time != h.message_end_time {
                diffs.push(format!(
                    "log times {}..{} (the chunk's are {}..{})",
                    ci.message_start_time, ci.message_end_time, h.message_start_time, h.message_end_time
                ));
            }
            if ci.compression != h.compression {
                diffs.push(format!(
                    "compression {:?} (the chunk's is {:?})",
                    ci.compression, h.compression
                ));
            }
            if ci.compressed_size != h.compressed_size || ci.uncompressed_size != h.uncompressed_size {
                diffs.push(format!(
                    "sizes {} / {} (the chunk's are {} / {})",
                    ci.compressed_size, ci.uncompressed_size, h.compressed_size, h.uncompressed_size
                ));
            }
            let idx: BTreeMap<u16, u64> = c.indexes.iter().map(|(k, (o, _))| (*k, *o)).collect();
            if !ci.message_index_offsets.is_empty() || !idx.is_empty() {
                if ci.message_index_offsets != idx {
                    diffs.push(format!(
                        "message index offsets {:?} (the records after the chunk are at {:?})",
                        ci.message_index_offsets, idx
                    ));
                }
                let total: u64 = c.indexes.values().map(|(_, l)| l).sum();
                if ci.message_index_length != total {
                    diffs.push(format!(
                        "message index length {} (the records after the chunk take {total})",
                        ci.message_index_length
                    ));
                }
            }
            if !diffs.is_empty() {
                errs.push((
                    ci_pos,
                    format!(
                        "ChunkIndex for the Chunk at offset {at} disagrees with it: {}",
                        diffs.join("; ")
                    ),
                ));
            }
            for id in c.messages.keys() {
                if !self.summary_channels.contains(id) {
                    warns.push((ci_pos, format!("the indexed Chunk at offset {at} holds messages on channel {id}, which the summary section does not repeat (an indexed reader falls back to a scan)")));
                } else if let Some(ch) = self.channels.get(id) {
                    if ch.schema_id != 0 && !self.summary_schemas.contains(&ch.schema_id) {
                        let m = format!("the indexed Chunk at offset {at} holds messages on channel {id}, whose schema {} the summary section does not repeat (an indexed reader falls back to a scan)", ch.schema_id);
                        warns.push((ci_pos, m));
                    }
                }
            }
        }
        for (at, m) in errs {
            self.error(at, m);
        }
        for (at, m) in warns {
            self.warn(at, m);
        }
        if !cis.is_empty() {
            for at in self.chunks.keys().copied().collect::<Vec<_>>() {
                if !cis.contains_key(&at) {
                    self.error(
                        at as usize,
                        "Chunk record without a ChunkIndex in the summary (the file has chunk indexes)"
                            .into(),
                    );
                }
            }
        }
        for (pos, ai) in std::mem::take(&mut self.attachment_indexes) {
            match self.attachments.get(&ai.offset) {
                Some((len, name)) if *len == ai.length && *name == ai.name => {}
                Some((len, name)) => {
                    let m = format!("AttachmentIndex for {:?} ({} bytes at offset {}) disagrees with the Attachment there ({name:?}, {len} bytes)", ai.name, ai.length, ai.offset);
                    self.error(pos as usize, m)
                }
                None => self.error(
                    pos as usize,
                    format!(
                        "AttachmentIndex for {:?} points at offset {}, where no Attachment record starts",
                        ai.name, ai.offset
                    ),
                ),
            }
        }
        for (pos, mi) in std::mem::take(&mut self.metadata_indexes) {
            match self.metadata.get(&mi.offset) {
                Some((len, name)) if *len == mi.length && *name == mi.name => {}
                Some((len, name)) => {
                    let m = format!("MetadataIndex for {:?} ({} bytes at offset {}) disagrees with the Metadata there ({name:?}, {len} bytes)", mi.name, mi.length, mi.offset);
                    self.error(pos as usize, m)
                }
                None => self.error(
                    pos as usize,
                    format!(
                        "MetadataIndex for {:?} points at offset {}, where no Metadata record starts",
                        mi.name, mi.offset
                    ),
                ),
            }
        }
        if let Some((pos, st)) = self.statistics.take() {
            let pos = pos as usize;
            let mut diffs = Vec::new();
            if st.message_count != self.message_count {
                diffs.push(format!(
                    "message_count {} (counted {})",
                    st.message_count, self.message_count
                ));
            }
            if let Some(min) = self.min_time {
                if st.message_start_time != min || st.message_end_time != self.max_time {
                    diffs.push(format!(
                        "log times {}..{} (the messages span {min}..{})",
                        st.message_start_time, st.message_end_time, self.max_time
                    ));
                }
            }
            let counts: BTreeMap<u16, u64> = self.channel_counts.clone();
            let stated: BTreeMap<u16, u64> = st
                .channel_message_counts
                .iter()
                .filter(|(_, n)| **n > 0)
                .map(|(k, v)| (*k, *v))
                .collect();
            if !st.channel_message_counts.is_empty() && stated != counts {
                diffs.push(format!("channel_message_counts {stated:?} (counted {counts:?})"));
            }
            let n = |x: usize| x as u64;
            for (what, stated, counted) in [
                ("schema_count", st.schema_count as u64, n(self.schemas.len())),
                ("channel_count", st.channel_count as u64, n(self.channels.len())),
                (
                    "attachment_count",
                    st.attachment_count as u64,
                    n(self.attachments.len()),
                ),
                ("metadata_count", st.metadata_count as u64, n(self.metadata.len())),
                ("chunk_count", st.chunk_count as u64, n(self.chunks.len())),
            ] {
                if stated != counted {
                    diffs.push(format!("{what} {stated} (counted {counted})"));
                }
            }
            if !diffs.is_empty() {
                self.error(
                    pos,
                    format!("Statistics disagree with the file: {}", diffs.join("; ")),
                );
            }
        }
        let _ = data;
    }
}

/// Examines the MCAP file at `path`. Err only when it cannot be read at all (missing, a folder,
/// unreadable); everything wrong inside it is a finding.
pub fn doctor(path: &Path) -> Result<Diagnosis> {
    doctor_with(path, DoctorOptions::default())
}

pub fn doctor_with(path: &Path, opts: DoctorOptions) -> Result<Diagnosis> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    if file.metadata().map_err(|e| Error::io(path, e))?.is_dir() {
        return Err(Error::invalid(path, "is a folder: expected an MCAP file"));
    }
    // SAFETY: read-only map of a file vpd does not write.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
    let data: &[u8] = &map;
    let len = data.len();
    let mut d = Doctor {
        strict: opts.strict_message_order,
        ..Default::default()
    };
    let mut dataend = false;
    let mut footer = false;
    if len < 8 || &data[..8] != mcap::MAGIC {
        d.error(
            0,
            "expected the MCAP magic bytes \\x89MCAP0\\r\\n at offset 0".into(),
        );
    }
    let mut pos = 8.min(len);
    let mut first = true;
    let mut last_op = 0u8;
    let mut summary_start = None::<usize>;
    while pos < len {
        if footer {
            if &data[pos..] != mcap::MAGIC {
                d.error(
                    pos,
                    format!(
                        "expected the closing magic bytes after the Footer, found {} bytes",
                        len - pos
                    ),
                );
            }
            break;
        }
        let (opcode, body) = match scan::head(data, pos, len) {
            Head::Record { opcode, body } => (opcode, body),
            Head::Short { left } => {
                d.error(
                    pos,
                    format!("the file ends inside a record header ({left} bytes left, 9 needed): truncated"),
                );
                break;
            }
            Head::Cut {
                opcode,
                declared,
                available,
            } => {
                d.error(pos, format!("{} record (opcode 0x{opcode:02x}) declares {declared} bytes but only {available} remain: truncated or a damaged length", scan::op_name(opcode)));
                if opcode == op::CHUNK {
                    d.chunk(pos, &data[pos..]);
                }
                break;
            }
        };
        if !scan::known_opcode(opcode) {
            d.error(
                pos,
                format!(
                    "opcode 0x{opcode:02x} is not one MCAP defines: the records are misaligned from here"
                ),
            );
            break;
        }
        if first && opcode != op::HEADER {
            d.error(
                pos,
                format!(
                    "the first record is a {}, expected a Header",
                    scan::op_name(opcode)
                ),
            );
        }
        first = false;
        last_op = opcode;
        let b = &data[body.clone()];
        let rlen = body.end - pos;
        if d.in_summary && opcode != op::FOOTER {
            let g = d.summary_groups.entry(opcode).or_insert((pos as u64, 0));
            g.1 = (pos + rlen) as u64 - g.0;
            summary_start.get_or_insert(pos);
        }
        if opcode == op::CHUNK {
            if d.in_summary {
                d.error(pos, "Chunk record in the summary section".into());
            }
            d.chunk(pos, &data[pos..body.end]);
            pos = body.end;
            continue;
        }
        if opcode >= 0x80 {
            pos = body.end;
            continue;
        }
        if opcode != op::MESSAGE_INDEX {
            d.close_chunk();
        }
        let rec = match crate::bounds::check_record_body(opcode, b)
            .and_then(|()| mcap::parse_record(opcode, b).map_err(|e| e.to_string()))
        {
            Ok(r) => r,
            Err(e) => {
                d.error(
                    pos,
                    format!("{} record does not parse: {e}", scan::op_name(opcode)),
                );
                pos = body.end;
                continue;
            }
        };
        match rec {
            Record::Header(h) => {
                if pos != 8 {
                    d.error(pos, "a second Header record".into());
                }
                if h.library.is_empty() {
                    d.warn(
                        pos,
                        "Header.library is empty: set it to the software that wrote the file".into(),
                    );
                }
                if !h.profile.is_empty() && h.profile != "ros1" && h.profile != "ros2" {
                    d.warn(
                        pos,
                        format!("Header.profile {:?} is not a well-known profile", h.profile),
                    );
                }
            }
            Record::Footer(f) => {
                footer = true;
                if !dataend {
                    d.error(pos, "Footer without a DataEnd record before it".into());
                }
                let fs = f.summary_start as usize;
                match summary_start {
                    Some(s) if fs != s => d.error(
                        pos,
                        format!("Footer.summary_start is {fs}, the summary section starts at {s}"),
                    ),
                    None if fs != 0 => d.error(
                        pos,
                        format!("Footer.summary_start is {fs}, but there is no summary section"),
                    ),
                    _ => {}
                }
                if f.summary_crc != 0 && fs != 0 && fs < pos {
                    let crc = crc32fast::hash(&data[fs..pos + 9 + 16]);
                    if crc != f.summary_crc {
                        d.error(
                            pos,
                            format!(
                                "summary section CRC is {crc:08x}, the Footer says {:08x}",
                                f.summary_crc
                            ),
                        );
                    }
                }
                let sos = f.summary_offset_start as usize;
                if sos != 0 {
                    match d.summary_groups.get(&op::SUMMARY_OFFSET) {
                        Some((s, _)) if *s as usize == sos => {}
                        _ => d.error(
                            pos,
                            format!(
                                "Footer.summary_offset_start is {sos}, where no SummaryOffset record starts"
                            ),
                        ),
                    }
                }
            }
            Record::Schema { header, data: sd } => {
                d.schema(pos, header.id, header.name, header.encoding, &sd)
            }
            Record::Channel(c) => d.channel(pos, c),
            Record::Message { header, .. } => d.message(pos, &header, false),
            Record::MessageIndex(mi) => {
                d.message_index(pos, rlen, mi);
                if d.messages_outside_chunks {
                    d.warn(
                        pos,
                        "the file has message records outside chunks, which indexed readers miss".into(),
                    );
                }
            }
            Record::ChunkIndex(ci) => {
                if d.chunk_indexes.contains_key(&ci.chunk_start_offset) {
                    d.error(
                        pos,
                        format!(
                            "a second ChunkIndex for the Chunk at offset {}",
                            ci.chunk_start_offset
                        ),
                    );
                }
                d.chunk_indexes.insert(ci.chunk_start_offset, (pos as u64, ci));
            }
            Record::Attachment {
                header,
                crc,
                data: ad,
            } => {
                // The CRC covers the fields before it (a record may carry padding after).
                let crc_at = 16 + 4 + header.name.len() + 4 + header.media_type.len() + 8 + ad.len();
                if crc != 0 && crc_at <= b.len() {
                    let c = crc32fast::hash(&b[..crc_at]);
                    if c != crc {
                        d.error(
                            pos,
                            format!(
                                "Attachment {:?}: CRC is {c:08x}, the record says {crc:08x}",
                                header.name
                            ),
                        );
                    }
                }
                d.attachments.insert(pos as u64, (rlen as u64, header.name));
            }
            Record::AttachmentIndex(ai) => d.attachment_indexes.push((pos as u64, ai)),
            Record::Metadata(m) => {
                d.metadata.insert(pos as u64, (rlen as u64, m.name));
            }
            Record::MetadataIndex(mi) => d.metadata_indexes.push((pos as u64, mi)),
            Record::Statistics(st) => {
                if d.statistics.is_some() {
                    d.error(pos, "a second Statistics record".into());
                }
                d.statistics = Some((pos as u64, st));
            }
            Record::SummaryOffset(so) => {
                match d.summary_groups.get(&so.group_opcode) {
                    Some((s, l)) if *s == so.group_start && *l == so.group_length => {}
                    other => {
                        let m = format!(
                            "SummaryOffset for opcode 0x{:02x} says {} bytes at offset {}; the summary holds {}",
                            so.group_opcode,
                            so.group_length,
                            so.group_start,
                            other.map(|(s, l)| format!("{l} bytes at offset {s}")).unwrap_or_else(|| "none".into())
                        );
                        d.error(pos, m)
                    }
                }
            }
            Record::DataEnd(de) => {
                dataend = true;
                if de.data_section_crc != 0 {
                    let crc = crc32fast::hash(&data[..pos]);
                    if crc != de.data_section_crc {
                        d.error(
                            pos,
                            format!(
                                "data section CRC is {crc:08x}, the DataEnd record says {:08x}",
                                de.data_section_crc
                            ),
                        );
                    }
                }
                d.in_summary = true;
            }
            _ => {}
        }
        pos = body.end;
    }
    if footer && pos >= len {
        d.error(
            len,
            "the file ends after the Footer without the closing magic bytes: truncated".into(),
        );
    }
    if !dataend {
        d.error(
            None,
            format!(
                "the file has no DataEnd record (the last record is a {})",
                scan::op_name(last_op)
            ),
        );
    }
    if !footer {
        d.error(
            None,
            format!(
                "the file has no Footer record (the last record is a {}): not closed, or truncated",
                scan::op_name(last_op)
            ),
        );
    }
    d.finish(data);
    Ok(Diagnosis {
        path: path.to_path_buf(),
        file_bytes: len as u64,
        messages: d.message_count,
        chunks: d.chunks.len() as u64,
        errors: d.errors,
        warnings: d.warnings,
    })
}
