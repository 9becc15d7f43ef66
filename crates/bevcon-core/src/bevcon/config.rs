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

/// Which boxes the instance contrast pools from a dense BEV map (`ins.in_grid`): boxes beyond
/// the grid pool zeros (all alike) or clamped edge cells, in both views, and would be contrasted
/// as if they were seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum InGridRule {
    /// The whole pooled region (the RoI Align rectangle, the rotated footprint, or the centre
    /// point for `center` pooling) lies inside the grid, in both views. The default.
    #[default]
    Region,
    /// The box centre lies inside the grid in both views (the region may be cut at the edge).
    Center,
    /// Every box, wherever it is (the behaviour before the rule existed; ablation only).
    Any,
}

/// What the instance contrast does with two objects of one frame closer than
/// `ins.near_distance` (`ins.near`): on a BEV grid they pool nearly the same samples, so
/// pushing them apart fights the positive pull.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum NearRule {
    /// Neither is a negative of the other; both stay anchors. The default.
    #[default]
    Mask,
    /// Near objects (connected through near neighbours) are one instance: the first in pair
    /// order is kept, the others dropped.
    Merge,
    /// Near objects are negatives like any other (the behaviour before the rule existed).
    Keep,
}

/// About which centre a 2D region is shrunk by gamma (`pers.shrink_about`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ShrinkCenter {
    /// The projected box (all corners in front, before clipping to the image) is shrunk about
    /// its own centre, then clipped: the region covers the same part of the object in both
    /// views however each view crops it. The default.
    #[default]
    Projected,
    /// The box clipped to the image is shrunk about the clipped centre (the behaviour before
    /// the rule existed): a truncated object's region slides towards its visible part.
    Clipped,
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
    /// Which boxes are pooled from a dense BEV map. Default `region` (the pooled region inside
    /// the grid in both views). Sparse families answer probes themselves and are not filtered.
    pub in_grid: InGridRule,
    /// Objects of one frame closer than `near_distance`: `mask` (default), `merge` or `keep`.
    pub near: NearRule,
    /// The distance (metres, between box centres in the online view) under which two objects
    /// are near; `None` = one BEV cell (the larger cell side) on dense maps, and no near pairs
    /// on sparse representations. Default `None`.
    pub near_distance: Option<f64>,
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
            in_grid: InGridRule::Region,
            near: NearRule::Mask,
            near_distance: None,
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
        if let Some(d) = self.near_distance {
            check(d >= 0.0 && d.is_finite(), "ins.near_distance", "must be a finite value >= 0 (or null = one BEV cell)")?;
        }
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
    /// About which centre a region is shrunk: `projected` (default) or `clipped`.
    pub shrink_about: ShrinkCenter,
    /// A region pair is dropped when the visible fractions of the object's projected box in
    /// the two views (area inside the image / area of the whole projected box) differ by more
    /// than this. Default 0.5; 1 keeps every pair.
    pub max_visibility_gap: f64,
    /// The same object seen by two cameras of one sample is not its own negative (default
    /// true); false keeps it as a negative (the behaviour before the rule existed).
    pub mask_same_object: bool,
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
            shrink_about: ShrinkCenter::Projected,
            max_visibility_gap: 0.5,
            mask_same_object: true,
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
        check((0.0..=1.0).contains(&self.max_visibility_gap), "pers.max_visibility_gap", "must be in [0, 1] (1 keeps every pair)")?;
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

/// The shape of the contrast weights' schedule (`weight_schedule.kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ScheduleKind {
    /// The factor is 1 at every step (the paper: `L = L_det + lambda_in L_in + lambda_pers
    /// L_pers` throughout). The default.
    #[default]
    Constant,
    /// From 1 at the first step to `end_factor` at `until`, linearly.
    Linear,
    /// From 1 at the first step to `end_factor` at `until`, along half a cosine.
    Cosine,
    /// 1 before `until`, `end_factor` from `until` on.
    Step,
}

/// How both contrast weights change over training (`weight_schedule`; beyond the paper): at
/// training progress `p = step / total_steps` the terms are weighted `f(p) * lambda_in` and
/// `f(p) * lambda_pers`. The contrast is computed at every step whatever `f(p)` (a factor 0
/// weights it out; it still costs its time and the EMA twin still follows the online encoder).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WeightSchedule {
    /// The shape. Default `constant` (then the other keys are unused).
    pub kind: ScheduleKind,
    /// The factor reached at `until` and kept after it; in [0, 1]. Default 0.
    pub end_factor: f64,
    /// The training progress (fraction of all steps) at which `end_factor` is reached; in
    /// (0, 1]. Default 1 (the last step).
    pub until: f64,
}

impl Default for WeightSchedule {
    fn default() -> Self {
        Self { kind: ScheduleKind::Constant, end_factor: 0.0, until: 1.0 }
    }
}

impl WeightSchedule {
    /// The factor `f(p)` at training progress `p` (clamped to [0, 1]).
    pub fn factor(&self, progress: f64) -> f64 {
        let p = if progress.is_nan() { 0.0 } else { progress.clamp(0.0, 1.0) };
        let q = (p / self.until).min(1.0);
        let e = self.end_factor;
        match self.kind {
            ScheduleKind::Constant => 1.0,
            ScheduleKind::Linear => 1.0 + (e - 1.0) * q,
            ScheduleKind::Cosine => e + (1.0 - e) * 0.5 * (1.0 + (std::f64::consts::PI * q).cos()),
            ScheduleKind::Step => {
                if p < self.until {
                    1.0
                } else {
                    e
                }
            }
        }
    }

    /// Checks every key (prefix `weight_schedule.`).
    pub fn validate(&self) -> Result<()> {
        check((0.0..=1.0).contains(&self.end_factor), "weight_schedule.end_factor", "must be in [0, 1]")?;
        check(self.until > 0.0 && self.until <= 1.0, "weight_schedule.until", "must be in (0, 1] (a fraction of the training steps)")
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
    /// How both weights change over training. Default constant (the paper).
    pub weight_schedule: WeightSchedule,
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
            weight_schedule: WeightSchedule::default(),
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
        self.pers.validate()?;
        self.weight_schedule.validate()
    }
}

fn check(ok: bool, key: &str, message: &str) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(CoreError::Config { key: key.to_string(), message: message.to_string() })
    }
}
