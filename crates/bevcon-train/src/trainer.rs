//! The generic training loop.
//!
//! The engine owns optimisation, schedules, clipping, checkpoints and logging; the model is
//! behind [`TrainTask`] (loss terms for a batch, plus optional hooks) and the data behind
//! [`DataSource`] (batches addressable by `(epoch, step_in_epoch)`).
//!
//! One step: `lr = schedule.lr(step)`; the batch; `task.losses` -> named terms; every term and
//! the weighted total checked finite (else [`TrainError::NonFiniteLoss`], before anything
//! changes); `backward`; global-norm clip (or just the norm) over the optimised variables,
//! checked finite; `AdamW::step`; `task.after_step` (the EMA update); log; validation and
//! checkpoint when due.
//!
//! Data parallelism over processes or threads ([`crate::distributed`]): a trainer built with
//! [`Trainer::new_distributed`] and a [`GradReducer`] of `W` ranks takes its shard of each
//! step's `W * micro_batches` batches, and the step's gradient and logged values are reduced
//! over the ranks between the micro-batches and clipping; [`Trainer::new`] is one rank.

use crate::checkpoint::{load_into_vars, vars_to_map, Checkpoint, CheckpointConfig, CheckpointManager, TensorMap};
use crate::clip::{clip_grad_norm, grad_norm, GradClipConfig};
use crate::distributed::{all_gather_f64, decode_names, encode_names, GradReducer, SingleRank};
use crate::error::{BoxError, Result, TrainError};
use crate::log::{JsonlLogger, TrainRecord, ValRecord};
use crate::optim::{AdamW, AdamWConfig};
use crate::precision::{DynamicLossScale, LossScaleConfig, MasterWeights, Precision, ScaleDecision, LOSS_SCALE_STATE_KEY};
use crate::progress::{Progress, RunInfo};
use crate::schedule::{LrSchedule, ScheduleConfig};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// When validation runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValidationConfig {
    /// Validate every this many optimizer steps; `0` disables. Default `0`.
    pub every_n_steps: u64,
    /// Validate at the end of every epoch. Default `true`.
    pub every_epoch: bool,
}

impl Default for ValidationConfig {
    fn default() -> Self {
        Self { every_n_steps: 0, every_epoch: true }
    }
}

/// The whole training config (the trainer is what it builds, together with the model, data and
/// paths).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Number of epochs. Default `24`.
    pub epochs: u64,
    /// AdamW and its parameter groups.
    pub optimizer: AdamWConfig,
    /// Learning-rate schedule.
    pub schedule: ScheduleConfig,
    /// Gradient clipping; `null` disables (the norm is still computed and logged). Default
    /// `{max_norm: 35}`.
    pub grad_clip: Option<GradClipConfig>,
    /// Checkpoint policy.
    pub checkpoint: CheckpointConfig,
    /// Log (JSONL and progress) every this many steps. Default `1`.
    pub log_every: u64,
    /// Validation policy.
    pub validation: ValidationConfig,
    /// Data batches per optimizer step (gradient accumulation / data parallelism): each is a
    /// forward + backward of its own (BatchNorm statistics per micro-batch, as DDP without
    /// SyncBN), the step's gradient is their mean and its logged terms their means. An epoch is
    /// `floor(batches / micro_batches)` steps. Default `1`.
    pub micro_batches: usize,
    /// Threads that run a step's micro-batches at once, each in its own rayon pool of
    /// `max(1, cores / workers)` threads (`cores` = the global pool's size); `1` runs them one
    /// after another. Gradients are summed in micro-batch order, so W workers give exactly the
    /// run of one worker at the pools' thread count (reductions split work by thread count, so
    /// another count changes the last bits). Capped at `micro_batches`. Default `1`.
    pub workers: usize,
    /// Compute precision: `f32`, `bf16` or `f16` (see [`crate::precision`]): with a half
    /// precision, the model's variables in that dtype get f32 master copies that the optimizer
    /// steps and checkpoints store. Default `f32` (exactly the engine without it).
    pub precision: Precision,
    /// Dynamic loss scaling, used when `precision` is `f16`. Default [`LossScaleConfig`]'s.
    pub loss_scale: LossScaleConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 24,
            optimizer: AdamWConfig::default(),
            schedule: ScheduleConfig::default(),
            grad_clip: Some(GradClipConfig::default()),
            checkpoint: CheckpointConfig::default(),
            log_every: 1,
            validation: ValidationConfig::default(),
            micro_batches: 1,
            workers: 1,
            precision: Precision::F32,
            loss_scale: LossScaleConfig::default(),
        }
    }
}

impl TrainConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        if self.epochs == 0 {
            return Err(TrainError::config("epochs", "must be > 0"));
        }
        if self.log_every == 0 {
            return Err(TrainError::config("log_every", "must be > 0"));
        }
        if self.micro_batches == 0 {
            return Err(TrainError::config("micro_batches", "must be > 0"));
        }
        if self.workers == 0 {
            return Err(TrainError::config("workers", "must be > 0"));
        }
        self.optimizer.validate()?;
        if self.precision.loss_scaling() {
            self.loss_scale.validate()?;
        }
        if let Some(c) = &self.grad_clip {
            c.validate()?;
        }
        Ok(())
    }
}

/// Named scalar loss terms with weights; the total is `sum(weight * term)`. Log-only scalars
/// (e.g. BEVCon's raw `L_in`, pair counts) ride along: logged under `extra`, never summed.
#[derive(Clone, Debug, Default)]
pub struct LossTerms {
    terms: Vec<(String, f64, Tensor)>,
    logs: Vec<(String, f64)>,
}

impl LossTerms {
    /// No terms yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a term with weight 1.
    pub fn push(&mut self, name: impl Into<String>, loss: Tensor) -> &mut Self {
        self.terms.push((name.into(), 1.0, loss));
        self
    }

    /// Adds a weighted term (e.g. `lambda_in * L_in`); the log shows the unweighted value.
    pub fn push_weighted(&mut self, name: impl Into<String>, weight: f64, loss: Tensor) -> &mut Self {
        self.terms.push((name.into(), weight, loss));
        self
    }

    /// Builder form of [`LossTerms::push`].
    pub fn with(mut self, name: impl Into<String>, loss: Tensor) -> Self {
        self.push(name, loss);
        self
    }

    /// Builder form of [`LossTerms::push_weighted`].
    pub fn with_weighted(mut self, name: impl Into<String>, weight: f64, loss: Tensor) -> Self {
        self.push_weighted(name, weight, loss);
        self
    }

    /// Adds a log-only value (not summed, not checked for finiteness).
    pub fn push_log(&mut self, name: impl Into<String>, value: f64) -> &mut Self {
        self.logs.push((name.into(), value));
        self
    }

