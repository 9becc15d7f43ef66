//! Small hand-made nuScenes datasets for tests (of this crate and the crates above it).
//!
//! [`TinyWorld`] writes a complete, valid version folder: every table with the full schema,
//! `splits.json` (`tiny_train` = all scenes but the last, `tiny_val` = the last), a map
//! placeholder and, optionally, sensor files (plain JPEGs and small lidar sweeps). The ego
//! drives along +x of its log at a constant speed; objects of several categories (detection
//! classes, a bicycle rack, an animal) move at constant velocities. Nothing is random: every
//! value follows from the spec, so tests can state exact expectations.

use crate::error::{DataError, Result};
use crate::geometry::quat_from_yaw;
use crate::index::{CAMERAS, LIDAR};
use crate::tables::*;
use crate::token::Token;
use glam::DQuat;
use std::path::{Path, PathBuf};

/// An object of a [`TinyWorld`]: category, start position (global), velocity, size, yaw.
#[derive(Debug, Clone)]
pub struct TinyObject {
    /// nuScenes category name, e.g. `vehicle.car`.
    pub category: &'static str,
    /// Attribute name or `""`.
    pub attribute: &'static str,
    /// Global centre at the first sample.
    pub start: [f64; 3],
    /// Global velocity (m/s), constant.
    pub velocity: [f64; 2],
    /// `[w, l, h]`.
    pub size: [f64; 3],
    /// Global yaw.
    pub yaw: f64,
    /// Lidar points to record.
    pub num_lidar_pts: i64,
}

/// A tiny dataset description.
#[derive(Debug, Clone)]
pub struct TinyWorld {
    /// Number of scenes.
    pub scenes: usize,
    /// Key frames per scene (2 Hz).
    pub samples_per_scene: usize,
    /// Ego speed along +x, m/s.
    pub ego_speed: f64,
    /// Image size of every camera.
    pub image_size: (u32, u32),
    /// Objects, present in every sample of every scene (positions relative to each scene's
    /// start).
    pub objects: Vec<TinyObject>,
    /// Also write sensor files (JPEG images, lidar `.pcd.bin`).
    pub sensor_files: bool,
    /// Non-key-frame readings (sweeps) per channel between two key frames, with their own ego
    /// poses (real nuScenes has ~5 per camera and ~9 for the lidar); tables only.
    pub sweeps: usize,
}

impl Default for TinyWorld {
    fn default() -> Self {
        let obj = |category, attribute, start: [f64; 3], velocity, size, yaw, pts| TinyObject {
            category,
            attribute,
            start,
            velocity,
            size,
            yaw,
            num_lidar_pts: pts,
        };
        TinyWorld {
            scenes: 2,
            samples_per_scene: 3,
            ego_speed: 5.0,
            image_size: (160, 90),
            objects: vec![
                obj("vehicle.car", "vehicle.moving", [15.0, 3.0, 0.9], [4.0, 0.0], [1.9, 4.5, 1.7], 0.0, 120),
                obj("vehicle.car", "vehicle.parked", [8.0, -6.0, 0.9], [0.0, 0.0], [1.9, 4.4, 1.6], 1.2, 0),
                obj("human.pedestrian.adult", "pedestrian.moving", [-6.0, 4.0, 0.9], [0.0, 1.2], [0.7, 0.7, 1.8], 1.57, 15),
                obj("movable_object.barrier", "", [20.0, -4.0, 0.5], [0.0, 0.0], [2.5, 0.5, 1.0], 0.3, 8),
                obj("vehicle.bicycle", "cycle.without_rider", [-10.0, -5.0, 0.6], [0.0, 0.0], [0.6, 1.7, 1.2], 0.0, 4),
                obj("static_object.bicycle_rack", "", [-10.0, -5.0, 0.6], [0.0, 0.0], [2.0, 4.0, 1.5], 0.0, 30),
                obj("animal", "", [30.0, 8.0, 0.3], [0.0, 0.0], [0.4, 0.8, 0.5], 0.0, 3),
            ],
            sensor_files: false,
            sweeps: 0,
        }
    }
}

