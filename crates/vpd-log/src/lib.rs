//! vpd-log owns vpd's MCAP files: a typed writer ([`LogWriter`]) that produces indexed,
//! zstd-chunked MCAP with a summary and writes atomically (temporary file beside the target,
//! renamed on success); a typed reader ([`LogReader`]) that reads by topic and time range through
//! the indexes with memory bounded by one chunk, and falls back to a linear scan on files without
//! a summary; the ingest adapters that turn image folders, radar CSV and ROS 2 bags into vpd logs
//! ([`ingest`]); a summary of any MCAP file ([`info`]); and the log tools: [`recover`] (every
//! readable message of a damaged file into a valid one), [`doctor`] (the structural checks of the
//! mcap CLI's doctor) and [`copy`] (filter by topic and time, merge).
//!
//! Every message is protobuf with its schema stored as a `FileDescriptorSet`, so the official
//! `mcap` readers and Foxglove decode vpd logs with no vpd code.

mod atomic;
mod bounds;
mod chunks;
pub mod copy;
mod crc;
pub mod doctor;
mod error;
pub mod info;
pub mod ingest;
mod reader;
pub mod recover;
mod scan;
mod writer;

pub use atomic::AtomicFile;
pub use chunks::{ChunkPlan, ChunkScratch};
pub use error::{Error, Result};
pub use reader::{LogReader, Message, MessageRef, ReadFilter};
pub use writer::{ChannelId, LogWriter, WriteStats, WriterOptions};

/// The MCAP profile string vpd writes (empty: plain protobuf, no ROS profile).
pub const PROFILE: &str = "";

/// The largest record, or decompressed chunk, any vpd reader accepts (1 GiB): a length read from
/// a file is checked against what remains of the file and against this before anything is
/// allocated. vpd's own chunks are a few MiB.
pub const MAX_RECORD_BYTES: usize = 1 << 30;

/// The library string in the MCAP header of every file vpd writes.
pub fn library() -> String {
    format!("vpd {}", env!("CARGO_PKG_VERSION"))
}
