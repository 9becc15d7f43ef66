//! The training loop: exact resume, non-finite stops, logging, validation, hooks.

mod common;

use bevcon_train::{
    read_jsonl, AdamWConfig, Checkpoint, CheckpointConfig, CollectProgress, FnTask, GradClipConfig, LossTerms, NoProgress, ScheduleConfig, StepContext,
    TrainConfig, TrainError, Trainer, ValidationConfig, WarmupConfig,
};
use candle_core::Device;
use common::*;

/// 3 epochs x 8 batches, short warm-up, cosine, clipping that actually clips sometimes.
fn config() -> TrainConfig {
    TrainConfig {
        epochs: 3,
        optimizer: AdamWConfig { lr: 1e-2, ..Default::default() },
        schedule: ScheduleConfig { warmup: WarmupConfig { iters: 5, ratio: 1.0 / 3.0 }, ..Default::default() },
        grad_clip: Some(GradClipConfig { max_norm: 0.5 }),
        checkpoint: CheckpointConfig { every_n_steps: 4, keep_last: 2, at_end: true },
        log_every: 1,
        validation: ValidationConfig { every_n_steps: 0, every_epoch: true },
        micro_batches: 1,
        workers: 1,
        ..TrainConfig::default()
    }
}

fn trainer(vars_seed: u64, rng_seed: u64, cfg: TrainConfig) -> Trainer<MlpTask, SynthData> {
    let vars = mlp_vars(vars_seed);
    Trainer::new(cfg, vars.clone(), MlpTask::new(vars, rng_seed), SynthData::new(7)).unwrap()
}

fn loss_bits(p: &CollectProgress) -> Vec<Vec<(String, u64)>> {
    p.steps.iter().map(|r| r.loss.iter().map(|(k, v)| (k.clone(), v.to_bits())).collect()).collect()
}

#[test]
fn resumed_run_reproduces_the_uninterrupted_losses_bit_for_bit() {
    // Uninterrupted: 24 steps.
    let dir_a = tempfile::tempdir().unwrap();
    let mut a = trainer(1, 2, config()).with_checkpoint_dir(dir_a.path()).unwrap();
    let mut pa = CollectProgress::default();
    a.run(&mut pa).unwrap();
    assert_eq!(pa.steps.len(), 24);

    // Interrupted at step 11 (mid-epoch, not on a checkpoint boundary: the end checkpoint).
    let dir_b = tempfile::tempdir().unwrap();
    let mut b1 = trainer(1, 2, config()).with_checkpoint_dir(dir_b.path()).unwrap();
    let mut pb = CollectProgress::default();
    let s = b1.run_until(11, &mut pb).unwrap();
    assert_eq!(s.steps, 11);
    assert_eq!(b1.position(), (1, 3));
    drop(b1);

    // Fresh state: different initial weights and RNG seed, new data source; resume.
    let mut b2 = trainer(99, 98, config()).with_checkpoint_dir(dir_b.path()).unwrap();
    assert!(b2.resume_latest().unwrap());
    assert_eq!(b2.step(), 11);
    let s = b2.run(&mut pb).unwrap();
    assert_eq!((s.steps, s.steps_this_run), (24, 13));
    assert_eq!(pb.steps.len(), 24);
    assert_eq!(loss_bits(&pa), loss_bits(&pb));
    let lrs = |p: &CollectProgress| p.steps.iter().map(|r| r.lr.clone()).collect::<Vec<_>>();
    assert_eq!(lrs(&pa), lrs(&pb));
    let norms = |p: &CollectProgress| p.steps.iter().map(|r| r.grad_norm.to_bits()).collect::<Vec<_>>();
    assert_eq!(norms(&pa), norms(&pb));
    assert_eq!(var_bits(a.vars()), var_bits(b2.vars()));
    for (n, t) in &a.task().ema {
        assert_eq!(tensor_bits(t), tensor_bits(&b2.task().ema[n]), "ema {n}");
    }
    // Same final checkpoint content.
    let ca = Checkpoint::load(dir_a.path(), &Device::Cpu).unwrap();
    let cb = Checkpoint::load(dir_b.path(), &Device::Cpu).unwrap();
    assert_eq!((ca.step, ca.epoch, ca.step_in_epoch), (cb.step, cb.epoch, cb.step_in_epoch));
    for (k, p) in &ca.optimizer.params {
        assert_eq!(tensor_bits(&p.v), tensor_bits(&cb.optimizer.params[k].v));
    }
}

