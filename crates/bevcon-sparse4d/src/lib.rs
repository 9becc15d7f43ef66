//! # bevcon-sparse4d
//!
//! The Sparse4D family (v1, single frame; `shared/spec/families.md`, "Sparse4D v1") on
//! bevcon-core's traits:
//!
//! - the image encoder: the shared ResNet + FPN encoder (`bevcon_heads::encoder`), here
//!   ResNet-101 caffe with DCNv2 in stages 3-4 and an FPN of 4 levels, built by
//!   [`build_encoder`];
//! - [`anchor`]: the anchor encoder, keypoints, projection into the cameras;
//! - [`aggregation`]: deformable feature aggregation (`bevcon_layers::deform_agg`) and the depth
//!   re-weighting module with its loss;
//! - [`decoder`]: one decoder layer (self-attention, aggregation, FFN, norms, refinement) and
//!   the classification branch;
//! - [`view`]: the instance bank and the decoder as the core's `ViewTransform` (sparse
//!   instances per layer), answering BEVCon's box probes;
//! - [`head`]: per-layer Hungarian matching, focal + L1 losses, top-k decoding;
//! - [`denoising`]: the optional denoising queries of training (not Sparse4D v1: v3's instance
//!   denoising, single frame; off by default);
//! - [`image_queries`]: the optional image-guided queries (not Sparse4D v1: Far3D / MV2D's
//!   idea; the perspective head's heatmap peaks lifted by its depth replace the last anchors;
//!   off by default);
//! - [`model`]: the [`Sparse4d`] detector; [`config`]: [`Sparse4dConfig`], the `model.sparse4d`
//!   YAML section.
//!
//! Parameter names follow the public Sparse4D v1 checkpoints (`img_backbone.`, `img_neck.`,
//! `head.instance_bank.anchor`, `head.anchor_encoder.pos_fc.0.weight`,
//! `head.layers.2.weights_fc.weight`, `head.layers.6.cls_layers.6.bias`,
//! `head.depth_module.depth_fc.2.weight`, ...). It does not know other families or files.

pub mod aggregation;
pub mod anchor;
pub mod config;
pub mod decoder;
pub mod denoising;
pub mod error;
pub mod head;
pub mod image_queries;
pub mod model;
pub mod view;

pub use config::Sparse4dConfig;
pub use error::{Result, Sparse4dError};
pub use head::Sparse4dHead;
pub use model::{build_encoder, Sparse4d};
pub use view::Sparse4dView;
