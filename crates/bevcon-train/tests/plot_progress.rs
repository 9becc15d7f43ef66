//! Loss-curve PNGs and progress reporting.

mod common;

use bevcon_train::plot::{auto_scale, loss_panels, panel_columns, panel_layout, series_color, series_from_records, smooth, PlotConfig, Series, YScale, FRAME_COLOR};
use bevcon_train::{plot_log, read_jsonl, IndicatifProgress, Panel, Progress, TrainConfig, TrainRecord, Trainer};
use plotters::style::RGBColor;
use common::*;
use std::fs;

fn png_size(path: &std::path::Path) -> (u32, u32) {
    let b = fs::read(path).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n");
    (u32::from_be_bytes(b[16..20].try_into().unwrap()), u32::from_be_bytes(b[20..24].try_into().unwrap()))
}

fn train_log(dir: &std::path::Path) -> std::path::PathBuf {
    let log = dir.join("train.jsonl");
    let vars = mlp_vars(1);
    let cfg = TrainConfig { epochs: 2, ..TrainConfig::default() };
    let mut t = Trainer::new(cfg, vars.clone(), MlpTask::new(vars, 2), SynthData::new(3)).unwrap().with_log_file(&log).unwrap();
    t.run(&mut bevcon_train::NoProgress).unwrap();
    log
}

#[test]
fn loss_plot_png_has_a_panel_per_loss_group_and_a_validation_panel() {
    let dir = tempfile::tempdir().unwrap();
    let log = train_log(dir.path());
    let (losses, metrics) = series_from_records(&read_jsonl(&log).unwrap());
    let names: Vec<&str> = losses.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["total", "mse", "l2"]);
    assert_eq!(losses[0].1.len(), 16);
    assert_eq!(metrics.iter().map(|(n, p)| (n.as_str(), p.len())).collect::<Vec<_>>(), [("w2_norm_sq", 2), ("step", 2)]);
    let titles: Vec<String> = loss_panels(&losses, &metrics).into_iter().map(|p| p.title).collect();
    assert_eq!(titles, ["total loss", "other terms", "validation"]);
    let out = dir.path().join("loss.png");
    plot_log(&log, &out, &PlotConfig::default()).unwrap();
    assert_eq!(png_size(&out), (1400, 800), "three panels in two columns of 400-px rows");
    let out = dir.path().join("loss_log.png");
    plot_log(&log, &out, &PlotConfig { log_scale: true, width: 640, panel_height: 300 }).unwrap();
    assert_eq!(png_size(&out), (640, 600));
    if let Ok(d) = std::env::var("BEVCON_TRAIN_PLOT_DIR") {
        fs::copy(&out, std::path::Path::new(&d).join("loss_log.png")).unwrap();
        fs::copy(dir.path().join("loss.png"), std::path::Path::new(&d).join("loss.png")).unwrap();
    }
}

#[test]
fn loss_plot_draws_text_with_the_bundled_font_and_lines_in_colour() {
    let dir = tempfile::tempdir().unwrap();
    let log = train_log(dir.path());
    let out = dir.path().join("loss.png");
    plot_log(&log, &out, &PlotConfig { width: 400, panel_height: 300, log_scale: false }).unwrap();
    // Decode nothing: a plot with lines and text is far larger than a blank white PNG.
    let blank = dir.path().join("blank.png");
    bevcon_train::plot::plot_series(&vec![], &vec![], &blank, &PlotConfig { width: 400, panel_height: 300, log_scale: false }).unwrap();
    assert!(fs::metadata(&out).unwrap().len() > 2 * fs::metadata(&blank).unwrap().len());
}

#[test]
fn plot_panels_stacks_one_panel_per_entry() {
    let dir = tempfile::tempdir().unwrap();
    let line = |name: &str, k: f64| (name.to_string(), (1..=10).map(|i| (i as f64, k / i as f64)).collect::<Vec<_>>());
    let panels = [
        Panel::losses("a", vec![line("x", 1.0), line("y", 2.0)]),
        Panel { scale: YScale::Log, ..Panel::losses("b", vec![line("z", 3.0)]) },
        Panel::metrics("c", vec![]),
    ];
    let out = dir.path().join("panels.png");
    bevcon_train::plot_panels(&panels, &out, &PlotConfig { width: 500, panel_height: 200, log_scale: false }).unwrap();
    assert_eq!(png_size(&out), (500, 600));
    let none = dir.path().join("none.png");
    bevcon_train::plot_panels(&[], &none, &PlotConfig { width: 500, panel_height: 200, log_scale: false }).unwrap();
    assert_eq!(png_size(&none), (500, 200));
}

