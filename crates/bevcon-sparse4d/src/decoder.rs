//! One decoder layer (the reference's operation order `gnn, norm, deformable, norm, ffn, norm,
//! refine`, modules `head.layers.{7 i + k}`), the refinement (`SparseBox3DRefinementModule`) and
//! the classification branch.

use bevcon_core::rig::RigTensors;
use bevcon_kernels::profile::timed;
use bevcon_layers::deform_agg::AggregationMaps;
use bevcon_layers::nn::{Ffn, Linear, LinearInit, MultiheadAttention};
use bevcon_layers::norm::LayerNorm;
use bevcon_layers::ops::relu;
use candle_core::{Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::aggregation::{DepthReweight, FeatureAggregation, PrevFrame};
use crate::anchor::AnchorEncoder;
use crate::config::{Sparse4dConfig, ANCHOR_SIZE};
use crate::error::{check_dims, Result};

/// `-log((1 - p) / p)`: the classifier's prior bias.
pub fn prior_bias(p: f64) -> f64 {
    -((1.0 - p) / p).ln()
}

/// The refinement (`head.layers.{7 i + 6}`): `layers` = (Linear, ReLU, Linear, ReLU, LN) x 2
/// (names `0`, `2`, `4`, `5`, `7`, `9`), Linear(C, 11) (`10`) and a learned per-value scale
/// (`11.scale`, init 1). PyTorch-default linears (the reference re-initialises every module but
/// the refinement with Xavier).
#[derive(Debug, Clone)]
pub struct Refinement {
    fcs: [Linear; 4],
    lns: [LayerNorm; 2],
    out: Linear,
    scale: Tensor,
    time_interval: f64,
    dims: usize,
}

impl Refinement {
    /// Builds it from `vb` = `head.layers.{7 i + 6}`.
    pub fn new(cfg: &Sparse4dConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.embed_dims;
        let l = vb.pp("layers");
        let fc = |i: usize| Linear::new(c, c, LinearInit::Torch, l.pp(i.to_string()));
        Ok(Self {
            fcs: [fc(0)?, fc(2)?, fc(5)?, fc(7)?],
            lns: [LayerNorm::new(c, 1e-5, l.pp("4"))?, LayerNorm::new(c, 1e-5, l.pp("9"))?],
            out: Linear::new(c, ANCHOR_SIZE, LinearInit::Torch, l.pp("10"))?,
            scale: l.pp("11").get_with_hints(ANCHOR_SIZE, "scale", Init::Const(1.0))?,
            time_interval: cfg.time_interval,
            dims: c,
        })
    }

    /// The refined anchor `[B, A, 11]` of `feature`, `anchor_embed` `[B, A, C]` and `anchor`
    /// `[B, A, 11]`: centre and log size residual on the anchor, sin / cos direct, velocity =
    /// output / `time_interval` + the anchor's velocity; in the anchor's dtype (f32 in a
    /// bf16 / f16 model).
    pub fn forward(&self, feature: &Tensor, anchor: &Tensor, anchor_embed: &Tensor) -> Result<Tensor> {
        let (b, a, _) = feature.dims3()?;
        check_dims(feature, "Refinement feature", &[b, a, self.dims])?;
        check_dims(anchor, "Refinement anchor", &[b, a, ANCHOR_SIZE])?;
        let mut x = (feature + anchor_embed)?;
        x = relu(&self.fcs[0].forward(&x)?)?;
        x = relu(&self.fcs[1].forward(&x)?)?;
        x = self.lns[0].forward(&x)?;
        x = relu(&self.fcs[2].forward(&x)?)?;
        x = relu(&self.fcs[3].forward(&x)?)?;
        x = self.lns[1].forward(&x)?;
        // The residual leaves a bf16 / f16 network here: the refined anchor is geometry, in the
        // anchor's dtype (f32).
        let out = self.out.forward(&x)?.broadcast_mul(&self.scale)?.to_dtype(anchor.dtype())?;
        let pos_size = (out.narrow(D::Minus1, 0, 6)? + anchor.narrow(D::Minus1, 0, 6)?)?;
        let yaw = out.narrow(D::Minus1, 6, 2)?;
        let vel = ((out.narrow(D::Minus1, 8, 3)? * (1.0 / self.time_interval))? + anchor.narrow(D::Minus1, 8, 3)?)?;
        Ok(Tensor::cat(&[&pos_size, &yaw, &vel], D::Minus1)?)
    }
}

/// The classification branch of a refinement module (`head.layers.{7 i + 6}.cls_layers`):
/// (Linear, ReLU, LN) x 2 (names `0`, `2`, `3`, `5`), Linear(C, classes) (`6`, prior-0.01 bias).
#[derive(Debug, Clone)]
pub struct ClsBranch {
    fc0: Linear,
    ln2: LayerNorm,
    fc3: Linear,
    ln5: LayerNorm,
    fc6: Linear,
    dims: usize,
}

impl ClsBranch {
    /// Builds it from `vb` = `head.layers.{7 i + 6}.cls_layers`.
    pub fn new(dims: usize, num_classes: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc0: Linear::new(dims, dims, LinearInit::Torch, vb.pp("0"))?,
            ln2: LayerNorm::new(dims, 1e-5, vb.pp("2"))?,
            fc3: Linear::new(dims, dims, LinearInit::Torch, vb.pp("3"))?,
            ln5: LayerNorm::new(dims, 1e-5, vb.pp("5"))?,
            fc6: Linear::new(dims, num_classes, LinearInit::TorchConstBias(prior_bias(0.01)), vb.pp("6"))?,
            dims,
        })
    }

    /// Logits `[B, A, classes]` of instance features `[B, A, C]`.
    pub fn forward(&self, feature: &Tensor) -> Result<Tensor> {
        let (b, a, _) = feature.dims3()?;
        check_dims(feature, "ClsBranch feature", &[b, a, self.dims])?;
        let x = self.ln2.forward(&relu(&self.fc0.forward(feature)?)?)?;
        let x = self.ln5.forward(&relu(&self.fc3.forward(&x)?)?)?;
        Ok(self.fc6.forward(&x)?)
    }
}