#[test]
fn resume_with_the_wrong_rng_state_diverges_so_the_equality_test_can_fail() {
    // Guard against a resume test that cannot fail: restoring everything but the RNG changes
    // the losses after the resume point.
    let dir = tempfile::tempdir().unwrap();
    let keep_all = TrainConfig { checkpoint: CheckpointConfig { keep_last: 0, ..config().checkpoint }, ..config() };
    let mut a = trainer(1, 2, keep_all).with_checkpoint_dir(dir.path()).unwrap();
    let mut pa = CollectProgress::default();
    a.run_until(11, &mut pa).unwrap();
    let mut straight = CollectProgress::default();
    a.run(&mut straight).unwrap();

    let mut b = trainer(1, 2, config());
    b.resume_from(&dir.path().join("step-0000000011")).unwrap();
    b.task_mut().rng = rand::SeedableRng::seed_from_u64(5);
    let mut pb = CollectProgress::default();
    b.run(&mut pb).unwrap();
    assert_ne!(loss_bits(&straight), loss_bits(&pb));
}

#[test]
fn seeded_runs_are_deterministic() {
    let mut p1 = CollectProgress::default();
    let mut p2 = CollectProgress::default();
    trainer(3, 4, config()).run(&mut p1).unwrap();
    trainer(3, 4, config()).run(&mut p2).unwrap();
    assert_eq!(loss_bits(&p1), loss_bits(&p2));
    // and they learn
    assert!(p1.steps.last().unwrap().loss[1].1 < p1.steps[0].loss[1].1);
}

#[test]
fn nan_loss_stops_with_typed_error_naming_step_and_term_and_keeps_last_good_checkpoint() {
    for term in ["mse", "l2"] {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("log.jsonl");
        let mut t = trainer(1, 2, config()).with_checkpoint_dir(dir.path().join("ck")).unwrap().with_log_file(&log).unwrap();
        t.task_mut().nan_at = Some(9);
        t.task_mut().nan_term = term;
        let err = t.run(&mut NoProgress).unwrap_err();
        match &err {
            TrainError::NonFiniteLoss { step, term: got, value, last_checkpoint } => {
                // The 10th step (index 9) failed: errors count steps from 1, as the log does
                // (issue 26).
                assert_eq!(*step, 10);
                assert_eq!(got, term);
                assert!(value.is_nan());
                assert_eq!(last_checkpoint.as_deref(), Some(dir.path().join("ck").join("step-0000000008").as_path()));
            }
            other => panic!("unexpected {other}"),
        }
        assert!(err.to_string().contains("at step 10 of the run (1 = the first)") && err.to_string().contains(term), "{err}");
        let recs = read_jsonl(&log).unwrap();
        let last = recs.last().unwrap();
        assert_eq!((last["kind"].as_str(), last["step"].as_u64()), (Some("error"), Some(9)));
        assert!(last["message"].as_str().unwrap().contains(term));
        assert_eq!(recs.iter().filter(|r| r["kind"] == "train").count(), 9);
        let ck_dir = dir.path().join("ck");
        // Stopped before the optimizer step: 9 steps done, weights finite.
        assert_eq!(t.step(), 9);
        for (_, v) in t.vars() {
            assert!(v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|x| x.is_finite()));
        }
        // The latest checkpoint is the last good one, it loads, and nothing newer was written.
        let steps: Vec<u64> = bevcon_train::checkpoint::list_checkpoints(&ck_dir).unwrap().into_iter().map(|(s, _)| s).collect();
        assert_eq!(steps, vec![4, 8]);
        let ck = Checkpoint::load(&ck_dir, &Device::Cpu).unwrap();
        assert_eq!(ck.step, 8);
        // Resuming from it trains on.
        let mut r = trainer(5, 6, config()).with_checkpoint_dir(&ck_dir).unwrap();
        assert!(r.resume_latest().unwrap());
        r.run_until(10, &mut NoProgress).unwrap();
    }
}

