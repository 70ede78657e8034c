//! The error of every operation: what was done, to which path, and the OS error.

use std::path::{Path, PathBuf};

/// A failed file operation, naming the operation and the path.
#[derive(Debug, thiserror::Error)]
pub enum FsError {
    /// An I/O call failed.
    #[error("{op} {path}: {source}")]
    Io {
        /// What was being done ("write", "rename", "lock", ...).
        op: &'static str,
        /// The path it was done to.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Another process holds the lock.
    #[error(
        "{path} is locked by another valuerl process{holder}; wait for it to finish or stop it"
    )]
    Locked {
        /// The lock file.
        path: PathBuf,
        /// `" (pid N)"` when the holder wrote its pid, else empty.
        holder: String,
    },
}

impl FsError {
    /// The path the failed operation named.
    pub fn path(&self) -> &Path {
        match self {
            FsError::Io { path, .. } | FsError::Locked { path, .. } => path,
        }
    }
}

pub(crate) fn io<'a>(
    op: &'static str,
    path: &'a Path,
) -> impl FnOnce(std::io::Error) -> FsError + 'a {
    move |source| FsError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}
