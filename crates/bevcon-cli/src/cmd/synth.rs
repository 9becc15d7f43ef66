//! `bevcon data synth`: write a synthetic dataset in the real nuScenes format.

use anyhow::{Context, Result};
use bevcon_data::stats::Stats;
use bevcon_data::{NuScenes, OpenOptions};
use bevcon_synth::{generate, SynthConfig};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `bevcon data synth`.
#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// The dataset root to write (DATAROOT); created if missing.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes.
    #[arg(long, default_value_t = 10)]
    pub scenes: usize,
    /// Key frames per scene (2 Hz).
    #[arg(long, default_value_t = 40)]
    pub samples_per_scene: usize,
    /// Camera image size WxH (the 1600x900 intrinsics are scaled to it).
    #[arg(long, default_value = "400x225")]
    pub image_size: String,
    /// Seed: the same seed and options give the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the tables only (no images, no point clouds; lidar counts and visibility estimated).
    #[arg(long)]
    pub tables_only: bool,
    /// Version folder name.
    #[arg(long, default_value = "v1.0-synth")]
    pub version: String,
    /// Fraction of scenes in the synth_val split.
    #[arg(long, default_value_t = 0.2)]
    pub val_fraction: f64,
    /// JPEG quality (1-100).
    #[arg(long, default_value_t = 90)]
    pub jpeg_quality: u8,
    /// Also write the generator's own per-annotation velocity and camera projections (the
    /// format of `bevcon data dump-annotations`) to this JSON file.
    #[arg(long)]
    pub dump_annotations: Option<PathBuf>,
    /// Also write a PNG mosaic of the six cameras of the first sample of a scene (and their
    /// object-id buffers) to this file.
    #[arg(long)]
    pub mosaic: Option<PathBuf>,
    /// The scene (0-based) whose first sample the mosaic shows.
    #[arg(long, default_value_t = 0)]
    pub mosaic_scene: usize,
    /// Do not show a progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Do not reopen the written dataset to print its statistics.
    #[arg(long)]
    pub no_stats: bool,
}

/// Runs `bevcon data synth`.
pub fn run(a: SynthArgs) -> Result<()> {
    let (width, height) = SynthConfig::parse_size(&a.image_size).context("--image-size")?;
    let mut cfg = SynthConfig::new(&a.out);
    cfg.version = a.version.clone();
    cfg.scenes = a.scenes;
    cfg.samples_per_scene = a.samples_per_scene;
    cfg.width = width;
    cfg.height = height;
    cfg.seed = a.seed;
    cfg.tables_only = a.tables_only;
    cfg.val_fraction = a.val_fraction;
    cfg.jpeg_quality = a.jpeg_quality;
    cfg.dump_annotations = a.dump_annotations.clone();
    cfg.validate().context("bevcon data synth options")?;
    let total = (cfg.scenes * cfg.samples_per_scene) as u64;
    let bar = if a.quiet { ProgressBar::hidden() } else { ProgressBar::new(total) };
    if let Ok(style) = ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} samples ({per_sec}, eta {eta})") {
        bar.set_style(style.progress_chars("=> "));
    }
    let t0 = Instant::now();
    let report = generate(&cfg, &|p| bar.set_position(p.done as u64))
        .with_context(|| format!("writing the synthetic dataset to {}", cfg.out.display()))?;
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "wrote {}: {} scenes, {} samples, {} annotations, {} images, {} point clouds in {:.1} s ({:.1} samples/s, {:.1} images/s)",
        report.version_dir.display(),
        report.scenes,
        report.samples,
        report.annotations,
        report.images,
        report.point_clouds,
        secs,
        report.samples as f64 / secs.max(1e-9),
        report.images as f64 / secs.max(1e-9),
    );
    if cfg.tables_only {
        println!("tables only: num_lidar_pts and visibility are analytic estimates (bevcon_synth::lidar::estimate)");
    }
    if !a.no_stats {
        // The data crate's statistics, read back from the written tables (no index cache is
        // written into the dataset), for the whole version and each split.
        let t1 = Instant::now();
        let opts = OpenOptions { use_cache: false, cache_path: None };
        let nusc = NuScenes::open_with(&cfg.out, &cfg.version, &opts)
            .with_context(|| format!("reading back {}", report.version_dir.display()))?;
        println!("\n== {} (all samples), read back in {:.1} s", cfg.version, t1.elapsed().as_secs_f64());
        println!("{}", Stats::of_split(&nusc, None)?);
        for split in ["synth_train", "synth_val"] {
            println!("== split {split}");
            println!("{}", Stats::of_split(&nusc, Some(split))?);
        }
    }
    println!("== generator summary (all categories)");
    println!("{}", report.stats);
    if let Some(path) = &a.mosaic {
        bevcon_synth::generate::write_mosaic(&cfg, a.mosaic_scene, 0, path)
            .with_context(|| format!("writing the mosaic {}", path.display()))?;
        println!("mosaic: {}", path.display());
    }
    Ok(())
}
