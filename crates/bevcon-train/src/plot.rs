//! Loss-curve PNGs from the JSONL log (plotters, bitmap backend, bundled DejaVu font).
//!
//! `loss.png` ([`plot_log`]) has one panel per group of loss terms ([`loss_panels`]: the total,
//! the detection head's classification and box terms, the auxiliary / perspective head, the
//! instance contrast per layer, the perspective contrast, anything else) and, when the log has
//! validation records, a validation panel; panels sit in two columns from three on
//! ([`panel_layout`]), each in a grey frame. Long series are drawn faint with their running
//! mean on top ([`smooth`]); each panel picks its y axis ([`auto_scale`]): linear, logarithmic
//! where its values span more than [`SPREAD`] times their median magnitude, symmetric-log where
//! they do and some are not positive (the paper-form contrast terms go negative). When a log
//! holds a resumed run (steps going back), the later records replace the earlier ones from the
//! step they restart at.

use crate::error::{Result, TrainError};
use crate::log::read_jsonl;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::ops::Range;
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

/// The colour of the `i`-th series of a panel: the 8 base colours, then golden-ratio hues (so
/// a panel with more than 8 series never repeats a colour).
pub fn series_color(i: usize) -> RGBColor {
    if let Some(c) = COLORS.get(i) {
        return *c;
    }
    let hue = (0.13 + (i - COLORS.len()) as f64 * 0.618_033_988_75).fract();
    let (r, g, b) = HSLColor(hue, 0.75, 0.42).rgb();
    RGBColor(r, g, b)
}

/// The colour of each panel's frame (a 1-pixel rectangle 2 pixels inside its [`PanelRect`]).
pub const FRAME_COLOR: RGBColor = RGBColor(120, 120, 120);

/// Series with at most this many points also get a dot per point (a single validation point
/// would otherwise draw nothing); validation series this short also get their values written.
const MARKER_MAX_POINTS: usize = 24;
const VALUE_LABEL_MAX_POINTS: usize = 6;

/// A panel's values spanning more than this many times their median magnitude get a log (or
/// symmetric-log) axis from [`auto_scale`].
pub const SPREAD: f64 = 10.0;

/// Plot options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlotConfig {
    /// Image width in pixels (all columns). Default `1400`.
    pub width: u32,
    /// Height of one panel in pixels. Default `400`.
    pub panel_height: u32,
    /// Force a logarithmic y axis on every loss panel of [`plot_log`] (symmetric-log where a
    /// value is not positive). Default `false`: each panel picks its own ([`auto_scale`]).
    pub log_scale: bool,
}

