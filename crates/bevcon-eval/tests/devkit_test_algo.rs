//! Ports of the devkit's own unit tests (nuscenes/eval/detection/tests/test_algo.py, devkit
//! 1.2.0), with its expected values and tolerances. Test names follow the devkit's
//! `Class.test_name`.

use bevcon_data::boxes::DetectionClass;
use bevcon_eval::config::DetectionConfig;
use bevcon_eval::metrics::{recall_points, DetectionMetrics, MetricData, TpMetric};
use bevcon_eval::{accumulate, calc_ap, calc_tp, DetectionBox, EvalBoxes};

/// A box of the devkit tests' `get_metric_data`, with its defaults: translation (0, 0, 0),
/// size (1, 1, 1), rotation (0, 0, 0, 0), velocity (0, 0), attribute `vehicle.parked`,
/// score -1, class car.
#[derive(Clone, Copy)]
struct Spec {
    trans: [f64; 3],
    size: [f64; 3],
    score: f64,
    name: DetectionClass,
    attr: &'static str,
}

const D: Spec = Spec {
    trans: [0.0; 3],
    size: [1.0; 3],
    score: -1.0,
    name: DetectionClass::Car,
    attr: "vehicle.parked",
};

fn eval_boxes(samples: &[(&str, Vec<Spec>)]) -> EvalBoxes {
    let mut eb = EvalBoxes::new();
    for (token, specs) in samples {
        eb.add_boxes(
            token,
            specs.iter().map(|s| DetectionBox {
                detection_score: s.score,
                attribute_name: s.attr,
                ..DetectionBox::new(s.name, s.trans, s.size, [0.0; 4])
            }),
        );
    }
    eb
}

fn metric_data(gts: &[(&str, Vec<Spec>)], preds: &[(&str, Vec<Spec>)], class: DetectionClass) -> MetricData {
    accumulate(&eval_boxes(gts), &eval_boxes(preds), class, 2.0)
}

fn check_ap(gts: &[(&str, Vec<Spec>)], preds: &[(&str, Vec<Spec>)], target_ap: f64) {
    let md = metric_data(gts, preds, DetectionClass::Car);
    let ap = calc_ap(&md, 0.1, 0.1).unwrap();
    assert!((ap - target_ap).abs() <= 0.01, "Incorrect AP: {ap} vs {target_ap}");
}

fn check_tp(gts: &[(&str, Vec<Spec>)], preds: &[(&str, Vec<Spec>)], target: f64, metric: TpMetric) {
    let md = metric_data(gts, preds, DetectionClass::Car);
    let err = calc_tp(&md, 0.1, metric);
    assert!((err - target).abs() <= 0.01, "Incorrect {} value: {err} vs {target}", metric.name());
}

// ---- TestAPSimple -------------------------------------------------------------------------

const CAR1: Spec = Spec { trans: [1.0, 1.0, 1.0], score: 1.0, ..D };
const CAR2: Spec = Spec { trans: [3.0, 3.0, 1.0], score: 0.7, ..D };
const BICYCLE1: Spec = Spec { trans: [5.0, 5.0, 1.0], score: 1.0, name: DetectionClass::Bicycle, ..D };

#[test]
fn test_ap_simple_test_no_data() {
    let gts = [("sample1", vec![CAR1])];
    let preds = [("sample1", vec![CAR1])];
    let empty = [("sample1", vec![])];
    check_ap(&empty, &preds, 0.0);
    check_ap(&gts, &empty, 0.0);
    check_ap(&empty, &empty, 0.0);
}

#[test]
fn test_ap_simple_test_one_sample() {
    check_ap(&[("sample1", vec![CAR1])], &[("sample1", vec![CAR1])], 1.0);
    check_ap(&[("sample1", vec![CAR1, CAR2])], &[("sample1", vec![CAR1])], 0.4 / 0.9);
    check_ap(&[("sample1", vec![CAR1])], &[("sample1", vec![CAR1, CAR2])], 1.0);
    check_ap(&[("sample1", vec![CAR2])], &[("sample1", vec![CAR1, CAR2])], ((0.8 * 0.4) / 2.0) / (0.9 * 0.9));
    check_ap(&[("sample1", vec![CAR1])], &[("sample1", vec![CAR1, BICYCLE1])], 1.0);
}

#[test]
fn test_ap_simple_test_two_samples() {
    check_ap(
        &[("sample1", vec![CAR1]), ("sample2", vec![CAR2])],
        &[("sample1", vec![CAR1]), ("sample2", vec![CAR2])],
        1.0,
    );
    check_ap(
        &[("sample1", vec![CAR1]), ("sample2", vec![])],
        &[("sample1", vec![CAR1]), ("sample2", vec![])],
        1.0,
    );
    check_ap(
        &[("sample1", vec![CAR1]), ("sample2", vec![CAR2])],
        &[("sample1", vec![CAR1]), ("sample2", vec![])],
        0.4 / 0.9,
    );
}

