//! The whole detector: image encoder + decoder ([`Sparse4dView`]) + set-prediction head, the
//! depth module's loss on the online image features, and the anchors' initialisation.

use bevcon_core::detector::{standard_detection_losses, DetectionHead, Detector, DetectorInput, FrameInput, ImageEncoder, LossTerms};
use bevcon_core::targets::BoxTargets;
use bevcon_core::rig::mat4_inv;
use bevcon_core::rig::RigTensors;
use bevcon_core::view::{History, ImageFeatures, ViewInput, ViewOutput, ViewTransform};
use crate::view::history_key;
use bevcon_heads::aux_perspective::{AuxPerspectiveHead, AuxPerspectiveOutputs};
use bevcon_heads::encoder::ResNetFpnEncoder;
use bevcon_kernels::profile::timed;
use bevcon_layers::deform_agg::AggregationMaps;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::aggregation::depth_loss;
use crate::anchor::{anchors_of_targets, grid_anchors, within_range};
use crate::config::{Sparse4dConfig, ANCHOR_SIZE};
use crate::error::{config_err, Result};
use crate::head::Sparse4dHead;
use crate::view::{sparse, Sparse4dView};
use crate::denoising::build_queries;
use crate::image_queries::{build_image_queries, ImageQueries};

/// Name in [`ViewOutput::aux`] of the perspective head's heatmap logits
/// `[B * N, classes, H, W]` of the lift's forward (kept when image-guided queries are on, so
/// that the head's loss reuses that forward).
pub const AUX_PERSP_HEATMAP: &str = "s4d.persp.heatmap";
/// Name in [`ViewOutput::aux`] of the perspective head's log depth `[B * N, 1, H, W]` (see
/// [`AUX_PERSP_HEATMAP`]).
pub const AUX_PERSP_LOG_DEPTH: &str = "s4d.persp.log_depth";

/// Builds the image encoder from the model's root `vb` (`img_backbone.`, `img_neck.`), so BEVCon
/// can build an EMA twin from another variable set with identical names.
pub fn build_encoder(cfg: &Sparse4dConfig, vb: VarBuilder) -> Result<ResNetFpnEncoder> {
    cfg.validate()?;
    Ok(ResNetFpnEncoder::new(&cfg.img_backbone, &cfg.img_neck, cfg.feature_strides(), vb)?)
}

/// Sparse4D v1 (single frame). Names from the root: `img_backbone.`, `img_neck.`, `head.` (the
/// public Sparse4D v1 checkpoints' keys).
#[derive(Debug, Clone)]
pub struct Sparse4d {
    cfg: Sparse4dConfig,
    encoder: ResNetFpnEncoder,
    view: Sparse4dView,
    head: Sparse4dHead,
    persp: Option<AuxPerspectiveHead>,
}

impl Sparse4d {
    /// Builds the model from the root `vb`. For a fresh (not loaded) model call
    /// [`Sparse4d::init_anchors`] afterwards.
    pub fn new(cfg: &Sparse4dConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let persp = if cfg.aux_perspective.enabled { Some(AuxPerspectiveHead::new(&cfg.aux_perspective, cfg.embed_dims, cfg.num_classes, vb.pp("aux_perspective"))?) } else { None };
        Ok(Self { cfg: cfg.clone(), encoder: build_encoder(cfg, vb.clone())?, view: Sparse4dView::new(cfg, vb.pp("head"))?, head: Sparse4dHead::new(cfg, vb.pp("head"))?, persp })
    }

    /// Builds a fresh model in `varmap` (on `dev`, f32) with the given initial anchors (or the
    /// fallback grid).
    pub fn fresh(cfg: &Sparse4dConfig, varmap: &VarMap, dev: &Device, anchors: Option<&[[f32; ANCHOR_SIZE]]>) -> Result<Self> {
        let m = Self::new(cfg, VarBuilder::from_varmap(varmap, candle_core::DType::F32, dev))?;
        m.init_anchors(varmap, anchors)?;
        Ok(m)
    }