impl Default for PlotConfig {
    fn default() -> Self {
        Self { width: 1400, panel_height: 400, log_scale: false }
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

/// The y axis of a panel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum YScale {
    /// [`auto_scale`] decides from the values.
    Auto,
    /// Linear.
    Linear,
    /// Logarithmic (whole decades); needs positive values.
    Log,
    /// Symmetric logarithm, `sign(y) log10(1 + |y| / c)` with `c` a power of ten near the
    /// values' median magnitude: linear about zero, logarithmic beyond, negative values kept.
    SymLog,
}

/// The axis [`YScale::Auto`] picks for a panel's series: linear when the largest magnitude is
/// at most [`SPREAD`] times the median magnitude, else logarithmic when every value is
/// positive and symmetric-log otherwise.
pub fn auto_scale(series: &Series) -> YScale {
    let mut mags: Vec<f64> = series.iter().flat_map(|(_, p)| p.iter().map(|&(_, y)| y.abs())).filter(|v| v.is_finite()).collect();
    if mags.is_empty() {
        return YScale::Linear;
    }
    mags.sort_by(f64::total_cmp);
    let (median, hi) = (mags[mags.len() / 2], mags[mags.len() - 1]);
    if hi == 0.0 || (median > 0.0 && hi <= SPREAD * median) {
        return YScale::Linear;
    }
    let positive = series.iter().all(|(_, p)| p.iter().all(|&(_, y)| y > 0.0));
    if positive {
        YScale::Log
    } else {
        YScale::SymLog
    }
}

/// The running mean drawn over a long series: each point's value is the mean of the points
/// within `len / 50` places on either side (fewer at the ends); a series under 50 points is
/// returned as it is.
pub fn smooth(pts: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let h = pts.len() / 50;
    if h == 0 {
        return pts.to_vec();
    }
    let mut prefix = Vec::with_capacity(pts.len() + 1);
    prefix.push(0.0);
    for p in pts {
        prefix.push(prefix[prefix.len() - 1] + p.1);
    }
    (0..pts.len())
        .map(|i| {
            let (lo, hi) = (i.saturating_sub(h), (i + h + 1).min(pts.len()));
            (pts[i].0, (prefix[hi] - prefix[lo]) / (hi - lo) as f64)
        })
        .collect()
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

/// The symmetric-log y axis ([`YScale::SymLog`]).
#[derive(Clone, Debug)]
struct SymLogRange {
    lo: f64,
    hi: f64,
    /// The linear threshold (a power of ten).
    c: f64,
}

impl SymLogRange {
    fn new(y0: f64, y1: f64, median_mag: f64) -> SymLogRange {
        let c = if median_mag > 0.0 { 10f64.powf(median_mag.log10().floor()) } else { 1.0 };
        let mut r = SymLogRange { lo: y0, hi: y1, c };
        // 5 % padding in the transformed space
        let (a, b) = (r.t(y0), r.t(y1));
        let pad = ((b - a) * 0.05).max(1e-9);
        (r.lo, r.hi) = (r.inv(a - pad), r.inv(b + pad));
        r
    }
    fn t(&self, y: f64) -> f64 {
        y.signum() * (1.0 + y.abs() / self.c).log10()
    }
    fn inv(&self, v: f64) -> f64 {
        v.signum() * (10f64.powf(v.abs()) - 1.0) * self.c
    }
}

impl Ranged for SymLogRange {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        let (a, b) = (self.t(self.lo), self.t(self.hi));
        let f = (self.t(*v) - a) / (b - a);
        limit.0 + ((limit.1 - limit.0) as f64 * f).round() as i32
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        // 0 and +-c * 10^k (bold), with 2x and 5x between them where light lines are allowed
        let mults: &[f64] = if hint.weight().allow_light_points() { &[1.0, 2.0, 5.0] } else { &[1.0] };
        let mut pts = Vec::new();
        if self.lo <= 0.0 && self.hi >= 0.0 {
            pts.push(0.0);
        }
        let mut d = self.c;
        while d <= self.lo.abs().max(self.hi.abs()) {
            for m in mults {
                for v in [d * m, -d * m] {
                    if v >= self.lo && v <= self.hi {
                        pts.push(v);
                    }
                }
            }
            d *= 10.0;
        }
        pts.sort_by(f64::total_cmp);
        let max = hint.max_num_points().max(1);
        if pts.len() > max {
            let step = pts.len().div_ceil(max);
            pts = pts.into_iter().step_by(step).collect();
        }
        pts
    }

    fn range(&self) -> Range<f64> {
        self.lo..self.hi
    }
}

/// One series as drawn: its raw points, the line over them (smoothed or raw) and the legend.
struct Drawn {
    raw: Vec<(f64, f64)>,
    line: Vec<(f64, f64)>,
    smoothed: bool,
    label: String,
    color: RGBColor,
}

fn drawn_series(series: &Series, smooth_lines: bool) -> Vec<Drawn> {
    series
        .iter()
        .enumerate()
        .map(|(i, (name, pts))| {
            let raw: Vec<(f64, f64)> = pts.clone();
            let line = if smooth_lines { smooth(&raw) } else { raw.clone() };
            let smoothed = smooth_lines && raw.len() >= 50;
            let label = match line.last() {
                Some(&(_, y)) => format!("{name} {}", short_number(y)),
                None => name.clone(),
            };
            Drawn { raw, line, smoothed, label, color: series_color(i) }
        })
        .collect()
}

macro_rules! draw_lines {
    ($chart:expr, $drawn:expr, $value_labels:expr) => {{
        for d in $drawn.iter().filter(|d| d.smoothed) {
            $chart.draw_series(LineSeries::new(d.raw.clone(), d.color.mix(0.25).stroke_width(1)))?;
        }
        for d in $drawn.iter() {
            let color = d.color;
            if d.raw.len() <= MARKER_MAX_POINTS {
                $chart.draw_series(d.raw.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
            }
            if $value_labels && d.raw.len() <= VALUE_LABEL_MAX_POINTS {
                let style = ("sans-serif", 14).into_font().color(&color);
                $chart.draw_series(d.raw.iter().map(|&(x, y)| EmptyElement::at((x, y)) + Text::new(short_number(y), (5, -18), style.clone())))?;
            }
            $chart
                .draw_series(LineSeries::new(d.line.clone(), color.stroke_width(2)))?
                .label(d.label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
        $chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 13))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }};
}

/// Draws one panel into `area`; `force_log` turns a linear or automatic axis into a
/// logarithmic one (symmetric-log where a value is not positive).
fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, plotters::coord::Shift>, panel: &Panel, force_log: bool) -> Result<(), DynErr>
where
    DB::ErrorType: 'static,
{
    let series = &panel.series;
    let has_points = series.iter().any(|(_, p)| !p.is_empty());
    let Some((x0, x1, y0, y1)) = bounds(series, false).filter(|_| has_points) else {
        area.titled(&format!("{}: no data", panel.title), ("sans-serif", 20))?;
        return Ok(());
    };
    let positive = series.iter().all(|(_, p)| p.iter().all(|&(_, y)| y > 0.0));
    let scale = match (panel.scale, force_log) {
        (YScale::Auto, false) => auto_scale(series),
        (YScale::Auto | YScale::Linear, true) | (YScale::Log, _) => {
            if positive {
                YScale::Log
            } else {
                YScale::SymLog
            }
        }
        (s, _) => s,
    };
    let mut builder = ChartBuilder::on(area);
    builder.caption(&panel.title, ("sans-serif", 20)).margin(14).x_label_area_size(36).y_label_area_size(64);
    let xfmt = |x: &f64| format!("{x:.0}");
    let yfmt = |y: &f64| short_number(*y);
    let drawn = drawn_series(series, panel.smooth);
    match scale {
        YScale::Log => {
            // Whole decades, so that the axis always has labelled ticks.
            let (y0, y1) = (10f64.powf(y0.log10().floor()), 10f64.powf(y1.log10().ceil()));
            let (y0, y1) = (y0 * 0.9, if y1 > y0 { y1 } else { y0 * 10.0 } * 1.1);
            let mut chart = builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale())?;
            chart.configure_mesh().x_desc("step").y_desc("log").x_max_light_lines(1).x_label_formatter(&xfmt).y_labels(6).y_label_formatter(&yfmt).draw()?;
            draw_lines!(chart, drawn, panel.from_zero);
        }
        YScale::SymLog => {
            let mut mags: Vec<f64> = series.iter().flat_map(|(_, p)| p.iter().map(|&(_, y)| y.abs())).collect();
            mags.sort_by(f64::total_cmp);
            let range = SymLogRange::new(y0, y1, mags[mags.len() / 2]);
            let mut chart = builder.build_cartesian_2d::<RangedCoordf64, SymLogRange>((x0..x1).into(), range)?;
            chart.configure_mesh().x_desc("step").y_desc("symlog").x_max_light_lines(1).x_label_formatter(&xfmt).y_labels(12).y_label_formatter(&yfmt).draw()?;
            draw_lines!(chart, drawn, panel.from_zero);
        }
        YScale::Linear | YScale::Auto => {
            let (y0, y1) = if panel.from_zero { (y0.min(0.0), y1.max(0.0)) } else { (y0, y1) };
            let pad = (y1 - y0) * 0.08;
            let lo = if panel.from_zero && y0 >= 0.0 { 0.0 } else { y0 - pad };
            let mut chart = builder.build_cartesian_2d::<RangedCoordf64, RangedCoordf64>((x0..x1).into(), (lo..(y1 + pad * 2.0)).into())?;
            chart.configure_mesh().x_desc("step").y_desc("value").max_light_lines(1).x_label_formatter(&xfmt).y_label_formatter(&yfmt).draw()?;
            draw_lines!(chart, drawn, panel.from_zero);
        }
    }
    Ok(())
}