    /// Builder form of [`LossTerms::push_log`]; also takes a whole list (`BevconLosses::logs`).
    pub fn with_logs(mut self, logs: impl IntoIterator<Item = (String, f64)>) -> Self {
        self.logs.extend(logs);
        self
    }

    /// The log-only values.
    pub fn logs(&self) -> &[(String, f64)] {
        &self.logs
    }

    /// The terms: (name, weight, scalar tensor).
    pub fn terms(&self) -> &[(String, f64, Tensor)] {
        &self.terms
    }

    /// Number of terms.
    pub fn len(&self) -> usize {
        self.terms.len()
    }

    /// Whether there are no terms.
    pub fn is_empty(&self) -> bool {
        self.terms.is_empty()
    }

    /// `sum(weight * term)` (a graph that can be back-propagated).
    pub fn total(&self) -> Result<Tensor> {
        let mut it = self.terms.iter();
        let Some((_, w, t)) = it.next() else {
            return Err(TrainError::NoLossTerms { step: 0 });
        };
        let mut total = if *w == 1.0 { t.clone() } else { (t * *w)? };
        for (_, w, t) in it {
            total = if *w == 1.0 { (total + t)? } else { (total + (t * *w)?)? };
        }
        Ok(total)
    }
}

impl From<Vec<(String, Tensor)>> for LossTerms {
    fn from(v: Vec<(String, Tensor)>) -> Self {
        Self { terms: v.into_iter().map(|(n, t)| (n, 1.0, t)).collect(), logs: Vec::new() }
    }
}

/// Where a step is.
#[derive(Clone, Debug, PartialEq)]
pub struct StepContext {
    /// 0-based global index of this step (= optimizer steps completed before it).
    pub step: u64,
    /// 0-based epoch of the batch.
    pub epoch: u64,
    /// 0-based batch index in the epoch.
    pub step_in_epoch: u64,
    /// Base learning rate of this step (groups multiply it).
    pub lr: f64,
    /// Steps of the whole training (`epochs` x steps per epoch), e.g. for momentum ramps.
    pub total_steps: u64,
    /// 0-based index of the micro-batch within the step ([`TrainConfig::micro_batches`]); `0`
    /// when a step is one batch. With `W` ranks ([`Trainer::new_distributed`]) the index over
    /// all ranks: rank `r`'s `k`-th micro-batch is `k * W + r` (so only rank 0's first is `0`:
    /// the micro-batch that keeps BatchNorm running statistics).
    pub micro_batch: usize,
}

/// The model side of training: loss terms for a batch, and optional hooks. Everything but
/// [`TrainTask::losses`] has a default. `Sync`, because a step's micro-batches may run on
/// several threads at once ([`TrainConfig::workers`]).
pub trait TrainTask: Sync {
    /// The batch type.
    type Batch: Send;

    /// Forward pass: the named loss terms of `batch` (their weighted sum is back-propagated).
    /// Called once per micro-batch (`ctx.micro_batch`), possibly on several threads at once,
    /// so it takes `&self`; state that changes per step belongs in [`TrainTask::after_step`].
    fn losses(&self, batch: &Self::Batch, ctx: &StepContext) -> Result<LossTerms, BoxError>;

    /// Called after every optimizer step (the EMA twin update goes here).
    fn after_step(&mut self, _ctx: &StepContext) -> Result<(), BoxError> {
        Ok(())
    }

    /// Validation: named metrics, or `None` when the task does not validate. Here `ctx.step`
    /// is the number of steps completed.
    fn validate(&mut self, _ctx: &StepContext) -> Result<Option<Vec<(String, f64)>>, BoxError> {
        Ok(None)
    }

    /// Extra tensor sets to checkpoint (EMA twin, BatchNorm running statistics, ...).
    fn extra_state(&self) -> Result<BTreeMap<String, TensorMap>, BoxError> {
        Ok(BTreeMap::new())
    }

    /// Restores the sets [`TrainTask::extra_state`] returned. The default accepts only none.
    fn load_extra_state(&mut self, sets: &BTreeMap<String, TensorMap>) -> Result<(), BoxError> {
        match sets.keys().next() {
            None => Ok(()),
            Some(k) => Err(format!("the task does not restore extra state, but the checkpoint has set `{k}`").into()),
        }
    }

    /// Opaque RNG state (or any other small state) to checkpoint.
    fn rng_state(&self) -> Result<BTreeMap<String, Vec<u8>>, BoxError> {
        Ok(BTreeMap::new())
    }

    /// Restores what [`TrainTask::rng_state`] returned. The default accepts only none.
    fn load_rng_state(&mut self, state: &BTreeMap<String, Vec<u8>>) -> Result<(), BoxError> {
        match state.keys().next() {
            None => Ok(()),
            Some(k) => Err(format!("the task does not restore RNG state, but the checkpoint has `{k}`").into()),
        }
    }
}

/// A [`TrainTask`] made of a loss closure only.
pub struct FnTask<B, F> {
    f: F,
    _batch: std::marker::PhantomData<fn(&B)>,
}

impl<B, F> FnTask<B, F>
where
    F: Fn(&B, &StepContext) -> Result<LossTerms, BoxError> + Sync,
{
    /// Wraps `f(batch, ctx) -> LossTerms`.
    pub fn new(f: F) -> Self {
        Self { f, _batch: std::marker::PhantomData }
    }
}

impl<B: Send, F> TrainTask for FnTask<B, F>
where
    F: Fn(&B, &StepContext) -> Result<LossTerms, BoxError> + Sync,
{
    type Batch = B;
    fn losses(&self, batch: &B, ctx: &StepContext) -> Result<LossTerms, BoxError> {
        (self.f)(batch, ctx)
    }
}

/// Batches addressable by position, so that a resumed run sees the same batches.
pub trait DataSource {
    /// The batch type.
    type Batch;
    /// Batches per epoch.
    fn batches_per_epoch(&self) -> u64;
    /// Positions the source: the next [`DataSource::next_batch`] returns batch `step_in_epoch`
    /// of `epoch` (a batch index: the step's index times [`TrainConfig::micro_batches`]). Called
    /// at the start of every epoch and when a run (or resume) starts.
    fn seek(&mut self, epoch: u64, step_in_epoch: u64) -> Result<(), BoxError>;
    /// Positions the source for a strided walk (a rank's shard, [`crate::distributed`]): the
    /// next [`DataSource::next_batch`] calls return batches `first`, `first + stride`,
    /// `first + 2 * stride`, ... of `epoch`. Returns `false` when the source cannot (the
    /// default for `stride > 1`): the trainer then calls [`DataSource::seek`] before every
    /// batch. The default for `stride == 1` is [`DataSource::seek`]. Only a trainer of several
    /// ranks calls it.
    fn seek_strided(&mut self, epoch: u64, first: u64, stride: u64) -> Result<bool, BoxError> {
        if stride == 1 {
            self.seek(epoch, first)?;
            return Ok(true);
        }
        Ok(false)
    }
    /// The next batch.
    fn next_batch(&mut self) -> Result<Self::Batch, BoxError>;
    /// Number of samples in a batch (for samples/s). Default 1.
    fn batch_samples(&self, _batch: &Self::Batch) -> usize {
        1
    }
}

