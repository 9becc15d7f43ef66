//! The evaluation config: the devkit's `DetectionConfig`, read from and written as its JSON.

use crate::error::{EvalError, Result};
use crate::pyjson::{py_float_repr, PyJson};
use bevcon_data::boxes::DetectionClass;

/// A config number as the devkit's JSON holds it: a Python int or float. The distinction only
/// shows in the outputs (`"class_range": {"car": 50}`, metric keys `car:1.0` vs `car:1`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Num {
    /// A JSON integer.
    Int(i64),
    /// A JSON float.
    Float(f64),
}

impl Num {
    /// The value.
    pub fn get(self) -> f64 {
        match self {
            Num::Int(i) => i as f64,
            Num::Float(x) => x,
        }
    }

    /// Python's `str()` of the value (the devkit's metric keys use it).
    pub fn py_str(self) -> String {
        match self {
            Num::Int(i) => i.to_string(),
            Num::Float(x) => py_float_repr(x),
        }
    }

    fn to_py(self) -> PyJson {
        match self {
            Num::Int(i) => PyJson::Int(i),
            Num::Float(x) => PyJson::Float(x),
        }
    }

    fn from_value(v: &serde_json::Value, field: &str) -> Result<Num> {
        let n = v
            .as_number()
            .ok_or_else(|| EvalError::Config(format!("{field}: expected a number, got {v}")))?;
        Ok(match n.as_i64() {
            Some(i) => Num::Int(i),
            None => Num::Float(n.as_f64().unwrap_or(f64::NAN)),
        })
    }
}

/// The only distance function of the detection challenge: xy distance of the box centres.
pub const CENTER_DISTANCE: &str = "center_distance";

/// The detection evaluation settings (the devkit's `DetectionConfig`).
///
/// Invariants (checked by [`DetectionConfig::new`]): `class_range` names each of the 10
/// detection classes exactly once (its order is the order of every per-class output);
/// `dist_ths` is non-empty without duplicates and contains `dist_th_tp`;
/// `0 <= min_recall <= 1`, `0 <= min_precision < 1`; `dist_fcn` is `center_distance`.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectionConfig {
    /// Per class: boxes with an ego distance `>=` this are dropped (metres).
    pub class_range: Vec<(DetectionClass, Num)>,
    /// The distance function's name (`center_distance`).
    pub dist_fcn: String,
    /// The matching thresholds (metres) AP is averaged over.
    pub dist_ths: Vec<Num>,
    /// The matching threshold of the TP errors.
    pub dist_th_tp: Num,
    /// Recall below which the precision / error curves are ignored.
    pub min_recall: Num,
    /// Precision subtracted before integrating AP.
    pub min_precision: Num,
    /// Most boxes a sample may have in a results file.
    pub max_boxes_per_sample: Num,
    /// The weight of mAP in NDS.
    pub mean_ap_weight: Num,
}

impl DetectionConfig {
    /// The built-in `detection_cvpr_2019` config (the devkit's default).
    pub fn cvpr_2019() -> DetectionConfig {
        use DetectionClass as C;
        let range = |c: C| {
            Num::Int(match c {
                C::Car | C::Truck | C::Bus | C::Trailer | C::ConstructionVehicle => 50,
                C::Pedestrian | C::Motorcycle | C::Bicycle => 40,
                C::TrafficCone | C::Barrier => 30,
            })
        };
        DetectionConfig {
            class_range: DetectionClass::ALL.iter().map(|&c| (c, range(c))).collect(),
            dist_fcn: CENTER_DISTANCE.to_string(),
            dist_ths: vec![Num::Float(0.5), Num::Float(1.0), Num::Float(2.0), Num::Float(4.0)],
            dist_th_tp: Num::Float(2.0),
            min_recall: Num::Float(0.1),
            min_precision: Num::Float(0.1),
            max_boxes_per_sample: Num::Int(500),
            mean_ap_weight: Num::Int(5),
        }
    }

    /// Checks the invariants listed on the type.
    pub fn validate(&self) -> Result<()> {
        let mut seen = [false; 10];
        for (c, r) in &self.class_range {
            if std::mem::replace(&mut seen[c.index()], true) {
                return Err(EvalError::Config(format!("class_range names {} twice", c.name())));
            }
            if r.get().is_nan() {
                return Err(EvalError::Config(format!("class_range.{} is NaN", c.name())));
            }
        }
        if let Some(i) = seen.iter().position(|s| !s) {
            return Err(EvalError::Config(format!(
                "class_range must name all 10 detection classes; {} is missing",
                DetectionClass::ALL[i].name()
            )));
        }
        if self.dist_fcn != CENTER_DISTANCE {
            return Err(EvalError::Config(format!("unknown distance function {}", self.dist_fcn)));
        }
        if self.dist_ths.is_empty() {
            return Err(EvalError::Config("dist_ths is empty".into()));
        }
        for (i, t) in self.dist_ths.iter().enumerate() {
            if self.dist_ths[..i].iter().any(|u| u.get() == t.get()) {
                return Err(EvalError::Config(format!("dist_ths holds {} twice", t.py_str())));
            }
        }
        if !self.dist_ths.iter().any(|t| t.get() == self.dist_th_tp.get()) {
            return Err(EvalError::Config("dist_th_tp must be in dist_ths".into()));
        }
        let (r, p) = (self.min_recall.get(), self.min_precision.get());
        if !(0.0..=1.0).contains(&r) {
            return Err(EvalError::Config(format!("min_recall {r} is not in [0, 1]")));
        }
        if !(0.0..1.0).contains(&p) {
            return Err(EvalError::Config(format!("min_precision {p} is not in [0, 1)")));
        }
        if self.max_boxes_per_sample.get().is_nan() || self.mean_ap_weight.get().is_nan() {
            return Err(EvalError::Config("max_boxes_per_sample / mean_ap_weight is NaN".into()));
        }
        Ok(())
    }

