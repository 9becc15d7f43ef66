//! The model configuration of the Sparse4D family ([`Sparse4dConfig`]), separate from the
//! modules. It is the `model.sparse4d` section of the project's YAML files; every default is the
//! reference Sparse4D v1 R101-DCN single-frame value (`shared/spec/families.md`, "Sparse4D v1";
//! where the spec is silent, the public Sparse4D v1 implementation's `sparse4d_r101_H1` config,
//! as docs/sparse4d.md says key by key).

use bevcon_heads::decode::DecodeConfig;
pub use bevcon_heads::aux_perspective::AuxPerspectiveConfig;
use bevcon_heads::set::SetLossConfig;
use bevcon_heads::CLASS_NAMES;
use bevcon_layers::fpn::{ExtraConvs, FpnConfig};
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::{ResNetConfig, ResNetStyle};
use serde::{Deserialize, Serialize};

use crate::error::{config_err, Result};

pub use bevcon_heads::box_code::CODE_SIZE;

/// Values of an anchor: `[x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, vz]` (gravity
/// centre, metres; the BEV frame).
pub const ANCHOR_SIZE: usize = 11;

/// Sparse4D v1: image encoder, instance bank of anchors, decoder of deformable aggregation
/// layers, set-prediction head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sparse4dConfig {
    /// Image backbone (`img_backbone.*`). Default: ResNet-101, caffe style, DCNv2 in stages 3-4,
    /// stage 1 frozen, frozen BN (`requires_grad: false`, `norm_eval: true`), C2-C5 out.
    #[serde(default = "r101_backbone")]
    pub img_backbone: ResNetConfig,
    /// Image neck (`img_neck.*`): FPN on C3-C5 (`start_level: 1`) plus one extra stride-2 level
    /// on the output (`add_extra_convs: on_output`, ReLU before it), 4 levels of 256 channels at
    /// strides 8 / 16 / 32 / 64.
    #[serde(default = "r101_neck")]
    pub img_neck: FpnConfig,
    /// Cameras per sample. Default 6.
    #[serde(default = "d6")]
    pub num_cams: usize,
    /// Expected padded network input `[height, width]`; when set, forward checks the rig's
    /// `image_hw` against it. Default `[640, 1600]` (the reference's crop of rows 260..900).
    #[serde(default = "default_input_hw")]
    pub input_hw: Option<[usize; 2]>,
    /// Channels of instance features and image features. Default 256.
    #[serde(default = "d256")]
    pub embed_dims: usize,
    /// Anchors (`head.instance_bank.anchor`, learnable). Default 900.
    #[serde(default = "d900")]
    pub num_anchor: usize,
    /// The `.npy` file of the initial anchors (`[K >= num_anchor, 11]` float32, the first
    /// `num_anchor` rows are used), as `bevcon data anchors` writes from a k-means of the
    /// training split's boxes (the reference's `nuscenes_kmeans900.npy`). A relative path is
    /// relative to the working directory. `None`: the anchors start on a regular grid over
    /// `anchor_grid_range` (not the reference; for tests and quick probes). Default none.
    #[serde(default)]
    pub anchors: Option<String>,
    /// `[x_min, y_min, x_max, y_max]` of the fallback grid of anchors (used only without
    /// `anchors`). Default +-51.2 m.
    #[serde(default = "default_grid_range")]
    pub anchor_grid_range: [f64; 4],
    /// Whether the initial instance features (`head.instance_bank.instance_feature`, zeros)
    /// are learned. Default false (the reference: `requires_grad=False`); they are then read
    /// detached, so they stay zero.
    #[serde(default)]
    pub instance_feature_grad: bool,
    /// Frames read per sample (the reference's `H`): the current key frame and `num_frames - 1`
    /// previous ones, whose image features (computed without gradient, eval mode) every
    /// aggregation also samples at the keypoints moved back by the anchor's velocity and the ego
    /// motion. 1 = single frame (`sparse4d_r101_H1`, the default); 4 = `sparse4d_r101_H4`.
    #[serde(default = "d1")]
    pub num_frames: usize,
    /// How a previous frame's aggregated features join (`num_frames > 1`).
    #[serde(default)]
    pub temporal_fusion: TemporalFusionConfig,
    /// Whether each frame's aggregation weights read the anchor's embedding projected into that
    /// frame (the reference's `use_temporal_anchor_embed`, default true) rather than the current
    /// one.
    #[serde(default = "yes")]
    pub use_temporal_anchor_embed: bool,
    /// Decoder layers, each gnn -> norm -> deformable -> norm -> ffn -> norm -> refine. Default 6.
    #[serde(default = "d6")]
    pub num_decoder: usize,
    /// Groups of the aggregation weights (channels per group `embed_dims / num_groups`) and
    /// heads of the self-attention. Default 8.
    #[serde(default = "d8")]
    pub num_groups: usize,
    /// Dropout of the self-attention (weights and output). Default 0.1.
    #[serde(default = "p01")]
    pub attn_dropout: f64,
    /// Hidden channels of the decoder FFN. Default 512.
    #[serde(default = "d512")]
    pub ffn_channels: usize,
    /// Dropout of the decoder FFN. Default 0.1.
    #[serde(default = "p01")]
    pub ffn_dropout: f64,
    /// Dropout after the aggregation's output projection. Default 0.1.
    #[serde(default = "p01")]
    pub proj_drop: f64,
    /// Fixed keypoints as fractions of the box size `[along l, along w, along h]` in the box
    /// frame (rotated by the yaw): default the centre and +-0.45 along each axis (7 points).
    #[serde(default = "default_fix_scale")]
    pub fix_scale: Vec<[f64; 3]>,
    /// Learned keypoints per anchor: `(sigmoid(Linear(feature)) - 0.5) x size`. Default 6.
    #[serde(default = "d6")]
    pub num_learnable_pts: usize,
    /// The depth re-weighting module (`head.depth_module.*`) and its loss.
    #[serde(default)]
    pub depth_module: DepthModuleConfig,
    /// The time step that turns the refinement's velocity output into m/s (single frame: the
    /// reference's `default_time_interval`). Default 0.5 s.
    #[serde(default = "p05")]
    pub time_interval: f64,
    /// Classes (nuScenes detection classes, bevcon's order). Default 10.
    #[serde(default = "d10")]
    pub num_classes: usize,
    /// Only ground-truth boxes whose centre lies within this distance of the ego (xy, metres)
    /// are detection targets and depth-loss boxes (the reference's `CircleObjectRangeFilter`
    /// of 55 m in its training pipeline); `None` keeps every box. Default 55.
    #[serde(default = "default_target_range")]
    pub target_range: Option<f64>,
    /// Matching and losses.
    #[serde(default)]
    pub loss: Sparse4dLossConfig,
    /// Auxiliary perspective supervision of one FPN level (projected-centre heatmaps and depth
    /// per camera from the rig, `bevcon_heads::aux_perspective`, the BEVFormer synthetic job's;
    /// not in the reference). Default off.
    #[serde(default)]
    pub aux_perspective: AuxPerspectiveConfig,
    /// Decoding of the last layer: top-`max_num` (query, class) scores, no NMS. Default 300,
    /// no score threshold, centre range +-1000 m (the reference has none).
    #[serde(default = "default_decode")]
    pub decode: DecodeConfig,
    /// Denoising queries in training (**not Sparse4D v1**: Sparse4D v3's instance denoising,
    /// DN-DETR's idea; single frame here). Default off; a config with this section at its
    /// default serialises without the key (saved run configs compare as before).
    #[serde(default, skip_serializing_if = "DenoisingConfig::is_default")]
    pub denoising: DenoisingConfig,
    /// Image-guided queries (**not Sparse4D v1**: the idea of Far3D / MV2D, 2D detections
    /// lifted by their depth become 3D queries): the perspective head's heatmap peaks of the
    /// current frame, lifted by its predicted depth, replace the last `num` of the instance
    /// bank's anchors in every forward. Needs `aux_perspective.enabled`. Default off; a config
    /// with this section at its default serialises without the key (saved run configs compare
    /// as before).
    #[serde(default, skip_serializing_if = "ImageQueriesConfig::is_default")]
    pub image_queries: ImageQueriesConfig,
}

