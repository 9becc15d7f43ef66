//! Typed errors of the training engine.

use std::path::PathBuf;

/// A boxed error from user code (the model's loss function, hooks, data sources).
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Everything the training engine can fail with.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A candle tensor operation failed.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),

    /// A file-system operation failed on `path`.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file or folder the operation was on.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// A JSON document could not be read or written.
    #[error("JSON error in {path}: {source}")]
    Json {
        /// The file (or a description of the in-memory document).
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },

    /// A safetensors file could not be written or read.
    #[error("safetensors error in {path}: {message}")]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },

    /// A configuration value is invalid.
    #[error("invalid config `{key}`: {message}")]
    Config {
        /// The config key (dotted path).
        key: String,
        /// What is wrong with it.
        message: String,
    },

    /// Two variables were given the same name.
    #[error("duplicate variable name `{0}`")]
    DuplicateVariable(String),

    /// A loss term (or the total) was NaN or infinite: training stopped before the optimizer
    /// step, so the weights and the last checkpoint are untouched.
    #[error("non-finite loss at step {step} of the run (1 = the first): term `{term}` = {value} (last good checkpoint: {last_checkpoint:?})")]
    NonFiniteLoss {
        /// The step that failed, counted from 1 as `step` in the log ([`crate::log`]): the
        /// steps completed before it + 1.
        step: u64,
        /// The loss term's name (`total` for the sum).
        term: String,
        /// Its value.
        value: f64,
        /// The last checkpoint written before the failure, if any.
        last_checkpoint: Option<PathBuf>,
    },

    /// The global gradient norm was NaN or infinite: training stopped before the optimizer step.
    #[error("non-finite gradient norm at step {step} of the run (1 = the first): {value} (last good checkpoint: {last_checkpoint:?})")]
    NonFiniteGradNorm {
        /// The step that failed, counted from 1 (as in the log).
        step: u64,
        /// The norm.
        value: f64,
        /// The last checkpoint written before the failure, if any.
        last_checkpoint: Option<PathBuf>,
    },

    /// A loss closure returned no terms.
    #[error("the loss function returned no loss terms at step {step} of the run (1 = the first)")]
    NoLossTerms {
        /// The step, counted from 1 (as in the log); `0` outside a step.
        step: u64,
    },

    /// A loss term is not a scalar.
    #[error("loss term `{term}` is not a scalar (shape {shape:?}) at step {step} of the run (1 = the first)")]
    NonScalarLoss {
        /// The step, counted from 1 (as in the log).
        step: u64,
        /// The term.
        term: String,
        /// Its shape.
        shape: Vec<usize>,
    },

    /// A tensor about to be checkpointed holds NaN or infinite values; nothing was written.
    #[error("refusing to checkpoint non-finite tensor `{name}` in set `{set}`")]
    NonFiniteCheckpoint {
        /// The variable set (`model`, `optimizer` or an extra set).
        set: String,
        /// The tensor's name.
        name: String,
    },

    /// A checkpoint does not match the variables it is loaded into.
    #[error("checkpoint {path} does not match: {message}")]
    CheckpointMismatch {
        /// The checkpoint.
        path: PathBuf,
        /// What does not match.
        message: String,
    },

    /// A checkpoint file does not match the length or CRC-32 that `meta.json` records for it
    /// (cut short, or its bytes overwritten, after it was written), or is missing.
    #[error("damaged checkpoint file {path}: {message}")]
    DamagedCheckpoint {
        /// The file.
        path: PathBuf,
        /// What does not match.
        message: String,
    },

    /// Every checkpoint of a checkpoint root failed to load.
    #[error("no intact checkpoint in {root}: {details}")]
    NoIntactCheckpoint {
        /// The checkpoint root.
        root: PathBuf,
        /// Each checkpoint and why it failed.
        details: String,
    },

    /// No checkpoint was found where one was expected.
    #[error("no checkpoint found in {0}")]
    NoCheckpoint(PathBuf),

    /// Optimizer state does not match the optimizer's variables.
    #[error("optimizer state mismatch: {0}")]
    OptimizerState(String),

    /// User code (loss function, hook, data source, validation) failed.
    #[error("{what} failed at step {step} of the run (1 = the first): {source}")]
    User {
        /// Which callback failed (`loss`, `after_step`, `data`, `validation`, `state`,
        /// `load_extra_state`, `load_rng_state`).
        what: &'static str,
        /// The step, counted from 1 (as in the log): the step being run, or, for validation,
        /// checkpoint state and a restore, the last step completed.
        step: u64,
        /// The callback's error.
        #[source]
        source: BoxError,
    },

    /// A gradient comparison ([`crate::gradstats`]) was given inconsistent input.
    #[error("gradient probe: {0}")]
    GradProbe(String),

    /// A collective operation of data parallelism failed ([`crate::distributed`]): a reducer
    /// error (NCCL, a rank that left, a timeout) or ranks that disagree.
    #[error("data parallelism: {0}")]
    Distributed(String),

    /// Another rank failed in the same step (its own error is in its own log / output); this
    /// rank stopped with it, before the optimizer step when `what` is its data, forward and
    /// backward.
    #[error("rank(s) {ranks:?} failed in the {what} of step {step} of the run (1 = the first); this rank stopped too")]
    PeerFailed {
        /// The part of the step: `data, forward and backward`, `update, log, validation and
        /// checkpoint` (optimizer, hooks, log, validation, checkpoint) or `final checkpoint`.
        what: &'static str,
        /// The step, counted from 1 (as in the log).
        step: u64,
        /// The ranks that failed.
        ranks: Vec<usize>,
    },

    /// Plotting failed.
    #[error("plot {path}: {message}")]
    Plot {
        /// The PNG being written.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

impl TrainError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        TrainError::Io { path: path.into(), source }
    }

    /// A config error on `key`.
    pub fn config(key: impl Into<String>, message: impl Into<String>) -> Self {
        TrainError::Config { key: key.into(), message: message.into() }
    }
}

/// The engine's result type.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;
