//! Planning the views of a sample: ground-truth boxes, BEV and image augmentation draws, the
//! rigs, and the 2D boxes of the perspective contrast — everything but the pixels. One view
//! normally; two independently image-augmented views for BEVCon's contrastive pair.

use super::augment::{draw_bev_aug, draw_image_aug, AugKey, BevAug, Stream};
use super::config::{Box2dConfig, GtConfig, PipelineConfig};
use super::error::{PipelineError, PipelineResult};
use super::photometric::{draw_photometric, ColorAffine};
use super::rig::{CameraCalib, CameraRig};
use crate::boxes::{BevBox, DetectionClass, ATTRIBUTE_NAMES};
use crate::geometry::Pose;
use crate::index::{NuScenes, CAMERAS};
use crate::token::Token;
use glam::{DMat4, DVec3, DVec4};
use serde::{Deserialize, Serialize};

/// A ground-truth box of a sample in one view's (augmented) BEV frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GtBox {
    /// Index into `NuScenes::annotations`.
    pub annotation: usize,
    /// The annotation token.
    pub token: Token,
    /// Index into `NuScenes::instances` (the same object across samples and views).
    pub instance: usize,
    /// Detection class.
    pub class: DetectionClass,
    /// Index into [`ATTRIBUTE_NAMES`], `None` when the box has none.
    pub attribute: Option<usize>,
    /// The box (centre, size, yaw, velocity) in the view's BEV frame.
    pub bev: BevBox,
    /// Lidar points inside the box.
    pub num_lidar_pts: i64,
    /// Radar points inside the box.
    pub num_radar_pts: i64,
    /// Visibility bin 1..4, if recorded.
    pub visibility: Option<u8>,
}

/// A 2D box of one object in one camera of one view, in augmented pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Box2dTarget {
    /// Index into the view's boxes.
    pub object: usize,
    /// `[xmin, ymin, xmax, ymax]`, pixels of the augmented image (clipped to it).
    pub rect: [f64; 4],
    /// The projected box before clipping: the bounding rectangle of the corners in front of
    /// the camera (equal to `rect` when the object is wholly in the image).
    pub full: [f64; 4],
}

/// Sample metadata (identical for both views).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleMeta {
    /// Index into `NuScenes::samples`.
    pub index: usize,
    /// Sample token.
    pub token: Token,
    /// Sample timestamp, microseconds.
    pub timestamp: i64,
    /// Index into `NuScenes::scenes`.
    pub scene: usize,
    /// Scene token.
    pub scene_token: Token,
    /// Scene name.
    pub scene_name: String,
    /// BEV frame -> global (the LIDAR_TOP ego pose).
    pub bev_to_global: Pose,
    /// LIDAR_TOP sample_data token.
    pub lidar_token: Token,
    /// Camera sample_data tokens, [`CAMERAS`] order.
    pub camera_tokens: Vec<Token>,
    /// Camera timestamps, microseconds, [`CAMERAS`] order.
    pub camera_timestamps: Vec<i64>,
    /// Index of the previous sample of the scene, if any.
    pub prev_sample: Option<usize>,
    /// Timestamp of the previous sample, microseconds.
    pub prev_timestamp: Option<i64>,
    /// Previous sample's BEV frame -> this sample's BEV frame (both un-augmented).
    pub ego_motion: Option<Pose>,
}

/// One planned view: rig, colour maps, boxes and 2D boxes (no pixels yet).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewPlan {
    /// The rig of this view.
    pub rig: CameraRig,
    /// The photometric distortion of each camera, [`CAMERAS`] order.
    pub colors: Vec<ColorAffine>,
    /// Ground-truth boxes in this view's BEV frame.
    pub boxes: Vec<GtBox>,
    /// 2D boxes, `[N_cam][k]`, in this view's augmented pixels.
    pub boxes_2d: Vec<Vec<Box2dTarget>>,
}