/// Image-guided queries (**not in Sparse4D v1**; Far3D's and MV2D's idea: 2D detections lifted
/// by their depth become 3D queries; see `crate::image_queries`). In every forward (training and
/// inference alike), from the perspective head's outputs (`aux_perspective`, which must be
/// enabled) of the current frame, detached: the heatmap's sigmoid, max over classes, per camera;
/// `nms_kernel x nms_kernel` max-pool peaks (a cell is a peak when it equals the maximum of its
/// window, CenterPoint's test); the `num` best peaks over all cameras of each sample that score
/// at least `min_score`. Each peak's cell centre (network-input pixels, the level's stride) at
/// the predicted depth `exp(log depth)` is unprojected through the inverse of the camera's
/// `bev_to_img` into the BEV frame; the anchor is that centre, the peak class's size from
/// `class_sizes`, yaw 0 and velocity 0, with a zero instance feature. These anchors **replace**
/// the last `num` of the `num_anchor` learned anchors, best peak first (slot `num_anchor - num`
/// holds the best); a slot without a peak (fewer peaks than `num` pass `min_score`) keeps its
/// learned anchor and instance feature. So the decoder, matching, decoding, BEVCon's probes and
/// the denoising queries see `num_anchor` queries as without them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageQueriesConfig {
    /// Whether the image-guided queries exist. Default false.
    #[serde(default)]
    pub enabled: bool,
    /// Queries per sample `K` (the last `K` of `num_anchor` slots; at most `num_anchor`).
    /// Default 100.
    #[serde(default = "d100")]
    pub num: usize,
    /// Window of the max-pool peak test, cells (odd). Default 3.
    #[serde(default = "d3")]
    pub nms_kernel: usize,
    /// Peaks scoring below this (sigmoid of the heatmap) are not used; their slots keep the
    /// learned anchors. In `[0, 1)`. Default 0.0 (every peak counts: the `num` best always fill
    /// the slots when the maps have that many peaks).
    #[serde(default)]
    pub min_score: f64,
    /// The size `[w, l, h]` (metres) given to a query of each class, in the classes' order (one
    /// row per class). Default the class means of the synthetic world's `synth_train` split
    /// (`scripts/blind_baseline.py`; nuScenes-like): car `[1.95, 4.6, 1.73]`, truck
    /// `[2.5, 6.78, 2.8]`, bus `[2.95, 10.87, 3.5]`, trailer `[2.9, 12.07, 3.93]`,
    /// construction vehicle `[2.8, 6.37, 3.2]`, pedestrian `[0.67, 0.74, 1.73]`, motorcycle
    /// `[0.77, 2.09, 1.42]`, bicycle `[0.59, 1.69, 1.25]`, traffic cone `[0.41, 0.42, 1.08]`,
    /// barrier `[2.49, 0.51, 0.98]`. (The k-means anchors carry one mean size for every anchor,
    /// no class.)
    #[serde(default = "default_class_sizes")]
    pub class_sizes: Vec<[f64; 3]>,
}

