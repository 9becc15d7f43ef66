//! The set-prediction head: the classification branch of every decoder layer's refinement
//! (`head.layers.{7 i + 6}.cls_layers`), per-layer Hungarian matching with Sparse4D's weighted
//! cost, focal + L1 losses, and top-k decoding of the last layer without NMS.

use bevcon_core::detector::{Detection, DetectionHead, LossTerms};
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::ViewOutput;
use bevcon_heads::assign::HungarianAssigner;
use bevcon_heads::set::{set_decode, set_losses, SetLossConfig, SetTargets};
use bevcon_kernels::profile::timed;
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::anchor::{anchor_to_code, within_range};
use crate::config::Sparse4dConfig;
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
