//! Necks: mmdet's FPN (also BEVDet's `CustomFPN` image neck through `out_ids`) and BEVDet's
//! `FPN_LSS` BEV-encoder neck.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::conv::{Conv2d, Conv2dConfig};
use crate::error::{config_err, shape_err, Result};
use crate::norm::{BatchNorm2d, BatchNormConfig};
use crate::ops::{max_pool2d, upsample_bilinear, upsample_nearest};

/// Source of the extra FPN levels (mmdet `add_extra_convs`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ExtraConvs {
    /// No extra convs: extra levels are `max_pool2d(out, 1, stride 2)`. The default.
    #[default]
    None,
    /// Stride-2 3x3 conv on the last used backbone input.
    OnInput,
    /// On the last lateral.
    OnLateral,
    /// On the last FPN output.
    OnOutput,
}

/// FPN configuration (mmdet `FPN`; `out_ids` = BEVDet `CustomFPN`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FpnConfig {
    /// Channels of each backbone input.
    pub in_channels: Vec<usize>,
    /// Output channels. Default 256.
    #[serde(default = "default_out")]
    pub out_channels: usize,
    /// Number of output levels (>= used inputs; the rest are extra levels).
    pub num_outs: usize,
    /// First input used. Default 0.
    #[serde(default)]
    pub start_level: usize,
    /// One past the last input used; -1 = all. Default -1.
    #[serde(default = "default_end")]
    pub end_level: i32,
    /// Extra-level source. Default none.
    #[serde(default)]
    pub add_extra_convs: ExtraConvs,
    /// ReLU before every extra conv but the first. Default false.
    #[serde(default)]
    pub relu_before_extra_convs: bool,
    /// Only these outputs get a 3x3 output conv and are returned (BEVDet `CustomFPN`); `None` =
    /// all `num_outs` (mmdet FPN). Default none.
    #[serde(default)]
    pub out_ids: Option<Vec<usize>>,
}

fn default_out() -> usize {
    256
}
fn default_end() -> i32 {
    -1
}

/// mmdet FPN. Names: `lateral_convs.{i}.conv.{weight,bias}`, `fpn_convs.{j}.conv.{weight,bias}`.
#[derive(Debug, Clone)]
pub struct Fpn {
    laterals: Vec<Conv2d>,
    fpn_convs: Vec<Option<Conv2d>>,
    cfg: FpnConfig,
    end: usize,
}

impl Fpn {
    /// Builds the FPN from `vb`.
    pub fn new(cfg: &FpnConfig, vb: VarBuilder) -> Result<Self> {
        let n = cfg.in_channels.len();
        let end = if cfg.end_level < 0 { n } else { cfg.end_level as usize };
        if end > n || cfg.start_level >= end || (cfg.out_ids.is_none() && cfg.num_outs < end - cfg.start_level) {
            return Err(config_err("FpnConfig", format!("start {} end {} num_outs {} for {n} inputs", cfg.start_level, cfg.end_level, cfg.num_outs)));
        }
        let used = end - cfg.start_level;
        if let Some(ids) = &cfg.out_ids {
            if ids.iter().any(|&i| i >= used) || (cfg.num_outs > used && cfg.add_extra_convs != ExtraConvs::None) {
                return Err(config_err("FpnConfig.out_ids", "out_ids must index used levels and exclude extra convs"));
            }
        }
        let oc = cfg.out_channels;
        let mut laterals = Vec::new();
        let mut fpn_convs = Vec::new();
        let mut k = 0usize;
        for i in cfg.start_level..end {
            laterals.push(Conv2d::new(Conv2dConfig::new(cfg.in_channels[i], oc, 1, 1, 0), vb.pp(format!("lateral_convs.{}.conv", i - cfg.start_level)))?);
            let want = cfg.out_ids.as_ref().is_none_or(|ids| ids.contains(&(i - cfg.start_level)));
            if want {
                // CustomFPN numbers its output convs densely.
                fpn_convs.push(Some(Conv2d::new(Conv2dConfig::new(oc, oc, 3, 1, 1), vb.pp(format!("fpn_convs.{k}.conv")))?));
                k += 1;
            } else {
                fpn_convs.push(None);
            }
        }
        if cfg.add_extra_convs != ExtraConvs::None {
            for j in 0..cfg.num_outs.saturating_sub(used) {
                let cin = if j == 0 && cfg.add_extra_convs == ExtraConvs::OnInput { cfg.in_channels[end - 1] } else { oc };
                fpn_convs.push(Some(Conv2d::new(Conv2dConfig::new(cin, oc, 3, 2, 1), vb.pp(format!("fpn_convs.{}.conv", used + j)))?));
            }
        }
        Ok(Self { laterals, fpn_convs, cfg: cfg.clone(), end })
    }