// ---- TestTPSimple -------------------------------------------------------------------------

#[test]
fn test_tp_simple_test_no_positives() {
    let car1 = Spec { trans: [1.0, 1.0, 1.0], score: 1.0, ..D };
    let car2 = Spec { trans: [3.0, 3.0, 1.0], score: 1.0, ..D };
    let bike1 =
        Spec { trans: [1.0, 1.0, 1.0], score: 1.0, name: DetectionClass::Bicycle, attr: "cycle.with_rider", ..D };
    for m in TpMetric::ALL {
        check_tp(&[("sample1", vec![car1])], &[("sample1", vec![car2])], 1.0, m);
    }
    for m in TpMetric::ALL {
        check_tp(&[("sample1", vec![car1])], &[("sample1", vec![bike1])], 1.0, m);
    }
}

#[test]
fn test_tp_simple_test_perfect() {
    let car1 = Spec { trans: [1.0, 1.0, 1.0], score: 1.0, ..D };
    let car2 = Spec { trans: [1.0, 1.0, 1.0], score: 0.3, ..D };
    for m in TpMetric::ALL {
        check_tp(&[("sample1", vec![car1])], &[("sample1", vec![car1])], 0.0, m);
        check_tp(&[("sample1", vec![car1])], &[("sample1", vec![car2])], 0.0, m);
    }
}

const GT1: Spec = Spec { trans: [1.0, 1.0, 1.0], ..D };
const GT2: Spec = Spec { trans: [10.0, 10.0, 1.0], size: [2.0, 2.0, 2.0], ..D };
const GT3: Spec = Spec { trans: [20.0, 20.0, 1.0], size: [2.0, 4.0, 2.0], ..D };
const PRED1: Spec = Spec { trans: [1.0, 1.0, 1.0], score: 1.0, ..D };
const PRED2: Spec = Spec { trans: [11.0, 10.0, 1.0], size: [2.0, 2.0, 2.0], score: 0.9, ..D };
const PRED3: Spec = Spec { trans: [100.0, 10.0, 1.0], size: [2.0, 2.0, 2.0], score: 0.8, ..D };

#[test]
fn test_tp_simple_test_one_img() {
    let pred4 = Spec { trans: [20.0, 20.0, 1.0], size: [2.0, 4.0, 2.0], score: 0.7, ..D };
    let pred5 = Spec { trans: [21.0, 20.0, 1.0], size: [2.0, 4.0, 2.0], score: 0.7, ..D };
    let te = TpMetric::TransErr;
    check_tp(&[("sample1", vec![GT2])], &[("sample1", vec![PRED2])], 1.0, te);
    let target = ((0.0 + 0.0) / 2.0 + (0.0 + 0.5) / 2.0) / (2.0 * 0.9);
    check_tp(&[("sample1", vec![GT1, GT2])], &[("sample1", vec![PRED1, PRED2])], target, te);
    check_tp(&[("sample1", vec![GT1, GT2])], &[("sample1", vec![PRED1, PRED2, PRED3])], target, te);
    let target = ((0.0 + 0.0) / 2.0 + (0.0 + 0.5) / 2.0 + (0.5 + 0.33) / 2.0) / (3.0 * 0.9);
    check_tp(&[("sample1", vec![GT1, GT2, GT3])], &[("sample1", vec![PRED1, PRED2, pred4])], target, te);
    check_tp(&[("sample1", vec![GT2, GT3])], &[("sample1", vec![PRED2, pred5])], 1.0, te);
}

#[test]
fn test_tp_simple_test_two_imgs() {
    let pred4 = Spec { trans: [21.0, 20.0, 1.0], size: [2.0, 4.0, 2.0], score: 0.7, ..D };
    let te = TpMetric::TransErr;
    check_tp(&[("sample1", vec![GT2])], &[("sample1", vec![PRED2])], 1.0, te);
    let target = ((0.0 + 0.0) / 2.0 + (0.0 + 0.5) / 2.0) / (2.0 * 0.9);
    check_tp(
        &[("sample1", vec![GT1]), ("sample2", vec![GT2])],
        &[("sample1", vec![PRED1]), ("sample2", vec![PRED2])],
        target,
        te,
    );
    check_tp(
        &[("sample1", vec![GT1]), ("sample2", vec![GT2]), ("sample3", vec![])],
        &[("sample1", vec![PRED1]), ("sample2", vec![PRED2, PRED3]), ("sample3", vec![])],
        target,
        te,
    );
    check_tp(
        &[("sample1", vec![GT2, GT3]), ("sample2", vec![GT3])],
        &[("sample1", vec![PRED2]), ("sample2", vec![pred4])],
        1.0,
        te,
    );
}

