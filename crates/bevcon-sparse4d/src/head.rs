//! The set-prediction head: the classification branch of every decoder layer's refinement
//! (`head.layers.{7 i + 6}.cls_layers`), per-layer Hungarian matching with Sparse4D's weighted
//! cost, focal + L1 losses, and top-k decoding of the last layer without NMS.

use bevcon_core::detector::{Detection, DetectionHead, LossTerms};
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::ViewOutput;
use bevcon_heads::assign::HungarianAssigner;
use bevcon_heads::set::{set_decode, set_losses, SetLossConfig, SetTargets};
use bevcon_core::view::SparseInstances;
use bevcon_kernels::profile::timed;
use bevcon_layers::losses::{l1_loss, one_hot, sigmoid_focal_loss, FocalConfig, Reduction};
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::anchor::{anchor_to_code, within_range};
use crate::config::{Sparse4dConfig, ANCHOR_SIZE, CODE_SIZE};
use crate::denoising::DnQueries;
use crate::decoder::ClsBranch;
use crate::error::{check_dims, config_err, Result};
use crate::view::sparse;

/// Classification branches, matching, losses and decoding. Names under `head.`:
/// `layers.{7 i + 6}.cls_layers.*`.
#[derive(Debug, Clone)]
pub struct Sparse4dHead {
    cfg: Sparse4dConfig,
    cls: Vec<ClsBranch>,
    assigner: HungarianAssigner,
    loss: SetLossConfig,
}

/// Per-layer predictions.
#[derive(Debug, Clone)]
pub struct HeadOutputs {
    /// `[B, A, classes]` logits per decoder layer.
    pub cls: Vec<Tensor>,
    /// `[B, A, 10]` box codes per decoder layer (the heads' order).
    pub boxes: Vec<Tensor>,
}

impl Sparse4dHead {
    /// Builds it from `vb` = the `head` node.
    pub fn new(cfg: &Sparse4dConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let l = &cfg.loss;
        Ok(Self {
            cfg: cfg.clone(),
            cls: (0..cfg.num_decoder).map(|i| ClsBranch::new(cfg.embed_dims, cfg.num_classes, vb.pp(format!("layers.{}.cls_layers", 7 * i + 6)))).collect::<Result<_>>()?,
            assigner: HungarianAssigner { cls_weight: l.cls_weight, reg_weight: l.reg_weight, alpha: l.focal_alpha, gamma: l.focal_gamma },
            loss: l.set_loss()?,
        })
    }

    /// Logits and box codes of every decoder layer of a view output.
    pub fn forward(&self, view: &ViewOutput) -> Result<HeadOutputs> {
        let s = sparse(view)?;
        if s.features.len() != self.cls.len() {
            return Err(config_err("num_decoder", format!("{} decoder layers in the view output, {} classification branches", s.features.len(), self.cls.len())));
        }
        let mut out = HeadOutputs { cls: Vec::new(), boxes: Vec::new() };
        for (l, (f, a)) in s.features.iter().zip(&s.anchors).enumerate() {
            out.cls.push(self.cls[l].forward(f)?);
            out.boxes.push(anchor_to_code(a)?);
        }
        Ok(out)
    }

    /// Losses of given outputs: `d{l}.cls`, `d{l}.bbox` per decoder layer, against the
    /// targets within `target_range`.
    pub fn losses_of(&self, out: &HeadOutputs, targets: &[BoxTargets]) -> Result<LossTerms> {
        let (ncls, q, b) = (self.cfg.num_classes, self.cfg.num_anchor, targets.len());
        let targets: Vec<BoxTargets> = targets.iter().map(|t| within_range(t, self.cfg.target_range)).collect::<Result<_>>()?;
        let gts = SetTargets::of_batch(&targets, ncls)?;
        let mut terms = LossTerms::default();
        for (l, (cls, code)) in out.cls.iter().zip(&out.boxes).enumerate() {
            check_dims(cls, "HeadOutputs cls", &[b, q, ncls])?;
            let (loss_cls, loss_bbox) = set_losses(cls, code, &gts, &self.assigner, &self.loss)?;
            terms.push(format!("d{l}.cls"), loss_cls);
            terms.push(format!("d{l}.bbox"), loss_bbox);
        }
        Ok(terms)
    }

    /// The shared set-loss settings (weights in the heads' box code order).
    pub fn set_loss_config(&self) -> &SetLossConfig {
        &self.loss
    }

