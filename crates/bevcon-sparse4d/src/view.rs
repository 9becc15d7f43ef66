//! The Sparse4D "view transform": the instance bank (learned anchors and instance features),
//! the anchor encoder and the decoder, from image features to sparse instances per decoder
//! layer; and BEVCon's box probes (one query per ground-truth box, anchored at it).

use bevcon_core::error::Result as CoreResult;
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::{ImageFeatures, SceneRepr, SparseInstances, ViewInput, ViewOutput, ViewTransform};
use bevcon_kernels::profile::timed;
use bevcon_layers::deform_agg::AggregationMaps;
use bevcon_layers::sampling::coord_dtype;
use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use crate::aggregation::DepthReweight;
use crate::anchor::{anchors_of_targets, pad_anchors, AnchorEncoder};
use crate::config::{Sparse4dConfig, ANCHOR_SIZE};
use crate::decoder::{DecoderLayer, Frames, ProbeState};
use crate::aggregation::PrevFrame;
use bevcon_core::rig::RigTensors;
use bevcon_core::view::History;
use crate::error::{check_dims, config_err, Result};
use crate::image_queries::ImageQueries;

/// Name in [`ViewOutput::aux`] of the learned queries' initial anchors `[B, A, 11]` when
/// image-guided queries replaced some of them (the denoising queries read the same input).
pub const AUX_INITIAL_ANCHOR: &str = "s4d.initial_anchor";
/// Name in [`ViewOutput::aux`] of the learned queries' initial features `[B, A, C]` (see
/// [`AUX_INITIAL_ANCHOR`]).
pub const AUX_INITIAL_FEATURE: &str = "s4d.initial_feature";

/// Anchors, instance features and decoder. Names under `head.`: `instance_bank.anchor`
/// `[A, 11]`, `instance_bank.instance_feature` `[A, C]` (zeros), `anchor_encoder.*`,
/// `layers.{7 i + k}.*` (but the classification branches), `depth_module.*`.
#[derive(Debug, Clone)]
pub struct Sparse4dView {
    cfg: Sparse4dConfig,
    anchor: Tensor,
    instance_feature: Tensor,
    encoder: AnchorEncoder,
    layers: Vec<DecoderLayer>,
    depth: Option<DepthReweight>,
}

impl Sparse4dView {
    /// Builds it from `vb` = the `head` node. The anchors start at zero: the model's
    /// `init_anchors` sets them (from the k-means file or the fallback grid).
    ///
    /// Mixed precision: the anchors variable is geometry (metres) and stays f32 in a bf16 / f16
    /// model (`bevcon_layers::sampling::coord_dtype` of the builder's dtype; bf16 would hold a
    /// centre near 50 m to 0.25 m), so are the anchors the decoder refines, the keypoints and
    /// their projections; the instance features and every layer run in the builder's dtype.
    pub fn new(cfg: &Sparse4dConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let c = cfg.embed_dims;
        let bank = vb.pp("instance_bank");
        Ok(Self {
            cfg: cfg.clone(),
            anchor: bank.get_with_hints_dtype((cfg.num_anchor, ANCHOR_SIZE), "anchor", Init::Const(0.0), coord_dtype(vb.dtype()))?,
            instance_feature: bank.get_with_hints((cfg.num_anchor, c), "instance_feature", Init::Const(0.0))?,
            encoder: AnchorEncoder::new(c, vb.pp("anchor_encoder"))?,
            layers: (0..cfg.num_decoder).map(|i| DecoderLayer::new(cfg, i, vb.pp("layers"))).collect::<Result<_>>()?,
            depth: if cfg.depth_module.enabled { Some(DepthReweight::new(&cfg.depth_module, c, vb.pp("depth_module"))?) } else { None },
        })
    }

    /// The depth re-weighting module, when enabled.
    pub fn depth_module(&self) -> Option<&DepthReweight> {
        self.depth.as_ref()
    }

    /// The anchor encoder.
    pub fn anchor_encoder(&self) -> &AnchorEncoder {
        &self.encoder
    }

    /// The anchors variable `[A, 11]`.
    pub fn anchor_var(&self) -> &Tensor {
        &self.anchor
    }

    /// Runs the decoder (see [`ViewTransform::forward`]) without image-guided queries.
    pub fn run(&self, input: &ViewInput<'_>) -> Result<ViewOutput> {
        self.run_with(input, None)
    }

