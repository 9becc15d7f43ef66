//! Checkpoints: a folder per checkpoint, tensors in safetensors, metadata in JSON, written
//! atomically, with a `latest` pointer and keep-last-K pruning.
//!
//! Layout of a checkpoint root (the folder given to [`CheckpointManager::open`]):
//!
//! ```text
//! <root>/
//!   latest                      text: the folder name of the newest checkpoint ("step-0000000200")
//!   step-0000000100/
//!     meta.json                 step, epoch, position, optimizer step counts, RNG state, file list,
//!                               length and CRC-32 of every other file
//!     model.safetensors         model variables by name
//!     optimizer.safetensors     "m.<name>" / "v.<name>" AdamW moments
//!     extra.<set>.safetensors   one file per extra set ("ema", "bn_stats", ...)
//!     config.txt                the resolved config text
//!   step-0000000200/ ...
//! ```
//!
//! A checkpoint is written into `<root>/.tmp-step-XXXXXXXXXX-<pid>/`, every file is fsynced,
//! the folder is fsynced and renamed to `step-XXXXXXXXXX` (the commit point), the root is
//! fsynced, then `latest` is replaced the same way (temp file, fsync, rename). A write killed at
//! any point leaves the previous checkpoint and pointer intact; leftover `.tmp-*` entries are
//! ignored by readers and removed by [`CheckpointManager::open`]. Pruning renames an old
//! checkpoint to `.tmp-prune-*` before deleting it, so a kill during the deletion never leaves a
//! half-deleted `step-*` folder that still looks complete.
//!
//! Integrity: `meta.json` records the length and CRC-32 of every other file of the checkpoint
//! (`files`); [`Checkpoint::load`] and [`load_model`] verify each file they read against it, so
//! a file cut short or overwritten in place (same size) is a [`TrainError::DamagedCheckpoint`]
//! naming the file. [`load_newest_intact`] passes over damaged checkpoints to the newest one that
//! reads back, saying which it skipped and why; [`intact_checkpoints`] lists those that verify.
//! Checkpoints written before the checksums existed load unverified.

use crate::error::{Result, TrainError};
use crate::optim::{OptimizerState, ParamMoments};
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Named tensors.
pub type TensorMap = BTreeMap<String, Tensor>;

/// Format tag in `meta.json`.
pub const FORMAT: &str = "bevcon-train-checkpoint";
/// Format version in `meta.json`.
pub const VERSION: u32 = 1;
const META: &str = "meta.json";
const MODEL: &str = "model.safetensors";
const OPTIM: &str = "optimizer.safetensors";
const CONFIG: &str = "config.txt";
const LATEST: &str = "latest";
const TMP_PREFIX: &str = ".tmp-";
const OLD_PREFIX: &str = ".tmp-old-";
/// A pruned checkpoint being deleted (never restored by `open`).
const PRUNE_PREFIX: &str = ".tmp-prune-";
const STEP_PREFIX: &str = "step-";

/// When checkpoints are written and how many are kept (the config of the trainer's policy).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    /// Write a checkpoint every this many optimizer steps; `0` disables periodic checkpoints.
    /// Default `1000`.
    pub every_n_steps: u64,
    /// Keep only the newest this many checkpoints (`0` keeps all). Default `3`.
    pub keep_last: usize,
    /// Write a checkpoint when training ends. Default `true`.
    pub at_end: bool,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        Self { every_n_steps: 1000, keep_last: 3, at_end: true }
    }
}

/// Everything a checkpoint holds.
#[derive(Clone, Debug, Default)]
pub struct Checkpoint {
    /// Optimizer steps completed.
    pub step: u64,
    /// Epoch of the next batch (0-based).
    pub epoch: u64,
    /// Index of the next step within `epoch`.
    pub step_in_epoch: u64,
    /// Data batches per step of the run that wrote it (`TrainConfig::micro_batches`); the data
    /// position is `step_in_epoch * micro_batches` batches into the epoch.
    pub micro_batches: u64,
    /// Model variables by name.
    pub model: TensorMap,
    /// Extra named variable sets (EMA twin, BatchNorm running statistics, ...). Set names are
    /// `[A-Za-z0-9_-]+`.
    pub extra: BTreeMap<String, TensorMap>,
    /// Optimizer moments and step counts by variable name.
    pub optimizer: OptimizerState,
    /// Opaque RNG (or any other) state the caller provides, by name.
    pub rng: BTreeMap<String, Vec<u8>>,
    /// The resolved config text.
    pub config_text: String,
}

