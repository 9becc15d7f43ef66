//! The engine's [`TrainTask`] for any family: BEVCon around the detector (exactly the
//! detector's losses when BEVCon is off), the EMA update after each optimizer step, the EMA
//! twin as the checkpoint's named set `ema`, and periodic validation (predict on the validation
//! split + evaluation -> NDS / mAP). Each step's forwards run in a seeded dropout scope keyed
//! by (`seed`, step), so dropout masks repeat exactly across runs and resumes.

use anyhow::Context;
use bevcon_core::bevcon::{Bevcon, PairView};
use bevcon_data::NuScenes;
use bevcon_eval::DetectionConfig;
use bevcon_train::{BoxError, LossTerms, StepContext, TensorMap, TrainTask};
use candle_core::Device;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::Arc;

use super::batch::DeviceBatch;
use super::predict::{evaluate_file, predict_split, write_validated};
use super::family::FamilyDetector;
use crate::config::RunConfig;

/// The checkpoint set name of the EMA twin.
pub const EMA_SET: &str = "ema";

/// Periodic validation: where and how.
pub struct Validator {
    /// The dataset.
    pub nusc: Arc<NuScenes>,
    /// The resolved run config.
    pub config: RunConfig,
    /// The evaluated split.
    pub split: String,
    /// The evaluation config.
    pub eval: DetectionConfig,
    /// Outputs go to `dir/step-XXXXXXXXXX/` (`results_nusc.json`, `metrics_summary.json`, ...).
    pub dir: PathBuf,
    /// The model's device.
    pub device: Device,
    /// Frames of the family's temporal queue (1 = single frame).
    pub queue_length: usize,
}

/// Detector + BEVCon as a training task.
pub struct DetectorTask {
    /// The detector (online branch).
    pub detector: Box<dyn FamilyDetector>,
    /// BEVCon (its contrast modules and EMA twin; nothing when off).
    pub bevcon: Bevcon,
    /// Periodic validation, if configured.
    pub validator: Option<Validator>,
    /// The dropout seed ([`RunConfig::model_seed`]).
    pub seed: u64,
}

impl TrainTask for DetectorTask {
    type Batch = DeviceBatch;

    fn losses(&self, batch: &DeviceBatch, ctx: &StepContext) -> Result<LossTerms, BoxError> {
        if ctx.micro_batch == 0 {
            return self.micro_losses(batch, ctx);
        }
        // A later micro-batch of the step: the BatchNorm running statistics follow micro-batch 0
        // alone, whichever thread finishes first.
        bevcon_kernels::without_running_updates(|| self.micro_losses(batch, ctx))
    }

    fn after_step(&mut self, _ctx: &StepContext) -> Result<(), BoxError> {
        Ok(self.bevcon.after_step()?)
    }

    fn validate(&mut self, ctx: &StepContext) -> Result<Option<Vec<(String, f64)>>, BoxError> {
        let Some(v) = &self.validator else { return Ok(None) };
        let dir = v.dir.join(format!("step-{:010}", ctx.step));
        let sub = predict_split(self.detector.as_ref(), v.queue_length, &v.nusc, &v.config, &v.split, &v.device, false)
            .with_context(|| format!("validation after step {} of the run (1 = the first): predicting split `{}`", ctx.step, v.split))?;
        let results = dir.join("results_nusc.json");
        write_validated(&results, &sub)?;
        let outcome = evaluate_file(&v.nusc, &results, &v.split, &v.eval, &dir, false)?;
        Ok(Some(vec![("nds".into(), outcome.metrics.nd_score()), ("map".into(), outcome.metrics.mean_ap())]))
    }

    fn extra_state(&self) -> Result<BTreeMap<String, TensorMap>, BoxError> {
        let mut sets = BTreeMap::new();
        if let Some(ema) = self.bevcon.ema() {
            sets.insert(EMA_SET.to_string(), ema.named_tensors()?.into_iter().collect());
        }
        Ok(sets)
    }

    fn load_extra_state(&mut self, sets: &BTreeMap<String, TensorMap>) -> Result<(), BoxError> {
        if let Some(k) = sets.keys().find(|k| k.as_str() != EMA_SET) {
            return Err(format!("the checkpoint has an extra set `{k}` this run does not know").into());
        }
        match (self.bevcon.ema(), sets.get(EMA_SET)) {
            (Some(ema), Some(set)) => {
                let map: HashMap<String, candle_core::Tensor> = set.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
                Ok(ema.load_named(&map)?)
            }
            (Some(_), None) => Err("BEVCon is on but the checkpoint has no EMA twin (set `ema`): it was written by a run without BEVCon".into()),
            (None, Some(_)) => Err("the checkpoint has an EMA twin (set `ema`) but BEVCon is off in this config".into()),
            (None, None) => Ok(()),
        }
    }
}

impl DetectorTask {
    /// The terms of one micro-batch. Every dropout call of its forwards (both views) draws from
    /// (dropout seed, step, call), where the dropout seed is `seed` for micro-batch 0 (so one
    /// micro-batch a step is exactly the run without them) and a distinct mix of `seed` and
    /// the index for the others.
    fn micro_losses(&self, batch: &DeviceBatch, ctx: &StepContext) -> Result<LossTerms, BoxError> {
        let seed = match ctx.micro_batch {
            0 => self.seed,
            k => self.seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        };
        let _dropout = bevcon_layers::dropout::seeded_dropout(seed, ctx.step);
        let a = batch.views.first().ok_or("a batch without views")?;
        // With BEVCon off the pipeline yields one view, and `Bevcon::losses` only uses view a.
        let b = batch.views.get(1).unwrap_or(a);
        let va = PairView { input: &a.input, targets: &a.targets, boxes2d: &a.boxes2d };
        let vb = PairView { input: &b.input, targets: &b.targets, boxes2d: &b.boxes2d };
        let progress = ctx.step as f64 / ctx.total_steps.max(1) as f64;
        let out = self.bevcon.losses_at(self.detector.detector(), &va, &vb, progress)?;
        Ok(LossTerms::from(out.terms.terms).with_logs(out.logs))
    }
}
