//! `bevcon grads --config C [--checkpoint K] [--samples N] [--out FILE]`: what each loss
//! branch's gradient does to the model's parameters, at a given point of training.
//!
//! For each of the first N training batches (the training loader's order, the pair when BEVCon
//! is on; dropout seeded as in training), the detection terms, the instance-contrast terms
//! (`ins.*`) and the perspective-contrast terms (`pers.*`) are back-propagated separately
//! (`--per-term`: every loss term on its own), and their gradients are compared per parameter
//! group (by name: the first `--depth` components, and `layers.N` kept whole, e.g.
//! `img_backbone.layer1`, `pts_bbox_head.transformer.encoder.layers.2`): gradient norms, and
//! the cosine between branches (mean per-sample cosine / cosine of the mean gradients). A
//! negative cosine on the view transform's groups means the contrast pulls the BEV features'
//! parameters against detection. Nothing is trained; the weights are the checkpoint's (model,
//! and EMA twin when it has one; a checkpoint without BEVCon gets a twin copied from its online
//! encoder and fresh projection heads) or, without `--checkpoint`, the seeded initialisation.
//!
//! Prints a Markdown table; `--out FILE` writes the JSON report (`bevcon_train::GradReport` +
//! the weights' source, the step and the mean loss of every branch).

use anyhow::{anyhow, bail, Context, Result};
use bevcon_train::checkpoint::Checkpoint;
use bevcon_train::{branch_gradients, named_vars, DataSource, GradComparison, StepContext, TrainTask};
use candle_core::{Tensor, Var};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::config::RunConfig;
use crate::run::data::{loader, open_dataset, split_indices, LoaderSource};
use crate::run::model::{build_train_model, load_vars, model_dtype, parse_device, read_model_tensors, resolve_checkpoint, unusable_checkpoint, BEVCON_PREFIX};
use crate::run::task::{DetectorTask, EMA_SET};
use crate::run::temporal::PrevFrames;

/// Arguments of `bevcon grads`.
#[derive(clap::Args, Debug)]
pub struct GradsArgs {
    /// The run config (e.g. RUN/config.yaml); its bevcon section decides the branches.
    #[arg(long)]
    pub config: PathBuf,
    /// Override a config value: KEY.PATH=VALUE (VALUE is YAML), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Weights: a run folder, a checkpoint root, a step-* folder or a model .safetensors
    /// (default: the config's seeded initialisation).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Training batches to average over.
    #[arg(long, default_value_t = 16)]
    pub samples: usize,
    /// The split the batches come from (default: data.train_split).
    #[arg(long)]
    pub split: Option<String>,
    /// Name components that make a parameter group (`layers.N` is always kept whole).
    #[arg(long, default_value_t = 2)]
    pub depth: usize,
    /// One branch per loss term (e.g. `ins.l0`, `center.hm`) instead of det / ins / pers.
    #[arg(long)]
    pub per_term: bool,
    /// Write the JSON report here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// No messages besides the table.
    #[arg(long)]
    pub quiet: bool,
}

/// The branch of a loss term: `ins` / `pers` for BEVCon's terms, `det` for the detector's.
pub fn branch_of(term: &str, per_term: bool) -> String {
    if per_term {
        return term.to_string();
    }
    match term.split('.').next() {
        Some(b @ ("ins" | "pers")) => b.to_string(),
        _ => "det".to_string(),
    }
}

/// The parameter group of a variable: its first `depth` name components, extended through
/// `layers.N` when that appears (so every transformer layer is its own group).
pub fn group_of(name: &str, depth: usize) -> String {
    let parts: Vec<&str> = name.split('.').collect();
    let mut end = depth.clamp(1, parts.len());
    if let Some(i) = parts.iter().position(|p| *p == "layers") {
        if i + 1 < parts.len() && parts[i + 1].parse::<usize>().is_ok() {
            end = end.max(i + 2);
        }
    }
    parts[..end.min(parts.len())].join(".")
}

