//! The auxiliary perspective head (a family's `aux_perspective` section, e.g.
//! `model.bevformer.aux_perspective`; default off; not in the reference BEVFormer or BEVDet): dense supervision of the image features themselves, as BEVFormer v2's
//! perspective supervision and FCOS3D / CenterNet's monocular heads. On one neck level of every
//! camera a small head predicts, per feature cell, one CenterNet heatmap per class of the
//! **projected 3D centres** of the ground-truth boxes and the log depth of the centre. Training
//! only (decoding never reads it, and the head is the only thing it adds), except where a family
//! reads its outputs (Sparse4D's `image_queries`: the heatmap peaks lifted by the predicted depth
//! become initial queries, in inference too).
//!
//! Targets come from the typed rig alone (`bev_to_img` of the augmented view and the boxes in
//! the augmented BEV frame), so they follow every image and BEV augmentation:
//!
//! - a box counts in a camera when its gravity centre projects in front of the camera
//!   (`depth > min_depth`) inside the network-input image;
//! - its peak is the feature cell holding the projected centre (`floor(u / stride)`,
//!   `floor(v / stride)`); its Gaussian radius is CenterNet's radius of the 2D extent of the
//!   box's projected corners (those in front of the camera, clipped to the image), in feature
//!   cells, at least `min_radius`; overlapping Gaussians of a class keep the larger value;
//! - the depth target of a peak cell is `ln(depth)` of the nearest box peaking there.
//!
//! Losses: `aux.persp.hm` = `weight * GaussianFocal(clip_sigmoid(logits), heatmaps) /
//! max(peaks, 1)` (CenterPoint's heatmap loss over all cameras of the batch) and
//! `aux.persp.depth` = `depth_weight * mean |pred - ln depth|` over the peak cells (a graph-
//! connected zero without peaks).

use std::collections::HashMap;

use bevcon_core::detector::LossTerms;
use bevcon_core::instance::BevFootprint;
use bevcon_core::rig::RigTensors;
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::ImageFeatures;
use bevcon_layers::conv::{Conv2d, Conv2dConfig, ConvBnRelu};
use bevcon_layers::losses::{clip_sigmoid, gaussian_focal_loss, FocalConfig};
use bevcon_layers::ops::widen;
use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;

use crate::box_code::target_rows;
use crate::gaussian::{gaussian_radius, splat_gaussian, HEATMAP_INIT_BIAS};
use serde::{Deserialize, Serialize};

use crate::error::{check_dims, config_err, Result};

/// The auxiliary perspective head ([`AuxPerspectiveHead`]): on one neck level of every camera,
/// one CenterNet heatmap per class of the ground-truth boxes' projected 3D centres and the log
/// depth of each centre, trained with the Gaussian focal loss and L1. Not part of the reference
/// BEVFormer or BEVDet (BEVFormer v2 adds such perspective supervision): it gives the image features a
/// direct, dense target, where otherwise their only gradient comes back through the view
/// transform's sampling. Training only (but for Sparse4D's `image_queries`, which read its
/// outputs in every forward).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AuxPerspectiveConfig {
    /// Whether the head and its losses exist. Default false (no parameters, no loss term).
    #[serde(default)]
    pub enabled: bool,
    /// Weight of the heatmap term `aux.persp.hm`. Default 1.0.
    #[serde(default = "p1")]
    pub weight: f64,
    /// Weight of the log-depth term `aux.persp.depth`. Default 1.0.
    #[serde(default = "p1")]
    pub depth_weight: f64,
    /// The neck level it supervises (index into the neck's outputs, finest first). Default 0.
    #[serde(default)]
    pub level: usize,
    /// Channels of the head's hidden 3x3 conv. Default 64.
    #[serde(default = "d64")]
    pub head_conv: usize,
    /// Smallest Gaussian radius, in feature cells. Default 1.
    #[serde(default = "d1")]
    pub min_radius: usize,
    /// CenterNet's `min_overlap` of the radius formula. Default 0.1.
    #[serde(default = "p01")]
    pub min_overlap: f64,
    /// A box's centre must lie at least this far in front of a camera (metres) to count there.
    /// Default 0.5.
    #[serde(default = "p05")]
    pub min_depth: f64,
}

fn p05() -> f64 {
    0.5
}

impl Default for AuxPerspectiveConfig {
    fn default() -> Self {
        Self { enabled: false, weight: 1.0, depth_weight: 1.0, level: 0, head_conv: 64, min_radius: 1, min_overlap: 0.1, min_depth: 0.5 }
    }
}

fn d64() -> usize {
    64
}
fn d1() -> usize {
    1
}
fn p01() -> f64 {
    0.1
}
fn p1() -> f64 {
    1.0
}