impl TinyWorld {
    /// A world with the table sizes of real v1.0-trainval (850 scenes x 40 samples, 34
    /// objects per sample ~ 1.16 M annotations, 9 sweeps per channel ~ 2.4 M sample_data and
    /// ego poses), for scale tests of the reader. Tables only.
    pub fn trainval_scale() -> TinyWorld {
        let base = TinyWorld::default().objects;
        let mut objects = Vec::new();
        for i in 0..34 {
            let mut o = base[i % base.len()].clone();
            o.start[0] += 3.0 * (i / base.len()) as f64;
            o.start[1] += 1.5 * (i / base.len()) as f64;
            objects.push(o);
        }
        TinyWorld { scenes: 850, samples_per_scene: 40, objects, sweeps: 9, ..TinyWorld::default() }
    }
}

/// Camera mounting of the tiny rig: (channel, x, y, z, yaw of the optical axis in degrees,
/// horizontal focal length at 1600 px width).
const RIG: [(&str, f64, f64, f64, f64, f64); 6] = [
    ("CAM_FRONT", 1.70, 0.0, 1.51, 0.0, 1266.0),
    ("CAM_FRONT_RIGHT", 1.55, -0.49, 1.50, -55.0, 1260.0),
    ("CAM_FRONT_LEFT", 1.52, 0.49, 1.51, 55.0, 1272.0),
    ("CAM_BACK", 0.03, 0.0, 1.57, 180.0, 809.0),
    ("CAM_BACK_LEFT", 1.04, 0.48, 1.56, 110.0, 1256.0),
    ("CAM_BACK_RIGHT", 1.04, -0.48, 1.56, -110.0, 1259.0),
];

/// The rotation camera -> ego for a camera looking along ego yaw `yaw_deg` (camera z forward,
/// x right, y down).
pub fn camera_rotation(yaw_deg: f64) -> DQuat {
    // Base: camera z -> ego x, camera x -> ego -y, camera y -> ego -z.
    let base = DQuat::from_mat3(&glam::DMat3::from_cols(
        glam::DVec3::new(0.0, -1.0, 0.0),
        glam::DVec3::new(0.0, 0.0, -1.0),
        glam::DVec3::new(1.0, 0.0, 0.0),
    ));
    (quat_from_yaw(yaw_deg.to_radians()) * base).normalize()
}

/// What [`TinyWorld::write`] wrote.
#[derive(Debug, Clone)]
pub struct Written {
    /// DATAROOT.
    pub dataroot: PathBuf,
    /// Version folder name.
    pub version: String,
    /// Sample tokens in table order.
    pub samples: Vec<Token>,
    /// Annotation tokens in table order.
    pub annotations: Vec<Token>,
}

fn tok(kind: &str, i: impl std::fmt::Display) -> Token {
    Token::from_name(&format!("tiny/{kind}/{i}"))
}

fn write_json<T: serde::Serialize>(dir: &Path, name: &str, rows: &T) -> Result<()> {
    let path = dir.join(format!("{name}.json"));
    let f = std::fs::File::create(&path).map_err(|e| DataError::io(&path, e))?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
    serde_json::to_writer_pretty(&mut w, rows)
        .map_err(|e| DataError::Argument(format!("writing {}: {e}", path.display())))?;
    std::io::Write::flush(&mut w).map_err(|e| DataError::io(&path, e))
}