impl Default for ImageQueriesConfig {
    fn default() -> Self {
        Self { enabled: false, num: 100, nms_kernel: 3, min_score: 0.0, class_sizes: default_class_sizes() }
    }
}

/// See [`ImageQueriesConfig::class_sizes`].
pub fn default_class_sizes() -> Vec<[f64; 3]> {
    vec![
        [1.95, 4.6, 1.73],
        [2.5, 6.78, 2.8],
        [2.95, 10.87, 3.5],
        [2.9, 12.07, 3.93],
        [2.8, 6.37, 3.2],
        [0.67, 0.74, 1.73],
        [0.77, 2.09, 1.42],
        [0.59, 1.69, 1.25],
        [0.41, 0.42, 1.08],
        [2.49, 0.51, 0.98],
    ]
}

impl ImageQueriesConfig {
    /// Whether every value is the default (then the section is not serialised).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Checks the values against the model's (`num_anchor`, `num_classes`, whether
    /// `aux_perspective` is enabled); names the offending key (`image_queries.*`). Checked only
    /// when enabled.
    #[allow(clippy::manual_is_multiple_of)]
    pub fn validate(&self, num_anchor: usize, num_classes: usize, perspective: bool) -> Result<()> {
        if !self.enabled {
            return Ok(());
        }
        if !perspective {
            return Err(config_err("image_queries.enabled", "image-guided queries read the perspective head's heatmap and depth: they need aux_perspective.enabled: true"));
        }
        if self.num == 0 || self.num > num_anchor {
            return Err(config_err("image_queries.num", format!("{} must be in 1..=num_anchor ({num_anchor}): the queries replace the last image_queries.num anchors", self.num)));
        }
        if self.nms_kernel == 0 || self.nms_kernel % 2 == 0 {
            return Err(config_err("image_queries.nms_kernel", format!("{} must be odd and positive", self.nms_kernel)));
        }
        if !(0.0..1.0).contains(&self.min_score) {
            return Err(config_err("image_queries.min_score", format!("{} must be in [0, 1)", self.min_score)));
        }
        if self.class_sizes.len() != num_classes {
            return Err(config_err("image_queries.class_sizes", format!("{} rows for num_classes {num_classes}", self.class_sizes.len())));
        }
        if let Some((c, s)) = self.class_sizes.iter().enumerate().find(|(_, s)| !s.iter().all(|v| v.is_finite() && *v > 0.0)) {
            return Err(config_err("image_queries.class_sizes", format!("class {c}: {s:?} must be three finite positive sizes [w, l, h] in metres")));
        }
        Ok(())
    }
}

