//! Typed errors of the synthetic-world generator.

use std::path::PathBuf;

/// Errors of [`crate::generate()`] and its helpers.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// A bad option (sizes, counts, fractions), with what is wrong.
    #[error("invalid synth option: {0}")]
    Config(String),
    /// A file or directory could not be written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A table could not be serialised.
    #[error("{path}: JSON: {source}")]
    Json {
        /// The table file.
        path: PathBuf,
        /// serde_json's error.
        #[source]
        source: serde_json::Error,
    },
    /// An image could not be encoded.
    #[error("{path}: image encoding: {message}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
}

impl SynthError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SynthError::Io { path: path.into(), source }
    }
}

/// Result alias of the synth crate.
pub type Result<T, E = SynthError> = std::result::Result<T, E>;