impl AuxPerspectiveConfig {
    /// Checks the values for a neck of `num_levels` outputs (keys `aux_perspective.*`).
    pub fn validate(&self, num_levels: usize) -> Result<()> {
        for (k, v) in [("aux_perspective.weight", self.weight), ("aux_perspective.depth_weight", self.depth_weight)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(config_err(k, format!("{v} must be finite and >= 0")));
            }
        }
        if self.enabled {
            if !(self.min_overlap > 0.0 && self.min_overlap < 1.0) {
                return Err(config_err("aux_perspective.min_overlap", format!("{} must lie in (0, 1)", self.min_overlap)));
            }
            if !(self.min_depth.is_finite() && self.min_depth > 0.0) {
                return Err(config_err("aux_perspective.min_depth", format!("{} must be finite and > 0", self.min_depth)));
            }
            if self.head_conv == 0 {
                return Err(config_err("aux_perspective.head_conv", "must be positive"));
            }
            if self.level >= num_levels {
                return Err(config_err("aux_perspective.level", format!("{} but the neck has {num_levels} outputs", self.level)));
            }
        }
        Ok(())
    }
}


/// Initial bias of the log-depth output: `ln 20 m`, the middle of the detection ranges.
pub const DEPTH_INIT_BIAS: f64 = 2.995_732_273_553_991;

/// The dense targets of a batch on one feature level.
#[derive(Debug, Clone, PartialEq)]
pub struct PerspectiveTargets {
    /// `[B * N, num_classes, H, W]` row-major Gaussian heatmaps (entry `sample * N + camera`).
    pub heatmap: Vec<f32>,
    /// Peak cells as flat indices into `[B * N, H, W]`, ascending, each with its `ln(depth)`.
    pub depth: Vec<(usize, f32)>,
    /// Drawn (box, camera) peaks (the focal loss's normaliser; >= `depth.len()`).
    pub peaks: usize,
}

/// Geometry of the level the targets are drawn on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelGeometry {
    /// Network-input `(height, width)`, pixels.
    pub image_hw: (usize, usize),
    /// Feature `(height, width)`.
    pub feat_hw: (usize, usize),
    /// Pixels per feature cell.
    pub stride: usize,
}

/// The 8 corners of a box row `[cx, cy, cz, w, l, h, yaw, ..]`: the footprint's 4
/// ([`BevFootprint::corners`]) at the bottom and the top face.
fn corners(b: &[f32; 9]) -> [[f64; 3]; 8] {
    let foot = BevFootprint { sample: 0, cx: b[0] as f64, cy: b[1] as f64, width: b[3] as f64, length: b[4] as f64, yaw: b[6] as f64 }.corners();
    let (cz, hh) = (b[2] as f64, b[5] as f64 / 2.0);
    std::array::from_fn(|i| {
        let (x, y) = foot[i % 4];
        [x, y, if i < 4 { cz - hh } else { cz + hh }]
    })
}

/// `m` (row-major 4x4, BEV -> `(u d, v d, d, 1)`) applied to `p`: `(u, v, d)`.
fn project(m: &[f64; 16], p: [f64; 3]) -> (f64, f64, f64) {
    let r = |i: usize| m[i * 4] * p[0] + m[i * 4 + 1] * p[1] + m[i * 4 + 2] * p[2] + m[i * 4 + 3];
    let d = r(2);
    (r(0) / d, r(1) / d, d)
}

/// Draws the targets of a batch: `boxes[s]` / `labels[s]` the rows of sample `s`,
/// `bev_to_img[s * N + n]` its camera `n`'s projection (row-major). See the module docs.
pub fn perspective_targets(
    boxes: &[Vec<[f32; 9]>],
    labels: &[Vec<u32>],
    bev_to_img: &[[f64; 16]],
    num_cams: usize,
    level: LevelGeometry,
    num_classes: usize,
    cfg: &AuxPerspectiveConfig,
) -> PerspectiveTargets {
    let (fh, fw) = level.feat_hw;
    let (ih, iw) = (level.image_hw.0 as f64, level.image_hw.1 as f64);
    let st = level.stride as f64;
    let mut heatmap = vec![0f32; boxes.len() * num_cams * num_classes * fh * fw];
    let mut nearest: HashMap<usize, f64> = HashMap::new();
    let mut peaks = 0;
    for (s, (rows, labs)) in boxes.iter().zip(labels).enumerate() {
        for (b, &lab) in rows.iter().zip(labs) {
            let k = lab as usize;
            if k >= num_classes || b.iter().any(|v| !v.is_finite()) {
                continue;
            }
            let cs = corners(b);
            for cam in 0..num_cams {
                let Some(m) = bev_to_img.get(s * num_cams + cam) else { continue };
                let (u, v, d) = project(m, [b[0] as f64, b[1] as f64, b[2] as f64]);
                if !(d > cfg.min_depth && u >= 0.0 && v >= 0.0 && u < iw && v < ih) {
                    continue;
                }
                let (mut x1, mut y1, mut x2, mut y2) = (u, v, u, v);
                for p in cs {
                    let (cu, cv, cd) = project(m, p);
                    if cd > cfg.min_depth {
                        x1 = x1.min(cu.max(0.0));
                        y1 = y1.min(cv.max(0.0));
                        x2 = x2.max(cu.min(iw));
                        y2 = y2.max(cv.min(ih));
                    }
                }
                let (c0, r0) = (((u / st).floor() as usize).min(fw - 1), ((v / st).floor() as usize).min(fh - 1));
                let rad = gaussian_radius((y2 - y1) / st, (x2 - x1) / st, cfg.min_overlap).floor().max(cfg.min_radius as f64) as i64;
                let plane = ((s * num_cams + cam) * num_classes + k) * fh * fw;
                splat_gaussian(&mut heatmap[plane..plane + fh * fw], 1, (fh, fw), (r0 as i64, c0 as i64), rad);
                let flat = (s * num_cams + cam) * fh * fw + r0 * fw + c0;
                let e = nearest.entry(flat).or_insert(d);
                *e = e.min(d);
                peaks += 1;
            }
        }
    }
    let mut depth: Vec<(usize, f32)> = nearest.into_iter().map(|(i, d)| (i, d.ln() as f32)).collect();
    depth.sort_by_key(|&(i, _)| i);
    PerspectiveTargets { heatmap, depth, peaks }
}

