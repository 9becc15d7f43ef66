//! ResNet-18/34/50/101 with torchvision's parameter names (`conv1`, `bn1`, `layer1.0.conv1`,
//! `layer1.0.downsample.0`, ...), mmdet's `frozen_stages` / `norm_eval` / `out_indices` /
//! `style` / `stage_with_dcn` options, and the configurable basic-block ResNet BEVDet uses as BEV
//! encoder (`CustomResNet`).

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::conv::{Conv2d, Conv2dConfig};
use crate::dcn::{DeformConvConfig, ModulatedDeformConv2d};
use crate::error::{config_err, shape_err, Result};
use crate::norm::{BatchNorm2d, BatchNormConfig};

/// Where the stride of a bottleneck sits (mmdet `style`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ResNetStyle {
    /// Stride on the 3x3 conv (torchvision). The default.
    #[default]
    Pytorch,
    /// Stride on the first 1x1 conv (caffe / Detectron weights).
    Caffe,
}

/// ResNet configuration (mmdet `ResNet` semantics).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResNetConfig {
    /// 18, 34 (basic blocks), 50 or 101 (bottlenecks). Default 50.
    #[serde(default = "default_depth")]
    pub depth: usize,
    /// Input channels. Default 3.
    #[serde(default = "default_in")]
    pub in_channels: usize,
    /// Stem width; stage i has `base_channels * 2^i` planes. Default 64 (torchvision).
    #[serde(default = "default_base")]
    pub base_channels: usize,
    /// Stages returned by `forward`: 0 = C2 (stride 4) .. 3 = C5 (stride 32). Default [0, 1, 2, 3].
    #[serde(default = "default_out")]
    pub out_indices: Vec<usize>,
    /// -1: nothing frozen; 0: stem; k >= 1: stem and layer1..layerk (eval-mode BN, no gradient).
    /// Default -1.
    #[serde(default = "default_frozen")]
    pub frozen_stages: i32,
    /// BatchNorm settings of every BN (set `norm_eval: true, requires_grad: false` for frozen
    /// BN). Default PyTorch BN, trainable.
    #[serde(default)]
    pub norm: BatchNormConfig,
    /// Bottleneck stride position. Default pytorch.
    #[serde(default)]
    pub style: ResNetStyle,
    /// Per stage: replace the 3x3 conv of every block by DCNv2 (mmdet `stage_with_dcn`).
    /// Default all false.
    #[serde(default)]
    pub stage_with_dcn: [bool; 4],
    /// Deformable groups of the DCN convs. Default 1.
    #[serde(default = "default_dg")]
    pub deform_groups: usize,
}

fn default_depth() -> usize {
    50
}
fn default_in() -> usize {
    3
}
fn default_base() -> usize {
    64
}
fn default_out() -> Vec<usize> {
    vec![0, 1, 2, 3]
}
fn default_frozen() -> i32 {
    -1
}
fn default_dg() -> usize {
    1
}

impl Default for ResNetConfig {
    fn default() -> Self {
        Self {
            depth: 50,
            in_channels: 3,
            base_channels: 64,
            out_indices: default_out(),
            frozen_stages: -1,
            norm: BatchNormConfig::default(),
            style: ResNetStyle::Pytorch,
            stage_with_dcn: [false; 4],
            deform_groups: 1,
        }
    }
}

impl ResNetConfig {
    /// A config of the given depth with the other fields at their defaults.
    pub fn with_depth(depth: usize) -> Self {
        Self { depth, ..Self::default() }
    }
    /// (bottleneck?, blocks per stage) of the depth.
    pub fn arch(&self) -> Result<(bool, [usize; 4])> {
        match self.depth {
            18 => Ok((false, [2, 2, 2, 2])),
            34 => Ok((false, [3, 4, 6, 3])),
            50 => Ok((true, [3, 4, 6, 3])),
            101 => Ok((true, [3, 4, 23, 3])),
            152 => Ok((true, [3, 8, 36, 3])),
            d => Err(config_err("ResNetConfig.depth", format!("{d} (want 18, 34, 50, 101, 152)"))),
        }
    }
    /// Output channels of each returned stage, in `out_indices` order.
    pub fn out_channels(&self) -> Result<Vec<usize>> {
        let (bott, _) = self.arch()?;
        let e = if bott { 4 } else { 1 };
        Ok(self.out_indices.iter().map(|&i| self.base_channels * (1 << i) * e).collect())
    }
}

