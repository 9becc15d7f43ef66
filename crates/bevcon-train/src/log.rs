//! The JSONL training log: one JSON object per line.
//!
//! Training records (`"kind": "train"`), one per logged step:
//!
//! ```json
//! {"kind":"train","step":12,"epoch":0,"step_in_epoch":11,"lr":{"backbone":2e-5,"default":2e-4},
//!  "loss":{"total":1.5,"det":1.2,"ins":0.3},"extra":{"ins.raw":0.3,"ins.pairs":14},
//!  "grad_norm":3.2,"samples":8,"samples_per_s":4.1,
//!  "step_time_s":1.95,"time_s":23.4}
//! ```
//!
//! Validation records (`"kind": "val"`): `{"kind":"val","step":..,"epoch":..,"metrics":{..},"time_s":..}`.
//! When training stops on an error, one last record says why:
//! `{"kind":"error","step":9,"epoch":..,"message":"non-finite loss at step 10 of the run (1 = the first): term `mse` = NaN ...","time_s":..}`
//! (`step` = steps completed; the message names the step that failed, the next one, counted
//! from 1 as every error message counts steps).
//! `step` counts completed optimizer steps (the first record has `step` 1), `epoch` is the
//! 0-based epoch of the step's batch, `time_s` the wall time since the run (or resume) started.
//! Key order inside `lr`, `loss` and `metrics` is the order the engine received them (`total`
//! first). Loss values are the unweighted terms; `total` is the weighted sum that was
//! back-propagated; `extra` holds the log-only values (non-finite ones become `null`).

use crate::error::{Result, TrainError};
use serde_json::{json, Map, Value};
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

/// One training step's logged values.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainRecord {
    /// Optimizer steps completed, this one included.
    pub step: u64,
    /// 0-based epoch of the step's batch.
    pub epoch: u64,
    /// 0-based index of the batch within its epoch.
    pub step_in_epoch: u64,
    /// Learning rate of every parameter group.
    pub lr: Vec<(String, f64)>,
    /// `total` then every loss term (unweighted).
    pub loss: Vec<(String, f64)>,
    /// Log-only values of the step ([`crate::LossTerms::push_log`]); empty when none.
    pub extra: Vec<(String, f64)>,
    /// Pre-clip global gradient norm.
    pub grad_norm: f64,
    /// Samples in the batch.
    pub samples: usize,
    /// Samples per second of this step.
    pub samples_per_s: f64,
    /// Wall time of this step in seconds.
    pub step_time_s: f64,
    /// Wall time since the run started, in seconds.
    pub time_s: f64,
}

/// One validation's metrics.
#[derive(Clone, Debug, PartialEq)]
pub struct ValRecord {
    /// Optimizer steps completed when validation ran.
    pub step: u64,
    /// 0-based epoch of the last trained batch.
    pub epoch: u64,
    /// Named metrics.
    pub metrics: Vec<(String, f64)>,
    /// Wall time since the run started, in seconds.
    pub time_s: f64,
}

fn obj(pairs: &[(String, f64)]) -> Value {
    let mut m = Map::new();
    for (k, v) in pairs {
        m.insert(k.clone(), json!(v));
    }
    Value::Object(m)
}

impl TrainRecord {
    /// The record as a JSON object.
    pub fn to_json(&self) -> Value {
        json!({
            "kind": "train",
            "step": self.step,
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "lr": obj(&self.lr),
            "loss": obj(&self.loss),
            "extra": obj(&self.extra),
            "grad_norm": self.grad_norm,
            "samples": self.samples,
            "samples_per_s": self.samples_per_s,
            "step_time_s": self.step_time_s,
            "time_s": self.time_s,
        })
    }
}

impl ValRecord {
    /// The record as a JSON object.
    pub fn to_json(&self) -> Value {
        json!({
            "kind": "val",
            "step": self.step,
            "epoch": self.epoch,
            "metrics": obj(&self.metrics),
            "time_s": self.time_s,
        })
    }
}

/// Appends JSON objects, one per line, to a file (flushed after every record).
#[derive(Debug)]
pub struct JsonlLogger {
    path: PathBuf,
    out: BufWriter<File>,
}

impl JsonlLogger {
    /// Opens `path` for appending (a resumed run continues the same log), creating it and its
    /// parent folder.
    pub fn append(path: impl Into<PathBuf>) -> Result<Self> {
        let path = path.into();
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| TrainError::io(parent, e))?;
        }
        let f = OpenOptions::new().create(true).append(true).open(&path).map_err(|e| TrainError::io(&path, e))?;
        Ok(Self { path, out: BufWriter::new(f) })
    }

    /// The log file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one object as a line and flushes.
    pub fn write(&mut self, value: &Value) -> Result<()> {
        let line = serde_json::to_string(value).map_err(|e| TrainError::Json { path: self.path.clone(), source: e })?;
        writeln!(self.out, "{line}").map_err(|e| TrainError::io(&self.path, e))?;
        self.out.flush().map_err(|e| TrainError::io(&self.path, e))
    }
}

/// Reads every JSON object of a JSONL file (blank lines skipped; a truncated last line, as a
/// killed run may leave, is ignored).
pub fn read_jsonl(path: &Path) -> Result<Vec<Value>> {
    let f = File::open(path).map_err(|e| TrainError::io(path, e))?;
    let lines: Vec<String> = BufReader::new(f).lines().collect::<std::io::Result<_>>().map_err(|e| TrainError::io(path, e))?;
    let n = lines.len();
    let mut out = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<Value>(line) {
            Ok(v) => out.push(v),
            Err(_) if i + 1 == n => break,
            Err(e) => return Err(TrainError::Json { path: path.to_path_buf(), source: e }),
        }
    }
    Ok(out)
}
