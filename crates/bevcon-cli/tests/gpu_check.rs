//! The CPU half of `scripts/gpu_check.sh`: the same script a GPU machine runs, with `--cpu-only`
//! (the "device" run on the CPU too, so the two 20-step loss sequences must be bit-identical),
//! and its timing path on one small config. Checks the JSON report it writes.

mod common;

use common::*;
use serde_json::Value;
use std::process::Command;

#[test]
fn gpu_check_cpu_half_trains_compares_times_and_reports() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("check");
    let script = repo_root().join("scripts/gpu_check.sh");
    let o = Command::new("bash")
        .arg(&script)
        .args(["--cpu-only", "--bin", BIN, "--out", &s(&out), "--steps", "20"])
        .args(["--timing-configs", "configs/test/bevdet_e2e.yaml", "--timing-steps", "2", "--synth-size", "128x64"])
        .output()
        .unwrap();
    let text = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "gpu_check.sh --cpu-only failed:\n{text}");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("gpu_check.json")).unwrap()).unwrap();
    assert_eq!(report["mode"], "cpu-only");
    assert_eq!(report["ok"], true, "{report}");
    let la = &report["loss_agreement"];
    assert_eq!(la["ok"], true);
    assert_eq!(la["steps"], 20);
    assert_eq!(la["max_rel_diff"].as_f64().unwrap(), 0.0, "two CPU runs from one seed are bit-identical");
    let rows = la["rows"].as_array().unwrap();
    let totals: Vec<&Value> = rows.iter().filter(|r| r["term"] == "total").collect();
    assert_eq!(totals.len(), 20, "one total a step: {la}");
    assert!(totals.iter().all(|r| r["cpu"].as_f64().unwrap().is_finite() && r["ok"] == true));
    let timing = report["timing"].as_array().unwrap();
    assert_eq!(timing.len(), 1);
    assert_eq!(timing[0]["rc"], 0, "{}", timing[0]);
    assert_eq!(timing[0]["steps"], 2);
    assert!(timing[0]["mean_step_time_s_after_first"].as_f64().unwrap() > 0.0);
    // No GPU in CPU mode: GPU memory is null, not a made-up number.
    assert!(timing[0]["gpu_mem_peak_mib"].is_null());
}

#[test]
fn half_precision_on_the_cpu_is_refused_naming_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(&tmp.path().join("data")));
    for p in ["bf16", "f16"] {
        let o = Command::new(BIN)
            .args(["train", "--quiet", "--config", &cfg, "--set", &data, "--set", &format!("train.precision={p}"), "--out", &s(&tmp.path().join(p))])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success());
        assert!(err.contains("train.precision") && err.contains(p) && err.contains("cuda"), "{err}");
    }
    // An unknown precision is a config error too.
    let o = Command::new(BIN).args(["train", "--quiet", "--config", &cfg, "--set", "train.precision=fp8"]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("precision"), "{}", String::from_utf8_lossy(&o.stderr));
}