/// Loads `path` into the task's variables (and EMA twin); returns (step, description).
fn load_weights(path: &Path, vars: &[(String, Var)], task: &DetectorTask, dev: &candle_core::Device) -> Result<(u64, String)> {
    let bev_prefix = format!("{BEVCON_PREFIX}.");
    let (step, model, extra) = if path.is_file() {
        (0, read_model_tensors(path, dev)?, BTreeMap::new())
    } else {
        let dir = resolve_checkpoint(path)?;
        let c = Checkpoint::load(&dir, dev).map_err(|e| unusable_checkpoint(&dir, e))?;
        (c.step, c.model, c.extra)
    };
    let what = format!("--checkpoint {}", path.display());
    let (mine_b, mine_d): (Vec<_>, Vec<_>) = vars.iter().cloned().partition(|(n, _)| n.starts_with(&bev_prefix));
    let (theirs_b, theirs_d): (BTreeMap<_, _>, BTreeMap<_, _>) = model.into_iter().partition(|(n, _)| n.starts_with(&bev_prefix));
    load_vars(theirs_d, &mine_d, false, &what)?;
    let mut notes = Vec::new();
    match (mine_b.is_empty(), theirs_b.is_empty()) {
        (false, false) => load_vars(theirs_b, &mine_b, false, &format!("{what} (BEVCon's projection heads)"))?,
        (false, true) => notes.push("BEVCon's projection heads fresh (the checkpoint has none)"),
        (true, false) => notes.push("the checkpoint's projection heads unused (BEVCon off)"),
        (true, true) => {}
    }
    if let Some(ema) = task.bevcon.ema() {
        match extra.get(EMA_SET) {
            Some(set) => {
                let map = set.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
                ema.load_named(&map).map_err(|e| anyhow!("{what}: loading the EMA twin: {e}"))?;
            }
            None => {
                ema.copy_from_online().map_err(|e| anyhow!("copying the EMA twin from the online encoder: {e}"))?;
                notes.push("EMA twin copied from the online encoder (the checkpoint has none)");
            }
        }
    }
    let desc = if notes.is_empty() { format!("{} (step {step})", path.display()) } else { format!("{} (step {step}; {})", path.display(), notes.join("; ")) };
    Ok((step, desc))
}