/// The 3x3 conv of a block: plain or DCNv2.
#[derive(Debug, Clone)]
enum Conv3 {
    Plain(Conv2d),
    Deform(ModulatedDeformConv2d),
}

impl Conv3 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Conv3::Plain(c) => c.forward(x),
            Conv3::Deform(c) => c.forward(x),
        }
    }
    fn set_frozen(&mut self, f: bool) {
        match self {
            Conv3::Plain(c) => c.set_frozen(f),
            Conv3::Deform(c) => c.set_frozen(f),
        }
    }
}

/// A residual block (basic or bottleneck), torchvision names.
#[derive(Debug, Clone)]
pub struct ResBlock {
    convs: Vec<Conv3>,
    bns: Vec<BatchNorm2d>,
    downsample: Option<(Conv2d, BatchNorm2d)>,
}

impl ResBlock {
    #[allow(clippy::too_many_arguments)]
    fn new(inplanes: usize, planes: usize, stride: usize, bottleneck: bool, style: ResNetStyle, dcn: Option<usize>, norm: BatchNormConfig, vb: VarBuilder) -> Result<Self> {
        let e = if bottleneck { 4 } else { 1 };
        let conv3 = |cin: usize, cout: usize, s: usize, name: &str| -> Result<Conv3> {
            Ok(match dcn {
                Some(dg) => Conv3::Deform(ModulatedDeformConv2d::new(
                    DeformConvConfig { in_channels: cin, out_channels: cout, kernel: 3, stride: s, padding: 1, dilation: 1, deform_groups: dg, bias: false },
                    vb.pp(name),
                )?),
                None => Conv3::Plain(Conv2d::new(Conv2dConfig::new(cin, cout, 3, s, 1).no_bias(), vb.pp(name))?),
            })
        };
        let (convs, bns) = if bottleneck {
            let (s1, s2) = match style {
                ResNetStyle::Pytorch => (1, stride),
                ResNetStyle::Caffe => (stride, 1),
            };
            (
                vec![
                    Conv3::Plain(Conv2d::new(Conv2dConfig::new(inplanes, planes, 1, s1, 0).no_bias(), vb.pp("conv1"))?),
                    conv3(planes, planes, s2, "conv2")?,
                    Conv3::Plain(Conv2d::new(Conv2dConfig::new(planes, planes * 4, 1, 1, 0).no_bias(), vb.pp("conv3"))?),
                ],
                vec![BatchNorm2d::new(planes, norm, vb.pp("bn1"))?, BatchNorm2d::new(planes, norm, vb.pp("bn2"))?, BatchNorm2d::new(planes * 4, norm, vb.pp("bn3"))?],
            )
        } else {
            (
                vec![Conv3::Plain(Conv2d::new(Conv2dConfig::new(inplanes, planes, 3, stride, 1).no_bias(), vb.pp("conv1"))?), conv3(planes, planes, 1, "conv2")?],
                vec![BatchNorm2d::new(planes, norm, vb.pp("bn1"))?, BatchNorm2d::new(planes, norm, vb.pp("bn2"))?],
            )
        };
        let downsample = if stride != 1 || inplanes != planes * e {
            Some((Conv2d::new(Conv2dConfig::new(inplanes, planes * e, 1, stride, 0).no_bias(), vb.pp("downsample.0"))?, BatchNorm2d::new(planes * e, norm, vb.pp("downsample.1"))?))
        } else {
            None
        };
        Ok(Self { convs, bns, downsample })
    }

