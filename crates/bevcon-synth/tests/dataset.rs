//! End-to-end tests of the synthetic dataset: determinism, schema and links, attributes,
//! lidar counts, projection onto the id buffer, speed of a tiny dataset.

use bevcon_data::boxes::DetectionClass;
use bevcon_data::geometry::{box_in_image_any, devkit_box_2d, quat_from_wxyz, NuBox, Pose};
use bevcon_synth::{generate, render_sample_ids, SynthConfig};
use glam::{DMat3, DVec3};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

fn tiny(dir: &Path, seed: u64) -> SynthConfig {
    let mut c = SynthConfig::new(dir);
    c.scenes = 1;
    c.samples_per_scene = 3;
    c.width = 160;
    c.height = 90;
    c.seed = seed;
    c
}

fn table(dir: &Path, version: &str, name: &str) -> Vec<Value> {
    let p = dir.join(version).join(format!("{name}.json"));
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    match serde_json::from_str::<Value>(&text).unwrap() {
        Value::Array(v) => v,
        other => panic!("{name}.json is not a list: {other}"),
    }
}

fn by_token(rows: &[Value]) -> HashMap<String, Value> {
    rows.iter().map(|r| (r["token"].as_str().unwrap().to_string(), r.clone())).collect()
}

fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.strip_prefix(root).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_gives_identical_bytes_on_any_thread_count_and_another_seed_does_not() {
    let (a, b, c) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut ca = tiny(a.path(), 7);
    ca.scenes = 2;
    ca.samples_per_scene = 2;
    let mut cb = ca.clone();
    cb.out = b.path().to_path_buf();
    let mut cc = ca.clone();
    cc.out = c.path().to_path_buf();
    cc.seed = 8;
    generate(&ca, &|_| {}).unwrap();
    // The second run on a single thread: the bytes must not depend on the scheduling.
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    one.install(|| generate(&cb, &|_| {})).unwrap();
    generate(&cc, &|_| {}).unwrap();
    let (fa, fb, fc) = (files(a.path()), files(b.path()), files(c.path()));
    assert!(fa.len() > 13 + 2 * 2 * 7, "too few files: {}", fa.len());
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(v == &fb[k], "{} differs between two runs with the same seed", k.display());
    }
    let t = PathBuf::from("v1.0-synth/sample_annotation.json");
    assert_ne!(fa[&t], fc[&t], "a different seed gives the same annotations");
}

