//! The top-level run config of `bevcon train / predict / eval`: one YAML file with the
//! sections `model`, `data`, `train`, `bevcon` and `eval` (see `docs/usage.md`).
//!
//! Every struct rejects unknown keys (`deny_unknown_fields`), so a misspelt key is an error
//! that names the key path (serde_norway's error carries it, e.g. `train.optimizer: unknown
//! field `lrr``) and the file. `--set a.b.c=VALUE` overrides are applied to the YAML tree
//! before it is parsed (the value is YAML: `1e-3`, `true`, `[1, 2]`, `{a: 1}`), so they are
//! validated the same way; an override whose path is not a key is an error naming the override.

use anyhow::{anyhow, bail, Context, Result};
use bevcon_core::bevcon::BevconConfig;
use bevcon_data::pipeline::{LoaderConfig, PipelineConfig};
use bevcon_train::{AdamWConfig, CheckpointConfig, GradClipConfig, LossScaleConfig, Precision, ScheduleConfig, TrainConfig, ValidationConfig};
use serde::{Deserialize, Serialize};
use serde_norway::{Mapping, Value};
use std::path::{Path, PathBuf};

/// The whole run config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// The detector: its family and the family's own section.
    pub model: ModelConfig,
    /// The dataset, the splits and the input pipeline.
    pub data: DataConfig,
    /// The training engine's settings.
    #[serde(default)]
    pub train: TrainSection,
    /// BEVCon (off by default: the baseline detector).
    #[serde(default)]
    pub bevcon: BevconConfig,
    /// Evaluation.
    #[serde(default)]
    pub eval: EvalSection,
}

/// `model:`: `family` names the detector family; the family's section (e.g. `bevformer:`)
/// holds its config. Sections are kept as YAML here and handed to the family's registry entry
/// ([`crate::run::family::FAMILIES`]), which parses and validates its own and fills in its
/// defaults ([`ModelConfig::resolve`]); a section of another family is an error naming it, and
/// a family not built into this binary names the Cargo feature to enable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// The family (`bevformer`, ...).
    pub family: String,
    /// Every other key of `model:`: the family's section under its name.
    #[serde(flatten)]
    pub sections: std::collections::BTreeMap<String, Value>,
}

impl ModelConfig {
    /// The section of `model.family`, when present.
    pub fn section(&self) -> Option<&Value> {
        self.sections.get(&self.family)
    }

    /// Checks the family (known and built), that the only section is the family's own, and
    /// replaces that section by its checked form with every default filled in.
    pub fn resolve(&mut self) -> Result<()> {
        let info = crate::run::family::family_info(&self.family)?;
        if let Some(other) = self.sections.keys().find(|k| **k != self.family) {
            let known: Vec<&str> = crate::run::family::FAMILIES.iter().map(|f| f.name).collect();
            if known.contains(&other.as_str()) {
                bail!("model.{other}: a section for the family `{other}`, but model.family is `{}` (remove it or set model.family)", self.family);
            }
            bail!("model.{other}: unknown key (model has `family` and the family's section; known families: {})", known.join(", "));
        }
        let section = self.sections.get(&self.family).ok_or_else(|| anyhow!("model.family is `{}` but the config has no `model.{}` section", self.family, self.family))?;
        let hooks = info.hooks.ok_or_else(|| anyhow!("model.family `{}`: not built into this binary", self.family))?;
        let checked = (hooks.check)(section).with_context(|| format!("model.{}", self.family))?;
        self.sections.insert(self.family.clone(), checked);
        Ok(())
    }

    /// What the family's section needs from the data pipeline (e.g. lidar depth for depth
    /// supervision); nothing when the family is not built or the section is missing.
    pub fn needs(&self) -> crate::run::family::FamilyNeeds {
        let hooks = crate::run::family::family_info(&self.family).ok().and_then(|f| f.hooks);
        match (hooks, self.section()) {
            (Some(h), Some(sec)) => (h.needs)(sec),
            _ => crate::run::family::FamilyNeeds::default(),
        }
    }
}

