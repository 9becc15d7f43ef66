//! `bevcon data check | info | dump-annotations | anchors` and `bevcon bench index`.

use anyhow::{bail, Context, Result};
use bevcon_data::check::{check as check_dataset, CheckOptions};
use bevcon_data::stats::Stats;
use bevcon_data::{NuScenes, CAMERAS};
use std::path::PathBuf;
use std::time::Instant;

/// Where a dataset is: `--dataroot D --version V`.
#[derive(clap::Args, Debug, Clone)]
pub struct DatasetArgs {
    /// The dataset root (holding VERSION/ and samples/).
    #[arg(long)]
    pub dataroot: PathBuf,
    /// The version folder name, e.g. v1.0-mini, v1.0-trainval, v1.0-synth.
    #[arg(long)]
    pub version: String,
}

impl DatasetArgs {
    /// Validates that the version folder exists.
    pub fn validate(&self) -> Result<()> {
        let dir = self.dataroot.join(&self.version);
        if !dir.is_dir() {
            bail!("{} is not a folder (is --dataroot/--version right?)", dir.display());
        }
        Ok(())
    }

    /// Opens the dataset (cached index).
    pub fn open(&self) -> Result<NuScenes> {
        self.validate()?;
        NuScenes::open(&self.dataroot, &self.version)
            .with_context(|| format!("opening {}/{}", self.dataroot.display(), self.version))
    }
}

/// Arguments of `bevcon data check`.
#[derive(clap::Args, Debug)]
pub struct CheckArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// Check the tables only, not the sensor files.
    #[arg(long)]
    pub tables_only: bool,
    /// Also decode every image with the loader's strict decoder (reads every byte; slower).
    /// The default check already finds truncated JPEGs (no end-of-image marker) from the
    /// last bytes of each file.
    #[arg(long)]
    pub decode: bool,
}

/// Arguments of `bevcon data info`.
#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// Only this split (default: the whole version and every split of splits.json).
    #[arg(long)]
    pub split: Option<String>,
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Only open the dataset and print the open time and peak memory (for `bench index`).
    #[arg(long, hide = true)]
    pub timing_only: bool,
    /// Delete the index cache first (for `bench index`).
    #[arg(long, hide = true)]
    pub rebuild: bool,
}

/// Arguments of `bevcon data dump-annotations`.
#[derive(clap::Args, Debug)]
pub struct DumpArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// Output JSON file.
    #[arg(long)]
    pub out: PathBuf,
}

/// Arguments of `bevcon bench index`.
#[derive(clap::Args, Debug)]
pub struct BenchIndexArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
}

/// Arguments of `bevcon data anchors`.
#[derive(clap::Args, Debug)]
pub struct AnchorsArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
    /// The split whose ground-truth boxes are clustered (predefined or from splits.json; the
    /// synthetic world's is synth_train).
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Number of anchors (k-means clusters).
    #[arg(long, default_value_t = 900)]
    pub num: usize,
    /// Seed of the k-means++ seeding: the same seed and boxes give the same file.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Keep boxes whose centre is at most this far from the ego in the BEV plane (metres;
    /// `inf` keeps all).
    #[arg(long, default_value_t = bevcon_data::anchors::DEFAULT_MAX_RANGE)]
    pub max_range: f64,
    /// Maximum number of Lloyd iterations.
    #[arg(long, default_value_t = bevcon_data::anchors::DEFAULT_ITERS)]
    pub iters: usize,
    /// Drop boxes without lidar and radar points, as the training targets do (the reference's
    /// anchor generator keeps them).
    #[arg(long)]
    pub drop_empty: bool,
    /// Output `.npy` file: float32, shape [num, 11].
    #[arg(long)]
    pub out: PathBuf,
    /// Do not show a progress spinner.
    #[arg(long)]
    pub quiet: bool,
}

impl AnchorsArgs {
    /// Validates the flags (before the dataset is opened).
    pub fn validate(&self) -> Result<()> {
        self.dataset.validate()?;
        if self.num == 0 {
            bail!("--num must be at least 1");
        }
        if self.max_range.is_nan() || self.max_range <= 0.0 {
            bail!("--max-range must be positive metres (or inf), not {}", self.max_range);
        }
        if self.iters == 0 {
            bail!("--iters must be at least 1");
        }
        let parent = self.out.parent().filter(|p| !p.as_os_str().is_empty());
        if let Some(p) = parent {
            if !p.is_dir() {
                bail!("--out {}: the folder {} does not exist", self.out.display(), p.display());
            }
        }
        Ok(())
    }
}