/// `meta.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// Optimizer steps completed.
    pub step: u64,
    /// Epoch of the next batch.
    pub epoch: u64,
    /// Index of the next step within `epoch`.
    pub step_in_epoch: u64,
    /// Data batches per step (absent in checkpoints written before it existed: 1).
    #[serde(default = "one")]
    pub micro_batches: u64,
    /// Per-variable optimizer step counts.
    pub optimizer_steps: BTreeMap<String, u64>,
    /// Extra set name -> file name.
    pub extra_files: BTreeMap<String, String>,
    /// RNG states, hex-encoded.
    pub rng: BTreeMap<String, String>,
    /// File name -> length and checksum of every other file of the checkpoint (absent in
    /// checkpoints written before it existed: those load unverified).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub files: BTreeMap<String, FileCheck>,
}

/// A file's length and CRC-32 (IEEE, as zlib's `crc32`, 8 hex digits) as `meta.json` records
/// them.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileCheck {
    /// Length in bytes.
    pub bytes: u64,
    /// CRC-32 of the whole file.
    pub crc32: String,
}

impl FileCheck {
    /// The check of `bytes`.
    pub fn of(bytes: &[u8]) -> Self {
        FileCheck { bytes: bytes.len() as u64, crc32: format!("{:08x}", crc32fast::hash(bytes)) }
    }

    /// The check of a file, streamed (one buffer in memory, not the file).
    pub fn of_file(path: &Path) -> Result<Self> {
        let mut f = File::open(path).map_err(io(path))?;
        let mut hasher = crc32fast::Hasher::new();
        let mut buf = vec![0u8; 1 << 20];
        let mut bytes = 0u64;
        loop {
            let n = f.read(&mut buf).map_err(io(path))?;
            if n == 0 {
                break;
            }
            hasher.update(&buf[..n]);
            bytes += n as u64;
        }
        Ok(FileCheck { bytes, crc32: format!("{:08x}", hasher.finalize()) })
    }

    /// `Ok` when `actual` (the file `path` as read) matches this record.
    fn verify(&self, actual: &FileCheck, path: &Path) -> Result<()> {
        let damaged = |message: String| Err(TrainError::DamagedCheckpoint { path: path.to_path_buf(), message });
        if actual.bytes != self.bytes {
            let how = if actual.bytes < self.bytes { "cut short" } else { "grown" };
            return damaged(format!("{} bytes, but meta.json records {} ({how} after it was written)", actual.bytes, self.bytes));
        }
        if actual.crc32 != self.crc32 {
            return damaged(format!("CRC-32 {}, but meta.json records {} (its bytes changed after it was written)", actual.crc32, self.crc32));
        }
        Ok(())
    }
}

fn one() -> u64 {
    1
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |e| TrainError::io(path, e)
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = File::create(path).map_err(io(path))?;
    f.write_all(bytes).map_err(io(path))?;
    f.sync_all().map_err(io(path))?;
    Ok(())
}

fn sync_dir(path: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        File::open(path).and_then(|f| f.sync_all()).map_err(io(path))?;
    }
    #[cfg(not(unix))]
    {
        let _ = path;
    }
    Ok(())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Option<Vec<u8>> {
    if s.len() % 2 != 0 {
        return None;
    }
    (0..s.len()).step_by(2).map(|i| s.get(i..i + 2).and_then(|h| u8::from_str_radix(h, 16).ok())).collect()
}