/// Runs `bevcon grads`.
pub fn run(a: GradsArgs) -> Result<()> {
    if a.samples == 0 {
        bail!("--samples must be at least 1");
    }
    if a.depth == 0 {
        bail!("--depth must be at least 1");
    }
    let cfg = RunConfig::load(&a.config, &a.set)?.config;
    let device = parse_device(&cfg.train.device)?;
    let nusc = open_dataset(&cfg.data, a.quiet)?;
    let model = build_train_model(&cfg, &device)?;
    let vars = named_vars(&model.varmap);
    let queue_length = model.queue_length;
    let task = DetectorTask { detector: model.detector, bevcon: model.bevcon, validator: None, seed: cfg.model_seed() };
    let (step0, source) = match &a.checkpoint {
        Some(k) => load_weights(k, &vars, &task, &device)?,
        None => (0, format!("the seeded initialisation of {} (seed {})", a.config.display(), cfg.model_seed())),
    };
    let split = a.split.clone().unwrap_or_else(|| cfg.data.train_split.clone());
    let samples = split_indices(&nusc, &split, "--split")?;
    let ld = loader(&nusc, samples, cfg.train_pipeline(), cfg.train_loader())?;
    let dtype = model_dtype(&cfg, &device);
    let prev = PrevFrames::new(
        nusc.clone(),
        &cfg.data.pipeline,
        queue_length,
        cfg.data.temporal_sampling,
        cfg.train_loader().seed,
        cfg.data.pad_divisor,
        dtype,
        device.clone(),
    );
    let mut data = LoaderSource::new(ld, cfg.data.pad_divisor, dtype, device.clone(), prev);
    let bpe = data.batches_per_epoch().max(1);
    let names: Vec<String> = vars.iter().map(|(n, _)| n.clone()).collect();
    let mut cmp: Option<GradComparison> = None;
    // Per branch: the sum of its loss over the batches that have it, and their count.
    let mut loss_sums: BTreeMap<String, (f64, u64)> = BTreeMap::new();
    let bar = (!a.quiet).then(|| indicatif::ProgressBar::new(a.samples as u64));
    for i in 0..a.samples as u64 {
        if i % bpe == 0 {
            data.seek(i / bpe, 0).map_err(|e| anyhow!("data: {e}"))?;
        }
        let batch = data.next_batch().map_err(|e| anyhow!("data, batch {i}: {e}"))?;
        let ctx = StepContext { step: step0 + i, epoch: i / bpe, step_in_epoch: i % bpe, lr: 0.0, total_steps: 0, micro_batch: 0 };
        let terms = task.losses(&batch, &ctx).map_err(|e| anyhow!("losses of batch {i}: {e}"))?;
        // Sum each branch's weighted terms.
        let mut branches: Vec<(String, Tensor)> = Vec::new();
        for (name, w, t) in terms.terms() {
            let b = branch_of(name, a.per_term);
            let wt = (t.flatten_all()?.sum_all()? * *w)?;
            match branches.iter_mut().find(|(n, _)| *n == b) {
                Some((_, acc)) => *acc = (&*acc + wt)?,
                None => branches.push((b, wt)),
            }
        }
        for (b, t) in &branches {
            let v = t.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            if !v.is_finite() {
                bail!("batch {i}: branch `{b}` has a non-finite loss {v}");
            }
            let e = loss_sums.entry(b.clone()).or_default();
            e.0 += v;
            e.1 += 1;
        }
        let c = match &mut cmp {
            Some(c) => c,
            None => cmp.insert(
                GradComparison::new(branches.iter().map(|(b, _)| b.clone()).collect(), &names, |n| Some(group_of(n, a.depth)))
                    .context("grouping the parameters")?,
            ),
        };
        // The branches of the first batch fix the order; a batch without one gets no gradient for it.
        let report_branches = c.branches().to_vec();
        let mut ordered = Vec::with_capacity(report_branches.len());
        for b in &report_branches {
            ordered.push(branches.iter().find(|(n, _)| n == b).cloned());
        }
        if let Some((extra, _)) = branches.iter().find(|(n, _)| !report_branches.contains(n)) {
            bail!("batch {i} has the loss branch `{extra}` the first batch did not have");
        }
        let present: Vec<(String, Tensor)> = ordered.iter().flatten().cloned().collect();
        let mut grads = branch_gradients(&present, &vars)?.into_iter();
        let table: Vec<Vec<Option<Tensor>>> = ordered
            .iter()
            .map(|o| match o {
                Some(_) => grads.next().unwrap_or_default(),
                None => vec![None; vars.len()],
            })
            .collect();
        c.add_sample(&table)?;
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let cmp = cmp.ok_or_else(|| anyhow!("no batch was read"))?;
    let report = cmp.report()?;
    // A branch's mean over the batches that have it (a batch without instances has no contrast term).
    let mean_loss: BTreeMap<String, f64> = loss_sums.iter().map(|(k, &(v, c))| (k.clone(), v / c.max(1) as f64)).collect();
    let loss_batches: BTreeMap<String, u64> = loss_sums.iter().map(|(k, &(_, c))| (k.clone(), c)).collect();
    println!("# gradients per branch: {source}; {} batches of `{split}`", a.samples);
    println!("mean losses: {}", mean_loss.iter().map(|(k, v)| format!("{k} {v:.4}")).collect::<Vec<_>>().join(", "));
    println!("norms: mean per-sample L2 norm; cosines: mean per-sample / of the mean gradients\n");
    print!("{}", report.markdown());
    if let Some(out) = &a.out {
        let json = serde_json::json!({"weights": source, "step": step0, "split": split, "samples": a.samples, "mean_loss": mean_loss, "loss_batches": loss_batches, "report": report});
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        std::fs::write(out, serde_json::to_string_pretty(&json)?).with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn terms_fall_into_det_ins_pers_or_their_own_branch() {
        assert_eq!(branch_of("center.hm", false), "det");
        assert_eq!(branch_of("loss_cls", false), "det");
        assert_eq!(branch_of("ins.l0", false), "ins");
        assert_eq!(branch_of("pers.p1", false), "pers");
        assert_eq!(branch_of("instance", false), "det");
        assert_eq!(branch_of("ins.l0", true), "ins.l0");
    }

    #[test]
    fn groups_are_name_prefixes_with_transformer_layers_whole() {
        assert_eq!(group_of("img_backbone.layer1.0.conv1.weight", 2), "img_backbone.layer1");
        assert_eq!(group_of("img_backbone.conv1.weight", 2), "img_backbone.conv1");
        assert_eq!(group_of("pts_bbox_head.transformer.encoder.layers.2.attentions.0.value_proj.weight", 2), "pts_bbox_head.transformer.encoder.layers.2");
        assert_eq!(group_of("pts_bbox_head.bev_embedding.weight", 2), "pts_bbox_head.bev_embedding");
        assert_eq!(group_of("bevcon.ins.proj.fc1.weight", 1), "bevcon");
        assert_eq!(group_of("w", 3), "w");
        assert_eq!(group_of("a.layers.x.b", 1), "a");
    }
}
