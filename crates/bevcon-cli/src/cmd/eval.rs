//! `bevcon eval`: evaluates a nuScenes detection results file (detection_cvpr_2019 or a
//! devkit-format config) with the same numbers as the official devkit.
//!
//! The results-file mode lives in [`evaluate_results`], callable on its own (a model mode can
//! write a results file, or build a `Submission`, and reuse it).

use anyhow::{bail, Context, Result};
use bevcon_data::NuScenes;
use bevcon_eval::pipeline::outcome_text;
use bevcon_eval::{DetectionConfig, EvalOutcome, ResultsFileEval};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `bevcon eval`. Two modes:
/// - results file: `--results R --dataroot D --version V --split S --out DIR [--config devkit.json]`;
/// - model: `--config RUN.yaml --checkpoint K [--split S] --out DIR [--set k=v ...]` (predict
///   with the checkpoint's weights, then evaluate).
///
/// The mode is chosen by `--checkpoint`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Results-file mode: the results JSON ({"meta": ..., "results": {sample_token: [box,
    /// ...]}}), ours or any other tool's.
    #[arg(long)]
    pub results: Option<PathBuf>,
    /// Results-file mode: the dataset root (holding VERSION/).
    #[arg(long)]
    pub dataroot: Option<PathBuf>,
    /// Results-file mode: the version folder name, e.g. v1.0-trainval, v1.0-mini.
    #[arg(long, default_value = "v1.0-trainval")]
    pub version: String,
    /// The evaluated split: a predefined name (val, mini_val, ...) or a name in
    /// DATAROOT/VERSION/splits.json. Default: `val` (results-file mode), the config's eval split
    /// (model mode).
    #[arg(long)]
    pub split: Option<String>,
    /// Output folder: metrics_summary.json, metrics_details.json, plots/ (model mode also
    /// results_nusc.json and metrics.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Results-file mode: a devkit-format evaluation config JSON (default: the built-in
    /// detection_cvpr_2019). Model mode: the run config YAML (e.g. RUN/config.yaml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Model mode: the weights (a run folder, a checkpoint root, a step-* folder or a model
    /// .safetensors).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Model mode: override a run-config value, KEY.PATH=VALUE (VALUE is YAML); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Model mode: no progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Results-file mode: skip the PNG plots.
    #[arg(long)]
    pub no_plots: bool,
    /// Also draw K samples, spread evenly over the evaluated results, with their predictions
    /// beside the ground truth into OUT/renders/ (score >= 0.3; true / false positives and
    /// misses at 2 m; as `bevcon render --samples K`). Default 0: none.
    #[arg(long, default_value_t = 0)]
    pub renders: usize,
}

/// Runs `bevcon eval` in the mode its arguments select.
pub fn run(a: EvalArgs) -> Result<()> {
    if let Some(checkpoint) = &a.checkpoint {
        if a.results.is_some() || a.dataroot.is_some() {
            bail!("bevcon eval: --checkpoint (model mode) takes the dataset from --config; drop --results/--dataroot");
        }
        let Some(config) = &a.config else {
            bail!("bevcon eval: --checkpoint needs --config RUN.yaml (the run config the model was trained with)");
        };
        return crate::cmd::model_eval::run(crate::cmd::model_eval::ModelEvalArgs {
            config: config.clone(),
            set: a.set.clone(),
            checkpoint: checkpoint.clone(),
            split: a.split.clone(),
            out: a.out.clone(),
            quiet: a.quiet,
            renders: a.renders,
        });
    }
    if !a.set.is_empty() {
        bail!("bevcon eval: --set applies to the model mode (with --checkpoint) only");
    }
    let (Some(results), Some(dataroot)) = (&a.results, &a.dataroot) else {
        bail!("bevcon eval: give --results R --dataroot D (results-file mode) or --config RUN.yaml --checkpoint K (model mode)");
    };
    let split = a.split.clone().unwrap_or_else(|| "val".to_string());
    let start = Instant::now();
    let outcome = evaluate_results(results, dataroot, &a.version, &split, &a.out, a.config.as_deref(), !a.no_plots)?;
    print!("{}", outcome_text(&outcome));
    println!("Total time (load + evaluate + write): {:.2}s", start.elapsed().as_secs_f64());
    println!("Saved metrics to {}", a.out.display());
    if let Some(w) = &outcome.warning {
        eprintln!("{w}");
    }
    if outcome.outside_split > 0 {
        eprintln!(
            "warning: {} sample(s) of {} are not in split `{split}` and were not evaluated (is --split right?)",
            outcome.outside_split,
            results.display()
        );
    }
    if a.renders > 0 {
        let cfg = detection_config(a.config.as_deref())?;
        let nusc = NuScenes::open(dataroot, &a.version).with_context(|| format!("opening {}/{}", dataroot.display(), a.version))?;
        write_renders(&nusc, results, &cfg, a.renders, &a.out)?;
    }
    Ok(())
}

/// `eval --renders K`: K samples of the results drawn into `out/renders/` (see
/// [`crate::run::render::write_gallery`]); prints one line per file.
pub fn write_renders(nusc: &NuScenes, results: &Path, cfg: &DetectionConfig, k: usize, out: &Path) -> Result<()> {
    let boxes = read_results_for(results, cfg)?;
    let judge = crate::run::render::RenderJudge::new(cfg.clone());
    for (p, r) in crate::run::render::write_gallery(nusc, &boxes, k, &out.join("renders"), &judge)? {
        println!("{}", crate::run::render::describe(&p, &r));
    }
    Ok(())
}

/// The evaluation config: a devkit-format JSON file, or detection_cvpr_2019 (`None`).
pub fn detection_config(path: Option<&Path>) -> Result<DetectionConfig> {
    match path {
        Some(p) => {
            let bytes = std::fs::read(p).with_context(|| format!("reading config {}", p.display()))?;
            DetectionConfig::from_json(&bytes).with_context(|| format!("config {}", p.display()))
        }
        None => Ok(DetectionConfig::cvpr_2019()),
    }
}

/// Reads and validates a results file with the config's box limit per sample.
pub fn read_results_for(path: &Path, cfg: &DetectionConfig) -> Result<bevcon_eval::EvalBoxes> {
    let sub = bevcon_eval::results::read_results(path, cfg.max_boxes()).with_context(|| format!("reading results {}", path.display()))?;
    Ok(sub.results)
}

/// The results-file mode: opens `dataroot/version`, evaluates `results` on `split` with the
/// config (a devkit-format JSON file, or detection_cvpr_2019), writes the outputs into `out`
/// (plots if `plots`), and returns the outcome. Prints nothing.
pub fn evaluate_results(
    results: &Path,
    dataroot: &Path,
    version: &str,
    split: &str,
    out: &Path,
    config: Option<&Path>,
    plots: bool,
) -> Result<EvalOutcome> {
    let cfg = detection_config(config)?;
    if !results.is_file() {
        bail!("results file {} does not exist", results.display());
    }
    let dir = dataroot.join(version);
    if !dir.is_dir() {
        bail!("{} is not a folder (is --dataroot/--version right?)", dir.display());
    }
    let nusc = NuScenes::open(dataroot, version)
        .with_context(|| format!("opening {}/{}", dataroot.display(), version))?;
    let job = ResultsFileEval {
        results: results.to_path_buf(),
        split: split.to_string(),
        cfg,
        out_dir: out.to_path_buf(),
        plots,
    };
    bevcon_eval::evaluate_results_file(&nusc, &job)
        .with_context(|| format!("evaluating {} on split {split}", results.display()))
}