    /// The denoising terms (see [`crate::denoising`]; not Sparse4D v1): per decoder layer `l`,
    /// `dn{l}.cls` = the sigmoid focal loss (`loss.focal_alpha`, `loss.focal_gamma`, times
    /// `loss.cls_weight`) of layer `l`'s classification branch on the denoising queries'
    /// features `dn.features[l]` `[B, Q, C]` (positives: their box's class; negatives:
    /// background; padding: weight 0), and `dn{l}.bbox` = the weighted L1 (the per-target code
    /// weights of `queries`, times `loss.reg_weight`) of the positives' refined anchors
    /// `dn.anchors[l]` `[B, Q, 11]` in the heads' box code against their boxes' codes; both
    /// divided by the number of positives (at least 1) and times `weight`. No matching and no
    /// `cls_threshold_to_reg` (the query's box is known); `loss.class_reg_weights` and unknown
    /// velocities apply as for matched queries.
    pub fn denoising_losses(&self, dn: &SparseInstances, queries: &DnQueries, weight: f64) -> Result<LossTerms> {
        let (b, q, _) = queries.anchor.dims3()?;
        let ncls = self.cfg.num_classes;
        if dn.features.len() != self.cls.len() || dn.anchors.len() != self.cls.len() {
            return Err(config_err("num_decoder", format!("{} / {} denoising layer outputs, {} classification branches", dn.features.len(), dn.anchors.len(), self.cls.len())));
        }
        let rows = b * q;
        if queries.labels.len() != rows || queries.cls_weights.len() != rows || queries.codes.len() != rows * CODE_SIZE || queries.code_weights.len() != rows * CODE_SIZE {
            return Err(config_err("denoising", format!("targets of {} / {} / {} / {} values for {rows} queries", queries.labels.len(), queries.cls_weights.len(), queries.codes.len(), queries.code_weights.len())));
        }
        // Targets and weights in f32 whatever the model's dtype (the losses widen their inputs).
        let (dev, dt) = (queries.anchor.device(), bevcon_layers::ops::at_least_f32(queries.anchor.dtype()));
        let avg = (queries.num_pos as f64).max(1.0);
        let l = &self.loss;
        let focal = FocalConfig { alpha: l.focal_alpha, gamma: l.focal_gamma, reduction: Reduction::Mean, loss_weight: l.cls_weight * weight };
        let onehot = one_hot(&queries.labels, ncls, dt, dev)?;
        let cls_w = Tensor::from_vec(queries.cls_weights.clone(), (rows, 1), dev)?.to_dtype(dt)?;
        let tgt = Tensor::from_vec(queries.codes.clone(), (rows, CODE_SIZE), dev)?.to_dtype(dt)?;
        let wts = Tensor::from_vec(queries.code_weights.clone(), (rows, CODE_SIZE), dev)?.to_dtype(dt)?;
        let mut terms = LossTerms::default();
        for (i, (f, a)) in dn.features.iter().zip(&dn.anchors).enumerate() {
            check_dims(f, "denoising features", &[b, q, self.cfg.embed_dims])?;
            check_dims(a, "denoising anchors", &[b, q, ANCHOR_SIZE])?;
            let cls = self.cls[i].forward(f)?.reshape((rows, ncls))?;
            let loss_cls = sigmoid_focal_loss(&cls, &onehot, Some(&cls_w), &focal, Some(avg))?;
            let code = anchor_to_code(a)?.reshape((rows, CODE_SIZE))?;
            let loss_bbox = (l1_loss(&code, &tgt, Some(&wts), Reduction::Mean, Some(avg))? * (l.bbox_weight * weight))?;
            terms.push(format!("dn{i}.cls"), loss_cls);
            terms.push(format!("dn{i}.bbox"), loss_bbox);
        }
        Ok(terms)
    }

    /// Decodes the last layer.
    pub fn decode_of(&self, out: &HeadOutputs) -> Result<Vec<Vec<Detection>>> {
        let (cls, code) = match (out.cls.last(), out.boxes.last()) {
            (Some(c), Some(b)) => (c, b),
            _ => return Err(config_err("num_decoder", "no decoder output to decode")),
        };
        Ok(set_decode(cls, code, &self.cfg.decode)?)
    }
}

impl DetectionHead for Sparse4dHead {
    fn losses(&self, view: &ViewOutput, targets: &[BoxTargets], _train: bool) -> bevcon_core::Result<LossTerms> {
        let out = timed("sparse4d.cls", || self.forward(view))?;
        Ok(timed("loss", || self.losses_of(&out, targets))?)
    }

    fn decode(&self, view: &ViewOutput) -> bevcon_core::Result<Vec<Vec<Detection>>> {
        Ok(self.decode_of(&self.forward(view)?)?)
    }
}
