//! Batch glue: bevcon-data's [`Batch`] (flat f32 images, rigs in f64, boxes as structs) ->
//! bevcon-core's tensors on the model's device: [`DetectorInput`], [`BoxTargets`] per
//! sample, [`Box2d`] per (sample, camera, object), one [`ViewTensors`] per view.
//!
//! Dtypes (mixed precision, `train.precision`): the images, the only batch tensor that enters
//! the network as an activation, are cast to the model's compute dtype here; everything else
//! stays f32 (f64 for timestamps) because it is geometry or a target: the rig matrices (the
//! families compute reference points and sampling coordinates from them in f32), the lidar
//! depth points (depth-loss targets), the ground-truth boxes (targets, RoI geometry), the
//! CAN-bus vector (its ego-motion part is geometry; BEVFormer's CAN-bus MLP casts it at its
//! input).

use anyhow::{bail, Context, Result};
use bevcon_core::detector::{DetectorInput, FrameInput};
use bevcon_core::rig::RigTensors;
use bevcon_core::targets::{Box2d, BoxTargets};
use bevcon_data::pipeline::{Batch, BatchView, CameraRig, GtBox, ImageBatch, SampleMeta};
use candle_core::{DType, Device, Tensor};
use glam::{DMat3, DMat4};

use bevcon_data::can_bus::{can_bus_values, relative_to, CanBusExpansion, CAN_BUS_LEN};

/// One view of a batch as tensors.
#[derive(Debug, Clone)]
pub struct ViewTensors {
    /// Images `[B, N, 3, Hp, Wp]` (zero-padded at the bottom/right to the pad divisor) and the
    /// rig; no previous frames (the loader yields single frames).
    pub input: DetectorInput,
    /// One entry per sample, in the view's (augmented) BEV frame.
    pub targets: Vec<BoxTargets>,
    /// Every 2D box of every sample and camera of this view (network-input pixels).
    pub boxes2d: Vec<Box2d>,
}

/// A batch on the device.
#[derive(Debug, Clone)]
pub struct DeviceBatch {
    /// One view (plain training, inference) or two (BEVCon's pair: online, EMA).
    pub views: Vec<ViewTensors>,
    /// Sample metadata (tokens, `bev_to_global`), `[B]`.
    pub samples: Vec<SampleMeta>,
}

/// Row-major 16 floats of a glam (column-major) 4x4.
fn row_major4(m: &DMat4) -> [f32; 16] {
    m.transpose().to_cols_array().map(|x| x as f32)
}

/// Row-major 9 floats of a glam (column-major) 3x3.
fn row_major3(m: &DMat3) -> [f32; 9] {
    m.transpose().to_cols_array().map(|x| x as f32)
}

/// Rounds `x` up to a multiple of `d` (`d >= 1`).
pub fn pad_to(x: usize, d: usize) -> usize {
    x.div_ceil(d.max(1)) * d.max(1)
}

/// `[B, N, 3, H, W]` data -> tensor `[B, N, 3, Hp, Wp]` in `dtype` (the model's compute dtype),
/// zeros added at the bottom and right (`Hp`, `Wp` = H, W rounded up to `pad`).
pub fn images_to_tensor(images: &ImageBatch, pad: usize, dtype: DType, dev: &Device) -> Result<Tensor> {
    let [b, n, c, h, w] = images.shape;
    if images.data.len() != b * n * c * h * w {
        bail!("image batch: {} values for shape {:?}", images.data.len(), images.shape);
    }
    let t = Tensor::from_slice(&images.data, (b, n, c, h, w), dev)?.to_dtype(dtype)?;
    let (hp, wp) = (pad_to(h, pad), pad_to(w, pad));
    let t = if hp > h { t.pad_with_zeros(3, 0, hp - h)? } else { t };
    let t = if wp > w { t.pad_with_zeros(4, 0, wp - w)? } else { t };
    Ok(t)
}

