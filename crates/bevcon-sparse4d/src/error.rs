//! Typed errors of the Sparse4D family.

use bevcon_core::CoreError;
use bevcon_layers::LayerError;

/// Every fallible function of this crate returns this error.
#[derive(Debug, thiserror::Error)]
pub enum Sparse4dError {
    /// A candle error.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// An error of a shared layer (ResNet, FPN, aggregation, losses, ...).
    #[error(transparent)]
    Layer(#[from] LayerError),
    /// A contract or shape error of the core (also every shape check of this crate).
    #[error(transparent)]
    Core(#[from] CoreError),
    /// An error of the shared detection layer (set losses, matching, decoding).
    #[error(transparent)]
    Heads(#[from] bevcon_heads::HeadsError),
    /// A bad configuration value, naming the key.
    #[error("sparse4d config key `{key}`: {message}")]
    Config {
        /// The key.
        key: String,
        /// What is wrong.
        message: String,
    },
}

impl From<Sparse4dError> for CoreError {
    fn from(e: Sparse4dError) -> Self {
        match e {
            Sparse4dError::Candle(c) => CoreError::Candle(c),
            Sparse4dError::Layer(l) => CoreError::Layer(l),
            Sparse4dError::Core(c) => c,
            Sparse4dError::Heads(h) => h.into(),
            Sparse4dError::Config { key, message } => CoreError::Config { key, message },
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = Sparse4dError> = std::result::Result<T, E>;

/// Checks that `t` has exactly `dims` (`usize::MAX` = any), naming it otherwise.
pub(crate) fn check_dims(t: &candle_core::Tensor, what: &str, dims: &[usize]) -> Result<()> {
    Ok(bevcon_core::error::expect_dims(t, what, dims)?)
}

/// Builds a [`Sparse4dError::Config`].
pub(crate) fn config_err(key: &str, message: impl Into<String>) -> Sparse4dError {
    Sparse4dError::Config { key: key.to_string(), message: message.into() }
}
