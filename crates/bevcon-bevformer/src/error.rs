//! Typed errors of the BEVFormer family.

use bevcon_core::CoreError;
use bevcon_layers::LayerError;

/// Every fallible function of this crate returns this error.
#[derive(Debug, thiserror::Error)]
pub enum BevFormerError {
    /// A candle error.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// An error of a shared layer (ResNet, FPN, deformable attention, losses, ...).
    #[error(transparent)]
    Layer(#[from] LayerError),
    /// A contract or shape error of the core (also every shape check of this crate).
    #[error(transparent)]
    Core(#[from] CoreError),
    /// A bad configuration value, naming the key.
    #[error("bevformer config key `{key}`: {message}")]
    Config {
        /// The key.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// The Hungarian matcher failed (infeasible or invalid cost matrix).
    #[error("hungarian matching: {0}")]
    Assign(String),
}

impl From<bevcon_heads::HeadsError> for BevFormerError {
    fn from(e: bevcon_heads::HeadsError) -> Self {
        use bevcon_heads::HeadsError as H;
        match e {
            H::Candle(c) => Self::Candle(c),
            H::Layer(l) => Self::Layer(l),
            H::Core(c) => Self::Core(c),
            H::Config { key, message } => Self::Config { key, message },
            H::Assign(m) => Self::Assign(m),
        }
    }
}

impl From<BevFormerError> for CoreError {
    fn from(e: BevFormerError) -> Self {
        match e {
            BevFormerError::Candle(c) => CoreError::Candle(c),
            BevFormerError::Layer(l) => CoreError::Layer(l),
            BevFormerError::Core(c) => c,
            BevFormerError::Config { key, message } => CoreError::Config { key, message },
            BevFormerError::Assign(m) => CoreError::Contract(format!("hungarian matching: {m}")),
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = BevFormerError> = std::result::Result<T, E>;

/// Checks that `t` has exactly `dims` (`usize::MAX` = any), naming it otherwise.
pub(crate) fn check_dims(t: &candle_core::Tensor, what: &str, dims: &[usize]) -> Result<()> {
    Ok(bevcon_core::error::expect_dims(t, what, dims)?)
}

/// Builds a [`BevFormerError::Config`].
pub(crate) fn config_err(key: &str, message: impl Into<String>) -> BevFormerError {
    BevFormerError::Config { key: key.to_string(), message: message.into() }
}