/// What a run did.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSummary {
    /// Optimizer steps completed in total (including before a resume).
    pub steps: u64,
    /// Steps run by this call.
    pub steps_this_run: u64,
    /// The last training record (or `None` if no step ran).
    pub last: Option<TrainRecord>,
    /// The last checkpoint written or resumed from.
    pub last_checkpoint: Option<PathBuf>,
    /// Wall time of this call, in seconds.
    pub time_s: f64,
}

/// The training loop over a model's named variables, a task and a data source.
pub struct Trainer<T: TrainTask, D: DataSource<Batch = T::Batch>> {
    config: TrainConfig,
    config_text: String,
    vars: Vec<(String, Var)>,
    optimizer: AdamW,
    schedule: LrSchedule,
    task: T,
    data: D,
    ckpt: Option<CheckpointManager>,
    log: Option<JsonlLogger>,
    step: u64,
    epoch: u64,
    step_in_epoch: u64,
    last_checkpoint: Option<PathBuf>,
    last_saved_step: Option<u64>,
    /// One rayon pool per worker thread (empty when a step's micro-batches run one by one).
    pools: Vec<rayon::ThreadPool>,
    /// f32 masters of the low-precision variables (`None` in f32); `vars` are then the masters.
    master: Option<MasterWeights>,
    /// The f16 loss scale.
    scaler: Option<DynamicLossScale>,
    /// The ranks' collectives ([`SingleRank`] for one process).
    reducer: Box<dyn GradReducer>,
    /// A rank other than 0: the checkpoint root it reads (rank 0 alone opens and writes it).
    ckpt_root: Option<PathBuf>,
    /// With several ranks: the floating variables the optimizer does not step (BatchNorm
    /// running statistics, frozen parameters), sorted by name, made rank 0's after every step.
    buffers: Vec<(String, Var)>,
}

/// Where the data source is: seek before the next batch, and whether a rank's strided walk is
/// the source's own.
struct Cursor {
    need_seek: bool,
    strided: bool,
}

/// Name of the world size in a checkpoint's `rng` map (the engine's own, written only by runs of
/// several ranks; tasks never see it).
pub const WORLD_SIZE_STATE_KEY: &str = "bevcon_train.world_size";

/// What a forward + backward gives: one micro-batch's, or a step's mean of them.
struct PassOut {
    /// Every term's value, `total` first.
    losses: Vec<(String, f64)>,
    extra: Vec<(String, f64)>,
    grads: GradStore,
}

impl<T: TrainTask, D: DataSource<Batch = T::Batch>> Trainer<T, D> {
    /// A trainer at step 0. `vars` are all the model's named variables (all are checkpointed;
    /// the optimizer config decides which are trained). The engine touches the file system
    /// only through [`Trainer::with_checkpoint_dir`] and [`Trainer::with_log_file`].
    pub fn new(config: TrainConfig, vars: Vec<(String, Var)>, task: T, data: D) -> Result<Self> {
        Self::new_distributed(config, vars, task, data, SingleRank)
    }

    /// A trainer at step 0 of rank `reducer.rank()` of `reducer.world_size()` = `W` (see
    /// [`crate::distributed`]): every rank is built with the same config, variables (same
    /// values: seeded initialisation needs no broadcast), task and data source; each step it
    /// takes its shard of the step's `W * micro_batches` batches and the gradient is their mean
    /// over all ranks. An epoch is `floor(batches / (W * micro_batches))` steps. Only rank 0
    /// writes checkpoints and the log and validates. With [`SingleRank`] this is
    /// [`Trainer::new`].
    pub fn new_distributed(config: TrainConfig, vars: Vec<(String, Var)>, task: T, data: D, reducer: impl GradReducer + 'static) -> Result<Self> {
        config.validate()?;
        let (world, rank) = (reducer.world_size(), reducer.rank());
        if world == 0 || rank >= world {
            return Err(TrainError::config("world_size", format!("rank {rank} of {world} ranks")));
        }
        let batches = data.batches_per_epoch();
        if batches == 0 {
            return Err(TrainError::config("data", "the data source has no batches"));
        }
        let micro = config.micro_batches as u64;
        if world == 1 && batches < micro {
            return Err(TrainError::config("micro_batches", format!("{micro} batches a step, but the data source has only {batches} batches an epoch")));
        }
        if batches < micro * world as u64 {
            return Err(TrainError::config(
                "micro_batches",
                format!("{micro} batches a step on each of {world} ranks, but the data source has only {batches} batches an epoch"),
            ));
        }
        let micro = micro * world as u64;
        let (master, vars) = match config.precision {
            Precision::F32 => (None, vars),
            p => {
                let (m, masters) = MasterWeights::new(&vars, p.compute_dtype())?;
                (Some(m), masters)
            }
        };
        let scaler = if config.precision.loss_scaling() { Some(DynamicLossScale::new(config.loss_scale.clone())?) } else { None };
        let optimizer = config.optimizer.build(&vars)?;
        let buffers = if world > 1 {
            let trained: std::collections::HashSet<_> = optimizer.vars().map(|(_, v)| v.as_tensor().id()).collect();
            let mut b: Vec<(String, Var)> = vars.iter().filter(|(_, v)| v.dtype().is_float() && !trained.contains(&v.as_tensor().id())).cloned().collect();
            b.sort_by(|x, y| x.0.cmp(&y.0));
            b
        } else {
            Vec::new()
        };
        let schedule = config.schedule.build(config.optimizer.lr, batches / micro, config.epochs)?;
        let workers = config.workers.min(config.micro_batches);
        let pools = if workers > 1 {
            let threads = (rayon::current_num_threads() / workers).max(1);
            (0..workers)
                .map(|w| {
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .thread_name(move |i| format!("bevcon-worker-{w}-{i}"))
                        .build()
                        .map_err(|e| TrainError::config("workers", format!("building the thread pool of worker {w}: {e}")))
                })
                .collect::<Result<Vec<_>>>()?
        } else {
            Vec::new()
        };
        Ok(Self {
            config,
            config_text: String::new(),
            vars,
            optimizer,
            schedule,
            task,
            data,
            ckpt: None,
            log: None,
            step: 0,
            epoch: 0,
            step_in_epoch: 0,
            last_checkpoint: None,
            last_saved_step: None,
            pools,
            master,
            scaler,
            reducer: Box::new(reducer),
            ckpt_root: None,
            buffers,
        })
    }

