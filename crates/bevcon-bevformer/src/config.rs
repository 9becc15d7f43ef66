//! The model configuration of the BEVFormer family ([`BevFormerConfig`]), separate from the
//! modules. It is the `model.bevformer` section of the project's YAML files; every default is
//! the reference BEVFormer-tiny value (`shared/spec/families.md`, "BEVFormer").

use bevcon_core::rig::BevGrid;
use bevcon_layers::fpn::{ExtraConvs, FpnConfig};
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::{ResNetConfig, ResNetStyle};
use serde::{Deserialize, Serialize};

use crate::error::{config_err, Result};

pub use bevcon_heads::aux_perspective::AuxPerspectiveConfig;
pub use bevcon_heads::center::CenterHeadConfig;
pub use bevcon_heads::decode::DecodeConfig;
use bevcon_heads::center::CenterHeadSpec;

/// The whole model: backbone, neck, BEV encoder, decoder, loss and decoding.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevFormerConfig {
    /// Image backbone (`img_backbone.*`). Default: ResNet-50, only C5 (`out_indices: [3]`),
    /// `frozen_stages: 1`, frozen BN (tiny).
    #[serde(default = "tiny_backbone")]
    pub img_backbone: ResNetConfig,
    /// Image neck (`img_neck.*`). Default: FPN 2048 -> 256, one level (tiny).
    #[serde(default = "tiny_neck")]
    pub img_neck: FpnConfig,
    /// Channels of the BEV queries, the image features and every attention. Default 256.
    #[serde(default = "d256")]
    pub embed_dims: usize,
    /// Cameras per sample (rows of `cams_embeds`). Default 6.
    #[serde(default = "d6")]
    pub num_cams: usize,
    /// Rows of `level_embeds` (the reference allocates 4 even when one level is used). Default 4.
    #[serde(default = "d4")]
    pub num_feature_levels: usize,
    /// BEV rows (along y). Default 50.
    #[serde(default = "d50")]
    pub bev_h: usize,
    /// BEV columns (along x). Default 50.
    #[serde(default = "d50")]
    pub bev_w: usize,
    /// `[x_min, y_min, z_min, x_max, y_max, z_max]` metres: the BEV grid extent, the pillar
    /// heights and the scaling of predicted centres. Default `[-51.2, -51.2, -5, 51.2, 51.2, 3]`.
    #[serde(default = "default_pc_range")]
    pub pc_range: [f64; 6],
    /// Pillar heights per BEV query (`linspace(0.5, Z - 0.5, n) / Z` of the z range). Default 4.
    #[serde(default = "d4")]
    pub num_points_in_pillar: usize,
    /// Frames per training sample (current + `queue_length - 1` previous frames whose BEV is
    /// computed without gradient in eval mode). 1 switches temporal training off. Default 3.
    #[serde(default = "d3")]
    pub queue_length: usize,
    /// Expected padded network input `[height, width]`; when set, forward checks the rig's
    /// `image_hw` against it. Default `[480, 800]` (1600x900 scaled 0.5, padded to /32).
    #[serde(default = "default_input_hw")]
    pub input_hw: Option<[usize; 2]>,
    /// BEV encoder (TSA -> LN -> SCA -> LN -> FFN -> LN layers).
    #[serde(default)]
    pub encoder: EncoderConfig,
    /// DETR decoder.
    #[serde(default)]
    pub decoder: DecoderConfig,
    /// Object queries. Default 900.
    #[serde(default = "d900")]
    pub num_query: usize,
    /// Classes (nuScenes detection classes, bevcon's order). Default 10.
    #[serde(default = "d10")]
    pub num_classes: usize,
    /// Losses and matching.
    #[serde(default)]
    pub loss: LossConfig,
    /// Decoding.
    #[serde(default)]
    pub decode: DecodeConfig,
    /// Auxiliary dense BEV centre-heatmap loss on the final BEV map (not in the reference;
    /// default off).
    #[serde(default)]
    pub aux_heatmap: AuxHeatmapConfig,
    /// Auxiliary perspective supervision of the image features (projected-centre heatmaps and
    /// depth per camera; not in the reference; default off).
    #[serde(default)]
    pub aux_perspective: AuxPerspectiveConfig,
    /// The detection head on the final BEV map: `detr` (the reference's: object queries, DETR
    /// decoder, Hungarian matching; `decoder`, `num_query`, `loss` apply) or `center` (a dense
    /// CenterPoint head, as BEVDet's; `center_head` applies, with `loss.code_weights` and
    /// `decode`). Default `detr`.
    #[serde(default)]
    pub head: HeadType,
    /// Settings of the dense head (`head: center`; read only then).
    #[serde(default)]
    pub center_head: CenterHeadConfig,
    /// The reference's CAN-bus input: `pts_bbox_head.transformer.can_bus_mlp` (`Linear(18, C/2)`,
    /// ReLU, `Linear(C/2, C)`, ReLU, and `LayerNorm(C)` under `.norm` when `can_bus_norm`)
    /// maps each sample's 18 ego-motion values (`FrameInput::can_bus`) to a vector added to
    /// every BEV query. The reference configs set it (the reference model always has it);
    /// default false: no parameters, no input needed.
    #[serde(default)]
    pub use_can_bus: bool,
    /// The LayerNorm at the end of the CAN-bus MLP (the reference's `can_bus_norm`, default
    /// true). Read only with `use_can_bus`.
    #[serde(default = "default_true")]
    pub can_bus_norm: bool,
}

