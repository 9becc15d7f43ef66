//! Differentiable building blocks shared by the BEVCon core and the detector families.
//!
//! Every op is composed from candle ops whose backward is correct (see `shared/spec/candle.md`
//! for the traps this crate avoids), so it runs on any candle device and any float dtype.
// `usize::is_multiple_of` needs Rust 1.87; the workspace supports 1.85.
#![allow(clippy::manual_is_multiple_of)]
#![warn(missing_docs)]

pub mod error;
pub mod ops;
pub mod sampling;
pub mod deform_attn;
pub mod roi_align;

pub use error::{LayerError, Result};
pub mod losses;
pub mod contrastive;
pub mod norm;
pub mod conv;
pub mod dcn;
pub mod weights;
pub mod resnet;
pub mod fpn;
pub mod cpu_kernels;