    /// Sets `head.instance_bank.anchor` to the first `num_anchor` rows of `anchors` (the
    /// k-means file of `bevcon data anchors`), or to [`grid_anchors`] over
    /// `anchor_grid_range` when `None`. Errors when fewer rows than anchors are given.
    pub fn init_anchors(&self, varmap: &VarMap, anchors: Option<&[[f32; ANCHOR_SIZE]]>) -> Result<()> {
        let a = self.cfg.num_anchor;
        let rows: Vec<[f32; ANCHOR_SIZE]> = match anchors {
            Some(r) if r.len() < a => return Err(config_err("anchors", format!("the file has {} anchors, num_anchor is {a}", r.len()))),
            Some(r) => r[..a].to_vec(),
            None => grid_anchors(a, self.cfg.anchor_grid_range),
        };
        if let Some((i, _)) = rows.iter().enumerate().find(|(_, r)| r.iter().any(|v| !v.is_finite())) {
            return Err(config_err("anchors", format!("anchor {i} has a non-finite value")));
        }
        let data = varmap.data().lock().map_err(|_| config_err("varmap", "poisoned lock"))?;
        let var = data.get("head.instance_bank.anchor").ok_or_else(|| config_err("anchors", "head.instance_bank.anchor is not in the varmap"))?;
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        var.set(&Tensor::from_vec(flat, (a, ANCHOR_SIZE), var.device())?.to_dtype(var.dtype())?)?;
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &Sparse4dConfig {
        &self.cfg
    }
    /// The image encoder.
    pub fn image_encoder(&self) -> &ResNetFpnEncoder {
        &self.encoder
    }
    /// The decoder.
    pub fn decoder(&self) -> &Sparse4dView {
        &self.view
    }
    /// The head.
    pub fn sparse_head(&self) -> &Sparse4dHead {
        &self.head
    }

    /// The depth module's loss (`depth`) of the online image features at the fixed keypoints
    /// of the ground-truth boxes within `target_range`; `None` when the module is off.
    pub fn depth_loss_of(&self, features: &ImageFeatures, input: &DetectorInput, targets: &[BoxTargets]) -> Result<Option<Tensor>> {
        let Some(depth) = self.view.depth_module() else { return Ok(None) };
        // the boxes' anchors are geometry: in the anchors variable's dtype (f32 in a bf16 model)
        let like = self.view.anchor_var();
        let gt: Vec<Tensor> = targets.iter().map(|t| anchors_of_targets(&within_range(t, self.cfg.target_range)?, like)).collect::<Result<_>>()?;
        let maps = AggregationMaps::new(&features.levels)?;
        let loss = depth_loss(depth, &self.cfg.fix_scale, &gt, &maps, &input.current.rig)?;
        Ok(Some((loss * self.cfg.depth_module.loss_weight)?))
    }
}

impl Sparse4d {
    /// The denoising terms `dn{l}.cls`, `dn{l}.bbox` of every decoder layer (see
    /// [`crate::denoising`]; not Sparse4D v1): the queries of the targets within
    /// `target_range`, noise from the current seeded scope, through the decoder beside the
    /// learned queries of `view` (their per-layer outputs) on the online image `features` and
    /// the current frame's rig. Empty when `denoising.enabled` is false; zeros (the names kept,
    /// so every step logs the same terms) when the batch has no box.
    pub fn denoising_losses_of(&self, features: &ImageFeatures, view: &ViewOutput, input: &DetectorInput, targets: &[BoxTargets]) -> Result<LossTerms> {
        let d = &self.cfg.denoising;
        let mut terms = LossTerms::default();
        if !d.enabled {
            return Ok(terms);
        }
        // the queries' anchors and the targets are geometry / f32: the anchors variable's dtype
        let like = self.view.anchor_var();
        sparse(view)?;
        let (b, _) = input.current.rig.check()?;
        if targets.len() != b {
            return Err(config_err("denoising", format!("{} samples of targets for a batch of {b}", targets.len())));
        }
        let kept: Vec<BoxTargets> = targets.iter().map(|t| within_range(t, self.cfg.target_range)).collect::<Result<_>>()?;
        let Some(queries) = build_queries(d, self.cfg.num_classes, self.head.set_loss_config(), &kept, like)? else {
            for l in 0..self.cfg.num_decoder {
                for what in ["cls", "bbox"] {
                    terms.push(format!("dn{l}.{what}"), Tensor::zeros((), like.dtype(), like.device())?);
                }
            }
            return Ok(terms);
        };
        let dn = timed("sparse4d.denoising", || self.view.denoise(view, &queries.anchor, features, &input.current.rig))?;
        self.head.denoising_losses(&dn, &queries, d.weight)
    }

