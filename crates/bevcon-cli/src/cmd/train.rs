//! `bevcon train --config C [--set k=v ...] [--resume DIR] [--out DIR] [--gpus N]`: trains a
//! detector (with BEVCon when `bevcon.enabled`) through bevcon-train, then evaluates it.
//!
//! `--gpus N` (`crate::run::launch`): `1` trains here on `cuda:0`; `N > 1` (feature `nccl`)
//! starts this command `N` times without the flag, one rank per GPU `cuda:i`, and waits for
//! them (the first that fails stops the others); without the flag, a launcher's rank variables
//! make this process one rank (`crate::run::distributed`).
//!
//! Output folder (`--out`, default `runs/<config file stem>`; with `--resume` and no `--out`,
//! the resumed run folder: `RUN`, `RUN/checkpoints` and `RUN/checkpoints/step-*` all give `RUN`):
//!
//! ```text
//! OUT/config.yaml              the resolved config (every default written out)
//! OUT/train.jsonl              the engine's log (train / val / error records)
//! OUT/checkpoints/step-*/      atomic checkpoints (model, optimizer, EMA twin set `ema`, ...)
//! OUT/loss.png                 loss curves (+ validation NDS / mAP panel)
//! OUT/val/step-*/              periodic validation: results_nusc.json + metrics
//! OUT/results_nusc.json        final predictions on the evaluation split
//! OUT/eval/                    metrics_summary.json, metrics_details.json, plots/
//! OUT/metrics.json             {"step", "split", "nds", "map"} of the final evaluation
//! OUT/initial_weights.safetensors   (train.save_initial_weights) the weights before step 1
//! ```

use anyhow::{anyhow, bail, Context, Result};
use bevcon_train::{named_vars, plot_log, IndicatifProgress, JsonlLogger, NoProgress, PlotConfig, Progress, TrainError, Trainer};
use std::path::{Path, PathBuf};

use crate::config::{LoadedConfig, RunConfig};
use crate::run::data::{loader, open_dataset, split_indices, LoaderSource};
use crate::run::distributed::{agree, join, launcher_ranks, rank_device, SetupGuard};
use crate::run::launch::{spawn_ranks, validate_gpus, Gpus, DEVICE_KEY};
use crate::run::model::{build_train_model, load_pretrained, load_resume_checkpoint, load_vars, model_dtype, parse_device, read_model_tensors, save_vars};
use crate::run::predict::{eval_config, evaluate_file, predict_split, write_validated};
use crate::run::task::{DetectorTask, Validator};
use crate::run::temporal::PrevFrames;

/// Arguments of `bevcon train`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// The run config (YAML: model, data, train, bevcon, eval).
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config value: KEY.PATH=VALUE (VALUE is YAML), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Continue a run: a run folder (its checkpoints/), a checkpoint root or a step-* folder.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Output folder (default: runs/<config stem>, or the resumed run folder).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// No progress bar (records still go to OUT/train.jsonl).
    #[arg(long)]
    pub quiet: bool,
    /// Train on N GPUs of this node: 1 trains here on cuda:0; N > 1 (a build with the `nccl`
    /// feature) starts this command N times, one rank per GPU cuda:0 .. cuda:N-1, and waits for
    /// them. Not under a launcher that sets RANK / WORLD_SIZE (or srun's SLURM_NTASKS > 1).
    #[arg(long, value_name = "N")]
    pub gpus: Option<usize>,
}

/// The output folder of a run.
fn out_dir(a: &TrainArgs) -> PathBuf {
    if let Some(o) = &a.out {
        return o.clone();
    }
    if let Some(r) = &a.resume {
        if r.join("checkpoints").is_dir() {
            return r.clone();
        }
        // RUN/checkpoints/step-* or RUN/checkpoints -> RUN
        let root = if r.join("meta.json").is_file() { r.parent() } else { Some(r.as_path()) };
        if let Some(run) = root.filter(|p| p.file_name().is_some_and(|n| n == "checkpoints")).and_then(|p| p.parent()) {
            return run.to_path_buf();
        }
    }
    let stem = a.config.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "run".into());
    PathBuf::from("runs").join(stem)
}

/// Tests only: `--gpus N > 1` in a build without `nccl`, so that a CPU test runs the ranks'
/// command lines (each rank then stops on its CUDA device, before NCCL).
const GPUS_WITHOUT_NCCL_ENV: &str = "BEVCON_TEST_GPUS_WITHOUT_NCCL";

