//! The three attentions of BEVFormer, with the reference's module and parameter names:
//! [`TemporalSelfAttention`] (encoder, over {previous BEV, current BEV}),
//! [`SpatialCrossAttention`] (encoder, BEV queries -> multi-camera image features, through
//! [`MsDeformableAttention3D`]) and [`CustomMsDeformableAttention`] (decoder, object queries
//! -> final BEV). All sample with `bevcon_layers::deform_attn::ms_deform_attn` (mmcv equal).

use std::f64::consts::PI;

use bevcon_layers::deform_attn::ms_deform_attn;
use bevcon_layers::sampling::{coord_dtype, to_coords};
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::error::{check_dims, Result};
use crate::geometry::CameraHits;
use bevcon_layers::nn::{dropout, softmax_last, Linear, LinearInit};
use bevcon_kernels::profile::timed;

/// A sampling-offset bias to grid-initialise (the reference's `init_weights`): head `h`
/// points along angle `2 pi h / num_heads` (scaled so the larger coordinate is 1), point `p`
/// at distance `p + 1`, for every level / queue entry.
#[derive(Debug, Clone, PartialEq)]
pub struct OffsetInit {
    /// Full variable name, e.g. `pts_bbox_head.transformer.encoder.layers.0.attentions.0.sampling_offsets.bias`.
    pub name: String,
    /// Heads.
    pub num_heads: usize,
    /// Points per head and level.
    pub num_points: usize,
}

impl OffsetInit {
    fn new(vb: &VarBuilder, num_heads: usize, num_points: usize) -> Self {
        Self { name: format!("{}.sampling_offsets.bias", vb.prefix()), num_heads, num_points }
    }

    /// The initial values of a bias of `len` = `num_heads * M * num_points * 2` entries laid
    /// out `[head][M][point][xy]`.
    pub fn values(&self, len: usize) -> Vec<f32> {
        let (nh, np) = (self.num_heads.max(1), self.num_points.max(1));
        let m = len / (nh * np * 2);
        let mut v = vec![0f32; len];
        for h in 0..nh {
            let th = h as f64 * (2.0 * PI / nh as f64);
            let (c, s) = (th.cos(), th.sin());
            let mx = c.abs().max(s.abs());
            let g = [c / mx, s / mx];
            for mi in 0..m {
                for p in 0..np {
                    for k in 0..2 {
                        v[((h * m + mi) * np + p) * 2 + k] = (g[k] * (p + 1) as f64) as f32;
                    }
                }
            }
        }
        v
    }
}

/// Sampling offsets (`[.., heads, levels, points, 2]`, any dtype) divided by the offset
/// normaliser `(w, h)` of each level, in f32 (f64 for f64 offsets) whatever the model's dtype:
/// sampling locations are geometry (`bevcon_layers::sampling`'s module doc), so the offsets
/// leave a bf16 / f16 network here and are added to f32 reference points.
fn normalized_offsets(off: &Tensor, shapes: &[(usize, usize)]) -> Result<Tensor> {
    let off = to_coords(off)?;
    let v: Vec<f32> = shapes.iter().flat_map(|&(h, w)| [w as f32, h as f32]).collect();
    let norm = Tensor::from_vec(v, (1, 1, 1, shapes.len(), 1, 2), off.device())?.to_dtype(off.dtype())?;
    Ok(off.broadcast_div(&norm)?)
}

/// The deformable attention inside SCA (`MSDeformableAttention3D`): offsets and weights from
/// the query, `num_points = (num_points / D) offsets x D pillar points`, each offset added to
/// the projection of its pillar point; no output projection. Names `sampling_offsets`,
/// `attention_weights`, `value_proj`.
#[derive(Debug, Clone)]
pub struct MsDeformableAttention3D {
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    num_heads: usize,
    num_levels: usize,
    num_points: usize,
    dims: usize,
    offset_init: OffsetInit,
}