    /// Runs the decoder with optional image-guided queries `image` (see
    /// [`crate::image_queries`]; anchors `[B, K, 11]`, `K <= A`): they replace the last `K` of
    /// the `A` initial anchors (and their instance features by zeros) where a sample has a peak
    /// ([`Sparse4dView::initial_queries`]); the initial queries are then kept in the output's
    /// `aux` ([`AUX_INITIAL_ANCHOR`], [`AUX_INITIAL_FEATURE`]). Shapes as
    /// [`ViewTransform::forward`].
    pub fn run_with(&self, input: &ViewInput<'_>, image: Option<&ImageQueries>) -> Result<ViewOutput> {
        let (b, n) = input.features.check()?;
        let (rb, rn) = input.rig.check()?;
        if (b, n) != (rb, rn) {
            return Err(config_err("num_cams", format!("features of B {b}, N {n} but a rig of B {rb}, N {rn}")));
        }
        if n != self.cfg.num_cams {
            return Err(config_err("num_cams", format!("{n} cameras in the batch, the config says {}", self.cfg.num_cams)));
        }
        if input.features.levels.len() != self.cfg.num_levels() {
            return Err(config_err("img_neck.num_outs", format!("{} feature levels, the aggregation samples {}", input.features.levels.len(), self.cfg.num_levels())));
        }
        if let Some([h, w]) = self.cfg.input_hw {
            if input.rig.image_hw != (h, w) {
                return Err(config_err("input_hw", format!("[{h}, {w}] but the batch's network input is {:?}", input.rig.image_hw)));
            }
        }
        let c = self.cfg.embed_dims;
        let a = self.cfg.num_anchor;
        let maps = timed("sparse4d.maps", || AggregationMaps::new(&input.features.levels))?;
        let prev = match input.history {
            Some(h) if self.cfg.num_frames > 1 => prev_frames(h, input.rig)?,
            _ => Vec::new(),
        };
        let frames = Frames { maps: &maps, rig: input.rig, prev: &prev, encoder: &self.encoder };
        let (mut feature, mut anchor) = self.initial_queries(b, image)?;
        check_dims(&feature, "initial instance features", &[b, a, c])?;
        let mut aux = Vec::new();
        if image.is_some() {
            aux.push((AUX_INITIAL_ANCHOR.to_string(), anchor.clone()));
            aux.push((AUX_INITIAL_FEATURE.to_string(), feature.clone()));
        }
        let mut embed = self.encoder.forward(&anchor)?;
        let mut probes = match input.probes {
            Some(p) => Some(self.probe_state(p, &anchor)?),
            None => None,
        };
        let mut features = Vec::with_capacity(self.layers.len());
        let mut anchors = Vec::with_capacity(self.layers.len());
        let mut probe_features: Vec<Vec<Tensor>> = Vec::new();
        for (i, layer) in self.layers.iter().enumerate() {
            if let Some((state, counts)) = probes.as_mut() {
                let out = timed("sparse4d.probes", || layer.forward_probes(state, &feature, &embed, &frames, self.depth.as_ref()))?;
                probe_features.push(counts.iter().enumerate().map(|(s, &m)| Ok(out.narrow(0, s, 1)?.narrow(1, 0, m)?.squeeze(0)?)).collect::<Result<_>>()?);
                state.feature = out;
            }
            let (x, refined) = timed("sparse4d.layer", || layer.forward(&feature, &anchor, &embed, &frames, self.depth.as_ref(), input.train))?;
            feature = x;
            anchor = refined;
            if i + 1 < self.layers.len() {
                embed = self.encoder.forward(&anchor)?;
            }
            features.push(feature.clone());
            anchors.push(anchor.clone());
        }
        Ok(ViewOutput { repr: SceneRepr::Sparse(SparseInstances { features, anchors }), probe_features: probes.map(|_| probe_features), aux })
    }

