//! The crate's error type.

use std::path::PathBuf;
use thiserror::Error;

/// Errors of the policy stage, naming the file, field or value at fault.
#[derive(Debug, Error)]
pub enum PolicyError {
    /// A durable write, rename or lock failed.
    #[error(transparent)]
    Fs(#[from] valuerl_fs::FsError),
    /// A configuration value is invalid.
    #[error("config: field {field:?}: {message}")]
    Config {
        /// The field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The data cannot be used for training.
    #[error("{path}: {message}")]
    Data {
        /// The dataset or file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// An observation handed to the policy does not fit it.
    #[error("observation: {0}")]
    Observation(String),
    /// A dataset error.
    #[error(transparent)]
    Dataset(#[from] valuerl_data::DataError),
    /// A tensor or checkpoint error.
    #[error(transparent)]
    Nn(#[from] valuerl_nn::NnError),
    /// A statistics error.
    #[error(transparent)]
    Metrics(#[from] valuerl_metrics::MetricsError),
    /// A simulation error.
    #[error(transparent)]
    Task(#[from] valuerl_sim::task::TaskError),
    /// A file error.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

impl PolicyError {
    pub(crate) fn config(field: &str, message: impl Into<String>) -> Self {
        PolicyError::Config {
            field: field.to_string(),
            message: message.into(),
        }
    }
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> PolicyError {
        let path = path.into();
        move |source| PolicyError::Io { path, source }
    }
    pub(crate) fn data(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        PolicyError::Data {
            path: path.into(),
            message: message.into(),
        }
    }
}

impl From<valuerl_nn::backend::Error> for PolicyError {
    fn from(e: valuerl_nn::backend::Error) -> Self {
        PolicyError::Nn(valuerl_nn::NnError::from(e))
    }
}
