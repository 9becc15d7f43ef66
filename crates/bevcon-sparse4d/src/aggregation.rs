//! Deformable feature aggregation (`DeformableFeatureAggregation`) and the depth re-weighting
//! module (`DepthReweightModule`) with its loss.
//!
//! Per anchor: 13 keypoints (7 fixed, 6 learned from the instance feature), projected into
//! every camera, bilinearly sampled on every level ([`bevcon_layers::deform_agg`]), weighted by
//! a softmax over (camera, level, point) per group, re-weighted by the depth confidence at the
//! anchor's range, summed over the keypoints, projected, added to the instance feature.

use bevcon_core::rig::RigTensors;
use bevcon_kernels::profile::timed;
use bevcon_layers::deform_agg::{deformable_aggregation, AggregationMaps};
use bevcon_layers::nn::{dropout, Ffn, Linear, LinearInit};
use bevcon_layers::ops::{relu, softmax, widen};
use candle_core::{DType, Tensor, D};
use candle_nn::VarBuilder;

use crate::anchor::{fixed_scale, keypoints, pad_anchors, project_points, AnchorEncoder};
use crate::config::{DepthModuleConfig, Sparse4dConfig, ANCHOR_SIZE};
use crate::error::{check_dims, config_err, Result};

/// The depth re-weighting module (`head.depth_module`): `depth_fc` = `ffn_layers` residual FFNs
/// (`depth_fc.{i}.layers.*`, PyTorch-default linears, no dropout) and a Linear to the bins
/// (`depth_fc.{ffn_layers}`).
#[derive(Debug, Clone)]
pub struct DepthReweight {
    ffns: Vec<Ffn>,
    fc: Linear,
    depths: Vec<f64>,
    cfg: DepthModuleConfig,
    dims: usize,
}

impl DepthReweight {
    /// Builds it from `vb` = `head.depth_module`.
    pub fn new(cfg: &DepthModuleConfig, dims: usize, vb: VarBuilder) -> Result<Self> {
        let depths = cfg.depths();
        if depths.len() < 2 {
            return Err(config_err("depth_module", format!("{} depth bins; at least 2", depths.len())));
        }
        let d = vb.pp("depth_fc");
        let ffns = (0..cfg.ffn_layers).map(|i| Ffn::with_init(dims, dims, 0.0, LinearInit::Torch, d.pp(i.to_string()))).collect::<std::result::Result<Vec<_>, _>>()?;
        let fc = Linear::new(dims, depths.len(), LinearInit::Torch, d.pp(cfg.ffn_layers.to_string()))?;
        Ok(Self { ffns, fc, depths, cfg: cfg.clone(), dims })
    }

    /// The bin depths.
    pub fn depths(&self) -> &[f64] {
        &self.depths
    }

    /// The confidence `[B, A, P, 1]` of features `[B, A, P, C]` at the range of `centre_xy`
    /// `[B, A, 2]`: the softmax over the bins, weighted by the linear interpolation weights of
    /// the range between its two nearest bins (range clamped into the bins), divided by the sum
    /// of the squared interpolation weights (the reference's normalisation). In f32 for
    /// half-precision features (the softmax's output and the interpolation are widened; the
    /// depth loss takes its log): the result's dtype is `bevcon_layers::ops::at_least_f32` of
    /// the features'.
    pub fn confidence(&self, features: &Tensor, centre_xy: &Tensor) -> Result<Tensor> {
        let (b, a, p, _) = features.dims4()?;
        check_dims(features, "DepthReweight features", &[b, a, p, self.dims])?;
        check_dims(centre_xy, "DepthReweight centre", &[b, a, 2])?;
        let mut x = features.clone();
        for f in &self.ffns {
            x = f.forward(&x.reshape((b * a, p, self.dims))?, false)?.reshape((b, a, p, self.dims))?;
        }
        // the logits are widened before the softmax: the depth loss's gradient 1 / conf then
        // meets the softmax's Jacobian in f32 (in f16 it would overflow where conf is small)
        let prob = softmax(&widen(&self.fc.forward(&x)?)?, 3)?; // [B, A, P, nb]
        let nb = self.depths.len();
        let max_d = self.depths[nb - 1];
        let range = centre_xy.to_dtype(prob.dtype())?.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.clamp(self.cfg.min_depth + 1e-5, max_d - 1e-5)?; // [B, A, 1]
        let bins: Vec<f32> = self.depths.iter().map(|&d| d as f32).collect();
        let bins = Tensor::from_vec(bins, (1, 1, nb), features.device())?.to_dtype(prob.dtype())?;
        let w = relu(&(range.broadcast_sub(&bins)?.abs()? * (-1.0 / self.cfg.interval))?.affine(1.0, 1.0)?)?; // [B, A, nb]
        let scale = w.sqr()?.sum_keepdim(D::Minus1)?; // [B, A, 1]
        let w = w.broadcast_div(&scale)?.unsqueeze(2)?; // [B, A, 1, nb]
        Ok(prob.broadcast_mul(&w)?.sum_keepdim(D::Minus1)?)
    }
}