/// `data:`: where the dataset is, which splits, and the loader.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// The dataset root (holding `VERSION/`). A relative path is relative to the current
    /// directory.
    pub dataroot: PathBuf,
    /// The version folder name, e.g. `v1.0-trainval`, `v1.0-synth`.
    pub version: String,
    /// The training split (a predefined name or a `splits.json` entry).
    pub train_split: String,
    /// The validation split (periodic validation, the final evaluation, `predict` default).
    pub val_split: String,
    /// The network input is zero-padded at the bottom and right to a multiple of this
    /// (mmdet3d's `PadMultiViewImage(size_divisor=32)`); the projection matrices are unchanged.
    /// `1` = no padding. Default 32.
    #[serde(default = "default_pad")]
    pub pad_divisor: usize,
    /// The training pipeline (augmentation; `pair` is set from `bevcon`: two views when BEVCon
    /// is active). Inference uses its test mode (`PipelineConfig::test_mode`).
    #[serde(default)]
    pub pipeline: PipelineConfig,
    /// The training loader (batch size, shuffle, seed, threads, prefetch).
    #[serde(default)]
    pub loader: LoaderConfig,
    /// Which previous frames a temporal family gets in training: `reference` (BEVFormer's
    /// queue: `queue_length - 1` of the last `queue_length` samples, drawn per sample from the
    /// seeded stream of (seed, epoch, sample)) or `latest` (the immediately preceding samples).
    /// Inference always uses the latest. Default `reference`.
    #[serde(default)]
    pub temporal_sampling: TemporalSampling,
    /// Batch size of inference (validation, predict). Default 1.
    #[serde(default = "one")]
    pub test_batch_size: usize,
    /// When set and `dataroot/version` does not exist, the dataset is synthesised first with
    /// these parameters (bevcon-synth).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub synth: Option<SynthSection>,
}

/// `data.temporal_sampling`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TemporalSampling {
    /// `queue_length - 1` of the last `queue_length` previous samples, at random (seeded).
    #[default]
    Reference,
    /// The `queue_length - 1` immediately preceding samples.
    Latest,
}

/// `data.synth:`: the parameters of `bevcon data synth` (the version is `data.version`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthSection {
    /// Number of scenes. Default 10.
    #[serde(default = "d10")]
    pub scenes: usize,
    /// Key frames per scene (2 Hz). Default 40.
    #[serde(default = "d40")]
    pub samples_per_scene: usize,
    /// Camera image width. Default 400.
    #[serde(default = "d400")]
    pub width: u32,
    /// Camera image height. Default 225.
    #[serde(default = "d225")]
    pub height: u32,
    /// Seed (same seed and options, same bytes). Default 0.
    #[serde(default)]
    pub seed: u64,
    /// Fraction of scenes held out as `synth_val`. Default 0.2.
    #[serde(default = "p02")]
    pub val_fraction: f64,
    /// JPEG quality. Default 90.
    #[serde(default = "d90")]
    pub jpeg_quality: u8,
}

