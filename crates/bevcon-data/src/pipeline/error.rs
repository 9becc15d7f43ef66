//! Errors of the training input pipeline.

use crate::error::DataError;

/// Errors of building rigs, augmenting, loading and rendering samples.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// An error of the reader (a missing or corrupt sensor file names the file and its
    /// sample_data token: [`DataError::SensorFile`]).
    #[error(transparent)]
    Data(#[from] DataError),
    /// A configuration that cannot be used (unknown key, out-of-range value), with what is wrong.
    #[error("pipeline config: {0}")]
    Config(String),
    /// A sample lacks a camera key frame that the loader needs.
    #[error("sample {sample}: no {camera} key frame (the loader needs all six cameras)")]
    MissingCamera {
        /// The sample token.
        sample: String,
        /// The missing channel.
        camera: &'static str,
    },
    /// A sample index outside the dataset.
    #[error("sample index {index} out of range (the dataset has {len} samples)")]
    SampleIndex {
        /// The index asked for.
        index: usize,
        /// Number of samples.
        len: usize,
    },
    /// The loader's background worker stopped unexpectedly.
    #[error("loader worker: {0}")]
    Worker(String),
    /// A rendered image could not be written.
    #[error("{path}: {message}")]
    Output {
        /// The output file.
        path: std::path::PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// Result alias of the pipeline.
pub type PipelineResult<T> = std::result::Result<T, PipelineError>;
