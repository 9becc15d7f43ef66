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