impl MsDeformableAttention3D {
    /// Builds the attention.
    pub fn new(dims: usize, num_heads: usize, num_levels: usize, num_points: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            sampling_offsets: Linear::new(dims, num_heads * num_levels * num_points * 2, LinearInit::Zeros, vb.pp("sampling_offsets"))?,
            attention_weights: Linear::new(dims, num_heads * num_levels * num_points, LinearInit::Zeros, vb.pp("attention_weights"))?,
            value_proj: Linear::new(dims, dims, LinearInit::Xavier, vb.pp("value_proj"))?,
            num_heads,
            num_levels,
            num_points,
            dims,
            offset_init: OffsetInit::new(&vb, num_heads, num_points),
        })
    }

    /// - `query`: `[BN, L, C]` (rebatched queries of each (sample, camera));
    /// - `value`: `[BN, K, C]` image features, `K = sum h * w` over `shapes`;
    /// - `refs`: `[BN, L, D, 2]` normalised image coordinates of the pillar points (f32, the
    ///   locations' dtype whatever the query's).
    ///
    /// Returns `[BN, L, C]`.
    pub fn forward(&self, query: &Tensor, value: &Tensor, refs: &Tensor, shapes: &[(usize, usize)]) -> Result<Tensor> {
        let (bn, l, c) = query.dims3()?;
        check_dims(query, "MSDeformableAttention3D query", &[bn, l, self.dims])?;
        let k: usize = shapes.iter().map(|(h, w)| h * w).sum();
        check_dims(value, "MSDeformableAttention3D value", &[bn, k, self.dims])?;
        let d = refs.dim(2)?;
        check_dims(refs, "MSDeformableAttention3D refs", &[bn, l, d, 2])?;
        let (nh, nl, np) = (self.num_heads, self.num_levels, self.num_points);
        if shapes.len() != nl || np % d != 0 {
            return Err(crate::error::config_err("encoder.sca_points", format!("{np} points over {d} pillar heights and {} levels (want {nl})", shapes.len())));
        }
        let v = self.value_proj.forward(value)?.reshape((bn, k, nh, c / nh))?;
        let off = self.sampling_offsets.forward(query)?.reshape((bn, l, nh, nl, np, 2))?;
        let off = normalized_offsets(&off, shapes)?;
        let off = off.reshape((bn * l, nh * nl, np / d, d, 2))?;
        let r = to_coords(refs)?.reshape((bn * l, 1, 1, d, 2))?;
        let loc = off.broadcast_add(&r)?.reshape((bn, l, nh, nl, np, 2))?;
        let aw = self.attention_weights.forward(query)?.reshape((bn, l, nh, nl * np))?;
        let aw = softmax_last(&aw)?.reshape((bn, l, nh, nl, np))?;
        Ok(ms_deform_attn(&v.contiguous()?, shapes, &loc.contiguous()?, &aw.contiguous()?)?)
    }
}

/// Spatial cross-attention: per camera only the BEV queries with a valid pillar point attend
/// (rebatched, [`CameraHits`]); results summed over the cameras that see a query, divided by
/// their count, output projection, dropout, residual. Names `deformable_attention.*`,
/// `output_proj`.
#[derive(Debug, Clone)]
pub struct SpatialCrossAttention {
    deformable_attention: MsDeformableAttention3D,
    output_proj: Linear,
    dims: usize,
    dropout: f64,
}

impl SpatialCrossAttention {
    /// Builds SCA.
    pub fn new(dims: usize, num_heads: usize, num_levels: usize, num_points: usize, dropout: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            deformable_attention: MsDeformableAttention3D::new(dims, num_heads, num_levels, num_points, vb.pp("deformable_attention"))?,
            output_proj: Linear::new(dims, dims, LinearInit::Xavier, vb.pp("output_proj"))?,
            dims,
            dropout,
        })
    }

    /// The offset biases to grid-initialise.
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        vec![self.deformable_attention.offset_init.clone()]
    }

    /// - `query`: `[B, Q, C]` BEV queries (`Q = H * W`);
    /// - `value`: `[B * N, K, C]` image features of every camera (camera and level embeddings
    ///   added), `K = sum h * w` over `shapes`;
    /// - `hits`: which queries each camera sees (for these B, N, Q).
    ///
    /// Returns `[B, Q, C]` (residual included).
    pub fn forward(&self, query: &Tensor, value: &Tensor, hits: &CameraHits, shapes: &[(usize, usize)], train: bool) -> Result<Tensor> {
        let slots = self.slots(query, value, hits, shapes)?;
        let out = self.output_proj.forward(&slots)?;
        Ok((dropout(&out, self.dropout, train)? + query)?)
    }

    /// The aggregation before the output projection: for every BEV query the sum over the
    /// cameras that see it of the deformable attention's output, divided by their count (0 for
    /// queries no camera sees). Shapes as [`SpatialCrossAttention::forward`]; returns `[B, Q, C]`.
    pub fn slots(&self, query: &Tensor, value: &Tensor, hits: &CameraHits, shapes: &[(usize, usize)]) -> Result<Tensor> {
        let (b, q, c) = query.dims3()?;
        check_dims(query, "SpatialCrossAttention query", &[hits.batch, hits.queries, self.dims])?;
        let k: usize = shapes.iter().map(|(h, w)| h * w).sum();
        check_dims(value, "SpatialCrossAttention value", &[b * hits.cams, k, c])?;
        let dev = query.device();
        let (bn, ml, d) = (b * hits.cams, hits.max_len, hits.depth);
        let gather = Tensor::from_slice(&hits.gather, bn * ml, dev)?;
        let scatter = Tensor::from_slice(&hits.scatter, bn * ml, dev)?;
        let refs = Tensor::from_slice(&hits.refs, (bn, ml, d, 2), dev)?.to_dtype(coord_dtype(query.dtype()))?;
        let flat = query.reshape((b * q, c))?;
        let rebatch = flat.index_select(&gather, 0)?.reshape((bn, ml, c))?;
        let out = timed("sca.deform_attn", || self.deformable_attention.forward(&rebatch, value, &refs, shapes))?;
        let slots = Tensor::zeros((b * q + 1, c), query.dtype(), dev)?.index_add(&scatter, &out.reshape((bn * ml, c))?, 0)?;
        let count = Tensor::from_slice(&hits.count, (b * q, 1), dev)?.to_dtype(query.dtype())?;
        Ok(slots.narrow(0, 0, b * q)?.broadcast_div(&count)?.reshape((b, q, c))?)
    }

    /// The inner deformable attention.
    pub fn deformable_attention(&self) -> &MsDeformableAttention3D {
        &self.deformable_attention
    }
}

