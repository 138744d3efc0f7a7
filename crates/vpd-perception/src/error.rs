use std::path::PathBuf;

/// Everything that can go wrong in perception. Messages name the file, the position and what was
/// expected, so a user can act on them without reading the code.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(
        "ONNX Runtime library not found ({why}). vpd loads libonnxruntime.so at run time: install it with \
         `scripts/setup` (or `pip install onnxruntime==1.31`) and set ORT_DYLIB_PATH to \
         <site-packages>/onnxruntime/capi/libonnxruntime.so.1.31.0"
    )]
    LibraryMissing { why: String },
    #[error("ONNX Runtime failed to load from {path}: {message}")]
    LibraryLoad { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Model { path: PathBuf, message: String },
    #[error("{path}: model does not follow vpd's model contract: {message}")]
    Contract { path: PathBuf, message: String },
    #[error("ONNX Runtime: {0}")]
    Runtime(String),
    #[error("{path}: frame {frame} (log_time {log_time}): {message}")]
    Frame {
        path: PathBuf,
        frame: usize,
        log_time: u64,
        message: String,
    },
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error(transparent)]
    Log(#[from] vpd_log::Error),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn runtime(e: impl std::fmt::Display) -> Self {
        Error::Runtime(e.to_string())
    }
}
