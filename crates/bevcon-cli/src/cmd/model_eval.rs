//! The model mode of `bevcon eval`: `--config C --checkpoint K [--split S] --out DIR` =
//! predict + evaluate, writing `DIR/results_nusc.json`, `DIR/metrics_summary.json`,
//! `DIR/metrics_details.json`, `DIR/plots/` and `DIR/metrics.json` ({"split", "nds", "map"}),
//! and with `--renders K` K samples drawn with their predictions in `DIR/renders/`.
//!
//! `cmd/eval.rs` selects this mode when `--checkpoint` is given; [`evaluate_model`] is the
//! library-style entry.

use anyhow::{Context, Result};
use bevcon_eval::pipeline::outcome_text;
use bevcon_eval::EvalOutcome;
use std::path::{Path, PathBuf};

use crate::cmd::predict::predict_to_file;
use crate::config::RunConfig;
use crate::run::data::open_dataset;
use crate::run::predict::{eval_config, evaluate_file};

/// Arguments of the model mode.
#[derive(clap::Args, Debug)]
pub struct ModelEvalArgs {
    /// The run config (e.g. RUN/config.yaml).
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config value: KEY.PATH=VALUE (VALUE is YAML), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Weights: a run folder, a checkpoint root, a step-* folder, a model .safetensors, or a
    /// PyTorch / mmdet3d checkpoint (.pth) with the model's names.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The split (default: eval.split, else data.val_split).
    #[arg(long)]
    pub split: Option<String>,
    /// Output folder: results_nusc.json, metrics_summary.json, metrics_details.json, plots/,
    /// metrics.json.
    #[arg(long)]
    pub out: PathBuf,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Samples drawn with their predictions into OUT/renders/ (0: none).
    #[arg(long, default_value_t = 0)]
    pub renders: usize,
}

/// Predicts `split` with the checkpoint's weights, evaluates, and writes everything into `out`.
pub fn evaluate_model(cfg: &RunConfig, checkpoint: &Path, split: &str, out: &Path, quiet: bool) -> Result<EvalOutcome> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let results = out.join("results_nusc.json");
    predict_to_file(cfg, checkpoint, split, &results, quiet)?;
    let nusc = open_dataset(&cfg.data, true)?;
    let outcome = evaluate_file(&nusc, &results, split, &eval_config(&cfg.eval.config)?, out, cfg.eval.plots)?;
    let metrics = serde_json::json!({"split": split, "checkpoint": checkpoint.display().to_string(), "nds": outcome.metrics.nd_score(), "map": outcome.metrics.mean_ap()});
    let mpath = out.join("metrics.json");
    std::fs::write(&mpath, serde_json::to_string_pretty(&metrics)?).with_context(|| format!("writing {}", mpath.display()))?;
    Ok(outcome)
}

/// Runs the model mode of `bevcon eval`.
pub fn run(a: ModelEvalArgs) -> Result<()> {
    let cfg = RunConfig::load(&a.config, &a.set)?.config;
    let split = a.split.clone().unwrap_or_else(|| cfg.eval_split().to_string());
    let o = evaluate_model(&cfg, &a.checkpoint, &split, &a.out, a.quiet)?;
    if a.renders > 0 {
        let nusc = open_dataset(&cfg.data, true)?;
        crate::cmd::eval::write_renders(&nusc, &a.out.join("results_nusc.json"), &eval_config(&cfg.eval.config)?, a.renders, &a.out)?;
    }
    print!("{}", outcome_text(&o));
    println!("NDS {:.4}, mAP {:.4} on `{split}`; saved to {}", o.metrics.nd_score(), o.metrics.mean_ap(), a.out.display());
    Ok(())
}