/// Runs `bevcon data anchors`: k-means anchors of a split's boxes for the Sparse4D family,
/// written as a `[num, 11]` float32 `.npy` file (`bevcon_data::anchors`).
pub fn anchors(a: AnchorsArgs) -> Result<()> {
    use bevcon_data::anchors::{
        anchors_from_centres, box_centres, kmeans, mean_nearest_distance, training_boxes, write_anchors, BoxSelection,
    };
    a.validate()?;
    let t = Instant::now();
    let nusc = a.dataset.open()?;
    let sel = BoxSelection {
        max_range: a.max_range.is_finite().then_some(a.max_range),
        drop_empty: a.drop_empty,
    };
    let all = training_boxes(&nusc, &a.split, &BoxSelection { max_range: None, ..sel })
        .with_context(|| format!("collecting the boxes of split {}", a.split))?;
    let boxes = training_boxes(&nusc, &a.split, &sel).with_context(|| format!("collecting the boxes of split {}", a.split))?;
    let bar = if a.quiet { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new_spinner() };
    bar.set_message(format!("k-means: {} boxes, {} clusters", boxes.len(), a.num));
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    let points = box_centres(&boxes);
    let km = kmeans(&points, a.num, a.seed, a.iters);
    bar.finish_and_clear();
    let km = km.with_context(|| {
        format!(
            "split {} of {}/{}: {} detection-class boxes, {} within {} m",
            a.split,
            a.dataset.dataroot.display(),
            a.dataset.version,
            all.len(),
            boxes.len(),
            a.max_range
        )
    })?;
    let anchors = anchors_from_centres(&km.centres, &boxes);
    write_anchors(&a.out, &anchors)?;
    let mean_d = mean_nearest_distance(&points, &km.centres);
    let range = if a.max_range.is_finite() { format!("within {} m", a.max_range) } else { "no range filter".into() };
    let empty = if a.drop_empty { ", boxes without points dropped" } else { "" };
    println!("boxes: {} of {} detection-class boxes of split {} ({range}{empty})", boxes.len(), all.len(), a.split);
    let how = if km.converged { "converged after" } else { "stopped at the limit of" };
    println!("clusters: {} (k-means, seed {}, {how} {} iterations)", km.centres.len(), a.seed, km.iterations);
    println!("mean distance of a box to its anchor centre: {mean_d:.3} m");
    let size = |i: usize| anchors.first().map(|r| r[i].exp()).unwrap_or(f32::NAN);
    println!("anchor size (mean w, l, h): {:.3} x {:.3} x {:.3} m, yaw 0, velocity 0", size(3), size(4), size(5));
    println!("wrote {} ({} x 11 float32) in {:.1} s", a.out.display(), anchors.len(), t.elapsed().as_secs_f64());
    Ok(())
}

/// Runs `bevcon data check`: prints every problem; exit status 1 if there is any.
pub fn check(a: CheckArgs) -> Result<()> {
    a.dataset.validate()?;
    let t = Instant::now();
    let opts = CheckOptions { sensor_files: !a.tables_only, decode_images: a.decode };
    let report = check_dataset(&a.dataset.dataroot, &a.dataset.version, opts)
        .with_context(|| format!("checking {}/{}", a.dataset.dataroot.display(), a.dataset.version))?;
    for p in &report.problems {
        println!("{p}");
    }
    println!(
        "checked {} samples, {} annotations, {} files in {:.1} s: {} problem(s)",
        report.samples,
        report.annotations,
        report.files_checked,
        t.elapsed().as_secs_f64(),
        report.problems.len()
    );
    if !report.problems.is_empty() {
        std::process::exit(1);
    }
    Ok(())
}

