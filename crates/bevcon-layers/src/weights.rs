//! Weight files: reading `.safetensors` / PyTorch `.pth` state dicts, and building a module with a
//! strict key check (every missing, unexpected or wrongly shaped tensor is listed in one typed
//! error, [`LayerError::WeightKeys`]).

use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};

use crate::error::{LayerError, Result};

/// Keys ending with one of these are PyTorch bookkeeping this crate never needs; they are
/// neither required nor reported as unexpected: BatchNorm's `num_batches_tracked` counters and
/// the non-learned `code_weights` buffer of mmdet3d's detection heads (bevcon keeps code weights
/// in the config).
pub const ALWAYS_IGNORED_SUFFIXES: &[&str] = &["num_batches_tracked", "code_weights"];

/// Reads every tensor of a `.safetensors` file or a PyTorch pickle (`.pth`, `.pt`, `.bin`,
/// `torch.save(state_dict)` zip format; also mmcv / mmdet3d checkpoints, whose tensors sit under
/// `state_dict` beside `meta`, and checkpoints with a `model` entry) onto `dev`, keeping the
/// stored dtypes.
pub fn read_weights(path: impl AsRef<Path>, dev: &Device) -> Result<HashMap<String, Tensor>> {
    let path = path.as_ref();
    let ps = path.display().to_string();
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let err = |e: candle_core::Error| LayerError::WeightFile { path: ps.clone(), reason: e.to_string() };
    match ext.as_str() {
        "safetensors" => candle_core::safetensors::load(path, dev).map_err(err),
        "pth" | "pt" | "bin" | "ckpt" => {
            // a plain state dict, else mmcv's {"meta", "state_dict"} layout, else {"model"}
            let mut v = candle_core::pickle::read_all(path).map_err(err)?;
            for key in ["state_dict", "model"] {
                if !v.is_empty() {
                    break;
                }
                v = candle_core::pickle::read_all_with_key(path, Some(key)).unwrap_or_default();
            }
            if v.is_empty() {
                return Err(LayerError::WeightFile { path: ps, reason: "no tensors: neither a state dict nor a checkpoint with `state_dict` or `model`".into() });
            }
            let mut m = HashMap::with_capacity(v.len());
            for (k, t) in v {
                m.insert(k, t.to_device(dev).map_err(err)?);
            }
            Ok(m)
        }
        _ => Err(LayerError::WeightFile { path: ps, reason: format!("unknown extension {ext:?} (want .safetensors or .pth)") }),
    }
}

/// Keeps the tensors whose key starts with `prefix` (e.g. "backbone.") and strips it.
pub fn strip_prefix(tensors: HashMap<String, Tensor>, prefix: &str) -> HashMap<String, Tensor> {
    tensors.into_iter().filter_map(|(k, v)| k.strip_prefix(prefix).map(|s| (s.to_string(), v))).collect()
}

fn ignored(key: &str, ignore_prefixes: &[&str]) -> bool {
    ALWAYS_IGNORED_SUFFIXES.iter().any(|s| key.ends_with(s)) || ignore_prefixes.iter().any(|p| key.starts_with(p))
}

#[derive(Default)]
struct Record {
    requested: BTreeSet<String>,
    missing: BTreeSet<String>,
    mismatched: Vec<String>,
}

struct CheckedBackend {
    tensors: HashMap<String, Tensor>,
    record: Arc<Mutex<Record>>,
}

