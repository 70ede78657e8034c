//! Error type of the plotting crate.

use std::path::PathBuf;

use thiserror::Error;

/// Everything that can go wrong when drawing a figure. Every variant names
/// the output path the figure was meant for.
#[derive(Debug, Error)]
pub enum PlotError {
    /// A durable write, rename or lock failed.
    #[error(transparent)]
    Fs(#[from] valuerl_fs::FsError),
    /// Creating, writing or renaming the file failed.
    #[error("{}: cannot write figure: {source}", path.display())]
    Io {
        /// The figure's output path.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The figure description is unusable (e.g. no data, wrong buffer size).
    #[error("{}: invalid figure: {reason}", path.display())]
    InvalidFigure {
        /// The figure's output path.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The drawing library failed.
    #[error("{}: drawing failed: {message}", path.display())]
    Draw {
        /// The figure's output path.
        path: PathBuf,
        /// The drawing library's message.
        message: String,
    },
    /// PNG encoding failed.
    #[error("{}: PNG encoding failed: {message}", path.display())]
    Encode {
        /// The figure's output path.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// The embedded font could not be registered with the drawing library.
    #[error("{}: the embedded DejaVuSans font could not be registered", path.display())]
    Font {
        /// The figure's output path.
        path: PathBuf,
    },
    /// The metrics behind a value-curve figure could not be computed.
    #[error("{}: {source}", path.display())]
    Metrics {
        /// The figure's output path.
        path: PathBuf,
        /// The metrics error.
        #[source]
        source: valuerl_metrics::MetricsError,
    },
}

impl PlotError {
    /// The output path the failed figure was meant for.
    pub fn path(&self) -> &std::path::Path {
        match self {
            PlotError::Io { path, .. }
            | PlotError::InvalidFigure { path, .. }
            | PlotError::Draw { path, .. }
            | PlotError::Encode { path, .. }
            | PlotError::Font { path }
            | PlotError::Metrics { path, .. } => path,
            PlotError::Fs(e) => e.path(),
        }
    }
}