/// Runs `bevcon train`.
pub fn run(mut a: TrainArgs) -> Result<()> {
    let nccl = cfg!(feature = "nccl") || std::env::var_os(GPUS_WITHOUT_NCCL_ENV).is_some();
    match validate_gpus(a.gpus, |k| std::env::var(k).ok(), nccl)? {
        Gpus::Unset => {}
        Gpus::One => a.set.extend(Gpus::One.device_override()),
        Gpus::Spawn(n) => {
            // The config's own errors once, here, rather than once per rank.
            let mut sets = a.set.clone();
            sets.push(format!("{DEVICE_KEY}=cuda:0"));
            RunConfig::load(&a.config, &sets)?;
            return spawn_ranks(n, &out_dir(&a).join("nccl_id"), a.quiet);
        }
    }
    let LoadedConfig { config, path } = RunConfig::load(&a.config, &a.set)?;
    let out = out_dir(&a);
    let source = format!("{}{}", path.display(), if a.set.is_empty() { String::new() } else { format!(" + {}", a.set.join(" ")) });
    train(&TrainJob { config, source, out, resume: a.resume.clone(), quiet: a.quiet, print_config: !a.quiet })?;
    Ok(())
}

/// One training run, as `bevcon train` does it (also run in-process by `bevcon ablate`).
pub struct TrainJob {
    /// The resolved config (overrides applied, validated).
    pub config: RunConfig,
    /// Where the config came from (file + overrides), for the printed header.
    pub source: String,
    /// The output folder (layout: the module documentation).
    pub out: PathBuf,
    /// Continue from this run folder / checkpoint root / `step-*` folder.
    pub resume: Option<PathBuf>,
    /// No progress bar and no messages.
    pub quiet: bool,
    /// Print the resolved config first.
    pub print_config: bool,
}

/// What a finished [`train`] reports.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// Optimizer steps completed in total (a resumed run's earlier steps included).
    pub steps: u64,
    /// `(NDS, mAP)` of the final evaluation (when `train.final_eval`).
    pub final_metrics: Option<(f64, f64)>,
}

