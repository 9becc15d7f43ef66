//! # bevcon-core
//!
//! What every detector family implements and what BEVCon adds on top, independent of any
//! family and of any file format:
//!
//! - [`rig`]: the camera rig and the BEV grid in tensor form;
//! - [`view`]: the [`view::ViewTransform`] trait (image features + rig (+ history) -> dense
//!   BEV maps per layer, or sparse instance features per layer) and box probes;
//! - [`detector`]: the [`detector::ImageEncoder`], [`detector::DetectionHead`] and
//!   [`detector::Detector`] traits (losses for training, boxes for inference);
//! - [`targets`]: ground truth in the augmented BEV frame and 2D boxes per camera;
//! - [`instance`]: BEVCon's Instance Feature Contrast (BEV box pooling, multi-layer loss);
//! - [`perspective`]: BEVCon's Perspective Regional Contrast (scale-aware 2D box pooling);
//! - [`ema`]: the EMA twin of the image encoder;
//! - [`bevcon`]: the joint model (config, projection heads, `L_det + lambda_in L_in + lambda_pers L_pers`).
//!
//! The crate knows no family (BEVDet, BEVFormer and Sparse4D implement its traits in their own
//! crates) and no file format (it sees tensors and typed structs, never nuScenes files).

pub mod bevcon;
pub mod detector;
pub mod ema;
pub mod error;
pub mod instance;
pub mod perspective;
pub mod rig;
pub mod targets;
pub mod view;

pub use error::{CoreError, Result};