/// What TSA attends to besides the current queries.
#[derive(Debug, Clone, Copy)]
pub enum TsaValue<'a> {
    /// No history: the value is `[query, query]` of the layer's input.
    Current,
    /// History: the value is `[prev, bev_query]`, the previous BEV aligned to this frame
    /// (`[B, Q, C]`) and the encoder's initial BEV queries (`[B, Q, C]`), as the reference.
    History {
        /// The aligned previous BEV.
        prev: &'a Tensor,
        /// The encoder's input queries.
        bev_query: &'a Tensor,
    },
}

/// Temporal self-attention: deformable attention over {previous BEV, current BEV} (one level,
/// `num_points` per head and entry); offsets and weights from a Linear on
/// `concat(previous value, query + pos)`; softmax per entry; the two results averaged; output
/// projection, dropout, residual. Names `sampling_offsets`, `attention_weights`, `value_proj`,
/// `output_proj`.
#[derive(Debug, Clone)]
pub struct TemporalSelfAttention {
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    output_proj: Linear,
    num_heads: usize,
    num_points: usize,
    dims: usize,
    dropout: f64,
    offset_init: OffsetInit,
}

/// Entries of the TSA queue (previous, current).
const NUM_BEV_QUEUE: usize = 2;

impl TemporalSelfAttention {
    /// Builds TSA.
    pub fn new(dims: usize, num_heads: usize, num_points: usize, dropout: f64, vb: VarBuilder) -> Result<Self> {
        let nq = NUM_BEV_QUEUE;
        Ok(Self {
            sampling_offsets: Linear::new(dims * nq, nq * num_heads * num_points * 2, LinearInit::Zeros, vb.pp("sampling_offsets"))?,
            attention_weights: Linear::new(dims * nq, nq * num_heads * num_points, LinearInit::Zeros, vb.pp("attention_weights"))?,
            value_proj: Linear::new(dims, dims, LinearInit::Xavier, vb.pp("value_proj"))?,
            output_proj: Linear::new(dims, dims, LinearInit::Xavier, vb.pp("output_proj"))?,
            num_heads,
            num_points,
            dims,
            dropout,
            offset_init: OffsetInit::new(&vb, num_heads, num_points),
        })
    }

