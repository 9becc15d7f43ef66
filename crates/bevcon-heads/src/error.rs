//! Typed errors of the heads.

use bevcon_core::CoreError;
use bevcon_layers::LayerError;

/// Every fallible function of this crate returns this error.
#[derive(Debug, thiserror::Error)]
pub enum HeadsError {
    /// A candle error.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// An error of a shared layer.
    #[error(transparent)]
    Layer(#[from] LayerError),
    /// A contract or shape error of the core (also every shape check of this crate).
    #[error(transparent)]
    Core(#[from] CoreError),
    /// The Hungarian matcher failed (infeasible or invalid cost matrix).
    #[error("hungarian matching: {0}")]
    Assign(String),
    /// A bad configuration value, naming the key (relative to the head's section, e.g.
    /// `center_head.task_groups`).
    #[error("head config key `{key}`: {message}")]
    Config {
        /// The key.
        key: String,
        /// What is wrong.
        message: String,
    },
}

impl From<HeadsError> for CoreError {
    fn from(e: HeadsError) -> Self {
        match e {
            HeadsError::Candle(c) => CoreError::Candle(c),
            HeadsError::Layer(l) => CoreError::Layer(l),
            HeadsError::Core(c) => c,
            HeadsError::Config { key, message } => CoreError::Config { key, message },
            HeadsError::Assign(m) => CoreError::Contract(format!("hungarian matching: {m}")),
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = HeadsError> = std::result::Result<T, E>;

/// Checks that `t` has exactly `dims` (`usize::MAX` = any), naming it otherwise.
pub(crate) fn check_dims(t: &candle_core::Tensor, what: &str, dims: &[usize]) -> Result<()> {
    Ok(bevcon_core::error::expect_dims(t, what, dims)?)
}

/// Builds a [`HeadsError::Config`].
pub(crate) fn config_err(key: &str, message: impl Into<String>) -> HeadsError {
    HeadsError::Config { key: key.to_string(), message: message.into() }
}
