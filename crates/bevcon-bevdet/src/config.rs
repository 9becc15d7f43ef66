//! The model configuration of the BEVDet family ([`BevDetConfig`]), separate from the modules.
//! It is the `model.bevdet` section of the project's YAML files; every default is the reference
//! BEVDet-R50 value (`shared/spec/families.md`, "BEVDet"; where the spec is silent, the public
//! BEVDet implementation's `bevdet-r50` config, as docs/bevdet.md says key by key).

use bevcon_core::rig::BevGrid;
use bevcon_heads::center::{CenterHeadSpec, HmNormalizer, NUSCENES_TASK_GROUPS};
use bevcon_heads::decode::RotatedNmsConfig;
use bevcon_layers::fpn::{ExtraConvs, FpnConfig, FpnLssConfig};
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::{BevResNetConfig, ResNetConfig, ResNetStyle};
use bevcon_layers::voxel_pool::VoxelGrid;
use serde::{Deserialize, Serialize};

use crate::error::{config_err, Result};

pub use bevcon_heads::aux_perspective::AuxPerspectiveConfig;
pub use bevcon_heads::box_code::CODE_SIZE;
pub use bevcon_heads::center::CenterHeadConfig;
pub use bevcon_heads::decode::DecodeConfig;

/// The whole model: image encoder, LSS view transform, BEV encoder, CenterPoint head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevDetConfig {
    /// Image backbone (`img_backbone.*`). Default: ResNet-50, C4 + C5 (`out_indices: [2, 3]`),
    /// nothing frozen, trainable BN.
    #[serde(default = "r50_backbone")]
    pub img_backbone: ResNetConfig,
    /// Image neck (`img_neck.*`): BEVDet's CustomFPN (1x1 laterals to 512, C5 nearest-upsampled
    /// onto C4, one 3x3 conv: `out_ids: [0]`), 512 channels at stride 16.
    #[serde(default = "r50_neck")]
    pub img_neck: FpnConfig,
    /// Cameras per sample. Default 6.
    #[serde(default = "d6")]
    pub num_cams: usize,
    /// Expected padded network input `[height, width]`; when set, forward checks the rig's
    /// `image_hw` against it. Default `[256, 704]`.
    #[serde(default = "default_input_hw")]
    pub input_hw: Option<[usize; 2]>,
    /// The BEV voxel grid and the depth bins (BEVDet's `grid_config`).
    #[serde(default)]
    pub grid: GridConfig,
    /// The LSS view transform (`img_view_transformer.*`).
    #[serde(default)]
    pub img_view_transformer: ViewTransformerConfig,
    /// Adjacent (previous key) frames whose BEV maps are concatenated to the current one before
    /// the BEV encoder: 0 = BEVDet, 1 = BEVDet4D (the reference's `multi_adj_frame_id_cfg = (1,
    /// 2, 1)`). Their maps are computed without gradient (eval mode), lifted with their own
    /// rigs composed with the ego motion to the current BEV frame, so they land aligned on the
    /// current grid (BEVDet's `align_after_view_transfromation=False`). A missing adjacent frame
    /// (the first of a scene) is the current frame's map, detached, as the reference does.
    /// Default 0.
    #[serde(default)]
    pub num_adj: usize,
    /// BEV encoder backbone (`img_bev_encoder_backbone.*`): BEVDet's CustomResNet of basic
    /// blocks, no stem. Default `[2, 2, 2]` blocks, stride 2 each, 128 / 256 / 512 channels
    /// from 64 input channels (`in_channels` must be `img_view_transformer.out_channels * nz *
    /// (num_adj + 1)`).
    #[serde(default = "r50_bev_backbone")]
    pub img_bev_encoder_backbone: BevResNetConfig,
    /// BEV encoder neck (`img_bev_encoder_neck.*`): FPN-LSS, concat(stage 0, 4x bilinear stage
    /// 2) -> two 3x3 convs -> 2x bilinear -> 3x3 + 1x1 to 256 channels on the BEV grid.
    #[serde(default = "r50_bev_neck")]
    pub img_bev_encoder_neck: FpnLssConfig,
    /// The CenterPoint head (`pts_bbox_head.*`). Default BEVDet's: six task groups, min radius 2,
    /// no max-pool NMS, per-task rotated NMS with the class-wise scale factors (IoU 0.2, 83 boxes
    /// per task), circle NMS (1 m) for barriers.
    #[serde(default = "bevdet_center_head")]
    pub center_head: CenterHeadConfig,
    /// Classes (nuScenes detection classes, bevcon's order). Default 10.
    #[serde(default = "d10")]
    pub num_classes: usize,
    /// Per-value weights of the box code `[dx, dy, z, log w, log l, log h, sin, cos, vx, vy]`.
    /// Default `[1]*8 + [0.2, 0.2]`.
    #[serde(default = "default_code_weights")]
    pub code_weights: Vec<f64>,
    /// Decoding. Default top-500, score > 0.1, centre range +-61.2 m (xy) / +-10 m (z).
    #[serde(default = "bevdet_decode")]
    pub decode: DecodeConfig,
    /// The layers of the scene representation BEVCon's instance contrast pools from: `lss` (the
    /// lifted map alone, the paper's "BEV representation attained from projections"; the BEV
    /// encoder is then the head's) or `lss_and_bev_encoder` (the lifted map, the BEV encoder's
    /// stages and its output, as the layers of BEVCon's multi-layer weighting; the view
    /// transform then runs the BEV encoder, and the layers differ in channels and resolution, so
    /// `bevcon.ins.share_proj` must be false). The parameters are the same either way. Default
    /// `lss`.
    #[serde(default)]
    pub contrast_layers: ContrastLayers,
    /// Auxiliary perspective supervision of the image features (projected-centre heatmaps and
    /// depth per camera from the rig, `bevcon_heads::aux_perspective`; the BEVFormer synthetic
    /// job's; not in the reference). Default off.
    #[serde(default)]
    pub aux_perspective: AuxPerspectiveConfig,
    /// Depth supervision from lidar (BEVDepth's; off in the reference BEVDet configs, beyond
    /// the paper). Needs the batch's lidar depth, which the CLI then asks the data pipeline for.
    #[serde(default)]
    pub depth_supervision: DepthSupervisionConfig,
}

