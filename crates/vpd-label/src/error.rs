use std::path::PathBuf;

/// Errors of vpd-label. Each names the file and, where there is one, the position in it
/// (line, element, annotation id) and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("label store {path}: {source}")]
    Sql { path: PathBuf, source: rusqlite::Error },
    #[error(transparent)]
    Log(#[from] vpd_log::Error),
    /// Bad input: `position` says where (e.g. "line 3", "annotation id 7", "<object> 2").
    #[error("{path}: {position}: {message}")]
    Invalid {
        path: PathBuf,
        position: String,
        message: String,
    },
    #[error("{0}")]
    NotFound(String),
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
    pub(crate) fn invalid(
        path: impl Into<PathBuf>,
        position: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Error::Invalid {
            path: path.into(),
            position: position.into(),
            message: message.into(),
        }
    }
}
