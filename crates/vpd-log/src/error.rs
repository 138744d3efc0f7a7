use std::path::PathBuf;

/// Errors of vpd-log. Each names the file and, where there is one, the position in it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("output folder {0} does not exist")]
    MissingOutputDir(PathBuf),
    #[error("{path}: MCAP error: {source}")]
    Mcap { path: PathBuf, source: mcap::McapError },
    #[error(
        "{path}: message {index} on {topic} at log_time {log_time}: expected a {schema} message: {source}"
    )]
    Decode {
        path: PathBuf,
        topic: String,
        schema: String,
        index: u64,
        log_time: u64,
        source: prost::DecodeError,
    },
    #[error("{path}: topic {topic} carries {found}, expected {expected}")]
    SchemaMismatch {
        path: PathBuf,
        topic: String,
        found: String,
        expected: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("unknown schema {0}: not among schemas/*.proto")]
    UnknownSchema(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn mcap(path: impl Into<PathBuf>, source: mcap::McapError) -> Self {
        Error::Mcap {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Invalid {
            path: path.into(),
            message: message.into(),
        }
    }
}
