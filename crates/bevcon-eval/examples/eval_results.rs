//! `bevcon eval` (results-file mode) without the rest of the CLI, for parity runs and
//! benchmarks while the full binary is slow to build:
//!
//! `eval_results [eval] --results R --dataroot D --version V --split S --out DIR [--config C] [--no-plots]`
//!
//! It runs the same library calls as `bevcon eval` and prints the same text.

use bevcon_eval::pipeline::{evaluate_results_file, outcome_text, ResultsFileEval};
use bevcon_eval::DetectionConfig;
use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let start = std::time::Instant::now();
    let mut args = std::env::args().skip(1).peekable();
    if args.peek().map(|s| s == "eval").unwrap_or(false) {
        args.next();
    }
    let (mut results, mut dataroot, mut version, mut split, mut out, mut config, mut plots) =
        (None, None, "v1.0-trainval".to_string(), "val".to_string(), None, None, true);
    while let Some(a) = args.next() {
        let mut val = || args.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--results" => results = Some(PathBuf::from(val()?)),
            "--dataroot" => dataroot = Some(PathBuf::from(val()?)),
            "--version" => version = val()?,
            "--split" => split = val()?,
            "--out" => out = Some(PathBuf::from(val()?)),
            "--config" => config = Some(PathBuf::from(val()?)),
            "--no-plots" => plots = false,
            _ => return Err(format!("unknown argument {a}").into()),
        }
    }
    let cfg = match config {
        Some(p) => DetectionConfig::from_json(&std::fs::read(&p)?)?,
        None => DetectionConfig::cvpr_2019(),
    };
    let dataroot = dataroot.ok_or("--dataroot is required")?;
    let out = out.ok_or("--out is required")?;
    let t = std::time::Instant::now();
    let nusc = bevcon_data::NuScenes::open(&dataroot, &version)?;
    println!("Dataset open: {:.3}s", t.elapsed().as_secs_f64());
    let job = ResultsFileEval { results: results.ok_or("--results is required")?, split, cfg, out_dir: out.clone(), plots };
    let o = evaluate_results_file(&nusc, &job)?;
    print!("{}", outcome_text(&o));
    println!("Total time (load + evaluate + write): {:.2}s", start.elapsed().as_secs_f64());
    println!("Saved metrics to {}", out.display());
    if let Some(w) = &o.warning {
        eprintln!("{w}");
    }
    Ok(())
}
