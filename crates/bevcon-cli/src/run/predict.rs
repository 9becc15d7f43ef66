//! Inference on a split -> a nuScenes results file, and its evaluation.
//!
//! Each detection (gravity centre, `[w, l, h]`, yaw, velocity in the sample's BEV frame, which
//! in test mode is not augmented; any BEV augmentation is undone anyway) becomes a global box
//! through bevcon-data (`BevBox::to_global` with the sample's `bev_to_global`): translation =
//! the global gravity centre, size `[w, l, h]`, rotation = ego rotation x yaw quaternion
//! `[w, x, y, z]`, velocity = the BEV velocity rotated into the global frame.
//!
//! Attribute rule (mmdet3d's / BEVFormer's `output_to_nusc_box` + `lidar_nusc_box_to_global`
//! converter): with speed = |(vx, vy)|,
//! - speed > 0.2 m/s: car, truck, bus, trailer, construction_vehicle -> `vehicle.moving`;
//!   bicycle, motorcycle -> `cycle.with_rider`; others -> the class default;
//! - otherwise: pedestrian -> `pedestrian.standing`; bus -> `vehicle.stopped`; others -> the
//!   class default;
//! - class defaults: car, truck, trailer, construction_vehicle -> `vehicle.parked`; bus ->
//!   `vehicle.moving`; pedestrian -> `pedestrian.moving`; bicycle, motorcycle ->
//!   `cycle.without_rider`; barrier, traffic_cone -> `""`.

use anyhow::{anyhow, bail, Context, Result};
use bevcon_core::detector::Detection;
use bevcon_core::view::History;
use bevcon_data::boxes::{BevBox, DetectionClass, GlobalBox};
use bevcon_data::geometry::Pose;
use bevcon_data::pipeline::SampleMeta;
use bevcon_data::NuScenes;
use bevcon_eval::results::{camera_meta, read_results, write_results, Submission};
use bevcon_eval::{DetectionBox, DetectionConfig, EvalBoxes, EvalOutcome, ResultsFileEval};
use candle_core::{Device, Tensor};
use glam::{DMat4, DVec2, DVec3};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::Path;
use std::sync::Arc;

use super::batch::batch_to_device;
use super::data::{loader, split_indices};
use super::family::{FamilyDetector, VideoPredict};
use super::temporal::PrevFrames;
use crate::config::{RunConfig, TemporalInference, TemporalSampling};

/// Speed above which a box counts as moving (m/s), as mmdet3d's converter.
pub const MOVING_SPEED: f64 = 0.2;

/// The attribute of a predicted box of `class` moving at `speed` m/s (see the module docs).
pub fn attribute_for(class: DetectionClass, speed: f64) -> &'static str {
    use DetectionClass::*;
    let default = match class {
        Car | Truck | Trailer | ConstructionVehicle => "vehicle.parked",
        Bus => "vehicle.moving",
        Pedestrian => "pedestrian.moving",
        Bicycle | Motorcycle => "cycle.without_rider",
        Barrier | TrafficCone => "",
    };
    if speed > MOVING_SPEED {
        match class {
            Car | Truck | Bus | Trailer | ConstructionVehicle => "vehicle.moving",
            Bicycle | Motorcycle => "cycle.with_rider",
            _ => default,
        }
    } else {
        match class {
            Pedestrian => "pedestrian.standing",
            Bus => "vehicle.stopped",
            _ => default,
        }
    }
}

/// A detection in the (possibly augmented) BEV frame of its sample -> the un-augmented BEV box.
/// `bev_aug` maps the BEV frame to the augmented one (rotation, uniform scale, mirrors).
pub fn unaugment(det: &Detection, bev_aug: &DMat4) -> BevBox {
    let [cx, cy, cz, w, l, h, yaw, vx, vy] = det.bev_box.map(f64::from);
    let inv = bev_aug.inverse();
    let center = inv.transform_point3(DVec3::new(cx, cy, cz));
    let heading = inv.transform_vector3(DVec3::new(yaw.cos(), yaw.sin(), 0.0));
    let vel = inv.transform_vector3(DVec3::new(vx, vy, 0.0));
    let scale = inv.determinant().abs().cbrt();
    BevBox { center, wlh: DVec3::new(w, l, h) * scale, yaw: heading.y.atan2(heading.x), velocity: DVec2::new(vel.x, vel.y) }
}

/// One detection -> a submission box (global frame).
pub fn to_detection_box(det: &Detection, bev_aug: &DMat4, meta: &SampleMeta) -> Result<DetectionBox> {
    let class = *DetectionClass::ALL.get(det.label as usize).ok_or_else(|| anyhow!("detection label {} is not a class index", det.label))?;
    let bev = unaugment(det, bev_aug);
    let g = GlobalBox::from_nubox(&bev.to_global(&meta.bev_to_global));
    let mut b = DetectionBox::new(class, g.translation, g.size, g.rotation);
    b.velocity = g.velocity;
    b.detection_score = f64::from(det.score);
    let speed = (g.velocity[0] * g.velocity[0] + g.velocity[1] * g.velocity[1]).sqrt();
    b.attribute_name = attribute_for(class, speed);
    Ok(b)
}