    /// This trainer's rank and the number of ranks (`(0, 1)` for [`Trainer::new`]).
    pub fn rank(&self) -> (usize, usize) {
        (self.reducer.rank(), self.reducer.world_size())
    }

    /// The ranks' collectives (e.g. for the caller's own agreement before a run starts: every
    /// rank must make the same calls).
    pub fn reducer(&self) -> &dyn GradReducer {
        self.reducer.as_ref()
    }

    /// Writes checkpoints into `dir` (see [`crate::checkpoint`]); cleans leftovers of killed
    /// writes there. On a rank other than 0 the folder is only read (resume) and named (the
    /// checkpoints rank 0 writes), never created, cleaned or written.
    pub fn with_checkpoint_dir(mut self, dir: impl Into<PathBuf>) -> Result<Self> {
        self.set_checkpoint_dir(dir)?;
        Ok(self)
    }

    /// [`Trainer::with_checkpoint_dir`] in place (the trainer is kept when it fails).
    pub fn set_checkpoint_dir(&mut self, dir: impl Into<PathBuf>) -> Result<()> {
        if self.reducer.rank() != 0 {
            self.ckpt_root = Some(dir.into());
            return Ok(());
        }
        self.ckpt = Some(CheckpointManager::open(dir, self.config.checkpoint.keep_last)?);
        Ok(())
    }

    /// Appends the JSONL log to `path` (rank 0 only: on another rank nothing is opened or
    /// written).
    pub fn with_log_file(mut self, path: impl Into<PathBuf>) -> Result<Self> {
        self.set_log_file(path)?;
        Ok(self)
    }

    /// [`Trainer::with_log_file`] in place (the trainer is kept when it fails).
    pub fn set_log_file(&mut self, path: impl Into<PathBuf>) -> Result<()> {
        if self.reducer.rank() != 0 {
            return Ok(());
        }
        self.log = Some(JsonlLogger::append(path)?);
        Ok(())
    }

    /// The resolved config text stored in every checkpoint.
    pub fn with_config_text(mut self, text: impl Into<String>) -> Self {
        self.config_text = text.into();
        self
    }

    /// Restores model variables, optimizer state, extra sets, RNG state and position from a
    /// checkpoint folder or a checkpoint root (its latest), verified against its checksums
    /// ([`Checkpoint::load`]); see [`Trainer::restore`].
    pub fn resume_from(&mut self, path: &Path) -> Result<()> {
        let device = self.vars.first().map_or(Device::Cpu, |(_, v)| v.device().clone());
        let dir = if path.join("meta.json").is_file() {
            path.to_path_buf()
        } else {
            crate::checkpoint::latest_in(path)?.ok_or_else(|| TrainError::NoCheckpoint(path.to_path_buf()))?
        };
        let ck = Checkpoint::load(&dir, &device)?;
        self.restore(ck, &dir)
    }

    /// Restores model variables, optimizer state, extra sets, RNG state and position from a
    /// loaded checkpoint (read from the folder `dir`, e.g. by
    /// [`crate::checkpoint::load_newest_intact`]). The model variables and the optimizer state
    /// are checked against each other before either changes; if the task's own restore then
    /// fails, build a new trainer.
    ///
    /// A checkpoint of `W'` ranks x `m'` micro-batches a step resumes a run of `W` ranks x `m`
    /// when `W' * m' == W * m` (the same batches a step, so the same data position); the
    /// world size is recorded only by runs of several ranks.
    pub fn restore(&mut self, ck: Checkpoint, dir: &Path) -> Result<()> {
        let world = self.reducer.world_size() as u64;
        let ck_world = match ck.rng.get(WORLD_SIZE_STATE_KEY) {
            None => 1,
            Some(b) => u64::from_le_bytes(b.as_slice().try_into().map_err(|_| TrainError::CheckpointMismatch {
                path: dir.to_path_buf(),
                message: format!("`{WORLD_SIZE_STATE_KEY}` is {} bytes, not 8", b.len()),
            })?),
        };
        if ck_world != world {
            let micro = self.config.micro_batches as u64;
            if ck_world * ck.micro_batches != world * micro {
                return Err(TrainError::config(
                    "micro_batches",
                    format!(
                        "the checkpoint {} was written by {ck_world} rank(s) x {} micro-batches a step, this run has {world} x {micro} (its data position would not match)",
                        dir.display(),
                        ck.micro_batches,
                    ),
                ));
            }
        } else if ck.micro_batches != self.config.micro_batches as u64 {
            return Err(TrainError::config(
                "micro_batches",
                format!(
                    "the checkpoint {} was written with {} micro-batches a step, this run has {} (its data position would not match)",
                    dir.display(),
                    ck.micro_batches,
                    self.config.micro_batches
                ),
            ));
        }
        // A scratch optimizer validates the state before the model variables are overwritten.
        self.config.optimizer.build(&self.vars)?.load_state(&ck.optimizer)?;
        let mut rng = ck.rng;
        rng.remove(WORLD_SIZE_STATE_KEY);
        let scale_state = rng.remove(LOSS_SCALE_STATE_KEY);
        if let (Some(scaler), Some(b)) = (self.scaler.as_mut(), scale_state.as_ref()) {
            scaler.load_state_bytes(b)?;
        }
        load_into_vars(&ck.model, &self.vars, "model")?;
        if let Some(m) = &self.master {
            m.sync_to_working()?;
        }
        self.optimizer.load_state(&ck.optimizer)?;
        self.task.load_extra_state(&ck.extra).map_err(|e| TrainError::User { what: "load_extra_state", step: ck.step, source: e })?;
        self.task.load_rng_state(&rng).map_err(|e| TrainError::User { what: "load_rng_state", step: ck.step, source: e })?;
        self.step = ck.step;
        self.epoch = ck.epoch;
        self.step_in_epoch = ck.step_in_epoch;
        self.last_checkpoint = Some(dir.to_path_buf());
        self.last_saved_step = Some(ck.step);
        Ok(())
    }

    /// Resumes from the latest checkpoint of the checkpoint dir, if there is one; returns
    /// whether it did.
    pub fn resume_latest(&mut self) -> Result<bool> {
        let latest = match (&self.ckpt, &self.ckpt_root) {
            (Some(c), _) => c.latest()?,
            (None, Some(root)) => crate::checkpoint::latest_in(root)?,
            (None, None) => None,
        };
        let Some(latest) = latest else {
            return Ok(false);
        };
        self.resume_from(&latest)?;
        Ok(true)
    }