/// The term names of real logs (BEVFormer with the centre head, the perspective head and
/// BEVCon; BEVDet's six task groups; the DETR head) go to their panels.
#[test]
fn loss_terms_are_grouped_by_head_and_contrast() {
    let names = [
        "total", "center.hm", "center.bbox", "aux.persp.hm", "aux.persp.depth", "ins.l0", "ins.l1", "ins.l2", "pers.p0",
        "center.hm.t0", "center.bbox.t5", "d0.cls", "d0.bbox", "d11.cls", "aux.hm", "depth", "dn.cls",
    ];
    let losses: Series = names.iter().map(|n| (n.to_string(), vec![(1.0, 1.0)])).collect();
    let metrics: Series = vec![("nds".into(), vec![(1.0, 0.1)])];
    let groups: Vec<(String, Vec<String>)> =
        loss_panels(&losses, &metrics).into_iter().map(|p| (p.title, p.series.into_iter().map(|(n, _)| n).collect())).collect();
    let expect = |t: &str, ns: &[&str]| (t.to_string(), ns.iter().map(|n| n.to_string()).collect::<Vec<_>>());
    assert_eq!(
        groups,
        vec![
            expect("total loss", &["total"]),
            expect("detection: classification (center.hm*, d*.cls)", &["center.hm", "center.hm.t0", "d0.cls", "d11.cls"]),
            expect("detection: boxes (center.bbox*, d*.bbox)", &["center.bbox", "center.bbox.t5", "d0.bbox"]),
            expect("auxiliary / perspective head (aux.*)", &["aux.persp.hm", "aux.persp.depth", "aux.hm"]),
            expect("instance contrast per layer (ins.l*)", &["ins.l0", "ins.l1", "ins.l2"]),
            expect("perspective contrast (pers.p*)", &["pers.p0"]),
            expect("other terms", &["depth", "dn.cls"]),
            expect("validation", &["nds"]),
        ]
    );
}

#[test]
fn the_axis_is_log_where_terms_span_decades_symlog_where_they_also_go_negative_else_linear() {
    let s = |v: &[f64]| -> Series { vec![("t".into(), v.iter().enumerate().map(|(i, &y)| (i as f64, y)).collect())] };
    assert_eq!(auto_scale(&s(&[140.0, 20.0, 5.0, 4.0, 3.0])), YScale::Log);
    assert_eq!(auto_scale(&s(&[140.0, 20.0, 5.0, 0.5, -3.0])), YScale::SymLog);
    assert_eq!(auto_scale(&s(&[9.0, 4.0, 1.0, -2.0, -8.0])), YScale::Linear, "negative but within a decade of the median");
    assert_eq!(auto_scale(&s(&[2.3, 1.0, 0.9, 0.8])), YScale::Linear);
    assert_eq!(auto_scale(&s(&[0.0, 0.0, 0.0, 1.5])), YScale::SymLog, "mostly zeros with a spike");
    assert_eq!(auto_scale(&s(&[])), YScale::Linear);
}

#[test]
fn smoothing_keeps_short_series_and_averages_long_ones() {
    let short: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, i as f64)).collect();
    assert_eq!(smooth(&short), short);
    let long: Vec<(f64, f64)> = (0..100).map(|i| (i as f64, if i % 2 == 0 { 1.0 } else { 3.0 })).collect();
    let s = smooth(&long);
    assert_eq!(s.len(), 100);
    // half-width 2: five points, three of one value and two of the other
    assert!((s[50].1 - 1.8).abs() < 1e-12 && (s[51].1 - 2.2).abs() < 1e-12, "{:?} {:?}", s[50], s[51]);
    assert_eq!(s[0], (0.0, (1.0 + 3.0 + 1.0) / 3.0), "fewer points at the ends");
    assert!(long.iter().zip(&s).all(|(a, b)| a.0 == b.0));
}