/// Per-sample rigs (`[B]`, each with `N` cameras) -> tensors: intrinsics `[B, N, 3, 3]`,
/// cam_to_bev `[B, N, 4, 4]`, img_aug `[B, N, 3, 3]`, bev_aug `[B, 4, 4]`, bev_to_img
/// `[B, N, 4, 4]`; `image_hw` = the padded network input `(Hp, Wp)`. Padding at the bottom and
/// right does not move any pixel, so the matrices are the pipeline's unchanged.
pub fn rigs_to_tensors(rigs: &[CameraRig], image_hw: (usize, usize), dev: &Device) -> Result<RigTensors> {
    let b = rigs.len();
    let n = rigs.first().map_or(0, |r| r.cameras.len());
    if b == 0 || n == 0 || rigs.iter().any(|r| r.cameras.len() != n) {
        bail!("rigs: {b} samples with camera counts {:?}", rigs.iter().map(|r| r.cameras.len()).collect::<Vec<_>>());
    }
    let (mut k, mut c2b, mut aug, mut b2i, mut bev) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for r in rigs {
        bev.extend(row_major4(&r.bev_aug_matrix));
        for cam in &r.cameras {
            k.extend(row_major3(&cam.intrinsic));
            c2b.extend(row_major4(&cam.camera_to_bev));
            aug.extend(row_major3(&cam.img_aug));
            b2i.extend(row_major4(&cam.bev_to_image));
        }
    }
    Ok(RigTensors {
        intrinsics: Tensor::from_vec(k, (b, n, 3, 3), dev)?,
        cam_to_bev: Tensor::from_vec(c2b, (b, n, 4, 4), dev)?,
        img_aug: Tensor::from_vec(aug, (b, n, 3, 3), dev)?,
        bev_aug: Tensor::from_vec(bev, (b, 4, 4), dev)?,
        bev_to_img: Tensor::from_vec(b2i, (b, n, 4, 4), dev)?,
        image_hw,
    })
}

/// The instance id of a box: its nuScenes instance index, the same in both views of a pair.
fn instance_id(b: &GtBox) -> u64 {
    b.instance as u64
}

/// One sample's boxes -> `[k, 9]` rows `[cx, cy, cz, w, l, h, yaw, vx, vy]` (gravity centre,
/// `[w, l, h]`, yaw, velocity with 0 where unknown and `velocity_valid` false), labels in
/// `DetectionClass::ALL` order, instance ids.
pub fn boxes_to_targets(boxes: &[GtBox], dev: &Device) -> Result<BoxTargets> {
    let mut rows = Vec::with_capacity(boxes.len() * 9);
    let mut valid = Vec::with_capacity(boxes.len());
    for b in boxes {
        let v = b.bev.velocity;
        let known = v.x.is_finite() && v.y.is_finite();
        let (vx, vy) = if known { (v.x, v.y) } else { (0.0, 0.0) };
        let (c, s) = (b.bev.center, b.bev.wlh);
        rows.extend([c.x, c.y, c.z, s.x, s.y, s.z, b.bev.yaw, vx, vy].map(|x| x as f32));
        valid.push(known);
    }
    let t = BoxTargets {
        boxes: Tensor::from_vec(rows, (boxes.len(), 9), dev)?,
        labels: boxes.iter().map(|b| b.class.index() as u32).collect(),
        velocity_valid: valid,
        instance_ids: boxes.iter().map(instance_id).collect(),
    };
    t.check().context("ground-truth boxes")?;
    Ok(t)
}

/// One view -> tensors (see [`ViewTensors`]; images in `dtype`).
pub fn view_to_tensors(view: &BatchView, pad: usize, dtype: DType, dev: &Device) -> Result<ViewTensors> {
    let images = images_to_tensor(&view.images, pad, dtype, dev)?;
    let (_, _, _, hp, wp) = images.dims5()?;
    let rig = rigs_to_tensors(&view.rigs, (hp, wp), dev)?;
    let targets = view.boxes.iter().map(|b| boxes_to_targets(b, dev)).collect::<Result<Vec<_>>>()?;
    let mut boxes2d = Vec::new();
    for (sample, per_cam) in view.boxes_2d.iter().enumerate() {
        for (camera, list) in per_cam.iter().enumerate() {
            for t in list {
                let obj = view.boxes.get(sample).and_then(|bs| bs.get(t.object));
                let Some(obj) = obj else {
                    bail!("2D box of sample {sample} camera {camera} names object {} of {}", t.object, view.boxes.get(sample).map_or(0, |b| b.len()));
                };
                boxes2d.push(Box2d { sample, camera, instance_id: instance_id(obj), rect: t.rect.map(|x| x as f32), full: t.full.map(|x| x as f32) });
            }
        }
    }
    let depth_points = lidar_depth_to_tensor(&view.lidar_depth, dev)?;
    Ok(ViewTensors { input: DetectorInput { current: FrameInput { images, rig, depth_points, can_bus: None, timestamp: None }, previous: Vec::new() }, targets, boxes2d })
}

/// The view's lidar depth points `[B][N][k]` -> `[B, N, P, 3]` (P = the most points of a
/// camera, at least 1; shorter lists padded with rows of depth 0); `None` when the view has none.
pub fn lidar_depth_to_tensor(points: &[Vec<Vec<[f32; 3]>>], dev: &Device) -> Result<Option<Tensor>> {
    if points.is_empty() {
        return Ok(None);
    }
    let n = points[0].len();
    if points.iter().any(|p| p.len() != n) {
        bail!("lidar depth: camera counts {:?} differ between samples", points.iter().map(|p| p.len()).collect::<Vec<_>>());
    }
    let most = points.iter().flatten().map(|c| c.len()).max().unwrap_or(0).max(1);
    let mut v = vec![0f32; points.len() * n * most * 3];
    for (b, cams) in points.iter().enumerate() {
        for (c, pts) in cams.iter().enumerate() {
            let o = (b * n + c) * most * 3;
            for (i, p) in pts.iter().enumerate() {
                v[o + i * 3..o + i * 3 + 3].copy_from_slice(p);
            }
        }
    }
    Ok(Some(Tensor::from_vec(v, (points.len(), n, most, 3), dev)?))
}

