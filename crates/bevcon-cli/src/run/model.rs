//! What every model command builds from a config: the device, the detector (+ BEVCon and its
//! EMA twin for training), and weights from files.

use anyhow::{anyhow, bail, Context, Result};
use bevcon_core::bevcon::Bevcon;
use bevcon_train::checkpoint::{intact_checkpoints, latest_in, load_into_vars, load_model, load_newest_intact, Checkpoint};
use bevcon_train::TrainError;
use bevcon_train::{named_vars, seeded_var_builder, TensorMap};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::family::{self, FamilyDetector, FamilyModel};
use crate::config::{PretrainedInit, RunConfig};

/// The name prefix of BEVCon's own variables (projection heads) in the model's map.
pub const BEVCON_PREFIX: &str = "bevcon";

/// `cpu` or `cuda:N` / `cuda`.
pub fn parse_device(s: &str) -> Result<Device> {
    match s {
        "cpu" => Ok(Device::Cpu),
        _ if s == "cuda" || s.starts_with("cuda:") => {
            let n: usize = s.strip_prefix("cuda:").map_or(Ok(0), |n| n.parse()).map_err(|_| anyhow!("train.device `{s}`: expected cuda:N"))?;
            if !cfg!(feature = "cuda") {
                bail!("train.device `{s}`: this binary was built without the `cuda` feature (cargo build -p bevcon-cli --features cuda)");
            }
            Device::new_cuda(n).with_context(|| format!("train.device `{s}`"))
        }
        _ => bail!("train.device `{s}`: expected cpu or cuda:N"),
    }
}

/// Tests only: lets the CLI train and predict in `train.precision: bf16 | f16` on the CPU (candle's
/// CPU backend runs half precision, slowly), so the CPU tests exercise the mixed-precision path
/// of the detector families end to end (crates/bevcon-cli/tests/precision_families.rs). Users
/// get [`bevcon_train::Precision::check_device`]'s error instead.
pub const HALF_ON_CPU_ENV: &str = "BEVCON_TEST_HALF_ON_CPU";

/// Whether [`HALF_ON_CPU_ENV`] is set (to anything but `0` or the empty string).
fn half_on_cpu() -> bool {
    std::env::var_os(HALF_ON_CPU_ENV).is_some_and(|v| !v.is_empty() && v != "0")
}

/// `train.precision` on `dev`: `f32` anywhere; `bf16` / `f16` only on CUDA (the error names
/// the key), or on the CPU under the test-only [`HALF_ON_CPU_ENV`]. The engine's half-precision
/// path (f32 masters, loss scaling) is `bevcon_train::precision`; the families build in
/// [`model_dtype`].
pub fn check_precision(cfg: &RunConfig, dev: &Device) -> Result<()> {
    let p = cfg.train.precision;
    if dev.is_cpu() && half_on_cpu() {
        return Ok(());
    }
    p.check_device(dev, "train.precision").map_err(|e| anyhow!("{e}"))
}

/// The dtype a model of `cfg` is built in on `dev` (its variables, except BatchNorm statistics,
/// which are f32 in every precision, and its activations; the batch's images are cast to it):
/// `train.precision`'s compute dtype where that precision runs ([`check_precision`]: CUDA, or
/// the CPU under [`HALF_ON_CPU_ENV`]), else f32. Training refuses the precision where it does
/// not run; inference (`predict`, `eval --checkpoint`) builds a model trained in bf16 / f16 in
/// f32 on the CPU, and in its precision on CUDA, loading the f32 checkpoint by casting.
pub fn model_dtype(cfg: &RunConfig, dev: &Device) -> DType {
    match check_precision(cfg, dev) {
        Ok(()) => cfg.train.precision.compute_dtype(),
        Err(_) => DType::F32,
    }
}

/// A model for training: the detector, BEVCon (with the EMA twin when active) and the map of
/// every optimised variable (detector + BEVCon heads; not the twin's).
pub struct TrainModel {
    /// The detector.
    pub detector: Box<dyn FamilyDetector>,
    /// BEVCon around it.
    pub bevcon: Bevcon,
    /// The online variables.
    pub varmap: VarMap,
    /// Frames of the family's temporal queue.
    pub queue_length: usize,
}