    /// A stride-1 basic block `planes -> planes` (torchvision's `BasicBlock`: `conv1`, `bn1`,
    /// `conv2`, `bn2`, no downsample), plain 3x3 convolutions.
    pub fn basic(planes: usize, norm: BatchNormConfig, vb: VarBuilder) -> Result<Self> {
        Self::new(planes, planes, 1, false, ResNetStyle::Pytorch, None, norm, vb)
    }

    fn set_frozen(&mut self) {
        for c in &mut self.convs {
            c.set_frozen(true);
        }
        for b in &mut self.bns {
            b.set_frozen(true);
        }
        if let Some((c, b)) = &mut self.downsample {
            c.set_frozen(true);
            b.set_frozen(true);
        }
    }

    /// `x`: (N, inplanes, H, W) -> (N, planes * expansion, H / stride, W / stride) (ceil).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let cin = match &self.convs[0] {
            Conv3::Plain(c) => c.config().in_channels,
            Conv3::Deform(c) => c.config().in_channels,
        };
        let d = x.dims();
        if d.len() != 4 || d[1] != cin {
            return Err(shape_err("ResBlock", "x", format!("(N, {cin}, H, W)"), d));
        }
        let id = match &self.downsample {
            Some((c, b)) => b.forward_t(&c.forward(x)?, train)?,
            None => x.clone(),
        };
        let mut y = x.clone();
        let last = self.convs.len() - 1;
        for (i, (c, b)) in self.convs.iter().zip(self.bns.iter()).enumerate() {
            // relu(bn(conv(y))) inside the block, relu(bn(conv(y)) + identity) at its end: one
            // fused op each on the CPU.
            let residual = if i == last { Some(&id) } else { None };
            y = b.forward_relu_t(&c.forward(&y)?, residual, train)?;
        }
        Ok(y)
    }

    /// Every BatchNorm of the block (for checkpointing / EMA of buffers).
    pub fn batch_norms(&self) -> Vec<&BatchNorm2d> {
        let mut v: Vec<&BatchNorm2d> = self.bns.iter().collect();
        if let Some((_, b)) = &self.downsample {
            v.push(b);
        }
        v
    }
}

/// ResNet backbone (no `fc`; torchvision's `fc.*` keys are ignored with [`ResNet::IGNORED_KEYS`]).
#[derive(Debug, Clone)]
pub struct ResNet {
    conv1: Conv2d,
    bn1: BatchNorm2d,
    stages: Vec<Vec<ResBlock>>,
    cfg: ResNetConfig,
}

