//! Record-level walking of MCAP bytes that may be damaged, shared by [`crate::recover`] and
//! [`crate::doctor`]: the record header at an offset (checked against what the file holds), a
//! Chunk record's header read from however much of it there is, and the records inside a chunk
//! streamed one by one, so that a chunk cut by a truncation or broken part way still yields every
//! record before the damage.

use crate::MAX_RECORD_BYTES;
use mcap::records::{op, ChunkHeader};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// What lies at an offset of the file.
pub(crate) enum Head {
    /// A whole record: its opcode and the byte range of its body.
    Record {
        opcode: u8,
        body: std::ops::Range<usize>,
    },
    /// Fewer than the 9 bytes of a record header remain.
    Short { left: usize },
    /// A record header whose length runs past the end.
    Cut {
        opcode: u8,
        declared: u64,
        available: usize,
    },
}

/// The record header at `pos`, with `end` the end of the readable bytes.
pub(crate) fn head(data: &[u8], pos: usize, end: usize) -> Head {
    let end = end.min(data.len());
    if pos >= end || end - pos < 9 {
        return Head::Short {
            left: end.saturating_sub(pos),
        };
    }
    let opcode = data[pos];
    let declared = u64::from_le_bytes(data[pos + 1..pos + 9].try_into().unwrap());
    let available = end - pos - 9;
    if declared > available as u64 {
        return Head::Cut {
            opcode,
            declared,
            available,
        };
    }
    Head::Record {
        opcode,
        body: pos + 9..pos + 9 + declared as usize,
    }
}

/// Whether `opcode` is one the specification defines (0x01..=0x0f) or a private one (0x80..).
/// Where a closed file's summary section lies, from its Footer (the record before the closing
/// magic): Some(Ok((summary_start, footer offset))), Some(Err) when the Footer puts it outside the
/// file's records, None without a Footer there or with no summary section.
pub(crate) fn summary_section(data: &[u8]) -> Option<Result<(usize, usize), String>> {
    const FOOTER: usize = 9 + 20 + 8;
    if data.len() < 8 + FOOTER || !data.ends_with(mcap::MAGIC) {
        return None;
    }
    let footer = data.len() - FOOTER;
    if data[footer] != op::FOOTER {
        return None;
    }
    let start = u64::from_le_bytes(data[footer + 9..footer + 17].try_into().unwrap());
    if start == 0 {
        return None;
    }
    if start < 8 || start > footer as u64 {
        return Some(Err(format!(
            "the Footer puts the summary section at offset {start}, outside the file's records (8..{footer})"
        )));
    }
    Some(Ok((start as usize, footer)))
}

pub(crate) fn known_opcode(opcode: u8) -> bool {
    (op::HEADER..=op::DATA_END).contains(&opcode) || opcode >= 0x80
}

/// The name of a record opcode, for messages.
pub(crate) fn op_name(opcode: u8) -> &'static str {
    match opcode {
        op::HEADER => "Header",
        op::FOOTER => "Footer",
        op::SCHEMA => "Schema",
        op::CHANNEL => "Channel",
        op::MESSAGE => "Message",
        op::CHUNK => "Chunk",
        op::MESSAGE_INDEX => "MessageIndex",
        op::CHUNK_INDEX => "ChunkIndex",
        op::ATTACHMENT => "Attachment",
        op::ATTACHMENT_INDEX => "AttachmentIndex",
        op::STATISTICS => "Statistics",
        op::METADATA => "Metadata",
        op::METADATA_INDEX => "MetadataIndex",
        op::SUMMARY_OFFSET => "SummaryOffset",
        op::DATA_END => "DataEnd",
        o if o >= 0x80 => "private",
        _ => "unknown",
    }
}

