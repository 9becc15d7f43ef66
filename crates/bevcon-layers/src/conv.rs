//! A 2-D convolution module on the gradient-safe [`crate::ops::conv2d`].

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::error::{config_err, shape_err, Result};

/// Conv2d configuration (square kernels).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Conv2dConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Kernel size k (k x k).
    pub kernel: usize,
    /// Stride. Default 1.
    #[serde(default = "one")]
    pub stride: usize,
    /// Zero padding. Default 0.
    #[serde(default)]
    pub padding: usize,
    /// Dilation. Default 1.
    #[serde(default = "one")]
    pub dilation: usize,
    /// Groups. Default 1.
    #[serde(default = "one")]
    pub groups: usize,
    /// Whether there is a bias. Default true.
    #[serde(default = "yes")]
    pub bias: bool,
}

fn one() -> usize {
    1
}
fn yes() -> bool {
    true
}

impl Conv2dConfig {
    /// A k x k conv with the given stride and padding, bias on, dilation and groups 1.
    pub fn new(in_channels: usize, out_channels: usize, kernel: usize, stride: usize, padding: usize) -> Self {
        Self { in_channels, out_channels, kernel, stride, padding, dilation: 1, groups: 1, bias: true }
    }
    /// The same without bias.
    pub fn no_bias(mut self) -> Self {
        self.bias = false;
        self
    }
}

/// 2-D convolution (names `weight` (Cout, Cin/groups, k, k) and `bias` (Cout)) whose backward
/// works for any input size (see [`crate::ops::conv2d`]).
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: Conv2dConfig,
    frozen: bool,
}

impl Conv2d {
    /// Builds the conv from `vb` (Kaiming-normal weight and zero bias as initial values).
    pub fn new(cfg: Conv2dConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.groups == 0 || cfg.in_channels % cfg.groups != 0 || cfg.out_channels % cfg.groups != 0 || cfg.kernel == 0 || cfg.stride == 0 {
            return Err(config_err("Conv2dConfig", format!("{cfg:?}")));
        }
        let weight = vb.get_with_hints((cfg.out_channels, cfg.in_channels / cfg.groups, cfg.kernel, cfg.kernel), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
        let bias = if cfg.bias { Some(vb.get_with_hints(cfg.out_channels, "bias", Init::Const(0.0))?) } else { None };
        Ok(Self { weight, bias, cfg, frozen: false })
    }
    /// Stops gradients to the weight and bias (frozen stages).
    pub fn set_frozen(&mut self, frozen: bool) {
        self.frozen = frozen;
    }
    /// The weight tensor.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    /// The configuration.
    pub fn config(&self) -> &Conv2dConfig {
        &self.cfg
    }
    /// `x`: (N, in_channels, H, W) -> (N, out_channels, Ho, Wo), `Ho = (H + 2p - d (k - 1) - 1) / s + 1`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let d = x.dims();
        if d.len() != 4 || d[1] != self.cfg.in_channels {
            return Err(shape_err("Conv2d", "x", format!("(N, {}, H, W)", self.cfg.in_channels), d));
        }
        let (w, b) = if self.frozen { (self.weight.detach(), self.bias.as_ref().map(|b| b.detach())) } else { (self.weight.clone(), self.bias.clone()) };
        crate::ops::conv2d(x, &w, b.as_ref(), self.cfg.stride, self.cfg.padding, self.cfg.dilation, self.cfg.groups)
    }
}

/// mmcv's `ConvModule` with a 3x3 conv: conv (no bias, padding 1) -> BatchNorm -> ReLU, names
/// `conv.weight`, `bn.{weight, bias, running_mean, running_var}`. The BN and the ReLU run fused
/// (`BatchNorm2d::forward_relu_t`).
#[derive(Debug, Clone)]
pub struct ConvBnRelu {
    conv: Conv2d,
    bn: crate::norm::BatchNorm2d,
}

impl ConvBnRelu {
    /// A 3x3, stride-1 block `cin -> cout` from `vb` (BN with its default configuration).
    pub fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv: Conv2d::new(Conv2dConfig::new(cin, cout, 3, 1, 1).no_bias(), vb.pp("conv"))?,
            bn: crate::norm::BatchNorm2d::new(cout, crate::norm::BatchNormConfig::default(), vb.pp("bn"))?,
        })
    }
    /// `x`: `(N, cin, H, W)` -> `(N, cout, H, W)`; `train` selects BN's batch statistics.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&self.conv.forward(x)?, None, train)
    }
}
