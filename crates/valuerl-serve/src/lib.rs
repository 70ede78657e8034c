//! `valuerl serve`: a trained policy, optionally refined by its residual adapter and watched
//! by the value estimator, behind openpi's websocket policy protocol, so that robots and
//! Python simulators drive it with `openpi_client.WebsocketClientPolicy` exactly as they
//! drive an openpi server.
//!
//! Modules: [`msgpack`] (the msgpack-numpy wire format, checked against hostile input),
//! [`spec`] (the observation keys and shapes a served model reads, the metadata frame, and
//! request parsing), [`engine`] (the models and one inference), [`server`] (the websocket
//! server: health check, API key, limits, worker pool, graceful shutdown).
//!
//! This crate must not know how the models are trained or which task they were trained on:
//! it loads run directories through the stage crates and speaks only in dataset feature
//! names; the tensor backend stays behind `valuerl-nn`.

pub mod engine;
pub mod msgpack;
pub mod server;
pub mod spec;

pub use engine::{Engine, Reply, Session};
pub use server::{ServeConfig, Server, Shutdown};
pub use spec::ServeSpec;

/// What can go wrong while setting up or serving.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The served models or the settings do not fit together.
    #[error("{0}")]
    Setup(String),
    /// A request that cannot be answered (sent back to the client; the server goes on).
    #[error("{0}")]
    Request(String),
    /// A socket operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Loading or running the policy.
    #[error(transparent)]
    Policy(#[from] valuerl_policy::PolicyError),
    /// Loading or running the adapter.
    #[error(transparent)]
    Online(#[from] valuerl_online::OnlineError),
    /// Loading or running the value estimator.
    #[error(transparent)]
    Value(#[from] valuerl_value::ValueError),
}