    /// The learned queries' input to the first layer: the instance features (detached unless
    /// `instance_feature_grad`) `[B, A, C]` and the anchors variable `[B, A, 11]`, broadcast
    /// over the batch. With image-guided queries `image` (anchors `[B, K, 11]`, `K <= A`, and
    /// per sample a count `n_s <= K`): slot `A - K + j` of sample `s` holds `image.anchor[s, j]`
    /// and a zero feature for `j < n_s` (no gradient reaches the anchors variable's row there),
    /// the learned row otherwise.
    pub fn initial_queries(&self, b: usize, image: Option<&ImageQueries>) -> Result<(Tensor, Tensor)> {
        let (a, c) = (self.cfg.num_anchor, self.cfg.embed_dims);
        let anchor = self.anchor.unsqueeze(0)?.broadcast_as((b, a, ANCHOR_SIZE))?.contiguous()?;
        let init = if self.cfg.instance_feature_grad { self.instance_feature.clone() } else { self.instance_feature.detach() };
        let feature = init.unsqueeze(0)?.broadcast_as((b, a, c))?.contiguous()?;
        let Some(q) = image else { return Ok((feature, anchor)) };
        let k = q.anchor.dim(1)?;
        check_dims(&q.anchor, "image query anchors", &[b, k, ANCHOR_SIZE])?;
        if k == 0 || k > a {
            return Err(config_err("image_queries.num", format!("{k} image queries for {a} anchors")));
        }
        if q.counts.len() != b || q.counts.iter().any(|&n| n > k) {
            return Err(config_err("image_queries", format!("counts {:?} for a batch of {b} with {k} queries", q.counts)));
        }
        let mask: Vec<u8> = q.counts.iter().flat_map(|&n| (0..k).map(move |j| u8::from(j < n))).collect();
        let mask = Tensor::from_vec(mask, (b, k, 1), anchor.device())?;
        let (ta, tf) = (anchor.narrow(1, a - k, k)?, feature.narrow(1, a - k, k)?);
        let qa = q.anchor.to_dtype(anchor.dtype())?.to_device(anchor.device())?;
        let new_a = mask.broadcast_as((b, k, ANCHOR_SIZE))?.contiguous()?.where_cond(&qa, &ta)?;
        let new_f = mask.broadcast_as((b, k, c))?.contiguous()?.where_cond(&tf.zeros_like()?, &tf)?;
        if k == a {
            return Ok((new_f, new_a));
        }
        let anchor = Tensor::cat(&[&anchor.narrow(1, 0, a - k)?, &new_a], 1)?;
        let feature = Tensor::cat(&[&feature.narrow(1, 0, a - k)?, &new_f], 1)?;
        Ok((feature, anchor))
    }

    /// The denoising queries' pass (training only; see [`crate::denoising`]): queries of
    /// initial anchors `anchor` `[B, Q, 11]` and zero initial features (as the probes', and as
    /// the default instance bank's) through every decoder layer with
    /// [`DecoderLayer::forward_denoising`], reading the learned queries' input to each layer
    /// (layer 0: the instance features and the anchors variable, or the initial queries the
    /// view kept in `view.aux` when image-guided queries replaced some; layer `i`: layer
    /// `i - 1`'s output in the sparse instances of `view`, its embedding recomputed), sampling
    /// the current frame's `features` (levels `[B, N, C, H_l, W_l]`, single frame) through
    /// `rig`. The refined
    /// anchor and the new feature of a layer feed the next. Returns per layer the queries'
    /// features `[B, Q, C]` and refined anchors `[B, Q, 11]`.
    pub fn denoise(&self, view: &ViewOutput, anchor: &Tensor, features: &ImageFeatures, rig: &RigTensors) -> Result<SparseInstances> {
        let learned = sparse(view)?;
        let (b, q, _) = anchor.dims3()?;
        check_dims(anchor, "denoising anchors", &[b, q, ANCHOR_SIZE])?;
        let (c, a, nl) = (self.cfg.embed_dims, self.cfg.num_anchor, self.layers.len());
        if learned.features.len() != nl || learned.anchors.len() != nl {
            return Err(config_err("num_decoder", format!("{} / {} learned layer outputs for {nl} decoder layers", learned.features.len(), learned.anchors.len())));
        }
        for (f, an) in learned.features.iter().zip(&learned.anchors) {
            check_dims(f, "learned features", &[b, a, c])?;
            check_dims(an, "learned anchors", &[b, a, ANCHOR_SIZE])?;
        }
        if self.cfg.num_frames > 1 {
            return Err(config_err("denoising.enabled", "denoising queries are single-frame: they need num_frames 1"));
        }
        let maps = AggregationMaps::new(&features.levels)?;
        let frames = Frames { maps: &maps, rig, prev: &[], encoder: &self.encoder };
        let (init_f, init_a) = match (view.aux(AUX_INITIAL_FEATURE), view.aux(AUX_INITIAL_ANCHOR)) {
            (Some(f), Some(an)) => (f.clone(), an.clone()),
            _ => self.initial_queries(b, None)?,
        };
        check_dims(&init_f, "initial instance features", &[b, a, c])?;
        check_dims(&init_a, "initial anchors", &[b, a, ANCHOR_SIZE])?;
        let mut state = ProbeState { feature: Tensor::zeros((b, q, c), self.instance_feature.dtype(), anchor.device())?, embed: self.encoder.forward(anchor)?, anchor: anchor.clone() };
        let mut out = SparseInstances { features: Vec::with_capacity(nl), anchors: Vec::with_capacity(nl) };
        for (i, layer) in self.layers.iter().enumerate() {
            let (lf, la) = if i == 0 { (&init_f, &init_a) } else { (&learned.features[i - 1], &learned.anchors[i - 1]) };
            let le = self.encoder.forward(la)?;
            let (x, refined) = layer.forward_denoising(&state, lf, &le, &frames, self.depth.as_ref())?;
            out.features.push(x.clone());
            out.anchors.push(refined.clone());
            if i + 1 < nl {
                state = ProbeState { feature: x, embed: self.encoder.forward(&refined)?, anchor: refined };
            }
        }
        Ok(out)
    }

