//! Differentiable building blocks shared by the BEVCon core and the detector families.
//!
//! Every op has a path composed from candle ops whose backward is correct (see
//! `shared/spec/candle.md` for the traps this crate avoids), so it runs on any candle device and
//! any float dtype. On the CPU the hot ops run fused kernels automatically: deformable attention,
//! RoI Align and grid sampling from [`cpu_kernels`], LSS voxel pooling in [`voxel_pool`];
//! convolution, BatchNorm (+ residual + ReLU), LayerNorm, ReLU and max pooling from
//! `bevcon_kernels` (GEMM convolution, fused normalisation).
//! The composed versions stay public and the tests check both paths agree, whole ResNet / FPN
//! networks included (`bevcon_kernels::with_composed_ops`).
//!
//! | module | what |
//! |---|---|
//! | [`ops`] | layer norm, softmax / log-softmax, nearest / bilinear resize, k x k max pool, ReLU, conv2d with a working stride-2 backward |
//! | [`sampling`] | `gather_bilinear` (bilinear gather from a flattened table), `grid_sample` |
//! | [`deform_attn`] | `ms_deform_attn` (mmcv `multi_scale_deformable_attn_pytorch` semantics) |
//! | [`roi_align`] | `roi_align` (torchvision), `roi_align_rotated` (mmcv), `RoiAlignConfig` |
//! | [`losses`] | sigmoid focal, Gaussian focal, L1, smooth L1, `weight_reduce` (mmdet semantics) |
//! | [`contrastive`] | BEVCon Eq. 1 loss and InfoNCE, frame / batch negatives |
//! | [`dropout`] | dropout with masks from a ChaCha8 stream keyed by (seed, step, call) inside a `seeded_dropout` scope |
//! | [`norm`] | `BatchNorm2d` (PyTorch running statistics as `Var` buffers), `LayerNorm` |
//! | [`conv`] | `Conv2d` module |
//! | [`dcn`] | `deform_conv2d`, `ModulatedDeformConv2d` (DCNv2, mmcv names) |
//! | [`resnet`] | `ResNet` 18/34/50/101 (torchvision names), `BevResNet` (BEVDet BEV encoder) |
//! | [`fpn`] | `Fpn` (mmdet FPN, BEVDet CustomFPN via `out_ids`), `FpnLss` (BEVDet BEV neck) |
//! | [`weights`] | `.safetensors` / `.pth` reading, strict key checks, loading into a `VarMap` |
//! | [`cpu_kernels`] | the fused CPU kernels behind `ms_deform_attn` and `roi_align` |
//! | [`voxel_pool`] | LSS voxel pooling (BEVPool v2): `VoxelGrid`, `VoxelPoolPlan` (ranks from the frustum), `voxel_pool` (fused CPU kernel), `voxel_pool_composed` |
//! | [`error`] | `LayerError`, `Result` |
// `usize::is_multiple_of` needs Rust 1.87; the workspace supports 1.85.
#![allow(clippy::manual_is_multiple_of)]
#![warn(missing_docs)]

pub mod contrastive;
pub mod conv;
pub mod cpu_kernels;
pub mod dcn;
pub mod deform_agg;
pub mod deform_attn;
pub mod dropout;
pub mod error;
pub mod fpn;
pub mod losses;
pub mod nn;
pub mod norm;
pub mod ops;
pub mod resnet;
pub mod roi_align;
pub mod sampling;
pub mod voxel_pool;
pub mod weights;

pub use error::{LayerError, Result};