/// One decoder layer's deformable feature aggregation (`head.layers.{7 i + 2}`): names
/// `kps_generator.learnable_fc`, `weights_fc`, `output_proj`.
#[derive(Debug, Clone)]
pub struct FeatureAggregation {
    learnable_fc: Option<Linear>,
    fusion: Option<Linear>,
    fusion_cfg: crate::config::TemporalFusionConfig,
    temporal_embed: bool,
    weights_fc: Linear,
    output_proj: Linear,
    fix_scale: Vec<[f64; 3]>,
    num_learnable: usize,
    num_groups: usize,
    num_cams: usize,
    num_levels: usize,
    proj_drop: f64,
    dims: usize,
}

impl FeatureAggregation {
    /// Builds it from `vb` = `head.layers.{7 i + 2}`. Initialisation as the reference:
    /// `weights_fc` zeros (uniform weights at the start), `output_proj` and `learnable_fc`
    /// Xavier-uniform with zero bias.
    pub fn new(cfg: &Sparse4dConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.embed_dims;
        let np = cfg.num_pts();
        let learnable_fc = if cfg.num_learnable_pts > 0 { Some(Linear::new(c, cfg.num_learnable_pts * 3, LinearInit::Xavier, vb.pp("kps_generator.learnable_fc"))?) } else { None };
        let fusion = if cfg.has_fusion_layer() { Some(Linear::new(2 * c, c, LinearInit::Xavier, vb.pp("temp_module.fusion_layer"))?) } else { None };
        Ok(Self {
            learnable_fc,
            fusion,
            fusion_cfg: cfg.temporal_fusion.clone(),
            temporal_embed: cfg.use_temporal_anchor_embed,
            weights_fc: Linear::new(c, cfg.num_groups * cfg.num_cams * cfg.num_levels() * np, LinearInit::Zeros, vb.pp("weights_fc"))?,
            output_proj: Linear::new(c, c, LinearInit::Xavier, vb.pp("output_proj"))?,
            fix_scale: cfg.fix_scale.clone(),
            num_learnable: cfg.num_learnable_pts,
            num_groups: cfg.num_groups,
            num_cams: cfg.num_cams,
            num_levels: cfg.num_levels(),
            proj_drop: cfg.proj_drop,
            dims: c,
        })
    }

    /// Keypoints per anchor.
    pub fn num_pts(&self) -> usize {
        self.fix_scale.len() + self.num_learnable
    }

    /// The keypoints `[B, A, P, 3]` of anchors `[B, A, 11]` with instance features `[B, A, C]`.
    pub fn keypoints(&self, anchor: &Tensor, feature: &Tensor) -> Result<Tensor> {
        let (b, a, _) = anchor.dims3()?;
        let mut scale = fixed_scale(&self.fix_scale, b, a, anchor.dtype(), anchor.device())?;
        if let Some(fc) = &self.learnable_fc {
            // the learned offsets leave the network in the anchor's dtype (f32 geometry)
            let learned = candle_nn::ops::sigmoid(&fc.forward(feature)?.to_dtype(anchor.dtype())?)?.affine(1.0, -0.5)?.reshape((b, a, self.num_learnable, 3))?;
            scale = Tensor::cat(&[&scale, &learned], 2)?;
        }
        keypoints(anchor, &scale)
    }