/// Peak resident memory of this process (VmHWM), in MiB, where /proc exposes it.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Runs `bevcon data info`.
pub fn info(a: InfoArgs) -> Result<()> {
    a.dataset.validate()?;
    if a.rebuild {
        let cache = bevcon_data::cache::default_path(&a.dataset.dataroot.join(&a.dataset.version));
        if cache.exists() {
            std::fs::remove_file(&cache).with_context(|| format!("removing {}", cache.display()))?;
        }
    }
    let t = Instant::now();
    let nusc = a.dataset.open()?;
    let open_s = t.elapsed().as_secs_f64();
    if a.timing_only {
        println!(
            "{{\"open_s\": {open_s:.3}, \"peak_rss_mib\": {:.1}, \"samples\": {}, \"annotations\": {}}}",
            peak_rss_mib().unwrap_or(f64::NAN),
            nusc.samples.len(),
            nusc.annotations.len()
        );
        return Ok(());
    }
    let mut sections: Vec<(String, Stats)> = Vec::new();
    match &a.split {
        Some(s) => sections.push((format!("split {s}"), Stats::of_split(&nusc, Some(s))?)),
        None => {
            sections.push((format!("{} (all samples)", nusc.version), Stats::of_split(&nusc, None)?));
            if let Some(custom) = bevcon_data::splits::read_custom_splits(&nusc.version_dir())? {
                for name in custom.keys() {
                    sections.push((format!("split {name}"), Stats::of_split(&nusc, Some(name))?));
                }
            }
        }
    }
    if a.json {
        let m: serde_json::Map<String, serde_json::Value> = sections
            .iter()
            .map(|(k, v)| Ok((k.clone(), serde_json::to_value(v)?)))
            .collect::<Result<_>>()?;
        println!("{}", serde_json::to_string_pretty(&m)?);
    } else {
        for (name, st) in &sections {
            println!("== {name}\n{st}");
        }
    }
    Ok(())
}

fn finite_or_null(v: f64) -> serde_json::Value {
    if v.is_finite() {
        serde_json::json!(v)
    } else {
        serde_json::Value::Null
    }
}

/// Runs `bevcon data dump-annotations`: every annotation's velocity and, per camera, the
/// devkit's in-image test and 2D box.
pub fn dump_annotations(a: DumpArgs) -> Result<()> {
    let nusc = a.dataset.open()?;
    let mut out = Vec::with_capacity(nusc.annotations.len());
    for ann in &nusc.annotations {
        let s = &nusc.samples[ann.sample];
        let g = ann.global_box();
        let mut cams = serde_json::Map::new();
        for c in &s.cameras {
            let b2 = c.box_2d(&g);
            cams.insert(
                CAMERAS[c.camera].to_string(),
                serde_json::json!({
                    "in_image": c.box_in_image(&g),
                    "box_2d": b2.map(|b| b.iter().map(|&x| finite_or_null(x)).collect::<Vec<_>>()),
                }),
            );
        }
        out.push(serde_json::json!({
            "token": ann.token.to_string(),
            "sample_token": s.token.to_string(),
            "velocity": ann.velocity.iter().map(|&v| finite_or_null(v)).collect::<Vec<_>>(),
            "cameras": cams,
        }));
    }
    let doc = serde_json::json!({ "annotations": out });
    let f = std::fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    serde_json::to_writer(std::io::BufWriter::new(f), &doc)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!("wrote {} annotations to {}", nusc.annotations.len(), a.out.display());
    Ok(())
}

/// Runs `bevcon bench index`: builds the index from the tables (no cache), then opens it from
/// the cache, each in a fresh process, and reports time and peak memory of both.
pub fn bench_index(a: BenchIndexArgs) -> Result<()> {
    a.dataset.validate()?;
    let exe = std::env::current_exe().context("locating the bevcon binary")?;
    let run = |rebuild: bool| -> Result<serde_json::Value> {
        let mut cmd = std::process::Command::new(&exe);
        cmd.args(["data", "info", "--timing-only", "--dataroot"])
            .arg(&a.dataset.dataroot)
            .args(["--version", &a.dataset.version]);
        if rebuild {
            cmd.arg("--rebuild");
        }
        let out = cmd.output().context("running bevcon data info")?;
        if !out.status.success() {
            bail!("bevcon data info failed: {}", String::from_utf8_lossy(&out.stderr));
        }
        let text = String::from_utf8_lossy(&out.stdout);
        serde_json::from_str(text.trim()).with_context(|| format!("parsing timing output {text:?}"))
    };
    let build = run(true)?;
    let cached = run(false)?;
    let mut table_bytes = 0u64;
    for t in bevcon_data::tables::TABLES {
        let p = a.dataset.dataroot.join(&a.dataset.version).join(format!("{t}.json"));
        table_bytes += std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
    }
    println!(
        "tables: {:.1} MiB, {} samples, {} annotations",
        table_bytes as f64 / (1 << 20) as f64,
        build["samples"],
        build["annotations"]
    );
    println!("build index (streaming, no cache): {} s, peak RSS {} MiB", build["open_s"], build["peak_rss_mib"]);
    println!("open from cache:                   {} s, peak RSS {} MiB", cached["open_s"], cached["peak_rss_mib"]);
    Ok(())
}