/// A log shaped like a BEVCon run: the total starts near 140 and goes negative, heads' terms
/// decay from spikes, the paper-form contrast terms go negative; one validation point.
fn bevcon_like_log(path: &std::path::Path, val_points: usize) {
    let mut text = String::new();
    let n = 300;
    for t in 1..=n {
        let x = t as f64;
        let noise = |k: f64, a: f64| a * (x * k).sin();
        let loss = serde_json::json!({
            "total": 140.0 * (-x / 10.0).exp() + 5.0 - 0.04 * x + noise(1.7, 0.8),
            "center.hm": 23.0 * (-x / 8.0).exp() + 1.5 + noise(2.3, 0.2),
            "center.bbox": 1.5 * (-x / 50.0).exp() + 0.8 + noise(3.1, 0.05),
            "aux.persp.hm": 94.0 * (-x / 6.0).exp() + 2.0 + noise(1.3, 0.3),
            "aux.persp.depth": 1.7 * (-x / 20.0).exp() + 0.4 + noise(2.9, 0.03),
            "ins.l0": 9.0 - 0.04 * x + noise(1.1, 1.0),
            "ins.l1": 5.0 - 0.02 * x + noise(1.9, 0.5),
            "ins.l2": 2.8 - 0.01 * x + noise(2.7, 0.3),
            "pers.p0": 3.0 - 0.006 * x + noise(0.7, 0.4),
        });
        text.push_str(&serde_json::json!({"kind": "train", "step": t, "loss": loss}).to_string());
        text.push('\n');
    }
    for k in 0..val_points {
        let step = n - (val_points - 1 - k) * 10;
        let r = serde_json::json!({"kind": "val", "step": step, "metrics": {"nds": 0.05 + 0.0004 * step as f64, "map": 0.01 + 0.0001 * step as f64}});
        text.push_str(&r.to_string());
        text.push('\n');
    }
    fs::write(path, text).unwrap();
}

/// Horizontal runs of the frame colour at least `min_len` long, as (y, x0, x1).
fn frame_runs(img: &image::RgbImage, min_len: u32) -> Vec<(u32, u32, u32)> {
    let f = FRAME_COLOR;
    let mut runs = Vec::new();
    for y in 0..img.height() {
        let mut start = None;
        for x in 0..=img.width() {
            let on = x < img.width() && img.get_pixel(x, y).0 == [f.0, f.1, f.2];
            match (on, start) {
                (true, None) => start = Some(x),
                (false, Some(s)) => {
                    if x - s >= min_len {
                        runs.push((y, s, x - 1));
                    }
                    start = None;
                }
                _ => {}
            }
        }
    }
    runs
}

#[test]
fn loss_png_has_one_framed_panel_per_group_where_the_layout_says_and_no_term_is_flattened() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("train.jsonl");
    bevcon_like_log(&log, 1);
    let out = dir.path().join("loss.png");
    let cfg = PlotConfig::default();
    plot_log(&log, &out, &cfg).unwrap();
    if let Ok(d) = std::env::var("BEVCON_TRAIN_PLOT_DIR") {
        fs::copy(&out, std::path::Path::new(&d).join("loss_groups.png")).unwrap();
    }
    let (losses, metrics) = series_from_records(&read_jsonl(&log).unwrap());
    let panels = loss_panels(&losses, &metrics);
    assert_eq!(panels.len(), 7, "total, two detection panels, aux, ins, pers, validation");
    let scales: Vec<YScale> = panels.iter().map(|p| auto_scale(&p.series)).collect();
    assert_eq!(scales[0], YScale::SymLog, "the total spans decades and goes negative");
    assert_eq!(scales[1], YScale::Log, "the heatmap term's spike");
    assert_eq!(scales[2], YScale::Linear);
    assert_eq!(scales[4], YScale::Linear, "the contrast terms go negative within a decade");
    let ((w, h), rects) = panel_layout(panels.len(), panel_columns(panels.len()), &cfg);
    assert_eq!((w, h), (1400, 1600));
    let img = image::open(&out).unwrap().to_rgb8();
    assert_eq!((img.width(), img.height()), (w, h));
    // the PNG's frames: a top and a bottom edge per panel, where the layout puts them
    let runs = frame_runs(&img, 600);
    assert_eq!(runs.len(), 2 * panels.len(), "{runs:?}");
    for r in &rects {
        for y in [r.y + 2, r.y + r.h - 3] {
            assert!(runs.contains(&(y, r.x + 2, r.x + r.w - 3)), "frame edge of {r:?} at y {y}: {runs:?}");
        }
    }
    // every loss panel's first series spans a good part of its panel's height (one panel with
    // the total starting at 140 squeezed every other term into a band of a few pixels)
    let c0 = series_color(0);
    for (p, r) in panels.iter().zip(&rects).take(6) {
        // left of the legend (upper right)
        let rows: Vec<u32> = (r.y..r.y + r.h).filter(|&y| (r.x..r.x + r.w * 3 / 5).any(|x| img.get_pixel(x, y).0 == [c0.0, c0.1, c0.2])).collect();
        let span = rows.last().unwrap_or(&0) - rows.first().unwrap_or(&0);
        assert!(span as f64 > 0.2 * r.h as f64, "{}: the first series spans {span} of {} px", p.title, r.h);
    }
    // long series are drawn faint under their running mean: the faint shade of the first colour
    let faint = |c: RGBColor| [c.0, c.1, c.2].map(|v| (v as f64 * 0.25 + 255.0 * 0.75).round() as i32);
    let near = |p: [u8; 3], q: [i32; 3]| p.iter().zip(q).all(|(&a, b)| (a as i32 - b).abs() <= 3);
    let r = rects[0];
    let faint_px = (r.y..r.y + r.h).flat_map(|y| (r.x..r.x + r.w).map(move |x| (x, y))).filter(|&(x, y)| near(img.get_pixel(x, y).0, faint(c0))).count();
    assert!(faint_px > 200, "{faint_px} faint raw-value pixels in the total panel");
}

