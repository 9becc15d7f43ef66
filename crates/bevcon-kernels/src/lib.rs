//! Fast CPU kernels for bevcon (placeholder docs, replaced below).
mod conv;
pub mod error;
mod util;

pub use conv::{conv2d, conv2d_composed};
pub use error::{KernelError, Result};