#[test]
fn non_finite_gradient_norm_stops_training() {
    let vars = mlp_vars(1);
    let v2 = vars.clone();
    // A finite loss with an infinite gradient: d/dw of w * 1e38 * 1e38 overflows in f32...
    // use sqrt at 0 instead: d sqrt(x)/dx = inf at x = 0.
    let task = FnTask::new(move |_b: &Batch, _c: &StepContext| {
        let w = get(&v2, "head.fc2.bias").as_tensor();
        let z = (w - w)?.sqrt()?.sum_all()?;
        Ok(LossTerms::new().with("sqrt0", z))
    });
    let mut t = Trainer::new(config(), vars, task, SynthData::new(1)).unwrap();
    let err = t.run(&mut NoProgress).unwrap_err();
    // the first step, counted from 1 as in the log (issue 26)
    assert!(matches!(err, TrainError::NonFiniteGradNorm { step: 1, .. }), "{err}");
}

#[test]
fn jsonl_log_has_one_object_per_step_with_lr_per_group_terms_grad_norm_and_speed() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("train.jsonl");
    let mut t = trainer(1, 2, config()).with_log_file(&log).unwrap();
    let mut p = CollectProgress::default();
    t.run(&mut p).unwrap();
    let recs = read_jsonl(&log).unwrap();
    let train: Vec<_> = recs.iter().filter(|r| r["kind"] == "train").collect();
    let val: Vec<_> = recs.iter().filter(|r| r["kind"] == "val").collect();
    assert_eq!(train.len(), 24);
    assert_eq!(val.len(), 3, "one validation per epoch");
    let r = train[9];
    assert_eq!(r["step"], 10);
    assert_eq!(r["epoch"], 1);
    assert_eq!(r["step_in_epoch"], 1);
    let keys: Vec<&String> = r["loss"].as_object().unwrap().keys().collect();
    assert_eq!(keys, ["total", "mse", "l2"]);
    let lr = r["lr"].as_object().unwrap();
    assert_eq!(lr.keys().collect::<Vec<_>>(), ["backbone", "backbone.no_decay", "default", "default.no_decay"]);
    assert_eq!(lr["backbone"].as_f64().unwrap(), lr["default"].as_f64().unwrap() * 0.1);
    assert_eq!(lr["default"].as_f64().unwrap(), t.schedule().lr(9));
    for k in ["grad_norm", "samples_per_s", "step_time_s", "time_s"] {
        assert!(r[k].as_f64().unwrap() >= 0.0, "{k}");
    }
    assert_eq!(r["samples"], 8);
    // Log-only values ride along under `extra`, not in the total.
    let l2 = r["loss"]["l2"].as_f64().unwrap();
    assert!((r["extra"]["l2.weighted"].as_f64().unwrap() - 0.01 * l2).abs() < 1e-9);
    assert_eq!(r["extra"].as_object().unwrap().len(), 1);
    // The log's values are exactly what the progress callback saw, and total = mse + 0.01 l2.
    let rec = &p.steps[9];
    assert_eq!(r["loss"]["mse"].as_f64().unwrap().to_bits(), rec.loss[1].1.to_bits());
    assert_eq!(r["grad_norm"].as_f64().unwrap().to_bits(), rec.grad_norm.to_bits());
    let (total, mse, l2) = (rec.loss[0].1, rec.loss[1].1, rec.loss[2].1);
    assert!((total - (mse + 0.01 * l2)).abs() < 1e-6 * total.abs().max(1.0));
    assert_eq!(val[0]["step"], 8);
    assert!(val[0]["metrics"]["w2_norm_sq"].as_f64().is_some());
}

#[test]
fn gradient_clipping_bounds_the_update_and_logs_the_pre_clip_norm() {
    let mut p = CollectProgress::default();
    let mut t = trainer(1, 2, TrainConfig { grad_clip: Some(GradClipConfig { max_norm: 1e-3 }), ..config() });
    t.run_until(1, &mut p).unwrap();
    assert!(p.steps[0].grad_norm > 1e-3, "the logged norm is the pre-clip one");
    // Same run without clipping gives a different first update.
    let mut q = trainer(1, 2, TrainConfig { grad_clip: None, ..config() });
    q.run_until(1, &mut NoProgress).unwrap();
    assert_ne!(var_bits(t.vars()), var_bits(q.vars()));
}