    /// `inputs`: the backbone levels, `inputs[i]` (N, `in_channels[i]`, H_i, W_i) with strides
    /// increasing. Returns `num_outs` levels of (N, out_channels, H, W) (or only `out_ids`).
    pub fn forward(&self, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        if inputs.len() != self.cfg.in_channels.len() {
            return Err(shape_err("Fpn", "inputs", format!("{} levels", self.cfg.in_channels.len()), &[inputs.len()]));
        }
        for (i, t) in inputs.iter().enumerate() {
            let d = t.dims();
            if d.len() != 4 || d[1] != self.cfg.in_channels[i] {
                return Err(shape_err("Fpn", "inputs[i]", format!("(N, {}, H, W) at level {i}", self.cfg.in_channels[i]), d));
            }
        }
        let s = self.cfg.start_level;
        let mut lat: Vec<Tensor> = Vec::new();
        for (i, l) in self.laterals.iter().enumerate() {
            lat.push(l.forward(&inputs[i + s])?);
        }
        for i in (1..lat.len()).rev() {
            let (_, _, h, w) = lat[i - 1].dims4()?;
            let up = upsample_nearest(&lat[i], h, w)?;
            lat[i - 1] = (&lat[i - 1] + up)?;
        }
        let used = lat.len();
        let mut outs: Vec<Option<Tensor>> = Vec::new();
        for (i, l) in lat.iter().enumerate() {
            outs.push(match &self.fpn_convs[i] {
                Some(c) => Some(c.forward(l)?),
                None => None,
            });
        }
        if self.cfg.num_outs > used {
            let last_out = |o: &Vec<Option<Tensor>>| -> Result<Tensor> { o.last().and_then(|t| t.clone()).ok_or_else(|| config_err("Fpn", "extra level needs the last output")) };
            match self.cfg.add_extra_convs {
                ExtraConvs::None => {
                    for _ in used..self.cfg.num_outs {
                        let t = last_out(&outs)?;
                        outs.push(Some(max_pool2d(&t, 1, 2, 0)?));
                    }
                }
                mode => {
                    let src = match mode {
                        ExtraConvs::OnInput => inputs[self.end - 1].clone(),
                        ExtraConvs::OnLateral => lat[used - 1].clone(),
                        _ => last_out(&outs)?,
                    };
                    let conv = |i: usize| self.fpn_convs[i].as_ref().ok_or_else(|| config_err("Fpn", "missing extra conv"));
                    outs.push(Some(conv(used)?.forward(&src)?));
                    for i in used + 1..self.cfg.num_outs {
                        let prev = last_out(&outs)?;
                        let prev = if self.cfg.relu_before_extra_convs { crate::ops::relu(&prev)? } else { prev };
                        outs.push(Some(conv(i)?.forward(&prev)?));
                    }
                }
            }
        }
        Ok(outs.into_iter().flatten().collect())
    }
}

/// BEVDet `FPN_LSS` configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FpnLssConfig {
    /// Channels of concat(low, upsampled high) (BEVDet: 128 + 512 = 640).
    pub in_channels: usize,
    /// Output channels. Default 256.
    #[serde(default = "default_out")]
    pub out_channels: usize,
    /// Bilinear (align_corners) factor of the high level. Default 4.
    #[serde(default = "default_scale")]
    pub scale_factor: usize,
    /// Which inputs are (low, high). Default (0, 2).
    #[serde(default = "default_idx")]
    pub input_feature_index: (usize, usize),
    /// Extra bilinear upsample factor after the convs (0 = none). Default 2.
    #[serde(default = "default_extra")]
    pub extra_upsample: usize,
    /// BatchNorm settings. Default trainable BN.
    #[serde(default)]
    pub norm: BatchNormConfig,
}

fn default_scale() -> usize {
    4
}
fn default_idx() -> (usize, usize) {
    (0, 2)
}
fn default_extra() -> usize {
    2
}

