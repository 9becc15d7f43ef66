//! Typed errors of the BEVDet family.

use bevcon_core::CoreError;
use bevcon_layers::LayerError;

/// Every fallible function of this crate returns this error.
#[derive(Debug, thiserror::Error)]
pub enum BevDetError {
    /// A candle error.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// An error of a shared layer (ResNet, FPN, voxel pooling, losses, ...).
    #[error(transparent)]
    Layer(#[from] LayerError),
    /// A contract or shape error of the core (also every shape check of this crate).
    #[error(transparent)]
    Core(#[from] CoreError),
    /// An error of the shared detection layer (the CenterPoint head).
    #[error(transparent)]
    Heads(#[from] bevcon_heads::HeadsError),
    /// A bad configuration value, naming the key.
    #[error("bevdet config key `{key}`: {message}")]
    Config {
        /// The key.
        key: String,
        /// What is wrong.
        message: String,
    },
}

impl From<BevDetError> for CoreError {
    fn from(e: BevDetError) -> Self {
        match e {
            BevDetError::Candle(c) => CoreError::Candle(c),
            BevDetError::Layer(l) => CoreError::Layer(l),
            BevDetError::Core(c) => c,
            BevDetError::Heads(h) => h.into(),
            BevDetError::Config { key, message } => CoreError::Config { key, message },
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = BevDetError> = std::result::Result<T, E>;

/// Checks that `t` has exactly `dims` (`usize::MAX` = any), naming it otherwise.
pub(crate) fn check_dims(t: &candle_core::Tensor, what: &str, dims: &[usize]) -> Result<()> {
    Ok(bevcon_core::error::expect_dims(t, what, dims)?)
}

/// Builds a [`BevDetError::Config`].
pub(crate) fn config_err(key: &str, message: impl Into<String>) -> BevDetError {
    BevDetError::Config { key: key.to_string(), message: message.into() }
}