#[test]
fn post_step_hook_runs_after_every_optimizer_step_and_validation_is_scheduled() {
    let cfg = TrainConfig { validation: ValidationConfig { every_n_steps: 5, every_epoch: true }, ..config() };
    let mut t = trainer(1, 2, cfg);
    let mut p = CollectProgress::default();
    t.run(&mut p).unwrap();
    assert_eq!(t.task().after_steps, 24);
    let steps: Vec<u64> = p.validations.iter().map(|v| v.step).collect();
    assert_eq!(steps, vec![5, 8, 10, 15, 16, 20, 24]);
    // The EMA twin moved away from the initial weights and from the current ones.
    let init = mlp_vars(1);
    let ema = &t.task().ema["head.fc2.weight"];
    assert_ne!(tensor_bits(ema), tensor_bits(get(&init, "head.fc2.weight").as_tensor()));
    assert_ne!(tensor_bits(ema), tensor_bits(get(t.vars(), "head.fc2.weight").as_tensor()));
}

#[test]
fn checkpoints_every_n_steps_and_at_end_keep_the_last_k() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig { checkpoint: CheckpointConfig { every_n_steps: 5, keep_last: 2, at_end: true }, ..config() };
    let mut t = trainer(1, 2, cfg).with_checkpoint_dir(dir.path()).unwrap();
    let mut p = CollectProgress::default();
    t.run(&mut p).unwrap();
    let written: Vec<String> = p.checkpoints.iter().map(|c| c.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(written, ["step-0000000005", "step-0000000010", "step-0000000015", "step-0000000020", "step-0000000024"]);
    let kept: Vec<u64> = bevcon_train::checkpoint::list_checkpoints(dir.path()).unwrap().into_iter().map(|(s, _)| s).collect();
    assert_eq!(kept, vec![20, 24]);
    let ck = Checkpoint::load(dir.path(), &Device::Cpu).unwrap();
    assert_eq!((ck.step, ck.epoch, ck.step_in_epoch), (24, 3, 0));
    assert!(ck.extra.contains_key("ema"));
    assert!(ck.rng.contains_key("noise"));
}