/// `train:`: the engine's [`TrainConfig`] plus the run's own settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSection {
    /// Epochs (the schedule's length). Default 24.
    pub epochs: u64,
    /// Stop after this many optimizer steps (the schedule stays that of `epochs`); `null` =
    /// train all epochs. Default null.
    pub max_steps: Option<u64>,
    /// Log (JSONL and progress bar) every this many steps. Default 1.
    pub log_every: u64,
    /// Loader batches per optimizer step, each its own forward + backward (BatchNorm statistics
    /// per micro-batch, running statistics from the first), the step's gradient their mean: a
    /// step sees `micro_batches x data.loader.batch_size` samples, and an epoch is
    /// `floor(batches / micro_batches)` steps. Default 1.
    pub micro_batches: usize,
    /// Threads running a step's micro-batches at once (each in a rayon pool of `cores /
    /// workers` threads): the speed, not the result (the run equals one worker's at
    /// `RAYON_NUM_THREADS = cores / workers`, bit for bit). Capped at `micro_batches`. Default 1.
    pub workers: usize,
    /// AdamW and its parameter groups (BEVFormer: `groups.backbone_prefixes: [img_backbone.]`).
    pub optimizer: AdamWConfig,
    /// Learning-rate schedule (cosine with linear warm-up by default).
    pub schedule: ScheduleConfig,
    /// Global L2 gradient clipping; `null` disables. Default `{max_norm: 35}`.
    pub grad_clip: Option<GradClipConfig>,
    /// Checkpoint policy.
    pub checkpoint: CheckpointConfig,
    /// Validation policy (predict on `data.val_split` + evaluation, NDS/mAP logged).
    pub validation: ValidationConfig,
    /// Evaluate on the validation split when training ends. Default true.
    pub final_eval: bool,
    /// When set, overrides `data.loader.seed` (shuffle and augmentation streams). It also keys
    /// model initialisation (each variable from the ChaCha8 stream of (seed, its name)) and the
    /// dropout masks ((seed, step, call)); unset, `data.loader.seed` does. Default null.
    pub seed: Option<u64>,
    /// `cpu` or `cuda:N` (needs the `cuda` feature). Default `cpu`.
    pub device: String,
    /// `f32`, `bf16` or `f16`: the forward and backward's precision, with f32 master weights
    /// and (f16) dynamic loss scaling (`bevcon_train::precision`). Only `f32` on the CPU.
    /// Default `f32`.
    pub precision: Precision,
    /// f16's dynamic loss scale (init 65536, x2 every 2000 finite steps, x0.5 and the step
    /// skipped on overflow). Default those.
    pub loss_scale: LossScaleConfig,
    /// Start from these weights (a `model.safetensors`, a checkpoint folder or a `*.safetensors`
    /// of model variables; names must match exactly) instead of the random initialisation.
    pub init_weights: Option<PathBuf>,
    /// Write the initial weights to `OUT/initial_weights.safetensors` (to repeat a run exactly
    /// with `init_weights`). Default false.
    pub save_initial_weights: bool,
    /// Pretrained weights for parts of the model (e.g. an ImageNet ResNet for `img_backbone.`),
    /// applied after `init_weights`, in order. Default none.
    pub pretrained: Vec<PretrainedInit>,
}

/// `train.pretrained[]`: a weight file (`.safetensors` / PyTorch `.pth`, e.g. torchvision's
/// `resnet50-*.pth`) loaded into the model variables under `model_prefix`. Strict: every such
/// variable must be in the file (BatchNorm `num_batches_tracked` excepted) with its shape, and
/// every file tensor must be used unless it starts with one of `ignore`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainedInit {
    /// The weight file.
    pub path: PathBuf,
    /// Model variables `model_prefix + key` take the file's `file_prefix + key`. Default
    /// `img_backbone.`.
    #[serde(default = "default_model_prefix")]
    pub model_prefix: String,
    /// Only file tensors under this prefix are read (it is stripped). Default `""`.
    #[serde(default)]
    pub file_prefix: String,
    /// File tensors (after `file_prefix`) to leave unused, by prefix. Default `["fc."]`
    /// (torchvision's classifier).
    #[serde(default = "default_ignore")]
    pub ignore: Vec<String>,
}

fn default_model_prefix() -> String {
    "img_backbone.".into()
}
fn default_ignore() -> Vec<String> {
    vec!["fc.".into()]
}

impl Default for TrainSection {
    fn default() -> Self {
        let t = TrainConfig::default();
        TrainSection {
            epochs: t.epochs,
            max_steps: None,
            log_every: t.log_every,
            micro_batches: t.micro_batches,
            workers: t.workers,
            optimizer: t.optimizer,
            schedule: t.schedule,
            grad_clip: t.grad_clip,
            checkpoint: t.checkpoint,
            validation: t.validation,
            final_eval: true,
            seed: None,
            device: "cpu".into(),
            precision: t.precision,
            loss_scale: t.loss_scale,
            init_weights: None,
            save_initial_weights: false,
            pretrained: Vec::new(),
        }
    }
}

impl TrainSection {
    /// The engine's config.
    pub fn engine(&self) -> TrainConfig {
        TrainConfig {
            epochs: self.epochs,
            optimizer: self.optimizer.clone(),
            schedule: self.schedule.clone(),
            grad_clip: self.grad_clip.clone(),
            checkpoint: self.checkpoint.clone(),
            log_every: self.log_every,
            validation: self.validation.clone(),
            micro_batches: self.micro_batches,
            workers: self.workers,
            precision: self.precision,
            loss_scale: self.loss_scale.clone(),
        }
    }
}

