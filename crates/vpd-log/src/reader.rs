use crate::{Error, Result, MAX_RECORD_BYTES};
use mcap::sans_io::indexed_reader::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use mcap::{Channel, Summary};
use memmap2::Mmap;
use std::collections::BTreeSet;
use std::fs::File;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use vpd_msgs::Schema;

/// Which messages to read: topics (all when empty) and a log-time range `[start, end)` in ns.
#[derive(Debug, Clone, Default)]
pub struct ReadFilter {
    pub topics: Vec<String>,
    pub start: Option<u64>,
    pub end: Option<u64>,
}

impl ReadFilter {
    pub fn topic(t: &str) -> Self {
        ReadFilter {
            topics: vec![t.to_string()],
            ..Default::default()
        }
    }
    pub fn topics<I: IntoIterator<Item = S>, S: Into<String>>(ts: I) -> Self {
        ReadFilter {
            topics: ts.into_iter().map(Into::into).collect(),
            ..Default::default()
        }
    }
    pub fn between(mut self, start: Option<u64>, end: Option<u64>) -> Self {
        self.start = start;
        self.end = end;
        self
    }
    fn accepts(&self, topic: &str, log_time: u64) -> bool {
        (self.topics.is_empty() || self.topics.iter().any(|t| t == topic))
            && self.start.is_none_or(|s| log_time >= s)
            && self.end.is_none_or(|e| log_time < e)
    }
}

/// One message read from a log, with its channel.
#[derive(Debug, Clone)]
pub struct Message {
    pub channel: Arc<Channel<'static>>,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
}

impl Message {
    pub fn topic(&self) -> &str {
        &self.channel.topic
    }
    /// Name of the channel's schema (`""` when it has none).
    pub fn schema_name(&self) -> &str {
        self.channel
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .unwrap_or("")
    }
}

/// Reads an MCAP file (any writer's) through its indexes: by topic and time range, in log-time
/// order, decompressing one chunk at a time. Files without a summary are read by a linear scan,
/// with a warning.
pub struct LogReader {
    path: PathBuf,
    mmap: Mmap,
    summary: Option<Summary>,
    indexed: bool,
}

