//! BEVCon's configuration: every decision the paper leaves open is a key here, with the default
//! of `shared/spec/method.md` (see `docs/bevcon.md` for the paper passage each key decides).
//!
//! Config types are plain data; the modules that read them live in [`crate::instance`],
//! [`crate::perspective`], [`crate::ema`] and [`crate::bevcon`].

use bevcon_layers::contrastive::{ContrastForm, ContrastiveConfig, Negatives};
use serde::{Deserialize, Serialize};

use crate::error::{CoreError, Result};

/// How a box feature is pooled from a BEV map (`ins.pool`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PoolKind {
    /// RoI Align (`aligned = true`, bilinear, `ins.sampling_ratio` samples per bin axis) over the
    /// axis-aligned grid rectangle enclosing the box footprint (its 4 rotated corners), output
    /// `roi_size x roi_size`, averaged to one C-vector. The default (the paper's "Align").
    #[default]
    RoiAlign,
    /// The BEV map bilinearly sampled at the box centre (the paper's "without Align" row).
    Center,
    /// Rotated RoI Align on the box footprint itself (beyond the paper). Needs square cells.
    RotatedRoiAlign,
}

/// Weights of the per-layer instance losses (`ins.layer_weighting`), `l = 1..N_layer`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LayerWeighting {
    /// The paper's formula read literally: `w_l = 1 / epsilon^(N_layer - l)` (with epsilon 0.5
    /// the earliest layer gets the largest weight, `2^(N_layer - 1)`). The default.
    #[default]
    Paper,
    /// The reverse: `w_l = 1 / epsilon^(l - 1)` (the last layer gets the largest weight).
    Inverse,
    /// `w_l = 1`.
    Uniform,
}

/// Instance Feature Contrast (`ins.*`, paper §III-C).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InstanceConfig {
    /// Pooling of a box feature from a BEV map. Default `roi_align`.
    pub pool: PoolKind,
    /// RoI Align output size (`roi_size x roi_size` bins, then averaged). Default 2.
    pub roi_size: usize,
    /// RoI Align samples per bin along each axis (<= 0: adaptive, as torchvision). Default 2.
    pub sampling_ratio: i32,
    /// Hidden width of the projection head `Linear(C, hidden) -> ReLU -> Linear(hidden,
    /// proj_dim)`; `None` = C (the default).
    pub proj_hidden: Option<usize>,
    /// One projection head shared by all contrasted layers (default true) or one per layer.
    pub share_proj: bool,
    /// Loss formula: `paper` (Eq. 1, positive not in the denominator; default) or `infonce`.
    pub loss: ContrastForm,
    /// Negatives from the same frame (`frame`, default) or the whole batch (`batch`).
    pub negatives: Negatives,
    /// Temperature tau. Default 0.2 (ResNet-50 configs; the paper uses 0.05 for ResNet-101).
    pub tau: f64,
    /// Per-layer loss weights. Default `paper`.
    pub layer_weighting: LayerWeighting,
    /// The multi-layer loss scale epsilon. Default 0.5.
    pub epsilon: f64,
    /// Contrast every layer of the representation (default true) or only the last.
    pub multi_layer: bool,
    /// Whether the target (EMA) branch's BEV features carry gradient into the shared view
    /// transform (default true: "gradients flow through both branches"); false puts a
    /// stop-gradient on them (ablation).
    pub target_grad: bool,
}

impl Default for InstanceConfig {
    fn default() -> Self {
        Self {
            pool: PoolKind::RoiAlign,
            roi_size: 2,
            sampling_ratio: 2,
            proj_hidden: None,
            share_proj: true,
            loss: ContrastForm::Paper,
            negatives: Negatives::Frame,
            tau: 0.2,
            layer_weighting: LayerWeighting::Paper,
            epsilon: 0.5,
            multi_layer: true,
            target_grad: true,
        }
    }
}

impl InstanceConfig {
    /// The contrastive-loss settings of the layers crate.
    pub fn contrastive(&self) -> ContrastiveConfig {
        ContrastiveConfig { tau: self.tau, form: self.loss, negatives: self.negatives }
    }

    /// Checks every key (prefix `ins.` in the messages).
    pub fn validate(&self) -> Result<()> {
        check(self.roi_size >= 1, "ins.roi_size", "must be >= 1")?;
        check(self.tau > 0.0 && self.tau.is_finite(), "ins.tau", "must be a finite value > 0")?;
        check(self.epsilon > 0.0 && self.epsilon.is_finite(), "ins.epsilon", "must be a finite value > 0")?;
        check(self.proj_hidden != Some(0), "ins.proj_hidden", "must be >= 1")?;
        Ok(())
    }
}

