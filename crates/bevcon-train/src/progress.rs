//! Progress reporting: a trait the loop calls, a silent reporter, a collecting reporter and an
//! indicatif bar.

use crate::log::{TrainRecord, ValRecord};
use crate::trainer::TrainSummary;
use std::path::{Path, PathBuf};

/// What a run is about to do.
#[derive(Clone, Debug, PartialEq)]
pub struct RunInfo {
    /// Steps completed before this run (non-zero after a resume).
    pub start_step: u64,
    /// The run stops when this many steps are completed.
    pub stop_step: u64,
    /// Steps of the whole training.
    pub total_steps: u64,
    /// Batches per epoch.
    pub batches_per_epoch: u64,
}

/// Receives progress from [`crate::Trainer`]. Every method has an empty default.
pub trait Progress {
    /// The run starts.
    fn start(&mut self, _info: &RunInfo) {}
    /// A logged step finished.
    fn step(&mut self, _record: &TrainRecord) {}
    /// A validation finished.
    fn validation(&mut self, _record: &ValRecord) {}
    /// A checkpoint was written.
    fn checkpoint(&mut self, _path: &Path) {}
    /// The run finished.
    fn finish(&mut self, _summary: &TrainSummary) {}
}

/// Reports nothing.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoProgress;
impl Progress for NoProgress {}

/// Keeps every record (tests, notebooks).
#[derive(Debug, Default, Clone)]
pub struct CollectProgress {
    /// Training records, in order.
    pub steps: Vec<TrainRecord>,
    /// Validation records, in order.
    pub validations: Vec<ValRecord>,
    /// Checkpoints written, in order.
    pub checkpoints: Vec<PathBuf>,
}

impl Progress for CollectProgress {
    fn step(&mut self, r: &TrainRecord) {
        self.steps.push(r.clone());
    }
    fn validation(&mut self, r: &ValRecord) {
        self.validations.push(r.clone());
    }
    fn checkpoint(&mut self, p: &Path) {
        self.checkpoints.push(p.to_path_buf());
    }
}

/// An indicatif bar: step / total, epoch, every loss term, samples/s, elapsed and ETA;
/// validations and checkpoints are printed above the bar.
#[derive(Debug)]
pub struct IndicatifProgress {
    bar: indicatif::ProgressBar,
}

impl Default for IndicatifProgress {
    fn default() -> Self {
        Self::new()
    }
}

impl IndicatifProgress {
    /// A bar drawn on stderr.
    pub fn new() -> Self {
        Self::with_bar(indicatif::ProgressBar::new(0))
    }

    /// Uses a caller-made bar (e.g. hidden, or inside a `MultiProgress`).
    pub fn with_bar(bar: indicatif::ProgressBar) -> Self {
        let style = indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} ETA {eta_precise} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> ");
        bar.set_style(style);
        Self { bar }
    }

    /// The message shown after the bar for a record.
    pub fn message(r: &TrainRecord) -> String {
        let mut s = format!("ep {}", r.epoch);
        for (k, v) in &r.loss {
            s.push_str(&format!(" {k} {v:.4}"));
        }
        s.push_str(&format!(" | gn {:.2} | {:.1} samples/s", r.grad_norm, r.samples_per_s));
        s
    }
}

impl Progress for IndicatifProgress {
    fn start(&mut self, info: &RunInfo) {
        self.bar.set_length(info.stop_step);
        self.bar.set_position(info.start_step);
        self.bar.reset_eta();
    }
    fn step(&mut self, r: &TrainRecord) {
        self.bar.set_position(r.step);
        self.bar.set_message(Self::message(r));
    }
    fn validation(&mut self, r: &ValRecord) {
        let m: Vec<String> = r.metrics.iter().map(|(k, v)| format!("{k} {v:.4}")).collect();
        self.bar.println(format!("validation @ step {}: {}", r.step, m.join(", ")));
    }
    fn checkpoint(&mut self, p: &Path) {
        self.bar.println(format!("checkpoint {}", p.display()));
    }
    fn finish(&mut self, s: &TrainSummary) {
        self.bar.finish_with_message(format!("done: {} steps in {:.1} s", s.steps_this_run, s.time_s));
    }
}
