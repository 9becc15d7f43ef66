//! The reader against datasets the tests write (bevcon_data::testkit).

use bevcon_data::boxes::DetectionClass;
use bevcon_data::testkit::TinyWorld;
use bevcon_data::{DataError, NuScenes, OpenOptions, CAMERAS};
use glam::DVec3;

fn no_cache() -> OpenOptions {
    OpenOptions { use_cache: false, cache_path: None }
}

#[test]
fn reads_every_table_in_table_order() {
    let dir = tempfile::tempdir().unwrap();
    let w = TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let n = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap();
    assert_eq!(n.samples.len(), 6);
    assert_eq!(n.scenes.len(), 2);
    assert_eq!(n.annotations.len(), 6 * 7);
    assert_eq!(n.samples.iter().map(|s| s.token).collect::<Vec<_>>(), w.samples);
    assert_eq!(n.annotations.iter().map(|a| a.token).collect::<Vec<_>>(), w.annotations);
    for s in &n.samples {
        assert_eq!(s.cameras.len(), 6);
        for (i, c) in s.cameras.iter().enumerate() {
            assert_eq!(c.camera, i);
            assert_eq!(c.frame.channel, CAMERAS[i]);
            assert_eq!((c.width, c.height), (160, 90));
        }
        assert_eq!(s.lidar.channel, "LIDAR_TOP");
        // Annotations of a sample are in table order and point back at it.
        let mut prev = None;
        for &a in &s.annotations {
            assert_eq!(n.samples[n.annotations[a].sample].token, s.token);
            assert!(prev.map_or(true, |p| p < a));
            prev = Some(a);
        }
    }
    assert_eq!(n.scenes[0].samples, vec![0, 1, 2]);
    let car = &n.annotations[0];
    assert_eq!(n.category_name(car), "vehicle.car");
    assert_eq!(car.detection, Some(DetectionClass::Car));
    assert_eq!(n.attributes[car.attributes[0]].name, "vehicle.moving");
    let rack = n.annotations.iter().find(|a| n.category_name(a) == "static_object.bicycle_rack").unwrap();
    assert_eq!(rack.detection, None);
}

#[test]
fn velocity_follows_the_devkit_definition() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let n = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap();
    // The moving car: 4 m/s along x, centred in the middle, one-sided at the ends.
    for j in 0..3 {
        let v = n.annotations[j].velocity;
        assert!((v[0] - 4.0).abs() < 1e-9 && v[1].abs() < 1e-9, "{v:?}");
    }
    // The pedestrian walks along +y at 1.2 m/s.
    let ped = n.annotations.iter().find(|a| a.detection == Some(DetectionClass::Pedestrian)).unwrap();
    assert!((ped.velocity[1] - 1.2).abs() < 1e-9);

    // A one-sample scene has no neighbours: NaN.
    let dir1 = tempfile::tempdir().unwrap();
    TinyWorld { samples_per_scene: 1, ..TinyWorld::default() }.write(dir1.path(), "v1.0-tiny").unwrap();
    let n1 = NuScenes::open_with(dir1.path(), "v1.0-tiny", &no_cache()).unwrap();
    assert!(n1.annotations.iter().all(|a| a.velocity.iter().all(|v| v.is_nan())));
}

#[test]
fn gaps_over_the_limit_give_nan_velocity() {
    // 2 Hz samples: one-sided differences span 0.5 s (kept); with 0.1 m/s... the limit is on
    // time, so stretch time by writing a world whose samples are 2 s apart via timestamps.
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let p = dir.path().join("v1.0-tiny/sample.json");
    let mut rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    // Scene 0: samples at 0, 1.6 s, 3.2 s -> ends one-sided 1.6 s > 1.5 (NaN), middle centred 3.2 s > 3.0 (NaN).
    for (j, r) in rows.iter_mut().take(3).enumerate() {
        let t = r["timestamp"].as_i64().unwrap();
        r["timestamp"] = serde_json::json!(t + (j as i64) * 1_100_000);
    }
    std::fs::write(&p, serde_json::to_string(&rows).unwrap()).unwrap();
    let n = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap();
    for j in 0..3 {
        assert!(n.annotations[j].velocity[0].is_nan(), "annotation {j}");
    }
    // Scene 1 is untouched.
    assert!(n.annotations[21].velocity[0].is_finite());
}

