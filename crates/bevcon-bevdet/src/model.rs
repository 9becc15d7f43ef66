//! The whole detector: image encoder + LSS view transform + (BEV encoder + CenterPoint head),
//! and BEVDet4D's adjacent frames (`Detector::history`).
//!
//! The scene representation BEVCon contrasts is the LSS map (the view transform's one layer,
//! the paper's "BEV representation attained from projections"); the BEV encoder belongs to the
//! head side ([`BevDetHead`]), which reads the current map and, for BEVDet4D, the adjacent
//! frames' aligned maps from the view output.

use bevcon_core::detector::{Detection, DetectionHead, Detector, DetectorInput, FrameInput, ImageEncoder, LossTerms};
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::{History, ImageFeatures, ViewInput, ViewOutput, ViewTransform};
use bevcon_heads::aux_perspective::AuxPerspectiveHead;
use bevcon_heads::encoder::ResNetFpnEncoder;
use bevcon_heads::center::final_dense_map;
use bevcon_heads::CenterHead;
use bevcon_kernels::profile::timed;
use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::config::BevDetConfig;
use crate::error::{config_err, Result};
use crate::bev_encoder::BevEncoder;
use crate::config::ContrastLayers;
use crate::view::{LssView, AUX_ADJACENT};

/// Builds the image encoder from the model's root `vb` (`img_backbone.`, `img_neck.`), so BEVCon
/// can build an EMA twin from another variable set with identical names.
pub fn build_encoder(cfg: &BevDetConfig, vb: VarBuilder) -> Result<ResNetFpnEncoder> {
    cfg.validate()?;
    Ok(ResNetFpnEncoder::new(&cfg.img_backbone, &cfg.img_neck, cfg.feature_strides(), vb)?)
}

/// BEVDet's head side: the BEV encoder on concat(current map, adjacent maps), then the
/// CenterPoint head (`pts_bbox_head.`).
#[derive(Debug, Clone)]
pub struct BevDetHead {
    /// `None` with `contrast_layers: lss_and_bev_encoder` (the view transform runs it).
    encoder: Option<BevEncoder>,
    center: CenterHead,
    num_adj: usize,
}

impl BevDetHead {
    /// Builds it from the model's root `vb`, with the BEV encoder (`contrast_layers: lss`, the
    /// default) or without it (`lss_and_bev_encoder`: the view transform's last layer is then
    /// the BEV encoder's output).
    pub fn new(cfg: &BevDetConfig, vb: VarBuilder) -> Result<Self> {
        let encoder = match cfg.contrast_layers {
            ContrastLayers::Lss => Some(BevEncoder::new(cfg, vb.clone())?),
            ContrastLayers::LssAndBevEncoder => None,
        };
        Ok(Self { encoder, center: CenterHead::new(&cfg.center_spec(), vb.pp("pts_bbox_head"))?, num_adj: cfg.num_adj })
    }

    /// The CenterPoint head.
    pub fn center(&self) -> &CenterHead {
        &self.center
    }

    /// The BEV encoder's input of a view output: the current lifted map, then (BEVDet4D) the
    /// adjacent maps, concatenated on channels.
    pub fn encoder_input(&self, view: &ViewOutput) -> Result<Tensor> {
        let cur = final_dense_map(view, None)?;
        if self.num_adj == 0 {
            return Ok(cur.clone());
        }
        let adj = view.aux(AUX_ADJACENT).ok_or_else(|| config_err("num_adj", format!("{} adjacent frames but the view output carries none", self.num_adj)))?;
        Ok(Tensor::cat(&[cur, adj], 1)?)
    }

    /// The BEV encoder's output `[B, 256, H, W]` of a view output (its last layer when the
    /// view transform ran the BEV encoder).
    pub fn bev_features(&self, view: &ViewOutput, train: bool) -> Result<Tensor> {
        match &self.encoder {
            Some(e) => e.forward(&self.encoder_input(view)?, train),
            None => Ok(final_dense_map(view, None)?.clone()),
        }
    }
}

impl DetectionHead for BevDetHead {
    fn losses(&self, view: &ViewOutput, targets: &[BoxTargets], train: bool) -> bevcon_core::Result<LossTerms> {
        let bev = self.bev_features(view, train)?;
        if bev.dim(0)? != targets.len() {
            return Err(bevcon_core::CoreError::Contract(format!("{} targets for a batch of {}", targets.len(), bev.dim(0)?)));
        }
        let out = timed("center_head", || self.center.forward(&bev, train))?;
        Ok(timed("loss", || self.center.losses_of(&out, targets))?)
    }

    fn decode(&self, view: &ViewOutput) -> bevcon_core::Result<Vec<Vec<Detection>>> {
        let bev = self.bev_features(view, false)?;
        Ok(self.center.decode_of(&self.center.forward(&bev, false)?)?)
    }
}