/// Builds detector + EMA twin + BEVCon (heads under `bevcon.`) before any optimizer exists;
/// every variable is drawn from the stream of ([`RunConfig::model_seed`], its name).
pub fn build_train_model(cfg: &RunConfig, dev: &Device) -> Result<TrainModel> {
    check_precision(cfg, dev)?;
    let seed = cfg.model_seed();
    let dtype = model_dtype(cfg, dev);
    let FamilyModel { detector, varmap, ema, image_channels, queue_length, .. } = family::build(&cfg.model, &cfg.bevcon, true, seed, dtype, dev)?;
    let vb = seeded_var_builder(&varmap, seed, dtype, dev).pp(BEVCON_PREFIX);
    let bevcon = Bevcon::new(cfg.bevcon.clone(), detector.detector(), &image_channels, ema, vb).context("building BEVCon (bevcon section)")?;
    Ok(TrainModel { detector, bevcon, varmap, queue_length })
}

/// Builds the detector alone (inference, in [`model_dtype`]; its weights are loaded afterwards,
/// cast by [`load_vars`]).
pub fn build_inference_model(cfg: &RunConfig, dev: &Device) -> Result<FamilyModel> {
    family::build(&cfg.model, &cfg.bevcon, false, cfg.model_seed(), model_dtype(cfg, dev), dev)
}

/// The `step-*` folder a checkpoint argument names: a `step-*` folder itself, a checkpoint root
/// (its latest), or a run folder (its `checkpoints/` latest).
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf> {
    if path.join("meta.json").is_file() {
        return Ok(path.to_path_buf());
    }
    let root = if path.join("checkpoints").is_dir() { path.join("checkpoints") } else { path.to_path_buf() };
    latest_in(&root)
        .with_context(|| format!("reading checkpoints in {}", root.display()))?
        .ok_or_else(|| anyhow!("no checkpoint in {} (expected a step-* folder, a checkpoint root or a run folder)", path.display()))
}

/// Model tensors from a `*.safetensors` file or a checkpoint (its `model.safetensors`, verified
/// against the checkpoint's checksums; a damaged one is an error naming the file and the
/// intact checkpoints beside it).
pub fn read_model_tensors(path: &Path, dev: &Device) -> Result<TensorMap> {
    if path.is_file() {
        return read_weights_file(path, dev);
    }
    let dir = resolve_checkpoint(path)?;
    load_model(&dir, dev).map_err(|e| unusable_checkpoint(&dir, e))
}

/// What a weights argument must name.
const EXPECTED_WEIGHTS: &str = "expected model weights: a model .safetensors file, a step-* folder, a checkpoint root or a run folder";

/// Model tensors from a weights file. A file that holds something else (a run config, a
/// checkpoint's `meta.json` or optimizer moments, no safetensors at all) is an error saying
/// what it is and what was expected.
fn read_weights_file(path: &Path, dev: &Device) -> Result<TensorMap> {
    let bytes = std::fs::read(path).with_context(|| format!("reading weights {}", path.display()))?;
    let tensors = match candle_core::safetensors::load_buffer(&bytes, dev) {
        Ok(t) => t,
        Err(e) => match describe_text(&bytes) {
            Some(what) => bail!("{} is {what}, not a safetensors weights file; {EXPECTED_WEIGHTS}", path.display()),
            None => bail!("{} ({} bytes) is not a safetensors weights file ({e}); {EXPECTED_WEIGHTS}", path.display(), bytes.len()),
        },
    };
    if !tensors.is_empty() && tensors.keys().all(|k| k.starts_with("m.") || k.starts_with("v.")) {
        bail!(
            "{} holds {} optimizer moments (m.* / v.*, a checkpoint's optimizer.safetensors), not model weights; {EXPECTED_WEIGHTS} (its checkpoint's model.safetensors is {})",
            path.display(),
            tensors.len(),
            path.with_file_name("model.safetensors").display()
        );
    }
    Ok(tensors.into_iter().collect())
}

/// What a text file holds, in words; `None` for a binary file.
fn describe_text(bytes: &[u8]) -> Option<String> {
    let text = std::str::from_utf8(bytes).ok()?;
    let doc = serde_norway::from_str::<serde_norway::Value>(text).ok();
    let key = |k: &str| doc.as_ref().and_then(|d| d.get(k));
    Some(if key("format").and_then(|f| f.as_str()) == Some(bevcon_train::checkpoint::FORMAT) {
        "a checkpoint's meta.json (give its folder)".into()
    } else if key("model").is_some() && key("train").is_some() {
        "a run config (YAML: it belongs in --config)".into()
    } else if doc.as_ref().is_some_and(|d| d.is_mapping()) {
        "a YAML / JSON document".into()
    } else {
        format!("a text file of {} bytes", bytes.len())
    })
}