fn valid_set_name(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

/// Whether every element of `t` is finite (integer tensors always are).
pub fn tensor_is_finite(t: &Tensor) -> Result<bool> {
    if !t.dtype().is_float() || t.elem_count() == 0 {
        return Ok(true);
    }
    // A sum in f64 of finite f32/f16/bf16 values cannot overflow; NaN and inf propagate.
    Ok(t.to_dtype(DType::F64)?.sum_all()?.to_scalar::<f64>()?.is_finite())
}

fn check_finite(map: &TensorMap, set: &str) -> Result<()> {
    for (name, t) in map {
        if !tensor_is_finite(t)? {
            return Err(TrainError::NonFiniteCheckpoint { set: set.to_string(), name: name.clone() });
        }
    }
    Ok(())
}

/// Writes `map` as a safetensors file (streamed: one tensor in host memory at a time beyond
/// the set's host copies) and fsyncs it.
fn write_st(map: &TensorMap, path: &Path) -> Result<()> {
    let mut cpu = Vec::with_capacity(map.len());
    for (name, t) in map {
        cpu.push((name.clone(), t.to_device(&Device::Cpu)?.contiguous()?));
    }
    safetensors::serialize_to_file(cpu, None, path)
        .map_err(|e| TrainError::Safetensors { path: path.to_path_buf(), message: e.to_string() })?;
    File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

/// Reads a checkpoint file, verified against its record in `meta.json` when there is one.
fn read_checked(path: &Path, check: Option<&FileCheck>) -> Result<Vec<u8>> {
    let bytes = fs::read(path).map_err(io(path))?;
    if let Some(c) = check {
        c.verify(&FileCheck::of(&bytes), path)?;
    }
    Ok(bytes)
}

fn load_st(path: &Path, device: &Device, check: Option<&FileCheck>) -> Result<TensorMap> {
    let bytes = read_checked(path, check)?;
    let map: HashMap<String, Tensor> = candle_core::safetensors::load_buffer(&bytes, device)
        .map_err(|e| TrainError::Safetensors { path: path.to_path_buf(), message: e.to_string() })?;
    Ok(map.into_iter().collect())
}

/// The folder name of the checkpoint after `step` steps.
pub fn checkpoint_name(step: u64) -> String {
    format!("{STEP_PREFIX}{step:010}")
}

fn parse_step(name: &str) -> Option<u64> {
    let digits = name.strip_prefix(STEP_PREFIX)?;
    if digits.len() == 10 && digits.bytes().all(|b| b.is_ascii_digit()) {
        digits.parse().ok()
    } else {
        None
    }
}

impl Checkpoint {
    /// Writes this checkpoint as the folder `dir` (which must not exist) through a temp folder
    /// `tmp` in the same parent. Used by [`CheckpointManager::save`].
    fn write_to(&self, tmp: &Path) -> Result<()> {
        for set in self.extra.keys() {
            if !valid_set_name(set) {
                return Err(TrainError::config("checkpoint.extra", format!("set name `{set}` must be [A-Za-z0-9_-]+")));
            }
        }
        let mut moments = TensorMap::new();
        for (name, pm) in &self.optimizer.params {
            moments.insert(format!("m.{name}"), pm.m.clone());
            moments.insert(format!("v.{name}"), pm.v.clone());
        }
        // Check every tensor before touching the disk.
        check_finite(&self.model, "model")?;
        check_finite(&moments, "optimizer")?;
        for (set, map) in &self.extra {
            check_finite(map, set)?;
        }
        let extra_files: BTreeMap<String, String> = self.extra.keys().map(|set| (set.clone(), format!("extra.{set}.safetensors"))).collect();
        fs::create_dir_all(tmp).map_err(io(tmp))?;
        let mut files = BTreeMap::new();
        // Each file is checked as read back from the disk, so the record is of what was written.
        let mut written = |name: &str| -> Result<()> {
            files.insert(name.to_string(), FileCheck::of_file(&tmp.join(name))?);
            Ok(())
        };
        write_st(&self.model, &tmp.join(MODEL))?;
        written(MODEL)?;
        write_st(&moments, &tmp.join(OPTIM))?;
        written(OPTIM)?;
        for (set, map) in &self.extra {
            write_st(map, &tmp.join(&extra_files[set]))?;
            written(&extra_files[set])?;
        }
        write_synced(&tmp.join(CONFIG), self.config_text.as_bytes())?;
        written(CONFIG)?;
        let meta = CheckpointMeta {
            format: FORMAT.to_string(),
            version: VERSION,
            step: self.step,
            epoch: self.epoch,
            step_in_epoch: self.step_in_epoch,
            micro_batches: self.micro_batches,
            optimizer_steps: self.optimizer.params.iter().map(|(k, v)| (k.clone(), v.step)).collect(),
            extra_files: extra_files.clone(),
            rng: self.rng.iter().map(|(k, v)| (k.clone(), hex(v))).collect(),
            files,
        };
        let meta_json = serde_json::to_vec_pretty(&meta).map_err(|e| TrainError::Json { path: tmp.join(META), source: e })?;
        write_synced(&tmp.join(META), &meta_json)?;
        sync_dir(tmp)?;
        Ok(())
    }

    /// Reads a checkpoint folder (`step-XXXXXXXXXX`), or the latest checkpoint of a checkpoint
    /// root, onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Checkpoint> {
        let dir = if path.join(META).is_file() {
            path.to_path_buf()
        } else {
            latest_in(path)?.ok_or_else(|| TrainError::NoCheckpoint(path.to_path_buf()))?
        };
        let meta = read_meta(&dir)?;
        let mismatch = |m: String| TrainError::CheckpointMismatch { path: dir.clone(), message: m };
        let load = |name: &str| load_st(&dir.join(name), device, meta.files.get(name));
        let model = load(MODEL)?;
        let mut moments = load(OPTIM)?;
        let mut params = BTreeMap::new();
        for (name, step) in &meta.optimizer_steps {
            let m = moments.remove(&format!("m.{name}")).ok_or_else(|| mismatch(format!("no first moment for `{name}`")))?;
            let v = moments.remove(&format!("v.{name}")).ok_or_else(|| mismatch(format!("no second moment for `{name}`")))?;
            params.insert(name.clone(), ParamMoments { step: *step, m, v });
        }
        if let Some(k) = moments.keys().next() {
            return Err(mismatch(format!("moment `{k}` has no step count")));
        }
        let mut extra = BTreeMap::new();
        for (set, file) in &meta.extra_files {
            if !valid_set_name(set) || *file != format!("extra.{set}.safetensors") {
                return Err(mismatch(format!("bad extra set entry `{set}` -> `{file}`")));
            }
            extra.insert(set.clone(), load(file)?);
        }
        let mut rng = BTreeMap::new();
        for (k, h) in &meta.rng {
            rng.insert(k.clone(), unhex(h).ok_or_else(|| mismatch(format!("rng `{k}` is not hex")))?);
        }
        let cfg_path = dir.join(CONFIG);
        let config_text = String::from_utf8(read_checked(&cfg_path, meta.files.get(CONFIG))?)
            .map_err(|e| TrainError::DamagedCheckpoint { path: cfg_path.clone(), message: format!("not UTF-8 text: {e}") })?;
        Ok(Checkpoint {
            step: meta.step,
            epoch: meta.epoch,
            step_in_epoch: meta.step_in_epoch,
            micro_batches: meta.micro_batches,
            model,
            extra,
            optimizer: OptimizerState { params },
            rng,
            config_text,
        })
    }
}

/// Reads and checks a checkpoint folder's `meta.json` (format and version).
fn read_meta(dir: &Path) -> Result<CheckpointMeta> {
    let meta_path = dir.join(META);
    let meta_bytes = fs::read(&meta_path).map_err(io(&meta_path))?;
    let meta: CheckpointMeta = serde_json::from_slice(&meta_bytes).map_err(|e| TrainError::Json { path: meta_path.clone(), source: e })?;
    if meta.format != FORMAT || meta.version != VERSION {
        return Err(TrainError::CheckpointMismatch {
            path: dir.to_path_buf(),
            message: format!("format {} v{} (expected {FORMAT} v{VERSION})", meta.format, meta.version),
        });
    }
    Ok(meta)
}

/// The model variables of a checkpoint folder alone (inference), verified against `meta.json`.
pub fn load_model(dir: &Path, device: &Device) -> Result<TensorMap> {
    let meta = read_meta(dir)?;
    load_st(&dir.join(MODEL), device, meta.files.get(MODEL))
}

/// Verifies every file of a checkpoint folder against `meta.json` without parsing tensors;
/// returns whether there were checksums to verify (`false`: a checkpoint written before them,
/// whose files were only found to exist).
pub fn verify(dir: &Path) -> Result<bool> {
    let meta = read_meta(dir)?;
    let mut names: BTreeSet<String> = [MODEL, OPTIM, CONFIG].iter().map(|s| s.to_string()).collect();
    names.extend(meta.extra_files.values().cloned());
    names.extend(meta.files.keys().cloned());
    for name in &names {
        let path = dir.join(name);
        if !path.is_file() {
            return Err(TrainError::DamagedCheckpoint { path, message: "missing".into() });
        }
        if let Some(c) = meta.files.get(name) {
            c.verify(&FileCheck::of_file(&path)?, &path)?;
        }
    }
    Ok(!meta.files.is_empty())
}

/// A checkpoint [`load_newest_intact`] passed over, and why.
#[derive(Debug)]
pub struct Skipped {
    /// Its step (optimizer steps completed).
    pub step: u64,
    /// Its folder.
    pub dir: PathBuf,
    /// Why it was not used (a damaged or missing file, unreadable metadata).
    pub error: TrainError,
}

/// Loads the newest checkpoint of `root` that reads back intact: the one `latest` names (else
/// the highest step), then, while one fails to load, the next older one. Returns it, its
/// folder and the ones passed over, newest first (a `latest` naming a missing folder is one of
/// them). Errors with [`TrainError::NoCheckpoint`] when `root` holds none, and with
/// [`TrainError::NoIntactCheckpoint`] when none loads.
pub fn load_newest_intact(root: &Path, device: &Device) -> Result<(Checkpoint, PathBuf, Vec<Skipped>)> {
    let mut all = list_checkpoints(root)?;
    let mut skipped = Vec::new();
    if let Ok(text) = fs::read_to_string(root.join(LATEST)) {
        if let Some(step) = parse_step(text.trim()) {
            let dir = root.join(text.trim());
            if !all.iter().any(|(s, _)| *s == step) {
                skipped.push(Skipped { step, dir: dir.clone(), error: TrainError::NoCheckpoint(dir) });
            }
            // Checkpoints newer than the pointer belong to an abandoned line of the run.
            all.retain(|(s, _)| *s <= step);
        }
    }
    if all.is_empty() && skipped.is_empty() {
        return Err(TrainError::NoCheckpoint(root.to_path_buf()));
    }
    for (step, dir) in all.into_iter().rev() {
        match Checkpoint::load(&dir, device) {
            Ok(ck) => return Ok((ck, dir, skipped)),
            Err(error) => skipped.push(Skipped { step, dir, error }),
        }
    }
    let details = skipped.iter().map(|s| format!("{}: {}", s.dir.display(), s.error)).collect::<Vec<_>>().join("; ");
    Err(TrainError::NoIntactCheckpoint { root: root.to_path_buf(), details })
}

/// The completed checkpoints of `root` whose files verify ([`verify`]), sorted by step.
pub fn intact_checkpoints(root: &Path) -> Result<Vec<(u64, PathBuf)>> {
    Ok(list_checkpoints(root)?.into_iter().filter(|(_, dir)| verify(dir).is_ok()).collect())
}

/// Copies `tensors` into `vars`: the names must match exactly (no missing, no unexpected) and
/// shapes and dtypes must agree; on a mismatch nothing is changed. `what` names the set in
/// errors.
pub fn load_into_vars(tensors: &TensorMap, vars: &[(String, Var)], what: &str) -> Result<()> {
    let mine: BTreeSet<&str> = vars.iter().map(|(n, _)| n.as_str()).collect();
    let theirs: BTreeSet<&str> = tensors.keys().map(|s| s.as_str()).collect();
    let err = |m: String| TrainError::CheckpointMismatch { path: PathBuf::from(what), message: m };
    if mine != theirs {
        let missing: Vec<_> = mine.difference(&theirs).collect();
        let unexpected: Vec<_> = theirs.difference(&mine).collect();
        return Err(err(format!(
            "{} variables missing from the checkpoint {}, {} unexpected {}",
            missing.len(),
            few(&missing),
            unexpected.len(),
            few(&unexpected)
        )));
    }
    // Check everything before changing anything.
    for (name, var) in vars {
        let Some(t) = tensors.get(name) else { continue };
        if t.dims() != var.dims() || t.dtype() != var.dtype() {
            return Err(err(format!(
                "`{name}`: variable {:?} {:?}, checkpoint {:?} {:?}",
                var.dims(),
                var.dtype(),
                t.dims(),
                t.dtype()
            )));
        }
    }
    for (name, var) in vars {
        if let Some(t) = tensors.get(name) {
            var.set(&t.to_device(var.device())?)?;
        }
    }
    Ok(())
}

/// Up to 8 names, then how many more.
fn few(names: &[&&str]) -> String {
    const SHOWN: usize = 8;
    let list = format!("{:?}", &names[..names.len().min(SHOWN)]);
    if names.len() > SHOWN {
        format!("{list} and {} more", names.len() - SHOWN)
    } else {
        list
    }
}

/// The current values of named variables as a [`TensorMap`] (detached copies of the handles).
pub fn vars_to_map(vars: &[(String, Var)]) -> TensorMap {
    vars.iter().map(|(n, v)| (n.clone(), v.as_detached_tensor())).collect()
}

/// The completed checkpoints in `root`, sorted by step.
pub fn list_checkpoints(root: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    let rd = match fs::read_dir(root) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(TrainError::io(root, e)),
    };
    for entry in rd {
        let entry = entry.map_err(io(root))?;
        let name = entry.file_name();
        let Some(step) = name.to_str().and_then(parse_step) else { continue };
        let p = entry.path();
        if p.join(META).is_file() {
            out.push((step, p));
        }
    }
    out.sort();
    Ok(out)
}

