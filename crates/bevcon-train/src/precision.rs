//! Mixed precision: the compute dtype of the forward and backward, f32 master weights, and
//! dynamic loss scaling for f16.
//!
//! With [`Precision::Bf16`] or [`Precision::F16`] the model's floating variables are built in
//! the compute dtype (its "working" weights); the engine keeps an f32 **master** copy of each
//! ([`MasterWeights`]), which the optimizer updates and checkpoints store. A step: forward and
//! backward on the working weights (with f16, of the loss times the current loss scale); each
//! micro-batch's gradients cast to f32 onto the masters; the step's mean gradient divided by the
//! scale; the norm (clipping) in f32; when it is not finite and loss scaling is on, the step is
//! **skipped** (no optimizer update, the scale backs off), otherwise the optimizer steps the
//! masters and they are cast back into the working weights. Variables that are already f32 (or
//! integer) are their own master. bf16 has f32's exponent range, so it runs without scaling
//! (as PyTorch's autocast does); f16 needs it.
//!
//! The engine itself runs on any device (the tests run f16 on the CPU, slowly); the CLI accepts
//! `bf16` / `f16` only on CUDA ([`Precision::check_device`]; its tests lift that on the CPU with
//! the test-only `BEVCON_TEST_HALF_ON_CPU`).

use crate::error::{Result, TrainError};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Var};
use serde::{Deserialize, Serialize};

/// The compute precision of training (`train.precision`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Everything in f32 (the default; the only one on the CPU).
    #[default]
    F32,
    /// Forward and backward in bfloat16, f32 master weights, no loss scaling.
    Bf16,
    /// Forward and backward in float16, f32 master weights, dynamic loss scaling.
    F16,
}

impl Precision {
    /// The dtype of the working weights and activations.
    pub fn compute_dtype(self) -> DType {
        match self {
            Precision::F32 => DType::F32,
            Precision::Bf16 => DType::BF16,
            Precision::F16 => DType::F16,
        }
    }

    /// Whether the loss is scaled (f16 only).
    pub fn loss_scaling(self) -> bool {
        self == Precision::F16
    }

    /// The config spelling (`f32`, `bf16`, `f16`).
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::F16 => "f16",
        }
    }

    /// Whether `device` trains in this precision: f32 everywhere, bf16 / f16 only on CUDA (the
    /// CPU kernels are f32 / f64, and half on the CPU is slower than f32, not faster). The
    /// error names `key` (e.g. `train.precision`).
    pub fn check_device(self, device: &Device, key: &str) -> Result<()> {
        if self == Precision::F32 || device.is_cuda() {
            return Ok(());
        }
        let on = if device.is_cpu() { "cpu" } else { "this device" };
        Err(TrainError::config(
            key.to_string(),
            format!("`{}` needs a CUDA device (train.device: cuda:N); on {on} only `f32` is accepted", self.as_str()),
        ))
    }
}

/// Dynamic loss scaling (`train.loss_scale`, used with `precision: f16`): PyTorch's
/// `GradScaler` rule. The loss is multiplied by `scale` before the backward pass and the
/// gradients divided by it; a step whose gradient is not finite is skipped and the scale
/// multiplied by `backoff_factor`; after `growth_interval` finite steps in a row it is
/// multiplied by `growth_factor`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossScaleConfig {
    /// The first scale. Default `65536` (2^16, PyTorch's).
    pub init_scale: f64,
    /// Growth after `growth_interval` finite steps. Default `2`.
    pub growth_factor: f64,
    /// Back-off on a non-finite gradient. Default `0.5`.
    pub backoff_factor: f64,
    /// Finite steps in a row before the scale grows. Default `2000`.
    pub growth_interval: u64,
    /// A skip that would take the scale below this stops training with a non-finite-gradient
    /// error (the gradient is not finite at any scale: divergence, not overflow). Default
    /// `2^-24`.
    pub min_scale: f64,
}

