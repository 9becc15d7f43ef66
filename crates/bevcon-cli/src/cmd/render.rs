//! `bevcon data render` (the dataset's boxes), `bevcon render` (a results file's predictions
//! beside the ground truth) and `bevcon bench loader`.

use super::data::DatasetArgs;
use anyhow::{bail, Context, Result};
use bevcon_data::pipeline::bench::{time_loader, write_textured_world};
use bevcon_data::pipeline::render::{render_sample, render_view_plan, save_png, RenderOptions};
use bevcon_data::pipeline::{plan_sample, AugKey, LoaderConfig, PipelineConfig};
use bevcon_data::{NuScenes, Token};
use crate::run::render::{describe, render_results_sample, write_gallery, RenderJudge, DEFAULT_MATCH_DISTANCE, DEFAULT_SCORE_THRESHOLD};
use std::path::PathBuf;
use std::sync::Arc;

/// Arguments of `bevcon data render`.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// The sample token (32 hex digits).
    #[arg(long)]
    pub sample: String,
    /// Output PNG file.
    #[arg(long)]
    pub out: PathBuf,
    /// Render an augmented training view instead of the raw sample (image and BEV
    /// augmentation with the default config, or `--config`).
    #[arg(long)]
    pub augment: bool,
    /// Pipeline config (JSON) for `--augment`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the augmentation (`--augment`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Which view of the contrastive pair to render with `--augment` (0 or 1).
    #[arg(long, default_value_t = 0)]
    pub view: usize,
    #[command(flatten)]
    pub picture: PictureArgs,
}

/// The picture's flags of `bevcon data render` and `bevcon render`.
#[derive(clap::Args, Debug)]
pub struct PictureArgs {
    /// Half-width of the BEV panel in metres.
    #[arg(long, default_value_t = 50.0)]
    pub bev_range: f64,
    /// Leave out the lidar points.
    #[arg(long)]
    pub no_lidar: bool,
    /// Scale of the camera tiles: 0.5 halves the picture (e.g. for nuScenes' 1600x900 images;
    /// not with `data render --augment`, whose views have their own size).
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
}

impl PictureArgs {
    /// Checks `--bev-range` and `--scale`, and makes the rendering options.
    pub fn options(&self) -> Result<RenderOptions> {
        if !(self.bev_range.is_finite() && self.bev_range > 0.0) {
            bail!("--bev-range must be positive (metres), got {}", self.bev_range);
        }
        if !(self.scale.is_finite() && self.scale > 0.0 && self.scale <= 4.0) {
            bail!("--scale must be in (0, 4], got {}", self.scale);
        }
        Ok(RenderOptions { bev_range: self.bev_range, lidar: !self.no_lidar, scale: self.scale, ..Default::default() })
    }
}

/// Arguments of `bevcon render`: `--results R --dataroot D --version V` and either `--sample
/// TOKEN --out x.png` or `--samples K --out DIR`.
#[derive(clap::Args, Debug)]
pub struct PredRenderArgs {
    /// The results JSON ({"meta": ..., "results": {sample_token: [box, ...]}}).
    #[arg(long)]
    pub results: PathBuf,
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// One sample (32 hex digits): `--out` is the PNG file.
    #[arg(long)]
    pub sample: Option<String>,
    /// A gallery of K samples spread evenly over the results' samples: `--out` is a folder
    /// (NN_TOKEN.png).
    #[arg(long)]
    pub samples: Option<usize>,
    /// Output PNG file (`--sample`) or folder (`--samples`).
    #[arg(long)]
    pub out: PathBuf,
    /// Draw the predictions with at least this score (lower ones match nothing).
    #[arg(long, default_value_t = DEFAULT_SCORE_THRESHOLD)]
    pub score_threshold: f64,
    /// Matching distance (centre distance in the ground plane), metres.
    #[arg(long, default_value_t = DEFAULT_MATCH_DISTANCE)]
    pub match_distance: f64,
    /// A devkit-format evaluation config JSON (its class ranges decide which boxes are
    /// evaluated; default: detection_cvpr_2019).
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub picture: PictureArgs,
}

