//! Learning-rate schedules, iteration-based, with mmcv's `LrUpdaterHook` semantics.
//!
//! The schedule gives the base learning rate at a 0-based global iteration `i` (the step about
//! to run); every parameter group multiplies it by its own `lr_mult` (all policies are linear in
//! the base learning rate, so this equals mmcv's per-group computation).
//!
//! * **regular** learning rate (`e = i / iters_per_epoch`, the 0-based epoch):
//!   * `constant`: `base`.
//!   * `cosine` (`CosineAnnealingLrUpdaterHook`): `target = base * min_lr_ratio`,
//!     `lr = target + 0.5 * (base - target) * (1 + cos(pi * p / P))` with `p / P = i / max_iters`,
//!     or `e / max_epochs` when `by_epoch` (lr constant within an epoch).
//!   * `step` (`StepLrUpdaterHook`, by epoch): `lr = base * gamma^k`, `k` = the number of entries
//!     of `epochs` that are `<= e` (so `[16, 22]` decays at the start of the 17th and 23rd epoch).
//! * **linear warm-up** for `i < warmup.iters`:
//!   `lr = regular * (1 - (1 - i / warmup.iters) * (1 - warmup.ratio))`, i.e. it starts at
//!   `ratio * regular` at `i = 0` and reaches the regular value at `i = warmup.iters`.

use crate::error::{Result, TrainError};
use serde::{Deserialize, Serialize};

/// The regular (post-warm-up) policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum PolicyConfig {
    /// Constant learning rate.
    Constant,
    /// Cosine annealing from the base learning rate to `base * min_lr_ratio`.
    Cosine {
        /// Final learning rate as a fraction of the base. Default `1e-3`.
        #[serde(default = "default_min_lr_ratio")]
        min_lr_ratio: f64,
        /// Anneal per epoch instead of per iteration (mmcv's default `by_epoch=True`). Default
        /// `false`.
        #[serde(default)]
        by_epoch: bool,
    },
    /// Step decay at the start of the given (0-based) epochs.
    Step {
        /// Epochs at which the learning rate is multiplied by `gamma` (e.g. `[16, 22]`).
        epochs: Vec<u64>,
        /// Decay factor. Default `0.1`.
        #[serde(default = "default_gamma")]
        gamma: f64,
    },
}

fn default_min_lr_ratio() -> f64 {
    1e-3
}
fn default_gamma() -> f64 {
    0.1
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig::Cosine { min_lr_ratio: default_min_lr_ratio(), by_epoch: false }
    }
}

/// Linear warm-up (mmcv `warmup='linear'`, iteration-based).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WarmupConfig {
    /// Number of warm-up iterations; `0` disables warm-up. Default `500`.
    pub iters: u64,
    /// Starting fraction of the regular learning rate. Default `1/3`.
    pub ratio: f64,
}

impl Default for WarmupConfig {
    fn default() -> Self {
        Self { iters: 500, ratio: 1.0 / 3.0 }
    }
}

/// Schedule config: a policy and a warm-up. Default: cosine to `1e-3 x` with 500 warm-up
/// iterations from `1/3 x` (the BEVFormer / Sparse4D setting).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    /// The regular policy.
    pub policy: PolicyConfig,
    /// The warm-up.
    pub warmup: WarmupConfig,
}

impl ScheduleConfig {
    /// Builds the schedule for a run of `max_epochs` epochs of `iters_per_epoch` iterations.
    pub fn build(&self, base_lr: f64, iters_per_epoch: u64, max_epochs: u64) -> Result<LrSchedule> {
        if iters_per_epoch == 0 {
            return Err(TrainError::config("schedule", "iters_per_epoch must be > 0"));
        }
        if max_epochs == 0 {
            return Err(TrainError::config("schedule", "max_epochs must be > 0"));
        }
        if !(self.warmup.ratio.is_finite() && self.warmup.ratio >= 0.0 && self.warmup.ratio <= 1.0) {
            return Err(TrainError::config("schedule.warmup.ratio", "must be in [0, 1]"));
        }
        match &self.policy {
            PolicyConfig::Cosine { min_lr_ratio, .. } if !(min_lr_ratio.is_finite() && *min_lr_ratio >= 0.0) => {
                return Err(TrainError::config("schedule.policy.min_lr_ratio", "must be finite and >= 0"));
            }
            PolicyConfig::Step { epochs, gamma } => {
                if !(gamma.is_finite() && *gamma > 0.0) {
                    return Err(TrainError::config("schedule.policy.gamma", "must be finite and > 0"));
                }
                if epochs.windows(2).any(|w| w[0] >= w[1]) {
                    return Err(TrainError::config("schedule.policy.epochs", "must be strictly increasing"));
                }
            }
            _ => {}
        }
        Ok(LrSchedule { base_lr, iters_per_epoch, max_epochs, policy: self.policy.clone(), warmup: self.warmup.clone() })
    }
}

/// An iteration-based learning-rate schedule (built by [`ScheduleConfig::build`]).
#[derive(Clone, Debug)]
pub struct LrSchedule {
    base_lr: f64,
    iters_per_epoch: u64,
    max_epochs: u64,
    policy: PolicyConfig,
    warmup: WarmupConfig,
}

impl LrSchedule {
    /// Total iterations of the run.
    pub fn max_iters(&self) -> u64 {
        self.iters_per_epoch * self.max_epochs
    }

    /// The base learning rate.
    pub fn base_lr(&self) -> f64 {
        self.base_lr
    }

    /// The regular (no warm-up) learning rate at 0-based iteration `iter`.
    pub fn regular_lr(&self, iter: u64) -> f64 {
        let base = self.base_lr;
        let epoch = iter / self.iters_per_epoch;
        match &self.policy {
            PolicyConfig::Constant => base,
            PolicyConfig::Cosine { min_lr_ratio, by_epoch } => {
                let target = base * min_lr_ratio;
                let factor = if *by_epoch {
                    epoch as f64 / self.max_epochs as f64
                } else {
                    iter as f64 / self.max_iters() as f64
                };
                target + 0.5 * (base - target) * ((std::f64::consts::PI * factor).cos() + 1.0)
            }
            PolicyConfig::Step { epochs, gamma } => {
                let k = epochs.iter().filter(|&&s| epoch >= s).count();
                base * gamma.powi(i32::try_from(k).unwrap_or(i32::MAX))
            }
        }
    }

    /// The learning rate at 0-based iteration `iter`, warm-up included.
    pub fn lr(&self, iter: u64) -> f64 {
        let regular = self.regular_lr(iter);
        if iter < self.warmup.iters {
            let k = (1.0 - iter as f64 / self.warmup.iters as f64) * (1.0 - self.warmup.ratio);
            regular * (1.0 - k)
        } else {
            regular
        }
    }
}