/// Denoising queries (**not in Sparse4D v1**: the instance denoising of Sparse4D v3 after
/// DN-DETR / DINO, here for a single frame, `num_frames: 1`): in training only, every
/// ground-truth box within `target_range` gets `groups` noisy copies as extra queries, which run
/// through every decoder layer beside the learned queries (the learned queries never read them;
/// a denoising query reads the learned queries' input to the layer and no other denoising
/// query) with their anchors refined as the learned queries' are. Their targets are known
/// without matching: a positive copy is its box (focal loss on its class and L1 on its refined
/// anchor), a negative copy background (focal only). Terms `dn{l}.cls`, `dn{l}.bbox` per
/// decoder layer; inference builds and runs nothing of it.
///
/// Noise, per copy, `u` uniform in `[-1, 1]` per value, drawn from the training step's seeded
/// stream (`bevcon_layers::dropout::uniform`): the centre moves by `center_noise x u` times the
/// box's length along its heading, its width across it and its height in z (so a positive's
/// centre stays inside its box for `center_noise <= 0.5`); the log sizes by `size_noise x u`;
/// the yaw by `yaw_noise_deg x u` degrees; velocity 0 (as the instance bank's anchors start,
/// so the velocity is regressed, not read off the anchor). A negative moves its centre by
/// `center_noise x (1 + |u|)` per axis (signed), i.e. between one and two `center_noise` box
/// sizes on each axis (outside the box for `center_noise >= 0.5`), with the same size and yaw
/// noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenoisingConfig {
    /// Whether the denoising queries exist. Default false.
    #[serde(default)]
    pub enabled: bool,
    /// Noisy copies of every box. Default 5.
    #[serde(default = "d5")]
    pub groups: usize,
    /// Centre noise as a fraction of the box's size per axis (length, width, height). Default 0.5.
    #[serde(default = "p05")]
    pub center_noise: f64,
    /// Noise of the log sizes (`log w`, `log l`, `log h`, each). Default 0.2.
    #[serde(default = "p02")]
    pub size_noise: f64,
    /// Yaw noise, degrees. Default 20.
    #[serde(default = "p20")]
    pub yaw_noise_deg: f64,
    /// One negative (background) copy per positive. Default true.
    #[serde(default = "yes")]
    pub negatives: bool,
    /// Multiplier of both terms (on top of `loss.cls_weight` / `loss.reg_weight`). Default 1.0.
    #[serde(default = "p1")]
    pub weight: f64,
}

impl Default for DenoisingConfig {
    fn default() -> Self {
        Self { enabled: false, groups: 5, center_noise: 0.5, size_noise: 0.2, yaw_noise_deg: 20.0, negatives: true, weight: 1.0 }
    }
}

impl DenoisingConfig {
    /// Whether every value is the default (then the section is not serialised).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Checks the values; names the offending key (`denoising.*`).
    pub fn validate(&self) -> Result<()> {
        if self.groups == 0 {
            return Err(config_err("denoising.groups", "must be >= 1"));
        }
        for (k, v) in [("denoising.center_noise", self.center_noise), ("denoising.size_noise", self.size_noise), ("denoising.yaw_noise_deg", self.yaw_noise_deg), ("denoising.weight", self.weight)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(config_err(k, format!("{v} must be finite and >= 0")));
            }
        }
        if self.negatives && self.center_noise <= 0.0 {
            return Err(config_err("denoising.negatives", "negatives need denoising.center_noise > 0 (with 0 a negative would sit on its box)"));
        }
        Ok(())
    }
}

