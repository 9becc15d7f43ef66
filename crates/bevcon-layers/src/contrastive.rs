//! The BEVCon contrastive loss (paper Eq. 1) and its InfoNCE variant.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{config_err, shape_err, Result};

/// Which formula.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ContrastForm {
    /// Paper Eq. 1: `l_i = -log(exp(s_ii) / sum_{j != i} exp(s_ij))` (positive NOT in the
    /// denominator), rows online, columns target. The default.
    #[default]
    Paper,
    /// InfoNCE / NT-Xent: positive in the denominator, averaged over both directions
    /// (online -> target and target -> online).
    Infonce,
}

/// Where negatives come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Negatives {
    /// Only instances of the same frame (block-diagonal mask). The default.
    #[default]
    Frame,
    /// Every other instance of the batch.
    Batch,
}

/// Contrastive-loss configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContrastiveConfig {
    /// Temperature tau. Default 0.2 (the paper's ResNet-50 value; 0.05 for ResNet-101).
    #[serde(default = "default_tau")]
    pub tau: f64,
    /// Formula. Default `paper`.
    #[serde(default)]
    pub form: ContrastForm,
    /// Negatives. Default `frame`.
    #[serde(default)]
    pub negatives: Negatives,
}

fn default_tau() -> f64 {
    0.2
}

impl Default for ContrastiveConfig {
    fn default() -> Self {
        Self { tau: 0.2, form: ContrastForm::Paper, negatives: Negatives::Frame }
    }
}

/// Row-wise L2 normalisation `x / max(||x||, eps)` (as `F.normalize`), (n, d) -> (n, d); in f32
/// for a half-precision `x` (it feeds the contrastive losses, which are f32: see
/// [`contrastive_loss_masked`]).
pub fn l2_normalize(x: &Tensor, eps: f64) -> Result<Tensor> {
    let x = &crate::ops::widen(x)?;
    let n = x.sqr()?.sum_keepdim(candle_core::D::Minus1)?.sqrt()?.clamp(eps, f64::INFINITY)?;
    Ok(x.broadcast_div(&n)?)
}

/// Stable log-sum-exp over dim 1 of an (n, m) tensor (the max shift is detached).
fn lse_rows(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(1)?.detach();
    Ok((x.broadcast_sub(&m)?.exp()?.sum_keepdim(1)?.log()? + m)?.squeeze(1)?)
}

/// The contrastive loss between online features `f` and target features `f_t`.
///
/// - `f`, `f_t`: (n, d), already L2-normalised (see [`l2_normalize`]); row i of both is the same
///   instance.
/// - `frame_ids`: n frame ids (rows of one frame need not be contiguous).
///
/// Returns a scalar: the mean of `l_i` over the rows that have at least one negative (with
/// `frame` negatives: rows of frames with >= 2 instances). With no such row it returns a zero
/// that still belongs to the graph of `f` (never NaN).
pub fn contrastive_loss(f: &Tensor, f_t: &Tensor, frame_ids: &[u32], cfg: &ContrastiveConfig) -> Result<Tensor> {
    contrastive_loss_masked(f, f_t, frame_ids, None, cfg)
}

/// Pairs of rows that are not negatives of each other although the negatives rule would make
/// them so: false negatives such as the same object seen by two cameras, or two objects so close
/// that their pooled features are nearly the same samples. Symmetric by construction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NotNegatives {
    n: usize,
    mask: Vec<bool>,
}

impl NotNegatives {
    /// No exclusion among `n` rows.
    pub fn none(n: usize) -> Self {
        Self { n, mask: vec![false; n * n] }
    }
    /// Rows sharing a group id are never negatives of each other (e.g. the object id of a
    /// (camera, object) instance).
    pub fn same_group<T: PartialEq>(groups: &[T]) -> Self {
        let n = groups.len();
        let mut m = Self::none(n);
        for i in 0..n {
            for j in 0..n {
                if i != j && groups[i] == groups[j] {
                    m.mask[i * n + j] = true;
                }
            }
        }
        m
    }
    /// Excludes the pair (i, j) and (j, i).
    pub fn exclude(&mut self, i: usize, j: usize) {
        if i < self.n && j < self.n && i != j {
            self.mask[i * self.n + j] = true;
            self.mask[j * self.n + i] = true;
        }
    }
    /// Whether (i, j) is excluded.
    pub fn excluded(&self, i: usize, j: usize) -> bool {
        i < self.n && j < self.n && self.mask[i * self.n + j]
    }
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.n
    }
    /// Whether there is no row.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
    /// Number of excluded ordered pairs.
    pub fn count(&self) -> usize {
        self.mask.iter().filter(|&&m| m).count()
    }
}