/// One decoder layer without its refinement's classification branch (that belongs to the
/// head): self-attention, three norms, the aggregation, the FFN, the refinement.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    gnn: MultiheadAttention,
    norms: [LayerNorm; 3],
    aggregation: FeatureAggregation,
    ffn: Ffn,
    refine: Refinement,
}

/// What every layer samples: the current frame's maps and rig, the previous frames (oldest
/// first; empty for a single frame), and the anchor encoder (for the anchors projected into the
/// previous frames).
#[derive(Debug, Clone, Copy)]
pub struct Frames<'a> {
    /// The current frame's maps.
    pub maps: &'a AggregationMaps,
    /// The current frame's rig.
    pub rig: &'a RigTensors,
    /// The previous frames.
    pub prev: &'a [PrevFrame],
    /// The anchor encoder.
    pub encoder: &'a AnchorEncoder,
}

/// The probes' side of a layer (see [`DecoderLayer::forward_probes`]), also the denoising
/// queries' ([`DecoderLayer::forward_denoising`]).
#[derive(Debug, Clone)]
pub struct ProbeState {
    /// `[B, n, C]` probe features (`n` = the most probes of a sample; the other samples'
    /// rows past their own count are padding).
    pub feature: Tensor,
    /// `[B, n, 11]` probe anchors (the ground-truth boxes; fixed for probes, refined layer by
    /// layer for denoising queries).
    pub anchor: Tensor,
    /// `[B, n, C]` their embedding.
    pub embed: Tensor,
}