#[test]
fn splits_come_from_splits_json_and_keep_table_order() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld { scenes: 3, ..TinyWorld::default() }.write(dir.path(), "v1.0-tiny").unwrap();
    let n = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap();
    assert_eq!(n.split_samples("tiny_train").unwrap(), (0..6).collect::<Vec<_>>());
    assert_eq!(n.split_samples("tiny_val").unwrap(), vec![6, 7, 8]);
    let e = n.split_samples("val").unwrap_err().to_string();
    assert!(e.contains("trainval"), "{e}");
}

#[test]
fn camera_matrices_compose_to_the_devkit_projection() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let n = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap();
    let s = &n.samples[1];
    let bev = s.bev_to_global();
    let mut seen = 0;
    for &ai in &s.annotations {
        let a = &n.annotations[ai];
        let g = a.global_box();
        let b = a.bev_box(s);
        for cam in &s.cameras {
            // Devkit path: global -> ego(camera ts) -> camera -> pixels.
            let in_cam = cam.global_box_in_camera(&g);
            if in_cam.center.z <= 0.5 {
                continue;
            }
            let uv = bevcon_data::geometry::project(&cam.intrinsic, in_cam.center);
            // Our path: BEV frame -> image through the composed 4x4.
            let p = cam.bev_to_image(&bev) * b.center.extend(1.0);
            let uv2 = glam::DVec2::new(p.x / p.z, p.y / p.z);
            assert!((uv - uv2).length() < 1e-6, "{uv} vs {uv2}");
            // camera_to_bev maps the camera origin to the mounting point, roughly.
            let o = cam.camera_to_bev(&bev).transform_point(DVec3::ZERO);
            assert!(o.z > 1.4 && o.z < 1.6);
            seen += 1;
        }
    }
    assert!(seen > 5);
    // The car 15 m ahead is in the front camera, with a 2D box inside the image.
    let car = &n.annotations[s.annotations[0]];
    let front = s.camera(0).unwrap();
    assert!(front.box_in_image(&car.global_box()));
    let bb = front.box_2d(&car.global_box()).unwrap();
    assert!(bb[0] >= 0.0 && bb[2] <= 160.0 && bb[0] < bb[2] && bb[1] < bb[3]);
    // ... and not in the back camera.
    assert!(!s.camera(3).unwrap().box_in_image(&car.global_box()));
}

#[test]
fn bev_boxes_convert_back_to_the_annotation() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let n = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap();
    for a in &n.annotations {
        let s = &n.samples[a.sample];
        let g = a.bev_box(s).to_global(&s.bev_to_global());
        assert!((g.center - DVec3::from_array(a.translation)).length() < 1e-9);
        let gb = bevcon_data::boxes::GlobalBox::from_nubox(&g);
        assert_eq!(gb.size, a.size);
        let q0 = bevcon_data::geometry::quat_from_wxyz(a.rotation);
        assert!(g.rotation.dot(q0).abs() > 1.0 - 1e-12);
    }
}

#[test]
fn cache_is_used_and_invalidated_when_a_table_changes() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let cache = dir.path().join("v1.0-tiny/.bevcon-index.bin");
    let a = NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    assert!(cache.is_file());
    let b = NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    assert_eq!(a.samples, b.samples);
    assert_eq!(a.annotations.len(), b.annotations.len());
    assert_eq!(b.sample_index(a.samples[3].token), Some(3));
    assert_eq!(b.dataroot, dir.path());
    // Change a table (size changes): the index is rebuilt and sees it.
    let p = dir.path().join("v1.0-tiny/scene.json");
    let text = std::fs::read_to_string(&p).unwrap().replace("tiny scene 0", "tiny scene zero!");
    std::fs::write(&p, text).unwrap();
    let c = NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    assert_eq!(c.scenes[0].description, "tiny scene zero!");
    // A corrupt cache is ignored.
    std::fs::write(&cache, b"garbage").unwrap();
    let d = NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    assert_eq!(d.samples.len(), 6);
}

