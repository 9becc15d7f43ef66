//! The DETR decoder (`pts_bbox_head.transformer.decoder`): layers of MHA -> LN -> deformable
//! attention on the BEV -> LN -> FFN -> LN.

use bevcon_layers::norm::LayerNorm;
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::attention::{CustomMsDeformableAttention, OffsetInit};
use crate::config::BevFormerConfig;
use crate::error::{check_dims, Result};
use bevcon_layers::nn::{Ffn, MultiheadAttention};

/// One decoder layer. Names `attentions.0` (MHA), `attentions.1` (deformable attention),
/// `norms.{0,1,2}`, `ffns.0`.
#[derive(Debug, Clone)]
pub struct DetrDecoderLayer {
    self_attn: MultiheadAttention,
    cross_attn: CustomMsDeformableAttention,
    norms: [LayerNorm; 3],
    ffn: Ffn,
    dims: usize,
}

impl DetrDecoderLayer {
    /// Builds one layer.
    pub fn new(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.embed_dims;
        let d = &cfg.decoder;
        let ln = |i: usize| LayerNorm::new(c, 1e-5, vb.pp(format!("norms.{i}")));
        Ok(Self {
            self_attn: MultiheadAttention::new(c, d.num_heads, d.dropout, vb.pp("attentions.0"))?,
            cross_attn: CustomMsDeformableAttention::new(c, d.num_heads, d.num_points, d.dropout, vb.pp("attentions.1"))?,
            norms: [ln(0)?, ln(1)?, ln(2)?],
            ffn: Ffn::new(c, d.ffn_dims, d.dropout, vb.pp("ffns.0"))?,
            dims: c,
        })
    }

    /// - `query`, `query_pos`: `[B, Q, C]`;
    /// - `bev`: `[B, H * W, C]`;
    /// - `ref_xy`: `[B, Q, 2]` normalised reference points.
    ///
    /// Returns `[B, Q, C]`.
    pub fn forward(&self, query: &Tensor, query_pos: &Tensor, bev: &Tensor, ref_xy: &Tensor, bev_hw: (usize, usize), train: bool) -> Result<Tensor> {
        let (b, q, _) = query.dims3()?;
        check_dims(query, "DetrDecoderLayer query", &[b, q, self.dims])?;
        let x = self.self_attn.forward(query, query_pos, train)?;
        let x = self.norms[0].forward(&x)?;
        let x = self.cross_attn.forward(&x, query_pos, bev, ref_xy, bev_hw, train)?;
        let x = self.norms[1].forward(&x)?;
        let x = self.ffn.forward(&x, train)?;
        Ok(self.norms[2].forward(&x)?)
    }

    /// The offset biases to grid-initialise.
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        self.cross_attn.offset_inits()
    }
}
