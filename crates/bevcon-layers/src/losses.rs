//! Detection losses with mmdet semantics: sigmoid focal loss, Gaussian focal loss (CenterNet),
//! L1 and smooth L1, with element weights and `reduction` / `avg_factor` as mmdet's
//! `weight_reduce_loss`.
//!
//! **In f32 for half-precision inputs.** Every loss here (and [`clip_sigmoid`], the heatmap
//! losses' input) casts its predictions, targets and weights to f32 at its top when they are
//! f16 / bf16 ([`crate::ops::widen`]; f32 and f64 are kept) and returns an f32 loss: logs, exps
//! and focal powers lose too much in half precision (bf16 rounds `1 - 1e-4` to 1, so a clipped
//! sigmoid's `log(1 - p)` becomes `log(1e-12)`). Gradients flow back through the casts into the
//! half-precision network.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{config_err, shape_err, Result};
use crate::ops::widen;

/// How an element-wise loss is reduced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Reduction {
    /// Keep the element-wise loss.
    None,
    /// Mean (or sum / avg_factor when an avg_factor is given). The default.
    #[default]
    Mean,
    /// Sum (an avg_factor is an error, as in mmdet).
    Sum,
}

/// mmdet's `weight_reduce_loss`: multiply by `weight` (broadcast), then reduce; with
/// `avg_factor` and `Mean`, `sum / (avg_factor + f32::EPSILON)`.
pub fn weight_reduce(loss: &Tensor, weight: Option<&Tensor>, reduction: Reduction, avg_factor: Option<f64>) -> Result<Tensor> {
    let loss = widen(loss)?;
    let loss = match weight {
        Some(w) => loss.broadcast_mul(&w.to_dtype(loss.dtype())?)?,
        None => loss,
    };
    match (reduction, avg_factor) {
        (Reduction::None, _) => Ok(loss),
        (Reduction::Mean, None) => Ok(loss.mean_all()?),
        (Reduction::Sum, None) => Ok(loss.sum_all()?),
        (Reduction::Mean, Some(a)) => Ok((loss.sum_all()? / (a + f32::EPSILON as f64))?),
        (Reduction::Sum, Some(_)) => Err(config_err("weight_reduce", "avg_factor can not be used with reduction=\"sum\"")),
    }
}

/// Focal-loss parameters (defaults: mmdet's `FocalLoss` / `GaussianFocalLoss`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FocalConfig {
    /// Balance factor. Default 0.25 for the sigmoid focal loss, 2.0 for the Gaussian focal loss
    /// (where it is the exponent on the prediction).
    pub alpha: f64,
    /// Focusing exponent. Default 2.0 (sigmoid focal), 4.0 (Gaussian focal).
    pub gamma: f64,
    /// Reduction. Default mean.
    #[serde(default)]
    pub reduction: Reduction,
    /// Multiplier of the reduced loss. Default 1.0.
    #[serde(default = "one")]
    pub loss_weight: f64,
}

fn one() -> f64 {
    1.0
}

impl FocalConfig {
    /// mmdet `FocalLoss` defaults: alpha 0.25, gamma 2, mean, weight 1.
    pub fn sigmoid_default() -> Self {
        Self { alpha: 0.25, gamma: 2.0, reduction: Reduction::Mean, loss_weight: 1.0 }
    }
    /// mmdet `GaussianFocalLoss` defaults: alpha 2, gamma 4, mean, weight 1.
    pub fn gaussian_default() -> Self {
        Self { alpha: 2.0, gamma: 4.0, reduction: Reduction::Mean, loss_weight: 1.0 }
    }
}

/// `x^p` for x >= 0 with a finite gradient at 0 for p >= 1 (integer powers are products).
fn pow_nonneg(x: &Tensor, p: f64) -> Result<Tensor> {
    if p == 0.0 {
        return Ok(x.ones_like()?);
    }
    if p.fract() == 0.0 && (1.0..=8.0).contains(&p) {
        let mut y = x.clone();
        for _ in 1..(p as usize) {
            y = y.mul(x)?;
        }
        return Ok(y);
    }
    Ok(x.clamp(1e-12, f64::INFINITY)?.powf(p)?)
}

/// Numerically stable `binary_cross_entropy_with_logits(x, t, reduction="none")`:
/// `max(x, 0) - x t + log(1 + exp(-|x|))`. Any shape.
pub fn bce_with_logits(x: &Tensor, t: &Tensor) -> Result<Tensor> {
    if x.dims() != t.dims() {
        return Err(shape_err("bce_with_logits", "target", format!("{:?}", x.dims()), t.dims()));
    }
    let x = &widen(x)?;
    let t = &t.to_dtype(x.dtype())?;
    let sp = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    Ok(((x.relu()? - x.mul(t)?)? + sp)?)
}