/// `eval.temporal`: how temporal families run at inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TemporalInference {
    /// The reference's video test mode: samples in split order, each frame's final BEV carried
    /// to the next sample of its scene (families without it use `queue`).
    #[default]
    Video,
    /// Each sample with its `queue_length - 1` latest previous frames, recomputed.
    Queue,
}

/// `eval:`: what the final evaluation, validation and `eval --checkpoint` use.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSection {
    /// The evaluated split; default `data.val_split`.
    pub split: Option<String>,
    /// `detection_cvpr_2019` (built in) or the path of a devkit-format config JSON.
    pub config: String,
    /// Draw the evaluation's PNG plots. Default true.
    pub plots: bool,
    /// Inference of temporal families: `video` (default) or `queue`.
    pub temporal: TemporalInference,
}

impl Default for EvalSection {
    fn default() -> Self {
        EvalSection { split: None, config: "detection_cvpr_2019".into(), plots: true, temporal: TemporalInference::Video }
    }
}

fn default_pad() -> usize {
    32
}
fn one() -> usize {
    1
}
fn d10() -> usize {
    10
}
fn d40() -> usize {
    40
}
fn d400() -> u32 {
    400
}
fn d225() -> u32 {
    225
}
fn d90() -> u8 {
    90
}
fn p02() -> f64 {
    0.2
}

/// One `--set key.path=value` override.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    /// The key path, e.g. `["train", "optimizer", "lr"]`.
    pub path: Vec<String>,
    /// The YAML value.
    pub value: Value,
    /// The override as written (`key.path=value`).
    pub text: String,
    /// Where it comes from, as errors name it: `--set`, or `set` (a variant of `bevcon ablate`).
    pub origin: String,
}

/// The key path of an override; errors name `origin` and `text`.
fn key_path(key: &str, origin: &str, text: &str) -> Result<Vec<String>> {
    let path: Vec<String> = key.trim().split('.').map(|s| s.to_string()).collect();
    if path.iter().any(|p| p.is_empty()) {
        bail!("{origin} {text}: the key path `{key}` has an empty component");
    }
    Ok(path)
}

impl Override {
    /// Parses `a.b.c=VALUE` (VALUE is YAML).
    pub fn parse(text: &str) -> Result<Override> {
        let (key, val) = text.split_once('=').ok_or_else(|| anyhow!("--set {text}: expected KEY.PATH=VALUE"))?;
        let path = key_path(key, "--set", text)?;
        let value: Value = if val.trim().is_empty() {
            Value::Null
        } else {
            serde_norway::from_str(val).with_context(|| format!("--set {text}: the value `{val}` is not YAML"))?
        };
        Ok(Override { path, value, text: text.to_string(), origin: "--set".into() })
    }

    /// An override of `key` (a dotted path) by an already parsed YAML value; `origin` is what
    /// errors call it.
    pub fn from_value(key: &str, value: Value, origin: &str) -> Result<Override> {
        // The value as flow YAML (JSON is flow YAML), plain strings unquoted.
        let shown = match &value {
            Value::String(s) => s.clone(),
            v => serde_json::to_string(v).unwrap_or_else(|_| "?".into()),
        };
        let text = format!("{key}={shown}");
        let path = key_path(key, origin, &text)?;
        Ok(Override { path, value, text, origin: origin.to_string() })
    }

    /// The dotted key path.
    pub fn key(&self) -> String {
        self.path.join(".")
    }

    /// Sets the value in a YAML tree, creating the intermediate mappings that are missing.
    pub fn apply(&self, root: &mut Value) -> Result<()> {
        let mut node = root;
        for (i, key) in self.path.iter().enumerate() {
            let here = self.path[..i].join(".");
            let map = match node {
                Value::Mapping(m) => m,
                Value::Null => {
                    *node = Value::Mapping(Mapping::new());
                    match node {
                        Value::Mapping(m) => m,
                        _ => bail!("{} {}: internal error", self.origin, self.text),
                    }
                }
                _ => bail!("{} {}: `{}` is not a section (it holds a value), so `{}` cannot be set", self.origin, self.text, here, self.path.join(".")),
            };
            let k = Value::String(key.clone());
            if i + 1 == self.path.len() {
                map.insert(k, self.value.clone());
                return Ok(());
            }
            if !map.contains_key(&k) {
                map.insert(k.clone(), Value::Null);
            }
            node = map.get_mut(&k).ok_or_else(|| anyhow!("{} {}: internal error", self.origin, self.text))?;
        }
        Ok(())
    }
}

