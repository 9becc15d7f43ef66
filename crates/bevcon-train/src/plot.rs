//! Loss-curve PNGs from the JSONL log (plotters, bitmap backend, bundled DejaVu font).
//!
//! One line per loss term (`total` included) against the step; when the log has validation
//! records a second panel below plots every validation metric. The y axis can be logarithmic
//! (non-positive values are then left out). When a log holds a resumed run (steps going back),
//! the later records replace the earlier ones from the step they restart at.

use crate::error::{Result, TrainError};
use crate::log::read_jsonl;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::Path;
use std::sync::Once;

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        // A bundled font cannot fail to parse; if it did, text would be missing, not wrong.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    });
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// The colour of the `i`-th series: the 8 base colours, then golden-ratio hues (so a panel with
/// more than 8 series never repeats a colour).
fn series_color(i: usize) -> RGBColor {
    if let Some(c) = COLORS.get(i) {
        return *c;
    }
    let hue = (0.13 + (i - COLORS.len()) as f64 * 0.618_033_988_75).fract();
    let (r, g, b) = HSLColor(hue, 0.75, 0.42).rgb();
    RGBColor(r, g, b)
}

/// Series with at most this many points also get a dot per point (a single validation point
/// would otherwise draw nothing).
const MARKER_MAX_POINTS: usize = 24;

/// Plot options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlotConfig {
    /// Image width in pixels. Default `1000`.
    pub width: u32,
    /// Height of one panel in pixels. Default `500`.
    pub panel_height: u32,
    /// Logarithmic y axis for the loss panel. Default `false`.
    pub log_scale: bool,
}

impl Default for PlotConfig {
    fn default() -> Self {
        Self { width: 1000, panel_height: 500, log_scale: false }
    }
}

/// Named series of (step, value) points.
pub type Series = Vec<(String, Vec<(f64, f64)>)>;

fn push_point(series: &mut Series, name: &str, x: f64, y: f64) {
    if !y.is_finite() {
        return;
    }
    match series.iter_mut().find(|(n, _)| n == name) {
        Some((_, pts)) => {
            // A resumed run appends records from its resume point on: they replace the
            // interrupted run's records from that step on.
            if pts.last().is_some_and(|&(lx, _)| x <= lx) {
                pts.retain(|&(px, _)| px < x);
            }
            pts.push((x, y))
        }
        None => series.push((name.to_string(), vec![(x, y)])),
    }
}

/// The loss series (`loss` of `train` records) and the metric series (`metrics` of `val`
/// records) of a parsed log.
pub fn series_from_records(records: &[Value]) -> (Series, Series) {
    let (mut losses, mut metrics) = (Series::new(), Series::new());
    for r in records {
        let Some(step) = r.get("step").and_then(Value::as_f64) else { continue };
        let (key, out) = match r.get("kind").and_then(Value::as_str) {
            Some("train") => ("loss", &mut losses),
            Some("val") => ("metrics", &mut metrics),
            _ => continue,
        };
        if let Some(m) = r.get(key).and_then(Value::as_object) {
            for (k, v) in m {
                if let Some(y) = v.as_f64() {
                    push_point(out, k, step, y);
                }
            }
        }
    }
    (losses, metrics)
}

fn bounds(series: &Series, positive_only: bool) -> Option<(f64, f64, f64, f64)> {
    let pts = series.iter().flat_map(|(_, p)| p.iter()).filter(|(_, y)| !positive_only || *y > 0.0);
    let mut b: Option<(f64, f64, f64, f64)> = None;
    for &(x, y) in pts {
        b = Some(match b {
            None => (x, x, y, y),
            Some((x0, x1, y0, y1)) => (x0.min(x), x1.max(x), y0.min(y), y1.max(y)),
        });
    }
    b.map(|(x0, x1, y0, y1)| {
        // Steps are whole numbers labelled as such: a range under MIN_X_SPAN steps (one
        // validation point, a 4-step run) is widened about its centre, so the ticks stay
        // distinct integers and a lone point sits mid-panel instead of on the edge.
        let (x0, x1) = if x1 - x0 < MIN_X_SPAN {
            let c = (x0 + x1) / 2.0;
            (c - MIN_X_SPAN / 2.0, c + MIN_X_SPAN / 2.0)
        } else {
            (x0, x1)
        };
        let y1 = if y1 > y0 { y1 } else { y0 + y0.abs().max(1.0) * 0.1 };
        (x0, x1, y0, y1)
    })
}

