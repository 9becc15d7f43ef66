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

/// Arguments of `bevcon eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// The results JSON ({"meta": ..., "results": {sample_token: [box, ...]}}), ours or any
    /// other tool's.
    #[arg(long)]
    pub results: PathBuf,
    /// The dataset root (holding VERSION/).
    #[arg(long)]
    pub dataroot: PathBuf,
    /// The version folder name, e.g. v1.0-trainval, v1.0-mini.
    #[arg(long, default_value = "v1.0-trainval")]
    pub version: String,
    /// The evaluated split: a predefined name (val, mini_val, ...) or a name in
    /// DATAROOT/VERSION/splits.json.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Output folder: metrics_summary.json, metrics_details.json, plots/.
    #[arg(long)]
    pub out: PathBuf,
    /// A devkit-format evaluation config JSON (default: the built-in detection_cvpr_2019).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Skip the PNG plots.
    #[arg(long)]
    pub no_plots: bool,
}

/// Runs `bevcon eval`.
pub fn run(a: EvalArgs) -> Result<()> {
    let start = Instant::now();
    let outcome = evaluate_results(&a.results, &a.dataroot, &a.version, &a.split, &a.out, a.config.as_deref(), !a.no_plots)?;
    print!("{}", outcome_text(&outcome));
    println!("Total time (load + evaluate + write): {:.2}s", start.elapsed().as_secs_f64());
    println!("Saved metrics to {}", a.out.display());
    if let Some(w) = &outcome.warning {
        eprintln!("{w}");
    }
    Ok(())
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
    let cfg = match config {
        Some(p) => {
            let bytes = std::fs::read(p).with_context(|| format!("reading config {}", p.display()))?;
            DetectionConfig::from_json(&bytes).with_context(|| format!("config {}", p.display()))?
        }
        None => DetectionConfig::cvpr_2019(),
    };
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