/// The fusion of a frame's aggregated keypoint features with those of the frames before it
/// (oldest first, the current frame last): `linear` = the reference's `LinearFusionModule`
/// (`Linear(2 C, C)` of `[older; alpha^|beta dt| x newer]`, `dt` the newer frame's age in seconds,
/// names `head.layers.{7 i + 2}.temp_module.fusion_layer.*`; with it a model given no previous
/// frame fuses the current frame with zeros, as the reference); `sum` adds them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TemporalFusionConfig {
    /// `linear` (default, `sparse4d_r101_H4`) or `sum`.
    #[serde(default)]
    pub kind: FusionKind,
    /// Decay base. Default 0.9.
    #[serde(default = "p09")]
    pub alpha: f64,
    /// Decay rate per second. Default 10.
    #[serde(default = "p10")]
    pub beta: f64,
}

impl Default for TemporalFusionConfig {
    fn default() -> Self {
        Self { kind: FusionKind::Linear, alpha: 0.9, beta: 10.0 }
    }
}

/// See [`TemporalFusionConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionKind {
    /// `LinearFusionModule`.
    #[default]
    Linear,
    /// A plain sum.
    Sum,
}

/// The depth re-weighting module: an FFN stack on each keypoint's aggregated feature gives a
/// softmax over depth bins `min_depth, min_depth + interval, ..., <= max_depth`; the feature is
/// scaled by the confidence at the anchor's range `|(x, y)|` (linear between the two nearest
/// bins, divided by the sum of their squared interpolation weights, as the reference). Its
/// loss (`depth`): `-log confidence` of the ground-truth boxes' fixed keypoints, their features
/// sampled from the image features and averaged over cameras and levels, summed and divided by
/// the number of boxes and the number of keypoints, times `loss_weight`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthModuleConfig {
    /// Whether the module exists (re-weighting and loss). Default true (the reference).
    #[serde(default = "yes")]
    pub enabled: bool,
    /// First bin, metres. Default 1.
    #[serde(default = "p1")]
    pub min_depth: f64,
    /// Last bin at most this, metres. Default 56.
    #[serde(default = "p56")]
    pub max_depth: f64,
    /// Bin step, metres. Default 5 (12 bins).
    #[serde(default = "p5")]
    pub interval: f64,
    /// Residual FFNs (C -> C -> C) before the bin classifier. Default 2.
    #[serde(default = "d2")]
    pub ffn_layers: usize,
    /// Weight of the loss term. Default 1.0.
    #[serde(default = "p1")]
    pub loss_weight: f64,
}

impl Default for DepthModuleConfig {
    fn default() -> Self {
        Self { enabled: true, min_depth: 1.0, max_depth: 56.0, interval: 5.0, ffn_layers: 2, loss_weight: 1.0 }
    }
}

impl DepthModuleConfig {
    /// The bin depths.
    pub fn depths(&self) -> Vec<f64> {
        let mut v = Vec::new();
        if !(self.interval > 0.0 && self.min_depth.is_finite() && self.max_depth.is_finite()) {
            return v;
        }
        let mut k = 0usize;
        loop {
            let d = self.min_depth + k as f64 * self.interval;
            if d > self.max_depth + 1e-5 {
                break;
            }
            v.push(d);
            k += 1;
        }
        v
    }
}

