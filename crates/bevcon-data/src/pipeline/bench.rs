//! Loader throughput measurement (used by `bevcon bench loader`): a TinyWorld with textured
//! JPEGs, and a timed pass of the prefetching loader.

use super::config::{LoaderConfig, PipelineConfig};
use super::error::{PipelineError, PipelineResult};
use super::loader::Loader;
use crate::index::NuScenes;
use crate::testkit::TinyWorld;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// Writes a TinyWorld (`scenes x samples_per_scene` samples, six `width x height` cameras)
/// to `DATAROOT/VERSION` and re-encodes every camera JPEG with a textured image (gradient,
/// stripes and pseudo-random noise, quality 90), so decoding costs what a photo of that size
/// costs.
pub fn write_textured_world(dataroot: &Path, version: &str, scenes: usize, samples_per_scene: usize, size: (u32, u32)) -> PipelineResult<()> {
    let world = TinyWorld { scenes, samples_per_scene, sensor_files: true, image_size: size, ..Default::default() };
    world.write(dataroot, version)?;
    let nusc = NuScenes::open(dataroot, version)?;
    for s in &nusc.samples {
        for c in &s.cameras {
            let path = nusc.path(&c.frame.filename);
            let mut state = (c.frame.token.0 as u64) | 1;
            let img = image::RgbImage::from_fn(c.width, c.height, |x, y| {
                // xorshift64 noise
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let n = (state & 0x3f) as i32 - 32;
                let stripes = if ((x / 7) + (y / 11)) % 2 == 0 { 40 } else { 0 };
                let v = |base: i32| (base + n + stripes).clamp(0, 255) as u8;
                image::Rgb([v((x * 255 / c.width.max(1)) as i32), v((y * 255 / c.height.max(1)) as i32), v(((x + y) % 256) as i32)])
            });
            let file = std::fs::File::create(&path).map_err(|e| crate::error::DataError::Io { path: path.clone(), source: e })?;
            let mut w = std::io::BufWriter::new(file);
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut w, 90)
                .encode_image(&img)
                .map_err(|e| PipelineError::Output { path: path.clone(), message: e.to_string() })?;
        }
    }
    Ok(())
}

/// The result of one timed loader pass.
#[derive(Debug, Clone, PartialEq)]
pub struct LoaderBench {
    /// Rayon pool size.
    pub threads: usize,
    /// Samples loaded.
    pub samples: usize,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Views per sample (2 with the pair).
    pub views: usize,
    /// CPU time of the whole process over the pass (all threads, user + system), seconds;
    /// `None` where `/proc/self/stat` is not available. Less sensitive than wall time to
    /// other processes on a shared machine.
    pub cpu_seconds: Option<f64>,
}

impl LoaderBench {
    /// Samples per second.
    pub fn samples_per_second(&self) -> f64 {
        self.samples as f64 / self.seconds.max(1e-9)
    }

    /// Samples per CPU-second (all threads), if measured.
    pub fn samples_per_cpu_second(&self) -> Option<f64> {
        self.cpu_seconds.map(|c| self.samples as f64 / c.max(1e-9))
    }
}

/// User + system CPU time of this process (all threads), seconds, from `/proc/self/stat`
/// (clock ticks assumed 100 Hz, Linux's USER_HZ).
pub fn process_cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the ")" of the command name: state is field 3; utime 14, stime 15.
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

/// Loads at least `samples` samples (whole batches, as many epochs as needed) of `indices`
/// with a loader of `threads` threads, after one warm-up batch, and times it.
pub fn time_loader(
    nusc: Arc<NuScenes>,
    indices: Vec<usize>,
    pipeline: PipelineConfig,
    mut cfg: LoaderConfig,
    threads: usize,
    samples: usize,
) -> PipelineResult<LoaderBench> {
    cfg.threads = threads;
    let views = if pipeline.pair { 2 } else { 1 };
    let loader = Loader::new(nusc, indices, pipeline, cfg)?;
    loader.batch(0, 0)?; // warm-up: page cache, pool start
    let start = Instant::now();
    let cpu0 = process_cpu_seconds();
    let mut done = 0;
    let mut epoch = 0;
    while done < samples {
        for b in loader.epoch(epoch) {
            let b = b?;
            done += b.samples.len();
            loader.recycle(b);
            if done >= samples {
                break;
            }
        }
        epoch += 1;
    }
    let seconds = start.elapsed().as_secs_f64();
    let cpu_seconds = cpu0.and_then(|a| process_cpu_seconds().map(|b| b - a));
    Ok(LoaderBench { threads, samples: done, seconds, views, cpu_seconds })
}
