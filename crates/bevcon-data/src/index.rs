//! The index of one nuScenes version folder, built in one streaming pass over its tables and
//! cached on disk.
//!
//! Each table file is read once, record by record (a serde sequence visitor over a buffered
//! reader), and only what the index keeps is stored: key-frame sample_data of the six cameras
//! and `LIDAR_TOP`, the ego poses they reference, and every sample, annotation, instance,
//! scene, log, category and attribute. Sweeps and radar readings are read past. Every record
//! is validated as it streams; problems (dangling tokens, missing key frames, broken chains)
//! are collected, so [`crate::check`] can report them all at once.
//!
//! Order is the tables' order: `samples` in `sample.json` order and each sample's
//! `annotations` in `sample_annotation.json` order — the order the devkit's evaluation walks,
//! which its tie-breaking depends on.

use crate::boxes::{BevBox, DetectionClass};
use crate::error::{DataError, Problem, Result};
use crate::geometry::{devkit_box_2d, box_in_image_any, Box2d, NuBox, Pose};
use crate::splits;
use crate::token::{OptToken, Token};
use glam::{DMat3, DMat4, DVec3};
use serde::de::{DeserializeOwned, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize};
use std::collections::{HashMap, HashSet};
use std::fs::File;
use std::io::BufReader;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

/// The six cameras, in the canonical order used for every per-camera array of bevcon.
pub const CAMERAS: [&str; 6] = [
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
];

/// The lidar channel whose key frame defines a sample's BEV frame.
pub const LIDAR: &str = "LIDAR_TOP";

/// A category (`vehicle.car`, ...).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Category {
    /// Record token.
    pub token: Token,
    /// Category name.
    pub name: String,
    /// Description.
    pub description: String,
}

/// An attribute (`vehicle.moving`, ...).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attribute {
    /// Record token.
    pub token: Token,
    /// Attribute name.
    pub name: String,
    /// Description.
    pub description: String,
}

/// A log (one drive).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Log {
    /// Record token.
    pub token: Token,
    /// Log file name.
    pub logfile: String,
    /// Vehicle name.
    pub vehicle: String,
    /// Capture date.
    pub date_captured: String,
    /// Location (map name).
    pub location: String,
}

/// A scene with its samples in temporal order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Record token.
    pub token: Token,
    /// `scene-0001`, ...
    pub name: String,
    /// Description.
    pub description: String,
    /// Index into [`NuScenes::logs`].
    pub log: usize,
    /// Indices into [`NuScenes::samples`], first to last (following `next`).
    pub samples: Vec<usize>,
}

/// A tracked object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    /// Record token.
    pub token: Token,
    /// Index into [`NuScenes::categories`].
    pub category: usize,
    /// `nbr_annotations` as recorded.
    pub nbr_annotations: u32,
    /// First annotation token.
    pub first_annotation: Token,
    /// Last annotation token.
    pub last_annotation: Token,
}

/// A key-frame sensor reading with its calibration and ego pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorFrame {
    /// sample_data token.
    pub token: Token,
    /// Channel, e.g. `CAM_FRONT` or `LIDAR_TOP`.
    pub channel: String,
    /// Path relative to DATAROOT.
    pub filename: String,
    /// Microseconds.
    pub timestamp: i64,
    /// calibrated_sensor: sensor -> ego.
    pub sensor_to_ego: Pose,
    /// ego_pose at this reading's own timestamp: ego -> global.
    pub ego_pose: Pose,
    /// calibrated_sensor token.
    pub calibrated_sensor_token: Token,
    /// ego_pose token.
    pub ego_pose_token: Token,
}

/// A camera key frame: the sensor frame plus image size and intrinsics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraFrame {
    /// The reading.
    pub frame: SensorFrame,
    /// Index into [`CAMERAS`].
    pub camera: usize,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// 3x3 intrinsics (undistorted images).
    pub intrinsic: DMat3,
}

impl CameraFrame {
    /// Camera -> global at the camera's timestamp.
    pub fn camera_to_global(&self) -> Pose {
        self.frame.ego_pose.compose(&self.frame.sensor_to_ego)
    }

    /// Camera -> BEV frame, given the sample's BEV frame -> global transform
    /// ([`Sample::bev_to_global`]).
    pub fn camera_to_bev(&self, bev_to_global: &Pose) -> Pose {
        bev_to_global.inverse().compose(&self.camera_to_global())
    }

    /// The 4x4 BEV-frame -> image matrix: `K4 * inverse(camera_to_bev)`, with `K4` the
    /// intrinsics padded to 4x4. A BEV point `(x, y, z, 1)` maps to `(u*d, v*d, d, 1)`.
    pub fn bev_to_image(&self, bev_to_global: &Pose) -> DMat4 {
        let k4 = DMat4::from_mat3(self.intrinsic);
        k4 * self.camera_to_bev(bev_to_global).inverse().matrix()
    }

