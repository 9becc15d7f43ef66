//! # bevcon-bevformer
//!
//! The BEVFormer family (`shared/spec/families.md`, "BEVFormer") on bevcon-core's traits:
//!
//! - [`image`]: the shared ResNet + FPN image encoder (`bevcon_heads::encoder`) from the config
//!   ([`build_encoder`]);
//! - [`view`]: learned BEV queries, positional/camera/level embeddings and the encoder of
//!   [`encoder`] (TSA -> LN -> SCA -> LN -> FFN -> LN), every layer's BEV returned;
//! - [`detr_head`]: DETR decoder ([`decoder`]) with iterative box refinement, per-layer branches,
//!   Hungarian-matched (`bevcon_heads::assign`) focal + L1 losses and NMS-free decoding (the box code of
//!   `bevcon_heads::box_code`);
//! - [`aux_heatmap`]: the optional dense BEV centre-heatmap loss (off by default);
//! - the optional dense CenterPoint head (`head: center`) instead of the DETR head is
//!   `bevcon_heads::CenterHead`, built from `center_head` ([`BevFormerConfig::center_spec`]);
//! - the optional perspective head on the image features (projected-centre heatmaps and depth
//!   per camera; off by default) is `bevcon_heads::aux_perspective`;
//! - [`model`]: the [`BevFormer`] detector with the temporal queue (`Detector::history`);
//! - [`config`]: [`BevFormerConfig`], the `model.bevformer` YAML section;
//! - per-module forward timers: the workspace's one profiler, `bevcon_kernels::profile`.
//!
//! Parameter names follow the reference checkpoint (`img_backbone.`, `img_neck.`,
//! `pts_bbox_head.transformer.encoder.layers.0.attentions.0.sampling_offsets.weight`, ...).

pub mod attention;
pub mod aux_heatmap;
pub mod config;
pub mod decoder;
pub mod detr_head;
pub mod encoder;
pub mod error;
pub mod geometry;
pub mod image;
pub mod model;
pub mod view;

pub use config::BevFormerConfig;
pub use error::{BevFormerError, Result};
pub use detr_head::DetrHead;
pub use image::build_encoder;
pub use model::{BevFormer, BevHead};
pub use view::BevFormerView;