/// A planned sample: metadata and one or two views.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SamplePlan {
    /// Metadata.
    pub meta: SampleMeta,
    /// The views (1, or 2 for a pair).
    pub views: Vec<ViewPlan>,
}

/// The 2D box of one 3D box (8 corners in the augmented BEV frame) in an image of
/// `size = [W, H]` seen through `bev_to_image` (method.md): the bounding rectangle of the
/// projected corners with depth > `cfg.min_depth`, clipped to `[0, W] x [0, H]`; `None` when no
/// corner is in front, the rectangle misses the image, or its clipped area is under
/// `cfg.min_area`.
pub fn box_2d(corners: &[DVec3; 8], bev_to_image: &DMat4, size: [u32; 2], cfg: &Box2dConfig) -> Option<[f64; 4]> {
    box_2d_full(corners, bev_to_image, size, cfg).map(|(clipped, _)| clipped)
}

/// [`box_2d`] and the rectangle before clipping: `(clipped, full)`.
pub fn box_2d_full(corners: &[DVec3; 8], bev_to_image: &DMat4, size: [u32; 2], cfg: &Box2dConfig) -> Option<([f64; 4], [f64; 4])> {
    let mut r = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    let mut any = false;
    for c in corners {
        let q = *bev_to_image * DVec4::new(c.x, c.y, c.z, 1.0);
        if q.z > cfg.min_depth {
            let (u, v) = (q.x / q.z, q.y / q.z);
            r = [r[0].min(u), r[1].min(v), r[2].max(u), r[3].max(v)];
            any = true;
        }
    }
    if !any {
        return None;
    }
    let (w, h) = (size[0] as f64, size[1] as f64);
    let c = [r[0].clamp(0.0, w), r[1].clamp(0.0, h), r[2].clamp(0.0, w), r[3].clamp(0.0, h)];
    let area = (c[2] - c[0]).max(0.0) * (c[3] - c[1]).max(0.0);
    (area >= cfg.min_area).then_some((c, r))
}

/// The 2D boxes of `boxes` (in the rig's augmented BEV frame) in every camera of `rig`:
/// `[N_cam][k]`, objects in box order.
pub fn boxes_2d(rig: &CameraRig, boxes: &[BevBox], cfg: &Box2dConfig) -> Vec<Vec<Box2dTarget>> {
    let corners: Vec<[DVec3; 8]> = boxes.iter().map(|b| b.to_nubox().corners()).collect();
    rig.cameras
        .iter()
        .map(|cam| {
            corners
                .iter()
                .enumerate()
                .filter_map(|(i, c)| box_2d_full(c, &cam.bev_to_image, cam.image_size, cfg).map(|(rect, full)| Box2dTarget { object: i, rect, full }))
                .collect()
        })
        .collect()
}

/// The metadata of sample `index`.
pub fn sample_meta(nusc: &NuScenes, index: usize) -> PipelineResult<SampleMeta> {
    let s = nusc.samples.get(index).ok_or(PipelineError::SampleIndex { index, len: nusc.samples.len() })?;
    let scene = &nusc.scenes[s.scene];
    let prev_sample = s.prev.and_then(|t| nusc.sample_index(t));
    let prev = prev_sample.map(|i| &nusc.samples[i]);
    Ok(SampleMeta {
        index,
        token: s.token,
        timestamp: s.timestamp,
        scene: s.scene,
        scene_token: scene.token,
        scene_name: scene.name.clone(),
        bev_to_global: s.bev_to_global(),
        lidar_token: s.lidar.token,
        camera_tokens: s.cameras.iter().map(|c| c.frame.token).collect(),
        camera_timestamps: s.cameras.iter().map(|c| c.frame.timestamp).collect(),
        prev_sample,
        prev_timestamp: prev.map(|p| p.timestamp),
        ego_motion: prev.map(|p| s.bev_to_global().inverse().compose(&p.bev_to_global())),
    })
}