    /// A global box in this camera's frame, moved as the devkit moves it: through the ego pose
    /// at the camera's own timestamp, then the calibration.
    pub fn global_box_in_camera(&self, global: &NuBox) -> NuBox {
        global.to_child_frame(&self.frame.ego_pose).to_child_frame(&self.frame.sensor_to_ego)
    }

    /// The devkit's 2D box of a global box in this image (see
    /// [`crate::geometry::devkit_box_2d`]; the canvas is this image's real size).
    pub fn box_2d(&self, global: &NuBox) -> Option<Box2d> {
        let c = self.global_box_in_camera(global).corners();
        devkit_box_2d(&c, &self.intrinsic, self.width as f64, self.height as f64, 0.0)
    }

    /// The devkit's "box in image" test, visibility ANY.
    pub fn box_in_image(&self, global: &NuBox) -> bool {
        let c = self.global_box_in_camera(global).corners();
        box_in_image_any(&c, &self.intrinsic, self.width as f64, self.height as f64)
    }
}

/// A key-frame sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Record token.
    pub token: Token,
    /// Index into [`NuScenes::scenes`].
    pub scene: usize,
    /// Microseconds.
    pub timestamp: i64,
    /// Previous sample of the scene.
    pub prev: Option<Token>,
    /// Next sample of the scene.
    pub next: Option<Token>,
    /// The LIDAR_TOP key frame (its ego pose defines the BEV frame).
    pub lidar: SensorFrame,
    /// The camera key frames present, in [`CAMERAS`] order.
    pub cameras: Vec<CameraFrame>,
    /// Indices into [`NuScenes::annotations`], in table order.
    pub annotations: Vec<usize>,
}

impl Sample {
    /// The BEV frame -> global transform: the ego pose of the LIDAR_TOP key frame.
    pub fn bev_to_global(&self) -> Pose {
        self.lidar.ego_pose
    }

    /// The camera frame of channel `CAMERAS[camera]`, if present.
    pub fn camera(&self, camera: usize) -> Option<&CameraFrame> {
        self.cameras.iter().find(|c| c.camera == camera)
    }
}

/// A 3D box annotation (global frame), with derived fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Annotation {
    /// Record token.
    pub token: Token,
    /// Index into [`NuScenes::samples`].
    pub sample: usize,
    /// Index into [`NuScenes::instances`].
    pub instance: usize,
    /// Index into [`NuScenes::categories`] (the instance's category).
    pub category: usize,
    /// The devkit's detection class of the category, if any.
    pub detection: Option<DetectionClass>,
    /// Indices into [`NuScenes::attributes`].
    pub attributes: Vec<usize>,
    /// Visibility bin 1..4 (`visibility_token`), `None` when empty.
    pub visibility: Option<u8>,
    /// Centre, global frame (raw values).
    pub translation: [f64; 3],
    /// `[w, l, h]` (raw values).
    pub size: [f64; 3],
    /// `[w, x, y, z]` (raw values).
    pub rotation: [f64; 4],
    /// Previous annotation of the instance.
    pub prev: Option<Token>,
    /// Next annotation of the instance.
    pub next: Option<Token>,
    /// Lidar points inside the box.
    pub num_lidar_pts: i64,
    /// Radar points inside the box.
    pub num_radar_pts: i64,
    /// The devkit's `box_velocity`, global frame, m/s; NaN when undefined.
    pub velocity: [f64; 3],
}

impl Annotation {
    /// The global box (centre, size, rotation, velocity).
    pub fn global_box(&self) -> NuBox {
        NuBox {
            center: DVec3::from_array(self.translation),
            wlh: DVec3::from_array(self.size),
            rotation: crate::geometry::quat_from_wxyz(self.rotation),
            velocity: DVec3::from_array(self.velocity),
        }
    }

    /// The box in its sample's BEV frame.
    pub fn bev_box(&self, sample: &Sample) -> BevBox {
        BevBox::from_global(&self.global_box(), &sample.bev_to_global())
    }
}

/// A map record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapInfo {
    /// Record token.
    pub token: Token,
    /// Logs it covers.
    pub log_tokens: Vec<Token>,
    /// Map category.
    pub category: String,
    /// Path relative to DATAROOT.
    pub filename: String,
}