/// Per-layer Hungarian matching and the matched losses (Sparse4D's `SparseBox3DTarget`, focal
/// and L1 losses).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sparse4dLossConfig {
    /// Focal cost and loss weight. Default 2.0.
    #[serde(default = "p2")]
    pub cls_weight: f64,
    /// L1 cost and loss weight. Default 0.25.
    #[serde(default = "p025")]
    pub reg_weight: f64,
    /// Focal alpha. Default 0.25.
    #[serde(default = "p025")]
    pub focal_alpha: f64,
    /// Focal gamma. Default 2.
    #[serde(default = "p2")]
    pub focal_gamma: f64,
    /// Per-value weights `[x, y, z, log w, log l, log h, sin, cos, vx, vy]` of the cost and the
    /// L1 loss. Default `[2, 2, 2, 1, 1, 1, 1, 1, 1, 1]`.
    #[serde(default = "default_reg_weights")]
    pub reg_weights: Vec<f64>,
    /// Per-class replacements of the weights, by class name. Default: `traffic_cone` gets 0 on
    /// sin / cos (a cone has no heading).
    #[serde(default = "default_class_reg_weights")]
    pub class_reg_weights: Vec<(String, Vec<f64>)>,
    /// The L1 term only on matched queries whose best class score exceeds this. Default 0.05.
    #[serde(default = "default_reg_threshold")]
    pub cls_threshold_to_reg: Option<f64>,
}

impl Default for Sparse4dLossConfig {
    fn default() -> Self {
        Self {
            cls_weight: 2.0,
            reg_weight: 0.25,
            focal_alpha: 0.25,
            focal_gamma: 2.0,
            reg_weights: default_reg_weights(),
            class_reg_weights: default_class_reg_weights(),
            cls_threshold_to_reg: default_reg_threshold(),
        }
    }
}

/// Sparse4D's value order `[x, y, z, log w, log l, log h, sin, cos, vx, vy]` -> the heads' box
/// code order `[x, y, log w, log l, z, log h, sin, cos, vx, vy]`: code value `k` is Sparse4D
/// value `CODE_FROM_ANCHOR[k]`.
pub const CODE_FROM_ANCHOR: [usize; CODE_SIZE] = [0, 1, 3, 4, 2, 5, 6, 7, 8, 9];

impl Sparse4dLossConfig {
    /// The shared set-loss settings (weights reordered into the heads' box code).
    pub fn set_loss(&self) -> Result<SetLossConfig> {
        let reorder = |w: &[f64], key: &str| -> Result<Vec<f64>> {
            if w.len() != CODE_SIZE {
                return Err(config_err(key, format!("{} values, want {CODE_SIZE}", w.len())));
            }
            Ok(CODE_FROM_ANCHOR.iter().map(|&i| w[i]).collect())
        };
        let mut class_code_weights = Vec::new();
        for (name, w) in &self.class_reg_weights {
            let c = CLASS_NAMES.iter().position(|n| n == name).ok_or_else(|| config_err("loss.class_reg_weights", format!("`{name}` is not a detection class ({})", CLASS_NAMES.join(", "))))?;
            class_code_weights.push((c as u32, reorder(w, "loss.class_reg_weights")?));
        }
        Ok(SetLossConfig {
            cls_weight: self.cls_weight,
            bbox_weight: self.reg_weight,
            focal_alpha: self.focal_alpha,
            focal_gamma: self.focal_gamma,
            code_weights: reorder(&self.reg_weights, "loss.reg_weights")?,
            class_code_weights,
            reg_score_threshold: self.cls_threshold_to_reg,
            weighted_match: true,
        })
    }
}