/// The loss groups of [`loss_panels`], in panel order: a title and whether a term belongs
/// (the first matching group takes it).
pub const LOSS_GROUPS: [(&str, fn(&str) -> bool); 7] = [
    ("total loss", |n| n == "total"),
    ("detection: classification (center.hm*, d*.cls)", |n| is_detection(n) && (n.contains("hm") || n.contains("cls"))),
    ("detection: boxes (center.bbox*, d*.bbox)", |n| is_detection(n) && n.contains("bbox")),
    ("auxiliary / perspective head (aux.*)", |n| n.starts_with("aux.") || n.starts_with("persp.")),
    ("instance contrast per layer (ins.l*)", |n| n.starts_with("ins.")),
    ("perspective contrast (pers.p*)", |n| n.starts_with("pers.")),
    ("other terms", |_| true),
];

/// A detection-head term: `center.*` (the dense head), `d<layer>.*` (a DETR decoder layer),
/// or a bare `cls` / `bbox`.
fn is_detection(n: &str) -> bool {
    let decoder_layer = n.strip_prefix('d').and_then(|r| r.split_once('.')).is_some_and(|(l, _)| !l.is_empty() && l.bytes().all(|b| b.is_ascii_digit()));
    n.starts_with("center.") || decoder_layer || n == "cls" || n == "bbox"
}

