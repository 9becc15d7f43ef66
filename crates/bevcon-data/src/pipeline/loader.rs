//! The parallel, prefetching, deterministic loader: epochs over a list of samples with a
//! seeded shuffle, typed batches, resume at any `(epoch, step)`.
//!
//! Work of a batch runs in the loader's own rayon pool (`threads`): the samples' JPEGs are
//! decoded in parallel (one task per image), then every (sample, view, camera) image is warped
//! in parallel straight into the batch buffer. A background thread prepares up to `prefetch`
//! batches ahead, handed over through a bounded channel. Every random draw comes from streams
//! keyed by `(seed, epoch, sample index)` ([`AugKey`]), so a batch is the same whatever the
//! thread count or scheduling.

use super::augment::{AugKey, Stream};
use super::config::{LoaderConfig, NormalizeConfig, PipelineConfig};
use super::error::{PipelineError, PipelineResult};
use super::image::{read_camera_image, warp_packed_normalized, PackedImage, RgbImage8};
use super::pair::{plan_sample, Box2dTarget, GtBox, SampleMeta, SamplePlan, ViewPlan};
use super::rig::CameraRig;
use crate::index::{NuScenes, CAMERAS};
use rand::seq::SliceRandom;
use rayon::prelude::*;
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// A batch of images: `data` has shape `shape = [B, N_cam, 3, H, W]`, row-major, f32,
/// normalised.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageBatch {
    /// The values.
    pub data: Vec<f32>,
    /// `[B, N_cam, 3, H, W]`.
    pub shape: [usize; 5],
}

impl ImageBatch {
    /// The slice of sample `b`, camera `c`: shape `[3, H, W]`.
    pub fn image(&self, b: usize, c: usize) -> &[f32] {
        let n = self.shape[2] * self.shape[3] * self.shape[4];
        let i = (b * self.shape[1] + c) * n;
        &self.data[i..i + n]
    }
}

/// One view of a batch (view 0 = the online branch, view 1 = the pair's second view).
#[derive(Debug, Clone, PartialEq)]
pub struct BatchView {
    /// Images `[B, N_cam, 3, H, W]`.
    pub images: ImageBatch,
    /// One rig per sample.
    pub rigs: Vec<CameraRig>,
    /// Ground-truth boxes per sample, `[B][k]`, in this view's BEV frame.
    pub boxes: Vec<Vec<GtBox>>,
    /// 2D boxes, `[B][N_cam][k]`, in this view's augmented pixels.
    pub boxes_2d: Vec<Vec<Vec<Box2dTarget>>>,
    /// With `PipelineConfig::lidar_depth`: `[B][N_cam][k]` lidar points `[u, v, depth]` in this
    /// view's augmented pixels ([`super::depth::lidar_depth_points`]); empty otherwise.
    pub lidar_depth: Vec<Vec<Vec<[f32; 3]>>>,
}

/// A batch.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// Epoch of this batch.
    pub epoch: usize,
    /// Step within the epoch.
    pub step: usize,
    /// Metadata per sample, `[B]`.
    pub samples: Vec<SampleMeta>,
    /// The views: 1, or 2 with `pair`.
    pub views: Vec<BatchView>,
}

/// Decodes the six camera images of a sample in parallel (in the current rayon pool). Images
/// are `[H, W, 3]` u8 in [`CAMERAS`] order.
pub fn load_sample_images(nusc: &NuScenes, index: usize) -> PipelineResult<Vec<RgbImage8>> {
    let s = nusc.samples.get(index).ok_or(PipelineError::SampleIndex { index, len: nusc.samples.len() })?;
    if s.cameras.len() != CAMERAS.len() {
        let missing = (0..CAMERAS.len()).find(|&c| s.camera(c).is_none()).unwrap_or(0);
        return Err(PipelineError::MissingCamera { sample: s.token.to_string(), camera: CAMERAS[missing] });
    }
    s.cameras
        .par_iter()
        .map(|c| {
            read_camera_image(&nusc.path(&c.frame.filename), &c.frame.token.to_string(), Some((c.width, c.height)))
                .map_err(PipelineError::from)
        })
        .collect()
}

/// Warps a view's six (packed) images into `out`, shape `[N_cam, 3, H, W]` (in parallel over
/// cameras).
pub fn render_view(view: &ViewPlan, images: &[PackedImage], norm: &NormalizeConfig, out: &mut [f32]) -> PipelineResult<()> {
    let n = view.rig.cameras.len();
    if images.len() != n || n == 0 || out.len() % n != 0 {
        return Err(PipelineError::Config(format!("render_view: {} images for {n} cameras, output of {}", images.len(), out.len())));
    }
    let per = out.len() / n;
    out.par_chunks_mut(per)
        .zip(view.rig.cameras.par_iter().zip(view.colors.par_iter()))
        .zip(images.par_iter())
        .try_for_each(|((o, (cam, color)), img)| warp_packed_normalized(img, &cam.img_aug, cam.image_size, color, norm, o))
        .map_err(PipelineError::from)
}

