//! The crate's error type.

use std::path::PathBuf;

/// Errors raised by `valuerl-nn`.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// A durable write, rename or lock failed.
    #[error(transparent)]
    Fs(#[from] valuerl_fs::FsError),
    /// An error from the tensor backend.
    #[error("tensor backend: {0}")]
    Backend(#[from] candle_core::Error),
    /// The safetensors file could not be parsed or written.
    #[error("safetensors file {path}: {source}")]
    SafeTensors {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: safetensors::SafeTensorError,
    },
    /// An I/O error on a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A key the store needs is absent from a checkpoint.
    #[error("checkpoint {file}: missing key `{key}`")]
    MissingKey {
        /// The key looked up in the file (after key mapping).
        key: String,
        /// The file.
        file: PathBuf,
    },
    /// A checkpoint tensor does not have the shape of the parameter it would fill.
    #[error("checkpoint {file}: key `{key}` has shape {found:?}, expected {expected:?}")]
    ShapeMismatch {
        /// The key in the file.
        key: String,
        /// The file.
        file: PathBuf,
        /// The parameter's shape.
        expected: Vec<usize>,
        /// The shape found in the file.
        found: Vec<usize>,
    },
    /// A checkpoint file is malformed or does not describe the expected model.
    #[error("checkpoint {file}: {message}")]
    BadCheckpoint {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A parameter name was registered twice.
    #[error("parameter `{0}` is already registered")]
    DuplicateParam(String),
    /// A parameter name is not in the store.
    #[error("no parameter named `{0}`")]
    UnknownParam(String),
    /// A configuration or argument is invalid.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A fresh run was asked for in a directory that holds a run.
    #[error(
        "{path} holds a trained run; pass --resume to continue it or --overwrite to replace it"
    )]
    RunExists {
        /// The run directory.
        path: PathBuf,
    },
    /// A resume asked for different settings than the run was started with.
    #[error("cannot resume the run recorded in {file}: {diff}; rerun with the run's settings, or train afresh with --overwrite")]
    ResumeMismatch {
        /// The file holding the run's settings.
        file: PathBuf,
        /// The first differing field and its two values.
        diff: String,
    },
    /// A non-finite loss, gradient norm or weight: training stops rather than save it.
    #[error("training diverged at step {step}: {what} is not finite (lower the learning rate, or check the data and the config); nothing non-finite was saved")]
    NonFinite {
        /// The step at which it was seen.
        step: u64,
        /// What was not finite ("loss", "gradient norm", "weights").
        what: String,
    },
}

/// Result with [`NnError`].
pub type Result<T> = std::result::Result<T, NnError>;