/// The index of one dataset version. Build it with [`NuScenes::open`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NuScenes {
    /// DATAROOT (set when opened; not cached).
    #[serde(skip)]
    pub dataroot: PathBuf,
    /// Version folder name, e.g. `v1.0-trainval`.
    pub version: String,
    /// Categories, table order.
    pub categories: Vec<Category>,
    /// Attributes, table order.
    pub attributes: Vec<Attribute>,
    /// Logs, table order.
    pub logs: Vec<Log>,
    /// Scenes, table order.
    pub scenes: Vec<Scene>,
    /// Samples, table order.
    pub samples: Vec<Sample>,
    /// Instances, table order.
    pub instances: Vec<Instance>,
    /// Annotations, table order.
    pub annotations: Vec<Annotation>,
    /// Maps, table order.
    pub maps: Vec<MapInfo>,
    #[serde(skip)]
    sample_by_token: HashMap<Token, usize>,
    #[serde(skip)]
    annotation_by_token: HashMap<Token, usize>,
}

/// How to open a dataset.
#[derive(Debug, Clone)]
pub struct OpenOptions {
    /// Read and write the on-disk index cache (default true).
    pub use_cache: bool,
    /// Where the cache lives; default `DATAROOT/VERSION/.bevcon-index.bin`, or the system temp
    /// directory when the version folder is not writable.
    pub cache_path: Option<PathBuf>,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions { use_cache: true, cache_path: None }
    }
}

impl NuScenes {
    /// Opens `DATAROOT/VERSION`: loads the cached index if it is current, else builds it in
    /// one streaming pass and caches it. Any problem in the tables is an error
    /// ([`DataError::Invalid`] lists them all). Sensor files are not touched.
    pub fn open(dataroot: impl AsRef<Path>, version: &str) -> Result<NuScenes> {
        Self::open_with(dataroot, version, &OpenOptions::default())
    }

    /// [`NuScenes::open`] with options.
    pub fn open_with(dataroot: impl AsRef<Path>, version: &str, opts: &OpenOptions) -> Result<NuScenes> {
        let dataroot = dataroot.as_ref().to_path_buf();
        let dir = dataroot.join(version);
        if !dir.is_dir() {
            return Err(DataError::MissingTable {
                path: dir.join("sample.json"),
                table: "sample",
            });
        }
        if opts.use_cache {
            let fingerprint = crate::cache::fingerprint(&dir)?;
            let cache_path = opts.cache_path.clone().unwrap_or_else(|| crate::cache::default_path(&dir));
            if let Some(mut n) = crate::cache::load(&cache_path, &fingerprint) {
                n.dataroot = dataroot;
                n.rebuild_lookups();
                return Ok(n);
            }
            let n = Self::build_strict(&dataroot, version)?;
            crate::cache::store(&cache_path, &dir, &fingerprint, &n);
            Ok(n)
        } else {
            Self::build_strict(&dataroot, version)
        }
    }

    fn build_strict(dataroot: &Path, version: &str) -> Result<NuScenes> {
        let (index, problems) = build(dataroot, version, false)?;
        if problems.is_empty() {
            Ok(index)
        } else {
            Err(DataError::Invalid { version: version.to_string(), problems })
        }
    }

    /// The version folder, `DATAROOT/VERSION`.
    pub fn version_dir(&self) -> PathBuf {
        self.dataroot.join(&self.version)
    }

    /// The index of a sample token.
    pub fn sample_index(&self, token: Token) -> Option<usize> {
        self.sample_by_token.get(&token).copied()
    }

    /// The index of an annotation token.
    pub fn annotation_index(&self, token: Token) -> Option<usize> {
        self.annotation_by_token.get(&token).copied()
    }

    /// The scene names of a split (the devkit's rules, see [`crate::splits`]).
    pub fn split_scene_names(&self, split: &str) -> Result<Vec<String>> {
        splits::scene_names(split, &self.version, &self.version_dir())
    }

    /// The samples of a split, as indices into [`NuScenes::samples`] in table order (the
    /// devkit's order). A split naming scenes absent from this version simply has fewer
    /// samples, as in the devkit.
    pub fn split_samples(&self, split: &str) -> Result<Vec<usize>> {
        let names: HashSet<String> = self.split_scene_names(split)?.into_iter().collect();
        Ok((0..self.samples.len())
            .filter(|&i| names.contains(&self.scenes[self.samples[i].scene].name))
            .collect())
    }

    /// The name of an annotation's category.
    pub fn category_name(&self, ann: &Annotation) -> &str {
        &self.categories[ann.category].name
    }

    /// Absolute path of a file named relative to DATAROOT.
    pub fn path(&self, relative: &str) -> PathBuf {
        self.dataroot.join(relative)
    }

    pub(crate) fn rebuild_lookups(&mut self) {
        self.sample_by_token = self.samples.iter().enumerate().map(|(i, s)| (s.token, i)).collect();
        self.annotation_by_token =
            self.annotations.iter().enumerate().map(|(i, a)| (a.token, i)).collect();
    }
}

