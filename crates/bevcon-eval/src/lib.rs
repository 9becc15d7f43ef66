//! # bevcon-eval
//!
//! The nuScenes detection evaluation (`detection_cvpr_2019`), natively and with the same
//! numbers as the official devkit 1.2.0 (every output value within 1e-9, NaN where the devkit
//! has NaN; `scripts/eval_parity.py` checks it).
//!
//! Layers, each usable alone:
//! - [`results`]: the submission JSON (validating reader, writer, split selection);
//! - [`loaders`]: ground truth of a split, ego distances, the devkit's box filters;
//! - [`algo`]: the pure algorithm, [`algo::evaluate`] over [`boxes::EvalBoxes`];
//! - [`inspect`]: per-box outcomes of one sample (true / false positive, miss, filtered), for drawing;
//! - [`metrics`]: curves and summary, serialised as the devkit's JSON files;
//! - [`report`]: `metrics_summary.json`, `metrics_details.json`, the console table and the
//!   box-convention warning; [`plots`]: PNG curves;
//! - [`pipeline`]: the whole results-file evaluation ([`evaluate_results_file`]);
//! - [`npy`]: bit-exact ports of the numpy operations the numbers depend on.

pub mod algo;
pub mod boxes;
pub mod config;
pub mod error;
mod fastparse;
pub mod inspect;
pub mod loaders;
pub mod metrics;
pub mod npy;
pub mod pipeline;
pub mod plots;
pub mod pyjson;
pub mod report;
pub mod results;

pub use algo::{accumulate, calc_ap, calc_tp, evaluate, match_sample, SampleMatches};
pub use boxes::{DetectionBox, EvalBoxes};
pub use config::DetectionConfig;
pub use error::{EvalError, Result};
pub use pipeline::{evaluate_results_file, evaluate_submission, EvalOutcome, ResultsFileEval};
pub use metrics::{DetectionMetrics, MetricData, MetricDataList, TpMetric};