/// Trains (fresh, or resumed from `job.resume`) into `job.out`, then evaluates; writes every
/// output of the module documentation. A fresh run into a folder that holds checkpoints, or the
/// log of an earlier run, is refused. A resume changes nothing in the run folder until the
/// checkpoint is accepted; it starts from the newest intact checkpoint (see
/// [`load_resume_checkpoint`]).
///
/// Under a launcher that starts several ranks (`WORLD_SIZE` / `SLURM_NTASKS` > 1; feature
/// `nccl`) this is one rank of a data-parallel run (`crate::run::distributed`): the ranks join
/// their NCCL communicator first (through `OUT/nccl_id`, so `OUT` exists from then on), each on
/// `cuda:LOCAL_RANK`; rank 0 alone checks and writes the run folder and prints; a rank's failed
/// setup stops every rank.
pub fn train(job: &TrainJob) -> Result<TrainOutcome> {
    let TrainJob { config: cfg, source, out, resume, quiet, print_config } = job;
    let dist = launcher_ranks()?;
    let rank0 = dist.as_ref().is_none_or(|d| d.rank == 0);
    let quiet = *quiet || !rank0;
    let ckpt_dir = out.join("checkpoints");
    let log_path = out.join("train.jsonl");
    // Ranks join before anything can be refused, so that a refusal reaches every rank.
    let mut dist_device = None;
    let guard = match &dist {
        None => SetupGuard::new(None),
        Some(d) => {
            let device = parse_device(&rank_device(d, &cfg.train.device)?)?;
            let reducer = join(d, &device, out)?;
            dist_device = Some(device);
            SetupGuard::new(Some(reducer))
        }
    };
    if !rank0 {
        // Rank 0's checks below.
    } else if resume.is_none() && bevcon_train::checkpoint::latest_in(&ckpt_dir).ok().flatten().is_some() {
        bail!("{} already holds checkpoints: continue it with --resume {}, or choose another --out", out.display(), out.display());
    }
    if resume.is_none() && log_path.is_file() {
        bail!(
            "{} holds the log of an earlier run but no checkpoint to continue from: remove it to train afresh into {}, or choose another --out",
            log_path.display(),
            out.display()
        );
    }
    let yaml = cfg.to_yaml()?;
    if *print_config && rank0 {
        println!("# resolved config ({source})\n{yaml}");
    }
    // Everything that can fail on the config or the dataset runs before the run folder exists.
    let device = match dist_device {
        Some(d) => d,
        None => parse_device(&cfg.train.device)?,
    };
    let nusc = open_dataset(&cfg.data, quiet)?;
    let train_samples = split_indices(&nusc, &cfg.data.train_split, "data.train_split")?;
    let v = &cfg.train.validation;
    if cfg.train.final_eval || v.every_n_steps > 0 || v.every_epoch {
        split_indices(&nusc, cfg.eval_split(), "the evaluation split (eval.split, else data.val_split)")?;
    }
    let model = build_train_model(cfg, &device)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let vars = named_vars(&model.varmap);
    if let Some(init) = &cfg.train.init_weights {
        if resume.is_none() {
            let t = read_model_tensors(init, &device)?;
            load_vars(t, &vars, false, &format!("train.init_weights {}", init.display()))?;
            if let Some(ema) = model.bevcon.ema() {
                ema.copy_from_online().map_err(|e| anyhow!("re-initialising the EMA twin: {e}"))?;
            }
        }
    }
    if resume.is_none() {
        for p in &cfg.train.pretrained {
            let n = load_pretrained(&vars, p, &device)?;
            if !quiet {
                eprintln!("loaded {n} pretrained tensors from {} into {}*", p.path.display(), p.model_prefix);
            }
        }
        if !cfg.train.pretrained.is_empty() {
            if let Some(ema) = model.bevcon.ema() {
                ema.copy_from_online().map_err(|e| anyhow!("re-initialising the EMA twin: {e}"))?;
            }
        }
    }
    if cfg.train.save_initial_weights && resume.is_none() && rank0 {
        save_vars(&model.varmap, &out.join("initial_weights.safetensors"))?;
    }

    let train_loader = loader(&nusc, train_samples, cfg.train_pipeline(), cfg.train_loader())?;
    let dtype = model_dtype(cfg, &device);
    let prev = PrevFrames::new(nusc.clone(), &cfg.data.pipeline, model.queue_length, cfg.data.temporal_sampling, cfg.train_loader().seed, cfg.data.pad_divisor, dtype, device.clone());
    let data = LoaderSource::new(train_loader, cfg.data.pad_divisor, dtype, device.clone(), prev);
    let queue_length = model.queue_length;
    let eval_cfg = eval_config(&cfg.eval.config)?;
    let validator = Validator {
        nusc: nusc.clone(),
        config: cfg.clone(),
        split: cfg.eval_split().to_string(),
        eval: eval_cfg.clone(),
        dir: out.join("val"),
        device: device.clone(),
        queue_length,
    };
    let task = DetectorTask { detector: model.detector, bevcon: model.bevcon, validator: Some(validator), seed: cfg.model_seed() };
    let distributed = dist.is_some();
    let mut trainer = match guard.ready()? {
        None => Trainer::new(cfg.train.engine(), vars, task, data),
        Some(reducer) => Trainer::new_distributed(cfg.train.engine(), vars, task, data, reducer),
    }
    .map_err(|e| anyhow!("train: {e}"))?;
    let opened = open_run(&mut trainer, resume.as_deref(), &device, quiet, rank0, out, &yaml);
    if distributed {
        agree(trainer.reducer(), "resuming or opening the run folder", opened)?;
    } else {
        opened?;
    }
    let mut trainer = trainer.with_config_text(yaml);
    let stop = cfg.train.max_steps.unwrap_or(u64::MAX);
    let mut bar;
    let mut none = NoProgress;
    let progress: &mut dyn Progress = if quiet {
        &mut none
    } else {
        bar = IndicatifProgress::new();
        &mut bar
    };
    let result = trainer.run_until(stop, progress);
    let plot = out.join("loss.png");
    let summary = match result {
        Ok(s) => s,
        Err(e) => {
            // Keep what the run produced: the plot of the log up to the failure.
            if rank0 {
                let _ = plot_log(&log_path, &plot, &PlotConfig::default());
            }
            return Err(stop_error(e, &ckpt_dir));
        }
    };
    let step = summary.steps;
    if !rank0 {
        // Evaluation, the plot and the summary are rank 0's.
        return Ok(TrainOutcome { steps: step, final_metrics: None });
    }
    let last_ckpt = summary.last_checkpoint.clone();
    let detector_task = trainer.task();
    let mut final_metrics = None;
    if cfg.train.final_eval {
        let split = cfg.eval_split().to_string();
        let sub = predict_split(detector_task.detector.as_ref(), queue_length, &nusc, cfg, &split, &device, !quiet)?;
        let results = out.join("results_nusc.json");
        let boxes = write_validated(&results, &sub)?;
        let outcome = evaluate_file(&nusc, &results, &split, &eval_cfg, &out.join("eval"), cfg.eval.plots)?;
        let (nds, map) = (outcome.metrics.nd_score(), outcome.metrics.mean_ap());
        println!("final evaluation on `{split}` at step {step}: NDS {nds:.4}, mAP {map:.4} ({boxes} boxes in {})", results.display());
        let metrics = serde_json::json!({"step": step, "split": split, "nds": nds, "map": map});
        let mpath = out.join("metrics.json");
        std::fs::write(&mpath, serde_json::to_string_pretty(&metrics)?).with_context(|| format!("writing {}", mpath.display()))?;
        drop(trainer);
        // The final evaluation as a validation record, so the plot shows it.
        let mut log = JsonlLogger::append(&log_path).map_err(|e| anyhow!("{}: {e}", log_path.display()))?;
        log.write(&serde_json::json!({"kind": "val", "step": step, "metrics": {"nds": nds, "map": map}, "final": true}))
            .map_err(|e| anyhow!("{}: {e}", log_path.display()))?;
        final_metrics = Some((nds, map));
    }
    plot_log(&log_path, &plot, &PlotConfig::default()).map_err(|e| anyhow!("plotting {}: {e}", plot.display()))?;
    println!("trained {step} steps; last checkpoint {}; log {}; plot {}", last_ckpt.map_or("none".into(), |p| p.display().to_string()), log_path.display(), plot.display());
    Ok(TrainOutcome { steps: step, final_metrics })
}

