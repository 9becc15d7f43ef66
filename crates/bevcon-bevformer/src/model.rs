//! The whole detector: image encoder + view transform + head, with the reference's temporal
//! training (a queue of previous frames whose BEV is computed without gradient in eval mode).

use bevcon_core::detector::{DetectionHead, Detector, DetectorInput, FrameInput, ImageEncoder, LossTerms};
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::{History, ImageFeatures, ViewInput, ViewOutput, ViewTransform};
use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::attention::OffsetInit;
use bevcon_heads::CenterHead;
use bevcon_kernels::profile::timed;
use crate::config::{BevFormerConfig, HeadType};
use crate::error::{config_err, Result};
use crate::detr_head::{final_bev, DetrHead};
use crate::image::build_encoder;
use bevcon_heads::encoder::ResNetFpnEncoder;
use bevcon_heads::aux_perspective::AuxPerspectiveHead;
use crate::view::BevFormerView;

/// BEVFormer. Names from the root: `img_backbone.`, `img_neck.`, `pts_bbox_head.`.
#[derive(Debug, Clone)]
pub struct BevFormer {
    cfg: BevFormerConfig,
    encoder: ResNetFpnEncoder,
    view: BevFormerView,
    head: BevHead,
    persp: Option<AuxPerspectiveHead>,
}

/// The head of a [`BevFormer`], chosen by `model.bevformer.head`.
#[derive(Debug, Clone)]
pub enum BevHead {
    /// The reference's DETR head.
    Detr(DetrHead),
    /// The dense CenterPoint head.
    Center(CenterHead),
}

impl BevHead {
    /// Builds the configured head from `vb` = the `pts_bbox_head` node.
    pub fn new(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<Self> {
        Ok(match cfg.head {
            HeadType::Detr => Self::Detr(DetrHead::new(cfg, vb)?),
            HeadType::Center => Self::Center(CenterHead::new(&cfg.center_spec(), vb)?),
        })
    }

    /// The offset biases to grid-initialise (the DETR decoder's; none for the dense head).
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        match self {
            Self::Detr(h) => h.offset_inits(),
            Self::Center(_) => Vec::new(),
        }
    }

    /// Eval-mode detections of a final BEV map `bev`: `[B, C, H, W]`, one list per sample.
    pub fn decode_bev(&self, bev: &Tensor) -> Result<Vec<Vec<bevcon_core::detector::Detection>>> {
        match self {
            Self::Detr(h) => h.decode_of(&h.forward(bev, false)?),
            Self::Center(h) => Ok(h.decode_of(&h.forward(bev, false)?)?),
        }
    }
}

impl DetectionHead for BevHead {
    fn losses(&self, view: &bevcon_core::view::ViewOutput, targets: &[bevcon_core::targets::BoxTargets], train: bool) -> bevcon_core::Result<bevcon_core::detector::LossTerms> {
        match self {
            Self::Detr(h) => h.losses(view, targets, train),
            Self::Center(h) => {
                let bev = crate::detr_head::final_bev_map(view, Some(targets.len()))?;
                let out = timed("center_head", || h.forward(bev, train))?;
                Ok(timed("loss", || h.losses_of(&out, targets))?)
            }
        }
    }
    fn decode(&self, view: &bevcon_core::view::ViewOutput) -> bevcon_core::Result<Vec<Vec<bevcon_core::detector::Detection>>> {
        match self {
            Self::Detr(h) => h.decode(view),
            Self::Center(h) => bevcon_core::detector::DetectionHead::decode(h, view),
        }
    }
}

impl BevFormer {
    /// Builds the model from the root `vb`. For a fresh (not loaded) model call
    /// [`BevFormer::init_weights`] afterwards, as the reference's `init_weights`.
    pub fn new(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        Ok(Self {
            cfg: cfg.clone(),
            encoder: build_encoder(cfg, vb.clone())?,
            view: BevFormerView::new(cfg, vb.pp("pts_bbox_head"))?,
            head: BevHead::new(cfg, vb.pp("pts_bbox_head"))?,
            persp: if cfg.aux_perspective.enabled {
                Some(AuxPerspectiveHead::new(&cfg.aux_perspective, cfg.embed_dims, cfg.num_classes, vb.pp("aux_perspective"))?)
            } else {
                None
            },
        })
    }

    /// Builds a fresh model in `varmap` (created on `dev`, f32) and initialises it. candle's
    /// default initialisers draw from the thread RNG, so two calls differ: for a reproducible
    /// model build through [`BevFormer::new`] with a seeded `VarBuilder` (the CLI uses
    /// `bevcon_train::seeded_var_builder`) and call [`BevFormer::init_weights`].
    pub fn fresh(cfg: &BevFormerConfig, varmap: &VarMap, dev: &Device) -> Result<Self> {
        let m = Self::new(cfg, VarBuilder::from_varmap(varmap, candle_core::DType::F32, dev))?;
        m.init_weights(varmap)?;
        Ok(m)
    }

