//! Typed errors of the evaluation. Every error about a results file names the sample token and
//! the field; every error about the ground truth names the record.

use std::path::PathBuf;

/// Errors of reading results, configs and ground truth, and of writing the outputs.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A file is not valid JSON (the message has the byte offset or line and column).
    #[error("{path}: invalid JSON: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// What is wrong, and where.
        message: String,
    },
    /// The results file's layout is wrong (missing `results` or `meta`, `results` not an object).
    #[error("results file: {0}")]
    ResultsLayout(String),
    /// One box (or one sample entry) of the results file is invalid.
    #[error("results file: sample {sample}{}: {message}",
        match box_index { Some(i) => format!(", box {i}"), None => String::new() })]
    ResultsBox {
        /// The sample token (the key in `results`).
        sample: String,
        /// The box's index in that sample's list, when the error is about one box.
        box_index: Option<usize>,
        /// What is wrong, starting with the field name.
        message: String,
    },
    /// The results' samples do not equal the evaluated split's samples.
    #[error("results file: {message} (sample {sample})")]
    SampleMismatch {
        /// The first offending sample token.
        sample: String,
        /// What is wrong.
        message: String,
    },
    /// An invalid evaluation config (devkit config JSON).
    #[error("config: {0}")]
    Config(String),
    /// A ground-truth record the evaluation cannot use.
    #[error("ground truth: annotation {annotation}: {message}")]
    GroundTruth {
        /// The sample_annotation token.
        annotation: String,
        /// What is wrong.
        message: String,
    },
    /// The dataset could not be read.
    #[error(transparent)]
    Data(#[from] bevcon_data::DataError),
    /// A plot could not be drawn or written.
    #[error("plot {path}: {message}")]
    Plot {
        /// The PNG file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

impl EvalError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EvalError::Io { path: path.into(), source }
    }
}

/// Result alias of the evaluation crate.
pub type Result<T, E = EvalError> = std::result::Result<T, E>;