/// [`contrastive_loss`] with false negatives removed: a row `j` with `not_negatives.excluded(i,
/// j)` is not in row `i`'s denominator. A row left without negatives contributes nothing, as in
/// [`contrastive_loss`]. `None` is [`contrastive_loss`] exactly. Half-precision features are
/// cast to f32 first; the loss is f32 (f64 for f64 features).
pub fn contrastive_loss_masked(f: &Tensor, f_t: &Tensor, frame_ids: &[u32], not_negatives: Option<&NotNegatives>, cfg: &ContrastiveConfig) -> Result<Tensor> {
    const OP: &str = "contrastive_loss";
    if f.rank() != 2 || f_t.dims() != f.dims() {
        return Err(shape_err(OP, "f / f_t", "(n, d) both", f_t.dims()));
    }
    let n = f.dim(0)?;
    if frame_ids.len() != n {
        return Err(shape_err(OP, "frame_ids", format!("{n} ids"), &[frame_ids.len()]));
    }
    if let Some(m) = not_negatives {
        if m.len() != n {
            return Err(shape_err(OP, "not_negatives", format!("{n} rows"), &[m.len()]));
        }
    }
    if cfg.tau.is_nan() || cfg.tau <= 0.0 {
        return Err(config_err("ContrastiveConfig", format!("tau must be > 0, got {}", cfg.tau)));
    }
    // In f32 for half-precision features: similarities / tau and the log-sum-exp lose too much
    // in f16 / bf16 (crate::losses' module doc).
    let (f, f_t) = (&crate::ops::widen(f)?, &crate::ops::widen(f_t)?);
    // A zero that keeps the graph: `x * 0.0` (an affine with mul 0) is pruned from candle's
    // backward walk, so multiply by a zero tensor instead.
    let zero = || -> Result<Tensor> {
        let z = Tensor::zeros((), f.dtype(), f.device())?;
        Ok((f.sum_all()? + f_t.sum_all()?)?.mul(&z)?)
    };
    if n < 2 {
        return zero();
    }
    // Negatives mask (j != i, same frame when asked) and the rows that have a negative.
    let mut neg = vec![0u8; n * n];
    let mut rows = Vec::new();
    for i in 0..n {
        let mut any = false;
        for j in 0..n {
            let excluded = not_negatives.is_some_and(|m| m.excluded(i, j));
            if j != i && !excluded && (cfg.negatives == Negatives::Batch || frame_ids[i] == frame_ids[j]) {
                neg[i * n + j] = 1;
                any = true;
            }
        }
        if any {
            rows.push(i as u32);
        }
    }
    if rows.is_empty() {
        return zero();
    }
    let dev = f.device();
    let s = (f.matmul(&f_t.t()?)? / cfg.tau)?; // (n, n)
    let negm = Tensor::from_vec(neg, (n, n), dev)?;
    let eye: Vec<u8> = (0..n * n).map(|k| u8::from(k / n == k % n)).collect();
    let eye = Tensor::from_vec(eye, (n, n), dev)?;
    let ninf = Tensor::full(f64::NEG_INFINITY, (n, n), dev)?.to_dtype(f.dtype())?;
    let diag = s.mul(&eye.to_dtype(f.dtype())?)?.sum(1)?; // s_ii
    let sel = Tensor::from_slice(&rows, rows.len(), dev)?;
    let dir = |s: &Tensor, diag: &Tensor| -> Result<Tensor> {
        let denom_mask = match cfg.form {
            ContrastForm::Paper => negm.clone(),
            ContrastForm::Infonce => negm.maximum(&eye)?,
        };
        let masked = denom_mask.where_cond(s, &ninf)?.index_select(&sel, 0)?;
        let l = (lse_rows(&masked)? - diag.index_select(&sel, 0)?)?;
        Ok(l.mean_all()?)
    };
    match cfg.form {
        ContrastForm::Paper => dir(&s, &diag),
        ContrastForm::Infonce => {
            // The negatives mask is symmetric, so the transposed direction uses it as is.
            let a = dir(&s, &diag)?;
            let b = dir(&s.t()?.contiguous()?, &diag)?;
            Ok(((a + b)? * 0.5)?)
        }
    }
}

