//! The generator: worlds -> sensor data and nuScenes tables on disk.

use crate::catalog::{Kind, ATTRIBUTES, CATEGORIES};
use crate::config::SynthConfig;
use crate::error::{Result, SynthError};
use crate::lidar::{self, LidarPose, Obstacle};
use crate::mesh::{self, Mesh, Tri};
use crate::render::{Frame, Mode, View};
use crate::rig::{Rig, CAMERAS, LIDAR};
use crate::scenery::{self, Scenery};
use crate::stats::{AnnStat, Stats};
use crate::world::{self, Object, Role, Scene, SceneParams};
use bevcon_data::geometry::{box_in_image_any, devkit_box_2d, quat_from_wxyz, quat_from_yaw, NuBox, Pose};
use bevcon_data::tables::*;
use bevcon_data::Token;
use glam::{DMat3, DQuat, DVec2, DVec3, Mat3, Vec3};
use rayon::prelude::*;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Objects within this xy distance of the ego (at the key frame) are annotated, metres.
pub const ANNOTATION_RANGE: f64 = 62.0;
/// Objects without lidar points are annotated when at least this fraction of their silhouette
/// is visible in the cameras (camera-only boxes, as nuScenes annotators add them).
pub const CAMERA_ONLY_MIN_VISIBLE: f64 = 0.1;
/// Objects within this distance are rendered / scanned, metres.
const DRAW_RANGE: f64 = 160.0;

/// Progress report of [`generate()`].
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    /// Samples done.
    pub done: usize,
    /// Samples in total.
    pub total: usize,
}

/// What [`generate()`] wrote.
#[derive(Debug, Clone)]
pub struct Report {
    /// The version folder.
    pub version_dir: PathBuf,
    /// Scenes written.
    pub scenes: usize,
    /// Samples (key frames) written.
    pub samples: usize,
    /// Annotations written.
    pub annotations: usize,
    /// Camera images written.
    pub images: usize,
    /// Point clouds written.
    pub point_clouds: usize,
    /// Statistics of the annotations.
    pub stats: Stats,
}

/// Token of a generated record: a name under the dataset seed.
pub fn token(seed: u64, name: &str) -> Token {
    Token::from_name(&format!("bevcon-synth/{seed}/{name}"))
}

/// Sensor tokens do not depend on the seed.
fn sensor_token(channel: &str) -> Token {
    Token::from_name(&format!("bevcon-synth/sensor/{channel}"))
}

fn category_token(name: &str) -> Token {
    Token::from_name(&format!("bevcon-synth/category/{name}"))
}

fn attribute_token(name: &str) -> Token {
    Token::from_name(&format!("bevcon-synth/attribute/{name}"))
}

/// One annotation of a key frame, before token linking.
#[derive(Debug, Clone)]
struct AnnOut {
    obj: usize,
    translation: [f64; 3],
    size: [f64; 3],
    rotation: [f64; 4],
    num_lidar_pts: i64,
    visibility: &'static str,
    attribute: Option<&'static str>,
    speed: f64,
    dist: f64,
    /// Whether any sensor sees it (lidar points or visible pixels); unseen objects are dropped.
    seen: bool,
}

/// One key frame's outputs.
struct SampleOut {
    timestamp: i64,
    /// (channel index 0..6 cameras, 6 lidar) -> (timestamp, ego rotation, ego translation).
    poses: Vec<(i64, [f64; 4], [f64; 3])>,
    anns: Vec<AnnOut>,
}

/// A camera's object-id buffer, for tests and debugging.
#[derive(Debug, Clone)]
pub struct IdBuffer {
    /// Channel.
    pub channel: &'static str,
    /// Image size.
    pub width: usize,
    /// Image size.
    pub height: usize,
    /// Per pixel: 0 = no annotated object, `k + 1` = the k-th annotation of the sample (in
    /// `sample_annotation.json` order for that sample).
    pub ids: Vec<u32>,
    /// The sample's annotation tokens (index k).
    pub ann_tokens: Vec<Token>,
    /// The shaded image (RGB8), before noise and JPEG.
    pub rgb: Vec<u8>,
}

fn ego_scene_pose(scene: &Scene, tau: f64) -> (DVec2, f64) {
    let (p, yaw, _) = scene.ego.at(tau);
    (p, yaw)
}

fn global_pose_record(scene: &Scene, tau: f64) -> ([f64; 4], [f64; 3]) {
    let (p, yaw) = ego_scene_pose(scene, tau);
    let q = quat_from_yaw(yaw);
    ([q.w, q.x, q.y, q.z], [scene.origin.x + p.x, scene.origin.y + p.y, 0.0])
}

struct Ctx<'a> {
    cfg: &'a SynthConfig,
    scene: &'a Scene,
    scenery: Option<&'a Scenery>,
    rig: &'a Rig,
    log_name: &'a str,
}

/// Object meshes of a key frame (objects within the draw range).
fn frame_meshes(scene: &Scene, tau: f64, center: DVec2) -> Vec<(usize, Mesh)> {
    scene
        .objects
        .iter()
        .enumerate()
        .filter_map(|(i, o)| {
            let (p, _, v) = o.motion.at(tau);
            if (p - center).length() > DRAW_RANGE {
                return None;
            }
            Some((i, object_mesh(o, tau, v)))
        })
        .collect()
}