/// Depth supervision of the depth distribution (loss term `depth`): the LIDAR_TOP points seen
/// by each augmented camera give each feature cell the smallest depth among the points in its
/// `downsample x downsample` pixels, its bin `floor((d - first) / step)` (cells without a point,
/// or with a depth outside the bins, have no target), and the loss is `weight x` the binary
/// cross-entropy between the predicted distribution and the one-hot bin, summed over the bins,
/// averaged over the cells with a target (BEVDepth's / BEVDet's `get_depth_loss`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthSupervisionConfig {
    /// Whether the term exists. Default false (the reference BEVDet).
    #[serde(default)]
    pub enabled: bool,
    /// Its weight. Default 3.0 (BEVDet's depth configs' `loss_depth_weight`).
    #[serde(default = "p3")]
    pub weight: f64,
}

impl Default for DepthSupervisionConfig {
    fn default() -> Self {
        Self { enabled: false, weight: 3.0 }
    }
}

fn p3() -> f64 {
    3.0
}

/// What BEVCon's instance contrast pools from (`model.bevdet.contrast_layers`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContrastLayers {
    /// The lifted (LSS) map: one layer. The default.
    #[default]
    Lss,
    /// The lifted map, the BEV encoder's stages and its output.
    LssAndBevEncoder,
}

/// BEVDet's `grid_config`: `[lower, upper, step]` per axis, metres, and the depth bins.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridConfig {
    /// Default `[-51.2, 51.2, 0.8]` (128 columns).
    #[serde(default = "default_xy")]
    pub x: [f64; 3],
    /// Default `[-51.2, 51.2, 0.8]` (128 rows).
    #[serde(default = "default_xy")]
    pub y: [f64; 3],
    /// Default `[-5, 3, 8]` (one z bin).
    #[serde(default = "default_z")]
    pub z: [f64; 3],
    /// Depth bins `[first, end, step]`: depths `first, first + step, ... < end`. Default
    /// `[1, 60, 1]` (59 bins, 1..59 m).
    #[serde(default = "default_depth")]
    pub depth: [f64; 3],
}