    /// `feature` `[B, A, C]` (also the residual), `anchor` `[B, A, 11]`, `anchor_embed`
    /// `[B, A, C]`, the maps and rig of the batch -> `[B, A, C]` (single frame; a model with the
    /// fusion layer fuses the frame with zeros, as the reference without a feature queue).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(&self, feature: &Tensor, anchor: &Tensor, anchor_embed: &Tensor, maps: &AggregationMaps, rig: &RigTensors, depth: Option<&DepthReweight>, train: bool) -> Result<Tensor> {
        self.forward_frames(feature, anchor, anchor_embed, maps, rig, &[], None, depth, train)
    }

    /// [`Self::forward`] over the current frame and `prev` previous frames (oldest first): each
    /// frame's keypoints are the current ones moved back by the anchor's velocity times the
    /// frame's age, seen through that frame's cameras ([`PrevFrame::rig`]); its weights read the
    /// anchor projected into that frame (embedded by `encoder` when `use_temporal_anchor_embed`),
    /// its depth re-weighting that anchor's range; the frames' keypoint features are fused
    /// oldest first ([`crate::config::TemporalFusionConfig`]), then summed over keypoints.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_frames(&self, feature: &Tensor, anchor: &Tensor, anchor_embed: &Tensor, maps: &AggregationMaps, rig: &RigTensors, prev: &[PrevFrame], encoder: Option<&AnchorEncoder>, depth: Option<&DepthReweight>, train: bool) -> Result<Tensor> {
        let (b, a, c) = feature.dims3()?;
        check_dims(feature, "FeatureAggregation feature", &[b, a, self.dims])?;
        check_dims(anchor, "FeatureAggregation anchor", &[b, a, ANCHOR_SIZE])?;
        check_dims(anchor_embed, "FeatureAggregation anchor_embed", &[b, a, self.dims])?;
        let (n, l, g, p) = (self.num_cams, self.num_levels, self.num_groups, self.num_pts());
        for m in std::iter::once(maps).chain(prev.iter().map(|f| &f.maps)) {
            if m.cams() != n || m.levels() != l || m.batch() != b || m.channels() != c {
                return Err(config_err(
                    "num_cams",
                    format!("the maps have B {}, {} cameras, {} levels, {} channels; the layer wants B {b}, {n}, {l}, {c}", m.batch(), m.cams(), m.levels(), m.channels()),
                ));
            }
        }
        let kp = self.keypoints(anchor, feature)?; // [B, A, P, 3]
        let frame_features = |maps: &AggregationMaps, rig: &RigTensors, kp: &Tensor, anchor: &Tensor, embed: &Tensor| -> Result<Tensor> {
            let logits = self.weights_fc.forward(&(feature + embed)?)?.reshape((b, a, n * l * p, g))?;
            let weights = softmax(&logits, 2)?.reshape((b, a, n, l, p, g))?.permute((0, 1, 4, 2, 3, 5))?.reshape((b, a * p, n, l, g))?;
            let points = project_points(&kp.reshape((b, a * p, 3))?, rig)?; // [B, A P, N, 2]
            let sampled = timed("sparse4d.aggregation", || deformable_aggregation(maps, &points, &weights))?.reshape((b, a, p, c))?;
            Ok(match depth {
                Some(d) => sampled.broadcast_mul(&d.confidence(&sampled, &anchor.narrow(D::Minus1, 0, 2)?)?.to_dtype(sampled.dtype())?)?,
                None => sampled,
            })
        };
        let mut fused: Option<Tensor> = if self.fusion.is_some() && prev.is_empty() { Some(Tensor::zeros((b, a, p, c), feature.dtype(), feature.device())?) } else { None };
        let mut join = |next: Tensor, age: Option<&Tensor>| -> Result<()> {
            fused = Some(match (fused.take(), &self.fusion) {
                (None, _) => next,
                (Some(f), None) => (f + next)?,
                (Some(f), Some(fc)) => {
                    let next = match age {
                        // alpha^|beta dt| per sample
                        Some(dt) => {
                            let w = (dt.to_dtype(next.dtype())?.abs()? * (self.fusion_cfg.beta * self.fusion_cfg.alpha.ln()))?.exp()?;
                            next.broadcast_mul(&w.reshape((b, 1, 1, 1))?)?
                        }
                        None => next,
                    };
                    fc.forward(&Tensor::cat(&[&f, &next], D::Minus1)?)?
                }
            });
            Ok(())
        };
        for (i, f) in prev.iter().enumerate() {
            let ta = project_anchor(anchor, &f.cur_to_prev, &f.dt)?;
            let te = match (self.temporal_embed, encoder) {
                (true, Some(e)) => e.forward(&ta)?,
                _ => anchor_embed.clone(),
            };
            let dt = f.dt.to_dtype(kp.dtype())?.reshape((b, 1, 1, 1))?;
            let vel = anchor.narrow(D::Minus1, 8, 3)?.unsqueeze(2)?; // [B, A, 1, 3]
            let kp_f = kp.broadcast_sub(&vel.broadcast_mul(&dt)?)?;
            let next = frame_features(&f.maps, &f.rig, &kp_f, &ta, &te)?;
            // the age of the newer frame joining: this frame's for i > 0 (the reference's
            // interval list, oldest first); the oldest frame starts the fusion
            join(next, if i == 0 { None } else { Some(&f.dt) })?;
        }
        let cur = frame_features(maps, rig, &kp, anchor, anchor_embed)?;
        let zero = Tensor::zeros(b, DType::F64, feature.device())?;
        join(cur, Some(&zero))?;
        let sampled = fused.ok_or_else(|| config_err("num_frames", "no frame aggregated"))?;
        let out = self.output_proj.forward(&sampled.sum(2)?)?;
        Ok((dropout(&out, self.proj_drop, train)? + feature)?)
    }
}