fn object_mesh(o: &Object, tau: f64, speed: f64) -> Mesh {
    let moving = speed > 0.3;
    let phase = (o.look.salt % 628) as f32 / 100.0 + (tau * speed * 4.0) as f32;
    mesh::object_mesh(
        o.kind,
        [o.size.x as f32, o.size.y as f32, o.size.z as f32],
        &o.look,
        matches!(o.role, Role::Ridden),
        matches!(o.role, Role::Sitting),
        moving,
        phase,
    )
}

fn in_view(view: &View, c: Vec3, r: f32) -> bool {
    let p = view.rot * c + view.trans;
    if p.z < -r || p.z > 260.0 + r {
        return false;
    }
    let tx = (view.k[2].max(view.width as f32 - view.k[2])) / view.k[0];
    let ty = (view.k[3].max(view.height as f32 - view.k[3])) / view.k[1];
    let ex = r * (1.0 + tx * tx).sqrt();
    let ey = r * (1.0 + ty * ty).sqrt();
    p.x.abs() <= p.z * tx + ex && p.y.abs() <= p.z * ty + ey
}

fn rot_z(yaw: f64) -> Mat3 {
    Mat3::from_rotation_z(yaw as f32)
}

/// Renders one camera: returns the frame (G-buffer) of the camera at `tau_cam`.
#[allow(clippy::too_many_arguments)]
fn render_camera(
    scene: &Scene,
    scenery: &Scenery,
    meshes: &[(usize, Mesh)],
    ann_id: &[u32],
    n_ann: usize,
    cam_to_scene: Pose,
    k: &DMat3,
    width: usize,
    height: usize,
    tau_cam: f64,
) -> (Frame, View) {
    let inv = cam_to_scene.inverse();
    let rot = DMat3::from_quat(inv.rotation);
    let view = View {
        rot: Mat3::from_cols(rot.x_axis.as_vec3(), rot.y_axis.as_vec3(), rot.z_axis.as_vec3()),
        trans: inv.translation.as_vec3(),
        k: [k.x_axis.x as f32, k.y_axis.y as f32, k.z_axis.x as f32, k.z_axis.y as f32],
        width,
        height,
    };
    let light = &scene.light;
    let mut f = Frame::new(width, height, n_ann);
    let gbase = f.add_mats(&scenery.mats);
    for ch in &scenery.ground {
        if in_view(&view, ch.center, ch.radius) {
            f.draw(&view, light, &ch.tris, Mat3::IDENTITY, Vec3::ZERO, gbase, 0, Mode::Ground);
        }
    }
    // Contact shadows under the objects.
    let shadow_mat = f.add_mats(&[mesh::Material::solid([0.0; 3])]);
    for (oi, _) in meshes {
        let o = &scene.objects[*oi];
        let (p, yaw, _) = o.motion.at(tau_cam);
        let c = Vec3::new(p.x as f32, p.y as f32, 0.0);
        let r = (o.size.x.max(o.size.y) as f32) * 0.75;
        if !in_view(&view, c, r) {
            continue;
        }
        let (hl, hw) = (o.size.y as f32 * 0.55, o.size.x as f32 * 0.58);
        let z = 0.02;
        let q = [Vec3::new(-hl, -hw, z), Vec3::new(hl, -hw, z), Vec3::new(hl, hw, z), Vec3::new(-hl, hw, z)];
        let tris = [Tri { p: [q[0], q[1], q[2]], uv: [[0.0; 2]; 3], mat: 0 }, Tri { p: [q[0], q[2], q[3]], uv: [[0.0; 2]; 3], mat: 0 }];
        f.draw(&view, light, &tris, rot_z(yaw), c, shadow_mat, 0, Mode::Shadow);
    }
    for pp in &scenery.props {
        let c = Vec3::new(pp.pos.x as f32, pp.pos.y as f32, pp.height as f32 / 2.0);
        if !in_view(&view, c, pp.radius as f32) {
            continue;
        }
        let base = f.add_mats(&pp.mesh.mats);
        f.draw(&view, light, &pp.mesh.tris, rot_z(pp.yaw), Vec3::new(pp.pos.x as f32, pp.pos.y as f32, 0.0), base, 0, Mode::Solid);
    }
    for (oi, m) in meshes {
        let o = &scene.objects[*oi];
        let (p, yaw, _) = o.motion.at(tau_cam);
        let c = Vec3::new(p.x as f32, p.y as f32, o.size.z as f32 / 2.0);
        let r = (o.size.length() as f32) / 2.0 + 0.2;
        if !in_view(&view, c, r) {
            continue;
        }
        let base = f.add_mats(&m.mats);
        f.draw(&view, light, &m.tris, rot_z(yaw), Vec3::new(p.x as f32, p.y as f32, 0.0), base, ann_id[*oi], Mode::Solid);
    }
    (f, view)
}

fn visibility_token(frac: f64) -> &'static str {
    if frac < 0.4 {
        "1"
    } else if frac < 0.6 {
        "2"
    } else if frac < 0.8 {
        "3"
    } else {
        "4"
    }
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| SynthError::io(path, e))
}