#[test]
fn dangling_tokens_are_reported_with_file_and_record() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let p = dir.path().join("v1.0-tiny/sample_annotation.json");
    let mut rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let bad = rows[4]["token"].as_str().unwrap().to_string();
    rows[4]["instance_token"] = serde_json::json!("ffffffffffffffffffffffffffffffff");
    let bad2 = rows[7]["token"].as_str().unwrap().to_string();
    rows[7]["attribute_tokens"] = serde_json::json!(["eeeeeeeeeeeeeeeeeeeeeeeeeeeeeeee"]);
    std::fs::write(&p, serde_json::to_string(&rows).unwrap()).unwrap();
    let err = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap_err();
    let DataError::Invalid { problems, .. } = &err else { panic!("{err}") };
    assert!(problems.iter().any(|p| p.token == bad && p.file.ends_with("sample_annotation.json")
        && p.message.contains("ffffffffffffffffffffffffffffffff")), "{problems:?}");
    assert!(problems.iter().any(|p| p.token == bad2 && p.message.contains("attribute")), "{problems:?}");
    let msg = err.to_string();
    assert!(msg.contains("sample_annotation.json"), "{msg}");
}

#[test]
fn missing_table_and_bad_token_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    std::fs::remove_file(dir.path().join("v1.0-tiny/instance.json")).unwrap();
    let e = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap_err().to_string();
    assert!(e.contains("instance.json"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let p = dir.path().join("v1.0-tiny/sample.json");
    let text = std::fs::read_to_string(&p).unwrap();
    let first = text.find("\"token\": \"").unwrap() + 10;
    let mut t = text.clone();
    t.replace_range(first..first + 3, "xyz");
    std::fs::write(&p, t).unwrap();
    let e = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap_err().to_string();
    assert!(e.contains("sample.json") && e.contains("hex"), "{e}");
}

#[test]
fn a_sample_without_lidar_key_frame_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let p = dir.path().join("v1.0-tiny/sample_data.json");
    let mut rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let i = rows.iter().position(|r| r["filename"].as_str().unwrap().contains("LIDAR_TOP")).unwrap();
    let sample = rows[i]["sample_token"].as_str().unwrap().to_string();
    rows[i]["is_key_frame"] = serde_json::json!(false);
    std::fs::write(&p, serde_json::to_string(&rows).unwrap()).unwrap();
    let e = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap_err();
    let DataError::Invalid { problems, .. } = &e else { panic!("{e}") };
    assert!(problems.iter().any(|p| p.token == sample && p.message.contains("LIDAR_TOP")), "{problems:?}");
}

#[test]
fn sweeps_are_read_past_and_validated_by_check() {
    let dir = tempfile::tempdir().unwrap();
    TinyWorld { sweeps: 3, ..TinyWorld::default() }.write(dir.path(), "v1.0-tiny").unwrap();
    let n = NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).unwrap();
    assert_eq!(n.samples.len(), 6);
    assert!(n.samples.iter().all(|s| s.cameras.len() == 6));
    let opts = bevcon_data::check::CheckOptions { sensor_files: false, decode_images: false };
    let r = bevcon_data::check::check(dir.path(), "v1.0-tiny", opts).unwrap();
    assert!(r.problems.is_empty(), "{:?}", r.problems);
    // A sweep pointing at a missing ego pose is found by check (not needed by the index).
    let p = dir.path().join("v1.0-tiny/sample_data.json");
    let mut rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let i = rows.iter().position(|r| r["is_key_frame"] == false).unwrap();
    rows[i]["ego_pose_token"] = serde_json::json!("abababababababababababababababab");
    let sweep = rows[i]["token"].as_str().unwrap().to_string();
    std::fs::write(&p, serde_json::to_string(&rows).unwrap()).unwrap();
    assert!(NuScenes::open_with(dir.path(), "v1.0-tiny", &no_cache()).is_ok());
    let r = bevcon_data::check::check(dir.path(), "v1.0-tiny", opts).unwrap();
    assert_eq!(r.problems.len(), 1, "{:?}", r.problems);
    assert_eq!(r.problems[0].token, sweep);
}
