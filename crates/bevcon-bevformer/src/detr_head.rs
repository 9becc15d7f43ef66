//! The detection head (`pts_bbox_head` minus the BEV encoder): learned object queries, the DETR
//! decoder with iterative box refinement, per-layer classification and regression branches,
//! Hungarian-matched focal + L1 losses on every decoder layer, and NMS-free top-k decoding.

use bevcon_core::detector::{Detection, DetectionHead, LossTerms};
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::{DenseBev, SceneRepr, ViewOutput};
use bevcon_layers::norm::LayerNorm;
use bevcon_layers::ops::relu;
use candle_core::{Tensor, D};
use candle_nn::{Init, VarBuilder};

use bevcon_heads::assign::HungarianAssigner;
use crate::aux_heatmap::AuxHeatmapHead;
use crate::attention::OffsetInit;

use bevcon_heads::set::{set_decode, set_losses, SetLossConfig, SetTargets};
use crate::config::{BevFormerConfig, CODE_SIZE};
use crate::decoder::DetrDecoderLayer;
use crate::error::{check_dims, config_err, Result};
use bevcon_layers::nn::{inverse_sigmoid, Linear, LinearInit};
use bevcon_layers::sampling::to_coords;
use bevcon_kernels::profile::timed;

/// `-log((1 - p) / p)` for p = 0.01: the classifier's initial bias.
pub fn prior_bias(p: f64) -> f64 {
    -((1.0 - p) / p).ln()
}

/// cls branch: (Linear, LN, ReLU) x 2 -> Linear(num_classes). Names `0`, `1`, `3`, `4`, `6`.
#[derive(Debug, Clone)]
struct ClsBranch {
    fc0: Linear,
    ln1: LayerNorm,
    fc3: Linear,
    ln4: LayerNorm,
    fc6: Linear,
}

impl ClsBranch {
    fn new(c: usize, ncls: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc0: Linear::new(c, c, LinearInit::Torch, vb.pp("0"))?,
            ln1: LayerNorm::new(c, 1e-5, vb.pp("1"))?,
            fc3: Linear::new(c, c, LinearInit::Torch, vb.pp("3"))?,
            ln4: LayerNorm::new(c, 1e-5, vb.pp("4"))?,
            fc6: Linear::new(c, ncls, LinearInit::TorchConstBias(prior_bias(0.01)), vb.pp("6"))?,
        })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = relu(&self.ln1.forward(&self.fc0.forward(x)?)?)?;
        let x = relu(&self.ln4.forward(&self.fc3.forward(&x)?)?)?;
        Ok(self.fc6.forward(&x)?)
    }
}

/// reg branch: (Linear, ReLU) x 2 -> Linear(10). Names `0`, `2`, `4`.
#[derive(Debug, Clone)]
struct RegBranch {
    fc0: Linear,
    fc2: Linear,
    fc4: Linear,
}

impl RegBranch {
    fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc0: Linear::new(c, c, LinearInit::Torch, vb.pp("0"))?,
            fc2: Linear::new(c, c, LinearInit::Torch, vb.pp("2"))?,
            fc4: Linear::new(c, CODE_SIZE, LinearInit::Torch, vb.pp("4"))?,
        })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = relu(&self.fc0.forward(x)?)?;
        let x = relu(&self.fc2.forward(&x)?)?;
        Ok(self.fc4.forward(&x)?)
    }
}

/// Per-decoder-layer predictions.
#[derive(Debug, Clone)]
pub struct HeadOutputs {
    /// `[B, Q, num_classes]` logits per decoder layer.
    pub cls: Vec<Tensor>,
    /// `[B, Q, 10]` box codes per decoder layer (metric centres, log sizes, sin/cos, velocity);
    /// f32 whatever the model's dtype (the refinement runs in f32).
    pub boxes: Vec<Tensor>,
}

