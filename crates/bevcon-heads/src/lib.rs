//! # bevcon-heads
//!
//! The detection layer every family shares, below the families and above the layers:
//!
//! - [`assign`]: the Hungarian assigner of set-prediction heads (focal + L1 costs, `lsap`);
//! - [`aux_perspective`]: the supervised perspective head on image features (projected-centre
//!   heatmaps and log depth per camera from the rig; not the core's perspective contrast);
//! - [`box_code`]: the 10-value box code `[cx, cy, log w, log l, cz, log h, sin, cos, vx, vy]`
//!   and the host-side target rows;
//! - [`encoder`]: the ResNet + FPN image encoder (`img_backbone.`, `img_neck.`) as a core
//!   `ImageEncoder`;
//! - [`gaussian`]: CenterNet's Gaussian radius and heatmap drawing;
//! - [`decode`]: the decoding settings ([`decode::DecodeConfig`]) and rotated BEV IoU / NMS;
//! - [`set`]: set prediction (per-layer Hungarian-matched focal + L1 losses, NMS-free top-k
//!   decoding) for DETR-style heads;
//! - [`center`]: the dense CenterPoint head ([`center::CenterHead`]) with task groups, its own
//!   config section ([`center::CenterHeadConfig`]) and build spec ([`center::CenterHeadSpec`]).
//!
//! Invariants: it knows no family and no file format; a head is built from its own config and
//! the facts the family gives it (input channels, BEV grid, classes, code weights, decoding),
//! never from a family's config; detections hold the gravity centre, like the targets.

pub mod assign;
pub mod aux_perspective;
pub mod box_code;
pub mod center;
pub mod decode;
pub mod encoder;
pub mod error;
pub mod gaussian;
pub mod set;

pub use center::{CenterHead, CenterHeadConfig, CenterHeadSpec, HmNormalizer};
pub use decode::DecodeConfig;
pub use error::{HeadsError, Result};

/// The detection classes in label order (`Detection::label`, `BoxTargets::labels`): the
/// devkit's order, as `bevcon_data::boxes::DetectionClass::ALL` (the CLI checks they agree).
pub const CLASS_NAMES: [&str; 10] = ["car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier"];