impl TinyWorld {
    /// Writes the dataset to `DATAROOT/VERSION`.
    pub fn write(&self, dataroot: &Path, version: &str) -> Result<Written> {
        let dir = dataroot.join(version);
        std::fs::create_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
        let (w, h) = self.image_size;
        let scale = w as f64 / 1600.0;

        let mut categories = Vec::new();
        for (i, o) in self.objects.iter().enumerate() {
            if !categories.iter().any(|c: &CategoryRecord| c.name == o.category) {
                categories.push(CategoryRecord {
                    token: tok("category", o.category),
                    name: o.category.to_string(),
                    description: format!("tiny category {i}"),
                    index: None,
                });
            }
        }
        let attributes: Vec<AttributeRecord> = crate::boxes::ATTRIBUTE_NAMES
            .iter()
            .map(|a| AttributeRecord { token: tok("attribute", a), name: a.to_string(), description: String::new() })
            .collect();
        let mut sensors = Vec::new();
        let mut calibs = Vec::new();
        for (c, x, y, z, yaw, f) in RIG {
            sensors.push(SensorRecord { token: tok("sensor", c), channel: c.into(), modality: "camera".into() });
            let fx = f * scale;
            calibs.push(CalibratedSensorRecord {
                token: tok("calib", c),
                sensor_token: tok("sensor", c),
                translation: [x, y, z],
                rotation: crate::geometry::quat_to_wxyz(camera_rotation(yaw)),
                camera_intrinsic: vec![vec![fx, 0.0, w as f64 / 2.0], vec![0.0, fx, h as f64 / 2.0], vec![0.0, 0.0, 1.0]],
            });
        }
        sensors.push(SensorRecord { token: tok("sensor", LIDAR), channel: LIDAR.into(), modality: "lidar".into() });
        calibs.push(CalibratedSensorRecord {
            token: tok("calib", LIDAR),
            sensor_token: tok("sensor", LIDAR),
            translation: [0.94, 0.0, 1.84],
            rotation: crate::geometry::quat_to_wxyz(quat_from_yaw(-std::f64::consts::FRAC_PI_2)),
            camera_intrinsic: vec![],
        });

        let mut logs = Vec::new();
        let mut scenes = Vec::new();
        let mut samples = Vec::new();
        let mut sample_data = Vec::new();
        let mut ego_poses = Vec::new();
        let mut instances = Vec::new();
        let mut anns = Vec::new();
        let mut written = Written {
            dataroot: dataroot.to_path_buf(),
            version: version.to_string(),
            samples: vec![],
            annotations: vec![],
        };
        for sc in 0..self.scenes {
            logs.push(LogRecord {
                token: tok("log", sc),
                logfile: format!("tiny-log-{sc}"),
                vehicle: "tiny".into(),
                date_captured: "2026-01-01".into(),
                location: "tiny-town".into(),
            });
            let k = self.samples_per_scene;
            let stok = |j: usize| tok("sample", format!("{sc}/{j}"));
            let origin = [1000.0 * sc as f64 + 300.0, 500.0, 0.0];
            for j in 0..k {
                let t = 1_600_000_000_000_000i64 + (sc as i64) * 100_000_000 + (j as i64) * 500_000;
                let ego_x = origin[0] + self.ego_speed * 0.5 * j as f64;
                samples.push(SampleRecord {
                    token: stok(j),
                    timestamp: t,
                    prev: (j > 0).then(|| stok(j - 1)),
                    next: (j + 1 < k).then(|| stok(j + 1)),
                    scene_token: tok("scene", sc),
                });
                written.samples.push(stok(j));
                for (ci, ch) in CAMERAS.iter().chain([LIDAR].iter()).enumerate() {
                    // Cameras fire a few ms after the lidar; their ego has moved on.
                    let dt_us = if *ch == LIDAR { 0 } else { 8_000 + 6_000 * ci as i64 };
                    let ts = t + dt_us;
                    let ex = ego_x + self.ego_speed * dt_us as f64 * 1e-6;
                    let ptok = tok("ego", format!("{sc}/{j}/{ch}"));
                    ego_poses.push(EgoPoseRecord { token: ptok, timestamp: ts, rotation: [1.0, 0.0, 0.0, 0.0], translation: [ex, origin[1], 0.0] });
                    let is_cam = *ch != LIDAR;
                    let filename = if is_cam {
                        format!("samples/{ch}/tiny__{ch}__{ts}.jpg")
                    } else {
                        format!("samples/{ch}/tiny__{ch}__{ts}.pcd.bin")
                    };
                    let sd = |jj: usize| tok("sd", format!("{sc}/{jj}/{ch}"));
                    // Sweeps after this key frame belong to the next sample, as in nuScenes.
                    let sweep = |jj: usize, q: usize| tok("sweep", format!("{sc}/{jj}/{ch}/{q}"));
                    if j + 1 < k {
                        for q in 0..self.sweeps {
                            let sts = ts + (q as i64 + 1) * 500_000 / (self.sweeps as i64 + 1);
                            let stok2 = tok("ego-sweep", format!("{sc}/{j}/{ch}/{q}"));
                            let sx = ego_x + self.ego_speed * (sts - t) as f64 * 1e-6;
                            ego_poses.push(EgoPoseRecord { token: stok2, timestamp: sts, rotation: [1.0, 0.0, 0.0, 0.0], translation: [sx, origin[1], 0.0] });
                            sample_data.push(SampleDataRecord {
                                token: sweep(j, q),
                                sample_token: stok(j + 1),
                                ego_pose_token: stok2,
                                calibrated_sensor_token: tok("calib", ch),
                                timestamp: sts,
                                fileformat: if is_cam { "jpg".into() } else { "pcd".into() },
                                is_key_frame: false,
                                height: if is_cam { h } else { 0 },
                                width: if is_cam { w } else { 0 },
                                filename: format!("sweeps/{ch}/tiny__{ch}__{sts}.bin"),
                                prev: Some(if q == 0 { sd(j) } else { sweep(j, q - 1) }),
                                next: Some(if q + 1 == self.sweeps { sd(j + 1) } else { sweep(j, q + 1) }),
                            });
                        }
                    }
                    let key_prev = if j == 0 { None } else if self.sweeps > 0 { Some(sweep(j - 1, self.sweeps - 1)) } else { Some(sd(j - 1)) };
                    let key_next = if j + 1 >= k { None } else if self.sweeps > 0 { Some(sweep(j, 0)) } else { Some(sd(j + 1)) };
                    sample_data.push(SampleDataRecord {
                        token: sd(j),
                        sample_token: stok(j),
                        ego_pose_token: ptok,
                        calibrated_sensor_token: tok("calib", ch),
                        timestamp: ts,
                        fileformat: if is_cam { "jpg".into() } else { "pcd".into() },
                        is_key_frame: true,
                        height: if is_cam { h } else { 0 },
                        width: if is_cam { w } else { 0 },
                        filename,
                        prev: key_prev,
                        next: key_next,
                    });
                }
            }
            scenes.push(SceneRecord {
                token: tok("scene", sc),
                log_token: tok("log", sc),
                nbr_samples: k as u32,
                first_sample_token: stok(0),
                last_sample_token: stok(k - 1),
                name: format!("scene-{:04}", sc + 1),
                description: format!("tiny scene {sc}"),
            });
            for (oi, o) in self.objects.iter().enumerate() {
                let itok = tok("instance", format!("{sc}/{oi}"));
                let atok = |j: usize| tok("ann", format!("{sc}/{oi}/{j}"));
                instances.push(InstanceRecord {
                    token: itok,
                    category_token: tok("category", o.category),
                    nbr_annotations: k as u32,
                    first_annotation_token: atok(0),
                    last_annotation_token: atok(k - 1),
                });
                for j in 0..k {
                    let tt = 0.5 * j as f64;
                    anns.push(SampleAnnotationRecord {
                        token: atok(j),
                        sample_token: stok(j),
                        instance_token: itok,
                        visibility_token: "4".into(),
                        attribute_tokens: if o.attribute.is_empty() { vec![] } else { vec![tok("attribute", o.attribute)] },
                        translation: [
                            origin[0] + o.start[0] + o.velocity[0] * tt,
                            origin[1] + o.start[1] + o.velocity[1] * tt,
                            o.start[2],
                        ],
                        size: o.size,
                        rotation: crate::geometry::quat_to_wxyz(quat_from_yaw(o.yaw)),
                        prev: (j > 0).then(|| atok(j - 1)),
                        next: (j + 1 < k).then(|| atok(j + 1)),
                        num_lidar_pts: o.num_lidar_pts,
                        num_radar_pts: 0,
                    });
                    written.annotations.push(atok(j));
                }
            }
        }
        let maps = vec![MapRecord {
            token: tok("map", 0),
            log_tokens: logs.iter().map(|l| l.token).collect(),
            category: "semantic_prior".into(),
            filename: "maps/tiny-map.png".into(),
        }];
        write_json(&dir, "category", &categories)?;
        write_json(&dir, "attribute", &attributes)?;
        write_json(&dir, "visibility", &visibility_table())?;
        write_json(&dir, "sensor", &sensors)?;
        write_json(&dir, "calibrated_sensor", &calibs)?;
        write_json(&dir, "log", &logs)?;
        write_json(&dir, "scene", &scenes)?;
        write_json(&dir, "sample", &samples)?;
        write_json(&dir, "sample_data", &sample_data)?;
        write_json(&dir, "ego_pose", &ego_poses)?;
        write_json(&dir, "instance", &instances)?;
        write_json(&dir, "sample_annotation", &anns)?;
        write_json(&dir, "map", &maps)?;
        let names: Vec<String> = scenes.iter().map(|s| s.name.clone()).collect();
        let (train, val) = names.split_at(names.len().saturating_sub(1));
        let splits = serde_json::json!({ "tiny_train": train, "tiny_val": val });
        write_json(&dir, "splits", &splits)?;
        let maps_dir = dataroot.join("maps");
        std::fs::create_dir_all(&maps_dir).map_err(|e| DataError::io(&maps_dir, e))?;
        let map_path = maps_dir.join("tiny-map.png");
        std::fs::write(&map_path, b"").map_err(|e| DataError::io(&map_path, e))?;
        if self.sensor_files {
            let keys: Vec<SampleDataRecord> = sample_data.into_iter().filter(|s| s.is_key_frame).collect();
            self.write_sensor_files(dataroot, &keys)?;
        }
        Ok(written)
    }

