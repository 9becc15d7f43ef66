//! Perspective Regional Contrast (paper §III-D) with scale-aware pooling.
//!
//! An instance is a (sample, camera, object) triple with a 2D box in both views of a contrastive
//! pair ([`match_regions`]). Each box is shrunk about its centre by gamma ([`shrink_rect`]), its
//! feature pooled by RoI Align from every contrasted neck level ([`pool_regions`]), projected,
//! L2-normalised and contrasted with the layers crate's contrastive loss (frame ids = sample
//! index, so `frame` negatives are the other objects of every camera of the same sample).
//! `L_pers = mean_j L_pers^j`. Regions are shrunk about the projected (unclipped) box's centre
//! and clipped to the image (`pers.shrink_about`), a pair whose visible fractions differ by more
//! than `pers.max_visibility_gap` between the views is dropped, and the same object seen by two
//! cameras is not its own negative (`pers.mask_same_object`). The online side comes from the online features `P`, the target
//! side from the EMA features `P'` (detached by the EMA twin): gradient reaches the online
//! backbone only. The projection head is applied to both sides.

use std::collections::{HashMap, HashSet};

use bevcon_layers::contrastive::{contrastive_loss_masked, l2_normalize, NotNegatives};
use bevcon_layers::roi_align::{roi_align, RoiAlignConfig};
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::bevcon::config::{PerspectiveConfig, ShrinkCenter};
use crate::bevcon::projection::{graph_zero, ProjectionConfig, ProjectionHead};
use crate::error::{CoreError, Result};
use crate::targets::{visible_fraction, Box2d};
use crate::view::ImageFeatures;

/// One (sample, camera, object) with a 2D box in both views.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionPair {
    /// Sample index.
    pub sample: usize,
    /// Camera index.
    pub camera: usize,
    /// Object id.
    pub instance_id: u64,
    /// The online view's box `[x1, y1, x2, y2]` (network-input pixels).
    pub online: [f32; 4],
    /// The target view's box.
    pub target: [f32; 4],
    /// The online view's projected box before clipping ([`Box2d::full`]).
    pub online_full: [f32; 4],
    /// The target view's projected box before clipping.
    pub target_full: [f32; 4],
}

impl RegionPair {
    /// The visible fractions (online, target) of the object's projected box
    /// ([`crate::targets::visible_fraction`]).
    pub fn visible_fractions(&self) -> (f64, f64) {
        (visible_fraction(&self.online, &self.online_full), visible_fraction(&self.target, &self.target_full))
    }
}

/// Matches the 2D boxes of the two views on (sample, camera, instance id); boxes present in
/// only one view are dropped. Pairs keep the online view's order. Errors when a (sample,
/// camera, id) repeats within one view.
pub fn match_regions(online: &[Box2d], target: &[Box2d]) -> Result<Vec<RegionPair>> {
    let mut by_key = HashMap::with_capacity(target.len());
    for b in target {
        if by_key.insert((b.sample, b.camera, b.instance_id), (b.rect, b.full)).is_some() {
            return Err(CoreError::Contract(format!("match_regions: (sample {}, camera {}, id {}) repeats in the target view", b.sample, b.camera, b.instance_id)));
        }
    }
    let mut seen = HashSet::with_capacity(online.len());
    let mut pairs = Vec::new();
    for a in online {
        let key = (a.sample, a.camera, a.instance_id);
        if !seen.insert(key) {
            return Err(CoreError::Contract(format!("match_regions: (sample {}, camera {}, id {}) repeats in the online view", a.sample, a.camera, a.instance_id)));
        }
        if let Some(&(rect, full)) = by_key.get(&key) {
            pairs.push(RegionPair { sample: a.sample, camera: a.camera, instance_id: a.instance_id, online: a.rect, target: rect, online_full: a.full, target_full: full });
        }
    }
    Ok(pairs)
}

