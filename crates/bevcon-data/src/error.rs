//! Typed errors of the data crate. Every error names the file and, where there is one, the
//! record token, so a user can find the bad record.

use std::path::PathBuf;

/// Errors of reading, indexing and checking a nuScenes dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A required table file is missing.
    #[error("missing table {path} (a nuScenes version folder needs {table}.json)")]
    MissingTable {
        /// The expected path.
        path: PathBuf,
        /// The table name.
        table: &'static str,
    },
    /// A table is not valid JSON of the expected schema.
    #[error("{path}: {message}")]
    Json {
        /// The table file.
        path: PathBuf,
        /// serde_json's message (with line and column).
        message: String,
    },
    /// A record refers to a token that does not exist, or is otherwise inconsistent.
    #[error("{path}: record {token}: {message}")]
    Record {
        /// The table file holding the record.
        path: PathBuf,
        /// The record's token.
        token: String,
        /// What is wrong.
        message: String,
    },
    /// Several problems found while building the index (see `problems`).
    #[error("{} problem(s) in {version}; first: {}{}", problems.len(),
        problems.first().map(|p| p.to_string()).unwrap_or_default(),
        if problems.len() > 1 { " (run `bevcon data check` to list all)" } else { "" })]
    Invalid {
        /// The dataset version.
        version: String,
        /// Every problem found.
        problems: Vec<Problem>,
    },
    /// A split name that is neither predefined nor in `splits.json`.
    #[error("split '{split}': {message}")]
    Split {
        /// The split name.
        split: String,
        /// What is wrong.
        message: String,
    },
    /// A sensor file (image or point cloud) is missing or corrupt.
    #[error("{path}: {message} (sample_data {token})")]
    SensorFile {
        /// The sensor file.
        path: PathBuf,
        /// The sample_data token.
        token: String,
        /// What is wrong.
        message: String,
    },
    /// The on-disk index cache could not be used (it is then rebuilt; this error is only
    /// returned when the cache cannot be written).
    #[error("index cache {path}: {message}")]
    Cache {
        /// The cache file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A bad argument to a data function (sizes, options), with what is wrong.
    #[error("{0}")]
    Argument(String),
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io { path: path.into(), source }
    }
}

/// One problem found in a dataset: the file, the record token (if any) and a message.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Problem {
    /// The table or sensor file.
    pub file: String,
    /// The record token, or empty.
    pub token: String,
    /// What is wrong.
    pub message: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.token.is_empty() {
            write!(f, "{}: {}", self.file, self.message)
        } else {
            write!(f, "{}: record {}: {}", self.file, self.token, self.message)
        }
    }
}

/// Result alias of the data crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;