/// The BEVFormer head. Names (under `pts_bbox_head.`): `query_embedding.weight` (Q, 2C: first
/// half query_pos, second half query, as the reference's split), `transformer.reference_points`,
/// `transformer.decoder.layers.{i}`, `cls_branches.{i}`, `reg_branches.{i}`.
#[derive(Debug, Clone)]
pub struct DetrHead {
    cfg: BevFormerConfig,
    query_embedding: Tensor,
    reference_points: Linear,
    layers: Vec<DetrDecoderLayer>,
    cls_branches: Vec<ClsBranch>,
    reg_branches: Vec<RegBranch>,
    assigner: HungarianAssigner,
    aux_heatmap: Option<AuxHeatmapHead>,
}

impl DetrHead {
    /// Builds the head from `vb` = the `pts_bbox_head` node.
    pub fn new(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let c = cfg.embed_dims;
        let nl = cfg.decoder.num_layers;
        let tvb = vb.pp("transformer");
        Ok(Self {
            cfg: cfg.clone(),
            query_embedding: vb.pp("query_embedding").get_with_hints((cfg.num_query, 2 * c), "weight", Init::Randn { mean: 0.0, stdev: 1.0 })?,
            reference_points: Linear::new(c, 3, LinearInit::Xavier, tvb.pp("reference_points"))?,
            layers: (0..nl).map(|i| DetrDecoderLayer::new(cfg, tvb.pp(format!("decoder.layers.{i}")))).collect::<Result<_>>()?,
            cls_branches: (0..nl).map(|i| ClsBranch::new(c, cfg.num_classes, vb.pp(format!("cls_branches.{i}")))).collect::<Result<_>>()?,
            reg_branches: (0..nl).map(|i| RegBranch::new(c, vb.pp(format!("reg_branches.{i}")))).collect::<Result<_>>()?,
            assigner: cfg.loss.assigner(),
            aux_heatmap: if cfg.aux_heatmap.enabled { Some(AuxHeatmapHead::new(&cfg.aux_heatmap, c, cfg.num_classes, vb.pp("aux_heatmap"))?) } else { None },
        })
    }