/// Shrinks `[x1, y1, x2, y2]` about its centre by `gamma` in width and height (scale-aware
/// pooling): centre kept, width and height multiplied by gamma.
pub fn shrink_rect(rect: [f32; 4], gamma: f64) -> [f32; 4] {
    let [x1, y1, x2, y2] = rect.map(|v| v as f64);
    let (cx, cy) = ((x1 + x2) / 2.0, (y1 + y2) / 2.0);
    let (hw, hh) = ((x2 - x1) * gamma / 2.0, (y2 - y1) * gamma / 2.0);
    [(cx - hw) as f32, (cy - hh) as f32, (cx + hw) as f32, (cy + hh) as f32]
}

/// The region pooled for one 2D box: `rect` (clipped to the image) and `full` (the projected
/// box before clipping) shrunk by `scale` about the centre `about` says, inside the image.
/// `None` when nothing of the shrunk box is in the image (`projected` only).
pub fn pooled_region(rect: [f32; 4], full: [f32; 4], scale: f64, about: ShrinkCenter) -> Option<[f32; 4]> {
    match about {
        ShrinkCenter::Clipped => Some(shrink_rect(rect, scale)),
        ShrinkCenter::Projected => {
            let s = shrink_rect(full, scale);
            // `rect` = `full` clipped to the image, and the shrunk box lies inside `full`, so
            // clipping it to `rect` clips it to the image.
            let r = [s[0].max(rect[0]), s[1].max(rect[1]), s[2].min(rect[2]), s[3].min(rect[3])];
            (r[2] > r[0] && r[3] > r[1]).then_some(r)
        }
    }
}

/// RoI Align of 2D boxes on one neck level, averaged to one C-vector per box.
///
/// - `level`: `[B, N, C, H, W]` (flattened to `B * N` RoI batch entries, entry `sample * N +
///   camera`).
/// - `stride`: the level's stride in network-input pixels (`spatial_scale = 1 / stride`).
/// - `regions`: `(sample, camera, [x1, y1, x2, y2])` in network-input pixels.
///
/// RoI Align with `aligned = true`, output `roi_size x roi_size`, `sampling_ratio`. Returns
/// `[M, C]`. Differentiable in `level`.
pub fn pool_regions(level: &Tensor, stride: usize, regions: &[(usize, usize, [f32; 4])], roi_size: usize, sampling_ratio: i32) -> Result<Tensor> {
    let (b, n, c, h, w) = match level.dims() {
        [b, n, c, h, w] => (*b, *n, *c, *h, *w),
        d => return Err(CoreError::Shape { what: "pool_regions level".into(), expected: "[B, N, C, H, W]".into(), got: format!("{d:?}") }),
    };
    if stride == 0 {
        return Err(CoreError::Contract("pool_regions: stride 0".into()));
    }
    let m = regions.len();
    if m == 0 {
        return Ok(Tensor::zeros((0, c), level.dtype(), level.device())?);
    }
    let mut rois = Vec::with_capacity(m * 5);
    for &(s, cam, r) in regions {
        if s >= b || cam >= n {
            return Err(CoreError::Contract(format!("pool_regions: box of sample {s}, camera {cam}, but the features have B = {b}, N = {n}")));
        }
        rois.extend_from_slice(&[(s * n + cam) as f64, r[0] as f64, r[1] as f64, r[2] as f64, r[3] as f64]);
    }
    let rois = Tensor::from_vec(rois, (m, 5), level.device())?.to_dtype(level.dtype())?;
    let flat = level.reshape((b * n, c, h, w))?;
    let cfg = RoiAlignConfig { output_size: (roi_size, roi_size), spatial_scale: 1.0 / stride as f64, sampling_ratio, aligned: true, clockwise: false };
    Ok(roi_align(&flat, &rois, &cfg)?.mean(3)?.mean(2)?)
}

