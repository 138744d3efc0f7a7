use crate::{library, AtomicFile, Error, Result, PROFILE};
use mcap::records::{MessageHeader, Metadata};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use vpd_msgs::Schema;

/// Options of a [`LogWriter`].
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Target uncompressed chunk size, bytes. vpd uses 1-4 MiB: large enough for zstd to work
    /// well, small enough that a reader holds one chunk in memory.
    pub chunk_size: u64,
    /// zstd level (0 = zstd's default, 3).
    pub compression_level: u32,
    /// zstd worker threads; 0 compresses on the writing thread. Set explicitly rather than left to
    /// the library's default (all physical cores), which fights with rayon for the same cores.
    pub compression_threads: u32,
    /// The Header's profile (vpd's own logs: [`PROFILE`]; a copied log keeps its input's).
    pub profile: String,
    /// Chunk compression: zstd (vpd's default) or none (tests that need message records at
    /// known file offsets).
    pub compress: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            chunk_size: 2 << 20,
            compression_level: 0,
            compression_threads: 0,
            profile: PROFILE.to_string(),
            compress: true,
        }
    }
}

/// A channel registered with a [`LogWriter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ChannelId(u16);

/// What a finished [`LogWriter`] wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct WriteStats {
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    pub bytes: u64,
    /// Distinct schemas written.
    pub schemas: u64,
}

/// Writes a vpd MCAP log: protobuf messages with their schemas, zstd chunks, message and chunk
/// indexes, statistics and a summary. The file appears at its path only when [`finish`] succeeds.
///
/// [`finish`]: LogWriter::finish
pub struct LogWriter {
    inner: Option<mcap::Writer<BufWriter<File>>>,
    atomic: Option<AtomicFile>,
    path: PathBuf,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, (u16, &'static str)>,
    sequences: HashMap<u16, u32>,
    counts: HashMap<u16, u64>,
    /// Topics of the channels registered as given ([`LogWriter::add_channel`]).
    raw_topics: HashMap<u16, String>,
    /// Ids of the schemas registered as given.
    raw_schemas: std::collections::HashSet<u16>,
    buf: Vec<u8>,
}

impl LogWriter {
    /// Creates a writer for `path` with default options.
    pub fn create(path: impl AsRef<Path>) -> Result<Self> {
        Self::with_options(path, WriterOptions::default())
    }