impl Default for GridConfig {
    fn default() -> Self {
        Self { x: default_xy(), y: default_xy(), z: default_z(), depth: default_depth() }
    }
}

/// Where the frustum's pixel coordinates sit on the network input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrustumPixels {
    /// BEVDet's: `linspace(0, W - 1, fW)` and `linspace(0, H - 1, fH)` over the network input
    /// (first and last feature cell at the image's first and last pixel). The default.
    #[default]
    Linspace,
    /// The feature cells' centres, `(i + 0.5) * stride - 0.5` (not the reference).
    Centres,
}

/// The LSS view transform.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewTransformerConfig {
    /// Context channels C lifted per depth bin (`numC_Trans`). Default 64.
    #[serde(default = "d64")]
    pub out_channels: usize,
    /// Stride of the image features it reads (`downsample`). Default 16.
    #[serde(default = "d16")]
    pub downsample: usize,
    /// Frustum pixel placement. Default `linspace` (BEVDet).
    #[serde(default)]
    pub frustum: FrustumPixels,
    /// How the frustum points of a BEV cell combine. Default `sum` (BEVDet's voxel pooling). Not
    /// written into a saved config at its default.
    #[serde(default, skip_serializing_if = "VoxelPoolMode::is_sum")]
    pub pool: VoxelPoolMode,
    /// What the depth net reads. Default `features` (BEVDet's 1x1 conv on the image features
    /// alone). Not written into a saved config at its default.
    #[serde(default, skip_serializing_if = "DepthNetInput::is_features")]
    pub depth_input: DepthNetInput,
    /// Height of the road in the BEV frame, metres, for `depth_input: features_and_ground_depth`.
    /// Default 0 (the ego frame: nuScenes' ego origin lies on the ground; in the LiDAR frame it
    /// would be about -1.84). Not written into a saved config at its default.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ground_z: f64,
    /// A diagnostic, not a model (BEVDepth's ablation with ground-truth depth): every feature
    /// cell that has a lidar depth target (`depth_supervision`'s rule: the nearest lidar point in
    /// the cell, binned) lifts with the one-hot of that bin instead of its predicted distribution,
    /// in training and at inference; cells without a target keep the prediction. It bounds what a
    /// perfect depth would give the lifting. Needs the batch's lidar depth at training and
    /// inference (`data.pipeline.lidar_depth: true`). Default false; not written into a saved
    /// config at its default.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub depth_oracle: bool,
    /// A residual tower that gives the depth logits a receptive field (BEVDepth's `depth_conv`
    /// idea; not in BEVDet): its D logits are added to the 1x1 depth net's. Default off (0
    /// blocks); not written into a saved config at its default.
    #[serde(default, skip_serializing_if = "DepthTowerConfig::is_off")]
    pub depth_tower: DepthTowerConfig,
}

/// `img_view_transformer.depth_tower`: `reduce` (3x3 conv + BN + ReLU, the depth net's input ->
/// `channels`), `blocks` residual 3x3 basic blocks (`layers.{i}`), `out` (1x1 conv -> D logits,
/// with bias), on the same input as the 1x1 depth net (the features, and with
/// `depth_input: features_and_ground_depth` the ground-depth channels). Its logits are added to
/// the 1x1 net's depth logits before the softmax; the context channels stay the 1x1 net's.
/// Each 3x3 conv widens the receptive field by 2 cells: BEVDepth's depth net has 3 basic blocks
/// (+ ASPP and a deformable conv) where BEVDet has a 1x1 conv, which sees one feature cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthTowerConfig {
    /// Residual basic blocks after `reduce`. Default 0: no tower (BEVDet's 1x1 depth net alone).
    #[serde(default)]
    pub blocks: usize,
    /// The tower's width. Default 0: the neck's output channels.
    #[serde(default)]
    pub channels: usize,
}

