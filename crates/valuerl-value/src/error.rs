use std::path::PathBuf;
use thiserror::Error;

/// Errors of the value stage, naming the file, field or value at fault.
#[derive(Debug, Error)]
pub enum ValueError {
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
    /// The data cannot be used for training or annotation.
    #[error("{path}: {message}")]
    Data {
        /// The dataset or file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A dataset error.
    #[error(transparent)]
    Dataset(#[from] valuerl_data::DataError),
    /// A tensor or checkpoint error.
    #[error(transparent)]
    Nn(#[from] valuerl_nn::NnError),
    /// A metrics error (smoothing, correlations).
    #[error(transparent)]
    Metrics(#[from] valuerl_metrics::MetricsError),
    /// A file error.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

impl ValueError {
    pub(crate) fn config(field: &str, message: impl Into<String>) -> Self {
        ValueError::Config {
            field: field.to_string(),
            message: message.into(),
        }
    }
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> ValueError {
        let path = path.into();
        move |source| ValueError::Io { path, source }
    }
}

impl From<valuerl_nn::backend::Error> for ValueError {
    fn from(e: valuerl_nn::backend::Error) -> Self {
        ValueError::Nn(valuerl_nn::NnError::from(e))
    }
}