fn default_true() -> bool {
    true
}

/// Which head decodes the BEV map (`model.bevformer.head`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadType {
    /// BEVFormer's DETR head ([`crate::detr_head::DetrHead`]), the reference.
    #[default]
    Detr,
    /// A dense CenterPoint head (`bevcon_heads::CenterHead`): one heatmap per class and
    /// per-cell box regression on the final BEV map. Not BEVFormer's reference head (BEVDet's
    /// and CenterPoint's): it supervises every BEV cell and needs no matching, so it learns far
    /// faster from scratch.
    Center,
}

/// The auxiliary BEV centre heatmap ([`crate::aux_heatmap`]): a per-cell MLP on the final BEV
/// map predicts one CenterNet Gaussian heatmap per class, trained with the Gaussian focal loss.
/// Not part of the reference BEVFormer (whose head is supervised only through the Hungarian-
/// matched queries); it gives every BEV cell a target, which a backbone trained from scratch on
/// a short schedule needs. Training only unless `propose` (then decoding reads it too).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AuxHeatmapConfig {
    /// Whether the head and its loss exist. Default false (no parameters, no loss term).
    #[serde(default)]
    pub enabled: bool,
    /// Weight of the loss term `aux.hm`. Default 1.0.
    #[serde(default = "p1")]
    pub weight: f64,
    /// Smallest Gaussian radius, in BEV cells. Default 1.
    #[serde(default = "d1")]
    pub min_radius: usize,
    /// CenterNet's `min_overlap` of the radius formula. Default 0.1 (CenterPoint).
    #[serde(default = "p01")]
    pub min_overlap: f64,
    /// Heatmap-proposed queries (two-stage, as Deformable DETR's `as_two_stage`): the decoder's
    /// initial reference points are the `num_query` BEV cells of highest heatmap score (max over
    /// classes, detached) instead of the learned ones, and each query's content adds the final
    /// BEV feature of its cell. Needs `enabled` and `num_query <= bev_h * bev_w`. Used in
    /// training and decoding. Default false.
    #[serde(default)]
    pub propose: bool,
}

impl Default for AuxHeatmapConfig {
    fn default() -> Self {
        Self { enabled: false, weight: 1.0, min_radius: 1, min_overlap: 0.1, propose: false }
    }
}

/// The BEV encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Encoder layers (every layer's BEV is returned). Default 3 (tiny; base 6).
    #[serde(default = "d3")]
    pub num_layers: usize,
    /// Heads of TSA and SCA. Default 8.
    #[serde(default = "d8")]
    pub num_heads: usize,
    /// TSA sampling points per head and queue entry. Default 4.
    #[serde(default = "d4")]
    pub tsa_points: usize,
    /// SCA sampling points per head and level (= offsets per pillar height x pillar heights).
    /// Default 8.
    #[serde(default = "d8")]
    pub sca_points: usize,
    /// FFN hidden width. Default 512.
    #[serde(default = "d512")]
    pub ffn_dims: usize,
    /// Dropout of the attentions' outputs and of the FFN. Default 0.1.
    #[serde(default = "p01")]
    pub dropout: f64,
}

