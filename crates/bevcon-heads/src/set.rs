//! Set prediction (DETR-style heads: BEVFormer's, Sparse4D's): per-layer Hungarian matching of
//! the queries to the ground truth, the matched focal + L1 losses, and NMS-free top-k decoding.
//! Everything host-side runs on detached values; the losses keep the graph of the outputs.

use bevcon_core::detector::Detection;
use bevcon_core::targets::BoxTargets;
use bevcon_kernels::profile::timed;
use bevcon_layers::losses::{l1_loss, one_hot, sigmoid_focal_loss, FocalConfig, Reduction};
use bevcon_layers::ops::widen;
use candle_core::Tensor;

use crate::assign::HungarianAssigner;
use crate::box_code::{decode_box, encode_box, target_rows, CODE_SIZE};
use crate::decode::{Admit, Caps, DecodeConfig};
use crate::error::{check_dims, config_err, Result};

/// The matched losses' settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SetLossConfig {
    /// Weight of the sigmoid focal classification loss.
    pub cls_weight: f64,
    /// Weight of the L1 box loss.
    pub bbox_weight: f64,
    /// Focal alpha.
    pub focal_alpha: f64,
    /// Focal gamma.
    pub focal_gamma: f64,
    /// Per-value weights of the box code (10).
    pub code_weights: Vec<f64>,
    /// Per-class replacements of `code_weights` (class index, 10 weights): Sparse4D's
    /// `cls_wise_reg_weights` (traffic cones: no yaw). Default none.
    pub class_code_weights: Vec<(u32, Vec<f64>)>,
    /// The L1 term only on matched queries whose best class score (sigmoid) exceeds this
    /// (Sparse4D's `cls_threshold_to_reg`, 0.05); the normaliser stays the number of boxes.
    /// Default none (every matched query).
    pub reg_score_threshold: Option<f64>,
    /// Matching cost: `false` = the L1 over the first 8 code values, unweighted (BEVFormer's
    /// `HungarianAssigner3D`); `true` = the L1 over all 10 weighted by each target's loss
    /// weights (Sparse4D's `SparseBox3DTarget`). Default false.
    pub weighted_match: bool,
}

impl SetLossConfig {
    /// BEVFormer's settings: no class-wise weights, no score threshold, unweighted matching.
    pub fn detr(cls_weight: f64, bbox_weight: f64, focal_alpha: f64, focal_gamma: f64, code_weights: Vec<f64>) -> Self {
        Self { cls_weight, bbox_weight, focal_alpha, focal_gamma, code_weights, class_code_weights: Vec::new(), reg_score_threshold: None, weighted_match: false }
    }

    /// The code weights of a target of class `label` whose velocity is (not) known.
    pub fn target_weights(&self, label: u32, velocity_valid: bool) -> [f32; CODE_SIZE] {
        let base = self.class_code_weights.iter().find(|(c, _)| *c == label).map(|(_, w)| w).unwrap_or(&self.code_weights);
        std::array::from_fn(|k| if k < 8 || velocity_valid { base[k] as f32 } else { 0.0 })
    }
}

/// One sample's ground truth as set targets: encoded boxes, labels, velocity flags.
#[derive(Debug, Clone, PartialEq)]
pub struct SetTargets {
    /// [`encode_box`] of every box.
    pub codes: Vec<[f32; CODE_SIZE]>,
    /// Class labels.
    pub labels: Vec<u32>,
    /// Whether each box's velocity is known (its velocity code weights are 0 otherwise).
    pub velocity_valid: Vec<bool>,
}

impl SetTargets {
    /// The set targets of a batch; labels must be `< num_classes`.
    pub fn of_batch(targets: &[BoxTargets], num_classes: usize) -> Result<Vec<SetTargets>> {
        let mut gts = Vec::with_capacity(targets.len());
        for t in targets {
            t.check()?;
            let codes: Vec<_> = target_rows(t)?.iter().map(encode_box).collect();
            if let Some(&l) = t.labels.iter().find(|&&l| l as usize >= num_classes) {
                return Err(config_err("targets.labels", format!("label {l} >= num_classes {num_classes}")));
            }
            gts.push(SetTargets { codes, labels: t.labels.clone(), velocity_valid: t.velocity_valid.clone() });
        }
        Ok(gts)
    }
}

