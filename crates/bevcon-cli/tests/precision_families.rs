//! Issue 27: `train.precision: bf16 | f16` end to end in the three detector families, through
//! the binary, on the CPU under the test-only `BEVCON_TEST_HALF_ON_CPU=1` (users get
//! `train.precision`'s error there, tested last). For each family's tiny e2e config (BEVCon on,
//! so the EMA twin and the contrast heads run in half precision too):
//!
//! - two steps in `f32`, `bf16` and `f16` from one seed: every loss term of step 1 finite and
//!   within [`BF16_TOL`] / [`F16_TOL`] of the f32 run's (the models start from the same weights:
//!   half-precision initialisations are the f32 draws rounded); the f16 steps applied (a small
//!   initial loss scale: [`F16_SETS`]); the checkpoints' tensors (model and EMA twin) f32.
//!   These runs evaluate the image backbone's BatchNorms with their running statistics
//!   (`norm_eval`, the comparison config [`compare_sets`]): with batch statistics the untrained
//!   tiny R50 (stage 4 normalises 48 values a channel) amplifies any perturbation about threefold
//!   a stage (an f32 run with its input perturbed by 0.3 % differs by 19 % at C5), so its step-1
//!   losses would measure that chaos, not the arithmetic (BEVDet's heatmap terms differ by up
//!   to 45 % in bf16 and 16 % in f16 there, the contrast terms of the other families by 4-10 %);
//! - one bf16 step with the config's training-mode BatchNorms: every running mean and
//!   variance of the checkpoint (model and EMA twin) moved from its initial 0 / 1. This is what
//!   catches statistics built in the compute dtype: the engine gives every compute-dtype
//!   variable an f32 master, casts the masters back after each optimizer step (overwriting a
//!   half-precision statistic's update) and checkpoints the masters (the initial values);
//! - `bevcon eval --checkpoint` of that bf16 run: inference in bf16 under the test variable
//!   (as on CUDA), in f32 without it (the CPU rule).
//!
//! Measured at step 1 (2 CPU threads): bf16 within 2.6 % (BEVDet's `center.hm.t2`; BEVFormer
//! and Sparse4D within 0.4 %), f16 within 0.25 % (Sparse4D's `depth`), about 8x less, as the
//! mantissas (8 vs 11 bits). The tolerances leave about 2.3x / 4x of margin; losses taken in bf16
//! (before this issue) were off by up to 4.8 % (BEVFormer's `d0.bbox`).

mod common;

use common::*;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

/// The test-only variable that lets the CLI run bf16 / f16 on the CPU.
const HALF_ENV: &str = "BEVCON_TEST_HALF_ON_CPU";

/// Relative tolerance of a bf16 run's step-1 loss terms to the f32 run's.
const BF16_TOL: f64 = 0.06;

/// Relative tolerance of an f16 run's step-1 loss terms to the f32 run's.
const F16_TOL: f64 = 0.01;

/// f16 runs start at a loss scale of 16: the default 65536 overflows these untrained models'
/// f16 gradients at the first steps (BEVDet's already at 256), and the scaler would skip them
/// (its correct behaviour, tested in bevcon-train), leaving the f16 weights untouched.
const F16_SETS: &[&str] = &["train.loss_scale.init_scale=16"];

/// The config of the comparison runs: the image backbone's BatchNorms in evaluation mode (see
/// the module doc).
fn compare_sets(family: &str) -> Vec<String> {
    vec![format!("model.{family}.img_backbone.norm.norm_eval=true")]
}

/// A training run of `family`'s e2e config in `precision` for `steps` steps into `out` (no
/// validation, no final evaluation).
fn train(family: &str, precision: &str, steps: u64, sets: &[String], out: &Path) {
    let cfg = s(&repo_root().join(format!("configs/test/{family}_e2e.yaml")));
    let mut all = vec![
        format!("data.dataroot={}", s(shared_dataroot())),
        format!("train.precision={precision}"),
        format!("train.max_steps={steps}"),
        "train.final_eval=false".to_string(),
        "train.validation.every_n_steps=0".to_string(),
    ];
    all.extend(sets.iter().cloned());
    if precision == "f16" {
        all.extend(F16_SETS.iter().map(|x| x.to_string()));
    }
    let out = s(out);
    let mut args = vec!["train", "--quiet", "--config", &cfg, "--out", &out];
    for x in &all {
        args.extend(["--set", x.as_str()]);
    }
    ok_with_env(&args, &[(HALF_ENV, "1")]);
}