/// What [`PerspectiveContrast::forward`] returns.
#[derive(Debug, Clone)]
pub struct PerspectiveLoss {
    /// `L_pers = mean_j L_pers^j` (scalar; without lambda_pers).
    pub total: Tensor,
    /// `(level index, L_pers^j)` for every contrasted level.
    pub levels: Vec<(usize, Tensor)>,
    /// Number of (sample, camera, object) triples contrasted.
    pub pairs: usize,
    /// Triples in both views left out: the visible fractions differ by more than
    /// `pers.max_visibility_gap`, or the shrunk region is outside the image in a view.
    pub dropped: usize,
    /// Ordered pairs of contrasted triples that are the same object (two cameras) and so not
    /// negatives of each other (`pers.mask_same_object`).
    pub masked: usize,
}

/// The Perspective Regional Contrast module.
///
/// Variables under its `VarBuilder`: `proj.p{level}.{fc1,fc2}.{weight,bias}` per contrasted
/// level, or `proj.{fc1,fc2}.*` when shared (`pers.share_proj`).
#[derive(Debug, Clone)]
pub struct PerspectiveContrast {
    cfg: PerspectiveConfig,
    level_channels: Vec<usize>,
    levels: Vec<usize>,
    heads: Vec<ProjectionHead>,
}

impl PerspectiveContrast {
    /// Builds the module for a neck with `level_channels[j]` channels at level j, contrasting
    /// `pers.levels` (all by default), projecting to `proj_dim`.
    pub fn new(cfg: &PerspectiveConfig, proj_dim: usize, level_channels: &[usize], vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        if level_channels.is_empty() {
            return Err(CoreError::Contract("PerspectiveContrast: the neck has no level".into()));
        }
        let levels: Vec<usize> = cfg.levels.clone().unwrap_or_else(|| (0..level_channels.len()).collect());
        if let Some(bad) = levels.iter().find(|&&l| l >= level_channels.len()) {
            return Err(CoreError::Config { key: "pers.levels".into(), message: format!("level {bad} but the neck has {} levels", level_channels.len()) });
        }
        let hidden = |c: usize| cfg.proj_hidden.unwrap_or(c);
        let heads = if cfg.share_proj {
            let c = level_channels[levels[0]];
            if levels.iter().any(|&l| level_channels[l] != c) {
                return Err(CoreError::Config { key: "pers.share_proj".into(), message: format!("a shared head needs equal channels, the levels have {level_channels:?}") });
            }
            vec![ProjectionHead::new(ProjectionConfig { in_dim: c, hidden: hidden(c), out_dim: proj_dim }, vb.pp("proj"))?]
        } else {
            levels
                .iter()
                .map(|&l| {
                    let c = level_channels[l];
                    ProjectionHead::new(ProjectionConfig { in_dim: c, hidden: hidden(c), out_dim: proj_dim }, vb.pp(format!("proj.p{l}")))
                })
                .collect::<Result<Vec<_>>>()?
        };
        Ok(Self { cfg: cfg.clone(), level_channels: level_channels.to_vec(), levels, heads })
    }

    /// The configuration.
    pub fn config(&self) -> &PerspectiveConfig {
        &self.cfg
    }
    /// The contrasted levels.
    pub fn levels(&self) -> &[usize] {
        &self.levels
    }
    /// The projection head of the k-th contrasted level.
    pub fn head(&self, k: usize) -> Result<&ProjectionHead> {
        let i = if self.cfg.share_proj { 0 } else { k };
        self.heads.get(i).ok_or_else(|| CoreError::Contract(format!("PerspectiveContrast: no head {k}")))
    }