/// A previous frame as the aggregation reads it (built from the model's `History`).
#[derive(Debug, Clone)]
pub struct PrevFrame {
    /// Its image features (no gradient).
    pub maps: AggregationMaps,
    /// A rig whose `bev_to_img` maps points of the **current** BEV frame into this frame's
    /// images (its own `bev_to_img` times `cur_to_prev`), `image_hw` its network input.
    pub rig: RigTensors,
    /// `[B, 4, 4]` current BEV frame -> this frame's BEV frame.
    pub cur_to_prev: Tensor,
    /// `[B]` f64 seconds from this frame to the current one.
    pub dt: Tensor,
}

/// The reference's `anchor_projection` of anchors `[B, A, 11]` into an earlier frame: the centre
/// moved back by the velocity times `dt` (`[B]` seconds), then `cur_to_prev` (`[B, 4, 4]`); the
/// heading (cos, sin) and the velocity rotated; sizes kept.
pub fn project_anchor(anchor: &Tensor, cur_to_prev: &Tensor, dt: &Tensor) -> Result<Tensor> {
    let (b, a, _) = anchor.dims3()?;
    check_dims(anchor, "project_anchor anchor", &[b, a, ANCHOR_SIZE])?;
    check_dims(cur_to_prev, "project_anchor cur_to_prev", &[b, 4, 4])?;
    check_dims(dt, "project_anchor dt", &[b])?;
    let m = cur_to_prev.to_dtype(anchor.dtype())?;
    let rt = m.narrow(1, 0, 3)?.narrow(2, 0, 3)?.transpose(1, 2)?.contiguous()?; // [B, 3, 3] = R^T
    let t = m.narrow(1, 0, 3)?.narrow(2, 3, 1)?.squeeze(2)?.unsqueeze(1)?; // [B, 1, 3]
    let dt = dt.to_dtype(anchor.dtype())?.reshape((b, 1, 1))?;
    let vel = anchor.narrow(D::Minus1, 8, 3)?;
    let centre = anchor.narrow(D::Minus1, 0, 3)?.broadcast_sub(&vel.broadcast_mul(&dt)?)?;
    let centre = centre.matmul(&rt)?.broadcast_add(&t)?;
    let (sin, cos) = (anchor.narrow(D::Minus1, 6, 1)?, anchor.narrow(D::Minus1, 7, 1)?);
    let zero = sin.zeros_like()?;
    let dir = Tensor::cat(&[&cos, &sin, &zero], D::Minus1)?.matmul(&rt)?; // rotated (cos, sin)
    let vel = vel.matmul(&rt)?;
    Ok(Tensor::cat(&[&centre, &anchor.narrow(D::Minus1, 3, 3)?, &dir.narrow(D::Minus1, 1, 1)?, &dir.narrow(D::Minus1, 0, 1)?, &vel], D::Minus1)?)
}