    /// Optimizer steps completed.
    pub fn step(&self) -> u64 {
        self.step
    }
    /// Position of the next batch: (epoch, step_in_epoch).
    pub fn position(&self) -> (u64, u64) {
        (self.epoch, self.step_in_epoch)
    }
    /// The optimizer.
    pub fn optimizer(&self) -> &AdamW {
        &self.optimizer
    }
    /// The schedule.
    pub fn schedule(&self) -> &LrSchedule {
        &self.schedule
    }
    /// The task.
    pub fn task(&self) -> &T {
        &self.task
    }
    /// The task, mutably.
    pub fn task_mut(&mut self) -> &mut T {
        &mut self.task
    }
    /// The data source.
    pub fn data(&self) -> &D {
        &self.data
    }
    /// The model's named variables (with a half precision: their f32 masters).
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }
    /// The f16 loss scaler (`None` unless `precision: f16`).
    pub fn loss_scale(&self) -> Option<&DynamicLossScale> {
        self.scaler.as_ref()
    }
    /// The last checkpoint written or resumed from.
    pub fn last_checkpoint(&self) -> Option<&Path> {
        self.last_checkpoint.as_deref()
    }

    /// The checkpoint of the current state.
    pub fn snapshot(&self) -> Result<Checkpoint> {
        let step = self.step;
        let user = move |e| TrainError::User { what: "state", step, source: e };
        let mut rng = self.task.rng_state().map_err(user)?;
        if let Some(s) = &self.scaler {
            rng.insert(LOSS_SCALE_STATE_KEY.to_string(), s.state_bytes());
        }
        let world = self.reducer.world_size();
        if world > 1 {
            rng.insert(WORLD_SIZE_STATE_KEY.to_string(), (world as u64).to_le_bytes().to_vec());
        }
        Ok(Checkpoint {
            step: self.step,
            epoch: self.epoch,
            step_in_epoch: self.step_in_epoch,
            micro_batches: self.config.micro_batches as u64,
            model: vars_to_map(&self.vars),
            extra: self.task.extra_state().map_err(user)?,
            optimizer: self.optimizer.state(),
            rng,
            config_text: self.config_text.clone(),
        })
    }

    /// Writes a checkpoint now (requires a checkpoint dir; otherwise does nothing and returns
    /// `None`). On a rank other than 0 nothing is written: it returns the folder rank 0 writes
    /// for this step (the run loop agrees over the ranks after every step, so they leave a
    /// checkpoint step together).
    pub fn save_checkpoint(&mut self) -> Result<Option<PathBuf>> {
        if let Some(root) = &self.ckpt_root {
            let path = root.join(crate::checkpoint::checkpoint_name(self.step));
            self.last_checkpoint = Some(path.clone());
            self.last_saved_step = Some(self.step);
            return Ok(Some(path));
        }
        let Some(mgr) = self.ckpt.clone() else { return Ok(None) };
        let path = mgr.save(&self.snapshot()?)?;
        self.last_checkpoint = Some(path.clone());
        self.last_saved_step = Some(self.step);
        Ok(Some(path))
    }

    /// Trains to the end (`epochs` x batches per epoch steps).
    pub fn run(&mut self, progress: &mut dyn Progress) -> Result<TrainSummary> {
        let end = self.schedule.max_iters();
        self.run_until(end, progress)
    }

    /// Trains until `stop_step` optimizer steps are completed (capped at the end of training),
    /// then writes the end checkpoint if the policy says so. The schedule is always that of
    /// the full run, so stopping and resuming changes nothing.
    pub fn run_until(&mut self, stop_step: u64, progress: &mut dyn Progress) -> Result<TrainSummary> {
        let start = Instant::now();
        let result = self.run_inner(start, stop_step, progress);
        if let (Err(e), Some(log)) = (&result, self.log.as_mut()) {
            // Best effort: the error itself is what the caller gets.
            let _ = log.write(&serde_json::json!({
                "kind": "error",
                "step": self.step,
                "epoch": self.epoch,
                "message": e.to_string(),
                "time_s": start.elapsed().as_secs_f64(),
            }));
        }
        result
    }

    fn run_inner(&mut self, start: Instant, stop_step: u64, progress: &mut dyn Progress) -> Result<TrainSummary> {
        let stop = stop_step.min(self.schedule.max_iters());
        let micro = self.config.micro_batches;
        let world = self.reducer.world_size();
        let bpe = self.data.batches_per_epoch() / (micro * world) as u64;
        let first_step = self.step;
        progress.start(&RunInfo { start_step: self.step, stop_step: stop, total_steps: self.schedule.max_iters(), batches_per_epoch: bpe });
        let mut last = None;
        let mut cursor = Cursor { need_seek: true, strided: false };
        while self.step < stop {
            let step_start = Instant::now();
            let ctx = StepContext {
                step: self.step,
                epoch: self.epoch,
                step_in_epoch: self.step_in_epoch,
                lr: self.schedule.lr(self.step),
                total_steps: self.schedule.max_iters(),
                micro_batch: 0,
            };
            // Errors count steps from 1, as the log does.
            let number = ctx.step + 1;
            let scale = self.scaler.as_ref().map(|s| s.scale());
            let local = self.forward_backward(&ctx, &mut cursor, scale);
            let (sum, samples) = self.agree("data, forward and backward", number, local)?;
            let (out, samples) =
                if world == 1 { (sum.finish(&self.optimizer)?, samples) } else { sum.finish_reduced(&self.optimizer, self.reducer.as_ref(), samples)? };
            let record = self.end_step(&ctx, out, samples, scale, bpe, stop, (start, step_start), progress);
            last = Some(self.agree("update, log, validation and checkpoint", number, record)?);
        }
        if self.config.checkpoint.at_end && self.last_saved_step != Some(self.step) {
            let saved = self.save_checkpoint();
            if let Some(p) = self.agree("final checkpoint", self.step, saved)? {
                progress.checkpoint(&p);
            }
        }
        let summary = TrainSummary {
            steps: self.step,
            steps_this_run: self.step - first_step,
            last,
            last_checkpoint: self.last_checkpoint.clone(),
            time_s: start.elapsed().as_secs_f64(),
        };
        progress.finish(&summary);
        Ok(summary)
    }

    /// With several ranks, makes every rank's `buffers` rank 0's: an all-reduce sum to
    /// which the other ranks contribute `-0.0` (the exact additive identity), f32 variables in
    /// one bucket, the other floating dtypes through f64 on the host.
    fn sync_buffers(&self) -> Result<()> {
        if self.buffers.is_empty() {
            return Ok(());
        }
        let root = self.reducer.rank() == 0;
        type Named<'a> = Vec<&'a (String, Var)>;
        let (f32s, others): (Named, Named) = self.buffers.iter().partition(|(_, v)| v.dtype() == DType::F32);
        if let Some((_, first)) = f32s.first() {
            let parts = f32s
                .iter()
                .map(|(_, v)| if root { v.as_tensor().flatten_all() } else { Tensor::full(-0.0f32, v.elem_count(), v.device()) })
                .collect::<candle_core::Result<Vec<_>>>()?;
            let bucket = Tensor::cat(&parts, 0)?.to_device(first.device())?;
            drop(parts);
            let summed = self.reducer.all_reduce_sum(&bucket)?;
            let mut offset = 0;
            for (_, v) in &f32s {
                let n = v.elem_count();
                v.set(&summed.narrow(0, offset, n)?.reshape(v.shape())?)?;
                offset += n;
            }
        }
        if !others.is_empty() {
            let mut values = Vec::new();
            for (_, v) in &others {
                if root {
                    values.extend(v.as_tensor().flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?);
                } else {
                    values.extend(std::iter::repeat_n(-0.0f64, v.elem_count()));
                }
            }
            self.reducer.all_reduce_sum_f64(&mut values)?;
            let mut offset = 0;
            for (_, v) in &others {
                let n = v.elem_count();
                let t = Tensor::from_slice(&values[offset..offset + n], v.shape(), v.device())?.to_dtype(v.dtype())?;
                v.set(&t)?;
                offset += n;
            }
        }
        Ok(())
    }

    /// With several ranks, every rank learns whether any failed `what` of step `step` (one
    /// flag per rank summed): a failed rank returns its own error, the others
    /// [`TrainError::PeerFailed`]. One rank: `result` as it is.
    fn agree<R>(&self, what: &'static str, step: u64, result: Result<R>) -> Result<R> {
        let (world, rank) = (self.reducer.world_size(), self.reducer.rank());
        if world == 1 {
            return result;
        }
        let mut failed = vec![0.0; world];
        if result.is_err() {
            failed[rank] = 1.0;
        }
        if let Err(e) = self.reducer.all_reduce_sum_f64(&mut failed) {
            return Err(result.err().unwrap_or(e));
        }
        let ranks: Vec<usize> = failed.iter().enumerate().filter(|(_, f)| **f > 0.0).map(|(r, _)| r).collect();
        match result {
            Ok(_) if !ranks.is_empty() => Err(TrainError::PeerFailed { what, step, ranks }),
            r => r,
        }
    }

    /// The step's data (this rank's micro-batches) and their forward + backward passes, summed;
    /// and the samples they hold.
    fn forward_backward(&mut self, ctx: &StepContext, cursor: &mut Cursor, scale: Option<f64>) -> Result<(StepSum, usize)> {
        let micro = self.config.micro_batches;
        let (world, rank) = (self.reducer.world_size(), self.reducer.rank());
        let number = ctx.step + 1;
        let data_err = |e| TrainError::User { what: "data", step: number, source: e };
        let mut batches = Vec::with_capacity(micro);
        if world == 1 {
            if cursor.need_seek || self.step_in_epoch == 0 {
                self.data.seek(self.epoch, self.step_in_epoch * micro as u64).map_err(data_err)?;
                cursor.need_seek = false;
            }
            for _ in 0..micro {
                batches.push(self.data.next_batch().map_err(data_err)?);
            }
        } else {
            // Rank r's shard: batches r, r + W, ... of the step's W * micro.
            let first = self.step_in_epoch * (micro * world) as u64 + rank as u64;
            if cursor.need_seek || self.step_in_epoch == 0 {
                cursor.strided = self.data.seek_strided(self.epoch, first, world as u64).map_err(data_err)?;
                cursor.need_seek = false;
            }
            for k in 0..micro {
                if !cursor.strided {
                    self.data.seek(self.epoch, first + (k * world) as u64).map_err(data_err)?;
                }
                batches.push(self.data.next_batch().map_err(data_err)?);
            }
        }
        let samples = batches.iter().map(|b| self.data.batch_samples(b)).sum();
        let sum = self.micro_steps(batches, ctx, scale)?;
        Ok((sum, samples))
    }

    /// The rest of a step from its (reduced) gradient: clipping, the optimizer step (or an f16
    /// skip), the position, `after_step`, the record (logged), validation and checkpoint when
    /// due.
    #[allow(clippy::too_many_arguments)]
    fn end_step(
        &mut self,
        ctx: &StepContext,
        out: PassOut,
        samples: usize,
        scale: Option<f64>,
        bpe: u64,
        stop: u64,
        (start, step_start): (Instant, Instant),
        progress: &mut dyn Progress,
    ) -> Result<TrainRecord> {
        let number = ctx.step + 1;
        let PassOut { losses, mut extra, mut grads } = out;
        let vars: Vec<&Var> = self.optimizer.vars().map(|(_, v)| v).collect();
        let norm = match &self.config.grad_clip {
            Some(c) => clip_grad_norm(&mut grads, vars.iter().copied(), c.max_norm)?,
            None => grad_norm(&grads, vars.iter().copied())?,
        };
        let apply = match self.scaler.as_mut() {
            None => norm.is_finite(),
            Some(s) => {
                let decision = s.update(norm.is_finite());
                extra.push(("loss_scale".to_string(), scale.unwrap_or(1.0)));
                extra.push(("skipped_step".to_string(), if decision == ScaleDecision::Apply { 0.0 } else { 1.0 }));
                match decision {
                    ScaleDecision::Apply => true,
                    ScaleDecision::Skip => false,
                    ScaleDecision::Diverged => {
                        return Err(TrainError::NonFiniteGradNorm { step: number, value: norm, last_checkpoint: self.last_checkpoint.clone() })
                    }
                }
            }
        };
        if !apply && self.scaler.is_none() {
            return Err(TrainError::NonFiniteGradNorm { step: number, value: norm, last_checkpoint: self.last_checkpoint.clone() });
        }
        // A skipped f16 step (overflow) leaves the weights and the optimizer as they were;
        // the step still counts (schedule, data position, after_step), as in PyTorch's AMP.
        if apply {
            self.optimizer.step(&grads, ctx.lr)?;
            if let Some(m) = &self.master {
                m.sync_to_working()?;
            }
        }
        drop(grads);
        // The other ranks' BatchNorm running statistics were never updated (their micro-batches
        // are not micro-batch 0): rank 0's, before the EMA update reads them.
        self.sync_buffers()?;
        self.step += 1;
        self.step_in_epoch += 1;
        let epoch_done = self.step_in_epoch == bpe;
        if epoch_done {
            self.epoch += 1;
            self.step_in_epoch = 0;
        }
        self.task.after_step(ctx).map_err(|e| TrainError::User { what: "after_step", step: number, source: e })?;

        let step_time_s = step_start.elapsed().as_secs_f64();
        let record = TrainRecord {
            step: self.step,
            epoch: ctx.epoch,
            step_in_epoch: ctx.step_in_epoch,
            lr: self.optimizer.group_lrs(ctx.lr),
            loss: losses,
            extra,
            grad_norm: norm,
            samples,
            samples_per_s: if step_time_s > 0.0 { samples as f64 / step_time_s } else { 0.0 },
            step_time_s,
            time_s: start.elapsed().as_secs_f64(),
        };
        if self.step % self.config.log_every == 0 || self.step == stop {
            if let Some(log) = self.log.as_mut() {
                log.write(&record.to_json())?;
            }
            progress.step(&record);
        }

        let v = &self.config.validation;
        let val_due = (v.every_n_steps > 0 && self.step % v.every_n_steps == 0) || (v.every_epoch && epoch_done);
        // Validation is rank 0's (its weights are every rank's).
        if val_due && self.reducer.rank() == 0 {
            let vctx = StepContext { step: self.step, ..ctx.clone() };
            let metrics = self.task.validate(&vctx).map_err(|e| TrainError::User { what: "validation", step: number, source: e })?;
            if let Some(metrics) = metrics {
                let rec = ValRecord { step: self.step, epoch: ctx.epoch, metrics, time_s: start.elapsed().as_secs_f64() };
                if let Some(log) = self.log.as_mut() {
                    log.write(&rec.to_json())?;
                }
                progress.validation(&rec);
            }
        }
        let c = &self.config.checkpoint;
        if c.every_n_steps > 0 && self.step % c.every_n_steps == 0 {
            if let Some(p) = self.save_checkpoint()? {
                progress.checkpoint(&p);
            }
        }
        Ok(record)
    }

    /// Forward + backward of every micro-batch of a step, one after another or on the worker
    /// pools at once (worker `w` takes micro-batches `w`, `w + W`, ...), summed in micro-batch
    /// order into the step's loss values, log values and gradient (see [`StepSum`]). The first
    /// failing micro-batch's error is returned.
    fn micro_steps(&self, batches: Vec<T::Batch>, ctx: &StepContext, scale: Option<f64>) -> Result<StepSum> {
        let last_ck = self.last_checkpoint.as_deref();
        let task = &self.task;
        let master = self.master.as_ref();
        let (world, rank) = (self.reducer.world_size(), self.reducer.rank());
        let one = move |k: usize, b: &T::Batch| -> Result<PassOut> {
            // The index over all ranks (k on one rank).
            let micro_batch = k * world + rank;
            let mut out = micro_step(task, b, &StepContext { micro_batch, ..ctx.clone() }, last_ck, scale)?;
            if let Some(m) = master {
                m.to_master_grads(&mut out.grads)?;
            }
            Ok(out)
        };
        let mut sum = StepSum { unscale: scale.map_or(1.0, |s| 1.0 / s), ..StepSum::default() };
        if self.pools.is_empty() {
            // One after another: each micro-batch's gradient store is folded in and dropped
            // before the next forward.
            for (k, b) in batches.iter().enumerate() {
                sum.add(one(k, b)?, &self.optimizer)?;
            }
            return Ok(sum);
        }
        let w = self.pools.len();
        // candle's CPU matmul sizes its parallelism from RAYON_NUM_THREADS at every call (not
        // from the pool it runs in): while the workers run, it is the workers' pool size.
        let _threads = EnvOverride::set("RAYON_NUM_THREADS", self.pools[0].current_num_threads().to_string());
        let mut per_worker: Vec<Vec<(usize, T::Batch)>> = (0..w).map(|_| Vec::new()).collect();
        for (k, b) in batches.into_iter().enumerate() {
            per_worker[k % w].push((k, b));
        }
        let mut done: Vec<(usize, Result<PassOut>)> = std::thread::scope(|scope| {
            let handles: Vec<_> = per_worker
                .into_iter()
                .zip(&self.pools)
                .map(|(work, pool)| scope.spawn(move || pool.install(move || work.into_iter().map(|(k, b)| (k, one(k, &b))).collect::<Vec<_>>())))
                .collect();
            handles.into_iter().flat_map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))).collect()
        });
        done.sort_by_key(|(k, _)| *k);
        for (_, out) in done {
            sum.add(out?, &self.optimizer)?;
        }
        Ok(sum)
    }
}

