//! Previous frames for temporal families (BEVFormer's queue): the loader yields single frames,
//! so the glue loads each sample's predecessors itself and attaches them to every view as
//! `DetectorInput::previous` (oldest first), each with its `[B, 4, 4]` transform to the view's
//! current (augmented) BEV frame.
//!
//! Choices (documented in docs/usage.md):
//! - which predecessors (`data.temporal_sampling`): in training `reference` = BEVFormer's queue,
//!   `queue_length - 1` of the last `queue_length` samples of the scene (one of them dropped at
//!   random, drawn from a ChaCha8 stream keyed by (loader seed, epoch, sample), so resume stays
//!   exact), or `latest` = the `queue_length - 1` immediately preceding samples; inference always
//!   uses the latest;
//! - previous frames go through the test-mode pipeline (no augmentation; deterministic resize
//!   and crop to the same size), so their BEV frame is the raw one;
//! - a batch gets as many previous frames as its sample with the shortest history has (at the
//!   start of a scene: none, like the reference's `prev_bev = None`);
//! - `prev_to_cur = bev_aug(current view) * inverse(bev_to_global(current)) *
//!   bev_to_global(previous)`.

use anyhow::{bail, Context, Result};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use bevcon_core::detector::FrameInput;
use bevcon_data::pipeline::loader::build_batch;
use bevcon_data::pipeline::{Batch, PipelineConfig};
use bevcon_data::NuScenes;
use candle_core::{DType, Device, Tensor};
use glam::DMat4;
use std::sync::Arc;

use super::batch::{can_bus_tensor, images_to_tensor, rigs_to_tensors, samples_can_bus, timestamps_tensor, DeviceBatch};
use bevcon_data::can_bus::{relative_to, CanBusExpansion};
use crate::config::TemporalSampling;

/// Loads and attaches previous frames.
pub struct PrevFrames {
    nusc: Arc<NuScenes>,
    pipeline: PipelineConfig,
    count: usize,
    pad: usize,
    /// The model's compute dtype (the images').
    dtype: DType,
    device: Device,
    /// `Some(seed)`: the reference's random queue (training); `None`: the latest frames.
    random: Option<u64>,
    /// The CAN bus expansion of the dataroot, when present.
    can: Option<Arc<CanBusExpansion>>,
}

/// The first 8 bytes of the ChaCha key of the queue draw (so it shares no stream with the
/// pipeline's augmentation).
const QUEUE_STREAM: u64 = 0x7175_6575_655f_6276; // "queue_bv"

impl PrevFrames {
    /// `queue_length` frames per sample (the current one + `queue_length - 1` previous);
    /// `None` when `queue_length <= 1`. `pipeline` is the run's pipeline (its test mode is used).
    /// `sampling` + `seed`: how training picks the frames; inference passes
    /// [`TemporalSampling::Latest`].
    pub fn new(
        nusc: Arc<NuScenes>,
        pipeline: &PipelineConfig,
        queue_length: usize,
        sampling: TemporalSampling,
        seed: u64,
        pad: usize,
        dtype: DType,
        device: Device,
    ) -> Option<PrevFrames> {
        let random = (sampling == TemporalSampling::Reference).then_some(seed);
        let can = CanBusExpansion::open(&nusc.dataroot).map(Arc::new);
        (queue_length > 1).then(|| PrevFrames { nusc, pipeline: pipeline.test_mode(), count: queue_length - 1, pad, dtype, device, random, can })
    }

    /// Up to `n` predecessors of sample `i` in its scene, newest first.
    fn predecessors(&self, i: usize, n: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(n);
        let mut cur = i;
        while out.len() < n {
            let Some(p) = self.nusc.samples.get(cur).and_then(|s| s.prev).and_then(|t| self.nusc.sample_index(t)) else { break };
            out.push(p);
            cur = p;
        }
        out
    }

    /// The chosen predecessors of sample `i` in `epoch`, newest first (at most `count`).
    fn choose(&self, i: usize, epoch: usize) -> Vec<usize> {
        match self.random {
            None => self.predecessors(i, self.count),
            Some(seed) => {
                let mut c = self.predecessors(i, self.count + 1);
                if c.len() == self.count + 1 {
                    let mut key = [0u8; 32];
                    key[0..8].copy_from_slice(&QUEUE_STREAM.to_le_bytes());
                    key[8..16].copy_from_slice(&seed.to_le_bytes());
                    key[16..24].copy_from_slice(&(epoch as u64).to_le_bytes());
                    key[24..32].copy_from_slice(&(i as u64).to_le_bytes());
                    let drop = (ChaCha8Rng::from_seed(key).next_u64() % c.len() as u64) as usize;
                    c.remove(drop);
                }
                c.truncate(self.count);
                c
            }
        }
    }