/// Sigmoid focal loss (mmdet `py_sigmoid_focal_loss`).
///
/// `pred`: logits (N, C); `target`: (N, C) in [0, 1] (one-hot rows, all-zero for background; see
/// [`one_hot`]); `weight`: broadcastable to (N, C) (e.g. (N, 1) per sample). Output: scalar (or
/// (N, C) with `Reduction::None`), times `cfg.loss_weight`.
pub fn sigmoid_focal_loss(pred: &Tensor, target: &Tensor, weight: Option<&Tensor>, cfg: &FocalConfig, avg_factor: Option<f64>) -> Result<Tensor> {
    if pred.rank() != 2 || target.dims() != pred.dims() {
        return Err(shape_err("sigmoid_focal_loss", "pred/target", "(N, C) both", pred.dims()));
    }
    let pred = &widen(pred)?;
    let target = &target.to_dtype(pred.dtype())?;
    let p = candle_nn::ops::sigmoid(pred)?;
    let one_m_t = target.affine(-1.0, 1.0)?;
    let pt = p.affine(-1.0, 1.0)?.mul(target)?.add(&p.mul(&one_m_t)?)?;
    let fw = target.affine(cfg.alpha, 0.0)?.add(&one_m_t.affine(1.0 - cfg.alpha, 0.0)?)?.mul(&pow_nonneg(&pt, cfg.gamma)?)?;
    let loss = bce_with_logits(pred, target)?.mul(&fw)?;
    Ok((weight_reduce(&loss, weight, cfg.reduction, avg_factor)? * cfg.loss_weight)?)
}

/// One-hot targets (N, num_classes) from labels in `0..=num_classes` (`num_classes` =
/// background, an all-zero row), in `dtype`.
pub fn one_hot(labels: &[u32], num_classes: usize, dtype: candle_core::DType, dev: &candle_core::Device) -> Result<Tensor> {
    let mut v = vec![0f32; labels.len() * num_classes];
    for (i, &l) in labels.iter().enumerate() {
        let l = l as usize;
        if l < num_classes {
            v[i * num_classes + l] = 1.0;
        } else if l > num_classes {
            return Err(config_err("one_hot", format!("label {l} > num_classes {num_classes}")));
        }
    }
    Ok(Tensor::from_vec(v, (labels.len(), num_classes), dev)?.to_dtype(dtype)?)
}

/// `clamp(sigmoid(x), eps, 1 - eps)` (CenterPoint's `clip_sigmoid`, eps 1e-4 there), in f32
/// for a half-precision `x` (the module doc).
pub fn clip_sigmoid(x: &Tensor, eps: f64) -> Result<Tensor> {
    Ok(candle_nn::ops::sigmoid(&widen(x)?)?.clamp(eps, 1.0 - eps)?)
}

/// Gaussian focal loss (mmdet `gaussian_focal_loss`, CenterNet):
/// `pos = -log(p + 1e-12) (1 - p)^alpha [t == 1]`, `neg = -log(1 - p + 1e-12) p^alpha (1 - t)^gamma`.
///
/// `pred`: probabilities in (0, 1) (any shape, e.g. [`clip_sigmoid`] of the heatmap logits);
/// `target`: Gaussian heatmap of the same shape; `weight` broadcastable. With `Mean` and
/// `avg_factor` = number of peaks this is CenterPoint's heatmap loss.
pub fn gaussian_focal_loss(pred: &Tensor, target: &Tensor, weight: Option<&Tensor>, cfg: &FocalConfig, avg_factor: Option<f64>) -> Result<Tensor> {
    if target.dims() != pred.dims() {
        return Err(shape_err("gaussian_focal_loss", "target", format!("{:?}", pred.dims()), target.dims()));
    }
    let pred = &widen(pred)?;
    let target = &target.to_dtype(pred.dtype())?;
    let eps = 1e-12;
    let pos_w = target.eq(1.0)?.to_dtype(pred.dtype())?;
    let neg_w = pow_nonneg(&target.affine(-1.0, 1.0)?.relu()?, cfg.gamma)?;
    let one_m_p = pred.affine(-1.0, 1.0)?;
    let pos = (pred + eps)?.log()?.neg()?.mul(&pow_nonneg(&one_m_p.relu()?, cfg.alpha)?)?.mul(&pos_w)?;
    let neg = (&one_m_p + eps)?.log()?.neg()?.mul(&pow_nonneg(&pred.relu()?, cfg.alpha)?)?.mul(&neg_w)?;
    Ok((weight_reduce(&(pos + neg)?, weight, cfg.reduction, avg_factor)? * cfg.loss_weight)?)
}

/// Weighted L1 loss `|pred - target| * weight`, reduced as mmdet.
pub fn l1_loss(pred: &Tensor, target: &Tensor, weight: Option<&Tensor>, reduction: Reduction, avg_factor: Option<f64>) -> Result<Tensor> {
    if target.dims() != pred.dims() {
        return Err(shape_err("l1_loss", "target", format!("{:?}", pred.dims()), target.dims()));
    }
    let pred = widen(pred)?;
    weight_reduce(&pred.sub(&target.to_dtype(pred.dtype())?)?.abs()?, weight, reduction, avg_factor)
}

/// Weighted smooth L1 (mmdet): `0.5 d^2 / beta` where `d < beta`, else `d - 0.5 beta`,
/// `d = |pred - target|`; `beta <= 0` gives L1.
pub fn smooth_l1_loss(pred: &Tensor, target: &Tensor, beta: f64, weight: Option<&Tensor>, reduction: Reduction, avg_factor: Option<f64>) -> Result<Tensor> {
    if target.dims() != pred.dims() {
        return Err(shape_err("smooth_l1_loss", "target", format!("{:?}", pred.dims()), target.dims()));
    }
    let pred = widen(pred)?;
    let d = pred.sub(&target.to_dtype(pred.dtype())?)?.abs()?;
    if beta <= 0.0 {
        return weight_reduce(&d, weight, reduction, avg_factor);
    }
    let small = d.detach().lt(beta)?;
    let l = small.where_cond(&(d.sqr()? * (0.5 / beta))?, &(&d - 0.5 * beta)?)?;
    weight_reduce(&l, weight, reduction, avg_factor)
}