/// The dense outputs of [`AuxPerspectiveHead::forward`], entry `sample * N + camera`.
#[derive(Debug, Clone)]
pub struct AuxPerspectiveOutputs {
    /// `[B * N, num_classes, H, W]` heatmap logits.
    pub heatmap: Tensor,
    /// `[B * N, 1, H, W]` predicted `ln(depth / 1 m)` of a centre in the cell.
    pub log_depth: Tensor,
}

/// The head: `3x3 conv (no bias) -> BN -> ReLU`, then two 1x1 convs: `num_classes` heatmap
/// logits (bias [`HEATMAP_INIT_BIAS`]) and one log depth (bias [`DEPTH_INIT_BIAS`]). Names
/// `shared.conv`, `shared.bn`, `hm`, `depth` (under `aux_perspective.`).
#[derive(Debug, Clone)]
pub struct AuxPerspectiveHead {
    cfg: AuxPerspectiveConfig,
    shared: ConvBnRelu,
    hm: Conv2d,
    depth: Conv2d,
    channels: usize,
    num_classes: usize,
}

impl AuxPerspectiveHead {
    /// A detector's `image_losses` with an optional head: its terms on the online features of
    /// the current frame (training), none without a head.
    pub fn image_losses_of(head: Option<&Self>, features: &ImageFeatures, input: &bevcon_core::detector::DetectorInput, targets: &[BoxTargets]) -> Result<LossTerms> {
        match head {
            Some(p) => p.losses(features, &input.current.rig, targets, true),
            None => Ok(LossTerms::default()),
        }
    }

    /// Builds the head for `channels`-channel image features.
    pub fn new(cfg: &AuxPerspectiveConfig, channels: usize, num_classes: usize, vb: VarBuilder) -> Result<Self> {
        let shared = ConvBnRelu::new(channels, cfg.head_conv, vb.pp("shared"))?;
        let out_conv = |name: &str, cout: usize, bias: f64| -> Result<Conv2d> {
            let ovb = vb.pp(name);
            // created first so that the conv finds it: an initial value only (a checkpoint wins)
            ovb.get_with_hints(cout, "bias", candle_nn::Init::Const(bias))?;
            Ok(Conv2d::new(Conv2dConfig::new(cfg.head_conv, cout, 1, 1, 0), ovb)?)
        };
        let hm = out_conv("hm", num_classes, HEATMAP_INIT_BIAS)?;
        let depth = out_conv("depth", 1, DEPTH_INIT_BIAS)?;
        Ok(Self { cfg: cfg.clone(), shared, hm, depth, channels, num_classes })
    }

    /// The outputs of one level. `level`: `[B, N, C, H, W]`.
    pub fn forward(&self, level: &Tensor, train: bool) -> Result<AuxPerspectiveOutputs> {
        let d = level.dims();
        if d.len() != 5 {
            return Err(config_err("aux_perspective", format!("the level is {d:?}, want [B, N, C, H, W]")));
        }
        check_dims(level, "AuxPerspectiveHead level", &[d[0], d[1], self.channels, d[3], d[4]])?;
        let x = level.reshape((d[0] * d[1], d[2], d[3], d[4]))?;
        let x = self.shared.forward(&x, train)?;
        Ok(AuxPerspectiveOutputs { heatmap: self.hm.forward(&x)?, log_depth: self.depth.forward(&x)? })
    }

