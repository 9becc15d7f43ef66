//! The detection_cvpr_2019 algorithm over devkit-like box lists: greedy centre-distance
//! matching ([`accumulate`]), [`calc_ap`], [`calc_tp`] and the full [`evaluate`].
//!
//! Everything here is pure (no files, no dataset): ground truth and predictions arrive as
//! [`EvalBoxes`] already distance-filtered (see [`crate::loaders`]).

use crate::boxes::{DetectionBox, EvalBoxes};
use crate::config::DetectionConfig;
use crate::error::{EvalError, Result};
use crate::metrics::{recall_points, DetectionMetrics, MetricData, MetricDataList, TpMetric, NELEM};
use crate::npy;
use bevcon_data::boxes::DetectionClass;
use rayon::prelude::*;

/// One class's boxes, indexed for matching: the predictions in matching order and, per
/// ground-truth sample, the class's ground-truth boxes in sample order.
struct ClassIndex<'a> {
    npos: usize,
    /// (prediction, index of its sample in the ground truth), sorted by descending score,
    /// ties towards the later prediction (the devkit's `sorted((v, i))[::-1]`).
    preds: Vec<(&'a DetectionBox, Option<usize>)>,
    /// Per ground-truth sample: that sample's boxes of the class.
    gt: Vec<Vec<&'a DetectionBox>>,
}

fn index_class<'a>(
    gt: &'a EvalBoxes,
    pred: &'a EvalBoxes,
    pred_to_gt: &[Option<usize>],
    class: DetectionClass,
) -> ClassIndex<'a> {
    let gt_lists: Vec<Vec<&DetectionBox>> = gt
        .samples
        .values()
        .map(|v| v.iter().filter(|b| b.detection_name == class).collect())
        .collect();
    let npos = gt_lists.iter().map(|v| v.len()).sum();
    let mut preds: Vec<(usize, &DetectionBox, Option<usize>)> = Vec::new();
    for (si, boxes) in pred.samples.values().enumerate() {
        for b in boxes.iter().filter(|b| b.detection_name == class) {
            preds.push((preds.len(), b, pred_to_gt[si]));
        }
    }
    sort_for_matching(&mut preds);
    ClassIndex { npos, preds: preds.into_iter().map(|(_, b, g)| (b, g)).collect(), gt: gt_lists }
}

/// The devkit's matching order: descending (score, index); equal scores (including 0.0 ==
/// -0.0) go to the later index.
fn sort_for_matching<T>(preds: &mut [(usize, &DetectionBox, T)]) {
    preds.sort_unstable_by(|a, b| {
        b.1.detection_score
            .partial_cmp(&a.1.detection_score)
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(b.0.cmp(&a.0))
    });
}

/// The devkit's greedy matching of one class: `preds` (prediction, index of its sample in
/// `gt`) in matching order; each takes the nearest untaken ground-truth box of its sample
/// (first minimum wins) when the centre distance is `< dist_th`. Returns, per prediction, the
/// (sample, box) it took.
fn greedy_match<'a>(
    preds: impl Iterator<Item = (&'a DetectionBox, Option<usize>)>,
    gt: &[Vec<&DetectionBox>],
    dist_th: f64,
) -> Vec<Option<(usize, usize)>> {
    let mut taken: Vec<Vec<bool>> = gt.iter().map(|v| vec![false; v.len()]).collect();
    preds
        .map(|(p, gs)| {
            let mut min_dist = f64::INFINITY;
            let mut best: Option<(usize, usize)> = None;
            if let Some(gs) = gs {
                for (k, g) in gt[gs].iter().enumerate() {
                    if !taken[gs][k] {
                        let d = npy::center_distance(&g.translation, &p.translation);
                        if d < min_dist {
                            min_dist = d;
                            best = Some((gs, k));
                        }
                    }
                }
            }
            match best {
                Some((gs, k)) if min_dist < dist_th => {
                    taken[gs][k] = true;
                    Some((gs, k))
                }
                _ => None,
            }
        })
        .collect()
}

/// The matching of one sample's boxes, every class ([`match_sample`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampleMatches {
    /// Per prediction: the index of the ground-truth box it matched (a true positive), or
    /// `None` (a false positive).
    pub pred: Vec<Option<usize>>,
    /// Per ground-truth box: the index of the prediction that matched it, or `None` (a miss).
    pub gt: Vec<Option<usize>>,
}

