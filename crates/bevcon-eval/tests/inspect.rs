//! Per-box outcomes of one sample (`bevcon_eval::inspect`): true / false positives, misses and
//! filtered boxes, as the evaluation's filters and matching decide them.

use bevcon_data::boxes::DetectionClass;
use bevcon_eval::inspect::{sample_outcomes, Outcome};
use bevcon_eval::loaders::{FilterStage, SampleInfo};
use bevcon_eval::{match_sample, DetectionBox, DetectionConfig};

fn car(x: f64, y: f64, score: f64) -> DetectionBox {
    DetectionBox { detection_score: score, num_pts: 5, ..DetectionBox::new(DetectionClass::Car, [x, y, 1.0], [2.0, 4.0, 1.5], [1.0, 0.0, 0.0, 0.0]) }
}

#[test]
fn outcomes_follow_score_order_distance_threshold_class_and_filters() {
    let info = SampleInfo { ego_translation: [100.0, 0.0, 0.0], bike_racks: vec![] };
    let gt = vec![
        car(110.0, 0.0, -1.0),
        car(120.0, 0.0, -1.0),
        car(200.0, 0.0, -1.0), // 100 m away: out of the car range (50 m)
        DetectionBox { num_pts: 0, ..car(130.0, 0.0, -1.0) }, // no points
        DetectionBox { detection_name: DetectionClass::Truck, ..car(140.0, 0.0, -1.0) },
    ];
    let pred = vec![
        car(110.5, 0.0, 0.4),  // near gt 0, but the 0.9 one is nearer and first
        car(110.25, 0.0, 0.9), // TP of gt 0
        car(121.9, 0.0, 0.5),  // 1.9 m from gt 1: TP
        car(140.0, 0.0, 0.8),  // on the truck: wrong class, FP
        car(110.0, 0.0, 0.1),  // below the threshold: left out
        car(200.0, 1.0, 0.7),  // out of range: ignored
    ];
    let o = sample_outcomes(&gt, &pred, &info, &DetectionConfig::cvpr_2019(), 2.0, 0.3);
    let po: Vec<Outcome> = o.pred.iter().map(|j| j.outcome).collect();
    assert_eq!(
        po,
        vec![
            Outcome::FalsePositive,
            Outcome::TruePositive(0),
            Outcome::TruePositive(1),
            Outcome::FalsePositive,
            Outcome::Ignored(FilterStage::OutOfRange),
        ]
    );
    let go: Vec<Outcome> = o.gt.iter().map(|j| j.outcome).collect();
    assert_eq!(
        go,
        vec![
            Outcome::Detected(1),
            Outcome::Detected(2),
            Outcome::Ignored(FilterStage::OutOfRange),
            Outcome::Ignored(FilterStage::NoPoints),
            Outcome::Missed,
        ]
    );
    assert_eq!(o.counts(), (2, 2, 1));
    assert_eq!(o.pred[1].b.ego_translation, [10.25, 0.0, 1.0]);
    // at 1.5 m the 1.9 m match is gone: one TP fewer, one more FP and miss
    let o = sample_outcomes(&gt, &pred, &info, &DetectionConfig::cvpr_2019(), 1.5, 0.3);
    assert_eq!(o.counts(), (1, 3, 2));
}

#[test]
fn match_sample_breaks_score_ties_towards_the_later_box_and_matches_per_class() {
    let gt = vec![car(0.0, 0.0, -1.0), DetectionBox { detection_name: DetectionClass::Bus, ..car(0.0, 0.0, -1.0) }];
    // equal scores: the later prediction goes first (the devkit's sorted((score, i))[::-1]) and
    // takes the car although the earlier one is nearer
    let pred = vec![car(0.1, 0.0, 0.5), car(1.0, 0.0, 0.5), DetectionBox { detection_name: DetectionClass::Bus, ..car(1.9, 0.0, 0.2) }];
    let m = match_sample(&gt, &pred, 2.0);
    assert_eq!(m.pred, vec![None, Some(0), Some(1)]);
    assert_eq!(m.gt, vec![Some(1), Some(2)]);
    // exactly at the threshold is not a match (strict <)
    let m = match_sample(&gt, &[car(2.0, 0.0, 0.5)], 2.0);
    assert_eq!(m.pred, vec![None]);
}
