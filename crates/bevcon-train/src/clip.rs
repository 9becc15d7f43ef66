//! Global-norm gradient clipping over a candle [`GradStore`].
//!
//! `torch.nn.utils.clip_grad_norm_(params, max_norm, norm_type=2)` semantics: the total norm is
//! the L2 norm of all the parameters' gradients taken together (parameters without a gradient
//! are skipped); when `max_norm / (total + 1e-6) < 1` every gradient is multiplied by that
//! coefficient. The pre-clip total norm is returned. The sum of squares is accumulated in f64,
//! in the order the variables are given (deterministic).

use crate::error::{Result, TrainError};
use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};

/// Added to the norm in the clipping coefficient, as PyTorch does.
pub const CLIP_EPS: f64 = 1e-6;

/// Gradient clipping settings (the config of [`clip_grad_norm`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GradClipConfig {
    /// Maximum global L2 norm. Default `35.0` (BEVFormer, Sparse4D).
    pub max_norm: f64,
}

impl Default for GradClipConfig {
    fn default() -> Self {
        Self { max_norm: 35.0 }
    }
}

impl GradClipConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        if !(self.max_norm.is_finite() && self.max_norm > 0.0) {
            return Err(TrainError::config("grad_clip.max_norm", "must be finite and > 0"));
        }
        Ok(())
    }
}

/// The global L2 norm of the gradients of `vars` (those present in `grads`).
pub fn grad_norm<'a>(grads: &GradStore, vars: impl IntoIterator<Item = &'a Var>) -> Result<f64> {
    // One sum of squares per gradient on its device, one transfer, summed in order on the host.
    let mut sums = Vec::new();
    for var in vars {
        if let Some(g) = grads.get(var.as_tensor()) {
            sums.push(g.to_dtype(DType::F64)?.sqr()?.sum_all()?);
        }
    }
    if sums.is_empty() {
        return Ok(0.0);
    }
    let sq: f64 = Tensor::stack(&sums, 0)?.to_vec1::<f64>()?.iter().sum();
    Ok(sq.sqrt())
}

/// Clips the gradients of `vars` in `grads` to a global L2 norm of `max_norm` and returns the
/// norm before clipping. A non-finite norm is returned without touching the gradients (the
/// trainer turns it into an error).
pub fn clip_grad_norm<'a>(grads: &mut GradStore, vars: impl IntoIterator<Item = &'a Var> + Clone, max_norm: f64) -> Result<f64> {
    let total = grad_norm(grads, vars.clone())?;
    if !total.is_finite() {
        return Ok(total);
    }
    let coef = max_norm / (total + CLIP_EPS);
    if coef < 1.0 {
        for var in vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                let scaled = (g * coef)?;
                grads.insert(var.as_tensor(), scaled);
            }
        }
    }
    Ok(total)
}
