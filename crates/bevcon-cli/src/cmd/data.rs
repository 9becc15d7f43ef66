//! `bevcon data check | info | dump-annotations` and `bevcon bench index`.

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