/// The loss terms of a run's training step `step` (1 = the first).
fn losses(run: &Path, step: usize) -> BTreeMap<String, f64> {
    let r = &records(&run.join("train.jsonl"), "train")[step - 1];
    r["loss"].as_object().unwrap().iter().map(|(k, v)| (k.clone(), v.as_f64().unwrap_or(f64::NAN))).collect()
}

/// The tensors of a safetensors file: name -> (dtype, f32 values when the dtype is F32).
fn tensors(path: &Path) -> BTreeMap<String, (safetensors::Dtype, Vec<f32>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(name, t)| {
            let vals = if t.dtype() == safetensors::Dtype::F32 { t.data().chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect() } else { Vec::new() };
            (name, (t.dtype(), vals))
        })
        .collect()
}

/// The last checkpoint's model and EMA twin files of a run.
fn checkpoint_files(run: &Path) -> [std::path::PathBuf; 2] {
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    let ck = run.join("checkpoints").join(latest.trim());
    [ck.join("model.safetensors"), ck.join("extra.ema.safetensors")]
}

/// Every tensor of the run's last checkpoint (model and EMA twin) is f32.
fn assert_f32_checkpoint(run: &Path, what: &str) {
    for f in checkpoint_files(run) {
        let t = tensors(&f);
        assert!(!t.is_empty(), "{}", f.display());
        let other: Vec<String> = t.iter().filter(|(_, (d, _))| *d != safetensors::Dtype::F32).map(|(n, (d, _))| format!("{n}: {d:?}")).collect();
        assert!(other.is_empty(), "{what}: {} holds non-f32 tensors: {other:?}", f.display());
    }
}

/// Every BatchNorm running mean of the run's last checkpoint (model and EMA twin) has moved
/// from 0 and every running variance from 1; returns how many statistics were checked.
fn assert_statistics_moved(run: &Path, what: &str) -> usize {
    let mut checked = 0;
    for f in checkpoint_files(run) {
        let t = tensors(&f);
        let mut still = Vec::new();
        for (name, (_, v)) in &t {
            let init = if name.ends_with(".running_mean") {
                0.0
            } else if name.ends_with(".running_var") {
                1.0
            } else {
                continue;
            };
            checked += 1;
            if v.iter().all(|x| *x == init) {
                still.push(name.clone());
            }
        }
        assert!(still.is_empty(), "{what}: {} BatchNorm statistics of {} never moved from their initial values: {still:?}", still.len(), f.display());
    }
    checked
}

/// The first step's loss terms of a half-precision run against the f32 run's.
fn assert_step1_close(f32_run: &BTreeMap<String, f64>, half: &BTreeMap<String, f64>, tol: f64, what: &str) {
    assert_eq!(f32_run.keys().collect::<Vec<_>>(), half.keys().collect::<Vec<_>>(), "{what}: the loss terms differ");
    for (k, &want) in f32_run {
        let got = half[k];
        assert!(got.is_finite() && want.is_finite(), "{what}: `{k}` = {got} (f32: {want})");
        // terms that are 0 in f32 (Sparse4D's gated regression at step 1) must stay near 0
        assert!((got - want).abs() <= tol * want.abs().max(1e-2), "{what}: step 1 `{k}` = {got}, f32 {want} (relative tolerance {tol})");
    }
}

/// The run's f16 steps were applied (no overflow skipped them), at the loss scale of
/// [`F16_SETS`].
fn assert_f16_steps_applied(run: &Path, what: &str) {
    for r in records(&run.join("train.jsonl"), "train") {
        assert_eq!(r["extra"]["skipped_step"].as_f64(), Some(0.0), "{what}: {r}");
        assert_eq!(r["extra"]["loss_scale"].as_f64(), Some(16.0), "{what}: {r}");
    }
}