/// The matched losses of one decoder layer: `cls` `[B, Q, C]` logits and `code` `[B, Q, 10]`
/// against `gts` (one per sample), queries matched by `assigner` (unmatched queries: the
/// background class, code weight 0). Returns `(cls_weight * focal / avg, bbox_weight * L1 /
/// avg)`, `avg` = the number of ground-truth boxes of the batch (at least 1). In f32 whatever the
/// predictions' dtype (half-precision predictions are cast at the top; the targets are built
/// in f32).
pub fn set_losses(cls: &Tensor, code: &Tensor, gts: &[SetTargets], assigner: &HungarianAssigner, cfg: &SetLossConfig) -> Result<(Tensor, Tensor)> {
    let (cls, code) = (&widen(cls)?, &widen(code)?);
    let b = gts.len();
    let (q, ncls) = (cls.dim(1)?, cls.dim(2)?);
    check_dims(cls, "set_losses cls", &[b, q, ncls])?;
    check_dims(code, "set_losses boxes", &[b, q, CODE_SIZE])?;
    if cfg.code_weights.len() != CODE_SIZE {
        return Err(config_err("code_weights", format!("{} values, want {CODE_SIZE}", cfg.code_weights.len())));
    }
    if let Some((c, w)) = cfg.class_code_weights.iter().find(|(_, w)| w.len() != CODE_SIZE) {
        return Err(config_err("class_code_weights", format!("class {c}: {} values, want {CODE_SIZE}", w.len())));
    }
    let num_pos: usize = gts.iter().map(|g| g.labels.len()).sum();
    let avg = (num_pos as f64).max(1.0);
    let focal = FocalConfig { alpha: cfg.focal_alpha, gamma: cfg.focal_gamma, reduction: Reduction::Mean, loss_weight: cfg.cls_weight };
    let cls_h: Vec<f32> = cls.detach().flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1()?;
    let code_h: Vec<f32> = code.detach().flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1()?;
    let mut labels = vec![ncls as u32; b * q];
    let mut tgt = vec![0f32; b * q * CODE_SIZE];
    let mut wts = vec![0f32; b * q * CODE_SIZE];
    for (s, g) in gts.iter().enumerate() {
        let gw: Vec<[f32; CODE_SIZE]> = g.labels.iter().zip(&g.velocity_valid).map(|(&l, &v)| cfg.target_weights(l, v)).collect();
        let (cls_s, code_s) = (&cls_h[s * q * ncls..(s + 1) * q * ncls], &code_h[s * q * CODE_SIZE..(s + 1) * q * CODE_SIZE]);
        let pairs = timed("loss.match", || {
            if cfg.weighted_match {
                assigner.assign_weighted(cls_s, ncls, code_s, &g.labels, &g.codes, &gw)
            } else {
                assigner.assign(cls_s, ncls, code_s, &g.labels, &g.codes)
            }
        })?;
        for (qi, j) in pairs {
            let row = s * q + qi;
            labels[row] = g.labels[j];
            let reg = cfg.reg_score_threshold.is_none_or(|th| {
                let best = cls_s[qi * ncls..(qi + 1) * ncls].iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
                1.0 / (1.0 + (-(best as f64)).exp()) > th
            });
            for k in 0..CODE_SIZE {
                tgt[row * CODE_SIZE + k] = g.codes[j][k];
                wts[row * CODE_SIZE + k] = if reg { gw[j][k] } else { 0.0 };
            }
        }
    }
    let dev = cls.device();
    let dt = cls.dtype();
    let onehot = one_hot(&labels, ncls, dt, dev)?;
    let loss_cls = sigmoid_focal_loss(&cls.reshape((b * q, ncls))?, &onehot, None, &focal, Some(avg))?;
    let tgt = Tensor::from_vec(tgt, (b * q, CODE_SIZE), dev)?.to_dtype(dt)?;
    let wts = Tensor::from_vec(wts, (b * q, CODE_SIZE), dev)?.to_dtype(dt)?;
    let loss_bbox = (l1_loss(&code.reshape((b * q, CODE_SIZE))?, &tgt, Some(&wts), Reduction::Mean, Some(avg))? * cfg.bbox_weight)?;
    Ok((loss_cls, loss_bbox))
}

/// NMS-free top-k decoding of one layer: `cls` `[B, Q, C]` logits, `code` `[B, Q, 10]`; per
/// sample the (query, class) scores best first, at most `max_per_class` boxes of a class and
/// `max_num` in all (both counted before the score threshold, as the references' top-k),
/// sigmoid score at least `score_threshold`, centre inside `post_center_range`.
pub fn set_decode(cls: &Tensor, code: &Tensor, dc: &DecodeConfig) -> Result<Vec<Vec<Detection>>> {
    let (b, q, ncls) = cls.dims3()?;
    check_dims(code, "set_decode boxes", &[b, q, CODE_SIZE])?;
    let cls_h: Vec<f32> = cls.detach().flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1()?;
    let code_h: Vec<f32> = code.detach().flatten_all()?.to_dtype(candle_core::DType::F32)?.to_vec1()?;
    let mut all = Vec::with_capacity(b);
    for s in 0..b {
        let logits = &cls_h[s * q * ncls..(s + 1) * q * ncls];
        let mut idx: Vec<usize> = (0..q * ncls).collect();
        idx.sort_by(|&i, &j| logits[j].partial_cmp(&logits[i]).unwrap_or(std::cmp::Ordering::Equal));
        let mut dets = Vec::new();
        let mut caps = Caps::new(dc, ncls);
        for &i in &idx {
            match caps.admit(i % ncls) {
                Admit::Stop => break,
                Admit::Skip => continue,
                Admit::Take => {}
            }
            let score = 1.0 / (1.0 + (-logits[i]).exp());
            if dc.score_threshold.is_some_and(|th| (score as f64) < th) {
                continue;
            }
            let qi = i / ncls;
            let mut c = [0f32; CODE_SIZE];
            c.copy_from_slice(&code_h[(s * q + qi) * CODE_SIZE..(s * q + qi + 1) * CODE_SIZE]);
            let bx = decode_box(&c);
            if dc.in_range(&bx) {
                dets.push(Detection { bev_box: bx, label: (i % ncls) as u32, score });
            }
        }
        all.push(dets);
    }
    Ok(all)
}