// ---- TestAlgo -----------------------------------------------------------------------------

/// The devkit's `DetectionMetricData.random_md()` shape: confidence = linspace(0, 1)[::-1].
fn random_like_md() -> MetricData {
    let mut md = MetricData::no_predictions();
    md.confidence = recall_points().into_iter().rev().collect();
    md.precision = (0..101).map(|i| ((i * 37) % 101) as f64 / 101.0).collect();
    md.trans_err = (0..101).map(|i| ((i * 53) % 101) as f64 / 101.0).collect();
    md
}

#[test]
fn test_algo_test_calc_tp() {
    // min_recall greater than the maximum recall index: error 1.
    assert_eq!(calc_tp(&random_like_md(), 1.0, TpMetric::TransErr), 1.0);
}

#[test]
fn test_algo_test_calc_ap() {
    let md = random_like_md();
    // Negative min_recall and min_precision; more than 1 min_precision / min_recall.
    assert!(calc_ap(&md, -0.5, 0.4).is_err());
    assert!(calc_ap(&md, 0.5, -0.8).is_err());
    assert!(calc_ap(&md, 0.7, 1.0).is_err());
    assert!(calc_ap(&md, 1.2, 0.0).is_err());
    assert!(calc_ap(&md, 0.1, 0.1).is_ok());
}

#[derive(serde::Deserialize)]
struct FixtureBox {
    translation: [f64; 3],
    size: [f64; 3],
    rotation: [f64; 4],
    velocity: [f64; 2],
    detection_name: String,
    detection_score: f64,
    attribute_name: String,
}

#[derive(serde::Deserialize)]
struct FixtureClass {
    gt: indexmap::IndexMap<String, Vec<FixtureBox>>,
    pred: indexmap::IndexMap<String, Vec<FixtureBox>>,
}

#[derive(serde::Deserialize)]
struct Fixture {
    classes: indexmap::IndexMap<String, FixtureClass>,
    nd_score: f64,
    details_at_2: indexmap::IndexMap<String, indexmap::IndexMap<String, Vec<f64>>>,
}

fn fixture_boxes(m: &indexmap::IndexMap<String, Vec<FixtureBox>>) -> EvalBoxes {
    let mut eb = EvalBoxes::new();
    for (tok, boxes) in m {
        eb.add_boxes(
            tok,
            boxes.iter().map(|b| DetectionBox {
                velocity: b.velocity,
                detection_score: b.detection_score,
                attribute_name: bevcon_eval::boxes::intern_attribute(&b.attribute_name).unwrap(),
                ..DetectionBox::new(
                    DetectionClass::from_name(&b.detection_name).unwrap(),
                    b.translation,
                    b.size,
                    b.rotation,
                )
            }),
        );
    }
    eb
}

/// `TestAlgo.test_nd_score` on the devkit's own random boxes (seed 42, written by
/// scripts/eval_devkit_fixtures.py): NDS 0.08606662159639042, and every curve equal.
#[test]
fn test_algo_test_nd_score() {
    let text = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/devkit_test_nd_score.json")).unwrap();
    let fx: Fixture = serde_json::from_slice(&text).unwrap();
    let cfg = DetectionConfig::cvpr_2019();
    let mut label_aps = Vec::new();
    let mut label_tp_errors = Vec::new();
    for (name, data) in &fx.classes {
        let c = DetectionClass::from_name(name).unwrap();
        let (gt, pred) = (fixture_boxes(&data.gt), fixture_boxes(&data.pred));
        let md = accumulate(&gt, &pred, c, 2.0);
        let want = &fx.details_at_2[name];
        for (key, got) in [
            ("precision", &md.precision),
            ("confidence", &md.confidence),
            ("trans_err", &md.trans_err),
            ("vel_err", &md.vel_err),
            ("scale_err", &md.scale_err),
            ("orient_err", &md.orient_err),
            ("attr_err", &md.attr_err),
        ] {
            for (i, (a, b)) in got.iter().zip(&want[key]).enumerate() {
                assert!((a - b).abs() <= 1e-12, "{name} {key}[{i}]: {a} vs devkit {b}");
            }
        }
        let ap = calc_ap(&md, 0.1, 0.1).unwrap();
        label_aps.push((c, cfg.dist_ths.iter().map(|t| (*t, ap)).collect()));
        let errs = TpMetric::ALL.map(|m| if m.undefined_for(c) { f64::NAN } else { calc_tp(&md, 0.1, m) });
        label_tp_errors.push((c, errs));
    }
    let metrics = DetectionMetrics { cfg, label_aps, label_tp_errors, eval_time: 0.0 };
    assert_eq!(fx.nd_score, 0.08606662159639042);
    assert!((metrics.nd_score() - 0.08606662159639042).abs() <= 1e-15, "{}", metrics.nd_score());
}