// ---------------------------------------------------------------------------------------------
// Streaming table reader.

/// Streams the records of a JSON array file to `f`, one at a time, with constant memory beyond
/// one record. Returns the number of records.
pub(crate) fn stream_table<T: DeserializeOwned>(path: &Path, mut f: impl FnMut(T)) -> Result<usize> {
    struct SeqVisitor<'a, T, F>(&'a mut F, PhantomData<T>);
    impl<'de, T: DeserializeOwned, F: FnMut(T)> Visitor<'de> for SeqVisitor<'_, T, F> {
        type Value = usize;
        fn expecting(&self, fm: &mut std::fmt::Formatter) -> std::fmt::Result {
            fm.write_str("a JSON array of records")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> std::result::Result<usize, A::Error> {
            let mut n = 0;
            while let Some(x) = seq.next_element::<T>()? {
                (self.0)(x);
                n += 1;
            }
            Ok(n)
        }
    }
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut de = serde_json::Deserializer::from_reader(BufReader::with_capacity(1 << 20, file));
    let json_err = |e: serde_json::Error| DataError::Json { path: path.to_path_buf(), message: e.to_string() };
    let n = de.deserialize_seq(SeqVisitor(&mut f, PhantomData)).map_err(json_err)?;
    de.end().map_err(json_err)?;
    Ok(n)
}

// The reader's own light record types: only the fields the index keeps; unknown fields are
// skipped (real tables may carry more).

#[derive(Deserialize)]
struct RCategory {
    token: Token,
    name: String,
    #[serde(default)]
    description: String,
}
#[derive(Deserialize)]
struct RVisibility {
    token: String,
}
#[derive(Deserialize)]
struct RSensor {
    token: Token,
    channel: String,
    modality: String,
}
#[derive(Deserialize)]
struct RCalibrated {
    token: Token,
    sensor_token: Token,
    translation: [f64; 3],
    rotation: [f64; 4],
    #[serde(default)]
    camera_intrinsic: Vec<Vec<f64>>,
}
#[derive(Deserialize)]
struct RLog {
    token: Token,
    #[serde(default)]
    logfile: String,
    #[serde(default)]
    vehicle: String,
    #[serde(default)]
    date_captured: String,
    #[serde(default)]
    location: String,
}
#[derive(Deserialize)]
struct RScene {
    token: Token,
    log_token: Token,
    #[serde(default)]
    nbr_samples: Option<u32>,
    first_sample_token: Token,
    last_sample_token: Token,
    name: String,
    #[serde(default)]
    description: String,
}
#[derive(Deserialize)]
struct RSample {
    token: Token,
    timestamp: i64,
    prev: OptToken,
    next: OptToken,
    scene_token: Token,
}
#[derive(Deserialize)]
struct RSampleData {
    token: Token,
    sample_token: Token,
    ego_pose_token: Token,
    calibrated_sensor_token: Token,
    timestamp: i64,
    is_key_frame: bool,
    #[serde(default)]
    height: u32,
    #[serde(default)]
    width: u32,
    filename: String,
}
#[derive(Deserialize)]
struct REgoPose {
    token: Token,
    rotation: [f64; 4],
    translation: [f64; 3],
}
#[derive(Deserialize)]
struct RInstance {
    token: Token,
    category_token: Token,
    #[serde(default)]
    nbr_annotations: u32,
    first_annotation_token: OptToken,
    last_annotation_token: OptToken,
}
#[derive(Deserialize)]
struct RAnnotation {
    token: Token,
    sample_token: Token,
    instance_token: Token,
    #[serde(default, deserialize_with = "de_visibility")]
    visibility_token: String,
    attribute_tokens: Vec<Token>,
    translation: [f64; 3],
    size: [f64; 3],
    rotation: [f64; 4],
    prev: OptToken,
    next: OptToken,
    num_lidar_pts: i64,
    num_radar_pts: i64,
}
#[derive(Deserialize)]
struct RMap {
    token: Token,
    log_tokens: Vec<Token>,
    #[serde(default)]
    category: String,
    filename: String,
}

fn de_visibility<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<String, D::Error> {
    Option::<String>::deserialize(d).map(|o| o.unwrap_or_default())
}

// ---------------------------------------------------------------------------------------------
// The builder.

struct Problems {
    dir: PathBuf,
    list: Vec<Problem>,
}

impl Problems {
    fn add(&mut self, table: &str, token: impl ToString, message: impl Into<String>) {
        self.list.push(Problem {
            file: self.dir.join(format!("{table}.json")).display().to_string(),
            token: token.to_string(),
            message: message.into(),
        });
    }
}

