//! Chunk by chunk reads of an indexed log, for callers that decode chunks in parallel (vpd-table's
//! `vpd export` and the Python package's `vpd.read`). [`LogReader::chunks`] picks the chunks a
//! filter needs from the chunk indexes — a chunk whose message indexes name none of the wanted
//! channels, or that holds nothing in the time range, is never decompressed — and
//! [`LogReader::read_chunk`] decompresses one into a caller-owned buffer (reused: nothing zeroed,
//! no fresh pages per chunk), checks its CRC and hands over its messages of the filter in file
//! order. Chunks may overlap in log time (those of `vpd synth` do: its topics reach the writer a
//! little apart), so file order is not log-time order across topics; within one topic it usually
//! is, and a caller that needs log-time order checks that per topic and otherwise reads through
//! [`LogReader::visit`], which merges the chunks.
use crate::reader::{LogReader, MessageRef, ReadFilter};
use crate::{Error, Result, MAX_RECORD_BYTES};
use mcap::records::ChunkIndex;
use std::collections::HashSet;
use std::ops::ControlFlow;

/// The chunks of a read, in file order, and the channels it wants.
pub struct ChunkPlan<'a> {
    pub chunks: Vec<&'a ChunkIndex>,
    channels: HashSet<u16>,
    start: Option<u64>,
    end: Option<u64>,
}

/// A reader's reusable buffers (one per thread).
#[derive(Default)]
pub struct ChunkScratch {
    buf: Vec<u8>,
    zstd: Option<zstd::bulk::Decompressor<'static>>,
}

/// Message record header: channel id, sequence, log time, publish time.
const MESSAGE_HEADER: usize = 2 + 4 + 8 + 8;
const OP_MESSAGE: u8 = 0x05;