fn yes() -> bool {
    true
}
fn d1() -> usize {
    1
}
fn p09() -> f64 {
    0.9
}
fn p10() -> f64 {
    10.0
}
fn d2() -> usize {
    2
}
fn d3() -> usize {
    3
}
fn d5() -> usize {
    5
}
fn d100() -> usize {
    100
}
fn p02() -> f64 {
    0.2
}
fn p20() -> f64 {
    20.0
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
fn p05() -> f64 {
    0.5
}
fn p1() -> f64 {
    1.0
}
fn p2() -> f64 {
    2.0
}
fn p5() -> f64 {
    5.0
}
fn p56() -> f64 {
    56.0
}
fn default_input_hw() -> Option<[usize; 2]> {
    Some([640, 1600])
}
fn default_grid_range() -> [f64; 4] {
    [-51.2, -51.2, 51.2, 51.2]
}
fn default_reg_weights() -> Vec<f64> {
    vec![2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
}
fn default_class_reg_weights() -> Vec<(String, Vec<f64>)> {
    vec![("traffic_cone".to_string(), vec![1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0])]
}
fn default_reg_threshold() -> Option<f64> {
    Some(0.05)
}
fn default_target_range() -> Option<f64> {
    Some(55.0)
}
fn default_fix_scale() -> Vec<[f64; 3]> {
    vec![[0.0, 0.0, 0.0], [0.45, 0.0, 0.0], [-0.45, 0.0, 0.0], [0.0, 0.45, 0.0], [0.0, -0.45, 0.0], [0.0, 0.0, 0.45], [0.0, 0.0, -0.45]]
}
fn default_decode() -> DecodeConfig {
    DecodeConfig { max_num: 300, score_threshold: None, post_center_range: [-1000.0, -1000.0, -1000.0, 1000.0, 1000.0, 1000.0], max_per_class: None }
}

/// ResNet-101, caffe style, DCNv2 in stages 3-4, stage 1 frozen, frozen BN, C2-C5 out.
pub fn r101_backbone() -> ResNetConfig {
    ResNetConfig {
        depth: 101,
        out_indices: vec![0, 1, 2, 3],
        frozen_stages: 1,
        norm: BatchNormConfig::frozen(),
        style: ResNetStyle::Caffe,
        stage_with_dcn: [false, false, true, true],
        deform_groups: 1,
        ..ResNetConfig::default()
    }
}

/// FPN `[256, 512, 1024, 2048]` from C3 (`start_level: 1`), 4 outputs (one extra on the
/// output, ReLU before it), 256 channels.
pub fn r101_neck() -> FpnConfig {
    FpnConfig {
        in_channels: vec![256, 512, 1024, 2048],
        out_channels: 256,
        num_outs: 4,
        start_level: 1,
        end_level: -1,
        add_extra_convs: ExtraConvs::OnOutput,
        relu_before_extra_convs: true,
        out_ids: None,
    }
}

impl Default for Sparse4dConfig {
    /// Sparse4D v1 R101-DCN, single frame.
    fn default() -> Self {
        Self {
            img_backbone: r101_backbone(),
            img_neck: r101_neck(),
            num_cams: 6,
            input_hw: default_input_hw(),
            embed_dims: 256,
            num_anchor: 900,
            anchors: None,
            anchor_grid_range: default_grid_range(),
            instance_feature_grad: false,
            num_frames: 1,
            temporal_fusion: TemporalFusionConfig::default(),
            use_temporal_anchor_embed: true,
            num_decoder: 6,
            num_groups: 8,
            attn_dropout: 0.1,
            ffn_channels: 512,
            ffn_dropout: 0.1,
            proj_drop: 0.1,
            fix_scale: default_fix_scale(),
            num_learnable_pts: 6,
            depth_module: DepthModuleConfig::default(),
            time_interval: 0.5,
            num_classes: 10,
            target_range: default_target_range(),
            loss: Sparse4dLossConfig::default(),
            aux_perspective: AuxPerspectiveConfig::default(),
            decode: default_decode(),
            denoising: DenoisingConfig::default(),
            image_queries: ImageQueriesConfig::default(),
        }
    }
}

impl Sparse4dConfig {
    /// Sparse4D v1 R101-DCN (the defaults).
    pub fn r101() -> Self {
        Self::default()
    }

    /// Whether the aggregation fuses frames with the `LinearFusionModule` (and so has its layer).
    pub fn has_fusion_layer(&self) -> bool {
        self.num_frames > 1 && self.temporal_fusion.kind == FusionKind::Linear
    }

    /// Keypoints per anchor (fixed + learned).
    pub fn num_pts(&self) -> usize {
        self.fix_scale.len() + self.num_learnable_pts
    }

    /// Strides of the neck's outputs relative to the network input.
    pub fn feature_strides(&self) -> Vec<usize> {
        let first = self.img_backbone.out_indices.get(self.img_neck.start_level).copied().unwrap_or(1);
        (0..self.img_neck.num_outs).map(|l| 1usize << (first + 2 + l)).collect()
    }

    /// Number of feature levels the aggregation samples.
    pub fn num_levels(&self) -> usize {
        self.img_neck.num_outs
    }

    /// Checks the values against each other; names the offending key.
    #[allow(clippy::manual_is_multiple_of)]
    pub fn validate(&self) -> Result<()> {
        for (k, v) in [
            ("embed_dims", self.embed_dims),
            ("num_anchor", self.num_anchor),
            ("num_decoder", self.num_decoder),
            ("num_frames", self.num_frames),
            ("num_groups", self.num_groups),
            ("ffn_channels", self.ffn_channels),
            ("num_cams", self.num_cams),
            ("num_classes", self.num_classes),
        ] {
            if v == 0 {
                return Err(config_err(k, "must be positive"));
            }
        }
        if self.embed_dims % self.num_groups != 0 {
            return Err(config_err("num_groups", format!("embed_dims {} must be divisible by num_groups {}", self.embed_dims, self.num_groups)));
        }
        if self.num_pts() == 0 {
            return Err(config_err("fix_scale", "at least one keypoint (fix_scale or num_learnable_pts)"));
        }
        for (k, p) in [("attn_dropout", self.attn_dropout), ("ffn_dropout", self.ffn_dropout), ("proj_drop", self.proj_drop)] {
            if !(0.0..1.0).contains(&p) {
                return Err(config_err(k, format!("{p} must be in [0, 1)")));
            }
        }
        let f = &self.temporal_fusion;
        if !(f.alpha.is_finite() && f.alpha > 0.0 && f.beta.is_finite()) {
            return Err(config_err("temporal_fusion", format!("alpha {} must be positive and beta {} finite", f.alpha, f.beta)));
        }
        if !(self.time_interval.is_finite() && self.time_interval > 0.0) {
            return Err(config_err("time_interval", format!("{} must be positive", self.time_interval)));
        }
        let bb = self.img_backbone.out_channels()?;
        if bb != self.img_neck.in_channels {
            return Err(config_err("img_neck.in_channels", format!("{:?} must equal the backbone's outputs {bb:?}", self.img_neck.in_channels)));
        }
        if self.img_neck.out_channels != self.embed_dims {
            return Err(config_err("img_neck.out_channels", format!("{} must equal embed_dims {}", self.img_neck.out_channels, self.embed_dims)));
        }
        if self.img_neck.out_ids.is_some() {
            return Err(config_err("img_neck.out_ids", "Sparse4D samples every FPN output: leave out_ids unset"));
        }
        if let Some([h, w]) = self.input_hw {
            let s = self.feature_strides().into_iter().max().unwrap_or(1);
            if h % s != 0 || w % s != 0 {
                return Err(config_err("input_hw", format!("{h}x{w} should be divisible by the largest feature stride {s}")));
            }
        }
        let r = self.anchor_grid_range;
        if !(r.iter().all(|v| v.is_finite()) && r[2] > r[0] && r[3] > r[1]) {
            return Err(config_err("anchor_grid_range", format!("{r:?} must be [x_min, y_min, x_max, y_max] with max > min")));
        }
        if let Some(p) = &self.anchors {
            if p.trim().is_empty() {
                return Err(config_err("anchors", "an empty path: name the .npy file or leave the key out"));
            }
        }
        let d = &self.depth_module;
        if d.enabled {
            if !(d.min_depth > 0.0 && d.interval > 0.0 && d.max_depth >= d.min_depth + d.interval) {
                return Err(config_err("depth_module", format!("min_depth {} > 0, interval {} > 0 and max_depth {} >= min_depth + interval (two bins at least)", d.min_depth, d.interval, d.max_depth)));
            }
            if !(d.loss_weight.is_finite() && d.loss_weight >= 0.0) {
                return Err(config_err("depth_module.loss_weight", format!("{} must be finite and >= 0", d.loss_weight)));
            }
        }
        if let Some(r) = self.target_range {
            if !(r.is_finite() && r > 0.0) {
                return Err(config_err("target_range", format!("{r} must be positive (or null: every box)")));
            }
        }
        let l = &self.loss;
        if let Some(t) = l.cls_threshold_to_reg {
            if !(0.0..1.0).contains(&t) {
                return Err(config_err("loss.cls_threshold_to_reg", format!("{t} must be in [0, 1)")));
            }
        }
        l.set_loss()?;
        self.aux_perspective.validate(self.num_levels())?;
        self.denoising.validate()?;
        if self.denoising.enabled && self.num_frames > 1 {
            return Err(config_err("denoising.enabled", format!("denoising queries are single-frame here: they need num_frames 1, the config has num_frames {}", self.num_frames)));
        }
        self.image_queries.validate(self.num_anchor, self.num_classes, self.aux_perspective.enabled)?;
        Ok(())
    }
}
