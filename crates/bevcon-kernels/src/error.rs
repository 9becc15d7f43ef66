//! Typed errors of the kernels crate.

use candle_core::DType;
use thiserror::Error;

/// Every fallible public function of this crate returns this error.
///
/// It converts into [`candle_core::Error`] (`?` works inside functions returning
/// `candle_core::Result`), and a [`candle_core::Error`] converts into it.
#[derive(Debug, Error)]
pub enum KernelError {
    /// An error raised by candle itself (device, dtype, shape arithmetic inside an op).
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// An input tensor does not have the shape the op expects.
    #[error("{op}: expected {arg} of shape {expected}, got {got:?}")]
    Shape {
        /// The op that checked the shape.
        op: &'static str,
        /// The argument name.
        arg: &'static str,
        /// The expected shape, in words.
        expected: String,
        /// The dims actually received.
        got: Vec<usize>,
    },
    /// An input tensor has the wrong dtype (all tensor arguments of an op share one dtype).
    #[error("{op}: expected {arg} of dtype {expected:?}, got {got:?}")]
    DType {
        /// The op that checked the dtype.
        op: &'static str,
        /// The argument name.
        arg: &'static str,
        /// The dtype required.
        expected: DType,
        /// The dtype received.
        got: DType,
    },
    /// Tensor arguments live on different devices.
    #[error("{op}: {arg} is not on the device of the input")]
    Device {
        /// The op that checked the device.
        op: &'static str,
        /// The argument name.
        arg: &'static str,
    },
    /// A scalar parameter is invalid (stride 0, groups not dividing the channels, ...).
    #[error("{op}: invalid parameter: {reason}")]
    Param {
        /// The op that checked the parameter.
        op: &'static str,
        /// Why it is rejected.
        reason: String,
    },
    /// A kernel reached a state its callers were supposed to rule out (a bug in this crate).
    #[error("{op}: internal error: {reason}")]
    Internal {
        /// The kernel.
        op: &'static str,
        /// What went wrong.
        reason: String,
    },
}

impl From<KernelError> for candle_core::Error {
    fn from(e: KernelError) -> Self {
        match e {
            KernelError::Candle(c) => c,
            other => candle_core::Error::wrap(other),
        }
    }
}

/// `Result` with [`KernelError`].
pub type Result<T> = std::result::Result<T, KernelError>;

pub(crate) fn shape_err(op: &'static str, arg: &'static str, expected: impl Into<String>, got: &[usize]) -> KernelError {
    KernelError::Shape { op, arg, expected: expected.into(), got: got.to_vec() }
}

pub(crate) fn param_err(op: &'static str, reason: impl Into<String>) -> KernelError {
    KernelError::Param { op, reason: reason.into() }
}

pub(crate) fn internal_err(op: &'static str, reason: impl Into<String>) -> KernelError {
    KernelError::Internal { op, reason: reason.into() }
}