/// BEVDet `FPN_LSS`: concat(low, up_bilinear_ac(high)) -> [3x3 conv, BN, ReLU] x2 (out * 2 ch) ->
/// [bilinear x extra, 3x3 conv, BN, ReLU, 1x1 conv (bias)] -> out ch.
/// Names: `conv.0`, `conv.1` (BN), `conv.3`, `conv.4`, `up2.1`, `up2.2` (BN), `up2.4`.
#[derive(Debug, Clone)]
pub struct FpnLss {
    c0: Conv2d,
    b1: BatchNorm2d,
    c3: Conv2d,
    b4: BatchNorm2d,
    up2: Option<(Conv2d, BatchNorm2d, Conv2d)>,
    cfg: FpnLssConfig,
}

impl FpnLss {
    /// Builds the neck from `vb`.
    pub fn new(cfg: &FpnLssConfig, vb: VarBuilder) -> Result<Self> {
        let f = if cfg.extra_upsample > 0 { 2 } else { 1 };
        let mid = cfg.out_channels * f;
        let c0 = Conv2d::new(Conv2dConfig::new(cfg.in_channels, mid, 3, 1, 1).no_bias(), vb.pp("conv.0"))?;
        let b1 = BatchNorm2d::new(mid, cfg.norm, vb.pp("conv.1"))?;
        let c3 = Conv2d::new(Conv2dConfig::new(mid, mid, 3, 1, 1).no_bias(), vb.pp("conv.3"))?;
        let b4 = BatchNorm2d::new(mid, cfg.norm, vb.pp("conv.4"))?;
        let up2 = if cfg.extra_upsample > 0 {
            Some((
                Conv2d::new(Conv2dConfig::new(mid, cfg.out_channels, 3, 1, 1).no_bias(), vb.pp("up2.1"))?,
                BatchNorm2d::new(cfg.out_channels, cfg.norm, vb.pp("up2.2"))?,
                Conv2d::new(Conv2dConfig::new(cfg.out_channels, cfg.out_channels, 1, 1, 0), vb.pp("up2.4"))?,
            ))
        } else {
            None
        };
        Ok(Self { c0, b1, c3, b4, up2, cfg: cfg.clone() })
    }

    /// `feats`: the BEV encoder stages; `feats[low]` (B, C_low, H, W) and `feats[high]`
    /// (B, C_high, H / scale, W / scale) with C_low + C_high = in_channels.
    /// Output: (B, out_channels, H * extra, W * extra).
    pub fn forward_t(&self, feats: &[Tensor], train: bool) -> Result<Tensor> {
        let (li, hi) = self.cfg.input_feature_index;
        if li >= feats.len() || hi >= feats.len() {
            return Err(shape_err("FpnLss", "feats", format!("> {} levels", li.max(hi)), &[feats.len()]));
        }
        let (lo, hg) = (&feats[li], &feats[hi]);
        let ld = lo.dims();
        let hd = hg.dims();
        if ld.len() != 4 || hd.len() != 4 || ld[1] + hd[1] != self.cfg.in_channels || ld[0] != hd[0] {
            return Err(shape_err("FpnLss", "feats[low]", format!("(B, C_low, H, W) with C_low + C_high = {}", self.cfg.in_channels), ld));
        }
        let s = self.cfg.scale_factor;
        let up = upsample_bilinear(hg, hd[2] * s, hd[3] * s, true)?;
        if up.dims()[2] != ld[2] || up.dims()[3] != ld[3] {
            return Err(shape_err("FpnLss", "feats[high]", format!("(B, C_high, {}/{s}, {}/{s})", ld[2], ld[3]), hd));
        }
        let x = Tensor::cat(&[lo, &up], 1)?;
        let x = self.b1.forward_relu_t(&self.c0.forward(&x)?, None, train)?;
        let mut x = self.b4.forward_relu_t(&self.c3.forward(&x)?, None, train)?;
        if let Some((c1, b2, c4)) = &self.up2 {
            let (_, _, h, w) = x.dims4()?;
            let e = self.cfg.extra_upsample;
            x = upsample_bilinear(&x, h * e, w * e, true)?;
            x = b2.forward_relu_t(&c1.forward(&x)?, None, train)?;
            x = c4.forward(&x)?;
        }
        Ok(x)
    }
}