    /// Attaches the previous frames of `batch`'s samples to every view of `db`.
    pub fn attach(&self, batch: &Batch, db: &mut DeviceBatch) -> Result<()> {
        let chosen: Vec<Vec<usize>> = batch.samples.iter().map(|m| self.choose(m.index, batch.epoch)).collect();
        let depth = chosen.iter().map(|c| c.len()).min().unwrap_or(0);
        // levels[k] = the k-th chosen predecessor of every sample, newest first.
        let mut levels: Vec<Batch> = Vec::with_capacity(depth);
        for k in 0..depth {
            let idx: Vec<usize> = chosen.iter().map(|c| c[k]).collect();
            levels.push(build_batch(&self.nusc, &self.pipeline, &idx, 0, 0, 0).context("loading previous frames")?);
        }
        if levels.is_empty() {
            return Ok(());
        }
        // CAN-bus vectors by the reference's queue rule: the oldest frame has no predecessor,
        // every later frame (the current one last) is relative to the one before it.
        let can = self.can.as_deref();
        let mut before: Option<Vec<[f64; 18]>> = None;
        let mut frames = Vec::with_capacity(levels.len());
        for level in levels.iter().rev() {
            let view = level.views.first().context("previous frame batch without a view")?;
            let images = images_to_tensor(&view.images, self.pad, self.dtype, &self.device)?;
            let (_, _, _, hp, wp) = images.dims5()?;
            let rig = rigs_to_tensors(&view.rigs, (hp, wp), &self.device)?;
            let abs = samples_can_bus(&level.samples, can)?;
            let mut frame = FrameInput::new(images, rig);
            frame.can_bus = Some(can_bus_tensor(&relative_vectors(&abs, before.as_deref()), &self.device)?);
            frame.timestamp = Some(timestamps_tensor(&level.samples, &self.device)?);
            before = Some(abs);
            frames.push((frame, level));
        }
        let cur_abs = samples_can_bus(&batch.samples, can)?;
        let cur_can = can_bus_tensor(&relative_vectors(&cur_abs, before.as_deref()), &self.device)?;
        for (v, view) in db.views.iter_mut().enumerate() {
            let cur_rigs = &batch.views.get(v).context("view index")?.rigs;
            let mut previous = Vec::with_capacity(frames.len());
            for (frame, level) in &frames {
                let mut m = Vec::with_capacity(16 * batch.samples.len());
                for (s, (cur, prev)) in batch.samples.iter().zip(&level.samples).enumerate() {
                    let prev_rig = level.views[0].rigs.get(s).context("previous rig")?;
                    let cur_rig = cur_rigs.get(s).context("current rig")?;
                    let t: DMat4 = cur_rig.bev_aug_matrix * cur.bev_to_global.matrix().inverse() * prev.bev_to_global.matrix() * prev_rig.bev_aug_matrix.inverse();
                    m.extend(t.transpose().to_cols_array().map(|x| x as f32));
                }
                let b = batch.samples.len();
                previous.push((frame.clone(), Tensor::from_vec(m, (b, 4, 4), &self.device)?));
            }
            if view.input.current.images.dims()[3..] != previous[0].0.images.dims()[3..] {
                bail!(
                    "previous frames are {:?} but the current frames {:?} (data.pipeline.image.final_size)",
                    previous[0].0.images.dims(),
                    view.input.current.images.dims()
                );
            }
            view.input.previous = previous;
            view.input.current.can_bus = Some(cur_can.clone());
        }
        Ok(())
    }
}