/// A key frame read from sample_data, waiting for its ego pose.
struct PendingFrame {
    token: Token,
    sample_token: Token,
    channel: String,
    camera: Option<usize>,
    filename: String,
    timestamp: i64,
    cs: Token,
    ego: Token,
    width: u32,
    height: u32,
}

/// Builds the index. `exhaustive` also validates records the index does not keep (sweeps,
/// radar), as `bevcon data check` does. Returns the index — with whatever could be assembled
/// when there are problems (samples without a LIDAR_TOP key frame are left out) — and every
/// problem found. Errors only for unreadable or malformed table files.
pub(crate) fn build(dataroot: &Path, version: &str, exhaustive: bool) -> Result<(NuScenes, Vec<Problem>)> {
    let dir = dataroot.join(version);
    let table = |name: &'static str| -> Result<PathBuf> {
        let p = dir.join(format!("{name}.json"));
        if p.is_file() {
            Ok(p)
        } else {
            Err(DataError::MissingTable { path: p, table: name })
        }
    };
    let mut pr = Problems { dir: dir.clone(), list: Vec::new() };

    // category, attribute, visibility
    let mut categories = Vec::new();
    stream_table(&table("category")?, |r: RCategory| {
        categories.push(Category { token: r.token, name: r.name, description: r.description })
    })?;
    let category_by = unique_index(&mut pr, "category", categories.iter().map(|c| c.token));
    let mut attributes = Vec::new();
    stream_table(&table("attribute")?, |r: RCategory| {
        attributes.push(Attribute { token: r.token, name: r.name, description: r.description })
    })?;
    let attribute_by = unique_index(&mut pr, "attribute", attributes.iter().map(|c| c.token));
    let mut visibilities = HashSet::new();
    stream_table(&table("visibility")?, |r: RVisibility| {
        visibilities.insert(r.token);
    })?;

    // sensor, calibrated_sensor
    let mut sensors: HashMap<Token, (String, String)> = HashMap::new();
    stream_table(&table("sensor")?, |r: RSensor| {
        sensors.insert(r.token, (r.channel, r.modality));
    })?;
    let mut calibs: HashMap<Token, (Pose, Option<DMat3>, String)> = HashMap::new();
    stream_table(&table("calibrated_sensor")?, |r: RCalibrated| {
        let channel = match sensors.get(&r.sensor_token) {
            Some((c, _)) => c.clone(),
            None => {
                pr.add("calibrated_sensor", r.token, format!("sensor_token {} does not exist", r.sensor_token));
                return;
            }
        };
        let k = if r.camera_intrinsic.len() == 3 && r.camera_intrinsic.iter().all(|row| row.len() == 3) {
            let m = &r.camera_intrinsic;
            // Row-major on disk; glam is column-major.
            Some(DMat3::from_cols(
                DVec3::new(m[0][0], m[1][0], m[2][0]),
                DVec3::new(m[0][1], m[1][1], m[2][1]),
                DVec3::new(m[0][2], m[1][2], m[2][2]),
            ))
        } else {
            None
        };
        calibs.insert(r.token, (Pose::from_nuscenes(r.translation, r.rotation), k, channel));
    })?;

    // log, scene
    let mut logs = Vec::new();
    stream_table(&table("log")?, |r: RLog| {
        logs.push(Log {
            token: r.token,
            logfile: r.logfile,
            vehicle: r.vehicle,
            date_captured: r.date_captured,
            location: r.location,
        })
    })?;
    let log_by = unique_index(&mut pr, "log", logs.iter().map(|l| l.token));
    let mut raw_scenes = Vec::new();
    stream_table(&table("scene")?, |r: RScene| raw_scenes.push(r))?;
    let scene_by = unique_index(&mut pr, "scene", raw_scenes.iter().map(|s| s.token));

    // sample
    let mut raw_samples = Vec::new();
    stream_table(&table("sample")?, |r: RSample| raw_samples.push(r))?;
    let sample_by = unique_index(&mut pr, "sample", raw_samples.iter().map(|s| s.token));
    for s in &raw_samples {
        if !scene_by.contains_key(&s.scene_token) {
            pr.add("sample", s.token, format!("scene_token {} does not exist", s.scene_token));
        }
        for (what, t) in [("prev", s.prev.0), ("next", s.next.0)] {
            if let Some(t) = t {
                if !sample_by.contains_key(&t) {
                    pr.add("sample", s.token, format!("{what} {t} does not exist"));
                }
            }
        }
    }

    // sample_data: keep key frames of the cameras and LIDAR_TOP.
    let mut pending: Vec<PendingFrame> = Vec::new();
    let mut other_ego_tokens: Vec<(Token, Token)> = Vec::new();
    stream_table(&table("sample_data")?, |r: RSampleData| {
        let Some((_, _, channel)) = calibs.get(&r.calibrated_sensor_token) else {
            pr.add("sample_data", r.token, format!("calibrated_sensor_token {} does not exist", r.calibrated_sensor_token));
            return;
        };
        if !sample_by.contains_key(&r.sample_token) {
            pr.add("sample_data", r.token, format!("sample_token {} does not exist", r.sample_token));
            return;
        }
        let camera = CAMERAS.iter().position(|c| c == channel);
        if r.is_key_frame && (camera.is_some() || channel == LIDAR) {
            pending.push(PendingFrame {
                token: r.token,
                sample_token: r.sample_token,
                channel: channel.clone(),
                camera,
                filename: r.filename,
                timestamp: r.timestamp,
                cs: r.calibrated_sensor_token,
                ego: r.ego_pose_token,
                width: r.width,
                height: r.height,
            });
        } else if exhaustive {
            other_ego_tokens.push((r.token, r.ego_pose_token));
        }
    })?;

    // ego_pose: keep the ones the key frames need.
    let needed: HashSet<Token> = pending.iter().map(|p| p.ego).collect();
    let mut poses: HashMap<Token, Pose> = HashMap::with_capacity(needed.len());
    let mut all_poses: HashSet<Token> = HashSet::new();
    stream_table(&table("ego_pose")?, |r: REgoPose| {
        if needed.contains(&r.token) {
            poses.insert(r.token, Pose::from_nuscenes(r.translation, r.rotation));
        }
        if exhaustive {
            all_poses.insert(r.token);
        }
    })?;
    for (sd, ego) in &other_ego_tokens {
        if !all_poses.contains(ego) {
            pr.add("sample_data", sd, format!("ego_pose_token {ego} does not exist"));
        }
    }
    drop(all_poses);

    // Assemble sensor frames per sample.
    let mut lidar_of: Vec<Option<SensorFrame>> = vec![None; raw_samples.len()];
    let mut cams_of: Vec<Vec<CameraFrame>> = vec![Vec::new(); raw_samples.len()];
    for p in pending {
        let Some(&pose) = poses.get(&p.ego) else {
            pr.add("sample_data", p.token, format!("ego_pose_token {} does not exist", p.ego));
            continue;
        };
        let Some((cs_pose, k, _)) = calibs.get(&p.cs) else { continue };
        let Some(&si) = sample_by.get(&p.sample_token) else { continue };
        let frame = SensorFrame {
            token: p.token,
            channel: p.channel,
            filename: p.filename,
            timestamp: p.timestamp,
            sensor_to_ego: *cs_pose,
            ego_pose: pose,
            calibrated_sensor_token: p.cs,
            ego_pose_token: p.ego,
        };
        match p.camera {
            None => {
                if lidar_of[si].is_some() {
                    pr.add("sample_data", frame.token, format!("second LIDAR_TOP key frame of sample {}", p.sample_token));
                }
                lidar_of[si] = Some(frame);
            }
            Some(cam) => {
                let Some(k) = k else {
                    pr.add("calibrated_sensor", p.cs, format!("camera {} has no 3x3 camera_intrinsic", CAMERAS[cam]));
                    continue;
                };
                if cams_of[si].iter().any(|c| c.camera == cam) {
                    pr.add("sample_data", frame.token, format!("second {} key frame of sample {}", CAMERAS[cam], p.sample_token));
                    continue;
                }
                cams_of[si].push(CameraFrame { frame, camera: cam, width: p.width, height: p.height, intrinsic: *k });
            }
        }
    }
    drop(poses);

    // instance
    let mut instances = Vec::new();
    stream_table(&table("instance")?, |r: RInstance| {
        let category = match category_by.get(&r.category_token) {
            Some(&c) => c,
            None => {
                pr.add("instance", r.token, format!("category_token {} does not exist", r.category_token));
                usize::MAX
            }
        };
        instances.push(Instance {
            token: r.token,
            category,
            nbr_annotations: r.nbr_annotations,
            first_annotation: r.first_annotation_token.0.unwrap_or_default(),
            last_annotation: r.last_annotation_token.0.unwrap_or_default(),
        });
    })?;
    let instance_by = unique_index(&mut pr, "instance", instances.iter().map(|i| i.token));

    // sample_annotation
    let mut annotations: Vec<Annotation> = Vec::new();
    let mut anns_of: Vec<Vec<usize>> = vec![Vec::new(); raw_samples.len()];
    // Records left out for a problem already reported: links to them are not reported again.
    let mut dropped: HashSet<Token> = HashSet::new();
    stream_table(&table("sample_annotation")?, |r: RAnnotation| {
        let Some(&si) = sample_by.get(&r.sample_token) else {
            pr.add("sample_annotation", r.token, format!("sample_token {} does not exist", r.sample_token));
            dropped.insert(r.token);
            return;
        };
        let Some(&ii) = instance_by.get(&r.instance_token) else {
            pr.add("sample_annotation", r.token, format!("instance_token {} does not exist", r.instance_token));
            dropped.insert(r.token);
            return;
        };
        let category = instances[ii].category;
        if category == usize::MAX {
            dropped.insert(r.token);
            return;
        }
        let mut attrs = Vec::with_capacity(r.attribute_tokens.len());
        for t in &r.attribute_tokens {
            match attribute_by.get(t) {
                Some(&a) => attrs.push(a),
                None => pr.add("sample_annotation", r.token, format!("attribute token {t} does not exist")),
            }
        }
        let visibility = if r.visibility_token.is_empty() {
            None
        } else {
            if !visibilities.contains(&r.visibility_token) {
                pr.add("sample_annotation", r.token, format!("visibility_token '{}' does not exist", r.visibility_token));
            }
            r.visibility_token.parse::<u8>().ok()
        };
        anns_of[si].push(annotations.len());
        annotations.push(Annotation {
            token: r.token,
            sample: si,
            instance: ii,
            category,
            detection: DetectionClass::from_category(&categories[category].name),
            attributes: attrs,
            visibility,
            translation: r.translation,
            size: r.size,
            rotation: r.rotation,
            prev: r.prev.0,
            next: r.next.0,
            num_lidar_pts: r.num_lidar_pts,
            num_radar_pts: r.num_radar_pts,
            velocity: [f64::NAN; 3],
        });
    })?;
    let ann_by = unique_index(&mut pr, "sample_annotation", annotations.iter().map(|a| a.token));

    // Velocities (the devkit's box_velocity) and chain links.
    let ts: Vec<i64> = raw_samples.iter().map(|s| s.timestamp).collect();
    let mut velocities = Vec::with_capacity(annotations.len());
    for a in &annotations {
        let link = |t: Option<Token>, what: &str, pr: &mut Problems| -> Option<usize> {
            let t = t?;
            let j = ann_by.get(&t).copied();
            if j.is_none() && !dropped.contains(&t) {
                pr.add("sample_annotation", a.token, format!("{what} {t} does not exist"));
            }
            j
        };
        let prev = link(a.prev, "prev", &mut pr);
        let next = link(a.next, "next", &mut pr);
        velocities.push(box_velocity(a, prev.map(|j| &annotations[j]), next.map(|j| &annotations[j]), &ts));
    }
    for (a, v) in annotations.iter_mut().zip(velocities) {
        a.velocity = v;
    }
    for inst in &instances {
        for (what, t) in [("first_annotation_token", inst.first_annotation), ("last_annotation_token", inst.last_annotation)] {
            if !ann_by.contains_key(&t) && !dropped.contains(&t) {
                pr.add("instance", inst.token, format!("{what} {t} does not exist"));
            }
        }
    }

    // map
    let mut maps = Vec::new();
    stream_table(&table("map")?, |r: RMap| {
        for t in &r.log_tokens {
            if !log_by.contains_key(t) {
                pr.add("map", r.token, format!("log token {t} does not exist"));
            }
        }
        maps.push(MapInfo { token: r.token, log_tokens: r.log_tokens, category: r.category, filename: r.filename });
    })?;

    // Scenes with their sample chains.
    let mut scenes = Vec::with_capacity(raw_scenes.len());
    for sc in &raw_scenes {
        let log = match log_by.get(&sc.log_token) {
            Some(&l) => l,
            None => {
                pr.add("scene", sc.token, format!("log_token {} does not exist", sc.log_token));
                usize::MAX
            }
        };
        let mut chain = Vec::new();
        let mut cur = Some(sc.first_sample_token);
        while let Some(t) = cur {
            let Some(&si) = sample_by.get(&t) else {
                pr.add("scene", sc.token, format!("sample {t} of its chain does not exist"));
                break;
            };
            if chain.len() > raw_samples.len() {
                pr.add("scene", sc.token, "sample chain has a cycle");
                break;
            }
            if raw_samples[si].scene_token != sc.token {
                pr.add("sample", t, format!("is in the chain of scene {} but names scene {}", sc.token, raw_samples[si].scene_token));
            }
            chain.push(si);
            cur = raw_samples[si].next.0;
        }
        if chain.last().map(|&i| raw_samples[i].token) != Some(sc.last_sample_token) {
            pr.add("scene", sc.token, "last_sample_token is not the end of the chain from first_sample_token");
        }
        if let Some(n) = sc.nbr_samples {
            if n as usize != chain.len() {
                pr.add("scene", sc.token, format!("nbr_samples is {n} but its chain has {} samples", chain.len()));
            }
        }
        scenes.push(Scene { token: sc.token, name: sc.name.clone(), description: sc.description.clone(), log, samples: chain });
    }

    // Samples.
    let mut samples = Vec::with_capacity(raw_samples.len());
    for ((s, lidar), (mut cams, anns)) in raw_samples.iter().zip(lidar_of).zip(cams_of.into_iter().zip(anns_of)) {
        let Some(lidar) = lidar else {
            pr.add("sample", s.token, "has no LIDAR_TOP key frame (every sample needs one: it defines the ego pose for evaluation and the BEV frame)");
            continue;
        };
        if exhaustive && cams.len() < CAMERAS.len() {
            let missing: Vec<&str> = CAMERAS.iter().enumerate().filter(|(i, _)| !cams.iter().any(|c| c.camera == *i)).map(|(_, c)| *c).collect();
            pr.add("sample", s.token, format!("has no key frame of {}", missing.join(", ")));
        }
        cams.sort_by_key(|c| c.camera);
        let Some(&scene) = scene_by.get(&s.scene_token) else {
            continue;
        };
        samples.push(Sample {
            token: s.token,
            scene,
            timestamp: s.timestamp,
            prev: s.prev.0,
            next: s.next.0,
            lidar,
            cameras: cams,
            annotations: anns,
        });
    }
    if samples.is_empty() && pr.list.is_empty() {
        pr.add("sample", "", "the dataset has no samples");
    }

    // Samples skipped above (no lidar, unknown scene) shift indices: remap annotations and
    // scene chains through the sample tokens, dropping what refers to a skipped sample.
    if samples.len() != raw_samples.len() {
        let kept: HashMap<Token, usize> = samples.iter().enumerate().map(|(i, s)| (s.token, i)).collect();
        let old_to_new: Vec<Option<usize>> = raw_samples.iter().map(|s| kept.get(&s.token).copied()).collect();
        let mut remap = vec![None; annotations.len()];
        let mut kept_anns = Vec::with_capacity(annotations.len());
        for (i, mut a) in annotations.into_iter().enumerate() {
            if let Some(ns) = old_to_new[a.sample] {
                a.sample = ns;
                remap[i] = Some(kept_anns.len());
                kept_anns.push(a);
            }
        }
        annotations = kept_anns;
        for s in samples.iter_mut() {
            s.annotations = s.annotations.iter().filter_map(|&a| remap[a]).collect();
        }
        for sc in scenes.iter_mut() {
            sc.samples = sc.samples.iter().filter_map(|&i| old_to_new[i]).collect();
        }
    }
    let index = {
        let mut n = NuScenes {
            dataroot: dataroot.to_path_buf(),
            version: version.to_string(),
            categories,
            attributes,
            logs,
            scenes,
            samples,
            instances,
            annotations,
            maps,
            sample_by_token: HashMap::new(),
            annotation_by_token: HashMap::new(),
        };
        n.rebuild_lookups();
        n
    };
    Ok((index, pr.list))
}

