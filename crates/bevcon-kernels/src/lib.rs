//! Fast CPU kernels for bevcon's training on candle 0.11 (issue 6), as candle custom ops.
//!
//! Every op is a free function on candle [`Tensor`](candle_core::Tensor)s with candle's /
//! PyTorch's semantics, and dispatches on the input's device and dtype: on CPU with f32/f64 it
//! runs a fused kernel (a `CustomOp` whose backward calls further CPU kernels), elsewhere (CUDA,
//! Metal, other dtypes) the `*_composed` twin built from ordinary candle ops. Tests run both
//! paths on CPU and check they agree, and check gradients against finite differences (f64).
//!
//! | op | function | CPU kernel |
//! |---|---|---|
//! | 2-D convolution (any stride, padding, dilation, groups, size; bias optional) | [`conv2d`] / [`conv2d_composed`] | tiled im2col + `gemm` forward; input gradient by GEMM + col2im (or, for stride 1, a flipped-kernel forward conv); weight gradient by GEMM; parallel over images |
//! | BatchNorm (training: batch statistics + PyTorch's running update; eval: running statistics) | [`batch_norm`] / [`batch_norm_composed`] | one statistics pass + one normalisation pass; fused backward (dx, dweight, dbias) |
//! | `relu(batch_norm(x) [+ residual])` | [`batch_norm_relu`] / [`batch_norm_relu_composed`] | the same kernel with the add and ReLU fused in (forward and backward) |
//! | GroupNorm | [`group_norm`] / [`group_norm_composed`] | per-(sample, group) fused forward / backward |
//! | LayerNorm over the last dim | [`layer_norm`] / [`layer_norm_composed`] | per-row fused forward / backward |
//! | ReLU (PyTorch's gradient: 0 at 0) | [`relu`] / [`relu_composed`] | one pass forward, one pass backward |
//! | 2-D max pooling (ResNet's 3x3 / 2 / 1 included) | [`max_pool2d`] / [`max_pool2d_composed`] | arg-max forward, scatter backward |
//! | AdamW (same update as `candle_nn::AdamW`) | [`AdamW`] | one in-place pass per parameter; moments readable / restorable |
//!
//! The conv op fixes candle's stride-2 backward for inputs whose H and W differ in parity (the
//! composed path avoids it too: it pads explicitly and crops to exact sizes).
//!
//! Threads: rayon's global pool (`RAYON_NUM_THREADS`); convolutions run images in parallel with
//! single-threaded GEMMs when the batch has at least as many images as threads, else one image
//! at a time with `gemm`'s own rayon parallelism. The `avx512` feature turns on `gemm`'s
//! AVX-512 micro-kernels (runtime-detected). `BEVCON_PROFILE=1` (or `BEVCON_KERNELS_PROFILE=1`) enables the one
//! profiler's timers ([`profile`]: per-op here, per-module in the models; [`profile_take`]).
//!
//! [`with_composed_ops`] makes the dispatching ops take the composed path on the calling thread
//! (tests of whole networks on both paths; benchmarks).
//!
//! All fallible functions return [`Result`] with [`KernelError`], which converts into and from
//! `candle_core::Error`.
//!
//! ```
//! use candle_core::{DType, Device, Tensor, Var};
//! # fn main() -> Result<(), bevcon_kernels::KernelError> {
//! let x = Tensor::randn(0f32, 1.0, (2, 3, 9, 8), &Device::Cpu)?;
//! let w = Var::from_tensor(&Tensor::randn(0f32, 0.1, (4, 3, 3, 3), &Device::Cpu)?)?;
//! let y = bevcon_kernels::conv2d(&x, w.as_tensor(), None, 2, 1, 1, 1)?; // (2, 4, 5, 4)
//! let y = bevcon_kernels::batch_norm_relu(&y, None, None, None, bevcon_kernels::BatchNormMode::TRAIN, None)?;
//! let grads = y.sum_all()?.backward()?;
//! assert_eq!(grads.get(w.as_tensor()).map(|g| g.dims().to_vec()), Some(vec![4, 3, 3, 3]));
//! # let _ = DType::F32;
//! # Ok(())
//! # }
//! ```

mod act;
mod conv;
pub mod error;
mod norm;
mod optim;
pub mod profile;
mod util;

pub use act::{max_pool2d, max_pool2d_composed, relu, relu_composed};
pub use conv::{conv2d, conv2d_composed};
pub use error::{KernelError, Result};
pub use norm::{
    batch_norm, batch_norm_composed, batch_norm_relu, batch_norm_relu_composed, group_norm, group_norm_composed, layer_norm, layer_norm_composed, BatchNormMode,
    RunningStats, without_running_updates,
};
pub use optim::{AdamW, AdamWParams};
pub use profile::{profile_enabled, profile_take};
pub use util::with_composed_ops;