/// Runs `bevcon render`.
pub fn render_predictions(a: PredRenderArgs) -> Result<()> {
    let target = match (&a.sample, a.samples) {
        (Some(t), None) => Some(Token::parse(t).with_context(|| format!("--sample '{t}' is not a 32-hex-digit token"))?),
        (None, Some(0)) => bail!("--samples must be positive"),
        (None, Some(_)) => None,
        _ => bail!("bevcon render: give --sample TOKEN (one PNG) or --samples K (a gallery folder), not both"),
    };
    if !(a.score_threshold.is_finite()) {
        bail!("--score-threshold must be a number, got {}", a.score_threshold);
    }
    if !(a.match_distance.is_finite() && a.match_distance > 0.0) {
        bail!("--match-distance must be positive (metres), got {}", a.match_distance);
    }
    let opts = a.picture.options()?;
    let cfg = crate::cmd::eval::detection_config(a.config.as_deref())?;
    if !a.results.is_file() {
        bail!("results file {} does not exist", a.results.display());
    }
    let nusc = a.dataset.open()?;
    let results = crate::cmd::eval::read_results_for(&a.results, &cfg)?;
    let judge = RenderJudge {
        cfg,
        score_threshold: a.score_threshold,
        match_distance: a.match_distance,
        opts,
    };
    match target {
        Some(token) => {
            let index = nusc
                .sample_index(token)
                .with_context(|| format!("sample {token} is not in {}/{}", a.dataset.dataroot.display(), a.dataset.version))?;
            if !results.samples.contains_key(&token.to_string()) {
                bail!("sample {token} has no entry in {} (a results file lists every sample it predicted)", a.results.display());
            }
            let r = render_results_sample(&nusc, &results, index, &judge)?;
            save_png(&r.image, &a.out)?;
            println!("{}", describe(&a.out, &r));
        }
        None => {
            let k = a.samples.unwrap_or(0);
            let written = write_gallery(&nusc, &results, k, &a.out, &judge)?;
            for (p, r) in &written {
                println!("{}", describe(p, r));
            }
            if written.len() < k {
                println!("(the results have {} samples in this dataset, fewer than --samples {k})", written.len());
            }
        }
    }
    Ok(())
}

