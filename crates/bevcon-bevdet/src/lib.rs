//! # bevcon-bevdet
//!
//! The BEVDet family (BEVDet, BEVDet4D; `shared/spec/families.md`, "BEVDet") on bevcon-core's
//! traits:
//!
//! - the image encoder: the shared ResNet + FPN encoder (`bevcon_heads::encoder`), here ResNet
//!   C4 + C5 and BEVDet's CustomFPN (FPN with `out_ids`), built by [`build_encoder`];
//! - [`view`]: the LSS view transform ([`LssView`]): depth net, frustum geometry from the rig,
//!   voxel pooling (`bevcon_layers::voxel_pool`), the lifted map as the one layer BEVCon's
//!   instance contrast pools from;
//! - [`model`]: the BEV encoder (CustomResNet + FPN-LSS, `bevcon_layers`), the CenterPoint head
//!   (`bevcon_heads::CenterHead` with BEVDet's six task groups), BEVDet4D's adjacent frames, and
//!   the [`BevDet`] detector;
//! - [`config`]: [`BevDetConfig`], the `model.bevdet` YAML section.
//!
//! Parameter names follow the public BEVDet checkpoints (`img_backbone.`, `img_neck.`,
//! `img_view_transformer.depth_net.`, `img_bev_encoder_backbone.layers.0.0.conv1.weight`,
//! `img_bev_encoder_neck.conv.0.weight`, `pts_bbox_head.task_heads.0.heatmap.1.bias`, ...).
//! It does not know other families or files.

pub mod bev_encoder;
pub mod config;
pub mod error;
pub mod model;
pub mod view;

pub use config::BevDetConfig;
pub use error::{BevDetError, Result};
pub use bev_encoder::BevEncoder;
pub use model::{build_encoder, BevDet, BevDetHead};
pub use view::LssView;
