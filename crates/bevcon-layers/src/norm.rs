//! Normalisation layers: BatchNorm2d with PyTorch's running-statistics update, and a LayerNorm
//! module on [`crate::ops::layer_norm`]; both run `bevcon_kernels`' fused CPU kernels on the CPU.

use bevcon_kernels::{BatchNormMode, RunningStats};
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
    /// variance, exactly as PyTorch; otherwise uses the running statistics. On the CPU (f32/f64)
    /// a fused kernel (one statistics pass, one normalisation pass, fused backward), elsewhere
    /// composed candle ops (`bevcon_kernels::batch_norm`).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_impl(x, train, None, false)
    }

    /// `relu(bn(x) + residual)` (`residual`: the shape of `x`, or `None` for `relu(bn(x))`) as one
    /// fused op on the CPU: one pass forward, one op backward, one activation kept instead of
    /// three. `x`: (N, C, H, W) -> (N, C, H, W). Same statistics rules as [`Self::forward_t`].
    pub fn forward_relu_t(&self, x: &Tensor, residual: Option<&Tensor>, train: bool) -> Result<Tensor> {
        if let Some(r) = residual {
            if r.dims() != x.dims() {
                return Err(shape_err("BatchNorm2d", "residual", format!("{:?} (the shape of x)", x.dims()), r.dims()));
            }
        }
        self.forward_impl(x, train, residual, true)
    }

    fn forward_impl(&self, x: &Tensor, train: bool, residual: Option<&Tensor>, relu: bool) -> Result<Tensor> {
        let d = check_rank("BatchNorm2d", "x", x, 4, "(N, C, H, W)")?;
        if d[1] != self.channels {
            return Err(shape_err("BatchNorm2d", "x", format!("(N, {}, H, W)", self.channels), d));
        }
        let (w, b) = if self.cfg.requires_grad { (self.weight.clone(), self.bias.clone()) } else { (self.weight.detach(), self.bias.detach()) };
        let mode = BatchNormMode { training: train && !self.cfg.norm_eval, momentum: self.cfg.momentum, eps: self.cfg.eps };
        let running = Some(RunningStats { mean: &self.running_mean, var: &self.running_var });
        if relu {
            Ok(bevcon_kernels::batch_norm_relu(x, Some(&w), Some(&b), running, mode, residual)?)
        } else {
            Ok(bevcon_kernels::batch_norm(x, Some(&w), Some(&b), running, mode.training, mode.momentum, mode.eps)?)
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

