//! `bevcon data check | info | dump-annotations` on datasets the tests write.

use bevcon_data::testkit::TinyWorld;
use std::process::Command;

fn bevcon() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bevcon"))
}

#[test]
fn check_passes_a_clean_dataset_and_lists_every_problem_of_a_broken_one() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld { sensor_files: true, ..TinyWorld::default() }.write(dir.path(), "v1.0-tiny").unwrap();
    let ok = bevcon().args(["data", "check", "--version", "v1.0-tiny", "--decode", "--dataroot"]).arg(dir.path()).output().unwrap();
    let text = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success(), "{text}{}", String::from_utf8_lossy(&ok.stderr));
    assert!(text.contains("0 problem(s)"), "{text}");

    // Break three things: a missing image, a corrupt image and a dangling instance token.
    let n = bevcon_data::NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    let missing = dir.path().join(&n.samples[0].cameras[1].frame.filename);
    std::fs::remove_file(&missing).unwrap();
    let corrupt = dir.path().join(&n.samples[2].cameras[4].frame.filename);
    std::fs::write(&corrupt, b"not a jpeg").unwrap();
    let p = dir.path().join("v1.0-tiny/sample_annotation.json");
    let mut rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let bad_ann = rows[3]["token"].as_str().unwrap().to_string();
    rows[3]["instance_token"] = serde_json::json!("0000000000000000000000000000dead");
    std::fs::write(&p, serde_json::to_string(&rows).unwrap()).unwrap();

    let out = bevcon().args(["data", "check", "--version", "v1.0-tiny", "--dataroot"]).arg(dir.path()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(text.contains(&missing.display().to_string()) && text.contains("missing sensor file"), "{text}");
    assert!(text.contains(&n.samples[0].cameras[1].frame.token.to_string()), "{text}");
    assert!(text.contains(&corrupt.display().to_string()) && text.contains("not a JPEG"), "{text}");
    assert!(text.contains(&bad_ann) && text.contains("0000000000000000000000000000dead"), "{text}");
    assert!(text.contains("3 problem(s)"), "{text}");
}

#[test]
fn info_prints_class_counts_per_split() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let out = bevcon().args(["data", "info", "--json", "--version", "v1.0-tiny", "--dataroot"]).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let all = &v["v1.0-tiny (all samples)"];
    assert_eq!(all["samples"], 6);
    assert_eq!(all["per_class"]["car"]["count"], 12);
    assert_eq!(all["per_class"]["car"]["zero_lidar"], 6);
    assert_eq!(all["per_class"]["pedestrian"]["attributes"]["pedestrian.moving"], 6);
    assert_eq!(all["per_category"]["animal"], 6);
    assert_eq!(v["split tiny_val"]["samples"], 3);
    let table = bevcon().args(["data", "info", "--version", "v1.0-tiny", "--dataroot"]).arg(dir.path()).output().unwrap();
    let text = String::from_utf8_lossy(&table.stdout);
    assert!(text.contains("traffic_cone") && text.contains("barrier"), "{text}");
}

#[test]
fn dump_annotations_writes_velocity_and_projections() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let f = dir.path().join("dump.json");
    let out = bevcon().args(["data", "dump-annotations", "--version", "v1.0-tiny", "--dataroot"]).arg(dir.path()).arg("--out").arg(&f).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&f).unwrap()).unwrap();
    let anns = v["annotations"].as_array().unwrap();
    assert_eq!(anns.len(), 42);
    assert!((anns[0]["velocity"][0].as_f64().unwrap() - 4.0).abs() < 1e-9);
    assert_eq!(anns[0]["cameras"]["CAM_FRONT"]["in_image"], true);
    assert!(anns[0]["cameras"]["CAM_FRONT"]["box_2d"].is_array());
    assert_eq!(anns[0]["cameras"]["CAM_BACK"]["in_image"], false);
}

#[test]
fn a_missing_version_folder_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = bevcon().args(["data", "info", "--version", "v9", "--dataroot"]).arg(dir.path()).output().unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("v9") && e.contains("is not a folder"), "{e}");
}

