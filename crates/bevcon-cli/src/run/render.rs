//! Predictions drawn on the images: a results file's boxes beside a sample's ground truth,
//! judged by bevcon-eval (its filters and its per-class greedy centre-distance matching, see
//! `bevcon_eval::inspect`) and drawn by bevcon-data's renderer (`render_overlay`: the six
//! cameras and the BEV panel). Used by `bevcon render` and `bevcon eval --renders K`.

use anyhow::{bail, Context, Result};
use bevcon_data::boxes::BevBox;
use bevcon_data::geometry::{quat_from_wxyz, NuBox, Pose};
use bevcon_data::pipeline::render::{render_overlay, save_png, Mark, MarkedBox, Overlay, RenderOptions};
use bevcon_data::{NuScenes, Token};
use bevcon_eval::inspect::{sample_outcomes, JudgedBox, Outcome};
use bevcon_eval::loaders::load_gt_of_samples;
use bevcon_eval::{DetectionBox, DetectionConfig, EvalBoxes};
use glam::DVec3;
use image::RgbImage;
use std::path::{Path, PathBuf};

/// The default score threshold of the drawn predictions.
pub const DEFAULT_SCORE_THRESHOLD: f64 = 0.3;
/// The default matching distance, metres (the middle of the nuScenes thresholds and the one of
/// the TP errors).
pub const DEFAULT_MATCH_DISTANCE: f64 = 2.0;

/// How predictions are judged and drawn.
#[derive(Debug, Clone)]
pub struct RenderJudge {
    /// The evaluation config (its class ranges decide which boxes are evaluated).
    pub cfg: DetectionConfig,
    /// Predictions below this score are not drawn (and match nothing).
    pub score_threshold: f64,
    /// A prediction matches a ground-truth box of its class when their centres are closer than
    /// this in the ground plane, metres.
    pub match_distance: f64,
    /// Rendering options.
    pub opts: RenderOptions,
}

impl RenderJudge {
    /// The defaults: `cfg`, [`DEFAULT_SCORE_THRESHOLD`], [`DEFAULT_MATCH_DISTANCE`], default
    /// rendering options.
    pub fn new(cfg: DetectionConfig) -> RenderJudge {
        RenderJudge { cfg, score_threshold: DEFAULT_SCORE_THRESHOLD, match_distance: DEFAULT_MATCH_DISTANCE, opts: RenderOptions::default() }
    }
}

/// One rendered sample.
#[derive(Debug, Clone)]
pub struct Rendered {
    /// The picture.
    pub image: RgbImage,
    /// True positives, false positives and misses drawn.
    pub counts: (usize, usize, usize),
}

/// A global nuScenes box in the sample's BEV frame (`bev_to_global`: its LIDAR_TOP ego pose).
fn to_bev(b: &DetectionBox, bev_to_global: &Pose) -> BevBox {
    let global = NuBox {
        center: DVec3::from_array(b.translation),
        wlh: DVec3::from_array(b.size),
        rotation: quat_from_wxyz(b.rotation),
        velocity: DVec3::new(b.velocity[0], b.velocity[1], 0.0),
    };
    BevBox::from_global(&global, bev_to_global)
}

fn marked(j: &JudgedBox, bev_to_global: &Pose, score: Option<f64>) -> MarkedBox {
    let (mark, partner) = match j.outcome {
        Outcome::TruePositive(g) => (Mark::TruePositive, Some(g)),
        Outcome::FalsePositive => (Mark::FalsePositive, None),
        Outcome::Detected(_) => (Mark::Detected, None),
        Outcome::Missed => (Mark::Missed, None),
        Outcome::Ignored(_) => (Mark::Ignored, None),
    };
    MarkedBox { bev: to_bev(&j.b, bev_to_global), class: j.b.detection_name, score, mark, partner }
}

/// Renders sample `index` of `nusc` with its predictions from `results` (none when the sample
/// has no entry) beside its ground truth, judged as the evaluation does.
pub fn render_results_sample(nusc: &NuScenes, results: &EvalBoxes, index: usize, judge: &RenderJudge) -> Result<Rendered> {
    let s = nusc.samples.get(index).with_context(|| format!("sample index {index} of {} samples", nusc.samples.len()))?;
    let token = s.token.to_string();
    let gt = load_gt_of_samples(nusc, &[index], false).with_context(|| format!("ground truth of sample {token}"))?;
    let info = gt.samples.get(&token).with_context(|| format!("ground truth of sample {token}"))?;
    let o = sample_outcomes(gt.boxes.get(&token), results.get(&token), info, &judge.cfg, judge.match_distance, judge.score_threshold);
    let pose = s.bev_to_global();
    let below = results.get(&token).iter().filter(|b| b.detection_score < judge.score_threshold).count();
    let overlay = Overlay {
        gt: o.gt.iter().map(|j| marked(j, &pose, None)).collect(),
        predictions: o.pred.iter().map(|j| marked(j, &pose, Some(j.b.detection_score))).collect(),
        caption: format!("score >= {}, match < {} m, {below} below", judge.score_threshold, judge.match_distance),
    };
    let image = render_overlay(nusc, index, &overlay, &judge.opts).with_context(|| format!("rendering sample {token}"))?;
    Ok(Rendered { image, counts: o.counts() })
}

/// `k` indices spread evenly over `0..n` (all of them when `k >= n`), in order.
pub fn spread(n: usize, k: usize) -> Vec<usize> {
    if k >= n {
        return (0..n).collect();
    }
    (0..k).map(|i| i * n / k).collect()
}

/// Renders `k` samples spread evenly over the results' samples (in the file's order) into
/// `dir/NN_TOKEN.png`; returns each file with its counts. Samples of the results that the
/// dataset does not have are skipped (and counted in the error when none is left).
pub fn write_gallery(nusc: &NuScenes, results: &EvalBoxes, k: usize, dir: &Path, judge: &RenderJudge) -> Result<Vec<(PathBuf, Rendered)>> {
    let known: Vec<usize> = results.sample_tokens().filter_map(|t| Token::parse(t).and_then(|t| nusc.sample_index(t))).collect();
    if known.is_empty() {
        bail!(
            "none of the {} samples of the results is in the dataset {} (is --dataroot/--version right?)",
            results.samples.len(),
            nusc.version
        );
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut out = Vec::new();
    for (n, i) in spread(known.len(), k).into_iter().enumerate() {
        let index = known[i];
        let r = render_results_sample(nusc, results, index, judge)?;
        let path = dir.join(format!("{n:02}_{}.png", nusc.samples[index].token));
        save_png(&r.image, &path)?;
        out.push((path, r));
    }
    Ok(out)
}

/// The line printed for one written render.
pub fn describe(path: &Path, r: &Rendered) -> String {
    let (tp, fp, miss) = r.counts;
    format!("wrote {} ({}x{}): TP {tp}, FP {fp}, missed {miss}", path.display(), r.image.width(), r.image.height())
}