/// The error of a checkpoint folder that cannot be used: why (naming the damaged file) and the
/// intact checkpoints beside it.
pub fn unusable_checkpoint(dir: &Path, e: TrainError) -> anyhow::Error {
    let root = dir.parent().unwrap_or(dir);
    let intact: Vec<String> = intact_checkpoints(root)
        .unwrap_or_default()
        .into_iter()
        .rev()
        .filter(|(_, p)| p != dir)
        .map(|(step, p)| format!("{} (step {step})", p.display()))
        .collect();
    let alternatives = if intact.is_empty() {
        format!("no intact checkpoint beside it in {}", root.display())
    } else {
        format!("intact checkpoints: {} (give one of them instead)", intact.join(", "))
    };
    anyhow!("checkpoint {} cannot be used: {e}; {alternatives}", dir.display())
}

/// The checkpoint a `--resume` argument names, loaded with its folder: a `step-*` folder itself
/// (a damaged one is refused, naming the intact ones), or the newest intact checkpoint of a
/// checkpoint root or a run folder; the damaged ones it passes over are named on stderr, each
/// with its step and why.
pub fn load_resume_checkpoint(path: &Path, dev: &Device) -> Result<(Checkpoint, PathBuf)> {
    if path.join("meta.json").is_file() {
        let ck = Checkpoint::load(path, dev).map_err(|e| unusable_checkpoint(path, e))?;
        return Ok((ck, path.to_path_buf()));
    }
    let root = if path.join("checkpoints").is_dir() { path.join("checkpoints") } else { path.to_path_buf() };
    let (ck, dir, skipped) = match load_newest_intact(&root, dev) {
        Ok(found) => found,
        Err(TrainError::NoCheckpoint(_)) => bail!("no checkpoint in {} (expected a step-* folder, a checkpoint root or a run folder)", path.display()),
        Err(e) => return Err(anyhow!("resuming from {}: {e}", path.display())),
    };
    for s in &skipped {
        eprintln!("warning: not resuming from {} (step {}): {}", s.dir.display(), s.step, s.error);
    }
    if !skipped.is_empty() {
        eprintln!("resuming from the newest intact checkpoint instead: {} (step {})", dir.display(), ck.step);
    }
    Ok((ck, dir))
}

/// Loads every variable of `vars` from `tensors` (names must match exactly, except that
/// checkpoint entries under `bevcon.` are ignored when `ignore_bevcon`: inference needs no
/// projection head). A floating tensor is cast to its variable's floating dtype (checkpoints
/// hold f32; a model built in bf16 / f16 takes their casts).
pub fn load_vars(tensors: TensorMap, vars: &[(String, Var)], ignore_bevcon: bool, what: &str) -> Result<()> {
    let prefix = format!("{BEVCON_PREFIX}.");
    let dtypes: HashMap<&str, DType> = vars.iter().map(|(n, v)| (n.as_str(), v.dtype())).collect();
    let mut cast = TensorMap::new();
    for (k, t) in tensors {
        if ignore_bevcon && k.starts_with(&prefix) {
            continue;
        }
        let t = match dtypes.get(k.as_str()) {
            Some(&dt) if dt != t.dtype() && dt.is_float() && t.dtype().is_float() => t.to_dtype(dt)?,
            _ => t,
        };
        cast.insert(k, t);
    }
    load_into_vars(&cast, vars, what).map_err(|e| anyhow!("loading {what}: {e}"))
}

/// Saves the variables of a map as one safetensors file.
pub fn save_vars(varmap: &VarMap, path: &Path) -> Result<()> {
    let map: HashMap<String, Tensor> = named_vars(varmap).into_iter().map(|(k, v)| (k, v.as_tensor().clone())).collect();
    candle_core::safetensors::save(&map, path).with_context(|| format!("writing {}", path.display()))
}