/// A step's micro-batches summed in the order they are added: each term's and log value's mean
/// over the micro-batches that have it (first-seen order), and the mean of their gradients of
/// the optimised variables (`((g0 + g1) + g2) / 3`), in the first micro-batch's gradient store.
#[derive(Default)]
struct StepSum {
    n: usize,
    /// `1 / loss_scale`, folded into the mean's multiplication (`0` = unset: 1).
    unscale: f64,
    losses: Vec<(String, f64, usize)>,
    extra: Vec<(String, f64, usize)>,
    grads: Option<GradStore>,
}

impl StepSum {
    fn add(&mut self, out: PassOut, optimizer: &AdamW) -> Result<()> {
        self.n += 1;
        for (acc, values) in [(&mut self.losses, out.losses), (&mut self.extra, out.extra)] {
            for (name, v) in values {
                match acc.iter_mut().find(|(a, _, _)| *a == name) {
                    Some((_, s, c)) => {
                        *s += v;
                        *c += 1;
                    }
                    None => acc.push((name, v, 1)),
                }
            }
        }
        let Some(base) = self.grads.as_mut() else {
            self.grads = Some(out.grads);
            return Ok(());
        };
        for (_, var) in optimizer.vars() {
            if let Some(g) = out.grads.get(var.as_tensor()) {
                let sum = match base.get(var.as_tensor()) {
                    Some(s) => (s + g)?,
                    None => g.clone(),
                };
                base.insert(var.as_tensor(), sum);
            }
        }
        Ok(())
    }