impl SimpleBackend for CheckedBackend {
    fn get(&self, s: Shape, name: &str, _h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut rec = self.record.lock().map_err(|_| candle_core::Error::Msg("weights record poisoned".into()))?;
        rec.requested.insert(name.to_string());
        match self.tensors.get(name) {
            Some(t) if t.shape() == &s => t.to_dtype(dtype)?.to_device(dev),
            Some(t) => {
                rec.mismatched.push(format!("{name}: file {:?} vs module {:?}", t.dims(), s.dims()));
                Tensor::zeros(s, dtype, dev)
            }
            None => {
                rec.missing.insert(name.to_string());
                Tensor::zeros(s, dtype, dev)
            }
        }
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("cannot find tensor {name}"),
        }
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// Builds a module with `build` from `tensors`, then checks the keys: any tensor the module asked
/// for and did not get, any tensor of `tensors` the module did not use (except keys starting with
/// one of `ignore_prefixes`, e.g. torchvision's "fc.", and `num_batches_tracked`), and any shape
/// mismatch give [`LayerError::WeightKeys`] naming them all. `source` names the origin in errors.
pub fn build_checked<M>(tensors: HashMap<String, Tensor>, source: &str, ignore_prefixes: &[&str], dtype: DType, dev: &Device, build: impl FnOnce(VarBuilder) -> Result<M>) -> Result<M> {
    let record = Arc::new(Mutex::new(Record::default()));
    let keys: Vec<String> = tensors.keys().cloned().collect();
    let backend = CheckedBackend { tensors, record: record.clone() };
    let vb = VarBuilder::from_backend(Box::new(backend), dtype, dev.clone());
    let module = build(vb)?;
    let rec = record.lock().map_err(|_| LayerError::WeightFile { path: source.into(), reason: "record poisoned".into() })?;
    let mut unexpected: Vec<String> = keys.into_iter().filter(|k| !rec.requested.contains(k) && !ignored(k, ignore_prefixes)).collect();
    unexpected.sort();
    let missing: Vec<String> = rec.missing.iter().cloned().collect();
    if missing.is_empty() && unexpected.is_empty() && rec.mismatched.is_empty() {
        Ok(module)
    } else {
        Err(LayerError::WeightKeys { path: source.into(), missing, unexpected, mismatched: rec.mismatched.clone() })
    }
}

/// [`read_weights`] then [`build_checked`].
pub fn load_checked<M>(path: impl AsRef<Path>, ignore_prefixes: &[&str], dtype: DType, dev: &Device, build: impl FnOnce(VarBuilder) -> Result<M>) -> Result<M> {
    let path = path.as_ref();
    let t = read_weights(path, dev)?;
    build_checked(t, &path.display().to_string(), ignore_prefixes, dtype, dev, build)
}

/// The names and shapes of every tensor `build` requests (parameters and buffers), sorted.
pub fn expected_shapes<M>(dev: &Device, build: impl FnOnce(VarBuilder) -> Result<M>) -> Result<Vec<(String, Vec<usize>)>> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, dev);
    let _ = build(vb)?;
    let data = vm.data().lock().map_err(|_| LayerError::WeightFile { path: "<varmap>".into(), reason: "lock poisoned".into() })?;
    let mut v: Vec<(String, Vec<usize>)> = data.iter().map(|(k, var)| (k.clone(), var.dims().to_vec())).collect();
    v.sort();
    Ok(v)
}

/// Copies `tensors` into the vars of `varmap` (a trainer's model built with
/// `VarBuilder::from_varmap`), with the same strict key check as [`build_checked`]. Nothing is
/// written when the check fails.
pub fn load_into_varmap(varmap: &VarMap, tensors: &HashMap<String, Tensor>, source: &str, ignore_prefixes: &[&str]) -> Result<()> {
    let data = varmap.data().lock().map_err(|_| LayerError::WeightFile { path: source.into(), reason: "varmap lock poisoned".into() })?;
    let mut missing: Vec<String> = data.keys().filter(|k| !tensors.contains_key(*k)).cloned().collect();
    missing.sort();
    let mut unexpected: Vec<String> = tensors.keys().filter(|k| !data.contains_key(*k) && !ignored(k, ignore_prefixes)).cloned().collect();
    unexpected.sort();
    let mut mismatched = Vec::new();
    for (k, var) in data.iter() {
        if let Some(t) = tensors.get(k) {
            if t.dims() != var.dims() {
                mismatched.push(format!("{k}: file {:?} vs module {:?}", t.dims(), var.dims()));
            }
        }
    }
    mismatched.sort();
    if !(missing.is_empty() && unexpected.is_empty() && mismatched.is_empty()) {
        return Err(LayerError::WeightKeys { path: source.into(), missing, unexpected, mismatched });
    }
    for (k, var) in data.iter() {
        if let Some(t) = tensors.get(k) {
            var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
        }
    }
    Ok(())
}
