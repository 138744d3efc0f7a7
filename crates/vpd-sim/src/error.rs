use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A track spec or profile that cannot be built.
    #[error("{0}")]
    Track(String),
    /// A TORCS track file that cannot be read: file, line, what was expected.
    #[error("{}:{line}: {msg}", path.display())]
    Torcs { path: PathBuf, line: u32, msg: String },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Log(#[from] vpd_log::Error),
    #[error("encoding an image: {0}")]
    Image(String),
}

pub type Result<T> = std::result::Result<T, Error>;