    fn finish(self, optimizer: &AdamW) -> Result<PassOut> {
        let mean = |acc: Vec<(String, f64, usize)>| acc.into_iter().map(|(name, s, c)| (name, s / c as f64)).collect();
        let Some(mut grads) = self.grads else { return Err(TrainError::config("micro_batches", "must be > 0")) };
        let unscale = if self.unscale == 0.0 { 1.0 } else { self.unscale };
        if self.n > 1 || unscale != 1.0 {
            let scale = unscale / self.n as f64;
            for (_, var) in optimizer.vars() {
                if let Some(g) = grads.get(var.as_tensor()) {
                    let mean = (g * scale)?;
                    grads.insert(var.as_tensor(), mean);
                }
            }
        }
        Ok(PassOut { losses: mean(self.losses), extra: mean(self.extra), grads })
    }

    /// [`StepSum::finish`] over the ranks of `reducer` (see [`crate::distributed`]): the names
    /// gathered (rank 0's first-seen order, then the other ranks' new ones), every term's and
    /// log value's sum and count summed over the ranks, the gradient sums of the optimised
    /// variables summed in one f32 bucket (variables sorted by name; `-0.0` where a rank has no
    /// gradient, then one presence flag per variable), each then multiplied by
    /// `1 / (loss_scale * micro-batches of all ranks)`. Also sums `samples`.
    fn finish_reduced(self, optimizer: &AdamW, reducer: &dyn GradReducer, samples: usize) -> Result<(PassOut, usize)> {
        let Some(mut grads) = self.grads else { return Err(TrainError::config("micro_batches", "must be > 0")) };
        let unscale = if self.unscale == 0.0 { 1.0 } else { self.unscale };
        // 1. The union of the names.
        fn names(acc: &[(String, f64, usize)]) -> Vec<&str> {
            acc.iter().map(|(n, _, _)| n.as_str()).collect()
        }
        let local = encode_names(&[names(&self.losses), names(&self.extra)]);
        let (mut loss_names, mut extra_names): (Vec<String>, Vec<String>) = (Vec::new(), Vec::new());
        for theirs in all_gather_f64(reducer, &local)? {
            let mut lists = decode_names(&theirs, 2)?.into_iter();
            for (union, list) in [(&mut loss_names, lists.next()), (&mut extra_names, lists.next())] {
                for n in list.unwrap_or_default() {
                    if !union.contains(&n) {
                        union.push(n);
                    }
                }
            }
        }
        // 2. Sums and counts of each name, the samples and the micro-batches.
        let (nl, ne) = (loss_names.len(), extra_names.len());
        let mut v = vec![0.0; 2 * (nl + ne) + 2];
        for (acc, union, offset) in [(&self.losses, &loss_names, 0), (&self.extra, &extra_names, 2 * nl)] {
            for (name, s, c) in acc {
                let i = union
                    .iter()
                    .position(|u| u == name)
                    .ok_or_else(|| TrainError::Distributed(format!("the value `{name}` is missing from the gathered names")))?;
                v[offset + 2 * i] = *s;
                v[offset + 2 * i + 1] = *c as f64;
            }
        }
        v[2 * (nl + ne)] = samples as f64;
        v[2 * (nl + ne) + 1] = self.n as f64;
        reducer.all_reduce_sum_f64(&mut v)?;
        let mean =
            |union: Vec<String>, offset: usize| union.into_iter().enumerate().map(|(i, n)| (n, v[offset + 2 * i] / v[offset + 2 * i + 1])).collect::<Vec<_>>();
        let losses = mean(loss_names, 0);
        let extra = mean(extra_names, 2 * nl);
        let samples = v[2 * (nl + ne)] as usize;
        let micro_batches = v[2 * (nl + ne) + 1];
        // 3. The gradient bucket.
        let mut named: Vec<(&str, &Var)> = optimizer.vars().collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        if let Some((_, first)) = named.first() {
            let device = first.device().clone();
            let mut parts = Vec::with_capacity(named.len() + 1);
            let mut flags = Vec::with_capacity(named.len());
            for (_, var) in &named {
                match grads.get(var.as_tensor()) {
                    Some(g) => {
                        parts.push(g.to_dtype(DType::F32)?.flatten_all()?);
                        flags.push(1f32);
                    }
                    None => {
                        parts.push(Tensor::full(-0.0f32, var.elem_count(), var.device())?);
                        flags.push(0f32);
                    }
                }
            }
            parts.push(Tensor::new(flags.as_slice(), &device)?);
            let bucket = Tensor::cat(&parts, 0)?;
            drop(parts);
            let summed = reducer.all_reduce_sum(&bucket)?;
            drop(bucket);
            let total: usize = named.iter().map(|(_, v)| v.elem_count()).sum();
            let present = summed.narrow(0, total, named.len())?.to_vec1::<f32>()?;
            let scale = unscale / micro_batches;
            let mut offset = 0;
            for ((_, var), present) in named.iter().zip(present) {
                let n = var.elem_count();
                if present > 0.0 {
                    let dtype = grads.get(var.as_tensor()).map_or(var.dtype(), |g| g.dtype());
                    let g = summed.narrow(0, offset, n)?.reshape(var.shape())?.to_dtype(dtype)?;
                    grads.insert(var.as_tensor(), (g * scale)?);
                }
                offset += n;
            }
        }
        Ok((PassOut { losses, extra, grads }, samples))
    }
}

