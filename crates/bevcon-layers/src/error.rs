//! Typed errors of the layers crate.

use thiserror::Error;

/// Every fallible function of this crate returns this error.
#[derive(Debug, Error)]
pub enum LayerError {
    /// An error raised by candle itself (device, dtype, shape arithmetic inside an op).
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// An error raised by a `bevcon_kernels` op (bad argument, or candle inside the kernel).
    #[error("kernel: {0}")]
    Kernel(#[from] bevcon_kernels::KernelError),
    /// An input tensor does not have the shape a forward expects.
    #[error("{op}: expected {arg} of shape {expected}, got {got:?}")]
    Shape {
        /// The op or layer that checked the shape.
        op: &'static str,
        /// The argument name.
        arg: &'static str,
        /// The expected shape, in words (e.g. "(N, C, H, W) with C = 64").
        expected: String,
        /// The dims actually received.
        got: Vec<usize>,
    },
    /// A configuration value is invalid.
    #[error("invalid config for {what}: {reason}")]
    Config {
        /// The config type or field.
        what: &'static str,
        /// Why it is rejected.
        reason: String,
    },
    /// A weight file does not match the module: names missing from the file, names in the
    /// file the module does not use, or tensors of the wrong shape.
    #[error("weights {path}: {} missing key(s) {missing:?}; {} unexpected key(s) {unexpected:?}; {} shape mismatch(es) {mismatched:?}", missing.len(), unexpected.len(), mismatched.len())]
    WeightKeys {
        /// The weight file (or a name such as `<memory>`).
        path: String,
        /// Keys the module needs that the file lacks (sorted).
        missing: Vec<String>,
        /// Keys of the file the module does not use (sorted).
        unexpected: Vec<String>,
        /// "key: file shape vs module shape" for tensors whose shapes differ.
        mismatched: Vec<String>,
    },
    /// A weight file could not be read or has an unknown extension.
    #[error("cannot read weights {path}: {reason}")]
    WeightFile {
        /// The weight file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, LayerError>;

/// Builds a [`LayerError::Shape`] error.
pub(crate) fn shape_err(op: &'static str, arg: &'static str, expected: impl Into<String>, got: &[usize]) -> LayerError {
    LayerError::Shape { op, arg, expected: expected.into(), got: got.to_vec() }
}

/// Checks that `t` has rank `rank`; returns its dims.
pub(crate) fn check_rank<'a>(op: &'static str, arg: &'static str, t: &'a candle_core::Tensor, rank: usize, expected: &str) -> Result<&'a [usize]> {
    let d = t.dims();
    if d.len() != rank {
        return Err(shape_err(op, arg, expected, d));
    }
    Ok(d)
}

/// Builds a [`LayerError::Config`] error.
pub(crate) fn config_err(what: &'static str, reason: impl Into<String>) -> LayerError {
    LayerError::Config { what, reason: reason.into() }
}
