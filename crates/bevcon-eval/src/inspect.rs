//! What the evaluation makes of each box of one sample, for drawing it: which predictions are
//! true or false positives and which ground-truth boxes are missed at one distance threshold,
//! by the evaluation's own filters ([`crate::loaders::filter_stage`]) and matching
//! ([`crate::algo::match_sample`]).

use crate::algo::match_sample;
use crate::boxes::DetectionBox;
use crate::config::DetectionConfig;
use crate::loaders::{class_ranges, filter_stage, set_ego_translation, FilterStage, SampleInfo};

/// The outcome of one box.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// A prediction matched to the ground-truth box of this index (in [`SampleOutcomes::gt`]).
    TruePositive(usize),
    /// A prediction that matched nothing.
    FalsePositive,
    /// A ground-truth box matched by the prediction of this index (in [`SampleOutcomes::pred`]).
    Detected(usize),
    /// A ground-truth box no prediction matched.
    Missed,
    /// A box the evaluation's filters leave out, and where.
    Ignored(FilterStage),
}

/// A box with its outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JudgedBox {
    /// The box (global frame; `ego_translation` set).
    pub b: DetectionBox,
    /// What the evaluation makes of it.
    pub outcome: Outcome,
}

/// The outcomes of one sample's boxes ([`sample_outcomes`]).
#[derive(Debug, Clone, PartialEq)]
pub struct SampleOutcomes {
    /// Every ground-truth box, in the given order.
    pub gt: Vec<JudgedBox>,
    /// The predictions with a score at or above the threshold, in the given order.
    pub pred: Vec<JudgedBox>,
}

impl SampleOutcomes {
    /// `(true positives, false positives, misses)`.
    pub fn counts(&self) -> (usize, usize, usize) {
        let count = |v: &[JudgedBox], f: fn(&Outcome) -> bool| v.iter().filter(|j| f(&j.outcome)).count();
        (
            count(&self.pred, |o| matches!(o, Outcome::TruePositive(_))),
            count(&self.pred, |o| matches!(o, Outcome::FalsePositive)),
            count(&self.gt, |o| matches!(o, Outcome::Missed)),
        )
    }
}

/// Judges one sample's boxes as the evaluation would at the operating point `score_threshold`:
/// predictions below it are left out, the evaluation's filters (`cfg`'s class ranges, no
/// points, bicycle racks; `info` is the sample's [`SampleInfo`]) mark boxes
/// [`Outcome::Ignored`], and the rest are matched per class at `dist_th` metres (centre
/// distance in the ground plane, greedy by descending score). Because matching is greedy by
/// score, the predictions kept here match exactly as they do in the full evaluation.
pub fn sample_outcomes(
    gt: &[DetectionBox],
    pred: &[DetectionBox],
    info: &SampleInfo,
    cfg: &DetectionConfig,
    dist_th: f64,
    score_threshold: f64,
) -> SampleOutcomes {
    let ranges = class_ranges(cfg);
    let mut gt: Vec<DetectionBox> = gt.to_vec();
    let mut pred: Vec<DetectionBox> = pred.iter().filter(|b| b.detection_score >= score_threshold).copied().collect();
    set_ego_translation(&mut gt, info);
    set_ego_translation(&mut pred, info);
    let stages = |v: &[DetectionBox]| v.iter().map(|b| filter_stage(b, Some(info), &ranges)).collect::<Vec<_>>();
    let (gt_stage, pred_stage) = (stages(&gt), stages(&pred));
    let kept = |v: &[DetectionBox], s: &[FilterStage]| -> Vec<usize> { (0..v.len()).filter(|&k| s[k] == FilterStage::Kept).collect() };
    let (gk, pk) = (kept(&gt, &gt_stage), kept(&pred, &pred_stage));
    let pick = |v: &[DetectionBox], idx: &[usize]| idx.iter().map(|&k| v[k]).collect::<Vec<_>>();
    let m = match_sample(&pick(&gt, &gk), &pick(&pred, &pk), dist_th);
    let mut gt_out: Vec<JudgedBox> = gt.iter().zip(&gt_stage).map(|(&b, &s)| JudgedBox { b, outcome: Outcome::Ignored(s) }).collect();
    let mut pred_out: Vec<JudgedBox> = pred.iter().zip(&pred_stage).map(|(&b, &s)| JudgedBox { b, outcome: Outcome::Ignored(s) }).collect();
    for (j, &g) in gk.iter().enumerate() {
        gt_out[g].outcome = m.gt[j].map_or(Outcome::Missed, |p| Outcome::Detected(pk[p]));
    }
    for (j, &p) in pk.iter().enumerate() {
        pred_out[p].outcome = m.pred[j].map_or(Outcome::FalsePositive, |g| Outcome::TruePositive(gk[g]));
    }
    SampleOutcomes { gt: gt_out, pred: pred_out }
}
