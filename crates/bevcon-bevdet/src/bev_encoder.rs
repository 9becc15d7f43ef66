//! The BEV encoder (`img_bev_encoder_backbone.`, `img_bev_encoder_neck.`): BEVDet's
//! CustomResNet stages, then FPN-LSS back onto the BEV grid.

use bevcon_kernels::profile::timed;
use bevcon_layers::fpn::FpnLss;
use bevcon_layers::resnet::BevResNet;
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::config::BevDetConfig;
use crate::error::{check_dims, Result};

/// The BEV encoder; see the module docs.
#[derive(Debug, Clone)]
pub struct BevEncoder {
    backbone: BevResNet,
    neck: FpnLss,
    in_channels: usize,
    stage_channels: Vec<usize>,
    out_channels: usize,
}

impl BevEncoder {
    /// Builds it from the model's root `vb`.
    pub fn new(cfg: &BevDetConfig, vb: VarBuilder) -> Result<Self> {
        let b = &cfg.img_bev_encoder_backbone;
        let chans: Vec<usize> = b.num_channels.clone().unwrap_or_else(|| (0..b.num_layers.len()).map(|i| b.in_channels << (i + 1)).collect());
        Ok(Self {
            backbone: BevResNet::new(b, vb.pp("img_bev_encoder_backbone"))?,
            neck: FpnLss::new(&cfg.img_bev_encoder_neck, vb.pp("img_bev_encoder_neck"))?,
            in_channels: b.in_channels,
            stage_channels: b.out_indices.iter().filter_map(|&i| chans.get(i).copied()).collect(),
            out_channels: cfg.img_bev_encoder_neck.out_channels,
        })
    }

    /// Channels of the returned stages (the backbone's `out_indices`), in order.
    pub fn stage_channels(&self) -> &[usize] {
        &self.stage_channels
    }

    /// Channels of the output.
    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    /// `x`: `[B, in_channels, H, W]` -> the backbone's stages (stage i `[B, C_i, H / s_i, W /
    /// s_i]`) and the neck's output `[B, out_channels, H, W]`.
    pub fn forward_stages(&self, x: &Tensor, train: bool) -> Result<(Vec<Tensor>, Tensor)> {
        check_dims(x, "BevEncoder x", &[usize::MAX, self.in_channels, usize::MAX, usize::MAX])?;
        let stages = timed("bev_encoder.backbone", || self.backbone.forward_t(x, train))?;
        let out = timed("bev_encoder.neck", || self.neck.forward_t(&stages, train))?;
        Ok((stages, out))
    }

    /// `x`: `[B, in_channels, H, W]` -> `[B, out_channels, H, W]`.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        Ok(self.forward_stages(x, train)?.1)
    }
}
