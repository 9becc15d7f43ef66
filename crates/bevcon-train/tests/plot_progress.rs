//! Loss-curve PNGs and progress reporting.

mod common;

use bevcon_train::plot::{series_from_records, PlotConfig};
use bevcon_train::{plot_log, read_jsonl, IndicatifProgress, Progress, TrainConfig, TrainRecord, Trainer};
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
fn loss_plot_png_has_a_loss_panel_and_a_validation_panel() {
    let dir = tempfile::tempdir().unwrap();
    let log = train_log(dir.path());
    let (losses, metrics) = series_from_records(&read_jsonl(&log).unwrap());
    let names: Vec<&str> = losses.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["total", "mse", "l2"]);
    assert_eq!(losses[0].1.len(), 16);
    assert_eq!(metrics.iter().map(|(n, p)| (n.as_str(), p.len())).collect::<Vec<_>>(), [("w2_norm_sq", 2), ("step", 2)]);
    let out = dir.path().join("loss.png");
    plot_log(&log, &out, &PlotConfig::default()).unwrap();
    assert_eq!(png_size(&out), (1000, 1000), "two panels of 500 px");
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
        bevcon_train::Panel { title: "a".into(), series: vec![line("x", 1.0), line("y", 2.0)], log_scale: false },
        bevcon_train::Panel { title: "b".into(), series: vec![line("z", 3.0)], log_scale: true },
        bevcon_train::Panel { title: "c".into(), series: vec![], log_scale: false },
    ];
    let out = dir.path().join("panels.png");
    bevcon_train::plot_panels(&panels, &out, &PlotConfig { width: 500, panel_height: 200, log_scale: false }).unwrap();
    assert_eq!(png_size(&out), (500, 600));
    let none = dir.path().join("none.png");
    bevcon_train::plot_panels(&[], &none, &PlotConfig { width: 500, panel_height: 200, log_scale: false }).unwrap();
    assert_eq!(png_size(&none), (500, 200));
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
