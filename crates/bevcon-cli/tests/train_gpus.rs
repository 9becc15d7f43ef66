//! `bevcon train --gpus N` through the binary, without a GPU (issue 27): the flag is validated
//! before any work (N = 0; N > 1 without the `nccl` feature; a launcher's rank variables
//! already set: each error names the flag), `--gpus 1` is `train.device=cuda:0` in this
//! process, and without the flag a launcher's variables still make the process a rank. The
//! ranks' plan and their supervision (kill on failure) are unit tests of `run::launch`.

mod common;

use common::*;
use std::process::{Command, Output};

/// The launcher variables the binary reads; removed from the tests' own environment.
const LAUNCHER_VARS: [&str; 6] = ["RANK", "WORLD_SIZE", "LOCAL_RANK", "SLURM_PROCID", "SLURM_NTASKS", "SLURM_LOCALID"];

/// `bevcon train --quiet --config E2E --out TMP/run --set data.dataroot=TMP/data` + `extra`,
/// with `env` and none of the launcher's variables otherwise: (output, stderr, TMP).
fn train(extra: &[&str], env: &[(&str, &str)]) -> (Output, String, tempfile::TempDir) {
    let tmp = tempfile::tempdir().unwrap();
    let (cfg, out) = (s(&e2e_config()), s(&tmp.path().join("run")));
    let data = format!("data.dataroot={}", s(&tmp.path().join("data")));
    let mut cmd = Command::new(BIN);
    cmd.args(["train", "--quiet", "--config", &cfg, "--out", &out, "--set", &data]).args(extra).env("RUST_BACKTRACE", "0");
    for k in LAUNCHER_VARS {
        cmd.env_remove(k);
    }
    let o = cmd.envs(env.iter().copied()).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    eprintln!("$ bevcon train {extra:?} {env:?}\n--- stderr\n{err}");
    (o, err, tmp)
}

/// Nothing was started: no run folder, no dataset synthesised.
fn nothing_written(tmp: &tempfile::TempDir) {
    assert!(!tmp.path().join("run").exists(), "a run folder was made");
    assert!(!tmp.path().join("data").exists(), "a dataset was made");
}

#[test]
fn gpus_0_is_refused_naming_the_flag() {
    let (o, err, tmp) = train(&["--gpus", "0"], &[]);
    assert!(!o.status.success());
    assert!(err.contains("--gpus 0: the number of GPUs must be at least 1"), "{err}");
    nothing_written(&tmp);
}

#[test]
fn several_gpus_without_the_nccl_feature_say_how_to_build_it() {
    if cfg!(feature = "nccl") {
        return; // this binary has it: the check does not apply
    }
    let (o, err, tmp) = train(&["--gpus", "2"], &[]);
    assert!(!o.status.success());
    assert!(err.contains("--gpus 2: several GPUs need NCCL") && err.contains("without the `nccl` feature") && err.contains("scripts/cuda_build.sh --nccl"), "{err}");
    nothing_written(&tmp);
}

#[test]
fn gpus_under_a_launcher_is_refused_one_or_the_other() {
    for n in ["1", "2"] {
        let (o, err, tmp) = train(&["--gpus", n], &[("RANK", "1"), ("WORLD_SIZE", "2"), ("LOCAL_RANK", "1")]);
        assert!(!o.status.success());
        assert!(err.contains(&format!("--gpus {n} starts its own ranks")) && err.contains("RANK=1, WORLD_SIZE=2, LOCAL_RANK=1") && err.contains("one or the other"), "{err}");
        nothing_written(&tmp);
    }
    // srun with several tasks too.
    let (o, err, _tmp) = train(&["--gpus=2"], &[("SLURM_NTASKS", "4"), ("SLURM_PROCID", "0")]);
    assert!(!o.status.success());
    assert!(err.contains("SLURM_PROCID=0, SLURM_NTASKS=4"), "{err}");
}