/// The ground-truth boxes (detection classes only, table order) of sample `index` in its
/// un-augmented BEV frame, selected by `cfg` (see [`GtConfig`]).
pub fn select_gt_boxes(nusc: &NuScenes, index: usize, cfg: &GtConfig) -> PipelineResult<Vec<GtBox>> {
    Ok(gt_boxes(nusc, index)?
        .into_iter()
        .filter(|b| !cfg.drop_empty || b.num_lidar_pts + b.num_radar_pts > 0)
        .collect())
}

/// Every ground-truth box of a detection class (table order) of sample `index` in its
/// un-augmented BEV frame, empty ones included.
pub fn gt_boxes(nusc: &NuScenes, index: usize) -> PipelineResult<Vec<GtBox>> {
    let s = nusc.samples.get(index).ok_or(PipelineError::SampleIndex { index, len: nusc.samples.len() })?;
    Ok(s.annotations
        .iter()
        .filter_map(|&ai| {
            let a = &nusc.annotations[ai];
            let class = a.detection?;
            let attribute = a
                .attributes
                .first()
                .and_then(|&t| ATTRIBUTE_NAMES.iter().position(|n| *n == nusc.attributes[t].name));
            Some(GtBox {
                annotation: ai,
                token: a.token,
                instance: a.instance,
                class,
                attribute,
                bev: a.bev_box(s),
                num_lidar_pts: a.num_lidar_pts,
                num_radar_pts: a.num_radar_pts,
                visibility: a.visibility,
            })
        })
        .collect())
}

/// Plans the views of sample `index`: draws the BEV augmentation (one shared by the views, or
/// one per view) and each view's and camera's image augmentation from the streams of `key`,
/// builds the rigs, moves the boxes into each view's BEV frame and computes their 2D boxes.
/// Errors when a camera key frame is missing.
pub fn plan_sample(nusc: &NuScenes, index: usize, cfg: &PipelineConfig, key: AugKey) -> PipelineResult<SamplePlan> {
    let meta = sample_meta(nusc, index)?;
    let s = &nusc.samples[index];
    for (c, name) in CAMERAS.iter().enumerate() {
        if s.camera(c).is_none() {
            return Err(PipelineError::MissingCamera { sample: s.token.to_string(), camera: name });
        }
    }
    let base = select_gt_boxes(nusc, index, &cfg.gt)?;
    let n_views = if cfg.pair { 2 } else { 1 };
    let bev_to_global = s.bev_to_global();
    let mut views = Vec::with_capacity(n_views);
    for v in 0..n_views {
        let bev_stream = if cfg.bev.shared { 0 } else { v };
        let bev_aug: BevAug = draw_bev_aug(&cfg.bev, cfg.train, &mut key.rng(Stream::Bev(bev_stream)));
        let mut cameras = Vec::with_capacity(CAMERAS.len());
        let mut colors = Vec::with_capacity(CAMERAS.len());
        for cam in &s.cameras {
            let mut rng = key.rng(Stream::Image(v, cam.camera));
            let params = draw_image_aug(&cfg.image, [cam.width, cam.height], cfg.train, &mut rng);
            colors.push(draw_photometric(&cfg.image.photometric, cfg.train, &mut rng));
            cameras.push(CameraCalib::new(cam, &bev_to_global, &bev_aug, params));
        }
        let rig = CameraRig { cameras, bev_aug, bev_aug_matrix: bev_aug.matrix() };
        let boxes: Vec<GtBox> = base.iter().map(|b| GtBox { bev: bev_aug.apply_box(&b.bev), ..b.clone() }).collect();
        let bev: Vec<BevBox> = boxes.iter().map(|b| b.bev).collect();
        let boxes_2d = boxes_2d(&rig, &bev, &cfg.boxes_2d);
        views.push(ViewPlan { rig, colors, boxes, boxes_2d });
    }
    Ok(SamplePlan { meta, views })
}