const SCHEMA: [(&str, &[&str]); 13] = [
    ("category", &["token", "name", "description"]),
    ("attribute", &["token", "name", "description"]),
    ("visibility", &["token", "level", "description"]),
    ("sensor", &["token", "channel", "modality"]),
    ("calibrated_sensor", &["token", "sensor_token", "translation", "rotation", "camera_intrinsic"]),
    ("ego_pose", &["token", "timestamp", "rotation", "translation"]),
    ("log", &["token", "logfile", "vehicle", "date_captured", "location"]),
    ("scene", &["token", "log_token", "nbr_samples", "first_sample_token", "last_sample_token", "name", "description"]),
    ("sample", &["token", "timestamp", "prev", "next", "scene_token"]),
    ("sample_data", &["token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "fileformat", "is_key_frame", "height", "width", "filename", "prev", "next"]),
    ("instance", &["token", "category_token", "nbr_annotations", "first_annotation_token", "last_annotation_token"]),
    ("sample_annotation", &["token", "sample_token", "instance_token", "visibility_token", "attribute_tokens", "translation", "size", "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts"]),
    ("map", &["token", "log_tokens", "category", "filename"]),
];

/// Follows a prev/next chain from `first`, checking the back links; returns the tokens.
fn chain(rows: &HashMap<String, Value>, first: &str) -> Vec<String> {
    let mut out = vec![first.to_string()];
    let mut cur = first.to_string();
    assert_eq!(rows[&cur]["prev"], "", "chain start {cur} has a prev");
    loop {
        let next = rows[&cur]["next"].as_str().unwrap().to_string();
        if next.is_empty() {
            return out;
        }
        assert_eq!(rows[&next]["prev"].as_str().unwrap(), cur, "broken back link at {next}");
        out.push(next.clone());
        cur = next;
        assert!(out.len() <= rows.len(), "cycle in chain");
    }
}

#[test]
fn every_table_has_the_full_schema_and_consistent_links() {
    let d = tempfile::tempdir().unwrap();
    let mut cfg = tiny(d.path(), 3);
    cfg.scenes = 3;
    cfg.samples_per_scene = 6;
    cfg.tables_only = true;
    generate(&cfg, &|_| {}).unwrap();
    let v = "v1.0-synth";
    let mut t: HashMap<&str, Vec<Value>> = HashMap::new();
    for (name, keys) in SCHEMA {
        let rows = table(d.path(), v, name);
        assert!(!rows.is_empty(), "{name}.json is empty");
        for r in &rows {
            let have: BTreeSet<&str> = r.as_object().unwrap().keys().map(|s| s.as_str()).collect();
            let want: BTreeSet<&str> = keys.iter().copied().collect();
            assert_eq!(have, want, "{name}.json record keys");
        }
        let toks: BTreeSet<&str> = rows.iter().map(|r| r["token"].as_str().unwrap()).collect();
        assert_eq!(toks.len(), rows.len(), "{name}.json has duplicate tokens");
        t.insert(name, rows);
    }
    let idx: HashMap<&str, HashMap<String, Value>> = t.iter().map(|(k, v)| (*k, by_token(v))).collect();
    // Scenes: sample chains, counts, first/last.
    let scene_names: BTreeSet<String> = t["scene"].iter().map(|s| s["name"].as_str().unwrap().to_string()).collect();
    assert_eq!(scene_names.len(), 3, "scene names are distinct");
    for s in &t["scene"] {
        assert!(idx["log"].contains_key(s["log_token"].as_str().unwrap()));
        let c = chain(&idx["sample"], s["first_sample_token"].as_str().unwrap());
        assert_eq!(c.len() as u64, s["nbr_samples"].as_u64().unwrap());
        assert_eq!(c.last().unwrap(), s["last_sample_token"].as_str().unwrap());
        let ts: Vec<i64> = c.iter().map(|k| idx["sample"][k]["timestamp"].as_i64().unwrap()).collect();
        for w in ts.windows(2) {
            let dt = w[1] - w[0];
            assert!((490_000..=510_000).contains(&dt), "key frames at 2 Hz, got {dt} us");
        }
        for k in &c {
            assert_eq!(idx["sample"][k]["scene_token"], s["token"]);
        }
    }
    // Sample data: 7 key frames per sample, own ego pose at its own timestamp, chains per channel.
    let mut per_sample: HashMap<&str, BTreeSet<String>> = HashMap::new();
    for sd in &t["sample_data"] {
        let cs = &idx["calibrated_sensor"][sd["calibrated_sensor_token"].as_str().unwrap()];
        let sensor = &idx["sensor"][cs["sensor_token"].as_str().unwrap()];
        let ch = sensor["channel"].as_str().unwrap().to_string();
        let ep = &idx["ego_pose"][sd["ego_pose_token"].as_str().unwrap()];
        assert_eq!(ep["timestamp"], sd["timestamp"], "each sample_data has its own ego pose");
        assert_eq!(sd["is_key_frame"], true);
        let sample = &idx["sample"][sd["sample_token"].as_str().unwrap()];
        let dt = sd["timestamp"].as_i64().unwrap() - sample["timestamp"].as_i64().unwrap();
        if ch == "LIDAR_TOP" {
            assert_eq!(dt, 0, "the lidar key frame defines the sample time");
            assert_eq!(sd["fileformat"], "pcd");
            assert!(cs["camera_intrinsic"].as_array().unwrap().is_empty());
        } else {
            assert!(dt.abs() < 50_000 && dt != 0, "cameras fire near the lidar, got {dt}");
            assert_eq!(sd["fileformat"], "jpg");
            assert_eq!(sd["width"], 160);
            assert_eq!(sd["height"], 90);
            assert_eq!(cs["camera_intrinsic"].as_array().unwrap().len(), 3);
        }
        assert!(sd["filename"].as_str().unwrap().starts_with(&format!("samples/{ch}/")));
        per_sample.entry(sd["sample_token"].as_str().unwrap()).or_default().insert(ch);
    }
    let eps: BTreeSet<&str> = t["sample_data"].iter().map(|s| s["ego_pose_token"].as_str().unwrap()).collect();
    assert_eq!(eps.len(), t["sample_data"].len(), "ego poses are not shared");
    assert_eq!(per_sample.len(), t["sample"].len());
    for chans in per_sample.values() {
        assert_eq!(chans.len(), 7, "6 cameras + LIDAR_TOP per sample: {chans:?}");
    }
    let firsts: Vec<&Value> = t["sample_data"].iter().filter(|s| s["prev"] == "").collect();
    assert_eq!(firsts.len(), 3 * 7, "one chain per scene and channel");
    let mut seen = 0;
    for f in firsts {
        seen += chain(&idx["sample_data"], f["token"].as_str().unwrap()).len();
    }
    assert_eq!(seen, t["sample_data"].len());
    // Instances and annotations.
    let mut covered = 0;
    for inst in &t["instance"] {
        assert!(idx["category"].contains_key(inst["category_token"].as_str().unwrap()));
        let c = chain(&idx["sample_annotation"], inst["first_annotation_token"].as_str().unwrap());
        assert_eq!(c.len() as u64, inst["nbr_annotations"].as_u64().unwrap());
        assert_eq!(c.last().unwrap(), inst["last_annotation_token"].as_str().unwrap());
        let mut last_ts = i64::MIN;
        for a in &c {
            let ann = &idx["sample_annotation"][a];
            assert_eq!(ann["instance_token"], inst["token"]);
            let ts = idx["sample"][ann["sample_token"].as_str().unwrap()]["timestamp"].as_i64().unwrap();
            assert!(ts > last_ts, "annotations of an instance are in time order");
            last_ts = ts;
        }
        covered += c.len();
    }
    assert_eq!(covered, t["sample_annotation"].len(), "every annotation belongs to one instance chain");
    for a in &t["sample_annotation"] {
        let vis = a["visibility_token"].as_str().unwrap();
        assert!(["1", "2", "3", "4"].contains(&vis));
        assert_eq!(a["num_radar_pts"], 0);
        assert!(a["num_lidar_pts"].as_i64().unwrap() >= 0);
        let size: Vec<f64> = a["size"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert!(size.iter().all(|s| *s > 0.0));
        let q: Vec<f64> = a["rotation"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert!((q.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-9);
    }
    // Map and splits.
    let logs: BTreeSet<String> = t["log"].iter().map(|l| l["token"].as_str().unwrap().to_string()).collect();
    let covered_logs: BTreeSet<String> = t["map"].iter().flat_map(|m| m["log_tokens"].as_array().unwrap().iter().map(|x| x.as_str().unwrap().to_string())).collect();
    assert_eq!(logs, covered_logs, "the maps cover every log");
    for m in &t["map"] {
        assert!(d.path().join(m["filename"].as_str().unwrap()).is_file());
    }
    let splits: Value = serde_json::from_str(&std::fs::read_to_string(d.path().join(v).join("splits.json")).unwrap()).unwrap();
    let tr: BTreeSet<String> = splits["synth_train"].as_array().unwrap().iter().map(|x| x.as_str().unwrap().to_string()).collect();
    let va: BTreeSet<String> = splits["synth_val"].as_array().unwrap().iter().map(|x| x.as_str().unwrap().to_string()).collect();
    assert!(!tr.is_empty() && !va.is_empty());
    assert!(tr.is_disjoint(&va));
    assert_eq!(tr.union(&va).cloned().collect::<BTreeSet<_>>(), scene_names);
    // Tables only: no sensor files.
    assert!(!d.path().join("samples").exists());
}

#[test]
fn attributes_follow_the_class_and_all_classes_occur() {
    let d = tempfile::tempdir().unwrap();
    let mut cfg = tiny(d.path(), 5);
    cfg.scenes = 12;
    cfg.samples_per_scene = 8;
    cfg.tables_only = true;
    generate(&cfg, &|_| {}).unwrap();
    let v = "v1.0-synth";
    let cats = by_token(&table(d.path(), v, "category"));
    let attrs = by_token(&table(d.path(), v, "attribute"));
    let insts = by_token(&table(d.path(), v, "instance"));
    let mut classes = BTreeSet::new();
    let mut attr_names = BTreeSet::new();
    for a in table(d.path(), v, "sample_annotation") {
        let inst = &insts[a["instance_token"].as_str().unwrap()];
        let cat = cats[inst["category_token"].as_str().unwrap()]["name"].as_str().unwrap().to_string();
        let names: Vec<String> = a["attribute_tokens"].as_array().unwrap().iter().map(|t| attrs[t.as_str().unwrap()]["name"].as_str().unwrap().to_string()).collect();
        assert!(names.len() <= 1, "{cat}: more than one attribute");
        match DetectionClass::from_category(&cat) {
            Some(c) => {
                classes.insert(c);
                let allowed = c.attributes();
                if allowed.is_empty() {
                    assert!(names.is_empty(), "{cat} has attributes {names:?}");
                } else {
                    assert_eq!(names.len(), 1, "{cat} has no attribute");
                    assert!(allowed.contains(&names[0].as_str()), "{cat} has {}", names[0]);
                }
            }
            None => assert!(names.is_empty(), "distractor {cat} has attributes {names:?}"),
        }
        attr_names.extend(names);
    }
    assert_eq!(classes.len(), 10, "classes present: {classes:?}");
    for a in ["vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider", "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"] {
        assert!(attr_names.contains(a), "attribute {a} never occurs");
    }
}

fn pose_of(rec: &Value) -> Pose {
    let t: Vec<f64> = rec["translation"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    let r: Vec<f64> = rec["rotation"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    Pose::from_nuscenes([t[0], t[1], t[2]], [r[0], r[1], r[2], r[3]])
}

fn box_of(a: &Value) -> NuBox {
    let f = |k: &str| -> Vec<f64> { a[k].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect() };
    let (t, s, r) = (f("translation"), f("size"), f("rotation"));
    NuBox { center: DVec3::new(t[0], t[1], t[2]), wlh: DVec3::new(s[0], s[1], s[2]), rotation: quat_from_wxyz([r[0], r[1], r[2], r[3]]), velocity: DVec3::ZERO }
}

#[test]
fn num_lidar_pts_counts_the_written_points_in_each_box() {
    // Speed is measured by the benchmark in docs/benchmarks.md, never asserted in a test.
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny(d.path(), 11);
    let report = generate(&cfg, &|_| {}).unwrap();
    assert_eq!(report.images, 18);
    let v = "v1.0-synth";
    let sds = table(d.path(), v, "sample_data");
    let cs = by_token(&table(d.path(), v, "calibrated_sensor"));
    let ep = by_token(&table(d.path(), v, "ego_pose"));
    let anns = table(d.path(), v, "sample_annotation");
    let (mut boxes, mut zero, mut points) = (0, 0, 0usize);
    for sd in sds.iter().filter(|s| s["fileformat"] == "pcd") {
        let bytes = std::fs::read(d.path().join(sd["filename"].as_str().unwrap())).unwrap();
        assert_eq!(bytes.len() % 20, 0, "float32 x 5 per point");
        let pts: Vec<[f32; 5]> = bytes.chunks_exact(20).map(|c| std::array::from_fn(|i| f32::from_le_bytes([c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]]))).collect();
        assert!(pts.len() > 10_000, "a 32-beam sweep has tens of thousands of points, got {}", pts.len());
        assert!(pts.iter().all(|p| p[4] >= 0.0 && p[4] < 32.0 && p[4].fract() == 0.0), "ring is a beam index 0..31");
        assert!(pts.iter().all(|p| (0.0..=255.0).contains(&p[3])), "intensity in 0..255");
        points += pts.len();
        let lidar = pose_of(&cs[sd["calibrated_sensor_token"].as_str().unwrap()]);
        let ego = pose_of(&ep[sd["ego_pose_token"].as_str().unwrap()]);
        let global: Vec<DVec3> = pts.iter().map(|p| ego.transform_point(lidar.transform_point(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64)))).collect();
        // Points near the ground plane (global z = 0): the lidar sees the ground.
        assert!(global.iter().filter(|p| p.z.abs() < 0.05).count() > pts.len() / 3);
        for a in anns.iter().filter(|a| a["sample_token"] == sd["sample_token"]) {
            let b = box_of(a);
            let n = global.iter().filter(|p| b.contains(**p)).count() as i64;
            assert_eq!(n, a["num_lidar_pts"].as_i64().unwrap(), "annotation {}", a["token"]);
            boxes += 1;
            zero += (n == 0) as usize;
        }
    }
    assert!(boxes > 20, "too few boxes: {boxes}");
    assert!(zero < boxes / 2, "{zero} of {boxes} boxes have no points");
    assert!(points > 0);
}

#[test]
fn projected_boxes_land_on_their_objects_in_the_id_buffer() {
    let d = tempfile::tempdir().unwrap();
    let mut cfg = tiny(d.path(), 21);
    cfg.width = 320;
    cfg.height = 180;
    cfg.samples_per_scene = 2;
    generate(&cfg, &|_| {}).unwrap();
    let v = "v1.0-synth";
    let sds = table(d.path(), v, "sample_data");
    let samples = table(d.path(), v, "sample");
    let cs = by_token(&table(d.path(), v, "calibrated_sensor"));
    let sensors = by_token(&table(d.path(), v, "sensor"));
    let ep = by_token(&table(d.path(), v, "ego_pose"));
    let anns = by_token(&table(d.path(), v, "sample_annotation"));
    let mut checked = 0;
    for (k, s) in samples.iter().enumerate() {
        let bufs = render_sample_ids(&cfg, 0, k).unwrap();
        let sample_anns: Vec<&Value> = bufs[0].ann_tokens.iter().map(|t| &anns[&t.to_string()]).collect();
        assert!(sample_anns.iter().all(|a| a["sample_token"] == s["token"]), "id buffer tokens belong to the sample");
        for b in &bufs {
            let sd = sds.iter().find(|x| x["sample_token"] == s["token"] && sensors[cs[x["calibrated_sensor_token"].as_str().unwrap()]["sensor_token"].as_str().unwrap()]["channel"] == b.channel).unwrap();
            let c = &cs[sd["calibrated_sensor_token"].as_str().unwrap()];
            let kk: Vec<Vec<f64>> = c["camera_intrinsic"].as_array().unwrap().iter().map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()).collect();
            let kmat = DMat3::from_cols(DVec3::new(kk[0][0], kk[1][0], kk[2][0]), DVec3::new(kk[0][1], kk[1][1], kk[2][1]), DVec3::new(kk[0][2], kk[1][2], kk[2][2]));
            let cam = pose_of(c);
            let ego = pose_of(&ep[sd["ego_pose_token"].as_str().unwrap()]);
            for (ai, a) in sample_anns.iter().enumerate() {
                let id = ai as u32 + 1;
                let px: Vec<(usize, usize)> = b.ids.iter().enumerate().filter(|(_, &x)| x == id).map(|(i, _)| (i % b.width, i / b.width)).collect();
                if px.len() < 30 {
                    continue;
                }
                let bc = box_of(a).to_child_frame(&ego).to_child_frame(&cam);
                // The devkit's 2D box only bounds boxes wholly in front of the camera.
                if !box_in_image_any(&bc.corners(), &kmat, b.width as f64, b.height as f64) {
                    continue;
                }
                let bb = devkit_box_2d(&bc.corners(), &kmat, b.width as f64, b.height as f64, 0.0)
                    .unwrap_or_else(|| panic!("{} has {} pixels in {} but no 2D box", a["token"], px.len(), b.channel));
                // Cameras fire up to ~45 ms before the key frame: moving objects shift by a few pixels.
                let m = 4.0;
                let inside = px.iter().filter(|(x, y)| {
                    let (x, y) = (*x as f64 + 0.5, *y as f64 + 0.5);
                    x >= bb[0] - m && x <= bb[2] + m && y >= bb[1] - m && y <= bb[3] + m
                }).count();
                assert!(inside as f64 >= 0.97 * px.len() as f64, "{}: {inside} of {} pixels inside its 2D box {bb:?} in {}", a["token"], px.len(), b.channel);
                // The object fills a good part of its box (a mesh, not a stray pixel).
                let area = (bb[2] - bb[0]).max(1.0) * (bb[3] - bb[1]).max(1.0);
                assert!(px.len() as f64 <= area + 2.0 * m * (bb[2] - bb[0] + bb[3] - bb[1]) + 4.0 * m * m);
                checked += 1;
            }
        }
    }
    assert!(checked >= 10, "only {checked} (object, camera) pairs checked");
}

#[test]
fn visibility_levels_are_spread_and_mostly_unoccluded() {
    let d = tempfile::tempdir().unwrap();
    let mut cfg = tiny(d.path(), 31);
    cfg.scenes = 2;
    cfg.samples_per_scene = 2;
    let r = generate(&cfg, &|_| {}).unwrap();
    let h = r.stats.visibility_hist;
    let n: usize = h.iter().sum();
    assert_eq!(n, r.annotations);
    assert!(h[3] as f64 > 0.3 * n as f64, "visibility histogram {h:?}");
    assert!(h[0] > 0, "some boxes are mostly occluded: {h:?}");
}

/// Issue 23 (depth supervision): with `lidar_depth` the batch carries, per view and camera, the
/// key frame's lidar points in that view's augmented image: each `[u, v, d]` lifted back through
/// the camera and the view's BEV augmentation is one of the sample's lidar points, every point in
/// front of a camera and inside its image is there, and the two views of a pair (different image
/// augmentations, a shared BEV augmentation) place the same points at different pixels.
#[test]
fn lidar_depth_points_are_the_lidar_points_seen_by_each_augmented_camera() {
    use bevcon_data::pipeline::loader::build_batch;
    use bevcon_data::pipeline::render::lidar_in_bev;
    use bevcon_data::pipeline::PipelineConfig;
    use bevcon_data::NuScenes;
    use glam::DVec4;
    let d = tempfile::tempdir().unwrap();
    let cfg = tiny(d.path(), 5);
    generate(&cfg, &|_| {}).unwrap();
    let nusc = NuScenes::open(d.path(), "v1.0-synth").unwrap();
    let mut p = PipelineConfig { pair: true, lidar_depth: true, ..PipelineConfig::default() };
    p.image.final_size = [128, 64];
    p.bev.enabled = true;
    let batch = build_batch(&nusc, &p, &[1], 3, 0, 0).unwrap();
    let raw = lidar_in_bev(&nusc, &nusc.samples[1].lidar).unwrap();
    assert!(raw.len() > 10_000);
    let off = build_batch(&nusc, &PipelineConfig { lidar_depth: false, ..p.clone() }, &[1], 3, 0, 0).unwrap();
    assert!(off.views[0].lidar_depth.is_empty());
    let mut per_view = Vec::new();
    for view in &batch.views {
        let rig = &view.rigs[0];
        let pts = &view.lidar_depth[0];
        assert_eq!(pts.len(), rig.cameras.len());
        let mut total = 0;
        for (cam, seen) in rig.cameras.iter().zip(pts) {
            let back = cam.bev_to_image.inverse();
            let unaug = rig.bev_aug_matrix.inverse();
            for q in seen.iter().step_by(7) {
                let (u, v, dd) = (q[0] as f64, q[1] as f64, q[2] as f64);
                assert!(u >= 0.0 && v >= 0.0 && u < cam.image_size[0] as f64 && v < cam.image_size[1] as f64 && dd > 0.0, "{q:?}");
                let a = back * DVec4::new(u * dd, v * dd, dd, 1.0);
                let r = unaug.transform_point3(a.truncate());
                let nearest = raw.iter().map(|p| p.distance(r)).fold(f64::INFINITY, f64::min);
                assert!(nearest < 2e-3 * (1.0 + dd), "point {q:?} lifts to {r:?}, {nearest} m from the nearest lidar point");
            }
            // every raw point in front of this camera and inside its image is carried
            let expect = raw
                .iter()
                .filter(|p| {
                    let (pix, dd) = cam.project(rig.bev_aug_matrix.transform_point3(**p));
                    dd > 1e-3 && pix.x >= 0.0 && pix.y >= 0.0 && pix.x < cam.image_size[0] as f64 && pix.y < cam.image_size[1] as f64
                })
                .count();
            assert_eq!(seen.len(), expect);
            total += seen.len();
        }
        assert!(total > 1000, "{total} points in the six cameras");
        per_view.push(pts.clone());
    }
    assert_ne!(per_view[0], per_view[1], "the two views' image augmentations differ");
}
