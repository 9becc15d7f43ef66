//! The dataset side of a run: opening (or synthesising) the dataset, the loaders of a split, and
//! the engine's [`DataSource`] over the training loader.

use anyhow::{bail, Context, Result};
use bevcon_data::pipeline::{Batch, BatchIter, Loader, LoaderConfig, PipelineConfig, PipelineResult};
use bevcon_data::NuScenes;
use bevcon_synth::SynthConfig;
use bevcon_train::{BoxError, DataSource};
use candle_core::{DType, Device};
use std::path::Path;
use std::sync::Arc;

use super::batch::{batch_to_device, DeviceBatch};
use super::temporal::PrevFrames;
use crate::config::{DataConfig, SynthSection};

/// Opens `data.dataroot/data.version`. When it does not exist and `data.synth` is set, the
/// dataset is synthesised first: into a temporary folder beside `dataroot`, renamed into place
/// when complete (so an interrupted synthesis leaves nothing half-written). `dataroot` must then
/// not exist yet (the sensor files live at its top level, next to the version folder). When it
/// exists and `data.synth` is set, the spec must describe it ([`check_synth_spec`]).
pub fn open_dataset(data: &DataConfig, quiet: bool) -> Result<Arc<NuScenes>> {
    let version_dir = data.dataroot.join(&data.version);
    if !version_dir.is_dir() {
        match &data.synth {
            Some(s) => synthesise(&data.dataroot, &data.version, s, quiet)?,
            None => bail!(
                "dataset {} does not exist (data.dataroot / data.version); give data.synth to synthesise one",
                version_dir.display()
            ),
        }
    }
    let nusc = NuScenes::open(&data.dataroot, &data.version)
        .with_context(|| format!("opening dataset {} (data.dataroot / data.version)", version_dir.display()))?;
    if let Some(s) = &data.synth {
        check_synth_spec(&data.dataroot, s, &nusc)?;
    }
    Ok(Arc::new(nusc))
}

/// The file beside the version folder that records the `data.synth` a dataset was synthesised
/// from.
pub const SYNTH_STAMP: &str = ".bevcon-synth.json";

/// An existing dataset is used for a config with `data.synth` only when the spec describes it:
/// the recorded spec ([`SYNTH_STAMP`], written by the synthesis of a run) must equal it; a
/// dataset without the record (e.g. from `bevcon data synth`) must have its scene and sample
/// counts. Otherwise a changed spec would silently train on the old data.
fn check_synth_spec(dataroot: &Path, s: &SynthSection, nusc: &NuScenes) -> Result<()> {
    let advice = "remove the folder to synthesise it again, or point data.dataroot at a new folder";
    let stamp = dataroot.join(SYNTH_STAMP);
    if stamp.is_file() {
        let text = std::fs::read_to_string(&stamp).with_context(|| format!("reading {}", stamp.display()))?;
        let made: SynthSection = serde_json::from_str(&text).with_context(|| format!("parsing {}", stamp.display()))?;
        if &made != s {
            bail!("data.synth {s:?} differs from the spec that synthesised {} ({made:?}, recorded in {SYNTH_STAMP}): {advice}", dataroot.display());
        }
        return Ok(());
    }
    let (scenes, samples) = (nusc.scenes.len(), nusc.samples.len());
    if scenes != s.scenes || samples != s.scenes * s.samples_per_scene {
        bail!(
            "data.synth asks for {} scenes x {} samples but the existing dataset {} holds {scenes} scenes and {samples} samples: {advice}",
            s.scenes,
            s.samples_per_scene,
            dataroot.display()
        );
    }
    Ok(())
}

