//! The training input pipeline: camera rigs, augmentation, contrastive pairs, the parallel
//! loader, and sample rendering.
//!
//! - [`config`]: serde configs (`deny_unknown_fields`), BEVDet's ranges as defaults.
//! - [`augment`]: image-augmentation matrices (resize, crop, flip, rotate; 3x3, original pixel
//!   -> augmented pixel), BEV augmentation (rotation, scale, flips; 4x4) and their draws.
//! - [`photometric`]: the mmdet-like colour distortion as one affine colour map.
//! - [`image`]: JPEG decode and the one-pass inverse-mapped bilinear warp.
//! - [`rig`]: [`CameraRig`] / [`CameraCalib`] (intrinsics, camera -> augmented BEV, image
//!   augmentation, augmented BEV -> augmented image).
//! - [`pair`]: planning a sample's views (one, or two for BEVCon's pair), boxes in each view's
//!   BEV frame and their 2D boxes ([`box_2d`]).
//! - [`loader`]: the prefetching, deterministic, resumable [`Loader`] and its [`Batch`].
//! - [`render`]: one PNG of a sample (six cameras with wireframes, BEV panel with lidar).
//!
//! All geometry is in the BEV frame of the crate docs; with BEV augmentation, in the augmented
//! BEV frame `bev_aug * p`.

pub mod augment;
pub mod bench;
pub mod config;
pub mod depth;
pub mod error;
pub mod image;
pub mod loader;
pub mod pair;
pub mod photometric;
pub mod render;
pub mod rig;

pub use augment::{AugKey, BevAug, ImageAugParams, Stream};
pub use config::{BevAugConfig, Box2dConfig, GtConfig, ImageAugConfig, LoaderConfig, NormalizeConfig, PhotometricConfig, PipelineConfig};
pub use error::{PipelineError, PipelineResult};
pub use image::{PackedImage, RgbImage8};
pub use loader::{Batch, BatchIter, BatchView, ImageBatch, Loader};
pub use pair::{box_2d, box_2d_full, boxes_2d, plan_sample, select_gt_boxes, Box2dTarget, GtBox, SampleMeta, SamplePlan, ViewPlan};
pub use photometric::ColorAffine;
pub use rig::{CameraCalib, CameraRig};