/// The depth loss of the ground-truth boxes of a batch (see [`DepthModuleConfig`]): `gt`
/// anchors per sample (`[1, n_s, 11]`), the fixed keypoint scales, the maps and rig. Returns
/// `sum_s sum_boxes sum_points -log(conf) / max(total boxes, 1) / P_fixed` (confidences
/// clamped to at least 1e-12), a scalar with a graph. The features are the mean over cameras
/// and levels of the bilinear samples (cameras that do not see a point contribute zeros, as the
/// reference's `.mean(2).mean(2)`), one aggregation call for the batch with the samples padded
/// to the same number of boxes (padding rows get zero weight).
pub fn depth_loss(depth: &DepthReweight, fix_scale: &[[f64; 3]], gt: &[Tensor], maps: &AggregationMaps, rig: &RigTensors) -> Result<Tensor> {
    let (n, l, c, b) = (maps.cams(), maps.levels(), maps.channels(), maps.batch());
    let p = fix_scale.len();
    if gt.len() != b {
        return Err(config_err("depth_module", format!("{} samples of targets for a batch of {b}", gt.len())));
    }
    let counts: Vec<usize> = gt.iter().map(|t| t.dim(1)).collect::<std::result::Result<_, _>>()?;
    let total: usize = counts.iter().sum();
    let m_max = counts.iter().copied().max().unwrap_or(0);
    if total == 0 {
        return Ok((widen(&depth.fc.weight().sum_all()?)? * 0.0)?);
    }
    let like = gt.iter().find(|t| t.dim(1).is_ok_and(|m| m > 0)).ok_or_else(|| config_err("depth_module", "no boxes"))?;
    let (dt, dev) = (like.dtype(), like.device().clone());
    let mut anchors = Vec::with_capacity(b);
    let mut wts = Vec::with_capacity(b);
    for (t, &m) in gt.iter().zip(&counts) {
        check_dims(t, "depth_loss gt", &[1, m, ANCHOR_SIZE])?;
        anchors.push(pad_anchors(t, m_max)?);
        let mut w: Vec<f32> = Vec::with_capacity(m_max * p);
        for i in 0..m_max {
            for _ in 0..p {
                w.push(if i < m { 1.0 / (n * l) as f32 } else { 0.0 });
            }
        }
        wts.push(Tensor::from_vec(w, (1, m_max * p, 1, 1, 1), &dev)?.to_dtype(dt)?.broadcast_as((1, m_max * p, n, l, 1))?.contiguous()?);
    }
    let anchors = Tensor::cat(&anchors, 0)?; // [B, M, 11]
    let weights = Tensor::cat(&wts, 0)?; // [B, M P, N, L, 1]
    let kp = keypoints(&anchors, &fixed_scale(fix_scale, b, m_max, dt, &dev)?)?.reshape((b, m_max * p, 3))?;
    let points = project_points(&kp, rig)?;
    let feat = deformable_aggregation(maps, &points, &weights)?.reshape((b, m_max, p, c))?;
    let mut acc: Option<Tensor> = None;
    for (s, &m) in counts.iter().enumerate() {
        if m == 0 {
            continue;
        }
        let f = feat.narrow(0, s, 1)?.narrow(1, 0, m)?;
        let conf = depth.confidence(&f, &gt[s].narrow(2, 0, 2)?)?.clamp(1e-12, f64::INFINITY)?;
        let term = conf.log()?.sum_all()?.neg()?;
        acc = Some(match acc {
            None => term,
            Some(a) => (a + term)?,
        });
    }
    let acc = acc.ok_or_else(|| config_err("depth_module", "no boxes"))?;
    Ok((acc * (1.0 / total as f64 / p as f64))?)
}