    /// The offset biases to grid-initialise.
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        self.layers.iter().flat_map(|l| l.offset_inits()).collect()
    }

    /// Runs the decoder on a BEV map. `bev`: `[B, C, H, W]` (the final encoder layer).
    /// Returns per-layer logits `[B, Q, num_classes]` and box codes `[B, Q, 10]`.
    pub fn forward(&self, bev: &Tensor, train: bool) -> Result<HeadOutputs> {
        self.forward_with_heatmap(bev, train, None)
    }

    /// [`Self::forward`] with the auxiliary heatmap logits `[B, H * W, num_classes]` of `bev`
    /// when the caller already has them (the proposals of `aux_heatmap.propose` then reuse them
    /// instead of running the heatmap head again).
    fn forward_with_heatmap(&self, bev: &Tensor, train: bool, heatmap: Option<&Tensor>) -> Result<HeadOutputs> {
        let c = self.cfg.embed_dims;
        let (h, w) = (self.cfg.bev_h, self.cfg.bev_w);
        let b = bev.dim(0)?;
        check_dims(bev, "DetrHead bev", &[b, c, h, w])?;
        let q = self.cfg.num_query;
        let value = bev.permute((0, 2, 3, 1))?.reshape((b, h * w, c))?;
        let query_pos = self.query_embedding.narrow(1, 0, c)?.unsqueeze(0)?.broadcast_as((b, q, c))?.contiguous()?;
        let mut query = self.query_embedding.narrow(1, c, c)?.unsqueeze(0)?.broadcast_as((b, q, c))?.contiguous()?;
        // The reference points and the iterative refinement are geometry: f32 whatever the
        // model's dtype (the regression branch's output leaves a bf16 / f16 network here, and
        // the box codes are f32).
        let mut reference = candle_nn::ops::sigmoid(&to_coords(&self.reference_points.forward(&query_pos)?)?)?; // [B, Q, 3]
        if let (Some(aux), true) = (&self.aux_heatmap, self.cfg.aux_heatmap.propose) {
            let (cells, xy) = match heatmap {
                Some(logits) => self.proposals_of(logits)?,
                None => self.proposals(aux, bev)?,
            };
            let feats = value.reshape((b * h * w, c))?.index_select(&cells, 0)?.reshape((b, q, c))?;
            query = (query + feats)?;
            reference = Tensor::cat(&[&xy.to_dtype(reference.dtype())?, &reference.narrow(2, 2, 1)?], D::Minus1)?;
        }
        let r = self.cfg.pc_range;
        let mut out = HeadOutputs { cls: Vec::new(), boxes: Vec::new() };
        for (l, layer) in self.layers.iter().enumerate() {
            let ref_xy = reference.narrow(2, 0, 2)?.contiguous()?;
            query = timed("decoder.layer", || layer.forward(&query, &query_pos, &value, &ref_xy, (h, w), train))?;
            let (cls, tmp) = timed("decoder.branches", || Ok::<_, crate::BevFormerError>((self.cls_branches[l].forward(&query)?, self.reg_branches[l].forward(&query)?)))?;
            let tmp = to_coords(&tmp)?;
            let inv = inverse_sigmoid(&reference)?;
            let xy = candle_nn::ops::sigmoid(&(tmp.narrow(2, 0, 2)? + inv.narrow(2, 0, 2)?)?)?;
            let z = candle_nn::ops::sigmoid(&(tmp.narrow(2, 4, 1)? + inv.narrow(2, 2, 1)?)?)?;
            let cx = xy.narrow(2, 0, 1)?.affine(r[3] - r[0], r[0])?;
            let cy = xy.narrow(2, 1, 1)?.affine(r[4] - r[1], r[1])?;
            let cz = z.affine(r[5] - r[2], r[2])?;
            let code = Tensor::cat(&[&cx, &cy, &tmp.narrow(2, 2, 2)?, &cz, &tmp.narrow(2, 5, 5)?], D::Minus1)?;
            reference = Tensor::cat(&[&xy, &z], D::Minus1)?.detach();
            out.cls.push(cls);
            out.boxes.push(code);
        }
        Ok(out)
    }

    /// The heatmap proposals of `aux_heatmap.propose`: for every sample the `num_query` cells of
    /// highest score (max over classes of the detached heatmap logits; ties to the lower cell
    /// index), as rows of the flattened `[B * H * W, C]` BEV (`[B * Q]` u32) and their normalised
    /// centres `[B, Q, 2]` (`((col + 0.5) / W, (row + 0.5) / H)`), best first.
    pub fn proposals(&self, aux: &AuxHeatmapHead, bev: &Tensor) -> Result<(Tensor, Tensor)> {
        self.proposals_of(&aux.forward(&bev.detach())?)
    }

    /// [`Self::proposals`] from given heatmap logits `[B, H * W, num_classes]` (read detached).
    fn proposals_of(&self, logits: &Tensor) -> Result<(Tensor, Tensor)> {
        let (h, w) = (self.cfg.bev_h, self.cfg.bev_w);
        let (q, hw) = (self.cfg.num_query, h * w);
        let b = logits.dim(0)?;
        check_dims(logits, "heatmap logits", &[b, hw, self.cfg.num_classes])?;
        if q > hw {
            return Err(config_err("aux_heatmap.propose", format!("num_query {q} exceeds the {hw} BEV cells")));
        }
        let score: Vec<f32> = logits.detach().max(D::Minus1)?.flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1()?;
        let mut rows = Vec::with_capacity(b * q);
        let mut xy = Vec::with_capacity(b * q * 2);
        for s in 0..b {
            let sc = &score[s * hw..(s + 1) * hw];
            let mut idx: Vec<usize> = (0..hw).collect();
            idx.sort_by(|&i, &j| sc[j].partial_cmp(&sc[i]).unwrap_or(std::cmp::Ordering::Equal).then(i.cmp(&j)));
            for &cell in idx.iter().take(q) {
                rows.push((s * hw + cell) as u32);
                xy.push(((cell % w) as f32 + 0.5) / w as f32);
                xy.push(((cell / w) as f32 + 0.5) / h as f32);
            }
        }
        let dev = logits.device();
        Ok((Tensor::from_vec(rows, b * q, dev)?, Tensor::from_vec(xy, (b, q, 2), dev)?))
    }

    /// Losses of given head outputs (see [`DetectionHead::losses`]): terms `d{l}.cls`,
    /// `d{l}.bbox` for every decoder layer l (`DetectionHead::losses` adds `aux.hm` when
    /// `aux_heatmap.enabled`).
    pub fn losses_of(&self, out: &HeadOutputs, targets: &[BoxTargets]) -> Result<LossTerms> {
        let (ncls, q, b) = (self.cfg.num_classes, self.cfg.num_query, targets.len());
        let gts = SetTargets::of_batch(targets, ncls)?;
        let l = &self.cfg.loss;
        let cfg = SetLossConfig::detr(l.cls_weight, l.bbox_weight, l.focal_alpha, l.focal_gamma, l.code_weights.clone());
        let mut terms = LossTerms::default();
        for (l, (cls, code)) in out.cls.iter().zip(&out.boxes).enumerate() {
            check_dims(cls, "HeadOutputs cls", &[b, q, ncls])?;
            check_dims(code, "HeadOutputs boxes", &[b, q, CODE_SIZE])?;
            let (loss_cls, loss_bbox) = set_losses(cls, code, &gts, &self.assigner, &cfg)?;
            terms.push(format!("d{l}.cls"), loss_cls);
            terms.push(format!("d{l}.bbox"), loss_bbox);
        }
        Ok(terms)
    }

    /// Decodes given head outputs (last layer; see [`DetectionHead::decode`]).
    pub fn decode_of(&self, out: &HeadOutputs) -> Result<Vec<Vec<Detection>>> {
        let (cls, code) = match (out.cls.last(), out.boxes.last()) {
            (Some(c), Some(b)) => (c, b),
            _ => return Err(config_err("decoder.num_layers", "no decoder output to decode")),
        };
        let (ncls, q) = (self.cfg.num_classes, self.cfg.num_query);
        let b = cls.dim(0)?;
        check_dims(cls, "decode cls", &[b, q, ncls])?;
        check_dims(code, "decode boxes", &[b, q, CODE_SIZE])?;
        Ok(set_decode(cls, code, &self.cfg.decode)?)
    }
}

