//! The model side of the CLI: batch glue, the family registry, the training task, inference.
//!
//! - [`batch`]: bevcon-data batches -> bevcon-core tensors on the model's device;
//! - [`family`]: `model.family` -> a built detector (+ EMA twin), one Cargo feature per family;
//! - [`data`]: opening or synthesising the dataset, loaders, the engine's data source;
//! - [`distributed`]: `bevcon train` as one rank of a multi-GPU run (launcher environment, NCCL);
//! - [`launch`]: `bevcon train --gpus N`: the flag, the ranks' command lines, their supervision;
//! - [`task`]: the engine's training task (BEVCon, EMA, checkpoint sets, validation);
//! - [`temporal`]: previous frames for temporal families (BEVFormer's queue);
//! - [`predict`]: inference -> nuScenes results file -> evaluation;
//! - [`render`]: a results file's predictions drawn beside the ground truth (TP / FP / misses);
//! - [`model`]: everything a command builds from a config (device, model, BEVCon, weights).

pub mod batch;
pub mod data;
pub mod distributed;
pub mod family;
pub mod launch;
pub mod model;
pub mod predict;
pub mod render;
pub mod task;
pub mod temporal;