    pub fn with_options(path: impl AsRef<Path>, opts: WriterOptions) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let (atomic, file) = AtomicFile::create(&path)?;
        let options = mcap::WriteOptions::new()
            .compression(opts.compress.then_some(mcap::Compression::Zstd))
            .compression_level(opts.compression_level)
            .compression_threads(opts.compression_threads)
            .chunk_size(Some(opts.chunk_size))
            .profile(opts.profile.as_str())
            .library(library());
        let inner = options
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| Error::mcap(&path, e))?;
        Ok(LogWriter {
            inner: Some(inner),
            atomic: Some(atomic),
            path,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequences: HashMap::new(),
            counts: HashMap::new(),
            raw_topics: HashMap::new(),
            raw_schemas: Default::default(),
            buf: Vec::with_capacity(64 << 10),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn inner(&mut self) -> &mut mcap::Writer<BufWriter<File>> {
        self.inner.as_mut().expect("writer used after finish")
    }

    /// Registers (once) the channel `topic` carrying messages of type `M`.
    pub fn channel<M: Schema>(&mut self, topic: &str) -> Result<ChannelId> {
        if let Some(&(id, name)) = self.channels.get(topic) {
            if name != M::NAME {
                return Err(Error::SchemaMismatch {
                    path: self.path.clone(),
                    topic: topic.to_string(),
                    found: M::NAME.to_string(),
                    expected: name.to_string(),
                });
            }
            return Ok(ChannelId(id));
        }
        let schema_id = match self.schemas.get(M::NAME) {
            Some(&id) => id,
            None => {
                let data = vpd_msgs::schema_descriptor(M::NAME)
                    .ok_or_else(|| Error::UnknownSchema(M::NAME.to_string()))?;
                let path = self.path.clone();
                let id = self
                    .inner()
                    .add_schema(M::NAME, "protobuf", &data)
                    .map_err(|e| Error::mcap(&path, e))?;
                self.schemas.insert(M::NAME, id);
                id
            }
        };
        let path = self.path.clone();
        let id = self
            .inner()
            .add_channel(schema_id, topic, "protobuf", &BTreeMap::new())
            .map_err(|e| Error::mcap(&path, e))?;
        self.channels.insert(topic.to_string(), (id, M::NAME));
        Ok(ChannelId(id))
    }

    /// Writes `msg` on `topic` at `log_time` (ns); publish time equals log time.
    pub fn write<M: Schema>(&mut self, topic: &str, log_time: u64, msg: &M) -> Result<()> {
        let ch = self.channel::<M>(topic)?;
        self.write_to(ch, log_time, msg)
    }

    /// Writes `msg` on a registered channel; encodes into a reused buffer.
    pub fn write_to<M: Schema>(&mut self, ch: ChannelId, log_time: u64, msg: &M) -> Result<()> {
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        msg.encode(&mut buf).expect("Vec grows as needed");
        let r = self.write_raw(ch, log_time, log_time, &buf);
        self.buf = buf;
        r
    }

    /// Writes already-encoded bytes on a registered channel.
    pub fn write_raw(&mut self, ch: ChannelId, log_time: u64, publish_time: u64, data: &[u8]) -> Result<()> {
        let seq = self.sequences.entry(ch.0).or_insert(0);
        *seq += 1;
        let header = MessageHeader {
            channel_id: ch.0,
            sequence: *seq,
            log_time,
            publish_time,
        };
        let path = self.path.clone();
        self.inner()
            .write_to_known_channel(&header, data)
            .map_err(|e| Error::mcap(&path, e))?;
        *self.counts.entry(ch.0).or_insert(0) += 1;
        Ok(())
    }

    /// Registers a schema as given (any encoding, as read from another file); a schema of the
    /// same name, encoding and data as one registered before gets that one's id.
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> Result<u16> {
        let path = self.path.clone();
        let id = self
            .inner()
            .add_schema(name, encoding, data)
            .map_err(|e| Error::mcap(&path, e))?;
        self.raw_schemas.insert(id);
        Ok(id)
    }

    /// Registers a channel as given (`schema_id` from [`LogWriter::add_schema`], 0 for none); a
    /// channel of the same topic, schema, encoding and metadata as one registered before is that
    /// one.
    pub fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<ChannelId> {
        let path = self.path.clone();
        let id = self
            .inner()
            .add_channel(schema_id, topic, message_encoding, metadata)
            .map_err(|e| Error::mcap(&path, e))?;
        self.raw_topics.entry(id).or_insert_with(|| topic.to_string());
        Ok(ChannelId(id))
    }

    /// Writes a message as read from another file: its own sequence number and times.
    pub fn write_message(
        &mut self,
        ch: ChannelId,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<()> {
        let header = MessageHeader {
            channel_id: ch.0,
            sequence,
            log_time,
            publish_time,
        };
        let path = self.path.clone();
        self.inner()
            .write_to_known_channel(&header, data)
            .map_err(|e| Error::mcap(&path, e))?;
        *self.counts.entry(ch.0).or_insert(0) += 1;
        Ok(())
    }

    /// Writes an attachment record.
    pub fn attach(&mut self, attachment: &mcap::Attachment<'_>) -> Result<()> {
        let path = self.path.clone();
        self.inner().attach(attachment).map_err(|e| Error::mcap(&path, e))
    }

    /// Writes a metadata record (where the log came from: sources, version, seed, model sha256).
    pub fn metadata(&mut self, name: &str, entries: BTreeMap<String, String>) -> Result<()> {
        let path = self.path.clone();
        self.inner()
            .write_metadata(&Metadata {
                name: name.to_string(),
                metadata: entries,
            })
            .map_err(|e| Error::mcap(&path, e))
    }

    /// Writes the summary, flushes, and renames the file into place.
    pub fn finish(mut self) -> Result<WriteStats> {
        let path = self.path.clone();
        let mut inner = self.inner.take().expect("finish called once");
        inner.finish().map_err(|e| Error::mcap(&path, e))?;
        let bufw = inner.into_inner();
        let file = bufw.into_inner().map_err(|e| Error::io(&path, e.into_error()))?;
        let bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
        self.atomic.take().expect("atomic present").commit(file)?;
        let mut messages: BTreeMap<String, u64> = self
            .channels
            .iter()
            .map(|(topic, (id, _))| (topic.clone(), self.counts.get(id).copied().unwrap_or(0)))
            .collect();
        for (id, topic) in &self.raw_topics {
            *messages.entry(topic.clone()).or_insert(0) += self.counts.get(id).copied().unwrap_or(0);
        }
        let mut schemas: std::collections::HashSet<u16> = self.schemas.values().copied().collect();
        schemas.extend(&self.raw_schemas);
        Ok(WriteStats {
            messages,
            bytes,
            schemas: schemas.len() as u64,
        })
    }
}