/// The panels of `loss.png`: one per non-empty [`LOSS_GROUPS`] entry (terms in log order,
/// smoothed, automatic axis), then `validation` (linear from zero, values written where there
/// are few points) when `metrics` is non-empty.
pub fn loss_panels(losses: &Series, metrics: &Series) -> Vec<Panel> {
    let mut panels = Vec::new();
    let mut taken = vec![false; losses.len()];
    for (title, belongs) in LOSS_GROUPS {
        let mut series = Series::new();
        for (k, (name, pts)) in losses.iter().enumerate() {
            if !taken[k] && belongs(name) {
                taken[k] = true;
                series.push((name.clone(), pts.clone()));
            }
        }
        if !series.is_empty() {
            panels.push(Panel::losses(title, series));
        }
    }
    if panels.is_empty() {
        panels.push(Panel::losses("training losses", Series::new()));
    }
    if !metrics.is_empty() {
        panels.push(Panel::metrics("validation", metrics.clone()));
    }
    panels
}

/// Draws the loss curves (and the validation metrics, if any) of the JSONL log `log` into the
/// PNG `out` ([`loss_panels`] in [`panel_columns`] columns).
pub fn plot_log(log: &Path, out: &Path, cfg: &PlotConfig) -> Result<()> {
    let records = read_jsonl(log)?;
    let (losses, metrics) = series_from_records(&records);
    plot_series(&losses, &metrics, out, cfg)
}

/// Draws given loss and metric series into the PNG `out` as [`plot_log`] does.
pub fn plot_series(losses: &Series, metrics: &Series, out: &Path, cfg: &PlotConfig) -> Result<()> {
    let panels = loss_panels(losses, metrics);
    let forced: Vec<bool> = panels.iter().map(|p| cfg.log_scale && !p.from_zero).collect();
    draw_panels(&panels, &forced, panel_columns(panels.len()), out, cfg)
}

