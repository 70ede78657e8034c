use std::path::PathBuf;
use thiserror::Error;

/// Everything that can go wrong reading or writing a dataset. Every variant names the file and,
/// where there is one, the field.
#[derive(Debug, Error)]
pub enum DataError {
    /// A durable write, rename or lock failed.
    #[error(transparent)]
    Fs(#[from] valuerl_fs::FsError),
    /// A filesystem operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A JSON file could not be parsed.
    #[error("{path}: invalid JSON: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        message: String,
    },
    /// A parquet file could not be read or written.
    #[error("{path}: parquet: {message}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// What the parquet library said.
        message: String,
    },
    /// A required file is missing.
    #[error("{path}: missing (is this a LeRobot dataset?)")]
    Missing {
        /// The file.
        path: PathBuf,
    },
    /// A required field or column is missing.
    #[error("{path}: missing field {field:?}")]
    MissingField {
        /// The file.
        path: PathBuf,
        /// The field.
        field: String,
    },
    /// A field has the wrong type or shape, or an invalid value.
    #[error("{path}: field {field:?}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// An unsupported `codebase_version`.
    #[error("{path}: codebase_version {version:?} is not supported (expected v2.1 or v3.0)")]
    Version {
        /// `meta/info.json`.
        path: PathBuf,
        /// The version found.
        version: String,
    },
    /// The output directory exists.
    #[error("{path}: already exists (pass --overwrite to replace it)")]
    Exists {
        /// The directory.
        path: PathBuf,
    },
    /// Work that needs episode success on a dataset without a success signal.
    #[error("{path}: the dataset has no success signal (no valuerl/success episode column, no next.success or next.reward frame column); pass --success-column NAME, a per-frame column that is true on the frames where the task succeeded")]
    NoSuccess {
        /// The dataset root.
        path: PathBuf,
    },
    /// An episode index is out of range.
    #[error("{path}: no episode {episode} (the dataset has {total})")]
    NoEpisode {
        /// The dataset root.
        path: PathBuf,
        /// The index asked for.
        episode: usize,
        /// Number of episodes.
        total: usize,
    },
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> DataError {
        let path = path.into();
        move |source| DataError::Io { path, source }
    }
    pub(crate) fn pq(
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(parquet::errors::ParquetError) -> DataError {
        let path = path.into();
        move |e| DataError::Parquet {
            path,
            message: e.to_string(),
        }
    }
    pub(crate) fn arrow(
        path: impl Into<PathBuf>,
    ) -> impl FnOnce(arrow_schema::ArrowError) -> DataError {
        let path = path.into();
        move |e| DataError::Parquet {
            path,
            message: e.to_string(),
        }
    }
    pub(crate) fn invalid(
        path: impl Into<PathBuf>,
        field: &str,
        message: impl Into<String>,
    ) -> DataError {
        DataError::Invalid {
            path: path.into(),
            field: field.to_string(),
            message: message.into(),
        }
    }
}

/// Open `path` for reading; a missing file is [`DataError::Missing`], naming it.
pub(crate) fn open_file(path: &std::path::Path) -> Result<std::fs::File, DataError> {
    std::fs::File::open(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            DataError::Missing {
                path: path.to_path_buf(),
            }
        } else {
            DataError::Io {
                path: path.to_path_buf(),
                source: e,
            }
        }
    })
}
