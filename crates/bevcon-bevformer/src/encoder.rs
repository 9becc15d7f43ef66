//! The BEV encoder: `num_layers` x [`BevFormerLayer`] (TSA -> LN -> SCA -> LN -> FFN -> LN,
//! post-norm). Every layer's output is returned (BEVCon's multi-layer contrast reads them).

use bevcon_layers::norm::LayerNorm;
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::attention::{OffsetInit, SpatialCrossAttention, TemporalSelfAttention, TsaValue};
use crate::config::BevFormerConfig;
use crate::error::{check_dims, Result};
use crate::geometry::CameraHits;
use bevcon_layers::nn::Ffn;
use bevcon_kernels::profile::timed;

/// One encoder layer. Names `attentions.0` (TSA), `attentions.1` (SCA), `norms.{0,1,2}`,
/// `ffns.0`.
#[derive(Debug, Clone)]
pub struct BevFormerLayer {
    tsa: TemporalSelfAttention,
    sca: SpatialCrossAttention,
    norms: [LayerNorm; 3],
    ffn: Ffn,
    dims: usize,
}

/// The per-forward inputs every encoder layer shares.
#[derive(Debug, Clone, Copy)]
pub struct EncoderInputs<'a> {
    /// `[B, Q, C]` the encoder's initial BEV queries.
    pub bev_query: &'a Tensor,
    /// `[B, Q, C]` the BEV positional encoding.
    pub bev_pos: &'a Tensor,
    /// `[B * N, K, C]` image features with camera and level embeddings.
    pub value: &'a Tensor,
    /// `(h, w)` of each image-feature level.
    pub shapes: &'a [(usize, usize)],
    /// Which queries each camera sees.
    pub hits: &'a CameraHits,
    /// `[B * 2, Q, 2]` TSA reference points (previous (shifted), current).
    pub tsa_refs: &'a Tensor,
    /// `[B, Q, C]` the previous BEV aligned to this frame, if any.
    pub prev: Option<&'a Tensor>,
    /// `(H, W)` of the BEV.
    pub bev_hw: (usize, usize),
    /// Training mode (dropout).
    pub train: bool,
}

impl BevFormerLayer {
    /// Builds one layer from the config.
    pub fn new(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.embed_dims;
        let e = &cfg.encoder;
        let ln = |i: usize| LayerNorm::new(c, 1e-5, vb.pp(format!("norms.{i}")));
        Ok(Self {
            tsa: TemporalSelfAttention::new(c, e.num_heads, e.tsa_points, e.dropout, vb.pp("attentions.0"))?,
            sca: SpatialCrossAttention::new(c, e.num_heads, cfg.num_levels(), e.sca_points, e.dropout, vb.pp("attentions.1"))?,
            norms: [ln(0)?, ln(1)?, ln(2)?],
            ffn: Ffn::new(c, e.ffn_dims, e.dropout, vb.pp("ffns.0"))?,
            dims: c,
        })
    }

    /// `query`: `[B, Q, C]` -> `[B, Q, C]`.
    pub fn forward(&self, query: &Tensor, inp: &EncoderInputs<'_>) -> Result<Tensor> {
        let (b, _, _) = query.dims3()?;
        check_dims(query, "BevFormerLayer query", &[b, inp.bev_hw.0 * inp.bev_hw.1, self.dims])?;
        let value = match inp.prev {
            Some(prev) => TsaValue::History { prev, bev_query: inp.bev_query },
            None => TsaValue::Current,
        };
        let x = timed("encoder.tsa", || self.tsa.forward(query, inp.bev_pos, value, inp.tsa_refs, inp.bev_hw, inp.train))?;
        let x = self.norms[0].forward(&x)?;
        let x = timed("encoder.sca", || self.sca.forward(&x, inp.value, inp.hits, inp.shapes, inp.train))?;
        let x = self.norms[1].forward(&x)?;
        let x = timed("encoder.ffn", || self.ffn.forward(&x, inp.train))?;
        Ok(self.norms[2].forward(&x)?)
    }

    /// The offset biases to grid-initialise.
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        let mut v = self.tsa.offset_inits();
        v.extend(self.sca.offset_inits());
        v
    }
}

/// The encoder (`pts_bbox_head.transformer.encoder`, layers `layers.{i}`).
#[derive(Debug, Clone)]
pub struct BevFormerEncoder {
    layers: Vec<BevFormerLayer>,
}

impl BevFormerEncoder {
    /// Builds `cfg.encoder.num_layers` layers.
    pub fn new(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<Self> {
        let layers = (0..cfg.encoder.num_layers).map(|i| BevFormerLayer::new(cfg, vb.pp(format!("layers.{i}")))).collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    /// Runs every layer from `inp.bev_query`. Returns each layer's output, `[B, Q, C]`.
    pub fn forward(&self, inp: &EncoderInputs<'_>) -> Result<Vec<Tensor>> {
        let mut x = inp.bev_query.clone();
        let mut outs = Vec::with_capacity(self.layers.len());
        for l in &self.layers {
            x = l.forward(&x, inp)?;
            outs.push(x.clone());
        }
        Ok(outs)
    }

    /// The offset biases to grid-initialise.
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        self.layers.iter().flat_map(|l| l.offset_inits()).collect()
    }

    /// Number of layers.
    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }
}