impl Default for LossScaleConfig {
    fn default() -> Self {
        Self { init_scale: 65536.0, growth_factor: 2.0, backoff_factor: 0.5, growth_interval: 2000, min_scale: 1.0 / 16_777_216.0 }
    }
}

impl LossScaleConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.init_scale) {
            return Err(TrainError::config("loss_scale.init_scale", "must be finite and > 0"));
        }
        if !(self.growth_factor.is_finite() && self.growth_factor >= 1.0) {
            return Err(TrainError::config("loss_scale.growth_factor", "must be finite and >= 1"));
        }
        if !(pos(self.backoff_factor) && self.backoff_factor < 1.0) {
            return Err(TrainError::config("loss_scale.backoff_factor", "must be in (0, 1)"));
        }
        if self.growth_interval == 0 {
            return Err(TrainError::config("loss_scale.growth_interval", "must be > 0"));
        }
        if !pos(self.min_scale) || self.min_scale > self.init_scale {
            return Err(TrainError::config("loss_scale.min_scale", "must be > 0 and <= init_scale"));
        }
        Ok(())
    }
}

/// What the scaler decided for a step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScaleDecision {
    /// The gradient is finite: the optimizer steps.
    Apply,
    /// The gradient overflowed: no update this step; the scale was backed off.
    Skip,
    /// It overflowed and the scale would fall below `min_scale`: stop.
    Diverged,
}

/// The dynamic loss scale's state (checkpointed, so a resumed run scales as the uninterrupted
/// one did).
#[derive(Clone, Debug, PartialEq)]
pub struct DynamicLossScale {
    config: LossScaleConfig,
    scale: f64,
    good_steps: u64,
    skipped: u64,
}

/// Name of the scaler's state in a checkpoint's `rng` map (the engine's own; tasks never see
/// it).
pub const LOSS_SCALE_STATE_KEY: &str = "bevcon_train.loss_scale";

impl DynamicLossScale {
    /// At `config.init_scale`.
    pub fn new(config: LossScaleConfig) -> Result<Self> {
        config.validate()?;
        let scale = config.init_scale;
        Ok(Self { config, scale, good_steps: 0, skipped: 0 })
    }

    /// The current scale.
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Steps skipped so far.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// Finite steps since the last growth or skip.
    pub fn good_steps(&self) -> u64 {
        self.good_steps
    }

    /// Updates the scale after a step whose (unscaled) gradient norm was `grad_finite` or not.
    pub fn update(&mut self, grad_finite: bool) -> ScaleDecision {
        if grad_finite {
            self.good_steps += 1;
            if self.good_steps >= self.config.growth_interval {
                self.good_steps = 0;
                let grown = self.scale * self.config.growth_factor;
                // f16's gradients cannot use more than its range; beyond f32's the product overflows.
                if grown.is_finite() && grown <= f32::MAX as f64 {
                    self.scale = grown;
                }
            }
            return ScaleDecision::Apply;
        }
        self.good_steps = 0;
        self.skipped += 1;
        let backed = self.scale * self.config.backoff_factor;
        if backed < self.config.min_scale {
            return ScaleDecision::Diverged;
        }
        self.scale = backed;
        ScaleDecision::Skip
    }

    /// The state as bytes: scale (f64), good steps, skipped (u64), little-endian.
    pub fn state_bytes(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(24);
        b.extend_from_slice(&self.scale.to_le_bytes());
        b.extend_from_slice(&self.good_steps.to_le_bytes());
        b.extend_from_slice(&self.skipped.to_le_bytes());
        b
    }