/// Sets an environment variable until dropped, then restores its previous value (or its
/// absence).
struct EnvOverride {
    key: &'static str,
    previous: Option<std::ffi::OsString>,
}

impl EnvOverride {
    fn set(key: &'static str, value: String) -> Self {
        let previous = std::env::var_os(key);
        std::env::set_var(key, value);
        Self { key, previous }
    }
}

impl Drop for EnvOverride {
    fn drop(&mut self) {
        match &self.previous {
            Some(v) => std::env::set_var(self.key, v),
            None => std::env::remove_var(self.key),
        }
    }
}

/// One micro-batch: its terms checked, the total's value and the backward pass.
/// With a loss scale, the backward pass is of `total * scale` (its value is logged unscaled).
fn micro_step<T: TrainTask>(task: &T, batch: &T::Batch, ctx: &StepContext, last_checkpoint: Option<&Path>, scale: Option<f64>) -> Result<PassOut> {
    // Errors count steps from 1, as the log does.
    let number = ctx.step + 1;
    let terms = task.losses(batch, ctx).map_err(|e| TrainError::User { what: "loss", step: number, source: e })?;
    let mut losses = check_terms(&terms, number, last_checkpoint)?;
    let total = terms.total()?;
    let extra = terms.logs().to_vec();
    drop(terms);
    let total_value = total.to_dtype(DType::F64)?.flatten_all()?.get(0)?.to_scalar::<f64>()?;
    if !total_value.is_finite() {
        return Err(TrainError::NonFiniteLoss {
            step: number,
            term: "total".into(),
            value: total_value,
            last_checkpoint: last_checkpoint.map(Path::to_path_buf),
        });
    }
    losses.insert(0, ("total".to_string(), total_value));
    let grads = match scale {
        None => total.backward()?,
        Some(s) => (total * s)?.backward()?,
    };
    Ok(PassOut { losses, extra, grads })
}

/// Values of every term; errors (naming step `step`, counted from 1) on an empty set, a
/// non-scalar or a non-finite value.
fn check_terms(terms: &LossTerms, step: u64, last_checkpoint: Option<&Path>) -> Result<Vec<(String, f64)>> {
    if terms.is_empty() {
        return Err(TrainError::NoLossTerms { step });
    }
    let mut values = Vec::with_capacity(terms.len() + 1);
    for (name, _, t) in terms.terms() {
        if t.elem_count() != 1 {
            return Err(TrainError::NonScalarLoss { step, term: name.clone(), shape: t.dims().to_vec() });
        }
        let value = t.to_dtype(DType::F64)?.flatten_all()?.get(0)?.to_scalar::<f64>()?;
        if !value.is_finite() {
            return Err(TrainError::NonFiniteLoss { step, term: name.clone(), value, last_checkpoint: last_checkpoint.map(Path::to_path_buf) });
        }
        values.push((name.clone(), value));
    }
    Ok(values)
}