/// The carried state of video-mode inference: the last frame's representation and where it is.
struct VideoState {
    repr: Tensor,
    sample: usize,
    can_bus: [f64; 18],
    bev_to_global: Pose,
    bev_aug: DMat4,
}

/// Runs the detector (eval mode) on every sample of `split`, in split order, and returns the
/// submission (every sample present, possibly with no box). Temporal families
/// (`queue_length > 1`): with `eval.temporal: video` and a family that has it, samples run one by one and each
/// frame's representation is carried to the next sample when that sample's predecessor is the
/// frame (the reference's video test mode); otherwise each sample gets its `queue_length - 1`
/// latest previous frames.
pub fn predict_split(
    model: &dyn FamilyDetector,
    queue_length: usize,
    nusc: &Arc<NuScenes>,
    cfg: &RunConfig,
    split: &str,
    device: &Device,
    show_progress: bool,
) -> Result<Submission> {
    let video = if queue_length > 1 && cfg.eval.temporal == TemporalInference::Video { model.video() } else { None };
    // The dtype the model was built in (training's validation and inference alike).
    let dtype = super::model::model_dtype(cfg, device);
    let prev = if video.is_some() {
        None
    } else {
        PrevFrames::new(Arc::clone(nusc), &cfg.data.pipeline, queue_length, TemporalSampling::Latest, 0, cfg.data.pad_divisor, dtype, device.clone())
    };
    let samples = split_indices(nusc, split, "predict")?;
    let n = samples.len();
    let mut test_loader = cfg.test_loader();
    if video.is_some() {
        test_loader.batch_size = 1;
    }
    let ld = loader(nusc, samples, cfg.data.pipeline.test_mode(), test_loader)?;
    let mut state: Option<VideoState> = None;
    let can = bevcon_data::can_bus::CanBusExpansion::open(&nusc.dataroot);
    let bar = if show_progress { ProgressBar::new(n as u64) } else { ProgressBar::hidden() };
    if let Ok(style) = ProgressStyle::with_template("predict {elapsed_precise} [{bar:30}] {pos}/{len} samples ({per_sec}, eta {eta})") {
        bar.set_style(style.progress_chars("=> "));
    }
    let mut results = EvalBoxes::new();
    for batch in ld.epoch(0) {
        let batch = batch.with_context(|| format!("loading split `{split}`"))?;
        let mut db = batch_to_device(&batch, cfg.data.pad_divisor, dtype, device, can.as_ref())?;
        if let Some(p) = &prev {
            p.attach(&batch, &mut db)?;
        }
        let view = db.views.first().ok_or_else(|| anyhow!("a batch without views"))?;
        let dets = match video {
            Some(v) => video_step(v, &view.input.current, &db.samples, &batch.views[0].rigs, &mut state, can.as_ref(), device)?,
            None => model.detector().predict(&view.input).context("model inference")?,
        };
        if dets.len() != db.samples.len() {
            bail!("the model returned {} samples' detections for a batch of {}", dets.len(), db.samples.len());
        }
        for ((meta, sample_dets), rig) in db.samples.iter().zip(&dets).zip(&batch.views[0].rigs) {
            let boxes = sample_dets.iter().map(|d| to_detection_box(d, &rig.bev_aug_matrix, meta)).collect::<Result<Vec<_>>>()?;
            results.add_boxes(&meta.token.to_string(), boxes);
        }
        bar.inc(db.samples.len() as u64);
    }
    bar.finish_and_clear();
    Ok(Submission { meta: camera_meta(), results })
}

/// One sample of video-mode inference: the history is the carried state when it is this
/// sample's predecessor (`prev_to_cur = bev_aug(cur) * inverse(bev_to_global(cur)) *
/// bev_to_global(prev) * inverse(bev_aug(prev))`), none otherwise (scene start, or a split
/// whose order skips frames).
fn video_step(
    v: &dyn VideoPredict,
    frame: &bevcon_core::detector::FrameInput,
    samples: &[SampleMeta],
    rigs: &[bevcon_data::pipeline::CameraRig],
    state: &mut Option<VideoState>,
    can: Option<&bevcon_data::can_bus::CanBusExpansion>,
    device: &Device,
) -> Result<Vec<Vec<Detection>>> {
    let (meta, rig) = match (samples, rigs) {
        ([m], [r]) => (m, r),
        _ => bail!("video-mode inference needs batches of one sample, got {}", samples.len()),
    };
    let history = match state.as_ref() {
        Some(s) if meta.prev_sample == Some(s.sample) => {
            let t = rig.bev_aug_matrix * meta.bev_to_global.matrix().inverse() * s.bev_to_global.matrix() * s.bev_aug.inverse();
            let m = Tensor::from_vec(t.transpose().to_cols_array().map(|x| x as f32).to_vec(), (1, 4, 4), device)?;
            Some(History::new(s.repr.clone(), m))
        }
        _ => None,
    };
    // the CAN-bus vector relative to the carried frame (the reference's forward_test), else as
    // a first frame
    let abs = super::batch::sample_can_bus(meta, can)?;
    let prev_can = state.as_ref().filter(|_| history.is_some()).map(|s| s.can_bus);
    let mut frame = frame.clone();
    frame.can_bus = Some(super::batch::can_bus_tensor(&[bevcon_data::can_bus::relative_to(&abs, prev_can.as_ref())], device)?);
    let (dets, repr) = v.predict_frame(&frame, history.as_ref())?;
    *state = Some(VideoState { repr, sample: meta.index, can_bus: abs, bev_to_global: meta.bev_to_global, bev_aug: rig.bev_aug_matrix });
    Ok(dets)
}