    /// Restores [`DynamicLossScale::state_bytes`].
    pub fn load_state_bytes(&mut self, b: &[u8]) -> Result<()> {
        let word = |i: usize| -> Option<[u8; 8]> { b.get(8 * i..8 * i + 8)?.try_into().ok() };
        let (Some(s), Some(g), Some(k), 24) = (word(0), word(1), word(2), b.len()) else {
            return Err(TrainError::config("loss_scale", format!("the checkpoint's loss-scale state has {} bytes, expected 24", b.len())));
        };
        let scale = f64::from_le_bytes(s);
        if !(scale.is_finite() && scale > 0.0) {
            return Err(TrainError::config("loss_scale", format!("the checkpoint's loss scale {scale} is not finite and > 0")));
        }
        self.scale = scale;
        self.good_steps = u64::from_le_bytes(g);
        self.skipped = u64::from_le_bytes(k);
        Ok(())
    }
}

/// f32 master copies of a model's low-precision variables.
///
/// A variable that the forward updates itself rather than the optimizer (BatchNorm running
/// statistics) must not be in the compute dtype: it would get a master too, which never sees
/// the forward's updates, and [`MasterWeights::sync_to_working`] would overwrite them with it
/// after every step (and checkpoints, which store the masters, would keep its initial value).
/// The layers crate builds such variables in f32, their own masters.
#[derive(Debug)]
pub struct MasterWeights {
    compute: DType,
    /// (working variable, its f32 master) for every variable in the compute dtype.
    pairs: Vec<(Var, Var)>,
}

impl MasterWeights {
    /// Masters for every variable of `vars` in `compute` (when `compute` is not f32); returns
    /// them with the list the optimizer and checkpoints use: the same names, each variable
    /// replaced by its master (f32 and integer variables by themselves). Any other floating
    /// dtype is an error: a model built in f16 cannot train in bf16.
    pub fn new(vars: &[(String, Var)], compute: DType) -> Result<(Self, Vec<(String, Var)>)> {
        let mut pairs = Vec::new();
        let mut masters = Vec::with_capacity(vars.len());
        for (name, v) in vars {
            let dt = v.dtype();
            if dt == compute && compute != DType::F32 {
                let m = Var::from_tensor(&v.as_tensor().to_dtype(DType::F32)?)?;
                pairs.push((v.clone(), m.clone()));
                masters.push((name.clone(), m));
            } else if dt == DType::F32 || dt == DType::F64 || !dt.is_float() {
                masters.push((name.clone(), v.clone()));
            } else {
                return Err(TrainError::config(
                    "precision",
                    format!("variable `{name}` is {dt:?}, but the compute precision is {compute:?} (build the model in the compute dtype or f32)"),
                ));
            }
        }
        Ok((Self { compute, pairs }, masters))
    }

    /// The compute dtype.
    pub fn compute_dtype(&self) -> DType {
        self.compute
    }

    /// Variables that have a master.
    pub fn len(&self) -> usize {
        self.pairs.len()
    }

    /// Whether no variable has one.
    pub fn is_empty(&self) -> bool {
        self.pairs.is_empty()
    }

    /// Moves the working variables' gradients in `grads` onto their masters, cast to f32 (still
    /// scaled: the trainer divides every optimised gradient by the loss scale and the number of
    /// micro-batches in one multiplication, in f32).
    pub fn to_master_grads(&self, grads: &mut GradStore) -> Result<()> {
        for (w, m) in &self.pairs {
            if let Some(g) = grads.remove(w.as_tensor()) {
                grads.insert(m.as_tensor(), g.to_dtype(DType::F32)?);
            }
        }
        Ok(())
    }