/// One panel of [`plot_panels`]: a titled chart of named series against the step.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    /// The chart's caption.
    pub title: String,
    /// One line per series.
    pub series: Series,
    /// The y axis.
    pub scale: YScale,
    /// Draw series of 50 points or more faint, with their running mean ([`smooth`]) on top.
    pub smooth: bool,
    /// The y axis starts at zero (or below, for negative values); series of a few points get
    /// their values written (validation metrics).
    pub from_zero: bool,
}

impl Panel {
    /// A panel of loss terms: automatic axis, smoothed.
    pub fn losses(title: impl Into<String>, series: Series) -> Panel {
        Panel { title: title.into(), series, scale: YScale::Auto, smooth: true, from_zero: false }
    }

    /// A panel of validation metrics: linear from zero, not smoothed, values written where
    /// there are few points.
    pub fn metrics(title: impl Into<String>, series: Series) -> Panel {
        Panel { title: title.into(), series, scale: YScale::Linear, smooth: false, from_zero: true }
    }
}

/// A panel's place on the canvas, pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PanelRect {
    /// Left.
    pub x: u32,
    /// Top.
    pub y: u32,
    /// Width.
    pub w: u32,
    /// Height.
    pub h: u32,
}

/// The columns of `loss.png`: one for up to two panels, two beyond.
pub fn panel_columns(n: usize) -> usize {
    if n <= 2 {
        1
    } else {
        2
    }
}

/// The canvas size and the rectangles of `n` panels (at least one) in `columns` columns, row
/// by row: each `cfg.width / columns` wide and `cfg.panel_height` high.
pub fn panel_layout(n: usize, columns: usize, cfg: &PlotConfig) -> ((u32, u32), Vec<PanelRect>) {
    let n = n.max(1);
    let columns = columns.clamp(1, n);
    let rows = n.div_ceil(columns);
    let w = cfg.width / columns as u32;
    let rects = (0..n).map(|i| PanelRect { x: (i % columns) as u32 * w, y: (i / columns) as u32 * cfg.panel_height, w, h: cfg.panel_height }).collect();
    ((cfg.width, cfg.panel_height * rows as u32), rects)
}

/// Draws panels stacked in one column into the PNG `out` (`cfg.width` x `cfg.panel_height`
/// each; `cfg.log_scale` is not used, each panel says its own). At least one panel is drawn:
/// none gives one empty panel.
pub fn plot_panels(panels: &[Panel], out: &Path, cfg: &PlotConfig) -> Result<()> {
    draw_panels(panels, &vec![false; panels.len()], 1, out, cfg)
}

fn draw_panels(panels: &[Panel], force_log: &[bool], columns: usize, out: &Path, cfg: &PlotConfig) -> Result<()> {
    register_font();
    let err = |e: DynErr| TrainError::Plot { path: out.to_path_buf(), message: e.to_string() };
    let empty = [Panel::losses("training losses", Series::new())];
    let panels = if panels.is_empty() { &empty[..] } else { panels };
    let ((w, h), rects) = panel_layout(panels.len(), columns, cfg);
    let draw = || -> Result<(), DynErr> {
        let root = BitMapBackend::new(out, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        for (k, (r, p)) in rects.iter().zip(panels).enumerate() {
            let area = root.clone().shrink((r.x, r.y), (r.w, r.h));
            draw_panel(&area, p, force_log.get(k).copied().unwrap_or(false))?;
        }
        for r in &rects {
            let (x0, y0) = (r.x as i32 + 2, r.y as i32 + 2);
            let (x1, y1) = ((r.x + r.w) as i32 - 3, (r.y + r.h) as i32 - 3);
            root.draw(&Rectangle::new([(x0, y0), (x1, y1)], FRAME_COLOR.stroke_width(1)))?;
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
                draw_panel(&root, &Panel::metrics("validation", series.clone()), false).unwrap();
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