/// The checkpoint `root/latest` points to, or, when the pointer is missing or dangling, the
/// completed checkpoint with the highest step; `None` when there is none.
pub fn latest_in(root: &Path) -> Result<Option<PathBuf>> {
    let pointer = root.join(LATEST);
    if let Ok(text) = fs::read_to_string(&pointer) {
        let name = text.trim();
        if parse_step(name).is_some() {
            let p = root.join(name);
            if p.join(META).is_file() {
                return Ok(Some(p));
            }
        }
    }
    Ok(list_checkpoints(root)?.pop().map(|(_, p)| p))
}

/// Writes checkpoints into one root folder, keeps the last K, maintains `latest`.
#[derive(Debug, Clone)]
pub struct CheckpointManager {
    root: PathBuf,
    keep_last: usize,
}

impl CheckpointManager {
    /// Opens (creating it if needed) a checkpoint root and removes leftovers of interrupted
    /// writes (`.tmp-*`). A complete checkpoint that a killed re-save of the same step had
    /// moved aside (`.tmp-old-step-X-<pid>`) is put back when `step-X` is missing. One writer
    /// per checkpoint root.
    pub fn open(root: impl Into<PathBuf>, keep_last: usize) -> Result<Self> {
        let root = root.into();
        fs::create_dir_all(&root).map_err(io(&root))?;
        let mut entries = Vec::new();
        for entry in fs::read_dir(&root).map_err(io(&root))? {
            let entry = entry.map_err(io(&root))?;
            if let Some(name) = entry.file_name().to_str().filter(|n| n.starts_with(TMP_PREFIX)) {
                entries.push((name.to_string(), entry.path()));
            }
        }
        for (name, p) in entries {
            let moved_aside = name
                .strip_prefix(OLD_PREFIX)
                .and_then(|rest| rest.rsplit_once('-'))
                .map(|(step_name, _pid)| step_name.to_string())
                .filter(|step_name| parse_step(step_name).is_some());
            if let Some(step_name) = moved_aside {
                let dest = root.join(&step_name);
                if !dest.exists() && p.join(META).is_file() {
                    fs::rename(&p, &dest).map_err(io(&p))?;
                    continue;
                }
            }
            let r = if p.is_dir() { fs::remove_dir_all(&p) } else { fs::remove_file(&p) };
            r.map_err(io(&p))?;
        }
        sync_dir(&root)?;
        Ok(Self { root, keep_last })
    }