/// `bevcon data check` (with `--decode` or not) on `dir`: (exit code, stdout).
fn check(dir: &std::path::Path, extra: &[&str]) -> (Option<i32>, String) {
    let out = bevcon().args(["data", "check", "--version", "v1.0-tiny"]).args(extra).arg("--dataroot").arg(dir).output().unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Issue 26: `data check --decode` passed JPEGs cut to 60 % and to 700 bytes ("0 problem(s)")
/// because it decoded leniently while the loader decodes strictly. The default check finds
/// them from the missing end-of-image marker, `--decode` with the loader's decoder.
#[test]
fn truncated_jpegs_are_found_by_the_default_check_and_by_the_loaders_decoder_issue_26() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld { sensor_files: true, ..TinyWorld::default() }.write(dir.path(), "v1.0-tiny").unwrap();
    for extra in [&[][..], &["--decode"][..]] {
        let (code, text) = check(dir.path(), extra);
        assert_eq!(code, Some(0), "{text}");
        assert!(text.contains("0 problem(s)"), "{text}");
    }
    let n = bevcon_data::NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    let (a, b) = (&n.samples[1].cameras[2].frame, &n.samples[4].cameras[0].frame);
    let (pa, pb) = (dir.path().join(&a.filename), dir.path().join(&b.filename));
    let bytes = std::fs::read(&pa).unwrap();
    assert!(bytes.len() > 1200, "{} bytes", bytes.len());
    std::fs::write(&pa, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let bytes = std::fs::read(&pb).unwrap();
    std::fs::write(&pb, &bytes[..700]).unwrap();
    for (extra, why) in [(&[][..], "does not end with the end-of-image marker FF D9"), (&["--decode"][..], "corrupt JPEG (the loader's decoder")] {
        let (code, text) = check(dir.path(), extra);
        assert_eq!(code, Some(1), "{extra:?}: {text}");
        assert!(text.contains("2 problem(s)"), "{extra:?}: {text}");
        for (path, token) in [(&pa, a.token), (&pb, b.token)] {
            let line = text.lines().find(|l| l.contains(&path.display().to_string())).unwrap_or_else(|| panic!("{extra:?}: {} not reported: {text}", path.display()));
            assert!(line.contains(&token.to_string()) && line.contains(why), "{extra:?}: {line}");
        }
    }
    // the loader fails on the same file the check names
    let e = bevcon_data::pipeline::image::read_camera_image(&pa, &a.token.to_string(), None).unwrap_err().to_string();
    assert!(e.contains("corrupt JPEG"), "{e}");
}

/// Issue 26: `data check` did not check that `splits.json` names existing scenes (the split
/// then silently has fewer samples).
#[test]
fn a_split_naming_a_scene_the_dataset_lacks_is_a_problem_issue_26() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let splits = dir.path().join("v1.0-tiny/splits.json");
    let (code, text) = check(dir.path(), &["--tables-only"]);
    assert_eq!(code, Some(0), "{text}");
    std::fs::write(&splits, r#"{"tiny_train": ["scene-0001", "scene-0042", "scene-0043"], "tiny_val": ["scene-0002"]}"#).unwrap();
    let (code, text) = check(dir.path(), &["--tables-only"]);
    assert_eq!(code, Some(1), "{text}");
    assert!(text.contains("1 problem(s)"), "{text}");
    let line = text.lines().find(|l| l.contains(&splits.display().to_string())).unwrap_or_else(|| panic!("{text}"));
    assert!(line.contains("split `tiny_train` names 2 scene(s) that scene.json does not have: scene-0042, scene-0043"), "{line}");
}

/// `bevcon data anchors` on the tiny world: a [K, 11] float32 file whose anchor centres lie
/// within the range filter, the same bytes for the same seed, and k > boxes refused.
#[test]
fn anchors_writes_k_means_anchors_within_the_range_filter() {
    use bevcon_data::anchors::{read_anchors, training_boxes, BoxSelection};
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let run = |out: &std::path::Path, num: &str| {
        bevcon()
            .args(["data", "anchors", "--quiet", "--version", "v1.0-tiny", "--split", "tiny_train", "--num", num, "--seed", "3", "--max-range", "15", "--dataroot"])
            .arg(dir.path())
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let f = dir.path().join("anchors.npy");
    let out = run(&f, "3");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));

    let nusc = bevcon_data::NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    let all = training_boxes(&nusc, "tiny_train", &BoxSelection { max_range: None, drop_empty: false }).unwrap();
    let kept = training_boxes(&nusc, "tiny_train", &BoxSelection { max_range: Some(15.0), drop_empty: false }).unwrap();
    assert!(kept.len() >= 3 && kept.len() < all.len(), "{} of {}", kept.len(), all.len());
    assert!(text.contains(&format!("boxes: {} of {} detection-class boxes of split tiny_train (within 15 m)", kept.len(), all.len())), "{text}");
    assert!(text.contains("clusters: 3 ") && text.contains("mean distance of a box to its anchor centre: "), "{text}");

    // the file: NumPy v1.0 header, shape (3, 11), float32
    let bytes = std::fs::read(&f).unwrap();
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
    assert!(header.contains("'descr': '<f4'") && header.contains("'shape': (3, 11)"), "{header}");
    assert_eq!(bytes.len(), 10 + header_len + 3 * 11 * 4);
    let anchors = read_anchors(&f).unwrap();
    assert_eq!(anchors.len(), 3);
    for a in &anchors {
        assert!(a[0].hypot(a[1]) <= 15.0 + 1e-4, "anchor centre outside the range filter: {a:?}");
        assert_eq!(&a[6..], &[0.0, 1.0, 0.0, 0.0, 0.0], "{a:?}");
        assert!(a[3..6].iter().all(|v| v.is_finite()), "{a:?}");
    }
    // the same seed: the same bytes
    let g = dir.path().join("again.npy");
    assert!(run(&g, "3").status.success());
    assert_eq!(std::fs::read(&g).unwrap(), bytes);

    // more anchors than boxes: refused, nothing written
    let h = dir.path().join("too_many.npy");
    let out = run(&h, "1000");
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(e.contains(&format!("1000 clusters asked for but only {} boxes", kept.len())), "{e}");
    assert!(!h.exists());
}