    /// The offset biases to grid-initialise.
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        vec![self.offset_init.clone()]
    }

    /// - `query`, `query_pos`: `[B, Q, C]`, `Q = h * w` (the BEV);
    /// - `value`: see [`TsaValue`];
    /// - `refs`: `[B * 2, Q, 2]` normalised reference points into (previous, current) — the
    ///   previous entry shifted by the ego motion (f32 whatever the query's dtype).
    ///
    /// Returns `[B, Q, C]` (residual included).
    pub fn forward(&self, query: &Tensor, query_pos: &Tensor, value: TsaValue<'_>, refs: &Tensor, hw: (usize, usize), train: bool) -> Result<Tensor> {
        let (b, q, c) = query.dims3()?;
        check_dims(query, "TemporalSelfAttention query", &[b, hw.0 * hw.1, self.dims])?;
        check_dims(query_pos, "TemporalSelfAttention query_pos", &[b, q, c])?;
        check_dims(refs, "TemporalSelfAttention refs", &[b * NUM_BEV_QUEUE, q, 2])?;
        let (prev, cur) = match value {
            TsaValue::Current => (query.clone(), query.clone()),
            TsaValue::History { prev, bev_query } => {
                check_dims(prev, "TemporalSelfAttention prev", &[b, q, c])?;
                check_dims(bev_query, "TemporalSelfAttention bev_query", &[b, q, c])?;
                (prev.clone(), bev_query.clone())
            }
        };
        let (nh, np) = (self.num_heads, self.num_points);
        let value = Tensor::stack(&[&prev, &cur], 1)?.reshape((b * NUM_BEV_QUEUE, q, c))?;
        let qcat = Tensor::cat(&[&prev, &(query + query_pos)?], 2)?;
        let v = self.value_proj.forward(&value)?.reshape((b * NUM_BEV_QUEUE, q, nh, c / nh))?;
        let off = self.sampling_offsets.forward(&qcat)?.reshape((b, q, nh, NUM_BEV_QUEUE, np * 2))?;
        let off = off.permute((0, 3, 1, 2, 4))?.reshape((b * NUM_BEV_QUEUE, q, nh, 1, np, 2))?;
        let off = normalized_offsets(&off, &[hw])?;
        let loc = off.broadcast_add(&to_coords(refs)?.reshape((b * NUM_BEV_QUEUE, q, 1, 1, 1, 2))?)?;
        let aw = self.attention_weights.forward(&qcat)?.reshape((b, q, nh, NUM_BEV_QUEUE, np))?;
        let aw = softmax_last(&aw)?.permute((0, 3, 1, 2, 4))?.reshape((b * NUM_BEV_QUEUE, q, nh, 1, np))?;
        let out = timed("tsa.deform_attn", || Ok::<_, crate::BevFormerError>(ms_deform_attn(&v.contiguous()?, &[hw], &loc.contiguous()?, &aw.contiguous()?)?))?;
        let out = out.reshape((b, NUM_BEV_QUEUE, q, c))?.mean(1)?;
        let out = self.output_proj.forward(&out)?;
        Ok((dropout(&out, self.dropout, train)? + query)?)
    }
}

/// The decoder's cross-attention on the BEV (`CustomMSDeformableAttention`): one level,
/// `num_points` per head, query + query_pos, output projection, dropout, residual.
#[derive(Debug, Clone)]
pub struct CustomMsDeformableAttention {
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    output_proj: Linear,
    num_heads: usize,
    num_points: usize,
    dims: usize,
    dropout: f64,
    offset_init: OffsetInit,
}

impl CustomMsDeformableAttention {
    /// Builds the attention.
    pub fn new(dims: usize, num_heads: usize, num_points: usize, dropout: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            sampling_offsets: Linear::new(dims, num_heads * num_points * 2, LinearInit::Zeros, vb.pp("sampling_offsets"))?,
            attention_weights: Linear::new(dims, num_heads * num_points, LinearInit::Zeros, vb.pp("attention_weights"))?,
            value_proj: Linear::new(dims, dims, LinearInit::Xavier, vb.pp("value_proj"))?,
            output_proj: Linear::new(dims, dims, LinearInit::Xavier, vb.pp("output_proj"))?,
            num_heads,
            num_points,
            dims,
            dropout,
            offset_init: OffsetInit::new(&vb, num_heads, num_points),
        })
    }

    /// The offset biases to grid-initialise.
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        vec![self.offset_init.clone()]
    }

    /// - `query`, `query_pos`: `[B, Q, C]` object queries;
    /// - `value`: `[B, h * w, C]` the BEV;
    /// - `ref_xy`: `[B, Q, 2]` normalised reference points (f32 whatever the query's dtype).
    ///
    /// Returns `[B, Q, C]` (residual included).
    pub fn forward(&self, query: &Tensor, query_pos: &Tensor, value: &Tensor, ref_xy: &Tensor, hw: (usize, usize), train: bool) -> Result<Tensor> {
        let (b, q, c) = query.dims3()?;
        check_dims(query, "CustomMSDeformableAttention query", &[b, q, self.dims])?;
        check_dims(query_pos, "CustomMSDeformableAttention query_pos", &[b, q, c])?;
        check_dims(value, "CustomMSDeformableAttention value", &[b, hw.0 * hw.1, c])?;
        check_dims(ref_xy, "CustomMSDeformableAttention ref_xy", &[b, q, 2])?;
        let (nh, np) = (self.num_heads, self.num_points);
        let qp = (query + query_pos)?;
        let v = self.value_proj.forward(value)?.reshape((b, hw.0 * hw.1, nh, c / nh))?;
        let off = self.sampling_offsets.forward(&qp)?.reshape((b, q, nh, 1, np, 2))?;
        let off = normalized_offsets(&off, &[hw])?;
        let loc = off.broadcast_add(&to_coords(ref_xy)?.reshape((b, q, 1, 1, 1, 2))?)?;
        let aw = softmax_last(&self.attention_weights.forward(&qp)?.reshape((b, q, nh, np))?)?.reshape((b, q, nh, 1, np))?;
        let out = ms_deform_attn(&v.contiguous()?, &[hw], &loc.contiguous()?, &aw.contiguous()?)?;
        let out = self.output_proj.forward(&out)?;
        Ok((dropout(&out, self.dropout, train)? + query)?)
    }
}