/// The DETR decoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderConfig {
    /// Decoder layers (each supervised). Default 6.
    #[serde(default = "d6")]
    pub num_layers: usize,
    /// Heads of the self-attention and of the deformable attention. Default 8.
    #[serde(default = "d8")]
    pub num_heads: usize,
    /// Deformable-attention points per head on the BEV. Default 4.
    #[serde(default = "d4")]
    pub num_points: usize,
    /// FFN hidden width. Default 512.
    #[serde(default = "d512")]
    pub ffn_dims: usize,
    /// Dropout (self-attention weights and output, cross-attention output, FFN). Default 0.1.
    #[serde(default = "p01")]
    pub dropout: f64,
}

/// Losses and Hungarian matching.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// Weight of the sigmoid focal classification loss. Default 2.0.
    #[serde(default = "p2")]
    pub cls_weight: f64,
    /// Weight of the L1 box loss. Default 0.25.
    #[serde(default = "p025")]
    pub bbox_weight: f64,
    /// Focal alpha (loss and matching cost). Default 0.25.
    #[serde(default = "p025")]
    pub focal_alpha: f64,
    /// Focal gamma (loss and matching cost). Default 2.0.
    #[serde(default = "p2")]
    pub focal_gamma: f64,
    /// Per-dimension weights of the box code `[cx, cy, w, l, cz, h, sin, cos, vx, vy]`.
    /// Default `[1]*8 + [0.2, 0.2]`.
    #[serde(default = "default_code_weights")]
    pub code_weights: Vec<f64>,
    /// Weight of the focal cost in matching. Default 2.0.
    #[serde(default = "p2")]
    pub match_cls_weight: f64,
    /// Weight of the L1 cost (first 8 code dims) in matching. Default 0.25.
    #[serde(default = "p025")]
    pub match_reg_weight: f64,
}

impl LossConfig {
    /// The Hungarian assigner of these matching costs.
    pub fn assigner(&self) -> bevcon_heads::assign::HungarianAssigner {
        bevcon_heads::assign::HungarianAssigner { cls_weight: self.match_cls_weight, reg_weight: self.match_reg_weight, alpha: self.focal_alpha, gamma: self.focal_gamma }
    }
}

fn d1() -> usize {
    1
}
fn p1() -> f64 {
    1.0
}
fn d3() -> usize {
    3
}
fn d4() -> usize {
    4
}
fn d6() -> usize {
    6
}
fn d8() -> usize {
    8
}
fn d10() -> usize {
    10
}
fn d50() -> usize {
    50
}
fn d256() -> usize {
    256
}
fn d512() -> usize {
    512
}
fn d900() -> usize {
    900
}
fn p01() -> f64 {
    0.1
}
fn p025() -> f64 {
    0.25
}
fn p2() -> f64 {
    2.0
}
fn default_pc_range() -> [f64; 6] {
    [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
}
fn default_input_hw() -> Option<[usize; 2]> {
    Some([480, 800])
}
fn default_code_weights() -> Vec<f64> {
    vec![1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2]
}

/// ResNet-50, C5 only, stage 1 frozen, frozen BN (BEVFormer-tiny).
pub fn tiny_backbone() -> ResNetConfig {
    ResNetConfig {
        depth: 50,
        out_indices: vec![3],
        frozen_stages: 1,
        norm: BatchNormConfig::frozen(),
        style: ResNetStyle::Pytorch,
        ..ResNetConfig::default()
    }
}

/// FPN 2048 -> 256, one output level (BEVFormer-tiny).
pub fn tiny_neck() -> FpnConfig {
    FpnConfig {
        in_channels: vec![2048],
        out_channels: 256,
        num_outs: 1,
        start_level: 0,
        end_level: -1,
        add_extra_convs: ExtraConvs::OnOutput,
        relu_before_extra_convs: true,
        out_ids: None,
    }
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self { num_layers: 3, num_heads: 8, tsa_points: 4, sca_points: 8, ffn_dims: 512, dropout: 0.1 }
    }
}

impl Default for DecoderConfig {
    fn default() -> Self {
        Self { num_layers: 6, num_heads: 8, num_points: 4, ffn_dims: 512, dropout: 0.1 }
    }
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            cls_weight: 2.0,
            bbox_weight: 0.25,
            focal_alpha: 0.25,
            focal_gamma: 2.0,
            code_weights: default_code_weights(),
            match_cls_weight: 2.0,
            match_reg_weight: 0.25,
        }
    }
}