impl DepthTowerConfig {
    /// No tower (serde's skip test).
    pub fn is_off(&self) -> bool {
        self.blocks == 0
    }
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Default for ViewTransformerConfig {
    fn default() -> Self {
        Self { out_channels: 64, downsample: 16, frustum: FrustumPixels::Linspace, pool: VoxelPoolMode::Sum, depth_input: DepthNetInput::Features, ground_z: 0.0, depth_oracle: false, depth_tower: DepthTowerConfig::default() }
    }
}

/// What the LSS depth net reads (`img_view_transformer.depth_input`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthNetInput {
    /// BEVDet's: the image features only. A 1x1 conv on translation-equivariant features does
    /// not know where in the image (which ray) a feature cell sits, so it cannot read the depth
    /// that the camera geometry gives every pixel of the road. The default.
    #[default]
    Features,
    /// Not in the reference (in the spirit of BEVDepth's camera-aware depth net, which feeds the
    /// camera parameters to its depth net): the features concatenated with D + 1 channels computed
    /// from the rig per feature cell: the depth at which the cell's ray meets the road
    /// (`ground_z`), as a Gaussian bump over the D depth bins (sigma = one bin), and a flag that
    /// the ray meets the road within the depth range. No learned parameters; no gradient.
    FeaturesAndGroundDepth,
}

impl DepthNetInput {
    /// Whether this is the default `features` (serde's skip test).
    pub fn is_features(&self) -> bool {
        matches!(self, Self::Features)
    }
}

/// How the depth-weighted context of the frustum points in one BEV cell combines
/// (`img_view_transformer.pool`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VoxelPoolMode {
    /// BEVDet's: the sum over the cell's points. A cell's magnitude then follows the number of
    /// frustum points it holds, which falls with the distance from the camera (a cell at 5 m holds
    /// tens of times the points of one at 40 m). The default.
    #[default]
    Sum,
    /// Not in the reference: the sum divided by the number of frustum points the cell holds (a
    /// count fixed by the geometry, not by the depth distribution, so the depth still decides how
    /// much of a pixel's context a cell gets), which makes a cell's magnitude independent of its
    /// distance, as BEVFormer's spatial cross-attention averages over its hits.
    Mean,
}

impl VoxelPoolMode {
    /// Whether this is the default `sum` (serde's skip test).
    pub fn is_sum(&self) -> bool {
        matches!(self, Self::Sum)
    }
}

fn d6() -> usize {
    6
}
fn d10() -> usize {
    10
}
fn d16() -> usize {
    16
}
fn d64() -> usize {
    64
}
fn default_xy() -> [f64; 3] {
    [-51.2, 51.2, 0.8]
}
fn default_z() -> [f64; 3] {
    [-5.0, 3.0, 8.0]
}
fn default_depth() -> [f64; 3] {
    [1.0, 60.0, 1.0]
}
fn default_input_hw() -> Option<[usize; 2]> {
    Some([256, 704])
}
fn default_code_weights() -> Vec<f64> {
    vec![1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2]
}

/// ResNet-50 with C4 and C5 out, nothing frozen, trainable BN (BEVDet-R50).
pub fn r50_backbone() -> ResNetConfig {
    ResNetConfig { depth: 50, out_indices: vec![2, 3], frozen_stages: -1, norm: BatchNormConfig::default(), style: ResNetStyle::Pytorch, ..ResNetConfig::default() }
}

/// CustomFPN `[1024, 2048] -> 512`, one output (BEVDet-R50).
pub fn r50_neck() -> FpnConfig {
    FpnConfig {
        in_channels: vec![1024, 2048],
        out_channels: 512,
        num_outs: 1,
        start_level: 0,
        end_level: -1,
        add_extra_convs: ExtraConvs::None,
        relu_before_extra_convs: false,
        out_ids: Some(vec![0]),
    }
}

