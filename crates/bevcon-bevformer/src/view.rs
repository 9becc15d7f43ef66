//! The BEVFormer view transform: learned BEV queries with learned row/column positional
//! encoding, camera and level embeddings on the image features, and the encoder
//! ([`crate::encoder::BevFormerEncoder`]); every layer's BEV is returned as a
//! [`bevcon_core::view::DenseBev`] on the config's [`BevGrid`] (`[B, C, H, W]`, row = y, col = x).

use bevcon_core::rig::BevGrid;
use bevcon_core::view::{ViewInput, ViewOutput, ViewTransform};
use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use crate::attention::OffsetInit;
use crate::config::BevFormerConfig;
use crate::encoder::{BevFormerEncoder, EncoderInputs};
use crate::error::{check_dims, config_err, Result};
use crate::geometry::{pillar_points, ref_2d, CameraHits, TemporalAlign};
use bevcon_kernels::profile::timed;
use bevcon_layers::nn::{Linear, LinearInit};
use bevcon_layers::norm::LayerNorm;
use bevcon_layers::ops::relu;

/// Values of the CAN-bus vector (`FrameInput::can_bus` is `[B, CAN_BUS_LEN]`).
pub const CAN_BUS_LEN: usize = 18;

/// The reference's `can_bus_mlp` (under `pts_bbox_head.transformer.can_bus_mlp`): `0` =
/// `Linear(18, C/2)`, ReLU, `2` = `Linear(C/2, C)`, ReLU, then `norm` = `LayerNorm(C)` when
/// `can_bus_norm`. Initialisation as the reference's `init_weights`: Xavier-uniform weights
/// (every >1-D parameter of the transformer), PyTorch-default biases, LayerNorm 1 / 0.
#[derive(Debug, Clone)]
pub struct CanBusMlp {
    fc0: Linear,
    fc2: Linear,
    norm: Option<LayerNorm>,
}

impl CanBusMlp {
    /// Builds the MLP from `vb` = the `can_bus_mlp` node.
    pub fn new(c: usize, with_norm: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc0: Linear::new(CAN_BUS_LEN, c / 2, LinearInit::XavierTorchBias, vb.pp("0"))?,
            fc2: Linear::new(c / 2, c, LinearInit::XavierTorchBias, vb.pp("2"))?,
            norm: if with_norm { Some(LayerNorm::new(c, 1e-5, vb.pp("norm"))?) } else { None },
        })
    }

    /// `[B, 18]` -> `[B, C]`.
    pub fn forward(&self, can_bus: &Tensor) -> Result<Tensor> {
        let x = relu(&self.fc2.forward(&relu(&self.fc0.forward(can_bus)?)?)?)?;
        Ok(match &self.norm {
            Some(n) => n.forward(&x)?,
            None => x,
        })
    }
}

/// The view transform. Names (under `pts_bbox_head.`): `bev_embedding.weight` (H*W, C),
/// `positional_encoding.{row_embed,col_embed}.weight` (H, C/2), (W, C/2),
/// `transformer.level_embeds` (num_feature_levels, C), `transformer.cams_embeds` (N, C),
/// `transformer.encoder.layers.{i}`, and with `use_can_bus` `transformer.can_bus_mlp.{0,2}`
/// (+ `.norm`), see [`CanBusMlp`].
#[derive(Debug, Clone)]
pub struct BevFormerView {
    cfg: BevFormerConfig,
    grid: BevGrid,
    bev_embedding: Tensor,
    row_embed: Tensor,
    col_embed: Tensor,
    level_embeds: Tensor,
    cams_embeds: Tensor,
    encoder: BevFormerEncoder,
    can_bus_mlp: Option<CanBusMlp>,
    pillars: Vec<Vec<[f64; 3]>>,
    ref2d: Vec<[f32; 2]>,
}

impl BevFormerView {
    /// Builds the view transform from `vb` = the `pts_bbox_head` node.
    pub fn new(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let c = cfg.embed_dims;
        let (h, w) = (cfg.bev_h, cfg.bev_w);
        let n01 = Init::Randn { mean: 0.0, stdev: 1.0 };
        let u01 = Init::Uniform { lo: 0.0, up: 1.0 };
        let tvb = vb.pp("transformer");
        let grid = cfg.grid();
        Ok(Self {
            cfg: cfg.clone(),
            grid,
            bev_embedding: vb.pp("bev_embedding").get_with_hints((h * w, c), "weight", n01)?,
            row_embed: vb.pp("positional_encoding.row_embed").get_with_hints((h, c / 2), "weight", u01)?,
            col_embed: vb.pp("positional_encoding.col_embed").get_with_hints((w, c / 2), "weight", u01)?,
            level_embeds: tvb.get_with_hints((cfg.num_feature_levels, c), "level_embeds", n01)?,
            cams_embeds: tvb.get_with_hints((cfg.num_cams, c), "cams_embeds", n01)?,
            encoder: BevFormerEncoder::new(cfg, tvb.pp("encoder"))?,
            can_bus_mlp: if cfg.use_can_bus { Some(CanBusMlp::new(c, cfg.can_bus_norm, tvb.pp("can_bus_mlp"))?) } else { None },
            pillars: pillar_points(&grid, (cfg.pc_range[2], cfg.pc_range[5]), cfg.num_points_in_pillar),
            ref2d: ref_2d(h, w),
        })
    }

