//! Fast CPU kernels for bevcon (placeholder docs, replaced below).
mod act;
mod conv;
pub mod error;
mod norm;
mod optim;
mod profile;
mod util;

pub use conv::{conv2d, conv2d_composed};
pub use error::{KernelError, Result};
pub use norm::{batch_norm, batch_norm_composed, batch_norm_relu, batch_norm_relu_composed, BatchNormMode, group_norm, group_norm_composed, layer_norm, layer_norm_composed, RunningStats};
pub use act::{max_pool2d, max_pool2d_composed, relu, relu_composed};
pub use profile::{profile_enabled, profile_take};
pub use optim::{AdamW, AdamWParams};