impl ResNet {
    /// Prefixes of torchvision state_dict keys the backbone does not use.
    pub const IGNORED_KEYS: &'static [&'static str] = &["fc."];

    /// Builds the backbone from `vb` (names equal torchvision's state_dict keys).
    pub fn new(cfg: &ResNetConfig, vb: VarBuilder) -> Result<Self> {
        let (bott, blocks) = cfg.arch()?;
        if cfg.out_indices.is_empty() || cfg.out_indices.iter().any(|&i| i > 3) {
            return Err(config_err("ResNetConfig.out_indices", format!("{:?} (want a non-empty subset of 0..=3)", cfg.out_indices)));
        }
        if cfg.frozen_stages < -1 || cfg.frozen_stages > 4 {
            return Err(config_err("ResNetConfig.frozen_stages", format!("{} (want -1..=4)", cfg.frozen_stages)));
        }
        if !bott && cfg.stage_with_dcn.iter().any(|&d| d) {
            return Err(config_err("ResNetConfig.stage_with_dcn", "DCN is only supported in bottleneck blocks (depth 50/101/152), as in mmdet"));
        }
        let b = cfg.base_channels;
        let mut conv1 = Conv2d::new(Conv2dConfig::new(cfg.in_channels, b, 7, 2, 3).no_bias(), vb.pp("conv1"))?;
        let mut bn1 = BatchNorm2d::new(b, cfg.norm, vb.pp("bn1"))?;
        if cfg.frozen_stages >= 0 {
            conv1.set_frozen(true);
            bn1.set_frozen(true);
        }
        let e = if bott { 4 } else { 1 };
        let mut inplanes = b;
        let mut stages = Vec::with_capacity(4);
        let max_stage = cfg.out_indices.iter().copied().max().unwrap_or(3);
        for (s, &nb) in blocks.iter().enumerate() {
            if s > max_stage {
                break; // stages after the last output are never built (their keys are not required)
            }
            let planes = b << s;
            let stride = if s == 0 { 1 } else { 2 };
            let dcn = if cfg.stage_with_dcn[s] { Some(cfg.deform_groups) } else { None };
            let svb = vb.pp(format!("layer{}", s + 1));
            let mut blocks_v = Vec::with_capacity(nb);
            for i in 0..nb {
                let mut blk = ResBlock::new(inplanes, planes, if i == 0 { stride } else { 1 }, bott, cfg.style, dcn, cfg.norm, svb.pp(i))?;
                if (s as i32) < cfg.frozen_stages {
                    blk.set_frozen();
                }
                blocks_v.push(blk);
                inplanes = planes * e;
            }
            stages.push(blocks_v);
        }
        Ok(Self { conv1, bn1, stages, cfg: cfg.clone() })
    }

    /// The configuration.
    pub fn config(&self) -> &ResNetConfig {
        &self.cfg
    }

    /// `x`: (N, in_channels, H, W), any H, W >= 32 (odd sizes fine: each stride-2 step gives
    /// ceil(H / 2) as torchvision). Returns the stages of `out_indices`, in that order:
    /// stage i is (N, base * 2^i * expansion, ~H / 2^(i+2), ~W / 2^(i+2)).
    /// `train` selects batch statistics (and running-stat updates) in non-frozen BatchNorms.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let d = x.dims();
        if d.len() != 4 || d[1] != self.cfg.in_channels {
            return Err(shape_err("ResNet", "x", format!("(N, {}, H, W)", self.cfg.in_channels), d));
        }
        let mut y = self.bn1.forward_relu_t(&self.conv1.forward(x)?, None, train)?;
        y = crate::ops::max_pool2d(&y, 3, 2, 1)?;
        let mut outs = vec![None; 4];
        for (s, blocks) in self.stages.iter().enumerate() {
            for b in blocks {
                y = b.forward_t(&y, train)?;
            }
            outs[s] = Some(y.clone());
        }
        let mut r = Vec::with_capacity(self.cfg.out_indices.len());
        for &i in &self.cfg.out_indices {
            match &outs[i] {
                Some(t) => r.push(t.clone()),
                None => return Err(config_err("ResNet", format!("stage {i} was not built"))),
            }
        }
        Ok(r)
    }

    /// Every BatchNorm, stem first.
    pub fn batch_norms(&self) -> Vec<&BatchNorm2d> {
        let mut v = vec![&self.bn1];
        for s in &self.stages {
            for b in s {
                v.extend(b.batch_norms());
            }
        }
        v
    }
}

/// BEVDet's BEV-encoder ResNet (`CustomResNet`): stages of basic blocks; the first block of stage
/// i has stride `strides[i]` and a plain 3x3 conv (with bias) as downsample.
/// Names: `layers.{i}.{j}.conv1`, `.bn1`, `.conv2`, `.bn2`, `layers.{i}.0.downsample`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BevResNetConfig {
    /// Input channels (e.g. 64 context channels).
    pub in_channels: usize,
    /// Blocks per stage. Default [2, 2, 2].
    #[serde(default = "default_layers")]
    pub num_layers: Vec<usize>,
    /// Channels per stage. Default: `in_channels * 2^(i+1)` (BEVDet: 128, 256, 512 from 64).
    #[serde(default)]
    pub num_channels: Option<Vec<usize>>,
    /// Stride of each stage. Default [2, 2, 2].
    #[serde(default = "default_strides")]
    pub strides: Vec<usize>,
    /// Stages returned. Default [0, 1, 2].
    #[serde(default = "default_bev_out")]
    pub out_indices: Vec<usize>,
    /// BatchNorm settings. Default trainable PyTorch BN.
    #[serde(default)]
    pub norm: BatchNormConfig,
}

