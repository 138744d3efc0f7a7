//! vpd-table owns the tables view of MCAP logs: any protobuf topic's messages decoded into Arrow
//! columns from the FileDescriptorSet stored with its schema (so logs from any writer, not only
//! vpd's, work), laid out for dataframe tools ([`TopicTable`]: nested messages flattened into
//! dotted names, repeated fields as lists, protobuf timestamps as Arrow timestamps, `log` and
//! `log_time` columns), and their export to zstd Parquet, one file per topic, Hive-partitioned by
//! log when there are several ([`export()`]), written into a temporary folder renamed into place;
//! and messages as JSON lines from the same descriptors ([`json`], for `vpd cat`).

mod export;
pub mod json;
mod table;
mod wire;

pub use export::{
    descriptor, export, read, topic_dir_name, ExportOptions, ExportSummary, Layout, LogSummary, Skipped,
    TopicBatches, TopicSummary, ROW_GROUP_BYTES, ROW_GROUP_ROWS,
};
pub use table::{LeftOut, LeftOutReason, RowError, TableOptions, TopicTable, LOG_COLUMN, LOG_TIME_COLUMN};

use std::path::PathBuf;

/// Errors of vpd-table. Each names the file and, for a message, its topic, index and log time.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Log(#[from] vpd_log::Error),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: Parquet: {source}")]
    Parquet {
        path: PathBuf,
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: topic {topic}: {message}")]
    Topic {
        path: PathBuf,
        topic: String,
        message: String,
    },
    #[error("{path}: message {index} on {topic} at log_time {log_time}: {message}")]
    Message {
        path: PathBuf,
        topic: String,
        index: u64,
        log_time: u64,
        message: String,
    },
    /// A request that cannot be met as asked (an unknown topic, two logs of one name).
    #[error("{0}")]
    Usage(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn parquet(path: impl Into<PathBuf>, source: parquet::errors::ParquetError) -> Self {
        Error::Parquet {
            path: path.into(),
            source,
        }
    }
}

#[cfg(test)]
mod tests;
