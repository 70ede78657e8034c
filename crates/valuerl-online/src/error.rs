//! The crate's error type.

use std::path::{Path, PathBuf};
use thiserror::Error;

/// Errors of the online stage, naming the field or tensor at fault. Nothing in this crate
/// panics on user input; every bad configuration or tensor shape comes back as one of these.
#[derive(Debug, Error)]
pub enum OnlineError {
    /// A durable write, rename or lock failed.
    #[error(transparent)]
    Fs(#[from] valuerl_fs::FsError),
    /// A configuration value is invalid.
    #[error("config: field {field:?}: {message}")]
    Config {
        /// The field (or `preset` for an unknown preset name).
        field: String,
        /// What is wrong.
        message: String,
    },
    /// A tensor or slice handed to the adapter or its loss has the wrong shape.
    #[error("{name}: expected shape {expected}, got {found:?}")]
    Shape {
        /// The argument.
        name: String,
        /// The expected shape, in words (e.g. `[b, H, A] = [4, 16, 6]`).
        expected: String,
        /// The shape found.
        found: Vec<usize>,
    },
    /// A tensor error.
    #[error(transparent)]
    Nn(#[from] valuerl_nn::NnError),
    /// A file or run directory cannot be used.
    #[error("{path}: {message}")]
    Data {
        /// The file or directory.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A rollout could not be run (the policy did not fit the task's observations).
    #[error("rollout {index}: {message}")]
    Rollout {
        /// The rollout's index in its round.
        index: usize,
        /// What went wrong.
        message: String,
    },
    /// The base policy or its training.
    #[error(transparent)]
    Policy(#[from] valuerl_policy::PolicyError),
    /// The value estimator or its training.
    #[error(transparent)]
    Value(#[from] valuerl_value::ValueError),
    /// Quality labelling.
    #[error(transparent)]
    Quality(#[from] valuerl_quality::QualityError),
    /// A dataset.
    #[error(transparent)]
    Dataset(#[from] valuerl_data::DataError),
}

impl OnlineError {
    pub(crate) fn config(field: &str, message: impl Into<String>) -> Self {
        OnlineError::Config {
            field: field.to_string(),
            message: message.into(),
        }
    }

    pub(crate) fn data(path: &Path, message: impl Into<String>) -> Self {
        OnlineError::Data {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Self + '_ {
        move |source| OnlineError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn shape(name: &str, expected: impl Into<String>, found: &[usize]) -> Self {
        OnlineError::Shape {
            name: name.to_string(),
            expected: expected.into(),
            found: found.to_vec(),
        }
    }
}

impl From<valuerl_nn::backend::Error> for OnlineError {
    fn from(e: valuerl_nn::backend::Error) -> Self {
        OnlineError::Nn(valuerl_nn::NnError::from(e))
    }
}