fn default_layers() -> Vec<usize> {
    vec![2, 2, 2]
}
fn default_strides() -> Vec<usize> {
    vec![2, 2, 2]
}
fn default_bev_out() -> Vec<usize> {
    vec![0, 1, 2]
}

/// A basic block with an optional plain-conv downsample (BEVDet CustomResNet).
#[derive(Debug, Clone)]
struct BevBlock {
    conv1: Conv2d,
    bn1: BatchNorm2d,
    conv2: Conv2d,
    bn2: BatchNorm2d,
    downsample: Option<Conv2d>,
}

/// The BEV encoder backbone built from a [`BevResNetConfig`].
#[derive(Debug, Clone)]
pub struct BevResNet {
    stages: Vec<Vec<BevBlock>>,
    cfg: BevResNetConfig,
}

impl BevResNet {
    /// Builds the encoder from `vb`.
    pub fn new(cfg: &BevResNetConfig, vb: VarBuilder) -> Result<Self> {
        let ns = cfg.num_layers.len();
        let chans: Vec<usize> = match &cfg.num_channels {
            Some(c) => c.clone(),
            None => (0..ns).map(|i| cfg.in_channels << (i + 1)).collect(),
        };
        if chans.len() != ns || cfg.strides.len() != ns || cfg.num_layers.contains(&0) || cfg.out_indices.iter().any(|&i| i >= ns) {
            return Err(config_err("BevResNetConfig", format!("{cfg:?}")));
        }
        let mut cur = cfg.in_channels;
        let mut stages = Vec::new();
        #[allow(clippy::needless_range_loop)]
        for i in 0..ns {
            let mut blocks = Vec::new();
            for j in 0..cfg.num_layers[i] {
                let vbb = vb.pp(format!("layers.{i}.{j}"));
                let (s, ds) = if j == 0 { (cfg.strides[i], Some(Conv2d::new(Conv2dConfig::new(cur, chans[i], 3, cfg.strides[i], 1), vbb.pp("downsample"))?)) } else { (1, None) };
                blocks.push(BevBlock {
                    conv1: Conv2d::new(Conv2dConfig::new(cur, chans[i], 3, s, 1).no_bias(), vbb.pp("conv1"))?,
                    bn1: BatchNorm2d::new(chans[i], cfg.norm, vbb.pp("bn1"))?,
                    conv2: Conv2d::new(Conv2dConfig::new(chans[i], chans[i], 3, 1, 1).no_bias(), vbb.pp("conv2"))?,
                    bn2: BatchNorm2d::new(chans[i], cfg.norm, vbb.pp("bn2"))?,
                    downsample: ds,
                });
                cur = chans[i];
            }
            stages.push(blocks);
        }
        Ok(Self { stages, cfg: cfg.clone() })
    }

    /// `x`: (B, in_channels, H, W). Returns the stages of `out_indices`; stage i is
    /// (B, `channels[i]`, H / `prod(strides[..=i])`, ...) (ceil per stride).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let d = x.dims();
        if d.len() != 4 || d[1] != self.cfg.in_channels {
            return Err(shape_err("BevResNet", "x", format!("(B, {}, H, W)", self.cfg.in_channels), d));
        }
        let mut y = x.clone();
        let mut outs = Vec::new();
        for (i, st) in self.stages.iter().enumerate() {
            for b in st {
                let h = b.bn1.forward_relu_t(&b.conv1.forward(&y)?, None, train)?;
                let id = match &b.downsample {
                    Some(c) => c.forward(&y)?,
                    None => y.clone(),
                };
                y = b.bn2.forward_relu_t(&b.conv2.forward(&h)?, Some(&id), train)?;
            }
            if self.cfg.out_indices.contains(&i) {
                outs.push(y.clone());
            }
        }
        Ok(outs)
    }
}