/// A whole batch -> tensors. Every view's frame carries the samples' CAN-bus vectors
/// ([`FrameInput::can_bus`], `[B, 18]`) as a frame without a previous one (translation and
/// angle delta 0); [`super::temporal::PrevFrames::attach`] makes them relative to the queue.
/// Images in `dtype` (the model's: `run::model::model_dtype`), the rest f32 / f64 (module doc).
pub fn batch_to_device(batch: &Batch, pad: usize, dtype: DType, dev: &Device, can: Option<&CanBusExpansion>) -> Result<DeviceBatch> {
    let mut views = batch.views.iter().map(|v| view_to_tensors(v, pad, dtype, dev)).collect::<Result<Vec<_>>>()?;
    let abs = samples_can_bus(&batch.samples, can)?;
    let rel: Vec<[f64; CAN_BUS_LEN]> = abs.iter().map(|a| relative_to(a, None)).collect();
    let t = can_bus_tensor(&rel, dev)?;
    let ts = timestamps_tensor(&batch.samples, dev)?;
    for v in &mut views {
        v.input.current.can_bus = Some(t.clone());
        v.input.current.timestamp = Some(ts.clone());
    }
    Ok(DeviceBatch { views, samples: batch.samples.clone() })
}

/// The samples' key-frame timestamps as a `[B]` f64 tensor of seconds ([`FrameInput::timestamp`]).
pub fn timestamps_tensor(samples: &[SampleMeta], dev: &Device) -> Result<Tensor> {
    let v: Vec<f64> = samples.iter().map(|m| m.timestamp as f64 * 1e-6).collect();
    Ok(Tensor::from_vec(v, samples.len(), dev)?)
}

/// The absolute CAN-bus vector of a sample (`bevcon_data::can_bus`): its LIDAR_TOP ego pose,
/// and the CAN bus expansion's message values when `can` has the sample's scene.
pub fn sample_can_bus(meta: &SampleMeta, can: Option<&CanBusExpansion>) -> Result<[f64; CAN_BUS_LEN]> {
    let poses = match can {
        Some(c) => c.poses(&meta.scene_name).context("reading the CAN bus expansion")?,
        None => None,
    };
    Ok(can_bus_values(&meta.bev_to_global, meta.timestamp, poses.as_deref().map(|v| v.as_slice())))
}

/// [`sample_can_bus`] of every sample.
pub fn samples_can_bus(samples: &[SampleMeta], can: Option<&CanBusExpansion>) -> Result<Vec<[f64; CAN_BUS_LEN]>> {
    samples.iter().map(|m| sample_can_bus(m, can)).collect()
}

/// `[B, 18]` f32 of per-sample vectors.
pub fn can_bus_tensor(values: &[[f64; CAN_BUS_LEN]], dev: &Device) -> Result<Tensor> {
    let flat: Vec<f32> = values.iter().flatten().map(|&x| x as f32).collect();
    Ok(Tensor::from_vec(flat, (values.len(), CAN_BUS_LEN), dev)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_adds_zeros_at_bottom_and_right_only() {
        let data: Vec<f32> = (0..2 * 3 * 5 * 7).map(|i| i as f32 + 1.0).collect();
        let ib = ImageBatch { data, shape: [1, 2, 3, 5, 7] };
        let t = images_to_tensor(&ib, 4, DType::F32, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[1, 2, 3, 8, 8]);
        let flat: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        // pixel (0, 0) of camera 0 channel 0 is the first value; row 5.. and column 7 are zero
        assert_eq!(flat[0], 1.0);
        assert_eq!(flat[6], 7.0);
        assert_eq!(flat[7], 0.0);
        assert!(flat[5 * 8..8 * 8].iter().all(|&x| x == 0.0));
        assert_eq!(flat[8], 8.0);
    }

    #[test]
    fn glam_matrices_become_row_major() {
        let m = DMat4::from_cols_array_2d(&[[1., 2., 3., 4.], [5., 6., 7., 8.], [9., 10., 11., 12.], [13., 14., 15., 16.]]);
        // column 0 is (1, 2, 3, 4): the first row is (1, 5, 9, 13)
        assert_eq!(&row_major4(&m)[..4], &[1., 5., 9., 13.]);
        let t = DMat4::from_translation(glam::DVec3::new(7.0, 8.0, 9.0));
        let r = row_major4(&t);
        assert_eq!((r[3], r[7], r[11]), (7.0, 8.0, 9.0));
    }
}
