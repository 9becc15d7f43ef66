//! The evaluation's outputs: `metrics_summary.json` and `metrics_details.json` (the devkit's
//! keys, layout and number formatting, bare `NaN` included), the devkit-style console table,
//! and the box-convention warning.

use crate::error::{EvalError, Result};
use crate::metrics::{DetectionMetrics, MetricDataList, TpMetric};
use crate::pyjson::PyJson;
use std::path::Path;

/// Writes `metrics_summary.json` (summary + `meta`) and `metrics_details.json` (the curves)
/// into `out_dir` (created if needed), as `json.dump(..., indent=2)` writes them.
pub fn write_metrics(out_dir: &Path, metrics: &DetectionMetrics, mdl: &MetricDataList, meta: &PyJson) -> Result<()> {
    std::fs::create_dir_all(out_dir).map_err(|e| EvalError::io(out_dir, e))?;
    let summary = out_dir.join("metrics_summary.json");
    std::fs::write(&summary, metrics.to_py(meta).dump(Some(2))).map_err(|e| EvalError::io(&summary, e))?;
    let details = out_dir.join("metrics_details.json");
    std::fs::write(&details, mdl.to_py().dump(Some(2))).map_err(|e| EvalError::io(&details, e))?;
    Ok(())
}

/// Python's `'%.{prec}f' % x` (`nan`, `inf` for the non-finite values).
fn py_f(x: f64, prec: usize) -> String {
    if x.is_nan() {
        "nan".into()
    } else if x.is_infinite() {
        if x > 0.0 { "inf".into() } else { "-inf".into() }
    } else {
        format!("{x:.prec$}")
    }
}

/// The devkit's console summary: mAP, the five mean TP errors, NDS, eval time, then the
/// per-class table (AP and TP errors), with the devkit's formats.
pub fn format_table(metrics: &DetectionMetrics) -> String {
    let mut s = String::new();
    s.push_str(&format!("mAP: {}\n", py_f(metrics.mean_ap(), 4)));
    for (m, v) in TpMetric::ALL.iter().zip(metrics.tp_errors()) {
        s.push_str(&format!("{}: {}\n", m.short_name(), py_f(v, 4)));
    }
    s.push_str(&format!("NDS: {}\n", py_f(metrics.nd_score(), 4)));
    s.push_str(&format!("Eval time: {}s\n", py_f(metrics.eval_time, 1)));
    s.push_str("\nPer-class results:\n");
    s.push_str(&format!(
        "{:<20}\t{:<6}\t{:<6}\t{:<6}\t{:<6}\t{:<6}\t{:<6}\n",
        "Object Class", "AP", "ATE", "ASE", "AOE", "AVE", "AAE"
    ));
    for (c, ap) in metrics.mean_dist_aps() {
        let e = |m| py_f(metrics.label_tp(c, m), 3);
        s.push_str(&format!(
            "{:<20}\t{:<6}\t{:<6}\t{:<6}\t{:<6}\t{:<6}\t{:<6}\n",
            c.name(),
            py_f(ap, 3),
            e(TpMetric::TransErr),
            e(TpMetric::ScaleErr),
            e(TpMetric::OrientErr),
            e(TpMetric::VelErr),
            e(TpMetric::AttrErr)
        ));
    }
    s
}

/// mAP at or above this is "normal": the detector finds the objects (centres are right).
pub const CONVENTION_MIN_MAP: f64 = 0.10;
/// mASE in this range is "near 0.7": the scale error of boxes whose width and length are
/// swapped (a car's `[l, w, h]` read as `[w, l, h]` has 1 - IoU = 0.74).
pub const CONVENTION_MASE: std::ops::RangeInclusive<f64> = 0.55..=0.85;
/// mAOE in this range is "near 1.5": the orientation error of a yaw off by about pi/2.
pub const CONVENTION_MAOE: std::ops::RangeInclusive<f64> = 1.2..=1.9;

/// The box-convention check: when mAP is normal ([`CONVENTION_MIN_MAP`]) but mASE is near 0.7
/// ([`CONVENTION_MASE`]) and mAOE near 1.5 ([`CONVENTION_MAOE`]), the boxes were most likely
/// written with the wrong size order or yaw convention; returns the warning to print.
pub fn convention_warning(metrics: &DetectionMetrics) -> Option<String> {
    let map = metrics.mean_ap();
    let errs = metrics.tp_errors();
    let (mase, maoe) = (errs[1], errs[2]);
    if map >= CONVENTION_MIN_MAP && CONVENTION_MASE.contains(&mase) && CONVENTION_MAOE.contains(&maoe) {
        Some(format!(
            "warning: mAP is {map:.3} (objects are found) but mASE is {mase:.3} (near 0.7) and mAOE is {maoe:.3} \
             (near 1.5): the signature of boxes written with the wrong size order (nuScenes wants [w, l, h] with \
             the length along the box's x axis) or the wrong yaw convention (e.g. an mmdet3d LiDAR yaw, which is \
             -yaw - pi/2 in nuScenes). Check the conversion to nuScenes boxes."
        ))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DetectionConfig;
    use bevcon_data::boxes::DetectionClass;

    fn metrics_with(ap: f64, errs: [f64; 5]) -> DetectionMetrics {
        let cfg = DetectionConfig::cvpr_2019();
        DetectionMetrics {
            label_aps: DetectionClass::ALL.iter().map(|&c| (c, cfg.dist_ths.iter().map(|t| (*t, ap)).collect())).collect(),
            label_tp_errors: DetectionClass::ALL.iter().map(|&c| (c, errs)).collect(),
            cfg,
            eval_time: 1.25,
        }
    }

    #[test]
    fn convention_warning_fires_on_swapped_size_and_yaw_signature() {
        let w = convention_warning(&metrics_with(0.3, [0.6, 0.72, 1.55, 0.9, 0.2])).unwrap();
        assert!(w.contains("size order") && w.contains("yaw"));
        // Edges of the ranges are included.
        assert!(convention_warning(&metrics_with(0.1, [0.6, 0.55, 1.9, 0.9, 0.2])).is_some());
    }

    #[test]
    fn convention_warning_stays_silent_for_normal_or_broken_models() {
        // A healthy model.
        assert!(convention_warning(&metrics_with(0.35, [0.6, 0.27, 0.5, 0.9, 0.2])).is_none());
        // mAP too low: a broken model, not a convention problem.
        assert!(convention_warning(&metrics_with(0.05, [0.9, 0.72, 1.55, 1.0, 0.5])).is_none());
        // Only one of the two errors is off.
        assert!(convention_warning(&metrics_with(0.3, [0.6, 0.72, 0.5, 0.9, 0.2])).is_none());
        assert!(convention_warning(&metrics_with(0.3, [0.6, 0.27, 1.55, 0.9, 0.2])).is_none());
        assert!(convention_warning(&metrics_with(0.3, [0.6, 0.86, 1.55, 0.9, 0.2])).is_none());
    }

    #[test]
    fn table_uses_devkit_formats() {
        let mut m = metrics_with(0.5, [0.25, 0.5, 0.75, 1.0, 0.125]);
        m.label_tp_errors[8].1 = [0.25, 0.5, f64::NAN, f64::NAN, f64::NAN];
        let t = format_table(&m);
        assert!(t.starts_with("mAP: 0.5000\nmATE: 0.2500\nmASE: 0.5000\n"), "{t}");
        assert!(t.contains("Eval time: 1.2s\n"));
        assert!(t.contains("traffic_cone        \t0.500 \t0.250 \t0.500 \tnan   \tnan   \tnan   \n"), "{t}");
    }
}
