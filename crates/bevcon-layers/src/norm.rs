//! Normalisation layers: BatchNorm2d with PyTorch's running-statistics update, and a LayerNorm
//! module built on the composed [`crate::ops::layer_norm`].

use candle_core::{Tensor, Var};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::error::{check_rank, shape_err, Result};

/// BatchNorm2d configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchNormConfig {
    /// Epsilon added to the variance. Default 1e-5 (PyTorch).
    #[serde(default = "default_eps")]
    pub eps: f64,
    /// Running-statistics momentum (PyTorch convention: `new = (1 - m) old + m batch`).
    /// Default 0.1.
    #[serde(default = "default_momentum")]
    pub momentum: f64,
    /// Always normalise with the running statistics, also when training (mmdet `norm_eval`).
    /// Default false.
    #[serde(default)]
    pub norm_eval: bool,
    /// Whether weight and bias receive gradients. Default true. With `norm_eval: true,
    /// requires_grad: false` the layer is a frozen BatchNorm.
    #[serde(default = "default_true")]
    pub requires_grad: bool,
}

fn default_eps() -> f64 {
    1e-5
}
fn default_momentum() -> f64 {
    0.1
}
fn default_true() -> bool {
    true
}

impl Default for BatchNormConfig {
    fn default() -> Self {
        Self { eps: 1e-5, momentum: 0.1, norm_eval: false, requires_grad: true }
    }
}

impl BatchNormConfig {
    /// A frozen BatchNorm: running statistics, no gradient.
    pub fn frozen() -> Self {
        Self { norm_eval: true, requires_grad: false, ..Self::default() }
    }
}

/// BatchNorm2d with PyTorch semantics. Parameter names: `weight`, `bias`, buffers
/// `running_mean`, `running_var` (PyTorch's `num_batches_tracked` is not used).
///
/// The running statistics are [`Var`]s: built from a `VarBuilder::from_varmap`, they live in the
/// `VarMap` (so `VarMap::save` checkpoints them and an EMA twin can copy them like parameters);
/// training-mode forwards update them in place (`Var::set`). They never get gradients, so an
/// optimiser given all vars of the map leaves them alone.
#[derive(Debug, Clone)]
pub struct BatchNorm2d {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    cfg: BatchNormConfig,
    channels: usize,
}

impl BatchNorm2d {
    /// Builds a BatchNorm over `channels` channels from `vb` (weight 1, bias 0, mean 0, var 1 as
    /// initial values).
    pub fn new(channels: usize, cfg: BatchNormConfig, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        let rm = vb.get_with_hints(channels, "running_mean", Init::Const(0.0))?;
        let rv = vb.get_with_hints(channels, "running_var", Init::Const(1.0))?;
        Ok(Self { weight, bias, running_mean: Var::from_tensor(&rm)?, running_var: Var::from_tensor(&rv)?, cfg, channels })
    }

    /// Sets this layer frozen or not (running statistics and no gradient), as mmdet's
    /// `frozen_stages` does.
    pub fn set_frozen(&mut self, frozen: bool) {
        if frozen {
            self.cfg.norm_eval = true;
            self.cfg.requires_grad = false;
        }
    }

    /// The running mean buffer.
    pub fn running_mean(&self) -> &Var {
        &self.running_mean
    }
    /// The running variance buffer.
    pub fn running_var(&self) -> &Var {
        &self.running_var
    }

    /// `x`: (N, C, H, W) -> (N, C, H, W). With `train` (and not `norm_eval`), normalises with the
    /// batch statistics (biased variance) and updates the running statistics with the unbiased
    /// variance, exactly as PyTorch; otherwise uses the running statistics.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let d = check_rank("BatchNorm2d", "x", x, 4, "(N, C, H, W)")?;
        if d[1] != self.channels {
            return Err(shape_err("BatchNorm2d", "x", format!("(N, {}, H, W)", self.channels), d));
        }
        let c = self.channels;
        let (w, b) = if self.cfg.requires_grad { (self.weight.clone(), self.bias.clone()) } else { (self.weight.detach(), self.bias.detach()) };
        if train && !self.cfg.norm_eval {
            let n = d[0] * d[2] * d[3];
            let mean = x.mean_keepdim(3)?.mean_keepdim(2)?.mean_keepdim(0)?; // (1, C, 1, 1)
            let xc = x.broadcast_sub(&mean)?;
            let var = xc.sqr()?.mean_keepdim(3)?.mean_keepdim(2)?.mean_keepdim(0)?;
            let inv = (var.clone() + self.cfg.eps)?.sqrt()?.recip()?;
            let scale = inv.broadcast_mul(&w.reshape((1, c, 1, 1))?)?;
            let y = xc.broadcast_mul(&scale)?.broadcast_add(&b.reshape((1, c, 1, 1))?)?;
            // Running statistics (no graph): unbiased variance, momentum m.
            let m = self.cfg.momentum;
            let bm = mean.detach().flatten_all()?.to_dtype(self.running_mean.dtype())?;
            let unb = if n > 1 { n as f64 / (n as f64 - 1.0) } else { 1.0 };
            let bv = (var.detach().flatten_all()? * unb)?.to_dtype(self.running_var.dtype())?;
            let nm = ((self.running_mean.as_tensor().detach() * (1.0 - m))? + (bm * m)?)?;
            let nv = ((self.running_var.as_tensor().detach() * (1.0 - m))? + (bv * m)?)?;
            self.running_mean.set(&nm)?;
            self.running_var.set(&nv)?;
            Ok(y)
        } else {
            let rm = self.running_mean.as_tensor().detach().to_dtype(x.dtype())?;
            let rv = self.running_var.as_tensor().detach().to_dtype(x.dtype())?;
            let scale = (rv + self.cfg.eps)?.sqrt()?.recip()?.mul(&w)?;
            let shift = b.sub(&rm.mul(&scale)?)?;
            Ok(x.broadcast_mul(&scale.reshape((1, c, 1, 1))?)?.broadcast_add(&shift.reshape((1, c, 1, 1))?)?)
        }
    }
}

/// LayerNorm over the last dimension (names `weight`, `bias`), with real gradients.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Builds a LayerNorm over `dim` features (eps 1e-5 as PyTorch's default).
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self { weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?, bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?, eps })
    }
    /// `x`: (..., dim) -> (..., dim).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::ops::layer_norm(x, Some(&self.weight), Some(&self.bias), self.eps)
    }
}