    /// The root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The latest completed checkpoint (see [`latest_in`]).
    pub fn latest(&self) -> Result<Option<PathBuf>> {
        latest_in(&self.root)
    }

    /// The completed checkpoints, sorted by step.
    pub fn list(&self) -> Result<Vec<(u64, PathBuf)>> {
        list_checkpoints(&self.root)
    }

    /// Writes `ckpt` atomically as `step-XXXXXXXXXX`, points `latest` at it, prunes old ones,
    /// and returns its folder. Refuses (writing nothing) when any tensor is non-finite.
    pub fn save(&self, ckpt: &Checkpoint) -> Result<PathBuf> {
        let name = checkpoint_name(ckpt.step);
        let pid = std::process::id();
        let tmp = self.root.join(format!("{TMP_PREFIX}{name}-{pid}"));
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        if let Err(e) = ckpt.write_to(&tmp) {
            let _ = fs::remove_dir_all(&tmp);
            return Err(e);
        }
        let dest = self.root.join(&name);
        if dest.exists() {
            // Re-saving a step (e.g. after a resume): move the old one aside first.
            let old = self.root.join(format!("{OLD_PREFIX}{name}-{pid}"));
            fs::rename(&dest, &old).map_err(io(&dest))?;
            fs::rename(&tmp, &dest).map_err(io(&tmp))?;
            fs::remove_dir_all(&old).map_err(io(&old))?;
        } else {
            fs::rename(&tmp, &dest).map_err(io(&tmp))?;
        }
        sync_dir(&self.root)?;
        let ptr_tmp = self.root.join(format!("{TMP_PREFIX}{LATEST}-{pid}"));
        write_synced(&ptr_tmp, name.as_bytes())?;
        let ptr = self.root.join(LATEST);
        fs::rename(&ptr_tmp, &ptr).map_err(io(&ptr))?;
        sync_dir(&self.root)?;
        self.prune(&dest)?;
        Ok(dest)
    }

