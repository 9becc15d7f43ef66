//! `bevcon`: the command line of the bevcon toolkit.
//!
//! Flags are parsed by clap into raw argument structs, then each subcommand validates them into
//! typed values before any work starts.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod cmd;
mod config;
mod run;

/// Camera-only BEV 3D detection on nuScenes, with BEVCon contrastive learning.
#[derive(Parser, Debug)]
#[command(name = "bevcon", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Dataset tools: synthesise, check, inspect, render.
    #[command(subcommand)]
    Data(DataCommand),
    /// Evaluate a nuScenes detection results file (detection_cvpr_2019), like the devkit.
    Eval(cmd::eval::EvalArgs),
    /// Draw a results file's predictions beside the ground truth (six cameras + BEV), marking
    /// true positives, false positives and misses.
    Render(cmd::render::PredRenderArgs),
    /// Benchmarks of bevcon's own pipeline pieces.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Train a detector (with BEVCon when bevcon.enabled) from a run config, then evaluate it.
    Train(cmd::train::TrainArgs),
    /// Run a trained detector on a split and write a nuScenes results file.
    Predict(cmd::predict::PredictArgs),
    /// Train every variant of a variants file for every seed, evaluate, and tabulate mean ± std.
    Ablate(cmd::ablate::AblateArgs),
    /// Compare the gradients of the detection and contrast losses per parameter group (norms, cosines).
    Grads(cmd::grads::GradsArgs),
}

#[derive(Subcommand, Debug)]
enum DataCommand {
    /// Write a synthetic dataset in the real nuScenes format.
    Synth(cmd::synth::SynthArgs),
    /// Walk a dataset and report every problem (exit status 1 if any).
    Check(cmd::data::CheckArgs),
    /// Counts per split, class and attribute histograms, distance/visibility statistics.
    Info(cmd::data::InfoArgs),
    /// Render one sample: six cameras with projected boxes and a BEV panel, as one PNG.
    Render(cmd::render::RenderArgs),
    /// Dump every annotation's velocity and per-camera projection as JSON (for devkit checks).
    DumpAnnotations(cmd::data::DumpArgs),
    /// k-means anchors of a split's boxes for the Sparse4D family, as a [K, 11] float32 .npy file.
    Anchors(cmd::data::AnchorsArgs),
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Index build and cache load time and peak memory.
    Index(cmd::data::BenchIndexArgs),
    /// Loader throughput: JPEG decode + augmentation + contrastive pair, samples per second.
    Loader(cmd::render::BenchLoaderArgs),
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Data(DataCommand::Synth(a)) => cmd::synth::run(a),
        Command::Data(DataCommand::Check(a)) => cmd::data::check(a),
        Command::Data(DataCommand::Info(a)) => cmd::data::info(a),
        Command::Data(DataCommand::Render(a)) => cmd::render::render(a),
        Command::Data(DataCommand::DumpAnnotations(a)) => cmd::data::dump_annotations(a),
        Command::Data(DataCommand::Anchors(a)) => cmd::data::anchors(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Render(a) => cmd::render::render_predictions(a),
        Command::Bench(BenchCommand::Index(a)) => cmd::data::bench_index(a),
        Command::Bench(BenchCommand::Loader(a)) => cmd::render::bench_loader(a),
        Command::Train(a) => cmd::train::run(a),
        Command::Predict(a) => cmd::predict::run(a),
        Command::Ablate(a) => cmd::ablate::run(a),
        Command::Grads(a) => cmd::grads::run(a),
    }
}