/// A loaded config: the typed value and where it came from.
#[derive(Debug, Clone)]
pub struct LoadedConfig {
    /// The config, every default filled in.
    pub config: RunConfig,
    /// The file it was read from.
    pub path: PathBuf,
}

/// Parses a YAML tree. Through text, so the error names the key path; the line and column
/// (of the re-serialised tree, not of the file) are cut from the message.
fn parse_tree(tree: &Value) -> std::result::Result<RunConfig, String> {
    let text = serde_norway::to_string(tree).map_err(|e| e.to_string())?;
    let mut config: RunConfig = serde_norway::from_str(&text).map_err(|e| {
        let m = e.to_string();
        match m.rfind(" at line ") {
            Some(i) => m[..i].to_string(),
            None => m,
        }
    })?;
    config.model.resolve().map_err(|e| format!("{e:#}"))?;
    Ok(config)
}

impl RunConfig {
    /// Reads `path`, applies the overrides (`--set` strings) and validates the result. Errors
    /// name the file and the key path (and the override, when one is at fault).
    pub fn load(path: &Path, overrides: &[String]) -> Result<LoadedConfig> {
        let parsed: Vec<Override> = overrides.iter().map(|o| Override::parse(o)).collect::<Result<_>>()?;
        Self::load_with(path, &parsed)
    }