    /// `L_pers` of a batch.
    ///
    /// - `online`: the online encoder's features (levels `[B, N, C_j, H_j, W_j]`, strides);
    /// - `target`: the EMA encoder's features of the other view (same B, N, levels; detached);
    /// - `boxes_online`, `boxes_target`: each view's 2D boxes (network-input pixels of that view).
    ///
    /// Returns the mean over the contrasted levels and each level's loss; with no pair, zeros
    /// that still have a graph.
    pub fn forward(&self, online: &ImageFeatures, target: &ImageFeatures, boxes_online: &[Box2d], boxes_target: &[Box2d]) -> Result<PerspectiveLoss> {
        let (b, n) = online.check()?;
        let (bt, nt) = target.check()?;
        if (b, n) != (bt, nt) || online.levels.len() != target.levels.len() || online.strides != target.strides {
            return Err(CoreError::Contract(format!(
                "PerspectiveContrast: online features (B {b}, N {n}, strides {:?}) and target features (B {bt}, N {nt}, strides {:?}) differ",
                online.strides, target.strides
            )));
        }
        if online.levels.len() != self.level_channels.len() {
            return Err(CoreError::Contract(format!("PerspectiveContrast: {} levels, built for {}", online.levels.len(), self.level_channels.len())));
        }
        for (j, (a, t)) in online.levels.iter().zip(&target.levels).enumerate() {
            if a.dims() != t.dims() || a.dim(2)? != self.level_channels[j] {
                return Err(CoreError::Shape {
                    what: format!("image features level {j} (online vs target)"),
                    expected: format!("equal, with C = {}", self.level_channels[j]),
                    got: format!("{:?} vs {:?}", a.dims(), t.dims()),
                });
            }
        }
        let matched = match_regions(boxes_online, boxes_target)?;
        let scale = self.cfg.scale();
        let about = self.cfg.shrink_about;
        let mut pairs = Vec::with_capacity(matched.len());
        let (mut reg_a, mut reg_b) = (Vec::with_capacity(matched.len()), Vec::with_capacity(matched.len()));
        for p in &matched {
            let (va, vb) = p.visible_fractions();
            if (va - vb).abs() > self.cfg.max_visibility_gap {
                continue;
            }
            let (Some(ra), Some(rb)) = (pooled_region(p.online, p.online_full, scale, about), pooled_region(p.target, p.target_full, scale, about)) else {
                continue;
            };
            reg_a.push((p.sample, p.camera, ra));
            reg_b.push((p.sample, p.camera, rb));
            pairs.push(*p);
        }
        let dropped = matched.len() - pairs.len();
        let frame_ids: Vec<u32> = pairs.iter().map(|p| p.sample as u32).collect();
        let not_negatives = self.cfg.mask_same_object.then(|| {
            // The same id in another sample of the batch (`batch` negatives) is the same object too.
            let objects: Vec<u64> = pairs.iter().map(|p| p.instance_id).collect();
            NotNegatives::same_group(&objects)
        });
        let masked = not_negatives.as_ref().map_or(0, |m| m.count());
        let ccfg = self.cfg.contrastive();
        let mut levels = Vec::with_capacity(self.levels.len());
        let mut sum: Option<Tensor> = None;
        for (k, &j) in self.levels.iter().enumerate() {
            let (pa, pb) = (&online.levels[j], &target.levels[j]);
            let loss = if pairs.is_empty() {
                graph_zero(&[pa, pb])?
            } else {
                let stride = online.strides[j];
                let fa = pool_regions(pa, stride, &reg_a, self.cfg.roi_size, self.cfg.sampling_ratio)?;
                let fb = pool_regions(pb, stride, &reg_b, self.cfg.roi_size, self.cfg.sampling_ratio)?;
                let head = self.head(k)?;
                let za = l2_normalize(&head.forward(&fa)?, 1e-12)?;
                let zb = l2_normalize(&head.forward(&fb)?, 1e-12)?;
                contrastive_loss_masked(&za, &zb, &frame_ids, not_negatives.as_ref(), &ccfg)?
            };
            sum = Some(match sum {
                None => loss.clone(),
                Some(s) => (s + &loss)?,
            });
            levels.push((j, loss));
        }
        let sum = sum.ok_or_else(|| CoreError::Contract("PerspectiveContrast: no contrasted level".into()))?;
        let total = (sum / self.levels.len() as f64)?;
        Ok(PerspectiveLoss { total, levels, pairs: pairs.len(), dropped, masked })
    }
}