#[test]
fn config_text_is_stored_and_config_rejects_unknown_fields() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = trainer(1, 2, config()).with_checkpoint_dir(dir.path()).unwrap().with_config_text("resolved: yes");
    t.run_until(2, &mut NoProgress).unwrap();
    assert_eq!(Checkpoint::load(dir.path(), &Device::Cpu).unwrap().config_text, "resolved: yes");
    let c: TrainConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(c, TrainConfig::default());
    assert_eq!(c.grad_clip, Some(GradClipConfig { max_norm: 35.0 }));
    let c: TrainConfig = serde_json::from_str(r#"{"grad_clip": null, "epochs": 2}"#).unwrap();
    assert_eq!((c.grad_clip, c.epochs), (None, 2));
    assert!(serde_json::from_str::<TrainConfig>(r#"{"epoch": 2}"#).is_err());
    assert!(serde_json::from_str::<TrainConfig>(r#"{"checkpoint": {"every": 2}}"#).is_err());
}

#[test]
fn a_task_that_does_not_restore_extra_state_refuses_a_checkpoint_that_has_it() {
    let dir = tempfile::tempdir().unwrap();
    trainer(1, 2, config()).with_checkpoint_dir(dir.path()).unwrap().run_until(2, &mut NoProgress).unwrap();
    let vars = mlp_vars(1);
    let v2 = vars.clone();
    let task = FnTask::new(move |b: &Batch, _c: &StepContext| Ok(LossTerms::new().with("mse", (forward(&v2, &b.x)? - &b.y)?.sqr()?.mean_all()?)));
    let mut t = Trainer::new(config(), vars, task, SynthData::new(7)).unwrap();
    let e = t.resume_from(dir.path()).unwrap_err();
    assert!(matches!(e, TrainError::User { what: "load_extra_state", .. }), "{e}");
}

#[test]
fn empty_or_non_scalar_loss_terms_are_typed_errors() {
    let vars = mlp_vars(1);
    let task = FnTask::new(|_b: &Batch, _c: &StepContext| Ok(LossTerms::new()));
    let mut t = Trainer::new(config(), vars.clone(), task, SynthData::new(7)).unwrap();
    assert!(matches!(t.run(&mut NoProgress), Err(TrainError::NoLossTerms { step: 1 })));
    let v2 = vars.clone();
    let task = FnTask::new(move |b: &Batch, _c: &StepContext| Ok(LossTerms::new().with("per_sample", (forward(&v2, &b.x)? - &b.y)?)));
    let mut t = Trainer::new(config(), vars, task, SynthData::new(7)).unwrap();
    assert!(matches!(t.run(&mut NoProgress), Err(TrainError::NonScalarLoss { step: 1, .. })));
}

const RESUME_DIR_ENV: &str = "BEVCON_TRAIN_RESUME_DIR";

/// Not a test by itself: the first half of
/// `resume_in_a_new_process_reproduces_the_uninterrupted_losses_bit_for_bit`, run as a child
/// process (this test binary with `--ignored --exact`).
#[test]
#[ignore = "helper process, run by resume_in_a_new_process_reproduces_the_uninterrupted_losses_bit_for_bit"]
fn resume_child_first_half() {
    // Without the parent's folder (e.g. `--include-ignored`) there is nothing to do.
    let Ok(dir) = std::env::var(RESUME_DIR_ENV) else { return };
    let dir = std::path::PathBuf::from(dir);
    let mut t = trainer(1, 2, config()).with_checkpoint_dir(dir.join("ck")).unwrap().with_log_file(dir.join("log.jsonl")).unwrap();
    t.run_until(13, &mut NoProgress).unwrap();
}

#[test]
fn resume_in_a_new_process_reproduces_the_uninterrupted_losses_bit_for_bit() {
    let mut straight = CollectProgress::default();
    trainer(1, 2, config()).run(&mut straight).unwrap();

    let dir = tempfile::tempdir().unwrap();
    let status = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "resume_child_first_half", "--ignored", "--test-threads=1"])
        .env(RESUME_DIR_ENV, dir.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());

    let mut t = trainer(42, 43, config()).with_checkpoint_dir(dir.path().join("ck")).unwrap().with_log_file(dir.path().join("log.jsonl")).unwrap();
    assert!(t.resume_latest().unwrap());
    assert_eq!(t.step(), 13);
    t.run(&mut NoProgress).unwrap();

    // The log now holds the child's 13 steps and this process's 11, exactly (float_roundtrip).
    let recs: Vec<_> = read_jsonl(&dir.path().join("log.jsonl")).unwrap().into_iter().filter(|r| r["kind"] == "train").collect();
    assert_eq!(recs.len(), 24);
    for (r, s) in recs.iter().zip(&straight.steps) {
        assert_eq!(r["step"].as_u64(), Some(s.step));
        for (k, v) in &s.loss {
            assert_eq!(r["loss"][k].as_f64().unwrap().to_bits(), v.to_bits(), "step {} term {k}", s.step);
        }
        assert_eq!(r["grad_norm"].as_f64().unwrap().to_bits(), s.grad_norm.to_bits());
    }
}

#[test]
fn resume_from_a_mismatching_checkpoint_fails_without_changing_the_weights() {
    let dir = tempfile::tempdir().unwrap();
    trainer(1, 2, config()).with_checkpoint_dir(dir.path()).unwrap().run_until(3, &mut NoProgress).unwrap();
    let mut vars = mlp_vars(9);
    vars.push(("head.extra".to_string(), candle_core::Var::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap()));
    let before = var_bits(&vars);
    let mut t = Trainer::new(config(), vars.clone(), MlpTask::new(vars.clone(), 1), SynthData::new(7)).unwrap();
    let e = t.resume_from(dir.path()).unwrap_err();
    assert!(matches!(e, TrainError::OptimizerState(_)), "{e}");
    assert_eq!(var_bits(&vars), before);
    assert_eq!(t.step(), 0);
}