/// The final BEV map of a view output.
pub(crate) fn final_bev(view: &ViewOutput) -> Result<&DenseBev> {
    match &view.repr {
        SceneRepr::Dense(d) if !d.layers.is_empty() => Ok(d),
        _ => Err(config_err("view", "BEVFormer's head needs a dense BEV with at least one layer")),
    }
}

/// The final BEV map `[B, C, H, W]` of a view output; with `targets`, checks that there is one
/// per sample.
pub(crate) fn final_bev_map(view: &ViewOutput, targets: Option<usize>) -> bevcon_core::Result<&Tensor> {
    let bev = final_bev(view)?.layers.last().ok_or_else(|| config_err("view", "no BEV layer"))?;
    if let Some(n) = targets {
        if n != bev.dim(0)? {
            return Err(bevcon_core::CoreError::Contract(format!("{n} targets for a batch of {}", bev.dim(0)?)));
        }
    }
    Ok(bev)
}

impl DetectionHead for DetrHead {
    fn losses(&self, view: &ViewOutput, targets: &[BoxTargets], train: bool) -> bevcon_core::Result<LossTerms> {
        let d = final_bev(view)?;
        let bev = final_bev_map(view, Some(targets.len()))?;
        // one heatmap forward serves the loss and the proposals
        let heatmap = match &self.aux_heatmap {
            Some(aux) => Some((aux, timed("loss.aux_heatmap", || aux.forward(bev))?)),
            None => None,
        };
        let out = timed("decoder", || self.forward_with_heatmap(bev, train, heatmap.as_ref().map(|(_, l)| l)))?;
        let mut terms = timed("loss", || self.losses_of(&out, targets))?;
        if let Some((aux, logits)) = &heatmap {
            terms.push("aux.hm", timed("loss.aux_heatmap", || aux.loss_of(logits, &d.grid, targets))?);
        }
        Ok(terms)
    }

    fn decode(&self, view: &ViewOutput) -> bevcon_core::Result<Vec<Vec<Detection>>> {
        let bev = final_bev_map(view, None)?;
        let out = self.forward(bev, false)?;
        Ok(self.decode_of(&out)?)
    }
}