/// Per-sample [`relative_to`] against the previous frame's vectors (none: the first frame).
fn relative_vectors(abs: &[[f64; 18]], prev: Option<&[[f64; 18]]>) -> Vec<[f64; 18]> {
    abs.iter().enumerate().map(|(i, a)| relative_to(a, prev.and_then(|p| p.get(i)))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::batch::batch_to_device;
    use bevcon_data::pipeline::{Loader, LoaderConfig};
    use bevcon_data::testkit::TinyWorld;

    /// A TinyWorld (2 scenes x 3 samples, ego at 5 m/s along +x, sensor files) and a pair
    /// pipeline at the images' own size.
    fn tiny() -> (tempfile::TempDir, Arc<NuScenes>, PipelineConfig) {
        let dir = tempfile::tempdir().unwrap();
        TinyWorld { sensor_files: true, ..TinyWorld::default() }.write(dir.path(), "v1.0-tiny").unwrap();
        let nusc = Arc::new(NuScenes::open(dir.path(), "v1.0-tiny").unwrap());
        let mut p = PipelineConfig { pair: true, ..PipelineConfig::default() };
        p.image.final_size = [160, 90];
        (dir, nusc, p)
    }

    #[test]
    fn previous_frames_are_the_scene_predecessors_with_their_ego_motion() {
        let (_dir, nusc, pipeline) = tiny();
        // samples 0..3 are scene 0: sample 2 has two predecessors, sample 1 one
        let loader = Loader::new(nusc.clone(), vec![2, 1], pipeline.clone(), LoaderConfig { batch_size: 2, shuffle: false, ..LoaderConfig::default() }).unwrap();
        let batch = loader.batch(0, 0).unwrap();
        let mut db = batch_to_device(&batch, 32, DType::F32, &Device::Cpu, None).unwrap();
        let prev = PrevFrames::new(nusc.clone(), &pipeline, 3, TemporalSampling::Latest, 0, 32, DType::F32, Device::Cpu).unwrap();
        prev.attach(&batch, &mut db).unwrap();
        for (v, view) in db.views.iter().enumerate() {
            // the batch is limited by sample 1's single predecessor
            assert_eq!(view.input.previous.len(), 1);
            let (frame, to_cur) = &view.input.previous[0];
            assert_eq!(frame.images.dims(), view.input.current.images.dims());
            assert_eq!(frame.images.dims(), &[2, 6, 3, 96, 160]);
            let m: Vec<f32> = to_cur.flatten_all().unwrap().to_vec1().unwrap();
            for s in 0..2 {
                let t = &m[s * 16..(s + 1) * 16];
                // expected: current view's BEV augmentation applied to the raw ego motion
                let cur = &batch.samples[s];
                let p = &nusc.samples[cur.prev_sample.unwrap()];
                let raw = cur.bev_to_global.matrix().inverse() * p.bev_to_global().matrix();
                let exp = (batch.views[v].rigs[s].bev_aug_matrix * raw).transpose().to_cols_array();
                for (a, b) in t.iter().zip(exp.iter()) {
                    assert!((f64::from(*a) - b).abs() < 1e-4, "{t:?} vs {exp:?}");
                }
                // un-augmented, the previous origin lies behind the ego (driving along +x)
                let back = batch.views[v].rigs[s].bev_aug_matrix.inverse().transform_point3(glam::DVec3::new(f64::from(t[3]), f64::from(t[7]), f64::from(t[11])));
                assert!(back.x < -1.0 && back.y.abs() < 0.1, "{back:?}");
            }
        }
        // CAN bus (issue 25): the previous frame is the queue's first (translation and angle
        // delta 0), the current one is relative to it, by hand from the two ego poses
        // (TinyWorld drives along +x at 5 m/s, 2 Hz, no CAN bus expansion: 7..16 are 0)
        for view in &db.views {
            let cur: Vec<Vec<f32>> = view.input.current.can_bus.as_ref().unwrap().to_vec2().unwrap();
            let prev: Vec<Vec<f32>> = view.input.previous[0].0.can_bus.as_ref().unwrap().to_vec2().unwrap();
            for s in 0..2 {
                let (c, p) = (&batch.samples[s].bev_to_global, &nusc.samples[batch.samples[s].prev_sample.unwrap()].bev_to_global());
                let d = c.translation - p.translation;
                assert!((f64::from(cur[s][0]) - d.x).abs() < 1e-3 && (d.x - 2.5).abs() < 1e-6, "{:?}", cur[s]);
                assert!(cur[s][1].abs() < 1e-3 && cur[s][2].abs() < 1e-3 && cur[s][17].abs() < 1e-4);
                let q = bevcon_data::geometry::quat_to_wxyz(c.rotation);
                for k in 0..4 {
                    assert!((f64::from(cur[s][3 + k]) - q[k]).abs() < 1e-6);
                }
                assert!(cur[s][7..16].iter().all(|&x| x == 0.0));
                assert!(prev[s][0..3].iter().all(|&x| x == 0.0) && prev[s][17] == 0.0);
                assert_eq!(prev[s][16], cur[s][16], "same heading, same yaw in radians");
            }
        }
        // a batch whose samples all start their scene gets no previous frame
        let loader = Loader::new(nusc.clone(), vec![0], pipeline.clone(), LoaderConfig { batch_size: 1, shuffle: false, ..LoaderConfig::default() }).unwrap();
        let batch = loader.batch(0, 0).unwrap();
        let mut db = batch_to_device(&batch, 32, DType::F32, &Device::Cpu, None).unwrap();
        prev.attach(&batch, &mut db).unwrap();
        assert!(db.views[0].input.previous.is_empty());
    }

    #[test]
    fn reference_queue_drops_one_of_the_last_frames_at_random_and_repeatably() {
        let (_dir, nusc, pipeline) = tiny();
        // scene 0 = samples 0, 1, 2: sample 2's predecessors are 1 then 0
        let latest = PrevFrames::new(nusc.clone(), &pipeline, 2, TemporalSampling::Latest, 0, 32, DType::F32, Device::Cpu).unwrap();
        let reference = PrevFrames::new(nusc.clone(), &pipeline, 2, TemporalSampling::Reference, 7, 32, DType::F32, Device::Cpu).unwrap();
        let other_seed = PrevFrames::new(nusc.clone(), &pipeline, 2, TemporalSampling::Reference, 8, 32, DType::F32, Device::Cpu).unwrap();
        assert_eq!(latest.predecessors(2, 5), vec![1, 0]);
        let mut seen = std::collections::BTreeSet::new();
        let mut differs = false;
        for epoch in 0..32 {
            assert_eq!(latest.choose(2, epoch), vec![1]);
            let c = reference.choose(2, epoch);
            assert_eq!(c, reference.choose(2, epoch), "the draw is a function of (seed, epoch, sample)");
            assert_eq!(c.len(), 1);
            differs |= c != other_seed.choose(2, epoch);
            seen.insert(c[0]);
            // sample 1 has one predecessor only: kept (fewer candidates than queue_length)
            assert_eq!(reference.choose(1, epoch), vec![0]);
        }
        assert_eq!(seen.into_iter().collect::<Vec<_>>(), vec![0, 1]);
        assert!(differs, "the seed changes the draws");
        assert!(PrevFrames::new(nusc, &pipeline, 1, TemporalSampling::Latest, 0, 32, DType::F32, Device::Cpu).is_none());
    }

    #[test]
    fn pair_views_share_instance_ids_and_2d_boxes_name_their_objects() {
        let (_dir, nusc, pipeline) = tiny();
        let loader = Loader::new(nusc, vec![1, 4], pipeline, LoaderConfig { batch_size: 2, shuffle: false, ..LoaderConfig::default() }).unwrap();
        let batch = loader.batch(0, 0).unwrap();
        let db = batch_to_device(&batch, 32, DType::F32, &Device::Cpu, None).unwrap();
        assert_eq!(db.views.len(), 2);
        let (a, b) = (&db.views[0], &db.views[1]);
        for (s, (ta, tb)) in a.targets.iter().zip(&b.targets).enumerate() {
            assert!(!ta.is_empty());
            assert_eq!(ta.instance_ids, tb.instance_ids, "sample {s}: same objects, same ids in both views");
            assert_eq!(ta.labels, tb.labels);
            // shared BEV augmentation: the same box rows in both views
            let (ra, rb): (Vec<f32>, Vec<f32>) = (ta.boxes.flatten_all().unwrap().to_vec1().unwrap(), tb.boxes.flatten_all().unwrap().to_vec1().unwrap());
            assert_eq!(ra, rb);
            // rows are [cx, cy, cz, w, l, h, yaw, vx, vy] of the data crate's boxes
            let gt = &batch.views[0].boxes[s];
            for (k, g) in gt.iter().enumerate() {
                let row = &ra[k * 9..(k + 1) * 9];
                assert!((f64::from(row[0]) - g.bev.center.x).abs() < 1e-4 && (f64::from(row[4]) - g.bev.wlh.y).abs() < 1e-5);
                assert_eq!(ta.velocity_valid[k], g.bev.velocity.x.is_finite());
                assert_eq!(ta.instance_ids[k], g.instance as u64);
            }
        }
        for (view, dv) in batch.views.iter().zip(&db.views) {
            let n: usize = view.boxes_2d.iter().flatten().map(|l| l.len()).sum();
            assert_eq!(dv.boxes2d.len(), n);
            assert!(n > 0);
            for b2 in &dv.boxes2d {
                assert!(dv.targets[b2.sample].instance_ids.contains(&b2.instance_id));
                assert!(b2.rect[0] < b2.rect[2] && b2.rect[1] < b2.rect[3] && b2.rect[2] <= 160.0 && b2.rect[3] <= 90.0);
            }
            // rig tensors: row-major bev_to_image of camera 0 of sample 0; image_hw padded
            assert_eq!(dv.input.current.rig.image_hw, (96, 160));
            let m: Vec<f32> = dv.input.current.rig.bev_to_img.flatten_all().unwrap().to_vec1().unwrap();
            let exp = view.rigs[0].cameras[0].bev_to_image.transpose().to_cols_array();
            for (x, y) in m[..16].iter().zip(exp.iter()) {
                assert!((f64::from(*x) - y).abs() <= 1e-6 * y.abs().max(1.0), "{x} vs {y}");
            }
            dv.input.current.rig.check().unwrap();
        }
    }
}