    /// [`RunConfig::load`] with parsed overrides, applied in order (an error names the
    /// override's origin and text).
    pub fn load_with(path: &Path, overrides: &[Override]) -> Result<LoadedConfig> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
        let mut tree: Value = serde_norway::from_str(&text).with_context(|| format!("config {}: not valid YAML", path.display()))?;
        // The file alone first: its own errors carry its line numbers.
        if overrides.is_empty() {
            let mut config: RunConfig = serde_norway::from_str(&text).map_err(|e| anyhow!("config {}: {e}", path.display()))?;
            config.model.resolve().with_context(|| format!("config {}", path.display()))?;
            config.validate().with_context(|| format!("config {}", path.display()))?;
            return Ok(LoadedConfig { config, path: path.to_path_buf() });
        }
        let base = tree.clone();
        for o in overrides {
            o.apply(&mut tree)?;
        }
        let config = match parse_tree(&tree) {
            Ok(c) => c,
            Err(e) => {
                // Attribute the error to the override that causes it on its own, when the file
                // alone is fine (overrides that only work together, e.g. two keys a family checks
                // against each other, are accepted above).
                if parse_tree(&base).is_ok() {
                    for o in overrides {
                        let mut alone = base.clone();
                        o.apply(&mut alone)?;
                        if let Err(e) = parse_tree(&alone) {
                            bail!("config {}: {} {}: {e}", path.display(), o.origin, o.text);
                        }
                    }
                }
                bail!("config {} (with overrides): {e}", path.display())
            }
        };
        config.validate().with_context(|| format!("config {} (with overrides)", path.display()))?;
        Ok(LoadedConfig { config, path: path.to_path_buf() })
    }

    /// Checks what serde cannot: sizes, the engine's and BEVCon's own validation, the splits.
    pub fn validate(&self) -> Result<()> {
        crate::run::family::family_info(&self.model.family)?;
        if self.model.section().is_none() {
            bail!("model.family is `{}` but the config has no `model.{}` section", self.model.family, self.model.family);
        }
        if self.data.pad_divisor == 0 {
            bail!("data.pad_divisor must be >= 1");
        }
        if self.data.test_batch_size == 0 {
            bail!("data.test_batch_size must be >= 1");
        }
        self.data.pipeline.validate().context("data.pipeline")?;
        self.data.loader.validate().context("data.loader")?;
        self.train.engine().validate().map_err(|e| anyhow!("train: {e}"))?;
        if self.train.max_steps == Some(0) {
            bail!("train.max_steps must be > 0 (or null)");
        }
        self.bevcon.validate().map_err(|e| anyhow!("bevcon: {e}"))?;
        if self.data.train_split.is_empty() || self.data.val_split.is_empty() {
            bail!("data.train_split and data.val_split must be non-empty");
        }
        Ok(())
    }

    /// The resolved config as YAML (every default written out).
    pub fn to_yaml(&self) -> Result<String> {
        serde_norway::to_string(self).context("serialising the resolved config")
    }

    /// The split evaluated by the final evaluation / `eval --checkpoint` default.
    pub fn eval_split(&self) -> &str {
        self.eval.split.as_deref().unwrap_or(&self.data.val_split)
    }

    /// The training pipeline: `pair` follows BEVCon; `lidar_depth` is on when the data section
    /// or the model (depth supervision) asks for it.
    pub fn train_pipeline(&self) -> PipelineConfig {
        let lidar_depth = self.data.pipeline.lidar_depth || self.model.needs().lidar_depth;
        PipelineConfig { pair: self.bevcon.active(), lidar_depth, ..self.data.pipeline.clone() }
    }

    /// The seed of model initialisation and dropout: `train.seed`, else `data.loader.seed`
    /// (the training loader's seed).
    pub fn model_seed(&self) -> u64 {
        self.train.seed.unwrap_or(self.data.loader.seed)
    }

    /// The training loader: `train.seed` overrides the loader seed.
    pub fn train_loader(&self) -> LoaderConfig {
        let mut l = self.data.loader.clone();
        if let Some(s) = self.train.seed {
            l.seed = s;
        }
        l
    }

    /// The inference loader: no shuffle, `test_batch_size`.
    pub fn test_loader(&self) -> LoaderConfig {
        LoaderConfig { batch_size: self.data.test_batch_size, shuffle: false, drop_last: false, ..self.data.loader.clone() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_run_config_loads_and_validates() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut files = vec![root.join("synth/bevformer_tiny.yaml"), root.join("synth/bevdet_tiny.yaml"), root.join("bevdet_r50.yaml"), root.join("bevdet4d_r50.yaml")];
        for e in std::fs::read_dir(root.join("test")).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "yaml") {
                files.push(p);
            }
        }
        for f in &files {
            let loaded = RunConfig::load(f, &[]).unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
            let family = &loaded.config.model.family;
            assert!(crate::run::family::family_info(family).is_ok(), "{}: family {family}", f.display());
            assert!(loaded.config.model.section().is_some(), "{}: its family's section", f.display());
        }
        let main = RunConfig::load(&files[0], &[]).unwrap().config;
        // issue 22: BEVCon lowered the main job's held-out mAP at three paired seeds; the main
        // job trains without it (its settings stay in the file for `--set bevcon.enabled=true`)
        assert!(!main.bevcon.enabled, "the main job trains without BEVCon, by measurement");
        assert_eq!((main.bevcon.lambda_in, main.bevcon.lambda_pers), (1.0, 1.0));
        // data parallel over the two cores: two micro-batches of one sample a step, one per
        // worker, five epochs of 192 steps
        assert_eq!((main.train.micro_batches, main.train.workers, main.data.loader.batch_size, main.train.epochs), (2, 2, 1, 5));
    }

    /// Asserts that the synthetic job `configs/synth/<job>.yaml` (loaded with `base` overrides)
    /// is of `family`, trains without BEVCon as shipped, keeps the paper's loss weights for
    /// `--set bevcon.enabled=true`, and that the override turns it on.
    #[cfg(any(feature = "bevdet", feature = "sparse4d"))]
    fn assert_trains_without_bevcon_by_measurement(job: &str, family: &str, base: &[&str]) {
        let f = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../configs/synth/{job}.yaml"));
        let load = |extra: &[&str]| {
            let sets: Vec<String> = base.iter().chain(extra).map(|s| s.to_string()).collect();
            RunConfig::load(&f, &sets).unwrap().config
        };
        let cfg = load(&[]);
        assert_eq!(cfg.model.family, family);
        assert!(!cfg.bevcon.enabled, "the {family} synthetic job trains without BEVCon, by measurement");
        assert_eq!((cfg.bevcon.lambda_in, cfg.bevcon.lambda_pers), (1.0, 1.0));
        assert!(load(&["bevcon.enabled=true"]).bevcon.enabled);
    }

    #[cfg(feature = "sparse4d")]
    #[test]
    fn the_sparse4d_synthetic_job_trains_without_bevcon_by_measurement_issue_22() {
        // three paired seeds (eighteenth session): BEVCon left held-out mAP unchanged and lowered
        // NDS at every seed on both held-out sets. The k-means anchors file is the user's to
        // write (`bevcon data anchors`); the grid fallback loads the same config.
        assert_trains_without_bevcon_by_measurement("sparse4d_tiny", "sparse4d", &["model.sparse4d.anchors=null"]);
    }

    #[cfg(feature = "bevdet")]
    #[test]
    fn the_bevdet_synthetic_job_trains_without_bevcon_by_measurement_issue_22() {
        // three paired seeds (nineteenth session): BEVCon left held-out mAP unchanged at the noise
        // floor and lowered NDS at every seed on both held-out sets.
        assert_trains_without_bevcon_by_measurement("bevdet_tiny", "bevdet", &[]);
    }

    #[cfg(feature = "bevformer")]
    #[test]
    fn the_family_section_is_checked_with_the_run_config_and_other_sections_are_refused_issue_21() {
        let main = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/synth/bevformer_tiny.yaml");
        // another (known) family's section, an unknown key, a bad value the family itself checks
        let set = |s: &str| RunConfig::load(&main, &[s.to_string()]).map(|_| ()).unwrap_err();
        let e = format!("{:#}", set("model.bevdet={a: 1}"));
        assert!(e.contains("model.bevdet"), "{e}");
        let e = format!("{:#}", set("model.famliy=bevformer"));
        assert!(e.contains("model.famliy") && e.contains("known families"), "{e}");
        // BevFormerConfig::validate: embed_dims must be even (serde alone accepts 63)
        let e = format!("{:#}", set("model.bevformer.embed_dims=63"));
        assert!(e.contains("model.bevformer") && e.contains("embed_dims"), "{e}");
        let e = format!("{:#}", set("model.bevformer.bev_hh=3"));
        assert!(e.contains("model.bevformer") && e.contains("bev_hh"), "{e}");
        // the checked section has every default filled in (a key the file does not set)
        let c = RunConfig::load(&main, &[]).unwrap().config;
        let sec = c.model.section().unwrap();
        assert!(sec.get("decoder").is_some() && sec.get("num_query").is_some(), "{sec:?}");
    }

    /// Two overrides that are only valid together (a family checks the keys against each
    /// other) are accepted; either alone is refused naming itself.
    #[cfg(feature = "bevdet")]
    #[test]
    fn overrides_valid_only_together_are_accepted_and_one_alone_is_named() {
        let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/test/bevdet_e2e.yaml");
        let both = ["model.bevdet.num_adj=1".to_string(), "model.bevdet.img_bev_encoder_backbone.in_channels=16".to_string()];
        let c = RunConfig::load(&cfg, &both).unwrap().config;
        assert_eq!(c.model.section().unwrap().get("num_adj").and_then(|v| v.as_u64()), Some(1));
        let e = format!("{:#}", RunConfig::load(&cfg, &both[..1]).map(|_| ()).unwrap_err());
        assert!(e.contains("--set model.bevdet.num_adj=1") && e.contains("img_bev_encoder_backbone.in_channels"), "{e}");
    }

    #[test]
    fn override_creates_missing_sections_and_replaces_values() {
        let mut v: Value = serde_norway::from_str("a: {b: 1}\n").unwrap();
        Override::parse("a.b=2").unwrap().apply(&mut v).unwrap();
        Override::parse("a.c.d=[1, 2]").unwrap().apply(&mut v).unwrap();
        let s = serde_norway::to_string(&v).unwrap();
        assert!(s.contains("b: 2"), "{s}");
        assert!(s.contains("d:\n    - 1"), "{s}");
    }

    #[test]
    fn override_into_a_value_is_an_error_naming_it() {
        let mut v: Value = serde_norway::from_str("a: {b: 1}\n").unwrap();
        let e = Override::parse("a.b.c=2").unwrap().apply(&mut v).unwrap_err().to_string();
        assert!(e.contains("a.b.c") && e.contains("`a.b`"), "{e}");
        assert!(Override::parse("a.b").is_err());
        assert!(Override::parse("a..b=1").is_err());
    }
}
