//! The crate's error type.

use thiserror::Error;

/// Errors of the online stage, naming the field or tensor at fault. Nothing in this crate
/// panics on user input; every bad configuration or tensor shape comes back as one of these.
#[derive(Debug, Error)]
pub enum OnlineError {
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
}

impl OnlineError {
    pub(crate) fn config(field: &str, message: impl Into<String>) -> Self {
        OnlineError::Config {
            field: field.to_string(),
            message: message.into(),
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
