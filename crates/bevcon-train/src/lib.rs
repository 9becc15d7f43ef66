//! The bevcon training engine: AdamW with parameter groups and exportable state, mmcv-style
//! learning-rate schedules, global-norm gradient clipping, atomic checkpoints with exact
//! resume, a generic training loop with non-finite-loss stops, JSONL logging, loss-curve PNGs
//! and progress reporting.
//!
//! The engine is generic over the model: a model plugs in through [`TrainTask`] (named loss
//! terms for a batch, plus optional post-step hook, validation and extra checkpoint state) and
//! its named variables (`Vec<(String, candle_core::Var)>`, e.g. [`named_vars`] of a
//! `candle_nn::VarMap`); data through [`DataSource`]. See `docs/training.md`.

// `u64::is_multiple_of` needs Rust 1.87; the workspace supports 1.85.
#![allow(clippy::manual_is_multiple_of)]
#![warn(missing_docs)]

pub mod checkpoint;
pub mod clip;
pub mod error;
pub mod log;
pub mod optim;
pub mod plot;
pub mod progress;
pub mod schedule;
pub mod trainer;

pub use checkpoint::{Checkpoint, CheckpointConfig, CheckpointManager, TensorMap};
pub use clip::{clip_grad_norm, grad_norm, GradClipConfig};
pub use error::{BoxError, Result, TrainError};
pub use log::{read_jsonl, JsonlLogger, TrainRecord, ValRecord};
pub use optim::{named_vars, AdamW, AdamWConfig, OptimizerState, ParamGroup, ParamGroupsConfig, ParamMoments};
pub use plot::{plot_log, PlotConfig};
pub use progress::{CollectProgress, IndicatifProgress, NoProgress, Progress, RunInfo};
pub use schedule::{LrSchedule, PolicyConfig, ScheduleConfig, WarmupConfig};
pub use trainer::{DataSource, FnTask, LossTerms, StepContext, TrainConfig, TrainSummary, TrainTask, Trainer, ValidationConfig};