/// The matching of [`accumulate`] on one sample, for every class at once: per class, the
/// predictions in the devkit's order (descending score, ties to the later box) each take the
/// nearest untaken ground-truth box of their class when the centre distance is `< dist_th`.
/// A sample's matches do not depend on other samples, so these are exactly the evaluation's
/// true and false positives (given the same, already filtered, boxes).
pub fn match_sample(gt: &[DetectionBox], pred: &[DetectionBox], dist_th: f64) -> SampleMatches {
    let mut out = SampleMatches { pred: vec![None; pred.len()], gt: vec![None; gt.len()] };
    for class in DetectionClass::ALL {
        let gi: Vec<usize> = (0..gt.len()).filter(|&k| gt[k].detection_name == class).collect();
        let mut preds: Vec<(usize, &DetectionBox, ())> =
            pred.iter().enumerate().filter(|(_, b)| b.detection_name == class).map(|(k, b)| (k, b, ())).collect();
        if preds.is_empty() {
            continue;
        }
        sort_for_matching(&mut preds);
        let gt_lists = vec![gi.iter().map(|&k| &gt[k]).collect::<Vec<_>>()];
        let matches = greedy_match(preds.iter().map(|&(_, b, ())| (b, Some(0))), &gt_lists, dist_th);
        for (&(pk, _, ()), m) in preds.iter().zip(matches) {
            if let Some((_, k)) = m {
                out.pred[pk] = Some(gi[k]);
                out.gt[gi[k]] = Some(pk);
            }
        }
    }
    out
}

/// Index of each prediction sample in the ground truth (`None`: no ground truth there).
fn pred_to_gt_index(gt: &EvalBoxes, pred: &EvalBoxes) -> Vec<Option<usize>> {
    pred.samples.keys().map(|k| gt.samples.get_index_of(k.as_str())).collect()
}

fn accumulate_indexed(ci: &ClassIndex<'_>, class: DetectionClass, dist_th: f64) -> MetricData {
    if ci.npos == 0 {
        return MetricData::no_predictions();
    }
    let n = ci.preds.len();
    let mut tp = Vec::with_capacity(n);
    let mut fp = Vec::with_capacity(n);
    let mut conf = Vec::with_capacity(n);
    let mut errs: [Vec<f64>; 5] = Default::default();
    let mut match_conf = Vec::new();
    let period = if class == DetectionClass::Barrier {
        std::f64::consts::PI
    } else {
        2.0 * std::f64::consts::PI
    };
    let (mut ctp, mut cfp) = (0.0f64, 0.0f64);
    let matches = greedy_match(ci.preds.iter().copied(), &ci.gt, dist_th);
    for (&(p, _), m) in ci.preds.iter().zip(matches) {
        match m {
            Some((gs, k)) => {
                ctp += 1.0;
                let g = ci.gt[gs][k];
                // TP_METRICS order: trans, scale, orient, vel, attr.
                errs[0].push(npy::center_distance(&g.translation, &p.translation));
                errs[1].push(1.0 - npy::scale_iou(&g.size, &p.size));
                errs[2].push(npy::yaw_diff(&g.rotation, &p.rotation, period));
                errs[3].push(npy::velocity_l2(&g.velocity, &p.velocity));
                errs[4].push(if g.attribute_name.is_empty() {
                    f64::NAN
                } else {
                    1.0 - if g.attribute_name == p.attribute_name { 1.0 } else { 0.0 }
                });
                match_conf.push(p.detection_score);
            }
            None => cfp += 1.0,
        }
        tp.push(ctp);
        fp.push(cfp);
        conf.push(p.detection_score);
    }
    if match_conf.is_empty() {
        return MetricData::no_predictions();
    }
    let npos = ci.npos as f64;
    let prec: Vec<f64> = tp.iter().zip(&fp).map(|(t, f)| t / (f + t)).collect();
    let rec: Vec<f64> = tp.iter().map(|t| t / npos).collect();
    let rec_pts = recall_points();
    let precision = npy::interp(&rec_pts, &rec, &prec, None, Some(0.0));
    let confidence = npy::interp(&rec_pts, &rec, &conf, None, Some(0.0));
    let conf_rev: Vec<f64> = confidence.iter().rev().copied().collect();
    let mconf_rev: Vec<f64> = match_conf.iter().rev().copied().collect();
    let curve = |e: &[f64]| {
        let cm: Vec<f64> = npy::cummean(e).into_iter().rev().collect();
        let mut out = npy::interp(&conf_rev, &mconf_rev, &cm, None, None);
        out.reverse();
        out
    };
    let [trans_err, scale_err, orient_err, vel_err, attr_err] = errs.each_ref().map(|e| curve(e));
    MetricData { recall: rec_pts, precision, confidence, trans_err, vel_err, scale_err, orient_err, attr_err }
}