    /// The previous frames of a multi-frame model (`num_frames > 1`; see
    /// [`crate::view::history_key`]): the last `num_frames - 1` of `input.previous`, oldest
    /// first, through the image encoder in eval mode, detached, with the transform from the
    /// current BEV frame into each frame's images and each frame's age (from the frames'
    /// timestamps, which a multi-frame model needs). `None` for a single-frame model or without
    /// previous frames.
    pub fn compute_history(&self, input: &DetectorInput) -> Result<Option<History>> {
        if self.cfg.num_frames <= 1 || input.previous.is_empty() {
            return Ok(None);
        }
        let keep = (self.cfg.num_frames - 1).min(input.previous.len());
        let frames = &input.previous[input.previous.len() - keep..];
        let cur_ts = input.current.timestamp.as_ref().ok_or_else(|| config_err("num_frames", "a multi-frame model needs the frames' timestamps (FrameInput::timestamp)"))?;
        let mut h: Option<History> = None;
        for (t, (frame, to_cur)) in frames.iter().enumerate() {
            let feats = self.encoder.run(&frame.images, false)?;
            let b = to_cur.dim(0)?;
            let m: Vec<f64> = to_cur.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
            let mut inv = Vec::with_capacity(b * 16);
            for s in 0..b {
                let i = mat4_inv(&m[s * 16..(s + 1) * 16]).ok_or_else(|| config_err("num_frames", format!("the transform of previous frame {t}, sample {s}, is singular")))?;
                inv.extend(i.iter().map(|&x| x as f32));
            }
            let cur_to_prev = Tensor::from_vec(inv, (b, 4, 4), to_cur.device())?;
            let n = frame.rig.bev_to_img.dim(1)?;
            let b2i = frame.rig.bev_to_img.matmul(&cur_to_prev.unsqueeze(1)?.broadcast_as((b, n, 4, 4))?.contiguous()?)?;
            let ts = frame.timestamp.as_ref().ok_or_else(|| config_err("num_frames", format!("previous frame {t} has no timestamps")))?;
            let dt = (cur_ts.to_dtype(DType::F64)? - ts.to_dtype(DType::F64)?)?;
            let mut hist = match h.take() {
                Some(x) => x,
                None => History::new(feats.levels[0].detach(), to_cur.clone()),
            };
            for (l, level) in feats.levels.iter().enumerate() {
                hist = hist.with(history_key(t, &format!("level{l}")), level.detach());
            }
            hist = hist.with(history_key(t, "bev_to_img"), b2i).with(history_key(t, "cur_to_prev"), cur_to_prev).with(history_key(t, "dt"), dt);
            // the most recent frame is the main representation
            hist.prev = feats.levels[0].detach();
            hist.prev_to_cur = to_cur.clone();
            h = Some(hist);
        }
        Ok(h)
    }
}

impl Sparse4d {
    /// The image-guided queries of a lift (see [`crate::image_queries`]; not Sparse4D v1):
    /// `None` when `image_queries.enabled` is false; otherwise the perspective head's forward
    /// on its level of `features` (levels `[B, N, C, H_l, W_l]`) in mode `train` (its outputs,
    /// with gradient, for its loss) and the queries built from them, detached, through
    /// `rig.bev_to_img` `[B, N, 4, 4]` (anchors `[B, image_queries.num, 11]`).
    pub fn image_queries_of(&self, features: &ImageFeatures, rig: &RigTensors, train: bool) -> Result<Option<(AuxPerspectiveOutputs, ImageQueries)>> {
        let iq = &self.cfg.image_queries;
        if !iq.enabled {
            return Ok(None);
        }
        let persp = self.persp.as_ref().ok_or_else(|| config_err("image_queries.enabled", "image-guided queries need aux_perspective.enabled: true"))?;
        let (b, n) = features.check()?;
        let (rb, rn) = rig.check()?;
        if (b, n) != (rb, rn) {
            return Err(config_err("num_cams", format!("features of B {b}, N {n} but a rig of B {rb}, N {rn}")));
        }
        let (level, stride) = persp.level_of(features)?;
        let out = timed("sparse4d.image_queries", || persp.forward(level, train))?;
        let queries = build_image_queries(iq, &out, b, n, stride, rig, persp.config().min_depth)?;
        Ok(Some((out, queries)))
    }