impl Default for BevFormerConfig {
    /// BEVFormer-tiny.
    fn default() -> Self {
        Self {
            img_backbone: tiny_backbone(),
            img_neck: tiny_neck(),
            embed_dims: 256,
            num_cams: 6,
            num_feature_levels: 4,
            bev_h: 50,
            bev_w: 50,
            pc_range: default_pc_range(),
            num_points_in_pillar: 4,
            queue_length: 3,
            input_hw: default_input_hw(),
            encoder: EncoderConfig::default(),
            decoder: DecoderConfig::default(),
            num_query: 900,
            num_classes: 10,
            loss: LossConfig::default(),
            decode: DecodeConfig::default(),
            aux_heatmap: AuxHeatmapConfig::default(),
            aux_perspective: AuxPerspectiveConfig::default(),
            head: HeadType::Detr,
            center_head: CenterHeadConfig::default(),
            use_can_bus: false,
            can_bus_norm: true,
        }
    }
}

/// The box-code size `[cx, cy, w, l, cz, h, sin, cos, vx, vy]`.
pub use bevcon_heads::box_code::CODE_SIZE;

impl BevFormerConfig {
    /// BEVFormer-tiny (the defaults; without the CAN-bus input, see [`Self::with_can_bus`]).
    pub fn tiny() -> Self {
        Self::default()
    }

    /// The same model with the reference's CAN-bus MLP (`use_can_bus: true`, `can_bus_norm:
    /// true`), as the reference configs `configs/bevformer_{tiny,base}.yaml` build it.
    pub fn with_can_bus(self) -> Self {
        Self { use_can_bus: true, can_bus_norm: true, ..self }
    }

    /// BEVFormer-base: R101-DCN (caffe style), FPN on C3-C5 (3 levels, families.md), 200x200 BEV,
    /// 6 encoder layers, input 1600x900 padded to 1600x928, queue of 4 frames.
    pub fn base() -> Self {
        Self {
            img_backbone: ResNetConfig {
                depth: 101,
                out_indices: vec![1, 2, 3],
                frozen_stages: 1,
                norm: BatchNormConfig::frozen(),
                style: ResNetStyle::Caffe,
                stage_with_dcn: [false, false, true, true],
                deform_groups: 1,
                ..ResNetConfig::default()
            },
            img_neck: FpnConfig { in_channels: vec![512, 1024, 2048], num_outs: 3, ..tiny_neck() },
            bev_h: 200,
            bev_w: 200,
            queue_length: 4,
            input_hw: Some([928, 1600]),
            encoder: EncoderConfig { num_layers: 6, ..EncoderConfig::default() },
            ..Self::default()
        }
    }

    /// Image-feature levels the encoder attends to (= the neck's outputs).
    pub fn num_levels(&self) -> usize {
        match &self.img_neck.out_ids {
            Some(ids) => ids.len(),
            None => self.img_neck.num_outs,
        }
    }

    /// Strides of the neck's outputs relative to the network input.
    pub fn feature_strides(&self) -> Vec<usize> {
        let start = self.img_neck.start_level;
        let first = self.img_backbone.out_indices.get(start).copied().unwrap_or(3);
        (0..self.num_levels()).map(|l| 1usize << (first + 2 + l)).collect()
    }

    /// The BEV grid the encoder's maps are laid on (row = y, col = x).
    pub fn grid(&self) -> BevGrid {
        let r = self.pc_range;
        BevGrid { x_min: r[0], x_max: r[3], y_min: r[1], y_max: r[4], h: self.bev_h, w: self.bev_w }
    }

    /// The dense head's build spec (`head: center`): the `center_head` section, the BEV map's
    /// channels and grid, the classes, `loss.code_weights` and `decode`.
    pub fn center_spec(&self) -> CenterHeadSpec {
        CenterHeadSpec {
            cfg: self.center_head.clone(),
            in_channels: self.embed_dims,
            grid: self.grid(),
            num_classes: self.num_classes,
            code_weights: self.loss.code_weights.clone(),
            decode: self.decode.clone(),
        }
    }