impl LogReader {
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = File::open(&path).map_err(|e| Error::io(&path, e))?;
        // SAFETY: the map is read-only; vpd never writes a log it is reading (outputs go to a
        // temporary file and are renamed), so the mapping sees a stable file.
        let mmap = unsafe { Mmap::map(&file) }.map_err(|e| Error::io(&path, e))?;
        if mmap.len() < 8 || &mmap[..8] != mcap::MAGIC {
            return Err(Error::invalid(&path, "not an MCAP file (bad magic at offset 0)"));
        }
        let summary = match check_summary_section(&path, &mmap)
            .map_err(McapOrBounds::Bounds)
            .and_then(|()| Summary::read(&mmap).map_err(McapOrBounds::Mcap))
        {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!("{}: summary unreadable ({e}); reading linearly", path.display());
                None
            }
        };
        // The indexes are usable when every channel they mention has its Channel record in the
        // summary (some writers leave channels only inside the chunks).
        let indexed = match &summary {
            None => {
                tracing::warn!(
                    "{}: no summary section; falling back to a linear scan",
                    path.display()
                );
                false
            }
            Some(s) if s.chunk_indexes.is_empty() => false,
            Some(s) => {
                let in_chunks = s.chunk_indexes.iter().all(|ci| {
                    ci.message_index_offsets
                        .keys()
                        .all(|id| s.channels.contains_key(id))
                });
                let in_stats = s.stats.as_ref().is_none_or(|st| {
                    st.channel_message_counts
                        .keys()
                        .all(|id| s.channels.contains_key(id))
                });
                let complete = !s.channels.is_empty() && in_chunks && in_stats;
                if !complete {
                    tracing::warn!("{}: summary lacks Channel records for indexed messages; falling back to a linear scan", path.display());
                }
                let bad = s
                    .chunk_indexes
                    .iter()
                    .find_map(|ci| chunk_index_problem(ci, mmap.len() as u64));
                if let Some(why) = &bad {
                    tracing::warn!(
                        "{}: {why}; ignoring the indexes and falling back to a linear scan",
                        path.display()
                    );
                }
                complete && bad.is_none()
            }
        };
        Ok(LogReader {
            path,
            mmap,
            summary,
            indexed,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The raw bytes of the file.
    pub fn bytes(&self) -> &[u8] {
        &self.mmap
    }

    pub fn summary(&self) -> Option<&Summary> {
        self.summary.as_ref()
    }

    /// Whether reads go through the chunk indexes (false: linear scan).
    pub fn is_indexed(&self) -> bool {
        self.indexed
    }

    /// Topic names with their schema names, from the summary or a scan.
    pub fn topics(&self) -> Result<Vec<(String, String)>> {
        let set: BTreeSet<(String, String)> = match &self.summary {
            Some(s) => s
                .channels
                .values()
                .map(|c| {
                    (
                        c.topic.clone(),
                        c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
                    )
                })
                .collect(),
            None => {
                let mut set = BTreeSet::new();
                self.for_each(&ReadFilter::default(), |m| {
                    set.insert((m.topic().to_string(), m.schema_name().to_string()));
                    Ok(())
                })?;
                set
            }
        };
        Ok(set.into_iter().collect())
    }

    /// Number of messages on `topic` (from the statistics when present).
    pub fn count(&self, topic: &str) -> Result<u64> {
        if let Some(s) = &self.summary {
            if let Some(stats) = &s.stats {
                return Ok(s
                    .channels
                    .values()
                    .filter(|c| c.topic == topic)
                    .map(|c| stats.channel_message_counts.get(&c.id).copied().unwrap_or(0))
                    .sum());
            }
        }
        let mut n = 0;
        self.for_each(&ReadFilter::topic(topic), |_| {
            n += 1;
            Ok(())
        })?;
        Ok(n)
    }

    /// Calls `f` for every message matching `filter`, in log-time order for indexed files (file
    /// order for linear scans). Stops at the first error, from the file or from `f`.
    pub fn for_each<F>(&self, filter: &ReadFilter, mut f: F) -> Result<()>
    where
        F: FnMut(MessageRef<'_>) -> Result<()>,
    {
        match self.visit(filter, |m| match f(m) {
            Ok(()) => ControlFlow::Continue(()),
            Err(e) => ControlFlow::Break(e),
        })? {
            ControlFlow::Continue(()) => Ok(()),
            ControlFlow::Break(e) => Err(e),
        }
    }

    /// Like [`LogReader::for_each`], but `f` decides whether to go on: the read stops at the first
    /// `Break(b)` and returns it (`Continue` when every message was seen). The file's own errors
    /// are the `Err`; a caller's reason to stop (its own error, a closed channel) is a value, of
    /// the caller's type.
    pub fn visit<B, F>(&self, filter: &ReadFilter, mut f: F) -> Result<ControlFlow<B>>
    where
        F: FnMut(MessageRef<'_>) -> ControlFlow<B>,
    {
        match &self.summary {
            Some(summary) if self.is_indexed() => {
                // The mcap crate's reader takes an include list that names no channel as "every
                // channel": a topic the log lacks would read the whole log.
                if !filter.topics.is_empty()
                    && !summary
                        .channels
                        .values()
                        .any(|c| filter.topics.contains(&c.topic))
                {
                    return Ok(ControlFlow::Continue(()));
                }
                let mut opts = IndexedReaderOptions::new().with_record_length_limit(MAX_RECORD_BYTES);
                if !filter.topics.is_empty() {
                    opts = opts.include_topics(filter.topics.clone());
                }
                if let Some(s) = filter.start {
                    opts = opts.starting_at(s);
                }
                if let Some(e) = filter.end {
                    opts = opts.ending_before(e);
                }
                let mut reader =
                    IndexedReader::new_with_options(summary, opts).map_err(|e| Error::mcap(&self.path, e))?;
                // Each chunk's CRC is checked as it is decompressed (crc.rs), as `vpd info` does.
                let crc = crate::crc::ChunkCrc::default();
                crc.register(&mut reader)
                    .map_err(|e| Error::mcap(&self.path, e))?;
                let by_offset: std::collections::HashMap<u64, &mcap::records::ChunkIndex> = summary
                    .chunk_indexes
                    .iter()
                    .filter_map(|ci| Some((ci.compressed_data_offset().ok()?, ci)))
                    .collect();
                while let Some(ev) = reader.next_event() {
                    match ev.map_err(|e| Error::mcap(&self.path, e))? {
                        IndexedReadEvent::ReadChunkRequest { offset, length } => {
                            let start = offset as usize;
                            let end = start.checked_add(length).filter(|&e| e <= self.mmap.len()).ok_or_else(|| {
                                Error::invalid(&self.path, format!("chunk at offset {offset} runs past the end of the file ({} bytes)", self.mmap.len()))
                            })?;
                            let chunk = by_offset.get(&offset).and_then(|ci| self.chunk_crc(ci));
                            let data = &self.mmap[start..end];
                            if let Some((at, want, len, false)) = chunk {
                                if want != 0 && crc32fast::hash(data) != want {
                                    return Err(self.crc_error(at, len, crc32fast::hash(data), want));
                                }
                            }
                            // (0, 0): no recorded CRC to compare with.
                            crc.expect(chunk.map_or(0, |c| c.1), chunk.map_or(0, |c| c.2));
                            reader.insert_chunk_record_data(offset, data).map_err(|e| {
                                match (crc.mismatch(), chunk) {
                                    (Some(got), Some((at, want, len, _))) => {
                                        self.crc_error(at, len, got, want)
                                    }
                                    _ => Error::mcap(&self.path, e),
                                }
                            })?;
                        }
                        IndexedReadEvent::Message { header, data } => {
                            let channel = summary.channels.get(&header.channel_id).ok_or_else(|| {
                                Error::invalid(
                                    &self.path,
                                    format!("message references unknown channel {}", header.channel_id),
                                )
                            })?;
                            if let ControlFlow::Break(b) = f(MessageRef {
                                channel,
                                sequence: header.sequence,
                                log_time: header.log_time,
                                publish_time: header.publish_time,
                                data,
                            }) {
                                return Ok(ControlFlow::Break(b));
                            }
                        }
                    }
                }
                Ok(ControlFlow::Continue(()))
            }
            _ => {
                // The mcap crate trusts the string lengths inside records: checked first.
                let len = self.mmap.len();
                let end = if self.mmap.ends_with(mcap::MAGIC) {
                    len - 8
                } else {
                    len
                };
                crate::bounds::check_records(&self.mmap, 8, end.max(8))
                    .map_err(|e| Error::invalid(&self.path, e))?;
                // Inside the chunks too (each is decompressed once more, bounded by its declared
                // size; linear scans are the fallback for files without usable indexes).
                crate::info::check_chunks(&self.path, &self.mmap, 8, end.max(8))?;
                let stream = mcap::MessageStream::new(&self.mmap).map_err(|e| Error::mcap(&self.path, e))?;
                for m in stream {
                    let m = m.map_err(|e| Error::mcap(&self.path, e))?;
                    if !filter.accepts(&m.channel.topic, m.log_time) {
                        continue;
                    }
                    let channel = to_static(&m.channel);
                    if let ControlFlow::Break(b) = f(MessageRef {
                        channel: &channel,
                        sequence: m.sequence,
                        log_time: m.log_time,
                        publish_time: m.publish_time,
                        data: &m.data,
                    }) {
                        return Ok(ControlFlow::Break(b));
                    }
                }
                Ok(ControlFlow::Continue(()))
            }
        }
    }

    /// For the chunk of `ci`: its record's offset, its recorded CRC of the uncompressed data (0: none), the uncompressed size and whether it is
    /// compressed.
    fn chunk_crc(&self, ci: &mcap::records::ChunkIndex) -> Option<(u64, u32, u64, bool)> {
        // Chunk record: opcode, length, message start and end time, uncompressed size, CRC.
        let at = usize::try_from(ci.chunk_start_offset).ok()?.checked_add(33)?;
        let crc = u32::from_le_bytes(self.mmap.get(at..at.checked_add(4)?)?.try_into().ok()?);
        Some((
            ci.chunk_start_offset,
            crc,
            ci.uncompressed_size,
            !ci.compression.is_empty(),
        ))
    }

    fn crc_error(&self, chunk_offset: u64, len: u64, got: u32, want: u32) -> Error {
        Error::invalid(
            &self.path,
            format!(
                "chunk at offset {chunk_offset}: its {len} decompressed bytes have CRC {got:#010x}, the chunk records {want:#010x} (the file is damaged)"
            ),
        )
    }

    /// Every message matching `filter`, copied out.
    pub fn messages(&self, filter: &ReadFilter) -> Result<Vec<Message>> {
        let mut out = Vec::new();
        self.for_each(filter, |m| {
            out.push(m.to_owned());
            Ok(())
        })?;
        Ok(out)
    }

    /// Every message of `topic`, decoded as `M`, with its log time. Fails, naming the topic and the
    /// message index, when the channel's schema is not `M` or a message does not decode.
    pub fn read<M: Schema>(&self, topic: &str, filter: &ReadFilter) -> Result<Vec<(u64, M)>> {
        let mut f = filter.clone();
        f.topics = vec![topic.to_string()];
        let mut out = Vec::new();
        self.for_each_decoded::<M, _>(&f, |t, m| {
            out.push((t, m));
            Ok(())
        })?;
        Ok(out)
    }

    /// Calls `f` with each message of the filter's topics decoded as `M`.
    pub fn for_each_decoded<M: Schema, F>(&self, filter: &ReadFilter, mut f: F) -> Result<()>
    where
        F: FnMut(u64, M) -> Result<()>,
    {
        let mut index = 0u64;
        self.for_each(filter, |m| {
            let name = m.schema_name();
            if name != M::NAME {
                return Err(Error::SchemaMismatch {
                    path: self.path.clone(),
                    topic: m.topic().to_string(),
                    found: name.to_string(),
                    expected: M::NAME.to_string(),
                });
            }
            let msg = M::decode(m.data).map_err(|source| Error::Decode {
                path: self.path.clone(),
                topic: m.topic().to_string(),
                schema: M::NAME.to_string(),
                index,
                log_time: m.log_time,
                source,
            })?;
            index += 1;
            f(m.log_time, msg)
        })
    }

    /// Metadata records by name (all entries of records with that name, merged).
    pub fn metadata(&self) -> Result<Vec<mcap::records::Metadata>> {
        let Some(s) = &self.summary else {
            return Ok(Vec::new());
        };
        s.metadata_indexes
            .iter()
            .map(|idx| {
                // Checked here: the mcap crate adds offset + length unchecked and slices.
                let len = self.mmap.len() as u64;
                if idx.offset.checked_add(idx.length).is_none_or(|end| end > len) {
                    return Err(Error::invalid(
                        &self.path,
                        format!(
                            "the metadata index for {:?} points at offset {} and {} bytes, past the end of the file ({len} bytes)",
                            idx.name, idx.offset, idx.length
                        ),
                    ));
                }
                let (at, end) = (idx.offset as usize, (idx.offset + idx.length) as usize);
                crate::bounds::check_records(&self.mmap, at, end)
                    .map_err(|e| Error::invalid(&self.path, format!("metadata {:?}: {e}", idx.name)))?;
                mcap::read::metadata(&self.mmap, idx).map_err(|e| Error::mcap(&self.path, e))
            })
            .collect()
    }
}

enum McapOrBounds {
    Mcap(mcap::McapError),
    Bounds(String),
}

impl std::fmt::Display for McapOrBounds {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            McapOrBounds::Mcap(e) => write!(f, "{e}"),
            McapOrBounds::Bounds(e) => write!(f, "{e}"),
        }
    }
}

/// Checks the record lengths and strings of the summary section (between the Footer's
/// summary_start and the Footer) before the mcap crate parses it, inside any Chunk there too: the
/// crate's summary reader opens chunks and parses their records (a Channel in a chunk that
/// summary_start pointed at, a string of it claiming 3.5 GB, made it allocate that; found by
/// fuzzing). Ok when there is no readable Footer (the crate reports that itself).
fn check_summary_section(path: &Path, data: &[u8]) -> std::result::Result<(), String> {
    match crate::scan::summary_section(data) {
        None => Ok(()),
        Some(Err(e)) => Err(e),
        Some(Ok((start, footer))) => {
            crate::bounds::check_records(data, start, footer)?;
            crate::info::check_chunks(path, data, start, footer).map_err(|e| e.to_string())
        }
    }
}

/// Why a chunk index cannot be trusted to size a read of a file of `file_len` bytes (None: it
/// can): its chunk must lie inside the file, its compressed data inside the chunk, its
/// uncompressed size under [`MAX_RECORD_BYTES`], and its message indexes inside the file.
fn chunk_index_problem(ci: &mcap::records::ChunkIndex, file_len: u64) -> Option<String> {
    let at = ci.chunk_start_offset;
    let end = at.checked_add(ci.chunk_length);
    if end.is_none_or(|e| e > file_len) {
        return Some(format!(
            "the chunk index for the chunk at offset {at} claims {} bytes, but only {} remain after that offset",
            ci.chunk_length,
            file_len.saturating_sub(at)
        ));
    }
    if ci.compressed_size > ci.chunk_length {
        return Some(format!(
            "the chunk index for the chunk at offset {at} claims {} compressed bytes, more than the chunk's {} bytes",
            ci.compressed_size, ci.chunk_length
        ));
    }
    if ci.uncompressed_size > MAX_RECORD_BYTES as u64 {
        return Some(format!(
            "the chunk index for the chunk at offset {at} claims {} uncompressed bytes, expected at most {MAX_RECORD_BYTES}",
            ci.uncompressed_size
        ));
    }
    let mi_end = ci
        .message_index_offsets
        .values()
        .copied()
        .max()
        .map(|o| o.checked_add(ci.message_index_length));
    if let Some(e) = mi_end {
        if e.is_none_or(|e| e > file_len) {
            return Some(format!(
                "the chunk index for the chunk at offset {at} points its message indexes ({} bytes) past the end of the file ({file_len} bytes)",
                ci.message_index_length
            ));
        }
    }
    None
}

/// A message borrowed from the reader's current chunk.
pub struct MessageRef<'a> {
    pub channel: &'a Arc<Channel<'static>>,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: &'a [u8],
}

