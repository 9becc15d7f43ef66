//! The bevcon training engine: AdamW with parameter groups and exportable state, mmcv-style
//! learning-rate schedules, global-norm gradient clipping, atomic checkpoints with exact
//! resume, a generic training loop with non-finite-loss stops, JSONL logging, loss-curve PNGs
//! and progress reporting.
//!
//! The engine is generic over the model: a model plugs in through [`TrainTask`] (named loss
//! terms for a batch, plus optional post-step hook, validation and extra checkpoint state) and
//! its named variables (`Vec<(String, candle_core::Var)>`, e.g. [`named_vars`] of a
//! `candle_nn::VarMap`); data through [`DataSource`]. See `docs/training.md`.
//!
//! ```
//! use bevcon_train::{BoxError, DataSource, LossTerms, NoProgress, StepContext, TrainConfig, TrainTask, Trainer};
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{Init, VarBuilder, VarMap};
//!
//! /// Batches addressable by (epoch, step): here 4 fixed batches of 2 rows.
//! struct Data { xs: Tensor, ys: Tensor, pos: usize }
//! impl DataSource for Data {
//!     type Batch = (Tensor, Tensor);
//!     fn batches_per_epoch(&self) -> u64 { 4 }
//!     fn seek(&mut self, _epoch: u64, step: u64) -> Result<(), BoxError> { self.pos = step as usize; Ok(()) }
//!     fn next_batch(&mut self) -> Result<Self::Batch, BoxError> {
//!         let b = (self.xs.narrow(0, 2 * self.pos, 2)?, self.ys.narrow(0, 2 * self.pos, 2)?);
//!         self.pos += 1;
//!         Ok(b)
//!     }
//! }
//!
//! /// The model side: named loss terms for a batch.
//! struct Model { w: Tensor }
//! impl TrainTask for Model {
//!     type Batch = (Tensor, Tensor);
//!     fn losses(&self, (x, y): &Self::Batch, _ctx: &StepContext) -> Result<LossTerms, BoxError> {
//!         let det = (x.matmul(&self.w)? - y)?.sqr()?.mean_all()?;
//!         let reg = self.w.sqr()?.sum_all()?;
//!         Ok(LossTerms::new().with("det", det).with_weighted("reg", 1e-3, reg))
//!     }
//! }
//!
//! fn main() -> Result<(), Box<dyn std::error::Error>> {
//!     let dev = Device::Cpu;
//!     let varmap = VarMap::new();
//!     let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
//!     let w = vb.get_with_hints((3, 1), "head.w", Init::Const(0.0))?;
//!     let xs = Tensor::arange(0f32, 24f32, &dev)?.reshape((8, 3))?.affine(0.1, 0.0)?;
//!     let ys = xs.sum_keepdim(1)?;
//!
//!     let config: TrainConfig = serde_json::from_str(
//!         // one parameter group: this model has no `img_backbone.` (a prefix matching nothing is an error)
//!         r#"{"epochs": 3, "optimizer": {"lr": 0.05, "groups": {"backbone_prefixes": []}}, "schedule": {"warmup": {"iters": 2}},
//!             "checkpoint": {"every_n_steps": 4, "keep_last": 2}}"#,
//!     )?;
//!     let run = tempfile::tempdir()?;
//!     let mut trainer = Trainer::new(config, bevcon_train::named_vars(&varmap), Model { w }, Data { xs, ys, pos: 0 })?
//!         .with_checkpoint_dir(run.path().join("checkpoints"))?
//!         .with_log_file(run.path().join("train.jsonl"))?
//!         .with_config_text("the resolved config");
//!     trainer.resume_latest()?; // no-op on a fresh run
//!     let summary = trainer.run(&mut NoProgress)?; // or IndicatifProgress::new()
//!     assert_eq!(summary.steps, 12);
//!     bevcon_train::plot_log(&run.path().join("train.jsonl"), &run.path().join("loss.png"), &Default::default())?;
//!     Ok(())
//! }
//! ```

// `u64::is_multiple_of` needs Rust 1.87; the workspace supports 1.85.
#![allow(clippy::manual_is_multiple_of)]
#![warn(missing_docs)]

pub mod checkpoint;
pub mod clip;
pub mod distributed;
pub mod error;
pub mod gradstats;
pub mod init;
pub mod log;
pub mod optim;
pub mod plot;
pub mod precision;
pub mod progress;
pub mod schedule;
pub mod trainer;

pub use checkpoint::{Checkpoint, CheckpointConfig, CheckpointManager, TensorMap};
pub use clip::{clip_grad_norm, grad_norm, GradClipConfig};
pub use distributed::{DistEnv, GradReducer, LocalReducer, SingleRank};
pub use error::{BoxError, Result, TrainError};
pub use gradstats::{branch_gradients, GradComparison, GradReport, GroupRow};
pub use init::{seeded_var_builder, SeededVarMap};
pub use log::{read_jsonl, JsonlLogger, TrainRecord, ValRecord};
pub use optim::{named_vars, AdamW, AdamWConfig, OptimizerState, ParamGroup, ParamGroupsConfig, ParamMoments};
pub use plot::{plot_log, plot_panels, Panel, PlotConfig};
pub use precision::{DynamicLossScale, LossScaleConfig, MasterWeights, Precision, ScaleDecision};
pub use progress::{CollectProgress, IndicatifProgress, NoProgress, Progress, RunInfo};
pub use schedule::{LrSchedule, PolicyConfig, ScheduleConfig, WarmupConfig};
pub use trainer::{DataSource, FnTask, LossTerms, StepContext, TrainConfig, TrainSummary, TrainTask, Trainer, ValidationConfig, WORLD_SIZE_STATE_KEY};

/// The Rust examples of `docs/training.md`, compiled by `cargo test --doc`.
#[cfg(doctest)]
#[doc = include_str!("../../../docs/training.md")]
pub struct TrainingMdDoctests;