/// The devkit's `accumulate`: matches the predictions of `class` to the ground truth at
/// threshold `dist_th` (greedy by descending score, each prediction takes the nearest untaken
/// ground-truth box of its class in its sample, first minimum wins, a match when the distance
/// is `< dist_th`) and returns the 101-point curves. No ground truth of the class, or no
/// match at all, gives [`MetricData::no_predictions`].
pub fn accumulate(gt: &EvalBoxes, pred: &EvalBoxes, class: DetectionClass, dist_th: f64) -> MetricData {
    let map = pred_to_gt_index(gt, pred);
    accumulate_indexed(&index_class(gt, pred, &map, class), class, dist_th)
}

/// The devkit's `calc_ap`: `mean(max(precision[first:] - min_precision, 0)) / (1 -
/// min_precision)` with `first = round(100 * min_recall) + 1`. Errors like the devkit's
/// assertions when `min_precision` is not in `[0, 1)` or `min_recall` not in `[0, 1]`.
pub fn calc_ap(md: &MetricData, min_recall: f64, min_precision: f64) -> Result<f64> {
    if !(0.0..1.0).contains(&min_precision) || !(0.0..=1.0).contains(&min_recall) {
        return Err(EvalError::Config(format!(
            "calc_ap needs 0 <= min_precision < 1 and 0 <= min_recall <= 1 (got {min_precision}, {min_recall})"
        )));
    }
    Ok(calc_ap_unchecked(md, min_recall, min_precision))
}

fn calc_ap_unchecked(md: &MetricData, min_recall: f64, min_precision: f64) -> f64 {
    let first = npy::first_index(min_recall).min(md.precision.len());
    let clipped: Vec<f64> = md.precision[first..]
        .iter()
        .map(|&p| {
            let v = p - min_precision;
            if v < 0.0 {
                0.0
            } else {
                v
            }
        })
        .collect();
    npy::mean(&clipped) / (1.0 - min_precision)
}

/// The devkit's `calc_tp`: 1 when the maximum recall index is below
/// `round(100 * min_recall) + 1`, else the mean of the error curve from that index to the
/// maximum recall index (inclusive).
pub fn calc_tp(md: &MetricData, min_recall: f64, metric: TpMetric) -> f64 {
    let first = npy::first_index(min_recall);
    let last = md.max_recall_ind();
    if last < first {
        return 1.0;
    }
    npy::mean(&md.error(metric)[first..=last])
}

/// The full evaluation (the devkit's `DetectionEval.evaluate`): for every class of the
/// config and every threshold, [`accumulate`]; then AP per (class, threshold) and the TP
/// errors per class at `dist_th_tp` (NaN where [`TpMetric::undefined_for`]).
///
/// `gt` and `pred` are the filtered boxes (see [`crate::loaders::filter_eval_boxes`]);
/// prediction samples missing from `gt` match nothing. `cfg` must satisfy
/// [`DetectionConfig::validate`]. Classes and thresholds are evaluated in parallel.
pub fn evaluate(gt: &EvalBoxes, pred: &EvalBoxes, cfg: &DetectionConfig) -> (DetectionMetrics, MetricDataList) {
    let start = std::time::Instant::now();
    let map = pred_to_gt_index(gt, pred);
    let classes: Vec<DetectionClass> = cfg.class_names().collect();
    let per_class: Vec<Vec<MetricData>> = classes
        .par_iter()
        .map(|&c| {
            let ci = index_class(gt, pred, &map, c);
            cfg.dist_ths.par_iter().map(|t| accumulate_indexed(&ci, c, t.get())).collect()
        })
        .collect();
    let (min_recall, min_precision) = (cfg.min_recall.get(), cfg.min_precision.get());
    let mut mdl = MetricDataList::default();
    let mut label_aps = Vec::new();
    let mut label_tp_errors = Vec::new();
    for (&c, mds) in classes.iter().zip(per_class) {
        let aps = cfg
            .dist_ths
            .iter()
            .zip(&mds)
            .map(|(t, md)| (*t, calc_ap_unchecked(md, min_recall, min_precision)))
            .collect();
        label_aps.push((c, aps));
        let tp_idx = cfg.dist_ths.iter().position(|t| t.get() == cfg.dist_th_tp.get()).unwrap_or(0);
        let md_tp = &mds[tp_idx];
        let errs = TpMetric::ALL.map(|m| if m.undefined_for(c) { f64::NAN } else { calc_tp(md_tp, min_recall, m) });
        label_tp_errors.push((c, errs));
        for (t, md) in cfg.dist_ths.iter().zip(mds) {
            mdl.entries.push(((c, *t), md));
        }
    }
    debug_assert!(mdl.entries.iter().all(|(_, m)| m.precision.len() == NELEM));
    let metrics = DetectionMetrics {
        cfg: cfg.clone(),
        label_aps,
        label_tp_errors,
        eval_time: start.elapsed().as_secs_f64(),
    };
    (metrics, mdl)
}