impl LogReader {
    /// The chunks that may hold messages of `filter`, in file order, when the log is indexed and
    /// they are uncompressed or zstd (lz4 goes through `visit`). None otherwise.
    pub fn chunks(&self, filter: &ReadFilter) -> Option<ChunkPlan<'_>> {
        if !self.is_indexed() {
            return None;
        }
        let summary = self.summary()?;
        let channels: HashSet<u16> = summary
            .channels
            .values()
            .filter(|c| filter.topics.is_empty() || filter.topics.contains(&c.topic))
            .map(|c| c.id)
            .collect();
        let mut chunks: Vec<&ChunkIndex> = summary
            .chunk_indexes
            .iter()
            // A chunk without message indexes may hold any channel.
            .filter(|ci| {
                ci.message_index_offsets.is_empty()
                    || ci.message_index_offsets.keys().any(|id| channels.contains(id))
            })
            .filter(|ci| filter.start.is_none_or(|s| ci.message_end_time >= s))
            .filter(|ci| filter.end.is_none_or(|e| ci.message_start_time < e))
            .collect();
        if chunks
            .iter()
            .any(|ci| !(ci.compression.is_empty() || ci.compression == "zstd"))
        {
            return None;
        }
        chunks.sort_by_key(|ci| ci.chunk_start_offset);
        Some(ChunkPlan {
            chunks,
            channels,
            start: filter.start,
            end: filter.end,
        })
    }

    /// Decompresses the chunk `ci` of `plan` into `scratch` (its CRC checked, as every indexed read
    /// does) and calls `f` with each of its messages of the plan's filter, in file order. Stops at
    /// the first `Break`.
    pub fn read_chunk<B>(
        &self,
        plan: &ChunkPlan<'_>,
        ci: &ChunkIndex,
        scratch: &mut ChunkScratch,
        mut f: impl FnMut(MessageRef<'_>) -> ControlFlow<B>,
    ) -> Result<ControlFlow<B>> {
        let path = self.path();
        let file = self.bytes();
        let at = ci.chunk_start_offset;
        let bad = |what: String| Error::invalid(path, format!("chunk at offset {at}: {what}"));
        let start = ci
            .compressed_data_offset()
            .ok()
            .and_then(|s| usize::try_from(s).ok())
            .ok_or_else(|| bad("its data offset overflows".into()))?;
        let src = usize::try_from(ci.compressed_size)
            .ok()
            .and_then(|n| start.checked_add(n))
            .and_then(|end| file.get(start..end))
            .ok_or_else(|| {
                bad(format!(
                    "its {} compressed bytes at offset {start} run past the end of the file ({} bytes)",
                    ci.compressed_size,
                    file.len()
                ))
            })?;
        let size = usize::try_from(ci.uncompressed_size)
            .ok()
            .filter(|&n| n <= MAX_RECORD_BYTES)
            .ok_or_else(|| {
                bad(format!(
                    "it declares {} uncompressed bytes, more than the {MAX_RECORD_BYTES} any vpd reader accepts",
                    ci.uncompressed_size
                ))
            })?;
        // The chunk record: opcode, length, message start and end time, uncompressed size, CRC.
        let want = usize::try_from(at)
            .ok()
            .and_then(|a| a.checked_add(33))
            .and_then(|a| file.get(a..a.checked_add(4)?))
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")))
            .ok_or_else(|| bad("its record is cut short".into()))?;
        let ChunkScratch { buf, zstd } = scratch;
        let data: &[u8] = if ci.compression.is_empty() {
            src
        } else {
            buf.clear();
            buf.reserve(size);
            let d = match zstd {
                Some(d) => d,
                None => zstd.insert(
                    zstd::bulk::Decompressor::new().map_err(|e| bad(format!("zstd decompressor: {e}")))?,
                ),
            };
            // Into the buffer's spare capacity: nothing is zeroed first.
            d.decompress_to_buffer(src, buf)
                .map_err(|e| bad(format!("zstd: {e}")))?;
            if buf.len() != size {
                return Err(bad(format!(
                    "decompressed to {} bytes, the chunk index declares {size}",
                    buf.len()
                )));
            }
            buf
        };
        if want != 0 {
            let got = crc32fast::hash(data);
            if got != want {
                return Err(bad(format!(
                    "its {size} decompressed bytes have CRC {got:#010x}, the chunk records {want:#010x} (the file is damaged)"
                )));
            }
        }
        let channels = &self.summary().expect("an indexed log has a summary").channels;
        let mut p = 0usize;
        while p < data.len() {
            let op = data[p];
            let len = data
                .get(p + 1..p + 9)
                .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
                .ok_or_else(|| bad(format!("record at {p} of its data is cut short")))?;
            let body = p + 9;
            let end = usize::try_from(len)
                .ok()
                .filter(|&l| l <= MAX_RECORD_BYTES)
                .and_then(|l| body.checked_add(l))
                .filter(|&e| e <= data.len())
                .ok_or_else(|| {
                    bad(format!(
                        "record at {p} of its data (opcode {op:#04x}) declares {len} bytes, past the chunk's end ({} bytes)",
                        data.len()
                    ))
                })?;
            p = end;
            if op != OP_MESSAGE {
                continue;
            }
            let r = &data[body..end];
            if r.len() < MESSAGE_HEADER {
                return Err(bad(format!(
                    "message record at {} of its data has {} bytes, expected at least {MESSAGE_HEADER}",
                    body - 9,
                    r.len()
                )));
            }
            let id = u16::from_le_bytes([r[0], r[1]]);
            let t = u64::from_le_bytes(r[6..14].try_into().expect("8 bytes"));
            if !plan.channels.contains(&id)
                || plan.start.is_some_and(|s| t < s)
                || plan.end.is_some_and(|e| t >= e)
            {
                continue;
            }
            let channel = channels
                .get(&id)
                .ok_or_else(|| Error::invalid(path, format!("message references unknown channel {id}")))?;
            let m = MessageRef {
                channel,
                sequence: u32::from_le_bytes(r[2..6].try_into().expect("4 bytes")),
                log_time: t,
                publish_time: u64::from_le_bytes(r[14..22].try_into().expect("8 bytes")),
                data: &r[MESSAGE_HEADER..],
            };
            if let ControlFlow::Break(b) = f(m) {
                return Ok(ControlFlow::Break(b));
            }
        }
        Ok(ControlFlow::Continue(()))
    }
}