/// Token -> position, reporting duplicates.
fn unique_index(pr: &mut Problems, table: &str, tokens: impl Iterator<Item = Token>) -> HashMap<Token, usize> {
    let mut m = HashMap::new();
    for (i, t) in tokens.enumerate() {
        if m.insert(t, i).is_some() {
            pr.add(table, t, "token appears more than once");
        }
    }
    m
}

/// The devkit's `box_velocity` (max_time_diff 1.5 s): centred difference of the neighbours'
/// translations over their *sample* timestamps; one-sided at the ends; NaN with no neighbour
/// or when the gap exceeds 1.5 s (3.0 s for a centred difference). Computed with the devkit's
/// exact float operations (`1e-6 * timestamp`, then the difference).
fn box_velocity(cur: &Annotation, prev: Option<&Annotation>, next: Option<&Annotation>, sample_ts: &[i64]) -> [f64; 3] {
    if prev.is_none() && next.is_none() {
        return [f64::NAN; 3];
    }
    let first = prev.unwrap_or(cur);
    let last = next.unwrap_or(cur);
    let time_last = 1e-6 * sample_ts[last.sample] as f64;
    let time_first = 1e-6 * sample_ts[first.sample] as f64;
    let dt = time_last - time_first;
    let max_dt = if prev.is_some() && next.is_some() { 3.0 } else { 1.5 };
    if dt > max_dt {
        return [f64::NAN; 3];
    }
    std::array::from_fn(|k| (last.translation[k] - first.translation[k]) / dt)
}
