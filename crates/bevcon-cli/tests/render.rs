//! Issue 26: `bevcon render` (a results file's predictions beside the ground truth, true / false
//! positives and misses at 2 m) and `bevcon eval --renders K`, through the binary on the small
//! synthetic dataset; every PNG is read back.

mod common;

use bevcon_data::boxes::BevBox;
use bevcon_data::geometry::{quat_from_wxyz, NuBox};
use bevcon_data::pipeline::render::{identity_rig, Layout, RenderOptions, FP_COLOR, MISS_COLOR, TP_COLOR};
use bevcon_data::NuScenes;
use bevcon_eval::loaders::{add_center_dist, filter_eval_boxes, load_gt};
use bevcon_eval::results::{camera_meta, write_results, Submission};
use bevcon_eval::{DetectionBox, DetectionConfig, EvalBoxes};
use common::*;
use glam::{DVec2, DVec3};
use std::path::Path;

const SPLIT: &str = "synth_val";

/// A results file for `SPLIT`: on a sample with an evaluated ground-truth box 5-20 m ahead (its
/// marker lands in the upper half of the BEV panel, away from the legend), an exact copy of that
/// box (score 0.9: a true positive), a car 12 m further ahead (0.6: a false positive) and a copy
/// of another evaluated box at score 0.1 (below 0.3: that box stays a miss); every other sample
/// empty. Returns the sample token, the two drawn predictions and the number of evaluated
/// ground-truth boxes of the sample.
fn results_file(nusc: &NuScenes, path: &Path) -> (String, DetectionBox, DetectionBox, usize) {
    let gt = load_gt(nusc, SPLIT).unwrap();
    let mut kept = gt.boxes.clone();
    add_center_dist(&mut kept, &gt.samples);
    filter_eval_boxes(&mut kept, &gt.samples, &DetectionConfig::cvpr_2019());
    let ahead = |token: &str, b: &DetectionBox| {
        let c = bev_center(nusc, token, b);
        (5.0..20.0).contains(&c.x) && c.y.abs() < 20.0
    };
    let (token, boxes, i) = kept
        .samples
        .iter()
        .filter(|(_, v)| v.len() >= 2)
        .find_map(|(t, v)| v.iter().position(|b| ahead(t, b)).map(|i| (t.clone(), v.clone(), i)))
        .expect("a val sample with two evaluated boxes, one 5-20 m ahead");
    let scored = |b: &DetectionBox, s: f64| DetectionBox { detection_score: s, num_pts: -1, ego_translation: [0.0; 3], ..*b };
    let tp = scored(&boxes[i], 0.9);
    let mut fp = scored(&boxes[i], 0.6);
    let forward = sample_of(nusc, &token).bev_to_global().transform_vector(DVec3::new(12.0, 0.0, 0.0));
    for k in 0..3 {
        fp.translation[k] += forward[k];
    }
    fp.detection_name = bevcon_data::boxes::DetectionClass::Car;
    fp.attribute_name = "vehicle.parked";
    let low = scored(&boxes[(i + 1) % boxes.len()], 0.1);
    let mut results = EvalBoxes::new();
    for t in gt.samples.keys() {
        let v = if *t == token { vec![tp, fp, low] } else { vec![] };
        results.add_boxes(t, v);
    }
    write_results(path, &Submission { meta: camera_meta(), results }).unwrap();
    (token, tp, fp, boxes.len())
}

/// The shared dataset, its index, and [`results_file`] written into `dir`.
fn dataset_and_results(dir: &Path) -> (&'static Path, NuScenes, std::path::PathBuf, (String, DetectionBox, DetectionBox, usize)) {
    let root = shared_dataroot();
    let nusc = NuScenes::open(root, "v1.0-synth").unwrap();
    let res = dir.join("results.json");
    let made = results_file(&nusc, &res);
    (root, nusc, res, made)
}

