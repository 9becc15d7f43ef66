//! The auxiliary dense BEV centre heatmap (`model.bevformer.aux_heatmap`, default off; not in
//! the reference): a per-cell MLP on the final BEV map predicts one heatmap per class, trained
//! against CenterNet Gaussians drawn at the ground-truth centres with the Gaussian focal loss
//! (CenterPoint's heatmap loss). It supervises every BEV cell, where the Hungarian-matched
//! queries of the DETR head supervise only the cells their deformable attention samples.
//! Training only: decoding never reads it.

use bevcon_core::rig::BevGrid;
use bevcon_core::targets::BoxTargets;
use bevcon_layers::losses::{clip_sigmoid, gaussian_focal_loss, FocalConfig};
use bevcon_layers::ops::relu;
use candle_core::Tensor;
use candle_nn::VarBuilder;

use bevcon_heads::box_code::target_rows;
use bevcon_heads::gaussian::{draw_gaussians, HEATMAP_INIT_BIAS};
use crate::config::AuxHeatmapConfig;
use crate::error::{check_dims, config_err, Result};
use bevcon_layers::nn::{Linear, LinearInit};

/// The target heatmaps of one sample, `[H * W, num_classes]` row-major (cell `row * W + col`,
/// row = y, col = x, as the BEV map), and the number of peaks. Each box in the grid puts a
/// Gaussian `exp(-(dc^2 + dr^2) / (2 sigma^2))`, `sigma = (2 r + 1) / 6`, around the cell that
/// holds its centre, `r = max(min_radius, floor(gaussian_radius(l / dx, w / dy)))` cells; where
/// Gaussians of a class overlap the larger value wins. Boxes with a centre outside the grid,
/// non-finite values or a label `>= num_classes` are skipped.
pub fn draw_heatmap(grid: &BevGrid, boxes: &[[f32; 9]], labels: &[u32], num_classes: usize, cfg: &AuxHeatmapConfig) -> (Vec<f32>, usize) {
    draw_gaussians(grid, boxes, labels, num_classes, cfg.min_radius, cfg.min_overlap)
}

/// The heatmap head: `Linear(C, C) -> ReLU -> Linear(C, num_classes)` on every BEV cell, the
/// last bias at [`HEATMAP_INIT_BIAS`]. Names `0`, `2` (under `pts_bbox_head.aux_heatmap.`).
#[derive(Debug, Clone)]
pub struct AuxHeatmapHead {
    cfg: AuxHeatmapConfig,
    fc0: Linear,
    fc2: Linear,
    num_classes: usize,
    channels: usize,
}

impl AuxHeatmapHead {
    /// Builds the head for `channels`-channel BEV maps.
    pub fn new(cfg: &AuxHeatmapConfig, channels: usize, num_classes: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            cfg: cfg.clone(),
            fc0: Linear::new(channels, channels, LinearInit::Torch, vb.pp("0"))?,
            fc2: Linear::new(channels, num_classes, LinearInit::TorchConstBias(HEATMAP_INIT_BIAS), vb.pp("2"))?,
            num_classes,
            channels,
        })
    }

    /// Heatmap logits. `bev`: `[B, C, H, W]` -> `[B, H * W, num_classes]`.
    pub fn forward(&self, bev: &Tensor) -> Result<Tensor> {
        let b = bev.dim(0)?;
        check_dims(bev, "AuxHeatmapHead bev", &[b, self.channels, usize::MAX, usize::MAX])?;
        let (_, c, h, w) = bev.dims4()?;
        let x = bev.permute((0, 2, 3, 1))?.reshape((b, h * w, c))?;
        Ok(self.fc2.forward(&relu(&self.fc0.forward(&x)?)?)?)
    }

    /// The loss `weight * GaussianFocal(clip_sigmoid(logits), heatmaps) / max(peaks, 1)` over
    /// the batch. `bev`: `[B, C, H, W]` on `grid`; one [`BoxTargets`] per sample.
    pub fn loss(&self, bev: &Tensor, grid: &BevGrid, targets: &[BoxTargets]) -> Result<Tensor> {
        check_dims(bev, "AuxHeatmapHead bev", &[bev.dim(0)?, self.channels, grid.h, grid.w])?;
        self.loss_of(&self.forward(bev)?, grid, targets)
    }

    /// [`Self::loss`] from the head's logits `[B, H * W, num_classes]` on `grid`.
    pub fn loss_of(&self, logits: &Tensor, grid: &BevGrid, targets: &[BoxTargets]) -> Result<Tensor> {
        let b = logits.dim(0)?;
        if targets.len() != b {
            return Err(config_err("aux_heatmap", format!("{} targets for a batch of {b}", targets.len())));
        }
        check_dims(logits, "AuxHeatmapHead logits", &[b, grid.h * grid.w, self.num_classes])?;
        let mut all = Vec::with_capacity(b * grid.h * grid.w * self.num_classes);
        let mut peaks = 0;
        for t in targets {
            t.check()?;
            let boxes = target_rows(t)?;
            let (hm, p) = draw_heatmap(grid, &boxes, &t.labels, self.num_classes, &self.cfg);
            all.extend(hm);
            peaks += p;
        }
        // In f32 whatever the logits' dtype (the targets are built in f32).
        let logits = &bevcon_layers::ops::widen(logits)?;
        let target = Tensor::from_vec(all, logits.dims(), logits.device())?.to_dtype(logits.dtype())?;
        let focal = FocalConfig { loss_weight: self.cfg.weight, ..FocalConfig::gaussian_default() };
        Ok(gaussian_focal_loss(&clip_sigmoid(logits, 1e-4)?, &target, None, &focal, Some(peaks.max(1) as f64))?)
    }
}