/// How a state dict's keys met the model's variables (the one rule set of `train.pretrained`
/// and of `.pth` weights given to `predict` / `eval --checkpoint`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct KeyReport {
    /// Model variables set from the file.
    pub loaded: usize,
    /// File keys left unused by rule: PyTorch bookkeeping that is no model variable
    /// (`bevcon_layers::weights::ALWAYS_IGNORED_SUFFIXES`: BatchNorm's `num_batches_tracked`,
    /// mmdet3d heads' `code_weights`), and keys under an `ignore` prefix.
    pub ignored: Vec<String>,
    /// Other file keys no model variable takes (an error).
    pub unused: Vec<String>,
    /// Model variables the file lacks that the rules allow (non-learned buffers with an ignored
    /// suffix; they keep their values).
    pub missing_allowed: Vec<String>,
    /// Model variables the file lacks (an error).
    pub missing: Vec<String>,
    /// Shape mismatches, `name: file [..], model [..]` (an error).
    pub mismatched: Vec<String>,
}

impl KeyReport {
    /// No unused key, no missing variable, no mismatch.
    pub fn ok(&self) -> bool {
        self.unused.is_empty() && self.missing.is_empty() && self.mismatched.is_empty()
    }

    /// One line per group, every name listed (an empty group says `none`).
    pub fn text(&self) -> String {
        let list = |v: &[String]| if v.is_empty() { "none".to_string() } else { format!("{} ({})", v.len(), v.join(", ")) };
        let mut by_rule: std::collections::BTreeMap<&str, usize> = std::collections::BTreeMap::new();
        for k in &self.ignored {
            let suffix = bevcon_layers::weights::ALWAYS_IGNORED_SUFFIXES.iter().find(|s| k.ends_with(*s)).copied().unwrap_or("an `ignore` prefix");
            *by_rule.entry(suffix).or_default() += 1;
        }
        let rules: Vec<String> = by_rule.iter().map(|(s, n)| format!("{n} x {s}")).collect();
        format!(
            "  loaded: {} model variables\n  ignored by rule: {}{}\n  unused: {}\n  missing (allowed: non-learned buffers): {}\n  missing: {}\n  wrong shape: {}\n",
            self.loaded,
            self.ignored.len(),
            if rules.is_empty() { String::new() } else { format!(" ({})", rules.join(", ")) },
            list(&self.unused),
            list(&self.missing_allowed),
            list(&self.missing),
            list(&self.mismatched)
        )
    }
}

/// Matches `file` (keys already stripped of any file prefix) against `targets` (model names
/// already stripped of any model prefix) by the rules of [`KeyReport`], and sets the targets
/// when the report is [`KeyReport::ok`]; nothing is changed otherwise.
pub fn load_by_rules(file: &HashMap<String, Tensor>, targets: &[(&str, &Var)], ignore_prefixes: &[String], what: &str) -> Result<KeyReport> {
    let rule = |k: &str| bevcon_layers::weights::ALWAYS_IGNORED_SUFFIXES.iter().any(|s| k.ends_with(s));
    let mut r = KeyReport::default();
    for (k, v) in targets {
        match file.get(*k) {
            Some(t) if t.dims() == v.dims() => {}
            Some(t) => r.mismatched.push(format!("{k}: file {:?}, model {:?}", t.dims(), v.dims())),
            None if rule(k) => r.missing_allowed.push(k.to_string()),
            None => r.missing.push(k.to_string()),
        }
    }
    let used: std::collections::HashSet<&str> = targets.iter().map(|(k, _)| *k).collect();
    for k in file.keys().filter(|k| !used.contains(k.as_str())) {
        if rule(k) || ignore_prefixes.iter().any(|p| k.starts_with(p.as_str())) {
            r.ignored.push(k.clone());
        } else {
            r.unused.push(k.clone());
        }
    }
    for v in [&mut r.ignored, &mut r.unused, &mut r.missing_allowed, &mut r.missing, &mut r.mismatched] {
        v.sort();
    }
    if !r.ok() {
        bail!("{what}: the keys do not match the model:\n{}", r.text());
    }
    for (k, v) in targets {
        if let Some(t) = file.get(*k) {
            v.set(&t.to_dtype(v.dtype())?.to_device(v.device())?).with_context(|| format!("{what}: setting `{k}`"))?;
            r.loaded += 1;
        }
    }
    Ok(r)
}

/// Whether a weights path is a PyTorch checkpoint (`.pth`, `.pt`, `.bin`, `.ckpt`) rather than
/// a safetensors file or a checkpoint folder.
pub fn is_torch_checkpoint(path: &Path) -> bool {
    path.is_file() && matches!(path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref(), Some("pth" | "pt" | "bin" | "ckpt"))
}