/// The header of a Chunk record from the first bytes of its body (all of it, or what a
/// truncation left), and the length of that header. None when even the header is incomplete.
pub(crate) fn chunk_header(body: &[u8]) -> Option<(ChunkHeader, usize)> {
    let u64_at = |at: usize| -> Option<u64> {
        body.get(at..at + 8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
    };
    let message_start_time = u64_at(0)?;
    let message_end_time = u64_at(8)?;
    let uncompressed_size = u64_at(16)?;
    let uncompressed_crc = u32::from_le_bytes(body.get(24..28)?.try_into().unwrap());
    let n = u32::from_le_bytes(body.get(28..32)?.try_into().unwrap()) as usize;
    let compression = std::str::from_utf8(body.get(32..32usize.checked_add(n)?)?)
        .ok()?
        .to_string();
    let compressed_size = u64_at(32 + n)?;
    Some((
        ChunkHeader {
            message_start_time,
            message_end_time,
            uncompressed_size,
            uncompressed_crc,
            compression,
            compressed_size,
        },
        40 + n,
    ))
}

/// How streaming a chunk ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum ChunkEnd {
    /// Every record was read (and the CRC matched, when checked).
    Complete,
    /// The bytes ran out before the chunk's end (a truncated file).
    Cut,
    /// The records were all read but the CRC of the uncompressed data differs.
    BadCrc(String),
    /// Decompression or record framing failed part way.
    Failed(String),
}

/// Streams the records inside one Chunk record. `record` is the record from its opcode on, whole
/// or cut short; `header` its parsed header. `f` gets each inner record's offset in the
/// uncompressed data, opcode and body, and may stop the stream by returning false. Returns how
/// many records were passed to `f` and how the chunk ended. Decompression is bounded by the
/// chunk's declared uncompressed size, which must not exceed [`MAX_RECORD_BYTES`].
pub(crate) fn chunk_records(
    record: &[u8],
    header: &ChunkHeader,
    validate_crc: bool,
    mut f: impl FnMut(u64, u8, &[u8]) -> bool,
) -> (u64, ChunkEnd) {
    if header.uncompressed_size > MAX_RECORD_BYTES as u64 {
        return (
            0,
            ChunkEnd::Failed(format!(
                "declares {} uncompressed bytes, expected at most {MAX_RECORD_BYTES}",
                header.uncompressed_size
            )),
        );
    }
    let declared = record
        .get(1..9)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
        .unwrap_or(0);
    let limit = (header.uncompressed_size as usize)
        .max(declared.min(MAX_RECORD_BYTES as u64) as usize)
        .max(record.len())
        .max(64);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_validate_chunk_crcs(validate_crc && header.uncompressed_crc != 0)
            .with_record_length_limit(limit),
    );
    let mut rest = record;
    let mut at = 0u64;
    let mut n = 0u64;
    while let Some(ev) = reader.next_event() {
        match ev {
            Err(mcap::McapError::BadChunkCrc { saved, calculated }) => {
                return (
                    n,
                    ChunkEnd::BadCrc(format!(
                        "CRC of the uncompressed data is {calculated:08x}, the chunk says {saved:08x}"
                    )),
                )
            }
            Err(mcap::McapError::UnexpectedEof) => return (n, ChunkEnd::Cut),
            Err(e) => return (n, ChunkEnd::Failed(e.to_string())),
            Ok(LinearReadEvent::ReadRequest(need)) => {
                if rest.is_empty() {
                    // End of the bytes: the reader says whether it was inside the chunk.
                    reader.notify_read(0);
                    continue;
                }
                let k = need.min(rest.len());
                reader.insert(k).copy_from_slice(&rest[..k]);
                reader.notify_read(k);
                rest = &rest[k..];
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                if opcode == op::CHUNK {
                    // The outer record itself, when emitted: not expected with emit_chunks off.
                    continue;
                }
                n += 1;
                let off = at;
                at += 9 + data.len() as u64;
                if !f(off, opcode, data) {
                    return (n, ChunkEnd::Complete);
                }
            }
        }
    }
    (n, ChunkEnd::Complete)
}