/// CustomResNet `[2, 2, 2]` from 64 channels: 128 / 256 / 512 (BEVDet-R50).
pub fn r50_bev_backbone() -> BevResNetConfig {
    BevResNetConfig { in_channels: 64, num_layers: vec![2, 2, 2], num_channels: Some(vec![128, 256, 512]), strides: vec![2, 2, 2], out_indices: vec![0, 1, 2], norm: BatchNormConfig::default() }
}

/// FPN-LSS `128 + 512 -> 256` (BEVDet-R50).
pub fn r50_bev_neck() -> FpnLssConfig {
    FpnLssConfig { in_channels: 640, out_channels: 256, scale_factor: 4, input_feature_index: (0, 2), extra_upsample: 2, norm: BatchNormConfig::default() }
}

/// BEVDet's class-wise scale-NMS factors in label order (car, truck, bus, trailer,
/// construction_vehicle, pedestrian, motorcycle, bicycle, traffic_cone, barrier).
pub const BEVDET_NMS_SCALE: [f64; 10] = [1.0, 0.7, 0.4, 0.55, 0.7, 4.5, 1.0, 1.0, 9.0, 1.1];

/// BEVDet's CenterPoint head: six task groups, `min_radius` 2, no max-pool NMS, rotated NMS
/// (IoU 0.2, 1000 candidates, 83 kept per task) with the scale factors, circle NMS of 1 m for
/// barriers.
pub fn bevdet_center_head() -> CenterHeadConfig {
    CenterHeadConfig {
        share_conv_channels: 64,
        head_conv: 64,
        num_convs: 2,
        min_radius: 2,
        min_overlap: 0.1,
        hm_weight: 1.0,
        bbox_weight: 0.25,
        nms_kernel: 1,
        nms_kernel_per_class: None,
        circle_nms_radius: Some(vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
        rotated_nms: Some(RotatedNmsConfig { iou_threshold: 0.2, pre_max: 1000, post_max: 83, scale_per_class: Some(BEVDET_NMS_SCALE.to_vec()) }),
        upsample: 1,
        size_prior: None,
        task_groups: Some(NUSCENES_TASK_GROUPS.iter().map(|g| g.iter().map(|s| s.to_string()).collect()).collect()),
        hm_normalizer: HmNormalizer::PerTask,
    }
}

/// BEVDet's decoding: at most 500 boxes, score > 0.1, centre range +-61.2 m / +-10 m.
pub fn bevdet_decode() -> DecodeConfig {
    DecodeConfig { max_num: 500, score_threshold: Some(0.1), ..DecodeConfig::default() }
}

impl Default for BevDetConfig {
    /// BEVDet-R50.
    fn default() -> Self {
        Self {
            img_backbone: r50_backbone(),
            img_neck: r50_neck(),
            num_cams: 6,
            input_hw: default_input_hw(),
            grid: GridConfig::default(),
            img_view_transformer: ViewTransformerConfig::default(),
            num_adj: 0,
            img_bev_encoder_backbone: r50_bev_backbone(),
            img_bev_encoder_neck: r50_bev_neck(),
            center_head: bevdet_center_head(),
            num_classes: 10,
            code_weights: default_code_weights(),
            decode: bevdet_decode(),
            contrast_layers: ContrastLayers::Lss,
            aux_perspective: AuxPerspectiveConfig::default(),
            depth_supervision: DepthSupervisionConfig::default(),
        }
    }
}

/// Cells of `[lower, upper, step]` (`None` when not a positive whole number up to 1e-6).
fn cells(a: [f64; 3]) -> Option<usize> {
    let n = (a[1] - a[0]) / a[2];
    (a.iter().all(|v| v.is_finite()) && a[2] > 0.0 && n >= 0.5 && (n - n.round()).abs() < 1e-6).then(|| n.round() as usize)
}

impl BevDetConfig {
    /// BEVDet-R50 (the defaults).
    pub fn r50() -> Self {
        Self::default()
    }

    /// BEVDet4D-R50: BEVDet-R50 with one adjacent frame (the BEV encoder reads 128 channels).
    pub fn bevdet4d_r50() -> Self {
        let mut c = Self { num_adj: 1, ..Self::default() };
        c.img_bev_encoder_backbone.in_channels = 128;
        c
    }

    /// The depth bins (metres).
    pub fn depths(&self) -> Vec<f64> {
        let [a, b, s] = self.grid.depth;
        let mut v = Vec::new();
        if !(s > 0.0 && a.is_finite() && b.is_finite()) {
            return v;
        }
        let mut k = 0usize;
        loop {
            let d = a + k as f64 * s;
            if d >= b - 1e-9 {
                break;
            }
            v.push(d);
            k += 1;
        }
        v
    }

    /// The voxel grid of the pooling (`None` when `grid` is invalid; [`Self::validate`] says
    /// why).
    pub fn voxel_grid(&self) -> Option<VoxelGrid> {
        let g = &self.grid;
        Some(VoxelGrid { x_min: g.x[0], y_min: g.y[0], z_min: g.z[0], dx: g.x[2], dy: g.y[2], dz: g.z[2], nx: cells(g.x)?, ny: cells(g.y)?, nz: cells(g.z)? })
    }

    /// The BEV grid of the maps (row = y, col = x); zero cells when `grid` is invalid.
    pub fn bev_grid(&self) -> BevGrid {
        let g = &self.grid;
        BevGrid { x_min: g.x[0], x_max: g.x[1], y_min: g.y[0], y_max: g.y[1], h: cells(g.y).unwrap_or(0), w: cells(g.x).unwrap_or(0) }
    }

    /// Channels of one frame's lifted map (`out_channels * nz`).
    pub fn lifted_channels(&self) -> usize {
        self.img_view_transformer.out_channels * self.voxel_grid().map_or(1, |v| v.nz)
    }

    /// Strides of the neck's outputs relative to the network input.
    pub fn feature_strides(&self) -> Vec<usize> {
        let first = self.img_backbone.out_indices.get(self.img_neck.start_level).copied().unwrap_or(2);
        let n = self.img_neck.out_ids.as_ref().map_or(self.img_neck.num_outs, |ids| ids.len());
        match &self.img_neck.out_ids {
            Some(ids) => ids.iter().map(|&i| 1usize << (first + 2 + i)).collect(),
            None => (0..n).map(|l| 1usize << (first + 2 + l)).collect(),
        }
    }

    /// Frames per sample the detector reads (the current one and `num_adj` previous ones).
    pub fn queue_length(&self) -> usize {
        self.num_adj + 1
    }

    /// The head's build spec: `center_head`, the BEV neck's channels, the BEV grid, the
    /// classes, `code_weights` and `decode`.
    pub fn center_spec(&self) -> CenterHeadSpec {
        CenterHeadSpec {
            cfg: self.center_head.clone(),
            in_channels: self.img_bev_encoder_neck.out_channels,
            grid: self.bev_grid(),
            num_classes: self.num_classes,
            code_weights: self.code_weights.clone(),
            decode: self.decode.clone(),
        }
    }

    /// Checks the values against each other; names the offending key.
    // `%` rather than `is_multiple_of` (Rust 1.87): the workspace's rust-version is 1.85.
    #[allow(clippy::manual_is_multiple_of)]
    pub fn validate(&self) -> Result<()> {
        for (k, a) in [("grid.x", self.grid.x), ("grid.y", self.grid.y), ("grid.z", self.grid.z)] {
            if cells(a).is_none() {
                return Err(config_err(k, format!("{a:?} must be [lower, upper, step] with step > 0 dividing upper - lower into a whole number of cells")));
            }
        }
        let d = self.grid.depth;
        if !(d.iter().all(|v| v.is_finite()) && d[2] > 0.0 && d[0] > 0.0 && d[1] > d[0]) {
            return Err(config_err("grid.depth", format!("{d:?} must be [first, end, step] with 0 < first < end and step > 0")));
        }
        let vt = &self.img_view_transformer;
        for (k, v) in [("img_view_transformer.out_channels", vt.out_channels), ("img_view_transformer.downsample", vt.downsample), ("num_cams", self.num_cams), ("num_classes", self.num_classes)] {
            if v == 0 {
                return Err(config_err(k, "must be positive"));
            }
        }
        if !vt.ground_z.is_finite() {
            return Err(config_err("img_view_transformer.ground_z", format!("{} must be finite", vt.ground_z)));
        }
        let bb = self.img_backbone.out_channels()?;
        if bb != self.img_neck.in_channels {
            return Err(config_err("img_neck.in_channels", format!("{:?} must equal the backbone's outputs {bb:?}", self.img_neck.in_channels)));
        }
        let strides = self.feature_strides();
        if strides.len() != 1 {
            return Err(config_err("img_neck.out_ids", format!("the LSS view transform reads one feature level; the neck returns {}", strides.len())));
        }
        if strides[0] != vt.downsample {
            return Err(config_err("img_view_transformer.downsample", format!("{} but the neck's output has stride {}", vt.downsample, strides[0])));
        }
        if let Some([h, w]) = self.input_hw {
            if h % vt.downsample != 0 || w % vt.downsample != 0 {
                return Err(config_err("input_hw", format!("{h}x{w} must be divisible by img_view_transformer.downsample {}", vt.downsample)));
            }
        }
        let bev_in = self.lifted_channels() * (self.num_adj + 1);
        let bbk = &self.img_bev_encoder_backbone;
        if bbk.in_channels != bev_in {
            return Err(config_err(
                "img_bev_encoder_backbone.in_channels",
                format!("{} must be img_view_transformer.out_channels x z bins x (num_adj + 1) = {bev_in}", bbk.in_channels),
            ));
        }
        let chans: Vec<usize> = bbk.num_channels.clone().unwrap_or_else(|| (0..bbk.num_layers.len()).map(|i| bbk.in_channels << (i + 1)).collect());
        let neck = &self.img_bev_encoder_neck;
        let (lo, hi) = neck.input_feature_index;
        let outs = &bbk.out_indices;
        let (Some(&slo), Some(&shi)) = (outs.get(lo), outs.get(hi)) else {
            return Err(config_err("img_bev_encoder_neck.input_feature_index", format!("({lo}, {hi}) must index the BEV backbone's {} outputs", outs.len())));
        };
        let (Some(&clo), Some(&chi)) = (chans.get(slo), chans.get(shi)) else {
            return Err(config_err("img_bev_encoder_backbone.out_indices", format!("{outs:?} must index its {} stages", chans.len())));
        };
        if neck.in_channels != clo + chi {
            return Err(config_err("img_bev_encoder_neck.in_channels", format!("{} must be the two stages' {clo} + {chi} = {}", neck.in_channels, clo + chi)));
        }
        // the neck's output must lie on the BEV grid: stride of stage `slo` / extra upsample = 1
        let grid = self.bev_grid();
        let s_lo: usize = bbk.strides.iter().take(slo + 1).product();
        let s_hi: usize = bbk.strides.iter().take(shi + 1).product();
        let up = neck.extra_upsample.max(1);
        if s_lo != up || s_hi != s_lo * neck.scale_factor || grid.h % s_hi != 0 || grid.w % s_hi != 0 {
            return Err(config_err(
                "img_bev_encoder_neck",
                format!(
                    "the BEV neck must return the {}x{} grid: stage {slo} has stride {s_lo} (extra_upsample {up}), stage {shi} stride {s_hi} (scale_factor {}), the grid divisible by {s_hi}",
                    grid.h, grid.w, neck.scale_factor
                ),
            ));
        }
        if self.code_weights.len() != CODE_SIZE {
            return Err(config_err("code_weights", format!("{} values, want {CODE_SIZE}", self.code_weights.len())));
        }
        let w = self.depth_supervision.weight;
        if !(w.is_finite() && w >= 0.0) {
            return Err(config_err("depth_supervision.weight", format!("{w} must be finite and >= 0")));
        }
        self.aux_perspective.validate(strides.len())?;
        self.center_spec().validate()?;
        Ok(())
    }
}