    /// The reference's `init_weights` for what an `Init` hint cannot express: grid-initialised
    /// sampling-offset biases of every deformable attention (TSA, SCA, decoder).
    pub fn init_weights(&self, varmap: &VarMap) -> Result<()> {
        let data = varmap.data().lock().map_err(|_| config_err("varmap", "poisoned lock"))?;
        for oi in self.offset_inits() {
            let var = data.get(&oi.name).ok_or_else(|| config_err("init_weights", format!("variable {} not in the varmap", oi.name)))?;
            let n = var.elem_count();
            let v = Tensor::from_vec(oi.values(n), var.shape(), var.device())?.to_dtype(var.dtype())?;
            var.set(&v)?;
        }
        Ok(())
    }

    /// Every sampling-offset bias and its grid parameters.
    pub fn offset_inits(&self) -> Vec<OffsetInit> {
        let mut v = self.view.offset_inits();
        v.extend(self.head.offset_inits());
        v
    }

    /// The configuration.
    pub fn config(&self) -> &BevFormerConfig {
        &self.cfg
    }
    /// The image encoder.
    pub fn image_encoder(&self) -> &ResNetFpnEncoder {
        &self.encoder
    }
    /// The view transform.
    pub fn bev_view(&self) -> &BevFormerView {
        &self.view
    }
    /// The head.
    pub fn bev_head(&self) -> &BevHead {
        &self.head
    }
    /// The auxiliary perspective head, when `aux_perspective.enabled`.
    pub fn perspective_head(&self) -> Option<&AuxPerspectiveHead> {
        self.persp.as_ref()
    }
    /// The DETR head, when `head: detr`.
    pub fn detr_head(&self) -> Option<&DetrHead> {
        match &self.head {
            BevHead::Detr(h) => Some(h),
            BevHead::Center(_) => None,
        }
    }
}

impl BevFormer {
    /// The previous frames' BEV (see [`Detector::history`]): the last `queue_length - 1`
    /// previous frames, oldest first, each lifted in eval mode with the previous one as its
    /// history, detached. `None` when `queue_length == 1` or there are no previous frames.
    pub fn compute_history(&self, input: &DetectorInput) -> Result<Option<History>> {
        if self.cfg.queue_length <= 1 || input.previous.is_empty() {
            return Ok(None);
        }
        let keep = (self.cfg.queue_length - 1).min(input.previous.len());
        let frames = &input.previous[input.previous.len() - keep..];
        let mut last: Option<(Tensor, Tensor)> = None;
        for (frame, to_cur) in frames {
            let feats = self.encoder.run(&frame.images, false)?;
            let hist = match &last {
                Some((bev, prev_to_cur)) => Some(History::new(bev.clone(), bevcon_core::rig::relative_transform(prev_to_cur, to_cur)?)),
                None => None,
            };
            let out = self.view.run_with(&ViewInput { features: &feats, rig: &frame.rig, history: hist.as_ref(), probes: None, train: false }, frame.can_bus.as_ref())?;
            let bev = final_bev(&out)?.layers.last().ok_or_else(|| config_err("encoder.num_layers", "no layer"))?.detach();
            last = Some((bev, to_cur.clone()));
        }
        Ok(last.map(|(prev, prev_to_cur)| History::new(prev, prev_to_cur)))
    }
}

impl BevFormer {
    /// Video-mode inference (the reference's `video_test_mode`): detects in one frame given the
    /// previous frame's final BEV (`History`, e.g. from the previous call of the same scene, with
    /// that frame's `prev_to_cur`), and returns the detections and this frame's final BEV
    /// (`[B, C, H, W]`, detached) to carry to the next frame. Eval mode.
    pub fn predict_sequential(&self, frame: &bevcon_core::detector::FrameInput, prev: Option<&History>) -> Result<(Vec<Vec<bevcon_core::detector::Detection>>, Tensor)> {
        let feats = self.encoder.run(&frame.images, false)?;
        let view = self.view.run_with(&ViewInput { features: &feats, rig: &frame.rig, history: prev, probes: None, train: false }, frame.can_bus.as_ref())?;
        let bev = final_bev(&view)?.layers.last().ok_or_else(|| config_err("encoder.num_layers", "no layer"))?.detach();
        Ok((self.head.decode_bev(&bev)?, bev))
    }
}

impl Detector for BevFormer {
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
    fn lift_features(&self, features: &ImageFeatures, frame: &FrameInput, history: Option<&History>, probes: Option<&[BoxTargets]>, train: bool) -> bevcon_core::Result<ViewOutput> {
        Ok(self.view.run_with(&ViewInput { features, rig: &frame.rig, history, probes, train }, frame.can_bus.as_ref())?)
    }
    fn image_losses(&self, features: &ImageFeatures, input: &DetectorInput, targets: &[BoxTargets]) -> bevcon_core::Result<LossTerms> {
        Ok(AuxPerspectiveHead::image_losses_of(self.persp.as_ref(), features, input, targets)?)
    }
}