fn synthesise(dataroot: &Path, version: &str, s: &SynthSection, quiet: bool) -> Result<()> {
    if dataroot.exists() && std::fs::read_dir(dataroot).map(|mut d| d.next().is_some()).unwrap_or(true) {
        bail!(
            "data.dataroot {} exists but has no {version}/: not synthesising into a non-empty folder (remove it, or fix data.dataroot / data.version)",
            dataroot.display()
        );
    }
    let name = dataroot.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "dataset".into());
    remove_stale_synth_tmps(dataroot, &name, quiet)?;
    let tmp = dataroot.with_file_name(format!("{}{}", synth_tmp_prefix(&name), std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing stale {}", tmp.display()))?;
    }
    let mut cfg = SynthConfig::new(&tmp);
    cfg.version = version.to_string();
    cfg.scenes = s.scenes;
    cfg.samples_per_scene = s.samples_per_scene;
    cfg.width = s.width;
    cfg.height = s.height;
    cfg.seed = s.seed;
    cfg.val_fraction = s.val_fraction;
    cfg.jpeg_quality = s.jpeg_quality;
    cfg.validate().context("data.synth")?;
    if !quiet {
        eprintln!("synthesising {} scenes x {} samples ({}x{}) into {} ...", s.scenes, s.samples_per_scene, s.width, s.height, dataroot.display());
    }
    let report = bevcon_synth::generate(&cfg, &|_| {}).with_context(|| format!("synthesising the dataset (data.synth) into {}", tmp.display()))?;
    let stamp = tmp.join(SYNTH_STAMP);
    std::fs::write(&stamp, serde_json::to_string_pretty(s)?).with_context(|| format!("writing {}", stamp.display()))?;
    if dataroot.exists() {
        std::fs::remove_dir(dataroot).with_context(|| format!("replacing the empty folder {}", dataroot.display()))?;
    }
    if let Some(parent) = dataroot.parent() {
        if !parent.as_os_str().is_empty() {
            std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        }
    }
    std::fs::rename(&tmp, dataroot).with_context(|| format!("moving {} to {}", tmp.display(), dataroot.display()))?;
    if !quiet {
        eprintln!("synthesised {} samples, {} annotations", report.samples, report.annotations);
    }
    Ok(())
}

/// The name of a synthesis' temporary folder beside the dataroot `name`, less the writer's PID.
fn synth_tmp_prefix(name: &str) -> String {
    format!(".{name}.synth-tmp-")
}

/// Removes the temporary folders that killed syntheses of `dataroot` left beside it
/// (`.NAME.synth-tmp-PID` whose process is gone; one whose process is alive may be another
/// synthesis at work and is left alone, as is every folder where liveness cannot be told).
fn remove_stale_synth_tmps(dataroot: &Path, name: &str, quiet: bool) -> Result<()> {
    let parent = match dataroot.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let Ok(entries) = std::fs::read_dir(parent) else { return Ok(()) };
    let prefix = synth_tmp_prefix(name);
    for entry in entries.flatten() {
        let file_name = entry.file_name();
        let Some(pid) = file_name.to_str().and_then(|n| n.strip_prefix(&prefix)).and_then(|p| p.parse::<u32>().ok()) else { continue };
        if pid == std::process::id() || process_alive(pid) != Some(false) {
            continue;
        }
        let path = entry.path();
        std::fs::remove_dir_all(&path).with_context(|| format!("removing {}, left by a killed synthesis (process {pid})", path.display()))?;
        if !quiet {
            eprintln!("removed {}, left by a killed synthesis (process {pid} is gone)", path.display());
        }
    }
    Ok(())
}

/// Whether process `pid` is running; `None` where this cannot be told (no `/proc`).
fn process_alive(pid: u32) -> Option<bool> {
    let proc = Path::new("/proc");
    proc.join("self").exists().then(|| proc.join(pid.to_string()).exists())
}

/// The sample indices of a split; an empty split is an error naming it.
pub fn split_indices(nusc: &NuScenes, split: &str, what: &str) -> Result<Vec<usize>> {
    let s = nusc.split_samples(split).with_context(|| format!("{what}: split `{split}`"))?;
    if s.is_empty() {
        bail!("{what}: split `{split}` has no samples in this dataset");
    }
    Ok(s)
}

/// A loader over a split.
pub fn loader(nusc: &Arc<NuScenes>, samples: Vec<usize>, pipeline: PipelineConfig, cfg: LoaderConfig) -> Result<Loader> {
    Loader::new(Arc::clone(nusc), samples, pipeline, cfg).context("building the loader (data.pipeline / data.loader)")
}