/// `bevcon eval --checkpoint` of a run, with or without the test variable; returns its NDS.
fn eval_checkpoint(run: &Path, out: &Path, half_on_cpu: bool) -> f64 {
    let resolved = s(&run.join("config.yaml"));
    let (r, o) = (s(run), s(out));
    let args = ["eval", "--quiet", "--config", resolved.as_str(), "--checkpoint", r.as_str(), "--out", o.as_str()];
    let env: &[(&str, &str)] = if half_on_cpu { &[(HALF_ENV, "1")] } else { &[(HALF_ENV, "0")] };
    ok_with_env(&args, env);
    let m: Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let nds = m["nds"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&nds), "{m}");
    nds
}

/// The whole check for one family (see the module doc); `eval_in_f32` also evaluates the bf16
/// run without the test variable (f32 inference).
fn family(name: &str, eval_in_f32: bool) {
    let tmp = tempfile::tempdir().unwrap();
    let run = |p: &str| tmp.path().join(format!("{name}_{p}"));
    let cmp = compare_sets(name);
    for p in ["f32", "bf16", "f16"] {
        train(name, p, 2, &cmp, &run(p));
    }
    let base = losses(&run("f32"), 1);
    assert!(base.len() >= 5 && base.keys().any(|k| k.starts_with("ins.")) && base.keys().any(|k| k.starts_with("pers.")), "{name}: BEVCon's terms missing: {base:?}");
    assert_step1_close(&base, &losses(&run("bf16"), 1), BF16_TOL, &format!("{name} bf16"));
    assert_step1_close(&base, &losses(&run("f16"), 1), F16_TOL, &format!("{name} f16"));
    assert_f16_steps_applied(&run("f16"), name);
    for p in ["bf16", "f16"] {
        assert_f32_checkpoint(&run(p), &format!("{name} {p}"));
        assert!(losses(&run(p), 2).values().all(|v| v.is_finite()), "{name} {p} step 2: {:?}", losses(&run(p), 2));
    }
    // the config's training-mode BatchNorms, one bf16 step
    let bn = run("bf16_bn");
    train(name, "bf16", 1, &[], &bn);
    assert_f32_checkpoint(&bn, &format!("{name} bf16 (training-mode BatchNorm)"));
    let n = assert_statistics_moved(&bn, &format!("{name} bf16"));
    assert!(n >= 20, "{name}: only {n} BatchNorm statistics in the checkpoint");
    eval_checkpoint(&bn, &tmp.path().join("eval_bf16"), true);
    if eval_in_f32 {
        eval_checkpoint(&bn, &tmp.path().join("eval_f32"), false);
    }
}

#[cfg(feature = "bevformer")]
#[test]
fn bevformer_trains_in_bf16_and_f16_like_f32_with_f32_checkpoints_and_statistics_issue_27() {
    family("bevformer", true);
}

#[cfg(feature = "bevdet")]
#[test]
fn bevdet_trains_in_bf16_and_f16_like_f32_with_f32_checkpoints_and_statistics_issue_27() {
    family("bevdet", false);
}

#[cfg(feature = "sparse4d")]
#[test]
fn sparse4d_trains_in_bf16_and_f16_like_f32_with_f32_checkpoints_and_statistics_issue_27() {
    family("sparse4d", false);
}

/// Without the test variable the CLI refuses bf16 on the CPU before any work, naming the key.
#[cfg(feature = "bevformer")]
#[test]
fn bf16_on_the_cpu_is_refused_naming_train_precision_without_the_test_variable() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let o = Command::new(BIN)
        .args(["train", "--quiet", "--config", &cfg, "--set", &data, "--set", "train.precision=bf16", "--out", &s(&out)])
        .env_remove(HALF_ENV)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "bf16 on the CPU was accepted: {err}");
    assert!(err.contains("train.precision") && err.contains("bf16") && err.contains("CUDA"), "{err}");
    assert!(!out.exists(), "the run folder was created");
}