/// Loads a PyTorch checkpoint (a plain state dict, mmcv / mmdet3d's `{"meta", "state_dict"}`
/// layout, or `{"model"}`; `bevcon_layers::weights::read_weights`) into every variable of
/// `vars` by the rules of [`KeyReport`] (the ones of `train.pretrained`), and returns the
/// report.
pub fn load_torch_checkpoint(path: &Path, vars: &[(String, Var)], dev: &Device) -> Result<KeyReport> {
    let what = format!("weights {}", path.display());
    let file = bevcon_layers::weights::read_weights(path, dev).map_err(|e| anyhow!("{what}: {e}"))?;
    let targets: Vec<(&str, &Var)> = vars.iter().map(|(n, v)| (n.as_str(), v)).collect();
    load_by_rules(&file, &targets, &[], &what)
}

/// Loads a [`PretrainedInit`] into the model's variables; returns how many were set. Nothing is
/// changed when a check fails; the error lists every missing, mismatched and unused name
/// ([`load_by_rules`]: counters and `code_weights` are ignored by rule).
pub fn load_pretrained(vars: &[(String, Var)], init: &PretrainedInit, dev: &Device) -> Result<usize> {
    let what = format!("train.pretrained {}", init.path.display());
    let all = bevcon_layers::weights::read_weights(&init.path, dev).map_err(|e| anyhow!("{what}: {e}"))?;
    let file: HashMap<String, Tensor> = all.into_iter().filter_map(|(k, t)| k.strip_prefix(init.file_prefix.as_str()).map(|k| (k.to_string(), t))).collect();
    let targets: Vec<(&str, &Var)> = vars.iter().filter_map(|(n, v)| n.strip_prefix(init.model_prefix.as_str()).map(|k| (k, v))).collect();
    if targets.is_empty() {
        bail!("{what}: the model has no variable under `{}` (model_prefix)", init.model_prefix);
    }
    let r = load_by_rules(&file, &targets, &init.ignore, &format!("{what} into `{}*`", init.model_prefix))?;
    Ok(r.loaded)
}

#[cfg(all(test, feature = "bevformer"))]
mod tests {
    use super::*;

    fn e2e(set: &[&str]) -> RunConfig {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/test/bevformer_e2e.yaml");
        let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
        RunConfig::load(&path, &set).unwrap().config
    }

    fn names(map: &VarMap) -> Vec<String> {
        let mut n: Vec<String> = named_vars(map).into_iter().map(|(k, _)| k).collect();
        n.sort();
        n
    }

    /// Issue 22: BEVCon adds nothing at inference. A BEVCon config builds, for prediction, exactly
    /// the baseline's detector: no EMA twin, no projection head, the same variables.
    #[test]
    fn inference_on_a_bevcon_config_builds_no_bevcon_module_issue_22() {
        let on = e2e(&[]);
        assert!(on.bevcon.active(), "the e2e config trains with BEVCon");
        let off = e2e(&["bevcon.enabled=false"]);
        let m_on = build_inference_model(&on, &Device::Cpu).unwrap();
        let m_off = build_inference_model(&off, &Device::Cpu).unwrap();
        assert!(m_on.ema.is_none(), "inference built an EMA twin");
        let (n_on, n_off) = (names(&m_on.varmap), names(&m_off.varmap));
        assert_eq!(n_on, n_off);
        assert!(!n_on.iter().any(|n| n.starts_with(&format!("{BEVCON_PREFIX}."))));
        // Training the same config does build them (so the check above can fail).
        let t = build_train_model(&on, &Device::Cpu).unwrap();
        assert!(t.bevcon.ema().is_some() && t.bevcon.instance().is_some() && t.bevcon.perspective().is_some());
        let n_train = names(&t.varmap);
        assert!(n_train.iter().any(|n| n.starts_with(&format!("{BEVCON_PREFIX}."))));
        // A BEVCon checkpoint's model tensors load into the inference model, heads ignored.
        let tensors: TensorMap = named_vars(&t.varmap).into_iter().map(|(k, v)| (k, v.as_tensor().clone())).collect();
        load_vars(tensors.clone(), &named_vars(&m_on.varmap), true, "a BEVCon checkpoint").unwrap();
        assert!(load_vars(tensors, &named_vars(&m_on.varmap), false, "a BEVCon checkpoint").is_err());
    }
}