/// Arguments of `bevcon bench loader`.
#[derive(clap::Args, Debug)]
pub struct BenchLoaderArgs {
    /// Dataset root; without it a TinyWorld with textured 400x225 JPEGs is written to a
    /// temporary folder.
    #[arg(long)]
    pub dataroot: Option<PathBuf>,
    /// Version folder name.
    #[arg(long, default_value = "v1.0-mini")]
    pub version: String,
    /// Rayon pool size; default: measure 1 and 2.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Samples to load per measurement.
    #[arg(long, default_value_t = 60)]
    pub samples: usize,
    /// Produce the contrastive pair (two augmented views per sample).
    #[arg(long)]
    pub pair: bool,
    /// Samples per batch.
    #[arg(long, default_value_t = 1)]
    pub batch_size: usize,
    /// Output image size WxH.
    #[arg(long, default_value = "704x256")]
    pub final_size: String,
    /// Pipeline config (JSON); `--pair` and `--final-size` override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

fn read_pipeline_config(path: &Option<PathBuf>) -> Result<PipelineConfig> {
    match path {
        None => Ok(PipelineConfig::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            PipelineConfig::from_json(&text).with_context(|| format!("pipeline config {}", p.display()))
        }
    }
}

fn parse_size(s: &str) -> Result<[u32; 2]> {
    let parts: Vec<&str> = s.split(['x', 'X']).collect();
    if parts.len() != 2 {
        bail!("--final-size must be WxH, e.g. 704x256, got '{s}'");
    }
    let w: u32 = parts[0].trim().parse().with_context(|| format!("--final-size width '{}'", parts[0]))?;
    let h: u32 = parts[1].trim().parse().with_context(|| format!("--final-size height '{}'", parts[1]))?;
    if w == 0 || h == 0 {
        bail!("--final-size must be positive, got {s}");
    }
    Ok([w, h])
}

/// Runs `bevcon data render`.
pub fn render(a: RenderArgs) -> Result<()> {
    let token = Token::parse(&a.sample).with_context(|| format!("--sample '{}' is not a 32-hex-digit token", a.sample))?;
    if a.view > 1 {
        bail!("--view must be 0 or 1, got {}", a.view);
    }
    if a.augment && a.picture.scale != 1.0 {
        bail!("--scale draws the raw sample smaller; an --augment view has the size of its pipeline config");
    }
    let opts = a.picture.options()?;
    let nusc = a.dataset.open()?;
    let index = nusc
        .sample_index(token)
        .with_context(|| format!("sample {token} is not in {}/{}", a.dataset.dataroot.display(), a.dataset.version))?;
    let img = if a.augment {
        let mut cfg = read_pipeline_config(&a.config)?;
        cfg.pair = a.view == 1 || cfg.pair;
        let plan = plan_sample(&nusc, index, &cfg, AugKey { seed: a.seed, epoch: 0, sample: index as u64 })
            .with_context(|| format!("augmenting sample {token}"))?;
        render_view_plan(&nusc, index, &plan.views[a.view], &opts)
    } else {
        render_sample(&nusc, index, &opts)
    }
    .with_context(|| format!("rendering sample {token}"))?;
    save_png(&img, &a.out)?;
    println!("wrote {} ({}x{})", a.out.display(), img.width(), img.height());
    Ok(())
}

/// Runs `bevcon bench loader`.
pub fn bench_loader(a: BenchLoaderArgs) -> Result<()> {
    let mut cfg = read_pipeline_config(&a.config)?;
    cfg.pair = cfg.pair || a.pair;
    cfg.image.final_size = parse_size(&a.final_size)?;
    if a.samples == 0 || a.batch_size == 0 {
        bail!("--samples and --batch-size must be positive");
    }
    let tmp;
    let (dataroot, version) = match &a.dataroot {
        Some(d) => (d.clone(), a.version.clone()),
        None => {
            tmp = TempDir::new()?;
            let version = "v1.0-benchtiny".to_string();
            write_textured_world(&tmp.0, &version, 4, 10, (400, 225)).context("writing the benchmark TinyWorld")?;
            (tmp.0.clone(), version)
        }
    };
    let nusc = Arc::new(
        NuScenes::open(&dataroot, &version).with_context(|| format!("opening {}/{}", dataroot.display(), version))?,
    );
    let indices: Vec<usize> = (0..nusc.samples.len()).collect();
    let sizes: Vec<(u32, u32)> = nusc.samples.first().map(|s| s.cameras.iter().map(|c| (c.width, c.height)).collect()).unwrap_or_default();
    println!("load average before: {}", std::fs::read_to_string("/proc/loadavg").unwrap_or_default().trim());
    println!(
        "loader benchmark: {} samples of {}/{} ({} cameras, source {:?}), output {}x{}, pair: {}, batch {}",
        indices.len(),
        dataroot.display(),
        version,
        sizes.len(),
        sizes.first().copied().unwrap_or((0, 0)),
        cfg.image.final_size[0],
        cfg.image.final_size[1],
        cfg.pair,
        a.batch_size
    );
    let threads: Vec<usize> = match a.threads {
        Some(t) if t > 0 => vec![t],
        Some(_) => bail!("--threads must be positive"),
        None => vec![1, 2],
    };
    let lcfg = LoaderConfig { batch_size: a.batch_size, ..Default::default() };
    for t in threads {
        let r = time_loader(Arc::clone(&nusc), indices.clone(), cfg.clone(), lcfg.clone(), t, a.samples)
            .with_context(|| format!("loading with {t} thread(s)"))?;
        let cpu = match (r.cpu_seconds, r.samples_per_cpu_second()) {
            (Some(c), Some(per)) => format!("; process CPU {c:.2} s = {per:.1} samples per CPU-second"),
            _ => String::new(),
        };
        println!(
            "threads {t}: {} samples in {:.2} s = {:.1} samples/s ({} view(s) x 6 cameras each){cpu}",
            r.samples,
            r.seconds,
            r.samples_per_second(),
            r.views
        );
    }
    Ok(())
}

/// A temporary folder removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Result<TempDir> {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let p = std::env::temp_dir().join(format!("bevcon-bench-loader-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&p).with_context(|| format!("creating {}", p.display()))?;
        Ok(TempDir(p))
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
