//! The projection head of both contrast modules: `Linear(C, hidden) -> ReLU -> Linear(hidden,
//! out)` (SimCLR style). L2 normalisation is applied by the caller (the contrast modules).

use candle_core::Tensor;
use candle_nn::{Linear, Module, VarBuilder};

use crate::error::{expect_dims, CoreError, Result};

/// Sizes of a projection head.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProjectionConfig {
    /// Input width C.
    pub in_dim: usize,
    /// Hidden width.
    pub hidden: usize,
    /// Output width.
    pub out_dim: usize,
}

/// `Linear -> ReLU -> Linear`. Variable names under its `VarBuilder`: `fc1.weight`
/// `(hidden, C)`, `fc1.bias`, `fc2.weight` `(out, hidden)`, `fc2.bias`.
#[derive(Debug, Clone)]
pub struct ProjectionHead {
    fc1: Linear,
    fc2: Linear,
    cfg: ProjectionConfig,
}

impl ProjectionHead {
    /// Builds the head (candle's default Linear initialisation).
    pub fn new(cfg: ProjectionConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.in_dim == 0 || cfg.hidden == 0 || cfg.out_dim == 0 {
            return Err(CoreError::Config { key: "proj".into(), message: format!("projection sizes must be >= 1, got {cfg:?}") });
        }
        let fc1 = candle_nn::linear(cfg.in_dim, cfg.hidden, vb.pp("fc1"))?;
        let fc2 = candle_nn::linear(cfg.hidden, cfg.out_dim, vb.pp("fc2"))?;
        Ok(Self { fc1, fc2, cfg })
    }

    /// The sizes.
    pub fn config(&self) -> &ProjectionConfig {
        &self.cfg
    }

    /// `x`: `(M, C)` -> `(M, out)` (not normalised).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        expect_dims(x, "ProjectionHead input", &[usize::MAX, self.cfg.in_dim])?;
        let h = bevcon_layers::ops::relu(&self.fc1.forward(x)?)?;
        Ok(self.fc2.forward(&h)?)
    }
}

/// A scalar zero that belongs to the graph of every given tensor (so `backward` on a loss with
/// no contrastive pair still works and gives zero gradients, never NaN). Multiplies by a zero
/// tensor: candle prunes `x * 0.0` (an affine) from the backward walk.
pub(crate) fn graph_zero(ts: &[&Tensor]) -> Result<Tensor> {
    let first = ts.first().ok_or_else(|| CoreError::Contract("graph_zero of no tensor".into()))?;
    let z = Tensor::zeros((), first.dtype(), first.device())?;
    let mut acc = first.sum_all()?.mul(&z)?;
    for t in &ts[1..] {
        acc = (acc + t.sum_all()?.to_dtype(first.dtype())?.mul(&z)?)?;
    }
    Ok(acc)
}
