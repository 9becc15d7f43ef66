//! The evaluation's result types: per-threshold curves ([`MetricData`], [`MetricDataList`])
//! and the summary ([`DetectionMetrics`]: APs, TP errors, mAP, NDS), serialised exactly as the
//! devkit's `metrics_details.json` and `metrics_summary.json`.

use crate::config::{DetectionConfig, Num};
use crate::npy;
use crate::pyjson::PyJson;
use bevcon_data::boxes::DetectionClass;

/// Points of every interpolated curve (recall 0, 0.01, ..., 1).
pub const NELEM: usize = 101;

/// The five true-positive metrics, in the devkit's order (`TP_METRICS`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TpMetric {
    /// xy centre distance (m).
    TransErr,
    /// 1 - aligned 3D IoU.
    ScaleErr,
    /// Absolute yaw difference (rad; period pi for barriers).
    OrientErr,
    /// xy velocity difference (m/s).
    VelErr,
    /// 1 - attribute accuracy.
    AttrErr,
}

impl TpMetric {
    /// All five, in the devkit's order.
    pub const ALL: [TpMetric; 5] =
        [TpMetric::TransErr, TpMetric::ScaleErr, TpMetric::OrientErr, TpMetric::VelErr, TpMetric::AttrErr];

    /// The devkit's key, e.g. `trans_err`.
    pub fn name(self) -> &'static str {
        match self {
            TpMetric::TransErr => "trans_err",
            TpMetric::ScaleErr => "scale_err",
            TpMetric::OrientErr => "orient_err",
            TpMetric::VelErr => "vel_err",
            TpMetric::AttrErr => "attr_err",
        }
    }

    /// The summary name printed by the devkit, e.g. `mATE`.
    pub fn short_name(self) -> &'static str {
        match self {
            TpMetric::TransErr => "mATE",
            TpMetric::ScaleErr => "mASE",
            TpMetric::OrientErr => "mAOE",
            TpMetric::VelErr => "mAVE",
            TpMetric::AttrErr => "mAAE",
        }
    }

    /// Whether the devkit reports this metric as NaN for the class (cones: attribute,
    /// velocity and orientation; barriers: attribute and velocity).
    pub fn undefined_for(self, class: DetectionClass) -> bool {
        match class {
            DetectionClass::TrafficCone => {
                matches!(self, TpMetric::AttrErr | TpMetric::VelErr | TpMetric::OrientErr)
            }
            DetectionClass::Barrier => matches!(self, TpMetric::AttrErr | TpMetric::VelErr),
            _ => false,
        }
    }
}

/// The accumulated and interpolated data of one class at one distance threshold (the
/// devkit's `DetectionMetricData`). Every array has [`NELEM`] points; `recall` is
/// `linspace(0, 1, 101)`; the others are sampled at those recalls.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricData {
    /// Recall points.
    pub recall: Vec<f64>,
    /// Precision at each recall (0 past the maximum recall).
    pub precision: Vec<f64>,
    /// Score threshold at each recall (0 past the maximum recall).
    pub confidence: Vec<f64>,
    /// Cumulative-mean translation error.
    pub trans_err: Vec<f64>,
    /// Cumulative-mean velocity error.
    pub vel_err: Vec<f64>,
    /// Cumulative-mean scale error.
    pub scale_err: Vec<f64>,
    /// Cumulative-mean orientation error.
    pub orient_err: Vec<f64>,
    /// Cumulative-mean attribute error.
    pub attr_err: Vec<f64>,
}

/// `np.linspace(0, 1, 101)` (element `i` is `i * 0.01`, the last exactly 1).
pub fn recall_points() -> Vec<f64> {
    (0..NELEM).map(|i| if i == NELEM - 1 { 1.0 } else { i as f64 * 0.01 }).collect()
}

impl MetricData {
    /// The devkit's `no_predictions()`: precision and confidence 0, every error 1.
    pub fn no_predictions() -> MetricData {
        MetricData {
            recall: recall_points(),
            precision: vec![0.0; NELEM],
            confidence: vec![0.0; NELEM],
            trans_err: vec![1.0; NELEM],
            vel_err: vec![1.0; NELEM],
            scale_err: vec![1.0; NELEM],
            orient_err: vec![1.0; NELEM],
            attr_err: vec![1.0; NELEM],
        }
    }

    /// The error curve of a TP metric.
    pub fn error(&self, m: TpMetric) -> &[f64] {
        match m {
            TpMetric::TransErr => &self.trans_err,
            TpMetric::ScaleErr => &self.scale_err,
            TpMetric::OrientErr => &self.orient_err,
            TpMetric::VelErr => &self.vel_err,
            TpMetric::AttrErr => &self.attr_err,
        }
    }

    /// The devkit's `max_recall_ind`: the last index with a non-zero confidence (0 if none).
    pub fn max_recall_ind(&self) -> usize {
        self.confidence.iter().rposition(|&c| c != 0.0).unwrap_or(0)
    }

    /// The devkit's `serialize()` (keys in its order).
    pub fn to_py(&self) -> PyJson {
        PyJson::Dict(vec![
            ("recall".into(), PyJson::floats(&self.recall)),
            ("precision".into(), PyJson::floats(&self.precision)),
            ("confidence".into(), PyJson::floats(&self.confidence)),
            ("trans_err".into(), PyJson::floats(&self.trans_err)),
            ("vel_err".into(), PyJson::floats(&self.vel_err)),
            ("scale_err".into(), PyJson::floats(&self.scale_err)),
            ("orient_err".into(), PyJson::floats(&self.orient_err)),
            ("attr_err".into(), PyJson::floats(&self.attr_err)),
        ])
    }
}