fn sample_of<'a>(nusc: &'a NuScenes, token: &str) -> &'a bevcon_data::index::Sample {
    &nusc.samples[nusc.sample_index(bevcon_data::Token::parse(token).unwrap()).unwrap()]
}

/// A global box's centre in the BEV frame of sample `token`.
fn bev_center(nusc: &NuScenes, token: &str, b: &DetectionBox) -> DVec3 {
    let g = NuBox { center: DVec3::from_array(b.translation), wlh: DVec3::from_array(b.size), rotation: quat_from_wxyz(b.rotation), velocity: DVec3::ZERO };
    BevBox::from_global(&g, &sample_of(nusc, token).bev_to_global()).center
}

/// Whether a pixel of `color` lies within 2 pixels of where a box's centre is drawn in the BEV
/// panel (its marker is a disk of radius 3; another box's label may cover part of it).
fn marker_at(img: &image::RgbImage, nusc: &NuScenes, token: &str, b: &DetectionBox, layout: &Layout, color: [u8; 3]) -> bool {
    let c = bev_center(nusc, token, b);
    let p = layout.bev_to_canvas(DVec2::new(c.x, c.y));
    let (x, y) = (p.x.floor() as i64, p.y.floor() as i64);
    (-2..=2).flat_map(|dy| (-2..=2).map(move |dx| (x + dx, y + dy))).any(|(x, y)| img.get_pixel(x as u32, y as u32).0 == color)
}

#[test]
fn render_draws_a_sample_and_a_gallery_with_tp_fp_and_misses_and_checks_its_flags() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, nusc, res, (token, tp, fp, n_gt)) = dataset_and_results(tmp.path());
    let base = ["render", "--results", &s(&res), "--dataroot", &s(root), "--version", "v1.0-synth"];
    let args = |extra: &[&str]| base.iter().copied().chain(extra.iter().copied()).map(String::from).collect::<Vec<_>>();
    let run = |extra: &[&str]| {
        let a = args(extra);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        String::from_utf8_lossy(&ok(&a).stdout).to_string()
    };

    // one sample: the counts say what the matching made of the three predictions
    let png = tmp.path().join("one.png");
    let out = run(&["--sample", &token, "--out", &s(&png)]);
    let index = nusc.sample_index(bevcon_data::Token::parse(&token).unwrap()).unwrap();
    let layout = Layout::of(&identity_rig(&nusc, index).unwrap(), &RenderOptions::default());
    let (w, h) = layout.size();
    assert!(out.contains(&format!("({w}x{h}): TP 1, FP 1, missed {}", n_gt - 1)), "{out}");
    if let Ok(d) = std::env::var("BEVCON_RENDER_DIR") {
        std::fs::copy(&png, Path::new(&d).join("cli_one.png")).unwrap();
    }
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!((img.width(), img.height()), (w, h));
    assert_eq!((w, h), (3 * 128 + 128, 128), "three 128x64 tiles wide, the 128-px BEV panel");
    assert!(marker_at(&img, &nusc, &token, &tp, &layout, TP_COLOR), "the true positive's marker at its centre");
    assert!(marker_at(&img, &nusc, &token, &fp, &layout, FP_COLOR), "the false positive's marker at its centre");
    assert!(!marker_at(&img, &nusc, &token, &tp, &layout, FP_COLOR), "no FP marker on the true positive");
    let miss = img.pixels().filter(|p| p.0 == MISS_COLOR).count();
    assert!(miss >= 20, "missed boxes drawn in the miss colour ({miss} pixels)");
    let distinct: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    assert!(distinct.len() > 100, "not blank: {} colours", distinct.len());

    // a higher threshold leaves no prediction: every evaluated box is a miss
    let out = run(&["--sample", &token, "--out", &s(&png), "--score-threshold", "0.95"]);
    assert!(out.contains(&format!("TP 0, FP 0, missed {n_gt}")), "{out}");

    // --scale halves every tile and the BEV panel
    let half = tmp.path().join("half.png");
    run(&["--sample", &token, "--out", &s(&half), "--scale", "0.5"]);
    let g = image::open(&half).unwrap();
    assert_eq!((g.width(), g.height()), (3 * 64 + 64, 64));

    // a gallery of 3 of the 6 samples, spread over the split
    let dir = tmp.path().join("gallery");
    let out = run(&["--samples", "3", "--out", &s(&dir)]);
    let mut files: Vec<String> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).collect();
    files.sort();
    assert_eq!(files.len(), 3, "{files:?}");
    for (n, f) in files.iter().enumerate() {
        assert!(f.starts_with(&format!("{n:02}_")) && f.ends_with(".png"), "{f}");
        let g = image::open(dir.join(f)).unwrap();
        assert_eq!((g.width(), g.height()), (w, h));
    }
    assert_eq!(out.lines().filter(|l| l.starts_with("wrote ")).count(), 3, "{out}");

    // flags are checked before any work
    let both = args(&["--sample", &token, "--samples", "2", "--out", "x"]);
    let e = failing(&both.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains("--sample") && e.contains("--samples"), "{e}");
    let zero = args(&["--samples", "0", "--out", "x"]);
    assert!(failing(&zero.iter().map(String::as_str).collect::<Vec<_>>()).contains("--samples must be positive"));
    let scale = args(&["--samples", "1", "--out", "x", "--scale", "0"]);
    assert!(failing(&scale.iter().map(String::as_str).collect::<Vec<_>>()).contains("--scale"));
    let dist = args(&["--samples", "1", "--out", "x", "--match-distance", "0"]);
    assert!(failing(&dist.iter().map(String::as_str).collect::<Vec<_>>()).contains("--match-distance"));
    let other = "0".repeat(32);
    let absent = args(&["--sample", &other, "--out", "x"]);
    let e = failing(&absent.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(e.contains(&other) && e.contains("is not in"), "{e}");
}