/// The engine's data source: the training loader's batches, addressable by (epoch, step), as
/// tensors on the model's device; a rank of a data-parallel run walks its stride of them
/// ([`DataSource::seek_strided`]), prefetched one batch ahead.
pub struct LoaderSource {
    loader: Loader,
    iter: Option<Batches>,
    pad: usize,
    dtype: DType,
    device: Device,
    prev: Option<PrevFrames>,
    can: Option<bevcon_data::can_bus::CanBusExpansion>,
}

/// The batches being prefetched: the loader's own iterator, or a rank's stride of them.
enum Batches {
    All(BatchIter),
    Strided(StridedIter),
}

impl Batches {
    fn next(&mut self) -> Option<PipelineResult<Batch>> {
        match self {
            Batches::All(it) => it.next(),
            Batches::Strided(it) => it.rx.as_ref()?.recv().ok(),
        }
    }
}

/// Batches `first`, `first + stride`, ... of an epoch, built one ahead on a thread by
/// [`Loader::batch`] (the same batches as the loader's iterator at those indices). Dropping it
/// stops the thread after its current batch.
struct StridedIter {
    rx: Option<std::sync::mpsc::Receiver<PipelineResult<Batch>>>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl StridedIter {
    fn new(loader: &Loader, epoch: usize, first: usize, stride: usize) -> std::io::Result<Self> {
        let loader = loader.clone();
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let handle = std::thread::Builder::new().name("bevcon-prefetch-rank".into()).spawn(move || {
            for s in (first..loader.steps_per_epoch()).step_by(stride.max(1)) {
                let b = loader.batch(epoch, s);
                let stop = b.is_err();
                if tx.send(b).is_err() || stop {
                    break;
                }
            }
        })?;
        Ok(StridedIter { rx: Some(rx), handle: Some(handle) })
    }
}

impl Drop for StridedIter {
    fn drop(&mut self) {
        self.rx = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl LoaderSource {
    /// Wraps a loader; `pad` = `data.pad_divisor`; `dtype` = the model's compute dtype (the
    /// images'); `prev` attaches previous frames (temporal families).
    pub fn new(loader: Loader, pad: usize, dtype: DType, device: Device, prev: Option<PrevFrames>) -> Self {
        let can = bevcon_data::can_bus::CanBusExpansion::open(&loader.nusc().dataroot);
        LoaderSource { loader, iter: None, pad, dtype, device, prev, can }
    }
}

impl DataSource for LoaderSource {
    type Batch = DeviceBatch;

    fn batches_per_epoch(&self) -> u64 {
        self.loader.steps_per_epoch() as u64
    }

    fn seek(&mut self, epoch: u64, step_in_epoch: u64) -> Result<(), BoxError> {
        // Drop the old prefetcher before starting the new one.
        self.iter = None;
        self.iter = Some(Batches::All(self.loader.iter_from(epoch as usize, step_in_epoch as usize)));
        Ok(())
    }

    fn seek_strided(&mut self, epoch: u64, first: u64, stride: u64) -> Result<bool, BoxError> {
        if stride == 1 {
            self.seek(epoch, first)?;
            return Ok(true);
        }
        self.iter = None;
        let it =
            StridedIter::new(&self.loader, epoch as usize, first as usize, stride as usize).map_err(|e| format!("cannot start the prefetch thread: {e}"))?;
        self.iter = Some(Batches::Strided(it));
        Ok(true)
    }

    fn next_batch(&mut self) -> Result<DeviceBatch, BoxError> {
        let it = self.iter.as_mut().ok_or("next_batch before seek")?;
        let batch = it.next().ok_or("the loader ran out of batches inside an epoch")??;
        let mut db = batch_to_device(&batch, self.pad, self.dtype, &self.device, self.can.as_ref())?;
        if let Some(p) = &self.prev {
            p.attach(&batch, &mut db)?;
        }
        Ok(db)
    }

    fn batch_samples(&self, batch: &DeviceBatch) -> usize {
        batch.samples.len()
    }
}