    /// The BEV grid of the output maps.
    pub fn grid(&self) -> BevGrid {
        self.grid
    }

    /// The offset biases to grid-initialise.
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        self.encoder.offset_inits()
    }

    /// `[H * W, C]` learned positional encoding: `cat(col_embed[col], row_embed[row])` for query
    /// `row * W + col` (the reference's `LearnedPositionalEncoding` order).
    pub fn bev_pos(&self) -> Result<Tensor> {
        let (h, w) = (self.cfg.bev_h, self.cfg.bev_w);
        let dev = self.row_embed.device();
        let cols: Vec<u32> = (0..h * w).map(|i| (i % w) as u32).collect();
        let rows: Vec<u32> = (0..h * w).map(|i| (i / w) as u32).collect();
        let ce = self.col_embed.index_select(&Tensor::from_vec(cols, h * w, dev)?, 0)?;
        let re = self.row_embed.index_select(&Tensor::from_vec(rows, h * w, dev)?, 0)?;
        Ok(Tensor::cat(&[&ce, &re], 1)?)
    }

    /// Flattens the image features to the SCA value: every level `[B, N, C, h, w]` plus the
    /// camera and level embeddings, concatenated to `[B * N, sum h * w, C]`; and the shapes.
    fn flatten_features(&self, levels: &[Tensor]) -> Result<(Tensor, Vec<(usize, usize)>)> {
        let c = self.cfg.embed_dims;
        let mut parts = Vec::with_capacity(levels.len());
        let mut shapes = Vec::with_capacity(levels.len());
        let n = self.cfg.num_cams;
        let cams = self.cams_embeds.reshape((1, n, 1, c))?;
        for (l, x) in levels.iter().enumerate() {
            let (b, _, _, h, w) = x.dims5()?;
            let lvl = self.level_embeds.narrow(0, l, 1)?.reshape((1, 1, 1, c))?;
            let f = x.permute((0, 1, 3, 4, 2))?.reshape((b, n, h * w, c))?.broadcast_add(&cams)?.broadcast_add(&lvl)?;
            parts.push(f.reshape((b * n, h * w, c))?);
            shapes.push((h, w));
        }
        Ok((Tensor::cat(&parts, 1)?, shapes))
    }

    /// The CAN-bus MLP, when `use_can_bus`.
    pub fn can_bus_mlp(&self) -> Option<&CanBusMlp> {
        self.can_bus_mlp.as_ref()
    }

    /// The `[B, H * W, C]` BEV queries of a batch: `bev_embedding` for every sample, plus the
    /// CAN-bus MLP's output of that sample's `can_bus` row with `use_can_bus` (the reference's
    /// `bev_queries + can_bus_mlp(can_bus)`, here per sample; the reference takes sample 0's
    /// for the whole batch). With `use_can_bus` a missing `can_bus` is an error.
    pub fn bev_queries(&self, b: usize, can_bus: Option<&Tensor>) -> Result<Tensor> {
        let (hw, c) = (self.cfg.bev_h * self.cfg.bev_w, self.cfg.embed_dims);
        let q = self.bev_embedding.unsqueeze(0)?.broadcast_as((b, hw, c))?;
        match (&self.can_bus_mlp, can_bus) {
            (None, _) => Ok(q.contiguous()?),
            (Some(mlp), Some(cb)) => {
                check_dims(cb, "FrameInput::can_bus", &[b, CAN_BUS_LEN])?;
                let e = mlp.forward(&cb.to_dtype(q.dtype())?)?;
                Ok(q.broadcast_add(&e.unsqueeze(1)?)?.contiguous()?)
            }
            (Some(_), None) => Err(config_err("use_can_bus", "the model has the CAN-bus MLP but the frame carries no CAN-bus values (FrameInput::can_bus)")),
        }
    }

    /// Runs the view transform without CAN-bus values (see [`BevFormerView::run_with`]).
    pub fn run(&self, input: &ViewInput<'_>) -> Result<ViewOutput> {
        self.run_with(input, None)
    }

    /// Runs the view transform (see [`ViewTransform::forward`]).
    /// Inputs: features with `num_levels` levels `[B, N, C, h, w]` (N = `num_cams`, C =
    /// `embed_dims`), the rig (`bev_to_img [B, N, 4, 4]`), an optional history (`prev
    /// [B, C, H, W]`, `prev_to_cur [B, 4, 4]`), and with `use_can_bus` the frame's CAN-bus
    /// values `[B, 18]`. Output: one `[B, C, H, W]` map per encoder layer.
    pub fn run_with(&self, input: &ViewInput<'_>, can_bus: Option<&Tensor>) -> Result<ViewOutput> {
        let (b, n) = input.features.check()?;
        let (rb, rn) = input.rig.check()?;
        let c = self.cfg.embed_dims;
        let (h, w) = (self.cfg.bev_h, self.cfg.bev_w);
        if (rb, rn) != (b, n) || n != self.cfg.num_cams {
            return Err(config_err("num_cams", format!("features are [{b}, {n}, ..], rig [{rb}, {rn}, ..], config {} cameras", self.cfg.num_cams)));
        }
        if input.features.levels.len() != self.cfg.num_levels() {
            return Err(config_err("img_neck.num_outs", format!("{} feature levels, the encoder attends to {}", input.features.levels.len(), self.cfg.num_levels())));
        }
        for (i, l) in input.features.levels.iter().enumerate() {
            check_dims(l, &format!("BevFormerView features level {i}"), &[b, n, c, usize::MAX, usize::MAX])?;
        }
        if let Some([ih, iw]) = self.cfg.input_hw {
            if input.rig.image_hw != (ih, iw) {
                return Err(config_err("input_hw", format!("rig image_hw {:?}, config [{ih}, {iw}]", input.rig.image_hw)));
            }
        }
        let dev = input.features.levels[0].device().clone();
        let (value, shapes) = self.flatten_features(&input.features.levels)?;
        let hw = h * w;
        let bev_query = self.bev_queries(b, can_bus)?;
        let bev_pos = self.bev_pos()?.unsqueeze(0)?.broadcast_as((b, hw, c))?.contiguous()?;
        let m: Vec<f32> = input.rig.bev_to_img.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1()?;
        let hits = timed("geometry.hits", || Ok::<_, crate::BevFormerError>(CameraHits::compute(&m, b, n, input.rig.image_hw, &self.pillars)))?;
        let mut refs = Vec::with_capacity(b * 2 * hw * 2);
        let prev = match input.history {
            Some(hist) => {
                check_dims(&hist.prev, "History prev", &[b, c, h, w])?;
                check_dims(&hist.prev_to_cur, "History prev_to_cur", &[b, 4, 4])?;
                let t: Vec<f32> = hist.prev_to_cur.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1()?;
                let al = TemporalAlign::compute(&t, b, &self.grid);
                for s in al.shift.iter() {
                    refs.extend(self.ref2d.iter().flat_map(|r| [r[0] + s[0], r[1] + s[1]]));
                    refs.extend(self.ref2d.iter().flat_map(|r| [r[0], r[1]]));
                }
                let flat = hist.prev.detach().permute((0, 2, 3, 1))?.reshape((b * hw, c))?;
                let table = Tensor::cat(&[&flat, &Tensor::zeros((1, c), flat.dtype(), &dev)?], 0)?;
                let idx = Tensor::from_vec(al.gather, b * hw, &dev)?;
                Some(table.index_select(&idx, 0)?.reshape((b, hw, c))?.to_dtype(bev_query.dtype())?)
            }
            None => {
                for _ in 0..2 * b {
                    refs.extend(self.ref2d.iter().flat_map(|r| [r[0], r[1]]));
                }
                None
            }
        };
        // Reference points are geometry: f32 whatever the model's dtype (f64 models: f64).
        let tsa_refs = Tensor::from_vec(refs, (b * 2, hw, 2), &dev)?.to_dtype(bevcon_layers::sampling::coord_dtype(bev_query.dtype()))?;
        let inp = EncoderInputs {
            bev_query: &bev_query,
            bev_pos: &bev_pos,
            value: &value,
            shapes: &shapes,
            hits: &hits,
            tsa_refs: &tsa_refs,
            prev: prev.as_ref(),
            bev_hw: (h, w),
            train: input.train,
        };
        let outs = timed("encoder", || self.encoder.forward(&inp))?;
        let layers = outs
            .iter()
            .map(|x| Ok(x.reshape((b, h, w, c))?.permute((0, 3, 1, 2))?.contiguous()?))
            .collect::<Result<Vec<_>>>()?;
        Ok(ViewOutput::dense(layers, self.grid))
    }
}

impl ViewTransform for BevFormerView {
    fn forward(&self, input: &ViewInput<'_>) -> bevcon_core::Result<ViewOutput> {
        Ok(self.run(input)?)
    }

    fn channels(&self) -> usize {
        self.cfg.embed_dims
    }

    fn num_layers(&self) -> usize {
        self.encoder.num_layers()
    }
}