/// Builds the batch of the given samples (indices into `NuScenes::samples`), with the
/// augmentation streams of `(seed, epoch, sample)`. Runs in the current rayon pool.
pub fn build_batch(
    nusc: &NuScenes,
    cfg: &PipelineConfig,
    samples: &[usize],
    seed: u64,
    epoch: usize,
    step: usize,
) -> PipelineResult<Batch> {
    build_batch_into(nusc, cfg, samples, seed, epoch, step, &|n| vec![0f32; n])
}

/// [`build_batch`] with the image buffers taken from `alloc(len)` (any initialised buffer of
/// that length; every value is overwritten).
pub fn build_batch_into(
    nusc: &NuScenes,
    cfg: &PipelineConfig,
    samples: &[usize],
    seed: u64,
    epoch: usize,
    step: usize,
    alloc: &(dyn Fn(usize) -> Vec<f32> + Sync),
) -> PipelineResult<Batch> {
    let plans: Vec<(SamplePlan, Vec<PackedImage>, Vec<glam::DVec3>)> = samples
        .par_iter()
        .map(|&i| {
            let key = AugKey { seed, epoch: epoch as u64, sample: i as u64 };
            let plan = plan_sample(nusc, i, cfg, key)?;
            let images = load_sample_images(nusc, i)?;
            let lidar = if cfg.lidar_depth {
                let s = nusc.samples.get(i).ok_or(PipelineError::SampleIndex { index: i, len: nusc.samples.len() })?;
                super::render::lidar_in_bev(nusc, &s.lidar)?
            } else {
                Vec::new()
            };
            Ok((plan, images.par_iter().map(PackedImage::new).collect(), lidar))
        })
        .collect::<PipelineResult<_>>()?;
    let [w, h] = cfg.image.final_size;
    let (b, ncam) = (samples.len(), CAMERAS.len());
    let per_sample = ncam * 3 * h as usize * w as usize;
    let n_views = if cfg.pair { 2 } else { 1 };
    let mut views = Vec::with_capacity(n_views);
    for v in 0..n_views {
        let mut data = alloc(b * per_sample);
        if data.len() != b * per_sample {
            data = vec![0f32; b * per_sample];
        }
        data.par_chunks_mut(per_sample.max(1))
            .zip(plans.par_iter())
            .try_for_each(|(out, (plan, images, _))| render_view(&plan.views[v], images, &cfg.normalize, out))?;
        views.push(BatchView {
            images: ImageBatch { data, shape: [b, ncam, 3, h as usize, w as usize] },
            rigs: plans.iter().map(|(p, _, _)| p.views[v].rig.clone()).collect(),
            boxes: plans.iter().map(|(p, _, _)| p.views[v].boxes.clone()).collect(),
            boxes_2d: plans.iter().map(|(p, _, _)| p.views[v].boxes_2d.clone()).collect(),
            lidar_depth: if cfg.lidar_depth { plans.iter().map(|(p, _, l)| super::depth::lidar_depth_points(l, &p.views[v].rig)).collect() } else { Vec::new() },
        });
    }
    Ok(Batch { epoch, step, samples: plans.into_iter().map(|(p, _, _)| p.meta).collect(), views })
}

struct Inner {
    nusc: Arc<NuScenes>,
    samples: Vec<usize>,
    pipeline: PipelineConfig,
    cfg: LoaderConfig,
    pool: rayon::ThreadPool,
    /// Image buffers handed back by [`Loader::recycle`], reused by later batches.
    spare: Mutex<Vec<Vec<f32>>>,
}

impl Inner {
    fn order(&self, epoch: usize) -> Vec<usize> {
        let mut order = self.samples.clone();
        if self.cfg.shuffle {
            let key = AugKey { seed: self.cfg.seed, epoch: epoch as u64, sample: u64::MAX };
            order.shuffle(&mut key.rng(Stream::Shuffle));
        }
        order
    }

    fn steps(&self) -> usize {
        let (n, b) = (self.samples.len(), self.cfg.batch_size);
        if self.cfg.drop_last { n / b } else { n.div_ceil(b) }
    }

    fn batch(&self, order: &[usize], epoch: usize, step: usize) -> PipelineResult<Batch> {
        let b = self.cfg.batch_size;
        let lo = step * b;
        let hi = (lo + b).min(order.len());
        if step >= self.steps() || lo >= hi {
            return Err(PipelineError::Config(format!("batch {step} (counted from 0 within epoch {epoch}) is past the epoch's {} batches", self.steps())));
        }
        let alloc = |n: usize| -> Vec<f32> {
            let reused = self.spare.lock().ok().and_then(|mut s| s.iter().position(|v| v.len() == n).map(|i| s.swap_remove(i)));
            reused.unwrap_or_else(|| vec![0f32; n])
        };
        self.pool.install(|| build_batch_into(&self.nusc, &self.pipeline, &order[lo..hi], self.cfg.seed, epoch, step, &alloc))
    }
}