/// The narrowest step range a panel shows.
const MIN_X_SPAN: f64 = 10.0;

type DynErr = Box<dyn std::error::Error>;

/// A compact axis label: up to 4 decimals without trailing zeros, or scientific notation for
/// very small or large magnitudes.
fn short_number(y: f64) -> String {
    let a = y.abs();
    if a != 0.0 && !(1e-3..1e4).contains(&a) {
        return format!("{y:.1e}");
    }
    let s = format!("{y:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

macro_rules! draw_lines {
    ($chart:expr, $series:expr, $filter:expr) => {{
        for (i, (name, pts)) in $series.iter().enumerate() {
            let color = series_color(i);
            let pts: Vec<(f64, f64)> = pts.iter().copied().filter($filter).collect();
            if pts.len() <= MARKER_MAX_POINTS {
                $chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
            }
            $chart
                .draw_series(LineSeries::new(pts, color.stroke_width(2)))?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
        $chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    }};
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, plotters::coord::Shift>, title: &str, series: &Series, log_scale: bool) -> Result<(), DynErr>
where
    DB::ErrorType: 'static,
{
    let Some((x0, x1, y0, y1)) = bounds(series, log_scale) else {
        area.titled(&format!("{title}: no data"), ("sans-serif", 20))?;
        return Ok(());
    };
    let mut builder = ChartBuilder::on(area);
    builder.caption(title, ("sans-serif", 22)).margin(12).x_label_area_size(40).y_label_area_size(70);
    let xfmt = |x: &f64| format!("{x:.0}");
    if log_scale {
        // Whole decades, so that the axis always has labelled ticks.
        let (y0, y1) = (10f64.powf(y0.log10().floor()), 10f64.powf(y1.log10().ceil()));
        let (y0, y1) = (y0 * 0.9, if y1 > y0 { y1 } else { y0 * 10.0 } * 1.1);
        let mut chart = builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale())?;
        chart.configure_mesh().x_desc("step").y_desc("value (log)").x_label_formatter(&xfmt).y_labels(6).y_label_formatter(&|y: &f64| short_number(*y)).draw()?;
        draw_lines!(chart, series, |&(_, y): &(f64, f64)| y > 0.0);
    } else {
        let pad = (y1 - y0) * 0.05;
        let mut chart = builder.build_cartesian_2d::<RangedCoordf64, RangedCoordf64>((x0..x1).into(), ((y0 - pad)..(y1 + pad)).into())?;
        chart.configure_mesh().x_desc("step").y_desc("value").x_label_formatter(&xfmt).draw()?;
        draw_lines!(chart, series, |_: &(f64, f64)| true);
    }
    Ok(())
}

/// Draws the loss curves (and the validation metrics, if any) of the JSONL log `log` into the
/// PNG `out`.
pub fn plot_log(log: &Path, out: &Path, cfg: &PlotConfig) -> Result<()> {
    let records = read_jsonl(log)?;
    let (losses, metrics) = series_from_records(&records);
    plot_series(&losses, &metrics, out, cfg)
}

/// Draws given loss and metric series into the PNG `out` (the metric panel only when
/// `metrics` is non-empty).
pub fn plot_series(losses: &Series, metrics: &Series, out: &Path, cfg: &PlotConfig) -> Result<()> {
    let mut panels = vec![Panel { title: "training losses".into(), series: losses.clone(), log_scale: cfg.log_scale }];
    if !metrics.is_empty() {
        panels.push(Panel { title: "validation".into(), series: metrics.clone(), log_scale: false });
    }
    plot_panels(&panels, out, cfg)
}

/// One panel of [`plot_panels`]: a titled chart of named series against the step.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    /// The chart's caption.
    pub title: String,
    /// One line per series.
    pub series: Series,
    /// Logarithmic y axis (non-positive values left out).
    pub log_scale: bool,
}

/// Draws panels stacked vertically into the PNG `out` (`cfg.width` x `cfg.panel_height` each;
/// `cfg.log_scale` is not used, each panel says its own). At least one panel is drawn: none
/// gives one empty panel.
pub fn plot_panels(panels: &[Panel], out: &Path, cfg: &PlotConfig) -> Result<()> {
    register_font();
    let err = |e: DynErr| TrainError::Plot { path: out.to_path_buf(), message: e.to_string() };
    let n = panels.len().max(1);
    let draw = || -> Result<(), DynErr> {
        let root = BitMapBackend::new(out, (cfg.width, cfg.panel_height * n as u32)).into_drawing_area();
        root.fill(&WHITE)?;
        let areas = root.split_evenly((n, 1));
        for (area, p) in areas.iter().zip(panels) {
            draw_panel(area, &p.title, &p.series, p.log_scale)?;
        }
        if panels.is_empty() {
            draw_panel(&areas[0], "training losses", &Series::new(), false)?;
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn series_colours_do_not_repeat_beyond_the_base_palette() {
        let cs: Vec<RGBColor> = (0..24).map(series_color).collect();
        assert_eq!(cs[0], COLORS[0]);
        assert_eq!(cs[7], COLORS[7]);
        for i in 0..cs.len() {
            for j in 0..i {
                assert_ne!(cs[i], cs[j], "series {i} and {j}");
            }
        }
    }

    /// Regression: a validation panel with one point (the final evaluation only) was empty.
    #[test]
    fn a_single_point_series_is_drawn_as_a_dot() {
        register_font();
        let (w, h) = (300u32, 200u32);
        // pixels of the first series colour in the lower half (the legend is upper right; a
        // single point sits at the bottom of its own y bounds, mid-panel in x)
        let count = |series: &Series| {
            let mut buf = vec![255u8; (w * h * 3) as usize];
            {
                let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
                draw_panel(&root, "validation", series, false).unwrap();
                root.present().unwrap();
            }
            let c = COLORS[0];
            buf.chunks(3).enumerate().filter(|(k, p)| (*k as u32 / w) >= h / 2 && p[0] == c.0 && p[1] == c.1 && p[2] == c.2).count()
        };
        let one: Series = vec![("nds".to_string(), vec![(1152.0, 0.05)])];
        assert!(count(&one) >= 20, "{} pixels", count(&one));
        let two: Series = vec![("nds".to_string(), vec![(0.0, 0.0), (1152.0, 0.05)])];
        assert!(count(&two) > count(&one), "a line and two dots");
    }

    #[test]
    fn a_narrow_step_range_is_widened_about_its_centre() {
        // one validation point at step 1536: centred in a 10-step range, not on the left edge
        let one: Series = vec![("nds".into(), vec![(1536.0, 0.1)])];
        let (x0, x1, y0, y1) = bounds(&one, false).unwrap();
        assert_eq!((x0, x1), (1531.0, 1541.0));
        assert!(y1 > y0 && y0 == 0.1);
        // a 4-step run: 1..4 becomes -2.5..7.5; a long run keeps its own range
        let short: Series = vec![("total".into(), vec![(1.0, 2.0), (4.0, 1.0)])];
        assert_eq!(bounds(&short, false).map(|b| (b.0, b.1)), Some((-2.5, 7.5)));
        let long: Series = vec![("total".into(), vec![(1.0, 2.0), (400.0, 1.0)])];
        assert_eq!(bounds(&long, false).map(|b| (b.0, b.1)), Some((1.0, 400.0)));
    }

    #[test]
    fn axis_labels_are_short() {
        assert_eq!(short_number(0.30000000000000004), "0.3");
        assert_eq!(short_number(2.0), "2");
        assert_eq!(short_number(0.0), "0");
        assert_eq!(short_number(1.5e-5), "1.5e-5");
        assert_eq!(short_number(12345.0), "1.2e4");
    }

    #[test]
    fn non_finite_points_are_left_out_of_series() {
        let recs: Vec<Value> = vec![
            serde_json::json!({"kind": "train", "step": 1, "loss": {"total": 1.0}}),
            serde_json::json!({"kind": "train", "step": 2, "loss": {"total": null}}),
            serde_json::json!({"kind": "other", "step": 3}),
        ];
        let (l, m) = series_from_records(&recs);
        assert_eq!(l, vec![("total".to_string(), vec![(1.0, 1.0)])]);
        assert!(m.is_empty());
    }

    #[test]
    fn records_of_a_resumed_run_replace_the_interrupted_tail() {
        let recs: Vec<Value> = [(1, 1.0), (2, 2.0), (3, 3.0), (2, 20.0), (3, 30.0), (4, 40.0)]
            .iter()
            .map(|(s, v)| serde_json::json!({"kind": "train", "step": s, "loss": {"total": v}}))
            .collect();
        let (l, _) = series_from_records(&recs);
        assert_eq!(l[0].1, vec![(1.0, 1.0), (2.0, 20.0), (3.0, 30.0), (4.0, 40.0)]);
    }
}