    /// Checks the values against each other; names the offending key.
    // `%` rather than `is_multiple_of` (Rust 1.87): the workspace's rust-version is 1.85.
    #[allow(clippy::manual_is_multiple_of)]
    pub fn validate(&self) -> Result<()> {
        let c = self.embed_dims;
        if c == 0 || c % 2 != 0 {
            return Err(config_err("embed_dims", format!("{c} must be positive and even (row/col positional halves)")));
        }
        if self.encoder.num_heads == 0 || c % self.encoder.num_heads != 0 {
            return Err(config_err("encoder.num_heads", format!("{} must divide embed_dims {c}", self.encoder.num_heads)));
        }
        if self.decoder.num_heads == 0 || c % self.decoder.num_heads != 0 {
            return Err(config_err("decoder.num_heads", format!("{} must divide embed_dims {c}", self.decoder.num_heads)));
        }
        if self.num_points_in_pillar == 0 || self.encoder.sca_points % self.num_points_in_pillar != 0 || self.encoder.sca_points == 0 {
            return Err(config_err(
                "encoder.sca_points",
                format!("{} must be a positive multiple of num_points_in_pillar {}", self.encoder.sca_points, self.num_points_in_pillar),
            ));
        }
        for (k, v) in [
            ("encoder.num_layers", self.encoder.num_layers),
            ("encoder.tsa_points", self.encoder.tsa_points),
            ("decoder.num_layers", self.decoder.num_layers),
            ("decoder.num_points", self.decoder.num_points),
            ("bev_h", self.bev_h),
            ("bev_w", self.bev_w),
            ("num_query", self.num_query),
            ("num_classes", self.num_classes),
            ("num_cams", self.num_cams),
            ("queue_length", self.queue_length),
        ] {
            if v == 0 {
                return Err(config_err(k, "must be positive"));
            }
        }
        if self.num_levels() == 0 || self.num_levels() > self.num_feature_levels {
            return Err(config_err("num_feature_levels", format!("{} must be >= the neck's {} outputs", self.num_feature_levels, self.num_levels())));
        }
        let ah = &self.aux_heatmap;
        if !(ah.weight.is_finite() && ah.weight >= 0.0) {
            return Err(config_err("aux_heatmap.weight", format!("{} must be finite and >= 0", ah.weight)));
        }
        if !(ah.min_overlap > 0.0 && ah.min_overlap < 1.0) {
            return Err(config_err("aux_heatmap.min_overlap", format!("{} must lie in (0, 1)", ah.min_overlap)));
        }
        if ah.propose && !ah.enabled {
            return Err(config_err("aux_heatmap.propose", "needs aux_heatmap.enabled: true"));
        }
        if ah.propose && self.num_query > self.bev_h * self.bev_w {
            return Err(config_err("aux_heatmap.propose", format!("num_query {} exceeds the {} BEV cells", self.num_query, self.bev_h * self.bev_w)));
        }
        self.decode.validate("decode")?;
        self.aux_perspective.validate(self.num_levels())?;
        if self.head == HeadType::Center {
            self.center_spec().validate()?;
            if self.aux_heatmap.enabled {
                return Err(config_err("aux_heatmap.enabled", "the auxiliary heatmap belongs to the DETR head; head: center has its own heatmap"));
            }
        }
        if self.img_neck.out_channels != c {
            return Err(config_err("img_neck.out_channels", format!("{} must equal embed_dims {c}", self.img_neck.out_channels)));
        }
        let bb = self.img_backbone.out_channels()?;
        if bb != self.img_neck.in_channels {
            return Err(config_err("img_neck.in_channels", format!("{:?} must equal the backbone's outputs {bb:?}", self.img_neck.in_channels)));
        }
        if self.loss.code_weights.len() != CODE_SIZE {
            return Err(config_err("loss.code_weights", format!("{} values, want {CODE_SIZE}", self.loss.code_weights.len())));
        }
        let r = self.pc_range;
        if !(r[3] > r[0] && r[4] > r[1] && r[5] > r[2]) {
            return Err(config_err("pc_range", format!("{r:?} must have max > min on every axis")));
        }
        for (k, p) in [("encoder.dropout", self.encoder.dropout), ("decoder.dropout", self.decoder.dropout)] {
            if !(0.0..1.0).contains(&p) {
                return Err(config_err(k, format!("{p} must be in [0, 1)")));
            }
        }
        Ok(())
    }
}