    /// Casts every master into its working variable (after an optimizer step or a restore).
    pub fn sync_to_working(&self) -> Result<()> {
        for (w, m) in &self.pairs {
            w.set(&m.as_tensor().to_dtype(self.compute)?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Tensor;

    #[test]
    fn precision_parses_and_checks_the_device() {
        let p: Precision = serde_json::from_str("\"bf16\"").unwrap();
        assert_eq!(p, Precision::Bf16);
        assert_eq!(serde_json::from_str::<Precision>("\"f16\"").unwrap().compute_dtype(), DType::F16);
        assert!(serde_json::from_str::<Precision>("\"fp16\"").is_err());
        assert_eq!(Precision::default(), Precision::F32);
        Precision::F32.check_device(&Device::Cpu, "train.precision").unwrap();
        let e = Precision::Bf16.check_device(&Device::Cpu, "train.precision").unwrap_err().to_string();
        assert!(e.contains("train.precision") && e.contains("bf16") && e.contains("cuda"), "{e}");
    }

    #[test]
    fn scale_rule_is_gradscalers() {
        let cfg = LossScaleConfig { init_scale: 8.0, growth_interval: 3, ..Default::default() };
        let mut s = DynamicLossScale::new(cfg).unwrap();
        assert_eq!(s.update(true), ScaleDecision::Apply);
        assert_eq!(s.update(true), ScaleDecision::Apply);
        assert_eq!(s.scale(), 8.0);
        assert_eq!(s.update(true), ScaleDecision::Apply);
        assert_eq!(s.scale(), 16.0, "grows after growth_interval finite steps");
        assert_eq!(s.update(true), ScaleDecision::Apply);
        assert_eq!(s.update(false), ScaleDecision::Skip);
        assert_eq!((s.scale(), s.good_steps(), s.skipped()), (8.0, 0, 1), "backs off and restarts the count");
        let bytes = s.state_bytes();
        let mut r = DynamicLossScale::new(LossScaleConfig::default()).unwrap();
        r.load_state_bytes(&bytes).unwrap();
        assert_eq!(r.scale(), 8.0);
        assert_eq!(r.skipped(), 1);
        assert!(r.load_state_bytes(&bytes[..16]).is_err());
        let mut tiny = DynamicLossScale::new(LossScaleConfig { init_scale: 1.0, min_scale: 0.5, ..Default::default() }).unwrap();
        assert_eq!(tiny.update(false), ScaleDecision::Skip);
        assert_eq!(tiny.update(false), ScaleDecision::Diverged);
        assert!(LossScaleConfig { backoff_factor: 1.0, ..Default::default() }.validate().is_err());
    }

    #[test]
    fn masters_take_cast_unscaled_gradients_and_write_back() {
        let w = Var::from_tensor(&Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap().to_dtype(DType::F16).unwrap()).unwrap();
        let b = Var::new(&[0.5f32], &Device::Cpu).unwrap();
        let vars = vec![("w".to_string(), w.clone()), ("b".to_string(), b.clone())];
        let (mw, masters) = MasterWeights::new(&vars, DType::F16).unwrap();
        assert_eq!(mw.len(), 1);
        assert_eq!(masters[0].1.dtype(), DType::F32);
        assert_eq!(masters[1].1.as_tensor().id(), b.as_tensor().id(), "f32 variables are their own master");
        // loss = scale * (sum(w^2) + b)
        let scale = 4.0;
        let loss = ((w.as_tensor().sqr().unwrap().sum_all().unwrap().to_dtype(DType::F32).unwrap() + b.as_tensor().sum_all().unwrap()).unwrap() * scale).unwrap();
        let mut grads = loss.backward().unwrap();
        mw.to_master_grads(&mut grads).unwrap();
        assert!(grads.get(w.as_tensor()).is_none());
        let gm = grads.get(masters[0].1.as_tensor()).unwrap();
        assert_eq!(gm.dtype(), DType::F32);
        assert_eq!(gm.to_vec1::<f32>().unwrap(), vec![8.0, 16.0], "2 w, times the scale");
        masters[0].1.set(&Tensor::new(&[3.0f32, -1.0], &Device::Cpu).unwrap()).unwrap();
        mw.sync_to_working().unwrap();
        assert_eq!(w.as_tensor().to_dtype(DType::F32).unwrap().to_vec1::<f32>().unwrap(), vec![3.0, -1.0]);
        let bad = vec![("x".to_string(), Var::from_tensor(&Tensor::zeros(2, DType::BF16, &Device::Cpu).unwrap()).unwrap())];
        assert!(MasterWeights::new(&bad, DType::F16).is_err());
    }
}