/// [`MetricData`] per (class, distance threshold), in insertion order (class-major, as the
/// devkit fills it).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MetricDataList {
    /// ((class, threshold), data).
    pub entries: Vec<((DetectionClass, Num), MetricData)>,
}

impl MetricDataList {
    /// The data of a class at a threshold.
    pub fn get(&self, class: DetectionClass, dist_th: f64) -> Option<&MetricData> {
        self.entries.iter().find(|((c, t), _)| *c == class && t.get() == dist_th).map(|(_, m)| m)
    }

    /// The devkit's `serialize()`: keys `"{class}:{threshold}"` (`car:0.5`).
    pub fn to_py(&self) -> PyJson {
        PyJson::Dict(
            self.entries
                .iter()
                .map(|((c, t), md)| (format!("{}:{}", c.name(), t.py_str()), md.to_py()))
                .collect(),
        )
    }
}

/// The summary metrics (the devkit's `DetectionMetrics`). Classes and thresholds are in
/// config order.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionMetrics {
    /// The config evaluated with.
    pub cfg: DetectionConfig,
    /// Per class: AP at each threshold.
    pub label_aps: Vec<(DetectionClass, Vec<(Num, f64)>)>,
    /// Per class: the five TP errors in [`TpMetric::ALL`] order (NaN where undefined).
    pub label_tp_errors: Vec<(DetectionClass, [f64; 5])>,
    /// Seconds the metric computation took (the devkit's `eval_time`: accumulate + metrics,
    /// not loading).
    pub eval_time: f64,
}

impl DetectionMetrics {
    /// AP of a class at a threshold.
    pub fn label_ap(&self, class: DetectionClass, dist_th: f64) -> f64 {
        self.label_aps
            .iter()
            .find(|(c, _)| *c == class)
            .and_then(|(_, v)| v.iter().find(|(t, _)| t.get() == dist_th))
            .map_or(f64::NAN, |(_, ap)| *ap)
    }

    /// A TP error of a class.
    pub fn label_tp(&self, class: DetectionClass, m: TpMetric) -> f64 {
        let k = TpMetric::ALL.iter().position(|x| *x == m).unwrap_or(0);
        self.label_tp_errors.iter().find(|(c, _)| *c == class).map_or(f64::NAN, |(_, e)| e[k])
    }

    /// Mean AP over thresholds, per class (`np.mean`).
    pub fn mean_dist_aps(&self) -> Vec<(DetectionClass, f64)> {
        self.label_aps
            .iter()
            .map(|(c, v)| (*c, npy::mean(&v.iter().map(|(_, ap)| *ap).collect::<Vec<_>>())))
            .collect()
    }

    /// mAP: the mean of [`DetectionMetrics::mean_dist_aps`].
    pub fn mean_ap(&self) -> f64 {
        npy::mean(&self.mean_dist_aps().iter().map(|(_, a)| *a).collect::<Vec<_>>())
    }

    /// Per TP metric: `np.nanmean` over classes.
    pub fn tp_errors(&self) -> [f64; 5] {
        std::array::from_fn(|k| {
            npy::nanmean(&self.label_tp_errors.iter().map(|(_, e)| e[k]).collect::<Vec<_>>())
        })
    }

    /// Per TP metric: `max(0, 1 - error)` (0 for a NaN error, as Python's `max` gives).
    pub fn tp_scores(&self) -> [f64; 5] {
        self.tp_errors().map(|e| {
            let s = 1.0 - e;
            if s > 0.0 {
                s
            } else {
                0.0
            }
        })
    }

    /// NDS = (weight * mAP + sum of the TP scores) / (weight + 5).
    pub fn nd_score(&self) -> f64 {
        let w = self.cfg.mean_ap_weight.get();
        let total = w * self.mean_ap() + npy::sum(&self.tp_scores());
        total / (w + TpMetric::ALL.len() as f64)
    }

    /// The devkit's `serialize()` plus `meta` (the content of `metrics_summary.json`).
    pub fn to_py(&self, meta: &PyJson) -> PyJson {
        let tp_dict = |v: [f64; 5]| {
            PyJson::Dict(
                TpMetric::ALL.iter().zip(v).map(|(m, x)| (m.name().to_string(), PyJson::Float(x))).collect(),
            )
        };
        PyJson::Dict(vec![
            (
                "label_aps".into(),
                PyJson::Dict(
                    self.label_aps
                        .iter()
                        .map(|(c, v)| {
                            let d = v.iter().map(|(t, ap)| (t.py_str(), PyJson::Float(*ap))).collect();
                            (c.name().to_string(), PyJson::Dict(d))
                        })
                        .collect(),
                ),
            ),
            (
                "mean_dist_aps".into(),
                PyJson::Dict(
                    self.mean_dist_aps()
                        .into_iter()
                        .map(|(c, a)| (c.name().to_string(), PyJson::Float(a)))
                        .collect(),
                ),
            ),
            ("mean_ap".into(), PyJson::Float(self.mean_ap())),
            (
                "label_tp_errors".into(),
                PyJson::Dict(
                    self.label_tp_errors.iter().map(|(c, e)| (c.name().to_string(), tp_dict(*e))).collect(),
                ),
            ),
            ("tp_errors".into(), tp_dict(self.tp_errors())),
            ("tp_scores".into(), tp_dict(self.tp_scores())),
            ("nd_score".into(), PyJson::Float(self.nd_score())),
            ("eval_time".into(), PyJson::Float(self.eval_time)),
            ("cfg".into(), self.cfg.to_py()),
            ("meta".into(), meta.clone()),
        ])
    }
}