impl DecoderLayer {
    /// Builds layer `i` from `vb` = `head.layers` (modules `7 i` .. `7 i + 6`).
    pub fn new(cfg: &Sparse4dConfig, i: usize, vb: VarBuilder) -> Result<Self> {
        let c = cfg.embed_dims;
        let k = |j: usize| vb.pp((7 * i + j).to_string());
        Ok(Self {
            gnn: MultiheadAttention::new(c, cfg.num_groups, cfg.attn_dropout, k(0))?,
            norms: [LayerNorm::new(c, 1e-5, k(1))?, LayerNorm::new(c, 1e-5, k(3))?, LayerNorm::new(c, 1e-5, k(5))?],
            aggregation: FeatureAggregation::new(cfg, k(2))?,
            ffn: Ffn::new(c, cfg.ffn_channels, cfg.ffn_dropout, k(4))?,
            refine: Refinement::new(cfg, k(6))?,
        })
    }

    /// The learned queries: `feature`, `anchor_embed` `[B, A, C]`, `anchor` `[B, A, 11]` ->
    /// (the layer's output feature `[B, A, C]`, its refined anchor `[B, A, 11]`).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(&self, feature: &Tensor, anchor: &Tensor, anchor_embed: &Tensor, frames: &Frames<'_>, depth: Option<&DepthReweight>, train: bool) -> Result<(Tensor, Tensor)> {
        let x = timed("sparse4d.gnn", || self.gnn.forward(feature, anchor_embed, train))?;
        let x = self.norms[0].forward(&x)?;
        let x = self.aggregation.forward_frames(&x, anchor, anchor_embed, frames.maps, frames.rig, frames.prev, Some(frames.encoder), depth, train)?;
        let x = self.norms[1].forward(&x)?;
        let x = self.ffn.forward(&x, train)?;
        let x = self.norms[2].forward(&x)?;
        let refined = self.refine.forward(&x, anchor, anchor_embed)?;
        Ok((x, refined))
    }

    /// The probes through the same layer, without dropout (so the learned queries' dropout
    /// masks, drawn from the step's seeded stream, are the same with and without probes): the
    /// attention of the probes to the learned queries (`learned`, `learned_embed`: their
    /// `[B, A, C]` input to this layer; the learned queries never read the probes, and a probe
    /// reads no other probe, so a probe's feature depends on its box and the image alone), then
    /// the aggregation on the probes' own anchors, the FFN and the norms. The probes' anchors
    /// are not refined. Returns the probes' output feature `[B, n, C]`.
    pub fn forward_probes(&self, probes: &ProbeState, learned: &Tensor, learned_embed: &Tensor, frames: &Frames<'_>, depth: Option<&DepthReweight>) -> Result<Tensor> {
        let (b, n, c) = probes.feature.dims3()?;
        check_dims(&probes.anchor, "probe anchors", &[b, n, ANCHOR_SIZE])?;
        check_dims(&probes.embed, "probe embedding", &[b, n, c])?;
        let x = self.gnn.forward_kv(&probes.feature, &probes.embed, learned, learned_embed, false)?;
        let x = self.norms[0].forward(&x)?;
        let x = self.aggregation.forward_frames(&x, &probes.anchor, &probes.embed, frames.maps, frames.rig, frames.prev, Some(frames.encoder), depth, false)?;
        let x = self.norms[1].forward(&x)?;
        let x = self.ffn.forward(&x, false)?;
        Ok(self.norms[2].forward(&x)?)
    }

    /// Denoising queries (`queries`: features, anchors and their embedding `[B, Q, C]`,
    /// `[B, Q, 11]`, `[B, Q, C]`) through the layer as [`DecoderLayer::forward_probes`] runs
    /// probes (attention to the learned queries' input `learned`, `learned_embed` `[B, A, C]`
    /// only, no dropout, aggregation on their own anchors, FFN, norms), and then, unlike probes,
    /// the layer's refinement of their anchors. Returns (their output feature `[B, Q, C]`, their
    /// refined anchor `[B, Q, 11]`).
    pub fn forward_denoising(&self, queries: &ProbeState, learned: &Tensor, learned_embed: &Tensor, frames: &Frames<'_>, depth: Option<&DepthReweight>) -> Result<(Tensor, Tensor)> {
        let x = self.forward_probes(queries, learned, learned_embed, frames, depth)?;
        let refined = self.refine.forward(&x, &queries.anchor, &queries.embed)?;
        Ok((x, refined))
    }
}