#[test]
fn gpus_1_trains_here_on_cuda_0() {
    if cfg!(feature = "cuda") {
        return; // a CUDA build would start training on the GPU
    }
    let (o, err, tmp) = train(&["--gpus", "1"], &[]);
    assert!(!o.status.success());
    // The device `--set train.device=cuda:0` gives, refused by this CPU build before any data.
    assert!(err.contains("train.device `cuda:0`: this binary was built without the `cuda` feature"), "{err}");
    assert!(!tmp.path().join("data").exists(), "a dataset was made");
    // The same as the explicit override.
    let (_, explicit, _tmp) = train(&["--set", "train.device=cuda:0"], &[]);
    assert_eq!(err, explicit);
}

#[test]
fn without_gpus_a_launchers_variables_still_make_this_process_a_rank() {
    let (o, err, tmp) = train(&[], &[("RANK", "1"), ("WORLD_SIZE", "2")]);
    assert!(!o.status.success());
    // Today's launcher path: rank 1 of 2 refuses the config's CPU device, naming its GPU.
    assert!(err.contains("train.device `cpu`: a run of 2 ranks") && err.contains("rank 1 takes cuda:1"), "{err}");
    nothing_written(&tmp);
}

#[test]
fn gpus_2_runs_two_ranks_of_this_command_each_on_its_device_and_names_the_failed_rank() {
    if cfg!(feature = "cuda") {
        return; // a CUDA build's ranks would go on to the GPUs
    }
    // This CPU build's ranks both stop on their device (`cuda:i` needs the `cuda` feature),
    // before NCCL: the check that they got the command line without --gpus, their rank
    // variables and their device.
    let tmp = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(tmp.path().join("run")).unwrap();
    std::fs::write(tmp.path().join("run/nccl_id"), "an earlier launch's id\nold\n").unwrap();
    let (cfg, out) = (s(&e2e_config()), s(&tmp.path().join("run")));
    let data = format!("data.dataroot={}", s(&tmp.path().join("data")));
    let mut cmd = Command::new(BIN);
    cmd.args(["train", "--gpus", "2", "--quiet", "--config", &cfg, "--out", &out, "--set", &data]).env("RUST_BACKTRACE", "0");
    for k in LAUNCHER_VARS {
        cmd.env_remove(k);
    }
    let t = std::time::Instant::now();
    let o = cmd.env("BEVCON_TEST_GPUS_WITHOUT_NCCL", "1").output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    eprintln!("--- stderr\n{err}");
    assert!(!o.status.success());
    assert!(t.elapsed() < std::time::Duration::from_secs(60));
    // Rank 0 on the terminal as it is, rank 1's lines prefixed whole; each its own device of a
    // run of 2. (Rank 0 writes its error in pieces straight to the shared stderr, so the two
    // may share a line: `Error: [rank 1] Error: ...cuda:1...\n...cuda:0...`.)
    let why = "this binary was built without the `cuda` feature (cargo build -p bevcon-cli --features cuda)";
    assert!(err.contains(&format!("[rank 1] Error: train.device `cuda:1`: {why}\n")), "{err}");
    assert_eq!(err.matches(&format!("train.device `cuda:0`: {why}\n")).count(), 1, "{err}");
    assert!(!err.contains("[rank 1] Error: train.device `cuda:0`") && !err.contains("[rank 0]"), "{err}");
    // The parent names the failed ranks and their status (the second fails within the grace
    // the parent gives the others once one has failed).
    assert!(err.contains("Error: bevcon train --gpus 2\n\nCaused by:\n"), "{err}");
    let cause = err.lines().last().unwrap().trim();
    let (r0, r1) = ("rank 0 exited with exit status: 1", "rank 1 exited with exit status: 1");
    assert!(cause == format!("{r0}; {r1}") || cause == format!("{r1}; {r0}"), "{err}");
    // The stale id is gone, and nothing else was written.
    assert!(!tmp.path().join("run/nccl_id").exists());
    assert_eq!(std::fs::read_dir(tmp.path().join("run")).unwrap().count(), 0);
    assert!(!tmp.path().join("data").exists());
}
