//! `bevcon predict --config C --checkpoint K [--split S] --out results.json`: inference on a
//! split -> a nuScenes results file (global boxes, attributes by the rule of
//! `run::predict`), checked by the eval crate's validating reader.

use anyhow::Result;
use std::path::PathBuf;

use crate::config::RunConfig;
use crate::run::data::open_dataset;
use crate::run::model::{build_inference_model, is_torch_checkpoint, load_torch_checkpoint, load_vars, parse_device, read_model_tensors};
use crate::run::predict::{predict_split, write_validated};

/// Arguments of `bevcon predict`.
#[derive(clap::Args, Debug)]
pub struct PredictArgs {
    /// The run config (the one the checkpoint was trained with, e.g. RUN/config.yaml).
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
    /// The results JSON to write.
    #[arg(long)]
    pub out: PathBuf,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// What a prediction run produced.
#[derive(Debug, Clone)]
pub struct PredictOutcome {
    /// The evaluated split.
    pub split: String,
    /// Samples written.
    pub samples: usize,
    /// Boxes written.
    pub boxes: usize,
}

/// Predicts `split` with the weights of `checkpoint` and writes the validated results file.
pub fn predict_to_file(cfg: &RunConfig, checkpoint: &std::path::Path, split: &str, out: &std::path::Path, quiet: bool) -> Result<PredictOutcome> {
    let device = parse_device(&cfg.train.device)?;
    let nusc = open_dataset(&cfg.data, quiet)?;
    let model = build_inference_model(cfg, &device)?;
    let vars = bevcon_train::named_vars(&model.varmap);
    if is_torch_checkpoint(checkpoint) {
        // a PyTorch / mmdet3d checkpoint: the rules of train.pretrained, with the report
        let report = load_torch_checkpoint(checkpoint, &vars, &device)?;
        println!("weights {} (PyTorch checkpoint):\n{}", checkpoint.display(), report.text().trim_end());
    } else {
        let tensors = read_model_tensors(checkpoint, &device)?;
        load_vars(tensors, &vars, true, &format!("weights {}", checkpoint.display()))?;
    }
    let sub = predict_split(model.detector.as_ref(), model.queue_length, &nusc, cfg, split, &device, !quiet)?;
    let boxes = write_validated(out, &sub)?;
    Ok(PredictOutcome { split: split.to_string(), samples: sub.results.samples.len(), boxes })
}

/// Runs `bevcon predict`.
pub fn run(a: PredictArgs) -> Result<()> {
    let cfg = RunConfig::load(&a.config, &a.set)?.config;
    let split = a.split.clone().unwrap_or_else(|| cfg.eval_split().to_string());
    let o = predict_to_file(&cfg, &a.checkpoint, &split, &a.out, a.quiet)?;
    println!("wrote {}: {} samples of split `{}`, {} boxes (validated)", a.out.display(), o.samples, o.split, o.boxes);
    Ok(())
}
