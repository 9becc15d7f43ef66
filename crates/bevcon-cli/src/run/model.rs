//! What every model command builds from a config: the device, the detector (+ BEVCon and its
//! EMA twin for training), and weights from files.

use anyhow::{anyhow, bail, Context, Result};
use bevcon_core::bevcon::Bevcon;
use bevcon_train::checkpoint::{latest_in, load_into_vars};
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
    let seed = cfg.model_seed();
    let FamilyModel { detector, varmap, ema, image_channels, queue_length, .. } = family::build(&cfg.model, &cfg.bevcon, true, seed, dev)?;
    let vb = seeded_var_builder(&varmap, seed, DType::F32, dev).pp(BEVCON_PREFIX);
    let bevcon = Bevcon::new(cfg.bevcon.clone(), detector.detector(), &image_channels, ema, vb).context("building BEVCon (bevcon section)")?;
    Ok(TrainModel { detector, bevcon, varmap, queue_length })
}

/// Builds the detector alone (inference; its weights are loaded afterwards).
pub fn build_inference_model(cfg: &RunConfig, dev: &Device) -> Result<FamilyModel> {
    family::build(&cfg.model, &cfg.bevcon, false, cfg.model_seed(), dev)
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

/// Model tensors from a `*.safetensors` file or a checkpoint (its `model.safetensors`).
pub fn read_model_tensors(path: &Path, dev: &Device) -> Result<TensorMap> {
    let file = if path.is_file() { path.to_path_buf() } else { resolve_checkpoint(path)?.join("model.safetensors") };
    let t: HashMap<String, Tensor> = candle_core::safetensors::load(&file, dev).with_context(|| format!("reading weights {}", file.display()))?;
    Ok(t.into_iter().collect())
}

/// Loads every variable of `vars` from `tensors` (names must match exactly, except that
/// checkpoint entries under `bevcon.` are ignored when `ignore_bevcon`: inference needs no
/// projection head).
pub fn load_vars(tensors: TensorMap, vars: &[(String, Var)], ignore_bevcon: bool, what: &str) -> Result<()> {
    let prefix = format!("{BEVCON_PREFIX}.");
    let tensors: TensorMap = if ignore_bevcon { tensors.into_iter().filter(|(k, _)| !k.starts_with(&prefix)).collect() } else { tensors };
    load_into_vars(&tensors, vars, what).map_err(|e| anyhow!("loading {what}: {e}"))
}

/// Saves the variables of a map as one safetensors file.
pub fn save_vars(varmap: &VarMap, path: &Path) -> Result<()> {
    let map: HashMap<String, Tensor> = named_vars(varmap).into_iter().map(|(k, v)| (k, v.as_tensor().clone())).collect();
    candle_core::safetensors::save(&map, path).with_context(|| format!("writing {}", path.display()))
}

/// Loads a [`PretrainedInit`] into the model's variables; returns how many were set. Nothing is
/// changed when a check fails; the error lists (up to 8 of) the missing, mismatched and unused
/// names.
pub fn load_pretrained(vars: &[(String, Var)], init: &PretrainedInit, dev: &Device) -> Result<usize> {
    let what = format!("train.pretrained {}", init.path.display());
    let all = bevcon_layers::weights::read_weights(&init.path, dev).map_err(|e| anyhow!("{what}: {e}"))?;
    let file: HashMap<String, Tensor> = all.into_iter().filter_map(|(k, t)| k.strip_prefix(init.file_prefix.as_str()).map(|k| (k.to_string(), t))).collect();
    let targets: Vec<(&str, &Var)> = vars.iter().filter_map(|(n, v)| n.strip_prefix(init.model_prefix.as_str()).map(|k| (k, v))).collect();
    if targets.is_empty() {
        bail!("{what}: the model has no variable under `{}` (model_prefix)", init.model_prefix);
    }
    let (mut missing, mut mismatched) = (Vec::new(), Vec::new());
    for (k, v) in &targets {
        match file.get(*k) {
            Some(t) if t.dims() == v.dims() => {}
            Some(t) => mismatched.push(format!("{k}: file {:?}, model {:?}", t.dims(), v.dims())),
            None if k.ends_with("num_batches_tracked") => {}
            None => missing.push(k.to_string()),
        }
    }
    let used: std::collections::HashSet<&str> = targets.iter().map(|(k, _)| *k).collect();
    let mut unused: Vec<&String> = file.keys().filter(|k| !used.contains(k.as_str()) && !init.ignore.iter().any(|p| k.starts_with(p.as_str()))).collect();
    if !(missing.is_empty() && mismatched.is_empty() && unused.is_empty()) {
        missing.sort();
        mismatched.sort();
        unused.sort();
        let few = |v: Vec<String>| if v.len() > 8 { format!("{:?} and {} more", &v[..8], v.len() - 8) } else { format!("{v:?}") };
        bail!(
            "{what} into `{}*`: missing {}, wrong shape {}, unused (not in `ignore`) {}",
            init.model_prefix,
            few(missing),
            few(mismatched),
            few(unused.into_iter().cloned().collect())
        );
    }
    let mut n = 0;
    for (k, v) in &targets {
        if let Some(t) = file.get(*k) {
            v.set(&t.to_dtype(v.dtype())?.to_device(v.device())?).with_context(|| format!("{what}: setting `{k}`"))?;
            n += 1;
        }
    }
    Ok(n)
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