/// BEVDet / BEVDet4D. Names from the root: `img_backbone.`, `img_neck.`,
/// `img_view_transformer.depth_net.`, `img_bev_encoder_backbone.`, `img_bev_encoder_neck.`,
/// `pts_bbox_head.` (the public BEVDet checkpoints' keys).
#[derive(Debug, Clone)]
pub struct BevDet {
    cfg: BevDetConfig,
    encoder: ResNetFpnEncoder,
    view: LssView,
    head: BevDetHead,
    persp: Option<AuxPerspectiveHead>,
}

impl BevDet {
    /// Builds the model from the root `vb` (every initial value from `vb`'s initialisers:
    /// BEVDet has no `init_weights` beyond mmcv's defaults and the heatmap bias).
    pub fn new(cfg: &BevDetConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let mut view = LssView::new(cfg, vb.pp("img_view_transformer"))?;
        if cfg.contrast_layers == ContrastLayers::LssAndBevEncoder {
            view = view.with_bev_encoder(BevEncoder::new(cfg, vb.clone())?);
        }
        let persp = if cfg.aux_perspective.enabled {
            Some(AuxPerspectiveHead::new(&cfg.aux_perspective, cfg.img_neck.out_channels, cfg.num_classes, vb.pp("aux_perspective"))?)
        } else {
            None
        };
        Ok(Self { cfg: cfg.clone(), encoder: build_encoder(cfg, vb.clone())?, view, head: BevDetHead::new(cfg, vb)?, persp })
    }

    /// Builds a fresh model in `varmap` (created on `dev`, f32). For a reproducible model build
    /// through [`BevDet::new`] with a seeded `VarBuilder`.
    pub fn fresh(cfg: &BevDetConfig, varmap: &VarMap, dev: &Device) -> Result<Self> {
        Self::new(cfg, VarBuilder::from_varmap(varmap, candle_core::DType::F32, dev))
    }

    /// The configuration.
    pub fn config(&self) -> &BevDetConfig {
        &self.cfg
    }
    /// The image encoder.
    pub fn image_encoder(&self) -> &ResNetFpnEncoder {
        &self.encoder
    }
    /// The view transform.
    pub fn lss(&self) -> &LssView {
        &self.view
    }
    /// The head side (BEV encoder + CenterPoint head).
    pub fn bev_head(&self) -> &BevDetHead {
        &self.head
    }

    /// BEVDet4D's adjacent maps (see [`Detector::history`]): the `num_adj` most recent previous
    /// frames of `input.previous` (most recent first), each encoded and lifted in eval mode with
    /// its rig composed with its transform to the current BEV frame (so its map lies on the
    /// current grid), detached, concatenated on channels (`History::prev`; `prev_to_cur` is the identity); where fewer frames exist the oldest
    /// one is repeated. `None` for BEVDet or when there is no previous frame.
    pub fn compute_history(&self, input: &DetectorInput) -> Result<Option<History>> {
        if self.cfg.num_adj == 0 || input.previous.is_empty() {
            return Ok(None);
        }
        let mut maps = Vec::with_capacity(self.cfg.num_adj);
        for (frame, to_cur) in input.previous.iter().rev().take(self.cfg.num_adj) {
            let feats = self.encoder.run(&frame.images, false)?;
            let level = feats.levels.first().ok_or_else(|| config_err("img_neck", "no feature level"))?;
            let (bev, _) = self.view.lift(level, &frame.rig, Some(to_cur), false)?;
            maps.push(bev.detach());
        }
        while maps.len() < self.cfg.num_adj {
            let last = maps.last().cloned().ok_or_else(|| config_err("num_adj", "no adjacent map"))?;
            maps.push(last);
        }
        let prev = Tensor::cat(&maps, 1)?;
        // the maps already lie on the current grid: their frame -> the current one is the identity
        let b = prev.dim(0)?;
        let eye = Tensor::eye(4, candle_core::DType::F32, prev.device())?.unsqueeze(0)?.repeat((b, 1, 1))?;
        Ok(Some(History::new(prev, eye)))
    }
}

impl Detector for BevDet {
    fn encoder(&self) -> &dyn ImageEncoder {
        &self.encoder
    }
    fn view_transform(&self) -> &dyn ViewTransform {
        &self.view
    }
    fn head(&self) -> &dyn DetectionHead {
        &self.head
    }
    fn history(&self, input: &DetectorInput) -> bevcon_core::Result<Option<History>> {
        Ok(self.compute_history(input)?)
    }
    /// The default's view input, with the frame's lidar depth for
    /// `img_view_transformer.depth_oracle` (both BEVCon branches see it).
    fn lift_features(&self, features: &ImageFeatures, frame: &FrameInput, history: Option<&History>, probes: Option<&[BoxTargets]>, train: bool) -> bevcon_core::Result<ViewOutput> {
        self.view.forward_with_depth(&ViewInput { features, rig: &frame.rig, history, probes, train }, frame.depth_points.as_ref())
    }
    fn image_losses(&self, features: &ImageFeatures, input: &DetectorInput, targets: &[BoxTargets]) -> bevcon_core::Result<LossTerms> {
        Ok(AuxPerspectiveHead::image_losses_of(self.persp.as_ref(), features, input, targets)?)
    }
}