    /// The probes' initial state: anchors of every sample's boxes padded to the most boxes of a
    /// sample (padding anchors at the origin with unit size), zero features (as the instance
    /// bank's), their embedding; and the count of each sample.
    fn probe_state(&self, probes: &[BoxTargets], like: &Tensor) -> Result<(ProbeState, Vec<usize>)> {
        let b = like.dim(0)?;
        if probes.len() != b {
            return Err(config_err("probes", format!("{} probe sets for a batch of {b}", probes.len())));
        }
        let counts: Vec<usize> = probes.iter().map(|p| p.len()).collect();
        let m = counts.iter().copied().max().unwrap_or(0).max(1);
        let mut rows = Vec::with_capacity(b);
        for p in probes {
            rows.push(pad_anchors(&anchors_of_targets(p, like)?, m)?);
        }
        let anchor = Tensor::cat(&rows, 0)?;
        check_dims(&anchor, "probe anchors", &[b, m, ANCHOR_SIZE])?;
        let embed = self.encoder.forward(&anchor)?;
        let feature = Tensor::zeros((b, m, self.cfg.embed_dims), self.instance_feature.dtype(), like.device())?;
        Ok((ProbeState { feature, anchor, embed }, counts))
    }
}

impl ViewTransform for Sparse4dView {
    /// Shapes: features `num_levels` levels `[B, N, C, H_l, W_l]`; output: per decoder layer
    /// `[B, A, C]` features and `[B, A, 11]` refined anchors; with probes, their features per
    /// layer and sample `[n_s, C]`. Without image-guided queries: the detector's
    /// `lift_features` adds them (`Sparse4d::lift_with_image_queries`).
    fn forward(&self, input: &ViewInput<'_>) -> CoreResult<ViewOutput> {
        Ok(self.run(input)?)
    }
    fn channels(&self) -> usize {
        self.cfg.embed_dims
    }
    fn num_layers(&self) -> usize {
        self.cfg.num_decoder
    }
    fn answers_probes(&self) -> bool {
        true
    }
}

/// Names of a previous frame's tensors in the model's [`History`] (frame `t`, 0 = oldest):
/// `s4d.{t}.level{l}` image features `[B, N, C, H_l, W_l]`, `s4d.{t}.bev_to_img` `[B, N, 4, 4]`
/// (current BEV frame -> that frame's images), `s4d.{t}.cur_to_prev` `[B, 4, 4]`, `s4d.{t}.dt`
/// `[B]` seconds.
pub fn history_key(t: usize, what: &str) -> String {
    format!("s4d.{t}.{what}")
}

/// The previous frames carried in a history (see [`history_key`]), oldest first.
pub fn prev_frames(h: &History, rig: &RigTensors) -> Result<Vec<PrevFrame>> {
    let mut out = Vec::new();
    let mut t = 0;
    while let Some(b2i) = h.get(&history_key(t, "bev_to_img")) {
        let mut levels = Vec::new();
        while let Some(l) = h.get(&history_key(t, &format!("level{}", levels.len()))) {
            levels.push(l.clone());
        }
        let need = |what: &str| h.get(&history_key(t, what)).cloned().ok_or_else(|| config_err("num_frames", format!("the history's frame {t} has no `{what}`")));
        let frame_rig = RigTensors { bev_to_img: b2i.clone(), ..rig.clone() };
        out.push(PrevFrame { maps: AggregationMaps::new(&levels)?, rig: frame_rig, cur_to_prev: need("cur_to_prev")?, dt: need("dt")? });
        t += 1;
    }
    Ok(out)
}

/// The sparse instances of a view output.
pub fn sparse(view: &ViewOutput) -> Result<&SparseInstances> {
    match &view.repr {
        SceneRepr::Sparse(s) if !s.features.is_empty() && s.features.len() == s.anchors.len() => Ok(s),
        _ => Err(config_err("view", "Sparse4D's head needs sparse instances with at least one decoder layer")),
    }
}