/// Perspective Regional Contrast (`pers.*`, paper §III-D).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerspectiveConfig {
    /// Scale-aware pooling factor: every 2D box is shrunk about its centre by gamma in width and
    /// height. Default 0.6.
    pub gamma: f64,
    /// Whether to shrink (default true); false pools the unshrunk box (ablation).
    pub scale_aware: bool,
    /// Which neck levels to contrast (indices, finest first); `None` = all (the default).
    pub levels: Option<Vec<usize>>,
    /// RoI Align output size. Default 2.
    pub roi_size: usize,
    /// RoI Align samples per bin along each axis (<= 0: adaptive). Default 2.
    pub sampling_ratio: i32,
    /// Hidden width of the projection heads; `None` = C of the level (the default).
    pub proj_hidden: Option<usize>,
    /// One projection head shared by all levels (needs equal channels) or one per level (the
    /// default: levels of an FPN see different scales).
    pub share_proj: bool,
    /// Loss formula. Default `paper`.
    pub loss: ContrastForm,
    /// Negatives. Default `frame` (every camera of the same sample).
    pub negatives: Negatives,
    /// Temperature. Default 0.2.
    pub tau: f64,
}

impl Default for PerspectiveConfig {
    fn default() -> Self {
        Self {
            gamma: 0.6,
            scale_aware: true,
            levels: None,
            roi_size: 2,
            sampling_ratio: 2,
            proj_hidden: None,
            share_proj: false,
            loss: ContrastForm::Paper,
            negatives: Negatives::Frame,
            tau: 0.2,
        }
    }
}

impl PerspectiveConfig {
    /// The contrastive-loss settings of the layers crate.
    pub fn contrastive(&self) -> ContrastiveConfig {
        ContrastiveConfig { tau: self.tau, form: self.loss, negatives: self.negatives }
    }

    /// The box scale actually applied: gamma when scale-aware, else 1.
    pub fn scale(&self) -> f64 {
        if self.scale_aware {
            self.gamma
        } else {
            1.0
        }
    }

    /// Checks every key (prefix `pers.`).
    pub fn validate(&self) -> Result<()> {
        check(self.gamma > 0.0 && self.gamma <= 1.0, "pers.gamma", "must be in (0, 1]")?;
        check(self.roi_size >= 1, "pers.roi_size", "must be >= 1")?;
        check(self.tau > 0.0 && self.tau.is_finite(), "pers.tau", "must be a finite value > 0")?;
        check(self.proj_hidden != Some(0), "pers.proj_hidden", "must be >= 1")?;
        if let Some(l) = &self.levels {
            check(!l.is_empty(), "pers.levels", "must name at least one level (or be null = all)")?;
            let mut s = l.clone();
            s.sort_unstable();
            s.dedup();
            check(s.len() == l.len(), "pers.levels", "must not repeat a level")?;
        }
        Ok(())
    }
}

/// The whole BEVCon block of a training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BevconConfig {
    /// Whether BEVCon runs at all. Default **false** (a config without a BEVCon block trains the
    /// baseline); BEVCon configs set `enabled: true`.
    pub enabled: bool,
    /// Weight of `L_in`. Default 1.
    pub lambda_in: f64,
    /// Weight of `L_pers`. Default 1.
    pub lambda_pers: f64,
    /// EMA momentum m of the twin backbone: `ema = m * ema + (1 - m) * online` after every
    /// optimizer step. Default 0.999 (not in the paper).
    pub ema_momentum: f64,
    /// Whether the EMA encoder runs in training mode (BatchNorm batch statistics, as MoCo's key
    /// encoder; its running statistics are then updated by its forward and blended by the EMA
    /// step). Default true; false uses its running statistics.
    pub ema_train_mode: bool,
    /// Output width of every projection head. Default 128 (not in the paper).
    pub proj_dim: usize,
    /// Instance Feature Contrast.
    pub ins: InstanceConfig,
    /// Perspective Regional Contrast.
    pub pers: PerspectiveConfig,
}

impl Default for BevconConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            lambda_in: 1.0,
            lambda_pers: 1.0,
            ema_momentum: 0.999,
            ema_train_mode: true,
            proj_dim: 128,
            ins: InstanceConfig::default(),
            pers: PerspectiveConfig::default(),
        }
    }
}

impl BevconConfig {
    /// Whether the instance-contrast module is built (enabled and `lambda_in != 0`).
    pub fn builds_ins(&self) -> bool {
        self.enabled && self.lambda_in != 0.0
    }
    /// Whether the perspective-contrast module is built (enabled and `lambda_pers != 0`).
    pub fn builds_pers(&self) -> bool {
        self.enabled && self.lambda_pers != 0.0
    }
    /// Whether anything of BEVCon runs (then an EMA twin is needed); false = the baseline.
    pub fn active(&self) -> bool {
        self.builds_ins() || self.builds_pers()
    }

    /// Checks every key.
    pub fn validate(&self) -> Result<()> {
        check(self.lambda_in >= 0.0 && self.lambda_in.is_finite(), "lambda_in", "must be a finite value >= 0")?;
        check(self.lambda_pers >= 0.0 && self.lambda_pers.is_finite(), "lambda_pers", "must be a finite value >= 0")?;
        check((0.0..=1.0).contains(&self.ema_momentum), "ema_momentum", "must be in [0, 1]")?;
        check(self.proj_dim >= 1, "proj_dim", "must be >= 1")?;
        self.ins.validate()?;
        self.pers.validate()
    }
}

fn check(ok: bool, key: &str, message: &str) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(CoreError::Config { key: key.to_string(), message: message.to_string() })
    }
}