    fn write_sensor_files(&self, dataroot: &Path, sample_data: &[SampleDataRecord]) -> Result<()> {
        let (w, h) = self.image_size;
        for sd in sample_data {
            let path = dataroot.join(&sd.filename);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
            }
            if sd.fileformat == "jpg" {
                let seed = (sd.token.0 & 0xff) as u8;
                let img = image::RgbImage::from_fn(w, h, |x, y| {
                    image::Rgb([(x as u8).wrapping_add(seed), (y as u8).wrapping_mul(2), 128])
                });
                img.save_with_format(&path, image::ImageFormat::Jpeg)
                    .map_err(|e| DataError::Argument(format!("{}: {e}", path.display())))?;
            } else {
                // 64 points on a ring around the sensor: x, y, z, intensity, ring.
                let mut bytes = Vec::with_capacity(64 * 20);
                for i in 0..64 {
                    let a = i as f32 / 64.0 * std::f32::consts::TAU;
                    for v in [10.0 * a.cos(), 10.0 * a.sin(), -1.8, 50.0, (i % 32) as f32] {
                        bytes.extend_from_slice(&v.to_le_bytes());
                    }
                }
                std::fs::write(&path, bytes).map_err(|e| DataError::io(&path, e))?;
            }
        }
        Ok(())
    }
}