/// Writes the submission to `path` and reads it back through the eval crate's validating
/// reader (the devkit's rules). Returns the number of boxes.
pub fn write_validated(path: &Path, sub: &Submission) -> Result<usize> {
    if let Some(parent) = path.parent() {
        if !parent.as_os_str().is_empty() {
            std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        }
    }
    write_results(path, sub).with_context(|| format!("writing results {}", path.display()))?;
    let back = read_results(path, 500).with_context(|| format!("validating the written results {}", path.display()))?;
    Ok(back.results.num_boxes())
}

/// The evaluation config of `eval.config`: `detection_cvpr_2019` or a devkit-format JSON file.
pub fn eval_config(name: &str) -> Result<DetectionConfig> {
    if name == "detection_cvpr_2019" {
        return Ok(DetectionConfig::cvpr_2019());
    }
    let bytes = std::fs::read(name).with_context(|| format!("eval.config: reading {name}"))?;
    DetectionConfig::from_json(&bytes).with_context(|| format!("eval.config: {name}"))
}

/// Evaluates a results file on `split`, writing `metrics_summary.json`, `metrics_details.json`
/// (and `plots/` if `plots`) into `out`.
pub fn evaluate_file(nusc: &NuScenes, results: &Path, split: &str, cfg: &DetectionConfig, out: &Path, plots: bool) -> Result<EvalOutcome> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let job = ResultsFileEval { results: results.to_path_buf(), split: split.to_string(), cfg: cfg.clone(), out_dir: out.to_path_buf(), plots };
    bevcon_eval::evaluate_results_file(nusc, &job).with_context(|| format!("evaluating {} on split `{split}`", results.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attribute_follows_speed_and_class() {
        use DetectionClass::*;
        assert_eq!(attribute_for(Car, 0.5), "vehicle.moving");
        assert_eq!(attribute_for(Car, 0.1), "vehicle.parked");
        assert_eq!(attribute_for(Bus, 0.1), "vehicle.stopped");
        assert_eq!(attribute_for(Pedestrian, 0.1), "pedestrian.standing");
        assert_eq!(attribute_for(Pedestrian, 1.0), "pedestrian.moving");
        assert_eq!(attribute_for(Bicycle, 1.0), "cycle.with_rider");
        assert_eq!(attribute_for(Motorcycle, 0.0), "cycle.without_rider");
        assert_eq!(attribute_for(Barrier, 3.0), "");
        for c in DetectionClass::ALL {
            for s in [0.0, 1.0] {
                let a = attribute_for(c, s);
                assert!(a.is_empty() || c.attributes().contains(&a), "{c:?} {a}");
            }
        }
    }

    #[test]
    fn unaugment_inverts_rotation_scale_and_flip() {
        let det = Detection { bev_box: [10.0, 2.0, 0.5, 2.0, 4.0, 1.5, 0.3, 1.0, 0.0], label: 0, score: 0.5 };
        assert!((unaugment(&det, &DMat4::IDENTITY).yaw - 0.3).abs() < 1e-6);
        // augmentation: rotate by 0.4 rad, scale 1.1, mirror y -> -y
        let aug = DMat4::from_scale(DVec3::new(1.0, -1.0, 1.0)) * DMat4::from_scale(DVec3::splat(1.1)) * DMat4::from_rotation_z(0.4);
        let orig = BevBox { center: DVec3::new(10.0, 2.0, 0.5), wlh: DVec3::new(2.0, 4.0, 1.5), yaw: 0.3, velocity: DVec2::new(1.0, 0.0) };
        let c = aug.transform_point3(orig.center);
        let h = aug.transform_vector3(DVec3::new(0.3f64.cos(), 0.3f64.sin(), 0.0));
        let v = aug.transform_vector3(DVec3::new(1.0, 0.0, 0.0));
        let w = orig.wlh * 1.1;
        let det = Detection { bev_box: [c.x, c.y, c.z, w.x, w.y, w.z, h.y.atan2(h.x), v.x, v.y].map(|x| x as f32), label: 0, score: 0.5 };
        let back = unaugment(&det, &aug);
        assert!((back.center - orig.center).length() < 1e-4, "{back:?}");
        assert!((back.wlh - orig.wlh).length() < 1e-4);
        assert!((back.yaw - orig.yaw).abs() < 1e-5);
        assert!((back.velocity - orig.velocity).length() < 1e-5);
    }
}