    /// `max_boxes_per_sample` as a count (a negative value allows none).
    pub fn max_boxes(&self) -> usize {
        let max = self.max_boxes_per_sample.get();
        if max >= 0.0 {
            max as usize
        } else {
            0
        }
    }

    /// The classes in config order (the order of every per-class output).
    pub fn class_names(&self) -> impl Iterator<Item = DetectionClass> + '_ {
        self.class_range.iter().map(|(c, _)| *c)
    }

    /// The range of a class (metres).
    pub fn range_of(&self, class: DetectionClass) -> f64 {
        self.class_range.iter().find(|(c, _)| *c == class).map_or(f64::NAN, |(_, r)| r.get())
    }

    /// Reads a devkit-format config JSON (like `detection_cvpr_2019.json`).
    pub fn from_json(bytes: &[u8]) -> Result<DetectionConfig> {
        let v: serde_json::Value = crate::pyjson::from_py_slice(bytes)
            .map_err(|e| EvalError::Config(format!("invalid JSON: {e}")))?;
        let field = |name: &str| {
            v.get(name).ok_or_else(|| EvalError::Config(format!("missing field {name}")))
        };
        let ranges = field("class_range")?
            .as_object()
            .ok_or_else(|| EvalError::Config("class_range must be an object".into()))?;
        let mut class_range = Vec::new();
        for (k, r) in ranges {
            let c = DetectionClass::from_name(k)
                .ok_or_else(|| EvalError::Config(format!("class_range: unknown class {k}")))?;
            class_range.push((c, Num::from_value(r, &format!("class_range.{k}"))?));
        }
        let dist_fcn = field("dist_fcn")?
            .as_str()
            .ok_or_else(|| EvalError::Config("dist_fcn must be a string".into()))?
            .to_string();
        let dist_ths = field("dist_ths")?
            .as_array()
            .ok_or_else(|| EvalError::Config("dist_ths must be a list".into()))?
            .iter()
            .map(|t| Num::from_value(t, "dist_ths"))
            .collect::<Result<Vec<_>>>()?;
        let num = |name: &str| field(name).and_then(|x| Num::from_value(x, name));
        let cfg = DetectionConfig {
            class_range,
            dist_fcn,
            dist_ths,
            dist_th_tp: num("dist_th_tp")?,
            min_recall: num("min_recall")?,
            min_precision: num("min_precision")?,
            max_boxes_per_sample: num("max_boxes_per_sample")?,
            mean_ap_weight: num("mean_ap_weight")?,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The devkit's `DetectionConfig.serialize()` (the `cfg` of `metrics_summary.json`).
    pub fn to_py(&self) -> PyJson {
        PyJson::Dict(vec![
            (
                "class_range".into(),
                PyJson::Dict(
                    self.class_range.iter().map(|(c, r)| (c.name().to_string(), r.to_py())).collect(),
                ),
            ),
            ("dist_fcn".into(), PyJson::Str(self.dist_fcn.clone())),
            ("dist_ths".into(), PyJson::List(self.dist_ths.iter().map(|t| t.to_py()).collect())),
            ("dist_th_tp".into(), self.dist_th_tp.to_py()),
            ("min_recall".into(), self.min_recall.to_py()),
            ("min_precision".into(), self.min_precision.to_py()),
            ("max_boxes_per_sample".into(), self.max_boxes_per_sample.to_py()),
            ("mean_ap_weight".into(), self.mean_ap_weight.to_py()),
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DEVKIT_CVPR_2019: &str = r#"{
  "class_range": {"car": 50, "truck": 50, "bus": 50, "trailer": 50, "construction_vehicle": 50,
    "pedestrian": 40, "motorcycle": 40, "bicycle": 40, "traffic_cone": 30, "barrier": 30},
  "dist_fcn": "center_distance", "dist_ths": [0.5, 1.0, 2.0, 4.0], "dist_th_tp": 2.0,
  "min_recall": 0.1, "min_precision": 0.1, "max_boxes_per_sample": 500, "mean_ap_weight": 5}"#;

    #[test]
    fn builtin_cvpr_2019_equals_devkit_json() {
        let cfg = DetectionConfig::from_json(DEVKIT_CVPR_2019.as_bytes()).unwrap();
        assert_eq!(cfg, DetectionConfig::cvpr_2019());
        assert!(cfg.validate().is_ok());
        assert_eq!(cfg.dist_ths[1].py_str(), "1.0");
        assert_eq!(cfg.range_of(DetectionClass::Barrier), 30.0);
    }

    #[test]
    fn config_rejects_missing_class_and_foreign_tp_threshold() {
        let mut cfg = DetectionConfig::cvpr_2019();
        cfg.class_range.pop();
        assert!(matches!(cfg.validate(), Err(EvalError::Config(m)) if m.contains("barrier")));
        let mut cfg = DetectionConfig::cvpr_2019();
        cfg.dist_th_tp = Num::Float(3.0);
        assert!(cfg.validate().is_err());
        let mut cfg = DetectionConfig::cvpr_2019();
        cfg.min_precision = Num::Int(1);
        assert!(cfg.validate().is_err());
    }
}