#[test]
fn eval_renders_k_samples_into_the_output_folder_in_both_modes() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, _, res, _) = dataset_and_results(tmp.path());
    let pngs = |dir: &Path| -> Vec<(u32, u32)> {
        let mut f: Vec<_> = std::fs::read_dir(dir.join("renders")).unwrap().map(|e| e.unwrap().path()).collect();
        f.sort();
        f.iter().map(|p| image::open(p).unwrap()).map(|i| (i.width(), i.height())).collect()
    };
    // results-file mode
    let ev = tmp.path().join("ev");
    ok(&["eval", "--results", &s(&res), "--dataroot", &s(root), "--version", "v1.0-synth", "--split", SPLIT, "--out", &s(&ev), "--no-plots", "--renders", "2"]);
    assert_eq!(pngs(&ev), vec![(512, 128); 2]);
    assert!(ev.join("metrics_summary.json").is_file());
    // without --renders: no renders folder
    let plain = tmp.path().join("plain");
    ok(&["eval", "--results", &s(&res), "--dataroot", &s(root), "--version", "v1.0-synth", "--split", SPLIT, "--out", &s(&plain), "--no-plots"]);
    assert!(!plain.join("renders").exists());

    // model mode: the initial weights of a one-step run
    let run = tmp.path().join("run");
    let data = format!("data.dataroot={}", s(root));
    let cfg = s(&e2e_config());
    ok(&[
        "train", "--quiet", "--config", &cfg, "--set", &data, "--out", &s(&run),
        "--set", "train.max_steps=1", "--set", "train.final_eval=false",
        "--set", "train.validation.every_epoch=false", "--set", "train.validation.every_n_steps=0",
    ]);
    let evm = tmp.path().join("evm");
    let out = ok(&["eval", "--quiet", "--config", &s(&run.join("config.yaml")), "--checkpoint", &s(&run), "--out", &s(&evm), "--renders", "3"]);
    assert_eq!(pngs(&evm), vec![(512, 128); 3]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("renders/00_"));
}
