//! The whole results-file evaluation, as the devkit's `DetectionEval.main` runs it: read and
//! validate the results, select the split's samples, load the ground truth, add ego
//! distances, filter, evaluate, and write the outputs.

use crate::algo::evaluate;
use crate::config::DetectionConfig;
use crate::error::Result;
use crate::loaders::{add_center_dist, filter_eval_boxes, load_gt, FilterCounts, GroundTruth};
use crate::metrics::{DetectionMetrics, MetricDataList};
use crate::pyjson::PyJson;
use crate::report::{convention_warning, write_metrics};
use crate::results::{read_results, select_split, Submission};
use std::path::{Path, PathBuf};

/// The result of one evaluation.
#[derive(Debug, Clone)]
pub struct EvalOutcome {
    /// The summary metrics.
    pub metrics: DetectionMetrics,
    /// The curves.
    pub details: MetricDataList,
    /// The submission's `meta`.
    pub meta: PyJson,
    /// Prediction counts through the filters.
    pub pred_counts: FilterCounts,
    /// Ground-truth counts through the filters.
    pub gt_counts: FilterCounts,
    /// The box-convention warning, if it applies ([`convention_warning`]).
    pub warning: Option<String>,
    /// Samples of the results that are not in the evaluated split (of a custom split, which
    /// the devkit drops without a word; a predefined split refuses them).
    pub outside_split: usize,
    /// Wall time of each phase (seconds), in order: `results` (read + validate), `ground
    /// truth`, `filter`, `evaluate`, `write` (the phases a caller ran).
    pub timings: Vec<(&'static str, f64)>,
}

/// Evaluates an in-memory submission against a split's ground truth (results selection,
/// ego distances, filters, [`evaluate`]). Nothing is written.
pub fn evaluate_submission(sub: Submission, gt: GroundTruth, cfg: &DetectionConfig) -> Result<EvalOutcome> {
    cfg.validate()?;
    let t = std::time::Instant::now();
    let tokens = gt.sample_tokens();
    let split: std::collections::HashSet<&str> = tokens.iter().map(String::as_str).collect();
    let outside_split = sub.results.sample_tokens().filter(|t| !split.contains(t)).count();
    let mut pred = select_split(sub.results, &tokens, gt.predefined)?;
    let mut gt_boxes = gt.boxes;
    add_center_dist(&mut pred, &gt.samples);
    add_center_dist(&mut gt_boxes, &gt.samples);
    let pred_counts = filter_eval_boxes(&mut pred, &gt.samples, cfg);
    let gt_counts = filter_eval_boxes(&mut gt_boxes, &gt.samples, cfg);
    let t_filter = t.elapsed().as_secs_f64();
    let t = std::time::Instant::now();
    let (metrics, details) = evaluate(&gt_boxes, &pred, cfg);
    let warning = convention_warning(&metrics);
    let timings = vec![("filter", t_filter), ("evaluate", t.elapsed().as_secs_f64())];
    Ok(EvalOutcome { metrics, details, meta: sub.meta, pred_counts, gt_counts, warning, outside_split, timings })
}

/// What [`evaluate_results_file`] reads and writes.
#[derive(Debug, Clone)]
pub struct ResultsFileEval {
    /// The results JSON.
    pub results: PathBuf,
    /// The evaluated split (predefined name or a `splits.json` entry).
    pub split: String,
    /// The config.
    pub cfg: DetectionConfig,
    /// Output folder for `metrics_summary.json`, `metrics_details.json` and `plots/`.
    pub out_dir: PathBuf,
    /// Whether to draw the PNG plots.
    pub plots: bool,
}

/// Evaluates a results file on an opened dataset and writes `metrics_summary.json`,
/// `metrics_details.json` and (if asked) `plots/*.png` into `out_dir`.
pub fn evaluate_results_file(nusc: &bevcon_data::NuScenes, job: &ResultsFileEval) -> Result<EvalOutcome> {
    job.cfg.validate()?;
    let t = std::time::Instant::now();
    let sub = read_results(&job.results, job.cfg.max_boxes())?;
    let t_results = t.elapsed().as_secs_f64();
    let t = std::time::Instant::now();
    let gt = load_gt(nusc, &job.split)?;
    let t_gt = t.elapsed().as_secs_f64();
    let mut outcome = evaluate_submission(sub, gt, &job.cfg)?;
    let t = std::time::Instant::now();
    write_outputs(&job.out_dir, &outcome, &job.cfg, job.plots)?;
    outcome.timings.insert(0, ("results", t_results));
    outcome.timings.insert(1, ("ground truth", t_gt));
    outcome.timings.push(("write", t.elapsed().as_secs_f64()));
    Ok(outcome)
}

/// Writes an outcome's JSON files and (if `plots`) its PNG plots into `out_dir`.
pub fn write_outputs(out_dir: &Path, o: &EvalOutcome, cfg: &DetectionConfig, plots: bool) -> Result<()> {
    write_metrics(out_dir, &o.metrics, &o.details, &o.meta)?;
    if plots {
        crate::plots::write_plots(&out_dir.join("plots"), &o.metrics, &o.details, cfg)?;
    }
    Ok(())
}

/// The text `bevcon eval` prints: the filter counts of predictions and ground truth (the
/// devkit's verbose numbers: total -> class range -> points -> bike racks), then the devkit's
/// console table ([`crate::report::format_table`]).
pub fn outcome_text(o: &EvalOutcome) -> String {
    let mut s = String::new();
    for (what, n) in [("predictions", &o.pred_counts), ("ground truth", &o.gt_counts)] {
        s.push_str(&format!(
            "Filter {what} (total -> class range -> points -> bike racks): {} -> {} -> {} -> {}\n",
            n.total, n.after_distance, n.after_points, n.after_bike_racks
        ));
    }
    s.push_str(&crate::report::format_table(&o.metrics));
    if !o.timings.is_empty() {
        let parts: Vec<String> = o.timings.iter().map(|(k, v)| format!("{k} {v:.3}s")).collect();
        s.push_str(&format!("Phases: {}\n", parts.join(", ")));
    }
    s
}