/// Restores `resume` (when given) into `trainer`, then (rank 0) writes `OUT/config.yaml` and
/// opens the checkpoint root and the log: the run folder changes only once the resume is
/// accepted.
fn open_run<T, D>(trainer: &mut Trainer<T, D>, resume: Option<&Path>, device: &candle_core::Device, quiet: bool, rank0: bool, out: &Path, yaml: &str) -> Result<()>
where
    T: bevcon_train::TrainTask,
    D: bevcon_train::DataSource<Batch = T::Batch>,
{
    if let Some(r) = resume {
        let (ck, dir) = load_resume_checkpoint(r, device)?;
        trainer.restore(ck, &dir).map_err(|e| {
            anyhow!("resuming from {}: {e} (a resume builds the model of the checkpoint's config, {}; nothing in the run folder was changed)", dir.display(), dir.join("config.txt").display())
        })?;
        if !quiet {
            let (epoch, step_in_epoch) = trainer.position();
            eprintln!("resumed from {} after step {} (epoch {epoch}, batch {step_in_epoch})", dir.display(), trainer.step());
        }
    }
    // The run folder changes from here on only: a refused resume leaves it as it was.
    let (ckpt_dir, log_path) = (out.join("checkpoints"), out.join("train.jsonl"));
    if rank0 {
        let cfg_path = out.join("config.yaml");
        std::fs::write(&cfg_path, yaml).with_context(|| format!("writing {}", cfg_path.display()))?;
    }
    trainer.set_checkpoint_dir(&ckpt_dir).map_err(|e| anyhow!("{}: {e}", ckpt_dir.display()))?;
    trainer.set_log_file(&log_path).map_err(|e| anyhow!("{}: {e}", log_path.display()))?;
    Ok(())
}

/// The error a failed run ends with; a non-finite loss names the step, the term and the last
/// good checkpoint (which is kept).
fn stop_error(e: TrainError, ckpt_dir: &Path) -> anyhow::Error {
    let kept = |c: &Option<PathBuf>| match c {
        Some(p) => format!("the last good checkpoint {} is kept", p.display()),
        None => format!("no checkpoint was written yet (in {})", ckpt_dir.display()),
    };
    match &e {
        TrainError::NonFiniteLoss { step, term, value, last_checkpoint } => {
            anyhow!("training stopped: non-finite loss at step {step} of the run (1 = the first, as in train.jsonl), term `{term}` = {value}; {}", kept(last_checkpoint))
        }
        TrainError::NonFiniteGradNorm { step, value, last_checkpoint } => {
            anyhow!("training stopped: non-finite gradient norm at step {step} of the run (1 = the first, as in train.jsonl) = {value}; {}", kept(last_checkpoint))
        }
        _ => anyhow!("training failed: {e}"),
    }
}
