//! PNG plots of the curves, per class: precision-recall at every distance threshold
//! (`{class}_pr.png`) and the TP-error curves at `dist_th_tp` (`{class}_tp.png`), like the
//! devkit's `class_pr_curve` / `class_tp_curve` (PNG instead of PDF). Text uses the DejaVu
//! font bundled by the `dejavu` crate (no system fonts needed).

use crate::config::DetectionConfig;
use crate::error::{EvalError, Result};
use crate::metrics::{DetectionMetrics, MetricDataList, TpMetric};
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::Once;

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        // A bundled font cannot fail to parse; if it did, text would be missing, not wrong.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    });
}

const COLORS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];

fn plot_err(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Plot { path: path.to_path_buf(), message: e.to_string() }
}

/// Writes the per-class PR and TP plots into `dir` (created if needed); returns the files.
pub fn write_plots(dir: &Path, metrics: &DetectionMetrics, mdl: &MetricDataList, cfg: &DetectionConfig) -> Result<Vec<PathBuf>> {
    register_font();
    std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
    let mut files = Vec::new();
    for c in cfg.class_names() {
        let path = dir.join(format!("{}_pr.png", c.name()));
        pr_plot(&path, c, metrics, mdl, cfg).map_err(|e| plot_err(&path, e))?;
        files.push(path);
        let path = dir.join(format!("{}_tp.png", c.name()));
        tp_plot(&path, c, metrics, mdl, cfg).map_err(|e| plot_err(&path, e))?;
        files.push(path);
    }
    Ok(files)
}

type DynErr = Box<dyn std::error::Error>;

fn pr_plot(
    path: &Path,
    c: bevcon_data::boxes::DetectionClass,
    metrics: &DetectionMetrics,
    mdl: &MetricDataList,
    cfg: &DetectionConfig,
) -> Result<(), DynErr> {
    let root = BitMapBackend::new(path, (640, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let ap = metrics.mean_dist_aps().into_iter().find(|(k, _)| *k == c).map_or(f64::NAN, |(_, a)| a);
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{}: AP {:.3}", c.name(), ap), ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..1.0, 0.0..1.05)?;
    chart.configure_mesh().x_desc("Recall").y_desc("Precision").draw()?;
    let min_recall = cfg.min_recall.get();
    for (k, t) in cfg.dist_ths.iter().enumerate() {
        let Some(md) = mdl.get(c, t.get()) else { continue };
        let color = COLORS[k % COLORS.len()];
        let label = format!("dist {}: AP {:.3}", t.py_str(), metrics.label_ap(c, t.get()));
        chart
            .draw_series(LineSeries::new(md.recall.iter().copied().zip(md.precision.iter().copied()), color.stroke_width(2)))?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    }
    let grey = RGBColor(128, 128, 128);
    chart.draw_series(LineSeries::new(vec![(min_recall, 0.0), (min_recall, 1.05)], grey))?;
    let mp = cfg.min_precision.get();
    chart.draw_series(LineSeries::new(vec![(0.0, mp), (1.0, mp)], grey))?;
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}

fn tp_plot(
    path: &Path,
    c: bevcon_data::boxes::DetectionClass,
    metrics: &DetectionMetrics,
    mdl: &MetricDataList,
    cfg: &DetectionConfig,
) -> Result<(), DynErr> {
    let root = BitMapBackend::new(path, (640, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let md = mdl.get(c, cfg.dist_th_tp.get());
    let first = crate::npy::first_index(cfg.min_recall.get());
    let last = md.map_or(0, |m| m.max_recall_ind());
    let defined: Vec<TpMetric> = TpMetric::ALL.into_iter().filter(|m| !m.undefined_for(c)).collect();
    let ymax = md
        .map(|m| {
            defined
                .iter()
                .flat_map(|&t| m.error(t).get(first..=last).unwrap_or(&[]).iter().copied())
                .filter(|v| v.is_finite())
                .fold(1.0f64, f64::max)
        })
        .unwrap_or(1.0);
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{}: TP errors at {} m", c.name(), cfg.dist_th_tp.py_str()), ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..1.0, 0.0..(ymax * 1.05))?;
    chart.configure_mesh().x_desc("Recall").y_desc("Error").draw()?;
    if let Some(md) = md {
        if last >= first {
            for (k, &m) in defined.iter().enumerate() {
                let color = COLORS[k % COLORS.len()];
                let pts: Vec<(f64, f64)> =
                    (first..=last).map(|i| (md.recall[i], md.error(m)[i])).filter(|p| p.1.is_finite()).collect();
                let label = format!("{}: {:.3}", m.name(), metrics.label_tp(c, m));
                chart
                    .draw_series(LineSeries::new(pts, color.stroke_width(2)))?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
        }
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::boxes::{DetectionBox, EvalBoxes};
    use bevcon_data::boxes::DetectionClass;

    #[test]
    fn plots_are_written_as_png_per_class() {
        let mut gt = EvalBoxes::new();
        let mut pred = EvalBoxes::new();
        let b = DetectionBox::new(DetectionClass::Car, [1.0, 2.0, 0.0], [2.0, 4.0, 1.5], [1.0, 0.0, 0.0, 0.0]);
        gt.add_boxes("s", [b, DetectionBox { translation: [9.0, 9.0, 0.0], ..b }]);
        pred.add_boxes("s", [DetectionBox { detection_score: 0.9, translation: [1.2, 2.0, 0.0], ..b }]);
        let cfg = DetectionConfig::cvpr_2019();
        let (m, mdl) = crate::algo::evaluate(&gt, &pred, &cfg);
        let dir = tempfile::tempdir().unwrap();
        let files = write_plots(dir.path(), &m, &mdl, &cfg).unwrap();
        assert_eq!(files.len(), 20);
        let bytes = std::fs::read(dir.path().join("car_pr.png")).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        assert!(bytes.len() > 2000);
    }
}