/// The loader. Cheap to clone (shared state).
#[derive(Clone)]
pub struct Loader {
    inner: Arc<Inner>,
}

impl Loader {
    /// A loader over `samples` (indices into `nusc.samples`, e.g. from `split_samples`).
    /// Validates both configs and that every index exists.
    pub fn new(nusc: Arc<NuScenes>, samples: Vec<usize>, pipeline: PipelineConfig, cfg: LoaderConfig) -> PipelineResult<Loader> {
        pipeline.validate()?;
        cfg.validate()?;
        if let Some(&bad) = samples.iter().find(|&&i| i >= nusc.samples.len()) {
            return Err(PipelineError::SampleIndex { index: bad, len: nusc.samples.len() });
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.threads)
            .thread_name(|i| format!("bevcon-loader-{i}"))
            .build()
            .map_err(|e| PipelineError::Worker(format!("cannot start {} threads: {e}", cfg.threads)))?;
        Ok(Loader { inner: Arc::new(Inner { nusc, samples, pipeline, cfg, pool, spare: Mutex::new(Vec::new()) }) })
    }

    /// The dataset the loader reads.
    pub fn nusc(&self) -> &Arc<NuScenes> {
        &self.inner.nusc
    }

    /// Hands a consumed batch's image buffers back for reuse (saves allocating and
    /// page-faulting ~13 MB per view and sample at 704x256). Optional; at most a few buffers
    /// are kept.
    pub fn recycle(&self, batch: Batch) {
        if let Ok(mut spare) = self.inner.spare.lock() {
            let keep = 2 * (self.inner.cfg.prefetch + 2);
            for v in batch.views {
                if spare.len() < keep {
                    spare.push(v.images.data);
                }
            }
        }
    }

    /// Steps (batches) per epoch.
    pub fn steps_per_epoch(&self) -> usize {
        self.inner.steps()
    }

    /// The epoch's sample order (seeded shuffle of the sample list, or the list itself).
    pub fn epoch_order(&self, epoch: usize) -> Vec<usize> {
        self.inner.order(epoch)
    }

    /// Builds one batch synchronously (in the loader's pool).
    pub fn batch(&self, epoch: usize, step: usize) -> PipelineResult<Batch> {
        self.inner.batch(&self.inner.order(epoch), epoch, step)
    }

    /// The batches of `epoch`, from the first step, prefetched in the background.
    pub fn epoch(&self, epoch: usize) -> BatchIter {
        self.iter_from(epoch, 0)
    }

    /// The remaining batches of `epoch` from `step` on (resume), prefetched in the background:
    /// the same batches as [`Loader::epoch`] from that step.
    pub fn iter_from(&self, epoch: usize, step: usize) -> BatchIter {
        let inner = Arc::clone(&self.inner);
        let (tx, rx) = sync_channel(inner.cfg.prefetch.max(1) - 1);
        let handle = std::thread::Builder::new().name("bevcon-prefetch".into()).spawn(move || {
            let order = inner.order(epoch);
            for s in step..inner.steps() {
                let b = inner.batch(&order, epoch, s);
                let stop = b.is_err();
                if tx.send(b).is_err() || stop {
                    break;
                }
            }
        });
        match handle {
            Ok(h) => BatchIter { rx: Some(rx), handle: Some(h), spawn_error: None },
            Err(e) => BatchIter { rx: None, handle: None, spawn_error: Some(e.to_string()) },
        }
    }
}

/// Iterator over prefetched batches. Dropping it stops the background thread after its
/// current batch.
pub struct BatchIter {
    rx: Option<Receiver<PipelineResult<Batch>>>,
    handle: Option<JoinHandle<()>>,
    spawn_error: Option<String>,
}

impl Iterator for BatchIter {
    type Item = PipelineResult<Batch>;
    fn next(&mut self) -> Option<Self::Item> {
        if let Some(e) = self.spawn_error.take() {
            return Some(Err(PipelineError::Worker(format!("cannot start the prefetch thread: {e}"))));
        }
        match self.rx.as_ref()?.recv() {
            Ok(b) => Some(b),
            Err(_) => {
                // Channel closed: the worker finished (or panicked).
                self.rx = None;
                let h = self.handle.take()?;
                match h.join() {
                    Ok(()) => None,
                    Err(_) => Some(Err(PipelineError::Worker("the prefetch thread panicked".into()))),
                }
            }
        }
    }
}

impl Drop for BatchIter {
    fn drop(&mut self) {
        self.rx = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
