//! Helpers shared by the CLI's end-to-end tests: the binary, the tiny e2e config and one
//! synthetic dataset kept across test runs.
#![allow(dead_code)] // each test binary uses its own part

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

pub const BIN: &str = env!("CARGO_BIN_EXE_bevcon");

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

pub fn e2e_config() -> PathBuf {
    repo_root().join("configs/test/bevformer_e2e.yaml")
}

/// A synthetic dataset kept in the target's temp folder across test runs under `name`
/// (same seed, same bytes): `setup` sets the synthesis parameters, `finish` may add files
/// before the folder is renamed into place (so a half-written dataset is never used).
pub fn cached_synth(name: &str, setup: impl FnOnce(&mut bevcon_synth::SynthConfig), finish: impl FnOnce(&Path)) -> PathBuf {
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    if root.join("v1.0-synth/sample.json").is_file() {
        return root;
    }
    let dir = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap().keep();
    let mut cfg = bevcon_synth::SynthConfig::new(dir.join("data"));
    setup(&mut cfg);
    bevcon_synth::generate(&cfg, &|_| {}).unwrap();
    finish(&dir.join("data"));
    if std::fs::rename(dir.join("data"), &root).is_err() {
        // another test process won the race: use its copy
        assert!(root.join("v1.0-synth/sample.json").is_file());
    }
    let _ = std::fs::remove_dir_all(&dir);
    root
}

/// One synthetic dataset for the tests that do not test synthesis itself (the config's
/// `data.synth` parameters: 2 scenes x 6 samples, 128x64), kept across test runs.
pub fn shared_dataroot() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        cached_synth(
            "bevcon-cli-train-e2e-synth-2x6-128x64-seed3",
            |cfg| {
                cfg.scenes = 2;
                cfg.samples_per_scene = 6;
                cfg.width = 128;
                cfg.height = 64;
                cfg.seed = 3;
                cfg.val_fraction = 0.5;
                cfg.jpeg_quality = 85;
            },
            |_| {},
        )
    })
}

pub fn bevcon(args: &[&str]) -> Output {
    bevcon_with_env(args, &[])
}

/// The binary with extra environment variables (e.g. `RAYON_NUM_THREADS`).
pub fn bevcon_with_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let out = Command::new(BIN).args(args).env("RUST_BACKTRACE", "0").envs(env.iter().copied()).output().unwrap();
    let env_s: String = env.iter().map(|(k, v)| format!("{k}={v} ")).collect();
    eprintln!("$ {env_s}bevcon {}\n--- stdout\n{}\n--- stderr\n{}", args.join(" "), String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

pub fn ok(args: &[&str]) -> Output {
    ok_with_env(args, &[])
}

/// [`ok`] with extra environment variables.
pub fn ok_with_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let out = bevcon_with_env(args, env);
    assert!(out.status.success(), "bevcon {} failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
    out
}

pub fn failing(args: &[&str]) -> String {
    let out = bevcon(args);
    assert!(!out.status.success(), "bevcon {} should have failed", args.join(" "));
    String::from_utf8_lossy(&out.stderr).to_string()
}

pub fn records(log: &Path, kind: &str) -> Vec<Value> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|v| v["kind"] == kind)
        .collect()
}

pub fn s(p: &Path) -> String {
    p.display().to_string()
}