    fn prune(&self, keep: &Path) -> Result<()> {
        if self.keep_last == 0 {
            return Ok(());
        }
        let all = self.list()?;
        let excess = all.len().saturating_sub(self.keep_last);
        for (step, p) in all.into_iter().take(excess) {
            if p != keep {
                // Rename first (atomic), then delete: a write killed while deleting leaves a
                // `.tmp-` leftover that `open` removes, never a half-deleted `step-*` folder that
                // still looks complete.
                let doomed = self.root.join(format!("{PRUNE_PREFIX}{}-{}", checkpoint_name(step), std::process::id()));
                fs::rename(&p, &doomed).map_err(io(&p))?;
                fs::remove_dir_all(&doomed).map_err(io(&doomed))?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_round_trips_and_rejects_bad_input() {
        let b = vec![0u8, 15, 16, 255];
        assert_eq!(hex(&b), "000f10ff");
        assert_eq!(unhex("000f10ff"), Some(b));
        assert_eq!(unhex("abc"), None);
        assert_eq!(unhex("zz"), None);
        assert_eq!(unhex(""), Some(vec![]));
    }

    #[test]
    fn step_folder_names_parse_only_in_the_exact_form() {
        assert_eq!(checkpoint_name(42), "step-0000000042");
        assert_eq!(parse_step("step-0000000042"), Some(42));
        assert_eq!(parse_step("step-42"), None);
        assert_eq!(parse_step(".tmp-step-0000000042-1"), None);
        assert_eq!(parse_step("step-00000000x2"), None);
    }

    #[test]
    fn finiteness_check_sees_nan_and_inf_and_ignores_integers() {
        let d = Device::Cpu;
        assert!(tensor_is_finite(&Tensor::new(&[1f32, 2.0], &d).unwrap()).unwrap());
        assert!(!tensor_is_finite(&Tensor::new(&[1f32, f32::NAN], &d).unwrap()).unwrap());
        assert!(!tensor_is_finite(&Tensor::new(&[f32::NEG_INFINITY, 0.0], &d).unwrap()).unwrap());
        assert!(!tensor_is_finite(&Tensor::new(&[f32::INFINITY, f32::NEG_INFINITY], &d).unwrap()).unwrap());
        assert!(tensor_is_finite(&Tensor::new(&[u32::MAX], &d).unwrap()).unwrap());
        assert!(tensor_is_finite(&Tensor::new(&[f32::MAX, f32::MAX], &d).unwrap()).unwrap());
    }
}
