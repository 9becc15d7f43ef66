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
///
/// **The running statistics are f32 in a half-precision model** (built from a bf16 / f16
/// `VarBuilder`, whose weight and bias are in that dtype; f32 and f64 builders keep their
/// dtype): the forward casts them to the input's dtype and writes its updates back in f32. A half-precision statistic would be wrong twice: the update
/// `(1 - m) r + m batch` loses `m batch` below `r`'s 8 (bf16) or 11 (f16) mantissa bits, and
/// mixed-precision training (`bevcon_train::precision::MasterWeights`) gives every variable
/// in the compute dtype an f32 master that is cast back over it after each optimizer step, so
/// the forward's updates would be overwritten by the stale master; an f32 variable is its own
/// master.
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
        // The statistics are f32 in a half-precision model (see the type's doc), f64 in an f64 one.
        let stats = crate::ops::at_least_f32(vb.dtype());
        let rm = vb.get_with_hints_dtype(channels, "running_mean", Init::Const(0.0), stats)?;
        let rv = vb.get_with_hints_dtype(channels, "running_var", Init::Const(1.0), stats)?;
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


#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// Issue 27: a BatchNorm built from a bf16 VarBuilder has bf16 weight and bias and f32
    /// running statistics (in the VarMap: checkpoints and the EMA twin see f32), which a
    /// training-mode forward updates in f32 (a first update of 0.1 x mean 1 is 0.1, which bf16
    /// holds as 0.10010; a second gives 0.19, bf16's 0.19043); the output keeps the input's
    /// dtype.
    #[test]
    fn a_batch_norm_built_in_bf16_keeps_f32_running_statistics_that_update_issue_27() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let bn = BatchNorm2d::new(2, BatchNormConfig::default(), VarBuilder::from_varmap(&vm, DType::BF16, &dev).pp("bn")).unwrap();
        assert_eq!(bn.weight.dtype(), DType::BF16);
        assert_eq!(bn.running_mean().dtype(), DType::F32);
        assert_eq!(bn.running_var().dtype(), DType::F32);
        {
            let data = vm.data().lock().unwrap();
            assert_eq!(data["bn.running_mean"].dtype(), DType::F32);
            assert_eq!(data["bn.running_mean"].as_tensor().id(), bn.running_mean().as_tensor().id(), "the VarMap holds the layer's statistics");
            assert_eq!(data["bn.weight"].dtype(), DType::BF16);
        }
        // inputs exact in bf16: channel 0 is 1 +- 1/8 (mean 1, biased var 1/64), channel 1 is
        // -3 +- 1/2 (mean -3, biased var 1/4)
        let c0 = [1.125f32, 0.875, 1.125, 0.875];
        let c1 = [-2.5f32, -3.5, -2.5, -3.5];
        let v: Vec<f32> = c0.iter().chain(&c1).copied().collect();
        let x = Tensor::from_vec(v, (1, 2, 2, 2), &dev).unwrap().to_dtype(DType::BF16).unwrap();
        let y = bn.forward_t(&x, true).unwrap();
        assert_eq!(y.dtype(), DType::BF16);
        let y: Vec<f32> = y.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!((y[0] - 1.0).abs() < 1e-2 && (y[1] + 1.0).abs() < 1e-2, "normalised: {y:?}");
        let host = |v: &Var| v.as_tensor().to_vec1::<f32>().unwrap();
        // PyTorch's update with the unbiased variance (n = 4): var_u = 4/3 var
        let (m, r) = (host(bn.running_mean()), host(bn.running_var()));
        assert!((m[0] - 0.1).abs() < 1e-7 && (m[1] + 0.3).abs() < 1e-7, "running mean {m:?}");
        let (v0, v1) = (0.9 + 0.1 * (4.0 / 3.0) / 64.0, 0.9 + 0.1 * (4.0 / 3.0) * 0.25);
        assert!((r[0] - v0).abs() < 1e-6 && (r[1] - v1).abs() < 1e-6, "running var {r:?}, want [{v0}, {v1}]");
        // a second step: 0.9 * 0.1 + 0.1 * 1 = 0.19 in f32
        bn.forward_t(&x, true).unwrap();
        let m = host(bn.running_mean());
        assert!((m[0] - 0.19).abs() < 1e-7, "running mean {m:?}");
        // evaluation mode reads them (cast to the input's dtype)
        let e = bn.forward_t(&x, false).unwrap();
        assert_eq!(e.dtype(), DType::BF16);
    }
}