impl MessageRef<'_> {
    pub fn topic(&self) -> &str {
        &self.channel.topic
    }
    pub fn schema_name(&self) -> &str {
        self.channel
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .unwrap_or("")
    }
    pub fn to_owned(&self) -> Message {
        Message {
            channel: self.channel.clone(),
            sequence: self.sequence,
            log_time: self.log_time,
            publish_time: self.publish_time,
            data: self.data.to_vec(),
        }
    }
}

fn to_static(c: &Arc<Channel<'_>>) -> Arc<Channel<'static>> {
    Arc::new(Channel {
        id: c.id,
        topic: c.topic.clone(),
        schema: c.schema.as_ref().map(|s| {
            Arc::new(mcap::Schema {
                id: s.id,
                name: s.name.clone(),
                encoding: s.encoding.clone(),
                data: std::borrow::Cow::Owned(s.data.to_vec()),
            })
        }),
        message_encoding: c.message_encoding.clone(),
        metadata: c.metadata.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fuzz find of 2026-12-24 (libFuzzer: malloc(3525022465)): the Footer's summary_start
    /// points at the data section's Chunk, whose Channel claims a 3.5 GB message encoding. The
    /// record walk alone passes it (chunk contents unopened); the summary check now refuses it,
    /// naming the chunk and the field, before the mcap crate's summary reader opens the chunk and
    /// reserves the string.
    #[test]
    fn a_chunk_in_the_summary_section_is_checked_inside() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/hostile/summary_chunk_channel_3_5gb_string.mcap");
        let data = std::fs::read(&p).unwrap();
        let (start, footer) = crate::scan::summary_section(&data).unwrap().unwrap();
        crate::bounds::check_records(&data, start, footer).unwrap();
        let e = check_summary_section(&p, &data).unwrap_err();
        assert!(
            e.contains("inside the Chunk record") && e.contains("message encoding: 3525022465 bytes"),
            "{e}"
        );
        // The file itself: read linearly, the same chunk is an error naming the file.
        let r = LogReader::open(&p).unwrap();
        let e = r
            .for_each(&ReadFilter::default(), |_| Ok(()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("summary_chunk_channel_3_5gb_string.mcap"), "{e}");
    }
}