/// The validation panel with one point (the final evaluation) and with many: the point is a
/// dot near the middle of the panel, many points a line with dots.
#[test]
fn the_validation_panel_is_readable_with_one_point_and_with_many() {
    let dir = tempfile::tempdir().unwrap();
    let c0 = series_color(0);
    let cfg = PlotConfig::default();
    let mut counts = Vec::new();
    for points in [1usize, 30] {
        let log = dir.path().join(format!("train{points}.jsonl"));
        bevcon_like_log(&log, points);
        let out = dir.path().join(format!("loss{points}.png"));
        plot_log(&log, &out, &cfg).unwrap();
        let img = image::open(&out).unwrap().to_rgb8();
        let (_, rects) = panel_layout(7, 2, &cfg);
        let r = rects[6];
        // the plotting area, left of the legend (upper right)
        let px: Vec<(u32, u32)> = (r.y + 40..r.y + r.h - 40)
            .flat_map(|y| (r.x + 80..r.x + r.w * 2 / 3).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0 == [c0.0, c0.1, c0.2])
            .collect();
        assert!(px.len() >= 20, "{points} point(s): {} pixels of the nds colour", px.len());
        if points == 1 {
            let mean_x = px.iter().map(|p| p.0 as f64).sum::<f64>() / px.len() as f64;
            let plot_mid = r.x as f64 + (64.0 + r.w as f64) / 2.0;
            assert!((mean_x - plot_mid).abs() < 0.15 * r.w as f64, "the lone point sits mid-panel: {mean_x} vs {plot_mid}");
        }
        counts.push(px.len());
    }
    assert!(counts[1] > 3 * counts[0], "a line through 30 points: {counts:?}");
}

#[test]
fn a_truncated_last_log_line_is_ignored_but_corruption_elsewhere_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.jsonl");
    fs::write(&p, "{\"kind\":\"train\",\"step\":1,\"loss\":{\"total\":1.0}}\n{\"kind\":\"tra").unwrap();
    assert_eq!(read_jsonl(&p).unwrap().len(), 1);
    fs::write(&p, "{\"kind\":\"tra\n{\"kind\":\"train\",\"step\":1}\n").unwrap();
    assert!(read_jsonl(&p).is_err());
}

#[test]
fn indicatif_progress_message_shows_epoch_every_term_grad_norm_and_speed() {
    let r = TrainRecord {
        step: 3,
        epoch: 1,
        step_in_epoch: 0,
        lr: vec![("default".into(), 1e-4)],
        loss: vec![("total".into(), 1.5), ("det".into(), 1.25), ("ins".into(), 0.25)],
        extra: vec![],
        grad_norm: 3.0,
        samples: 8,
        samples_per_s: 4.0,
        step_time_s: 2.0,
        time_s: 6.0,
    };
    assert_eq!(IndicatifProgress::message(&r), "ep 1 total 1.5000 det 1.2500 ins 0.2500 | gn 3.00 | 4.0 samples/s");
    let bar = indicatif::ProgressBar::hidden();
    let mut p = IndicatifProgress::with_bar(bar.clone());
    p.start(&bevcon_train::RunInfo { start_step: 2, stop_step: 10, total_steps: 10, batches_per_epoch: 5 });
    p.step(&r);
    assert_eq!((bar.position(), bar.length()), (3, Some(10)));
}
