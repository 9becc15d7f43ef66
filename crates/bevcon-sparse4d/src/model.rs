//! The whole detector: image encoder + decoder ([`Sparse4dView`]) + set-prediction head, the
//! depth module's loss on the online image features, and the anchors' initialisation.

use bevcon_core::detector::{DetectionHead, Detector, DetectorInput, ImageEncoder, LossTerms};
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::{ImageFeatures, ViewTransform};
use bevcon_heads::encoder::ResNetFpnEncoder;
use bevcon_kernels::profile::timed;
use bevcon_layers::deform_agg::AggregationMaps;
use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::aggregation::depth_loss;
use crate::anchor::{anchors_of_targets, grid_anchors, within_range};
use crate::config::{Sparse4dConfig, ANCHOR_SIZE};
use crate::error::{config_err, Result};
use crate::head::Sparse4dHead;
use crate::view::Sparse4dView;

/// Builds the image encoder from the model's root `vb` (`img_backbone.`, `img_neck.`), so BEVCon
/// can build an EMA twin from another variable set with identical names.
pub fn build_encoder(cfg: &Sparse4dConfig, vb: VarBuilder) -> Result<ResNetFpnEncoder> {
    cfg.validate()?;
    Ok(ResNetFpnEncoder::new(&cfg.img_backbone, &cfg.img_neck, cfg.feature_strides(), vb)?)
}

/// Sparse4D v1 (single frame). Names from the root: `img_backbone.`, `img_neck.`, `head.` (the
/// public Sparse4D v1 checkpoints' keys).
#[derive(Debug, Clone)]
pub struct Sparse4d {
    cfg: Sparse4dConfig,
    encoder: ResNetFpnEncoder,
    view: Sparse4dView,
    head: Sparse4dHead,
}

impl Sparse4d {
    /// Builds the model from the root `vb`. For a fresh (not loaded) model call
    /// [`Sparse4d::init_anchors`] afterwards.
    pub fn new(cfg: &Sparse4dConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        Ok(Self { cfg: cfg.clone(), encoder: build_encoder(cfg, vb.clone())?, view: Sparse4dView::new(cfg, vb.pp("head"))?, head: Sparse4dHead::new(cfg, vb.pp("head"))? })
    }

    /// Builds a fresh model in `varmap` (on `dev`, f32) with the given initial anchors (or the
    /// fallback grid).
    pub fn fresh(cfg: &Sparse4dConfig, varmap: &VarMap, dev: &Device, anchors: Option<&[[f32; ANCHOR_SIZE]]>) -> Result<Self> {
        let m = Self::new(cfg, VarBuilder::from_varmap(varmap, candle_core::DType::F32, dev))?;
        m.init_anchors(varmap, anchors)?;
        Ok(m)
    }

    /// Sets `head.instance_bank.anchor` to the first `num_anchor` rows of `anchors` (the
    /// k-means file of `bevcon data anchors`), or to [`grid_anchors`] over
    /// `anchor_grid_range` when `None`. Errors when fewer rows than anchors are given.
    pub fn init_anchors(&self, varmap: &VarMap, anchors: Option<&[[f32; ANCHOR_SIZE]]>) -> Result<()> {
        let a = self.cfg.num_anchor;
        let rows: Vec<[f32; ANCHOR_SIZE]> = match anchors {
            Some(r) if r.len() < a => return Err(config_err("anchors", format!("the file has {} anchors, num_anchor is {a}", r.len()))),
            Some(r) => r[..a].to_vec(),
            None => grid_anchors(a, self.cfg.anchor_grid_range),
        };
        if let Some((i, _)) = rows.iter().enumerate().find(|(_, r)| r.iter().any(|v| !v.is_finite())) {
            return Err(config_err("anchors", format!("anchor {i} has a non-finite value")));
        }
        let data = varmap.data().lock().map_err(|_| config_err("varmap", "poisoned lock"))?;
        let var = data.get("head.instance_bank.anchor").ok_or_else(|| config_err("anchors", "head.instance_bank.anchor is not in the varmap"))?;
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        var.set(&Tensor::from_vec(flat, (a, ANCHOR_SIZE), var.device())?.to_dtype(var.dtype())?)?;
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &Sparse4dConfig {
        &self.cfg
    }
    /// The image encoder.
    pub fn image_encoder(&self) -> &ResNetFpnEncoder {
        &self.encoder
    }
    /// The decoder.
    pub fn decoder(&self) -> &Sparse4dView {
        &self.view
    }
    /// The head.
    pub fn sparse_head(&self) -> &Sparse4dHead {
        &self.head
    }

    /// The depth module's loss (`depth`) of the online image features at the fixed keypoints
    /// of the ground-truth boxes within `target_range`; `None` when the module is off.
    pub fn depth_loss_of(&self, features: &ImageFeatures, input: &DetectorInput, targets: &[BoxTargets]) -> Result<Option<Tensor>> {
        let Some(depth) = self.view.depth_module() else { return Ok(None) };
        let like = features.levels.first().ok_or_else(|| config_err("img_neck.num_outs", "no feature level"))?;
        let gt: Vec<Tensor> = targets.iter().map(|t| anchors_of_targets(&within_range(t, self.cfg.target_range)?, like)).collect::<Result<_>>()?;
        let maps = AggregationMaps::new(&features.levels)?;
        let loss = depth_loss(depth, &self.cfg.fix_scale, &gt, &maps, &input.current.rig)?;
        Ok(Some((loss * self.cfg.depth_module.loss_weight)?))
    }
}

impl Detector for Sparse4d {
    fn encoder(&self) -> &dyn ImageEncoder {
        &self.encoder
    }
    fn view_transform(&self) -> &dyn ViewTransform {
        &self.view
    }
    fn head(&self) -> &dyn DetectionHead {
        &self.head
    }
    fn image_losses(&self, features: &ImageFeatures, input: &DetectorInput, targets: &[BoxTargets]) -> bevcon_core::Result<LossTerms> {
        let mut terms = LossTerms::default();
        if let Some(l) = timed("loss.depth", || self.depth_loss_of(features, input, targets))? {
            terms.push("depth", l);
        }
        Ok(terms)
    }
}
