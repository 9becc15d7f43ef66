//! The whole results-file evaluation on a TinyWorld dataset (bevcon-data's testkit): ground
//! truth loading and filtering, results round trip, outputs.

use bevcon_data::boxes::DetectionClass;
use bevcon_data::testkit::TinyWorld;
use bevcon_data::NuScenes;
use bevcon_eval::loaders::load_gt;
use bevcon_eval::pipeline::{evaluate_results_file, ResultsFileEval};
use bevcon_eval::results::{camera_meta, write_results, Submission};
use bevcon_eval::{DetectionBox, DetectionConfig, EvalBoxes, TpMetric};

#[test]
fn perfect_predictions_of_kept_boxes_score_ap_one_and_zero_errors() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let nusc = NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    let gt = load_gt(&nusc, "tiny_val").unwrap();
    assert!(!gt.predefined);
    // Per sample: 2 cars, a pedestrian, a barrier, a bicycle (the rack and the animal are no
    // detection boxes); one rack per sample.
    for (token, boxes) in &gt.boxes.samples {
        assert_eq!(boxes.len(), 5, "{token}");
        assert_eq!(gt.samples[token].bike_racks.len(), 1);
    }
    // Predictions: every GT box that has points, with its own values (sample order reversed:
    // a custom split evaluates in split order anyway).
    let mut pred = EvalBoxes::new();
    for (token, boxes) in gt.boxes.samples.iter().rev() {
        pred.add_boxes(
            token,
            boxes.iter().filter(|b| b.num_pts != 0).map(|b| DetectionBox { detection_score: 0.9, num_pts: -1, ..*b }),
        );
    }
    let results = dir.path().join("results.json");
    write_results(&results, &Submission { meta: camera_meta(), results: pred }).unwrap();
    let out = dir.path().join("out");
    let job = ResultsFileEval {
        results,
        split: "tiny_val".into(),
        cfg: DetectionConfig::cvpr_2019(),
        out_dir: out.clone(),
        plots: false,
    };
    let o = evaluate_results_file(&nusc, &job).unwrap();
    let m = &o.metrics;
    // The parked car has no points (filtered GT, its prediction was not written); the bicycle
    // stands in the rack (filtered on both sides, so the class has no GT).
    assert_eq!(o.gt_counts.total, o.gt_counts.after_distance);
    assert!(o.gt_counts.after_points < o.gt_counts.after_distance);
    assert!(o.gt_counts.after_bike_racks < o.gt_counts.after_points);
    assert!(o.pred_counts.after_bike_racks < o.pred_counts.after_points);
    for c in [DetectionClass::Car, DetectionClass::Pedestrian, DetectionClass::Barrier] {
        for t in [0.5, 1.0, 2.0, 4.0] {
            // (0.9 / 0.9 in floating point: 1.0000000000000004, as the devkit computes it.)
            assert!((m.label_ap(c, t) - 1.0).abs() < 1e-12, "{} at {t}", c.name());
        }
        assert_eq!(m.label_tp(c, TpMetric::TransErr), 0.0);
        assert_eq!(m.label_tp(c, TpMetric::ScaleErr), 0.0);
        assert!(m.label_tp(c, TpMetric::OrientErr).abs() < 1e-12);
    }
    assert_eq!(m.label_ap(DetectionClass::Bicycle, 2.0), 0.0);
    assert!(m.label_tp(DetectionClass::Barrier, TpMetric::VelErr).is_nan());
    assert!((m.mean_ap() - 0.3).abs() < 1e-12);
    assert!(o.warning.is_none());
    let summary = std::fs::read_to_string(out.join("metrics_summary.json")).unwrap();
    assert!(summary.contains("\"barrier\": {\n      \"trans_err\": 0.0"), "{summary}");
    assert!(summary.contains("NaN"));
    assert!(summary.contains("\"meta\": {\n    \"use_camera\": true"));
    let details = std::fs::read_to_string(out.join("metrics_details.json")).unwrap();
    assert!(details.starts_with("{\n  \"car:0.5\": {\n    \"recall\": [\n      0.0,\n      0.01,"));
}

#[test]
fn missing_split_sample_in_results_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let nusc = NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    let gt = load_gt(&nusc, "tiny_val").unwrap();
    let mut pred = EvalBoxes::new();
    let first = gt.boxes.samples.keys().next().unwrap().clone();
    pred.add_boxes(&first, []);
    let results = dir.path().join("results.json");
    write_results(&results, &Submission { meta: camera_meta(), results: pred }).unwrap();
    let job = ResultsFileEval {
        results,
        split: "tiny_val".into(),
        cfg: DetectionConfig::cvpr_2019(),
        out_dir: dir.path().join("out"),
        plots: false,
    };
    let err = evaluate_results_file(&nusc, &job).unwrap_err().to_string();
    let second = gt.boxes.samples.keys().nth(1).unwrap();
    assert!(err.contains(second.as_str()), "{err}");
}
