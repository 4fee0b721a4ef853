//! The crate's error type: every variant names the op or file and the values involved.

use crate::gpu::GpuError;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Gpu(#[from] GpuError),
    #[error("{op}: expected shape {expected}, got {got:?}")]
    Shape { op: &'static str, expected: String, got: Vec<usize> },
    #[error("{op}: expected dtype {expected:?}, got {got:?}")]
    DType { op: &'static str, expected: crate::tensor::DType, got: crate::tensor::DType },
    #[error("{op}: {msg}")]
    Invalid { op: &'static str, msg: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {msg}")]
    Format { path: PathBuf, msg: String },
    /// A data-parallel collective failed on `rank`: `msg` names the peer and what went wrong.
    #[error("collective, rank {rank}: {msg}")]
    Collective { rank: usize, msg: String },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An op refused its arguments: `msg` says which and why.
    pub fn invalid(op: &'static str, msg: impl Into<String>) -> Self {
        Error::Invalid { op, msg: msg.into() }
    }

    /// An I/O failure on `path` (the file or folder the user named, not a temporary sibling).
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().to_path_buf(), source }
    }

    /// A file that was read or is being written but whose content is wrong: `msg` says what.
    pub fn format(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Format { path: path.as_ref().to_path_buf(), msg: msg.into() }
    }
}