    /// The configuration.
    pub fn config(&self) -> &AuxPerspectiveConfig {
        &self.cfg
    }

    /// The level this head reads (`level` of the config) from `features`: the tensor
    /// `[B, N, C, H, W]` and its stride in network-input pixels.
    pub fn level_of<'a>(&self, features: &'a ImageFeatures) -> Result<(&'a Tensor, usize)> {
        features.check()?;
        let li = self.cfg.level;
        let level =
            features.levels.get(li).ok_or_else(|| config_err("aux_perspective.level", format!("{li} but the neck has {} levels", features.levels.len())))?;
        Ok((level, features.strides[li]))
    }

    /// The loss terms `aux.persp.hm` and `aux.persp.depth` of a batch: `features` of the
    /// online view, its `rig` and one [`BoxTargets`] per sample. The head's forward on the
    /// level of [`AuxPerspectiveHead::level_of`], then [`AuxPerspectiveHead::losses_of_outputs`].
    pub fn losses(&self, features: &ImageFeatures, rig: &RigTensors, targets: &[BoxTargets], train: bool) -> Result<LossTerms> {
        let (level, _) = self.level_of(features)?;
        let out = self.forward(level, train)?;
        self.losses_of_outputs(&out, features, rig, targets)
    }

    /// The loss terms of outputs `out` already computed by [`AuxPerspectiveHead::forward`] on
    /// this head's level of `features` (a family that also reads the outputs elsewhere, e.g.
    /// Sparse4D's image-guided queries, runs the forward once): `out.heatmap`
    /// `[B * N, num_classes, H, W]`, `out.log_depth` `[B * N, 1, H, W]`, with `(B, N)` of
    /// `features` and `H, W` of its level; `rig.bev_to_img` `[B, N, 4, 4]`; one target per
    /// sample.
    pub fn losses_of_outputs(&self, out: &AuxPerspectiveOutputs, features: &ImageFeatures, rig: &RigTensors, targets: &[BoxTargets]) -> Result<LossTerms> {
        let (b, n) = features.check()?;
        let (level, stride) = self.level_of(features)?;
        if targets.len() != b {
            return Err(config_err("aux_perspective", format!("{} targets for a batch of {b}", targets.len())));
        }
        check_dims(&rig.bev_to_img, "RigTensors::bev_to_img", &[b, n, 4, 4])?;
        let (fh, fw) = (level.dim(3)?, level.dim(4)?);
        check_dims(&out.heatmap, "AuxPerspectiveOutputs heatmap", &[b * n, self.num_classes, fh, fw])?;
        check_dims(&out.log_depth, "AuxPerspectiveOutputs log_depth", &[b * n, 1, fh, fw])?;
        let mats: Vec<f64> = rig.bev_to_img.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
        let mats: Vec<[f64; 16]> = mats.chunks_exact(16).map(|c| std::array::from_fn(|i| c[i])).collect();
        let mut rows = Vec::with_capacity(b);
        let mut labels = Vec::with_capacity(b);
        for t in targets {
            t.check()?;
            rows.push(target_rows(t)?);
            labels.push(t.labels.clone());
        }
        let geo = LevelGeometry { image_hw: rig.image_hw, feat_hw: (fh, fw), stride };
        let tg = perspective_targets(&rows, &labels, &mats, n, geo, self.num_classes, &self.cfg);
        // In f32 whatever the outputs' dtype (the targets are built in f32).
        let (heatmap, log_depth) = (widen(&out.heatmap)?, widen(&out.log_depth)?);
        let dev = heatmap.device();
        let dtype = heatmap.dtype();
        let target = Tensor::from_vec(tg.heatmap, heatmap.dims(), dev)?.to_dtype(dtype)?;
        let focal = FocalConfig { loss_weight: self.cfg.weight, ..FocalConfig::gaussian_default() };
        let hm = gaussian_focal_loss(&clip_sigmoid(&heatmap, 1e-4)?, &target, None, &focal, Some(tg.peaks.max(1) as f64))?;
        let depth_pred = log_depth.flatten_all()?;
        let depth = if tg.depth.is_empty() {
            (depth_pred.sum_all()? * 0.0)?
        } else {
            let idx: Vec<u32> = tg.depth.iter().map(|&(i, _)| i as u32).collect();
            let want: Vec<f32> = tg.depth.iter().map(|&(_, d)| d).collect();
            let m = idx.len();
            let pred = depth_pred.index_select(&Tensor::from_vec(idx, m, dev)?, 0)?;
            let want = Tensor::from_vec(want, m, dev)?.to_dtype(dtype)?;
            ((pred - want)?.abs()?.mean_all()? * self.cfg.depth_weight)?
        };
        let mut terms = LossTerms::default();
        terms.push("aux.persp.hm", hm);
        terms.push("aux.persp.depth", depth);
        Ok(terms)
    }
}