    /// [`Detector::lift_features`]: the decoder on `features` of `frame`, with the image-guided
    /// queries of these features when enabled (their perspective outputs then kept in the
    /// output's `aux`, [`AUX_PERSP_HEATMAP`], [`AUX_PERSP_LOG_DEPTH`]). BEVCon's EMA branch
    /// lifts through here too, so its queries come from the twin's features (the head runs on
    /// them in the branch's mode; its outputs there feed no loss).
    pub fn lift_with_image_queries(&self, features: &ImageFeatures, frame: &FrameInput, history: Option<&History>, probes: Option<&[BoxTargets]>, train: bool) -> Result<ViewOutput> {
        let input = ViewInput { features, rig: &frame.rig, history, probes, train };
        let Some((persp, queries)) = self.image_queries_of(features, &frame.rig, train)? else { return self.view.run(&input) };
        let mut out = self.view.run_with(&input, Some(&queries))?;
        out.aux.push((AUX_PERSP_HEATMAP.to_string(), persp.heatmap));
        out.aux.push((AUX_PERSP_LOG_DEPTH.to_string(), persp.log_depth));
        Ok(out)
    }

    /// The image losses (`depth`, then the perspective head's `aux.persp.*`): the perspective
    /// head's terms of the outputs `persp` of the lift's forward when given (image-guided
    /// queries), else of a fresh forward in training mode.
    fn image_losses_with(&self, features: &ImageFeatures, persp: Option<&AuxPerspectiveOutputs>, input: &DetectorInput, targets: &[BoxTargets]) -> Result<LossTerms> {
        let mut terms = LossTerms::default();
        if let Some(l) = timed("loss.depth", || self.depth_loss_of(features, input, targets))? {
            terms.push("depth", l);
        }
        let persp_terms = match (self.persp.as_ref(), persp) {
            (Some(head), Some(out)) => head.losses_of_outputs(out, features, &input.current.rig, targets)?,
            (head, _) => AuxPerspectiveHead::image_losses_of(head, features, input, targets)?,
        };
        terms.terms.extend(persp_terms.terms);
        Ok(terms)
    }
}

impl Detector for Sparse4d {
    fn history(&self, input: &DetectorInput) -> bevcon_core::Result<Option<History>> {
        Ok(self.compute_history(input)?)
    }
    fn encoder(&self) -> &dyn ImageEncoder {
        &self.encoder
    }
    fn view_transform(&self) -> &dyn ViewTransform {
        &self.view
    }
    fn head(&self) -> &dyn DetectionHead {
        &self.head
    }
    /// [`Sparse4d::lift_with_image_queries`] (the default lift without image-guided queries).
    fn lift_features(&self, features: &ImageFeatures, frame: &FrameInput, history: Option<&History>, probes: Option<&[BoxTargets]>, train: bool) -> bevcon_core::Result<ViewOutput> {
        Ok(self.lift_with_image_queries(features, frame, history, probes, train)?)
    }
    /// The core's default assembly (head, view transform, image losses), then the denoising
    /// terms when `denoising.enabled` ([`Sparse4d::denoising_losses_of`]). With image-guided
    /// queries the same terms in the same order, but the perspective head's loss reads the
    /// outputs of the lift's forward kept in `view.aux` (one forward for the queries and the
    /// loss). Only training computes detection losses (`Detector::losses`, BEVCon's online
    /// branch); `predict` and BEVCon's EMA branch never run the denoising queries.
    fn detection_losses(&self, features: &ImageFeatures, view: &ViewOutput, input: &DetectorInput, targets: &[BoxTargets]) -> bevcon_core::Result<LossTerms> {
        let mut terms = match (view.aux(AUX_PERSP_HEATMAP), view.aux(AUX_PERSP_LOG_DEPTH)) {
            (Some(h), Some(d)) => {
                let persp = AuxPerspectiveOutputs { heatmap: h.clone(), log_depth: d.clone() };
                let mut t = DetectionHead::losses(&self.head, view, targets, true)?;
                t.terms.extend(ViewTransform::losses(&self.view, view, input, targets)?.terms);
                t.terms.extend(self.image_losses_with(features, Some(&persp), input, targets)?.terms);
                t
            }
            _ => standard_detection_losses(self, features, view, input, targets)?,
        };
        terms.terms.extend(self.denoising_losses_of(features, view, input, targets)?.terms);
        Ok(terms)
    }
    fn image_losses(&self, features: &ImageFeatures, input: &DetectorInput, targets: &[BoxTargets]) -> bevcon_core::Result<LossTerms> {
        Ok(self.image_losses_with(features, None, input, targets)?)
    }
}