fn sample_file(log: &str, channel: &str, ts: i64, ext: &str) -> String {
    format!("samples/{channel}/{log}__{channel}__{ts}.{ext}")
}

/// Processes one key frame: annotations, lidar, cameras.
fn process_sample(ctx: &Ctx, k: usize, want_ids: bool) -> Result<(SampleOut, Vec<IdBuffer>)> {
    let cfg = ctx.cfg;
    let scene = ctx.scene;
    let tau = scene.sample_tau[k];
    let ts = scene.t0_us + (tau * 1e6).round() as i64;
    let (ego_p, ego_yaw) = ego_scene_pose(scene, tau);
    // Poses: 6 cameras then the lidar (the lidar at the key frame time).
    let mut poses = Vec::with_capacity(7);
    let mut cam_tau = Vec::with_capacity(6);
    for cam in &ctx.rig.cameras {
        let t = ts + cam.offset_us;
        let tc = (t - scene.t0_us) as f64 / 1e6;
        let (r, tr) = global_pose_record(scene, tc);
        poses.push((t, r, tr));
        cam_tau.push(tc);
    }
    let (lr, lt) = global_pose_record(scene, tau);
    poses.push((ts, lr, lt));
    let lidar_ego = Pose { translation: DVec3::new(ego_p.x, ego_p.y, 0.0), rotation: quat_from_yaw(ego_yaw) };
    let lidar_scene = lidar_ego.compose(&ctx.rig.lidar);
    let lidar_origin = lidar_scene.translation;

    // Annotated objects at this key frame.
    let mut anns = Vec::new();
    let mut ann_id = vec![0u32; scene.objects.len()];
    for (oi, o) in scene.objects.iter().enumerate() {
        let (c, yaw, speed) = o.box_at(tau);
        let dist = (c.truncate() - lidar_origin.truncate()).length();
        if dist > ANNOTATION_RANGE {
            continue;
        }
        let q = quat_from_yaw(yaw);
        anns.push(AnnOut {
            obj: oi,
            translation: [scene.origin.x + c.x, scene.origin.y + c.y, c.z],
            size: [o.size.x, o.size.y, o.size.z],
            rotation: [q.w, q.x, q.y, q.z],
            num_lidar_pts: 0,
            visibility: "1",
            attribute: o.attribute(speed),
            speed,
            dist,
            seen: false,
        });
        ann_id[oi] = anns.len() as u32;
    }
    let mut ids_out = Vec::new();
    if cfg.tables_only {
        // Analytic estimate (see `lidar::estimate`).
        let mut blockers: Vec<(DVec3, DVec3, f64)> = Vec::new();
        let mut self_idx = vec![usize::MAX; anns.len()];
        for (oi, o) in scene.objects.iter().enumerate() {
            let (c, yaw, _) = o.box_at(tau);
            if (c.truncate() - lidar_origin.truncate()).length() > ANNOTATION_RANGE + 15.0 {
                continue;
            }
            if ann_id[oi] > 0 {
                self_idx[(ann_id[oi] - 1) as usize] = blockers.len();
            }
            blockers.push((DVec3::new(c.x, c.y, 0.0), DVec3::new(o.size.y / 2.0, o.size.x / 2.0, o.size.z), yaw));
        }
        for p in &scene.props {
            if matches!(p.kind, world::PropKind::Building) && (p.pos - lidar_origin.truncate()).length() < ANNOTATION_RANGE + 40.0 {
                blockers.push((DVec3::new(p.pos.x, p.pos.y, 0.0), DVec3::new(p.size.y / 2.0, p.size.x / 2.0, p.size.z), p.yaw));
            }
        }
        for (ai, a) in anns.iter_mut().enumerate() {
            let o = &scene.objects[a.obj];
            let (c, yaw, _) = o.box_at(tau);
            let u = crate::rng::unit(crate::rng::hash(cfg.seed, &[9, scene.index as u64, a.obj as u64, k as u64])) as f64;
            let (n, vis) = lidar::estimate(lidar_origin, c, o.size, yaw, &blockers, self_idx[ai], u);
            a.num_lidar_pts = n;
            a.visibility = visibility_token(vis);
            a.seen = n > 0 || vis >= CAMERA_ONLY_MIN_VISIBLE;
        }
    } else {
        let scenery = ctx.scenery.ok_or_else(|| SynthError::Config("internal: scenery missing".into()))?;
        let meshes = frame_meshes(scene, tau, ego_p);
        // Lidar.
        let mut obstacles: Vec<Obstacle> = Vec::new();
        for (oi, m) in &meshes {
            let o = &scene.objects[*oi];
            let (p, yaw, _) = o.motion.at(tau);
            obstacles.push(Obstacle { pos: p, yaw, parts: &m.parts, radius: (o.size.x.hypot(o.size.y)) / 2.0 + 0.1 });
        }
        for pp in &scenery.props {
            obstacles.push(Obstacle { pos: pp.pos, yaw: pp.yaw, parts: &pp.mesh.parts, radius: pp.radius });
        }
        let lp = LidarPose { origin: lidar_origin, rot: DMat3::from_quat(lidar_scene.rotation) };
        let pts = lidar::scan(&lp, &obstacles, crate::rng::hash(cfg.seed, &[7, scene.index as u64, k as u64]));
        let mut bytes = Vec::with_capacity(pts.len() * 20);
        for p in &pts {
            for v in p {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let lidar_file = sample_file(ctx.log_name, LIDAR, ts, "pcd.bin");
        write_file(&cfg.out.join(&lidar_file), &bytes)?;
        // num_lidar_pts: the written points (as f32) inside each written box.
        let cs = cs_pose_record(&ctx.rig.lidar);
        let cs_pose = Pose::from_nuscenes(cs.0, cs.1);
        let ego_pose = Pose::from_nuscenes(lt, lr);
        let global: Vec<DVec3> = pts
            .iter()
            .map(|p| ego_pose.transform_point(cs_pose.transform_point(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))))
            .collect();
        for a in anns.iter_mut() {
            a.num_lidar_pts = count_in_box(&global, a.translation, a.size, a.rotation) as i64;
        }
        // Cameras.
        let n_ann = anns.len();
        let mut sil = vec![0u64; n_ann + 1];
        let mut vis = vec![0u64; n_ann + 1];
        for (ci, cam) in ctx.rig.cameras.iter().enumerate() {
            let tc = cam_tau[ci];
            let (p, yaw) = ego_scene_pose(scene, tc);
            let ego = Pose { translation: DVec3::new(p.x, p.y, 0.0), rotation: quat_from_yaw(yaw) };
            let cam_to_scene = ego.compose(&cam.pose);
            let (frame, view) = render_camera(scene, scenery, &meshes, &ann_id, n_ann, cam_to_scene, &cam.k, cam.width as usize, cam.height as usize, tc);
            let visible = frame.visible_counts();
            for i in 1..=n_ann {
                sil[i] += frame.silhouette[i] as u64;
                vis[i] += visible[i] as u64;
            }
            let salt = crate::rng::hash(cfg.seed, &[8, scene.index as u64, k as u64, ci as u64]) as u32;
            let rgb = frame.shade(&view, &scene.light, salt);
            let file = sample_file(ctx.log_name, cam.channel, poses[ci].0, "jpg");
            let mut jpg = Vec::new();
            jpeg_encoder::Encoder::new(&mut jpg, cfg.jpeg_quality)
                .encode(&rgb, cam.width as u16, cam.height as u16, jpeg_encoder::ColorType::Rgb)
                .map_err(|e| SynthError::Image { path: cfg.out.join(&file), message: e.to_string() })?;
            write_file(&cfg.out.join(&file), &jpg)?;
            if want_ids {
                ids_out.push(IdBuffer { channel: cam.channel, width: frame.width, height: frame.height, ids: frame.ids.clone(), ann_tokens: Vec::new(), rgb });
            }
        }
        for (ai, a) in anns.iter_mut().enumerate() {
            let i = ai + 1;
            let frac = if sil[i] == 0 { 0.0 } else { vis[i] as f64 / sil[i] as f64 };
            a.visibility = visibility_token(frac);
            a.seen = a.num_lidar_pts > 0 || frac >= CAMERA_ONLY_MIN_VISIBLE;
        }
    }
    // As in nuScenes, only objects seen by some sensor are annotated: lidar points, or at least
    // CAMERA_ONLY_MIN_VISIBLE of the silhouette visible in the cameras.
    let mut remap = vec![0u32; anns.len() + 1];
    let mut kept = 0u32;
    for (ai, a) in anns.iter().enumerate() {
        if a.seen {
            kept += 1;
            remap[ai + 1] = kept;
        }
    }
    anns.retain(|a| a.seen);
    for b in &mut ids_out {
        for id in &mut b.ids {
            *id = remap.get(*id as usize).copied().unwrap_or(0);
        }
    }
    Ok((SampleOut { timestamp: ts, poses, anns }, ids_out))
}

/// Counts points inside a box given as nuScenes record values (inclusive bounds, the devkit's
/// `points_in_box` test).
pub fn count_in_box(points_global: &[DVec3], translation: [f64; 3], size: [f64; 3], rotation: [f64; 4]) -> usize {
    let b = NuBox { center: DVec3::from_array(translation), wlh: DVec3::from_array(size), rotation: quat_from_wxyz(rotation), velocity: DVec3::ZERO };
    let r = size[0].hypot(size[1]).hypot(size[2]) / 2.0 + 1e-6;
    points_global.iter().filter(|p| (**p - b.center).length_squared() <= r * r && b.contains(**p)).count()
}

fn cs_pose_record(p: &Pose) -> ([f64; 3], [f64; 4]) {
    let q: DQuat = p.rotation;
    (p.translation.to_array(), [q.w, q.x, q.y, q.z])
}

/// All records of one scene.
#[derive(Default)]
struct SceneTables {
    log: Vec<LogRecord>,
    scene: Vec<SceneRecord>,
    sample: Vec<SampleRecord>,
    sample_data: Vec<SampleDataRecord>,
    ego_pose: Vec<EgoPoseRecord>,
    calibrated_sensor: Vec<CalibratedSensorRecord>,
    instance: Vec<InstanceRecord>,
    sample_annotation: Vec<SampleAnnotationRecord>,
    dump: Vec<serde_json::Value>,
    stats: Vec<AnnStat>,
    location: &'static str,
}

fn log_name(scene: &Scene) -> String {
    // nuScenes-like: vehicle, capture date and time, timezone.
    let veh = if scene.location.starts_with("boston") { "n008" } else { "n015" };
    let secs = scene.t0_us / 1_000_000;
    let day = secs / 86_400;
    let (h, m, s) = ((secs / 3600) % 24, (secs / 60) % 60, secs % 60);
    // Civil date from days since 1970-01-01.
    let (y, mo, d) = civil_from_days(day);
    format!("{veh}-{y:04}-{mo:02}-{d:02}-{h:02}-{m:02}-{s:02}{}", if veh == "n008" { "-0400" } else { "+0800" })
}

fn civil_from_days(z: i64) -> (i64, i64, i64) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (if m <= 2 { y + 1 } else { y }, m, d)
}

