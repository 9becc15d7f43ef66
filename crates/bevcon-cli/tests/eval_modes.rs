//! `bevcon eval` picks its mode from its flags and says what is missing.

use std::process::Command;

fn eval(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_bevcon")).arg("eval").args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn eval_without_results_or_checkpoint_names_both_modes() {
    let (ok, err) = eval(&["--out", "/tmp/never"]);
    assert!(!ok);
    assert!(err.contains("--results") && err.contains("--checkpoint"), "{err}");
}

#[test]
fn model_mode_needs_the_run_config_and_no_results_file() {
    let (ok, err) = eval(&["--checkpoint", "runs/x", "--out", "/tmp/never"]);
    assert!(!ok);
    assert!(err.contains("--config RUN.yaml"), "{err}");
    let (ok, err) = eval(&["--checkpoint", "runs/x", "--config", "c.yaml", "--results", "r.json", "--out", "/tmp/never"]);
    assert!(!ok);
    assert!(err.contains("drop --results"), "{err}");
}

#[test]
fn set_overrides_belong_to_the_model_mode() {
    let (ok, err) = eval(&["--results", "r.json", "--dataroot", "d", "--set", "a.b=1", "--out", "/tmp/never"]);
    assert!(!ok);
    assert!(err.contains("--set"), "{err}");
}