fn process_scene(cfg: &SynthConfig, index: usize, done: &AtomicUsize, total: usize, progress: &(dyn Fn(Progress) + Sync)) -> Result<SceneTables> {
    let seed = cfg.seed;
    let scene = world::generate_scene(SceneParams { seed, index, samples: cfg.samples_per_scene });
    let mut rig_rng = crate::rng::stream(seed, &[2, index as u64]);
    let rig = Rig::new(cfg.width, cfg.height, Some(&mut rig_rng));
    let scenery = if cfg.tables_only { None } else { Some(scenery::build(&scene)) };
    let log = log_name(&scene);
    let ctx = Ctx { cfg, scene: &scene, scenery: scenery.as_ref(), rig: &rig, log_name: &log };
    let outs: Vec<SampleOut> = (0..scene.sample_tau.len())
        .into_par_iter()
        .map(|k| {
            let r = process_sample(&ctx, k, false).map(|o| o.0);
            let d = done.fetch_add(1, Ordering::Relaxed) + 1;
            progress(Progress { done: d, total });
            r
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(assemble(cfg, &scene, &rig, &log, outs))
}

fn assemble(cfg: &SynthConfig, scene: &Scene, rig: &Rig, log: &str, outs: Vec<SampleOut>) -> SceneTables {
    let seed = cfg.seed;
    let i = scene.index;
    let mut t = SceneTables { location: scene.location, ..Default::default() };
    let log_token = token(seed, &format!("log/{i}"));
    let date = log.get(5..15).unwrap_or("2018-08-01").to_string();
    t.log.push(LogRecord { token: log_token, logfile: log.to_string(), vehicle: log.get(0..4).unwrap_or("n015").to_string(), date_captured: date, location: scene.location.to_string() });
    let n = outs.len();
    let sample_tok: Vec<Token> = (0..n).map(|k| token(seed, &format!("sample/{i}/{k}"))).collect();
    let scene_token = token(seed, &format!("scene/{i}"));
    t.scene.push(SceneRecord {
        token: scene_token,
        log_token,
        nbr_samples: n as u32,
        first_sample_token: sample_tok[0],
        last_sample_token: sample_tok[n - 1],
        name: format!("scene-{:04}", i + 1),
        description: scene.description.clone(),
    });
    for (k, o) in outs.iter().enumerate() {
        t.sample.push(SampleRecord {
            token: sample_tok[k],
            timestamp: o.timestamp,
            prev: if k > 0 { Some(sample_tok[k - 1]) } else { None },
            next: if k + 1 < n { Some(sample_tok[k + 1]) } else { None },
            scene_token,
        });
    }
    // Calibrated sensors of this scene.
    let mut channels: Vec<&str> = CAMERAS.to_vec();
    channels.push(LIDAR);
    let cs_tok: Vec<Token> = channels.iter().map(|c| token(seed, &format!("cs/{i}/{c}"))).collect();
    for (ci, ch) in channels.iter().enumerate() {
        let (pose, k) = if ci < 6 { (rig.cameras[ci].pose, Some(rig.cameras[ci].k)) } else { (rig.lidar, None) };
        let (tr, rot) = cs_pose_record(&pose);
        t.calibrated_sensor.push(CalibratedSensorRecord {
            token: cs_tok[ci],
            sensor_token: sensor_token(ch),
            translation: tr,
            rotation: rot,
            camera_intrinsic: match k {
                Some(k) => vec![
                    vec![k.x_axis.x, k.y_axis.x, k.z_axis.x],
                    vec![k.x_axis.y, k.y_axis.y, k.z_axis.y],
                    vec![k.x_axis.z, k.y_axis.z, k.z_axis.z],
                ],
                None => Vec::new(),
            },
        });
    }
    // Sample data and ego poses.
    for (ci, ch) in channels.iter().enumerate() {
        let sd_tok: Vec<Token> = (0..n).map(|k| token(seed, &format!("sd/{i}/{k}/{ch}"))).collect();
        for (k, o) in outs.iter().enumerate() {
            let (ts, rot, tr) = o.poses[ci];
            let ep = token(seed, &format!("ep/{i}/{k}/{ch}"));
            t.ego_pose.push(EgoPoseRecord { token: ep, timestamp: ts, rotation: rot, translation: tr });
            let is_cam = ci < 6;
            t.sample_data.push(SampleDataRecord {
                token: sd_tok[k],
                sample_token: sample_tok[k],
                ego_pose_token: ep,
                calibrated_sensor_token: cs_tok[ci],
                timestamp: ts,
                fileformat: if is_cam { "jpg".into() } else { "pcd".into() },
                is_key_frame: true,
                height: if is_cam { cfg.height } else { 0 },
                width: if is_cam { cfg.width } else { 0 },
                filename: sample_file(log, ch, ts, if is_cam { "jpg" } else { "pcd.bin" }),
                prev: if k > 0 { Some(sd_tok[k - 1]) } else { None },
                next: if k + 1 < n { Some(sd_tok[k + 1]) } else { None },
            });
        }
    }
    // Instances and annotations.
    let mut by_obj: Vec<Vec<(usize, usize)>> = vec![Vec::new(); scene.objects.len()];
    for (k, o) in outs.iter().enumerate() {
        for (ai, a) in o.anns.iter().enumerate() {
            by_obj[a.obj].push((k, ai));
        }
    }
    let ann_tok = |obj: usize, k: usize| token(seed, &format!("ann/{i}/{obj}/{k}"));
    let mut ann_records: Vec<Vec<SampleAnnotationRecord>> = outs.iter().map(|o| Vec::with_capacity(o.anns.len())).collect();
    for (obj, list) in by_obj.iter().enumerate() {
        if list.is_empty() {
            continue;
        }
        let inst = token(seed, &format!("inst/{i}/{obj}"));
        let kind: Kind = scene.objects[obj].kind;
        t.instance.push(InstanceRecord {
            token: inst,
            category_token: category_token(kind.category()),
            nbr_annotations: list.len() as u32,
            first_annotation_token: ann_tok(obj, list[0].0),
            last_annotation_token: ann_tok(obj, list[list.len() - 1].0),
        });
        for (j, &(k, ai)) in list.iter().enumerate() {
            let a = &outs[k].anns[ai];
            ann_records[k].push(SampleAnnotationRecord {
                token: ann_tok(obj, k),
                sample_token: sample_tok[k],
                instance_token: inst,
                visibility_token: a.visibility.to_string(),
                attribute_tokens: a.attribute.map(|n| vec![attribute_token(n)]).unwrap_or_default(),
                translation: a.translation,
                size: a.size,
                rotation: a.rotation,
                prev: if j > 0 { Some(ann_tok(obj, list[j - 1].0)) } else { None },
                next: if j + 1 < list.len() { Some(ann_tok(obj, list[j + 1].0)) } else { None },
                num_lidar_pts: a.num_lidar_pts,
                num_radar_pts: 0,
            });
        }
    }
    // Per sample, the records are in object order, as `SampleOut::anns` (the id buffers' ids).
    let lookup: std::collections::HashMap<Token, ([f64; 3], i64)> = if cfg.dump_annotations.is_some() {
        ann_records.iter().enumerate().flat_map(|(k, recs)| { let ts = outs[k].timestamp; recs.iter().map(move |r| (r.token, (r.translation, ts))) }).collect()
    } else {
        Default::default()
    };
    for (k, recs) in ann_records.into_iter().enumerate() {
        for (ai, r) in recs.iter().enumerate() {
            let a = &outs[k].anns[ai];
            let kind = scene.objects[a.obj].kind;
            t.stats.push(AnnStat { kind, dist: a.dist, visibility: a.visibility, num_lidar_pts: a.num_lidar_pts, attribute: a.attribute, speed: a.speed });
            if cfg.dump_annotations.is_some() {
                t.dump.push(dump_entry(r, &outs, k, rig, &lookup));
            }
        }
        t.sample_annotation.extend(recs);
    }
    t
}

/// The devkit's `box_velocity` on our own records (centred difference over sample times).
fn devkit_velocity(cur: &SampleAnnotationRecord, prev: Option<(&[f64; 3], i64)>, next: Option<(&[f64; 3], i64)>, now: i64) -> [f64; 3] {
    let nan = [f64::NAN; 3];
    if prev.is_none() && next.is_none() {
        return nan;
    }
    let (pf, tf) = prev.unwrap_or((&cur.translation, now));
    let (pl, tl) = next.unwrap_or((&cur.translation, now));
    let dt = 1e-6 * tl as f64 - 1e-6 * tf as f64;
    let max = if prev.is_some() && next.is_some() { 3.0 } else { 1.5 };
    if dt > max {
        return nan;
    }
    [(pl[0] - pf[0]) / dt, (pl[1] - pf[1]) / dt, (pl[2] - pf[2]) / dt]
}

fn dump_entry(r: &SampleAnnotationRecord, outs: &[SampleOut], k: usize, rig: &Rig, lookup: &std::collections::HashMap<Token, ([f64; 3], i64)>) -> serde_json::Value {
    let find = |tok: Option<Token>| tok.and_then(|t| lookup.get(&t).copied());
    let p = find(r.prev);
    let n = find(r.next);
    let v = devkit_velocity(r, p.as_ref().map(|x| (&x.0, x.1)), n.as_ref().map(|x| (&x.0, x.1)), outs[k].timestamp);
    let vj: Vec<serde_json::Value> = v.iter().map(|x| if x.is_finite() { serde_json::json!(x) } else { serde_json::Value::Null }).collect();
    let b = NuBox { center: DVec3::from_array(r.translation), wlh: DVec3::from_array(r.size), rotation: quat_from_wxyz(r.rotation), velocity: DVec3::ZERO };
    let mut cams = serde_json::Map::new();
    for (ci, cam) in rig.cameras.iter().enumerate() {
        let (_, rot, tr) = outs[k].poses[ci];
        let ego = Pose::from_nuscenes(tr, rot);
        let (ct, cr) = cs_pose_record(&cam.pose);
        let cs = Pose::from_nuscenes(ct, cr);
        let bc = b.to_child_frame(&ego).to_child_frame(&cs);
        let corners = bc.corners();
        let (w, h) = (cam.width as f64, cam.height as f64);
        let in_image = box_in_image_any(&corners, &cam.k, w, h);
        let b2 = devkit_box_2d(&corners, &cam.k, w, h, 0.0);
        cams.insert(cam.channel.to_string(), serde_json::json!({"in_image": in_image, "box_2d": b2}));
    }
    serde_json::json!({"token": r.token.to_string(), "sample_token": r.sample_token.to_string(), "velocity": vj, "cameras": cams})
}

fn write_table<T: Serialize>(dir: &Path, name: &str, rows: &[T]) -> Result<()> {
    let path = dir.join(format!("{name}.json"));
    let f = std::fs::File::create(&path).map_err(|e| SynthError::io(&path, e))?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"");
    let mut ser = serde_json::Serializer::with_formatter(&mut w, fmt);
    rows.serialize(&mut ser).map_err(|e| SynthError::Json { path: path.clone(), source: e })?;
    w.write_all(b"\n").map_err(|e| SynthError::io(&path, e))?;
    w.flush().map_err(|e| SynthError::io(&path, e))
}

/// Generates the dataset described by `cfg` (see the crate docs); `progress` is called after
/// every key frame (from worker threads).
pub fn generate(cfg: &SynthConfig, progress: &(dyn Fn(Progress) + Sync)) -> Result<Report> {
    cfg.validate()?;
    let vdir = cfg.out.join(&cfg.version);
    let mkdir = |p: PathBuf| std::fs::create_dir_all(&p).map_err(|e| SynthError::io(&p, e));
    mkdir(vdir.clone())?;
    mkdir(cfg.out.join("maps"))?;
    if !cfg.tables_only {
        for c in CAMERAS.iter().chain(std::iter::once(&LIDAR)) {
            mkdir(cfg.out.join("samples").join(c))?;
        }
    }
    let total = cfg.scenes * cfg.samples_per_scene;
    let done = AtomicUsize::new(0);
    let scenes: Vec<SceneTables> = (0..cfg.scenes)
        .into_par_iter()
        .map(|i| process_scene(cfg, i, &done, total, progress))
        .collect::<Result<Vec<_>>>()?;

    // Static tables.
    let category: Vec<CategoryRecord> = CATEGORIES
        .iter()
        .map(|(n, d)| CategoryRecord { token: category_token(n), name: n.to_string(), description: d.to_string(), index: None })
        .collect();
    let attribute: Vec<AttributeRecord> = ATTRIBUTES
        .iter()
        .map(|(n, d)| AttributeRecord { token: attribute_token(n), name: n.to_string(), description: d.to_string() })
        .collect();
    let mut channels: Vec<&str> = CAMERAS.to_vec();
    channels.push(LIDAR);
    let sensor: Vec<SensorRecord> = channels
        .iter()
        .map(|c| SensorRecord { token: sensor_token(c), channel: c.to_string(), modality: if c.starts_with("CAM") { "camera".into() } else { "lidar".into() } })
        .collect();
    write_table(&vdir, "category", &category)?;
    write_table(&vdir, "attribute", &attribute)?;
    write_table(&vdir, "visibility", &visibility_table())?;
    write_table(&vdir, "sensor", &sensor)?;
    macro_rules! concat_table {
        ($field:ident) => {{
            let v: Vec<_> = scenes.iter().flat_map(|s| s.$field.iter().cloned()).collect();
            write_table(&vdir, stringify!($field), &v)?;
            v.len()
        }};
    }
    concat_table!(calibrated_sensor);
    concat_table!(log);
    concat_table!(scene);
    let samples = concat_table!(sample);
    concat_table!(sample_data);
    concat_table!(ego_pose);
    concat_table!(instance);
    let annotations = concat_table!(sample_annotation);
    // Maps: one placeholder raster per location, covering its logs.
    let mut maps = Vec::new();
    for (loc, _) in world::LOCATIONS {
        let logs: Vec<Token> = scenes.iter().filter(|s| s.location == loc).flat_map(|s| s.log.iter().map(|l| l.token)).collect();
        if logs.is_empty() {
            continue;
        }
        let tok = Token::from_name(&format!("bevcon-synth/map/{loc}"));
        let filename = format!("maps/{tok}.png");
        let png = placeholder_png(&filename)?;
        write_file(&cfg.out.join(&filename), &png)?;
        maps.push(MapRecord { token: tok, log_tokens: logs, category: "semantic_prior".into(), filename });
    }
    write_table(&vdir, "map", &maps)?;
    // Splits.
    let val = cfg.val_scene_indices();
    let names = |f: &dyn Fn(usize) -> bool| -> Vec<String> { (0..cfg.scenes).filter(|i| f(*i)).map(|i| format!("scene-{:04}", i + 1)).collect() };
    let splits = serde_json::json!({
        "synth_train": names(&|i| !val.contains(&i)),
        "synth_val": names(&|i| val.contains(&i)),
    });
    let sp = vdir.join("splits.json");
    let text = serde_json::to_string_pretty(&splits).map_err(|e| SynthError::Json { path: sp.clone(), source: e })?;
    write_file(&sp, text.as_bytes())?;
    if let Some(path) = &cfg.dump_annotations {
        let all: Vec<&serde_json::Value> = scenes.iter().flat_map(|s| s.dump.iter()).collect();
        let text = serde_json::to_string(&serde_json::json!({ "annotations": all })).map_err(|e| SynthError::Json { path: path.clone(), source: e })?;
        write_file(path, text.as_bytes())?;
    }
    let stats = Stats::from_annotations(scenes.iter().flat_map(|s| s.stats.iter()), samples);
    let images = if cfg.tables_only { 0 } else { samples * 6 };
    Ok(Report { version_dir: vdir, scenes: cfg.scenes, samples, annotations, images, point_clouds: if cfg.tables_only { 0 } else { samples }, stats })
}

fn placeholder_png(name: &str) -> Result<Vec<u8>> {
    let img = image::GrayImage::from_pixel(16, 16, image::Luma([0u8]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).map_err(|e| SynthError::Image { path: PathBuf::from(name), message: e.to_string() })?;
    Ok(out.into_inner())
}

/// Re-renders one key frame of a dataset generated with `cfg` (same world, same bytes) and
/// returns each camera's object-id buffer, for tests and debugging. The sample's images and
/// point cloud are rewritten (identically) in `cfg.out`.
pub fn render_sample_ids(cfg: &SynthConfig, scene_index: usize, sample_index: usize) -> Result<Vec<IdBuffer>> {
    cfg.validate()?;
    if scene_index >= cfg.scenes || sample_index >= cfg.samples_per_scene {
        return Err(SynthError::Config(format!("no sample {sample_index} in scene {scene_index}")));
    }
    let mut c = cfg.clone();
    c.tables_only = false;
    let seed = c.seed;
    let scene = world::generate_scene(SceneParams { seed, index: scene_index, samples: c.samples_per_scene });
    let mut rig_rng = crate::rng::stream(seed, &[2, scene_index as u64]);
    let rig = Rig::new(c.width, c.height, Some(&mut rig_rng));
    let sc = scenery::build(&scene);
    let log = log_name(&scene);
    for ch in CAMERAS.iter().chain(std::iter::once(&LIDAR)) {
        let p = c.out.join("samples").join(ch);
        std::fs::create_dir_all(&p).map_err(|e| SynthError::io(&p, e))?;
    }
    let ctx = Ctx { cfg: &c, scene: &scene, scenery: Some(&sc), rig: &rig, log_name: &log };
    let (out, mut ids) = process_sample(&ctx, sample_index, true)?;
    let toks: Vec<Token> = out.anns.iter().map(|a| token(seed, &format!("ann/{scene_index}/{}/{sample_index}", a.obj))).collect();
    for b in &mut ids {
        b.ann_tokens = toks.clone();
    }
    Ok(ids)
}

/// Writes a PNG mosaic of one key frame: the six cameras (front-left, front, front-right /
/// back-left, back, back-right, as nuScenes shows them) above their object-id buffers (one
/// colour per annotated object, black = none).
pub fn write_mosaic(cfg: &SynthConfig, scene_index: usize, sample_index: usize, path: &Path) -> Result<()> {
    let bufs = render_sample_ids(cfg, scene_index, sample_index)?;
    let order = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"];
    let (w, h) = (cfg.width as usize, cfg.height as usize);
    let mut img = image::RgbImage::new((3 * w) as u32, (4 * h) as u32);
    for (slot, ch) in order.iter().enumerate() {
        let Some(b) = bufs.iter().find(|b| b.channel == *ch) else { continue };
        let (ox, oy) = ((slot % 3) * w, (slot / 3) * h);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let px = [b.rgb[3 * i], b.rgb[3 * i + 1], b.rgb[3 * i + 2]];
                img.put_pixel((ox + x) as u32, (oy + y) as u32, image::Rgb(px));
                let id = b.ids[i];
                let c = if id == 0 {
                    [px[0] / 4, px[1] / 4, px[2] / 4]
                } else {
                    let hh = crate::rng::mix64(id as u64);
                    [(hh & 0xff) as u8 | 0x40, ((hh >> 8) & 0xff) as u8 | 0x40, ((hh >> 16) & 0xff) as u8 | 0x40]
                };
                img.put_pixel((ox + x) as u32, (oy + y + 2 * h) as u32, image::Rgb(c));
            }
        }
    }
    img.save(path).map_err(|e| SynthError::Image { path: path.to_path_buf(), message: e.to_string() })
}
