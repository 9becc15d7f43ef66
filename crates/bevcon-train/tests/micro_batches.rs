//! Micro-batches (several data batches per optimizer step) and workers (those micro-batches on
//! several threads at once): the step is the mean of its batches, two workers give the serial
//! run's bits (this model's ops do not split by thread count), and resume stays exact.

mod common;

use bevcon_train::{
    AdamWConfig, CheckpointConfig, CollectProgress, DataSource, FnTask, GradClipConfig, LossTerms, ScheduleConfig, StepContext, TrainConfig, TrainError,
    Trainer, ValidationConfig, WarmupConfig,
};
use candle_core::{DType, Tensor};
use common::*;

/// 3 epochs of 8 batches, two batches a step: 12 steps.
fn config(micro_batches: usize, workers: usize) -> TrainConfig {
    TrainConfig {
        epochs: 3,
        optimizer: AdamWConfig { lr: 1e-2, ..Default::default() },
        schedule: ScheduleConfig { warmup: WarmupConfig { iters: 3, ratio: 1.0 / 3.0 }, ..Default::default() },
        grad_clip: Some(GradClipConfig { max_norm: 0.5 }),
        checkpoint: CheckpointConfig { every_n_steps: 4, keep_last: 0, at_end: true },
        log_every: 1,
        validation: ValidationConfig { every_n_steps: 0, every_epoch: false },
        micro_batches,
        workers,
        ..TrainConfig::default()
    }
}

fn trainer(cfg: TrainConfig) -> Trainer<MlpTask, SynthData> {
    let vars = mlp_vars(1);
    Trainer::new(cfg, vars.clone(), MlpTask::new(vars, 2), SynthData::new(7)).unwrap()
}

fn bits(p: &CollectProgress) -> Vec<(Vec<(String, u64)>, u64, Vec<(String, u64)>)> {
    p.steps
        .iter()
        .map(|r| {
            let loss = r.loss.iter().map(|(k, v)| (k.clone(), v.to_bits())).collect();
            let extra = r.extra.iter().map(|(k, v)| (k.clone(), v.to_bits())).collect();
            (loss, r.grad_norm.to_bits(), extra)
        })
        .collect()
}

#[test]
fn two_workers_give_the_serial_micro_batches_bit_for_bit() {
    let mut serial = trainer(config(2, 1));
    let mut ps = CollectProgress::default();
    serial.run(&mut ps).unwrap();
    let mut parallel = trainer(config(2, 2));
    let mut pp = CollectProgress::default();
    parallel.run(&mut pp).unwrap();
    assert_eq!(ps.steps.len(), 12, "an epoch of 8 batches is 4 steps of 2");
    assert_eq!(bits(&ps), bits(&pp));
    assert_eq!(var_bits(serial.vars()), var_bits(parallel.vars()));
    for (n, t) in &serial.task().ema {
        assert_eq!(tensor_bits(t), tensor_bits(&parallel.task().ema[n]), "ema {n}");
    }
    // Two batches of 8 a step, and the run learns.
    assert!(ps.steps.iter().all(|r| r.samples == 16));
    let epoch_mse = |e: usize| ps.steps[4 * e..4 * e + 4].iter().map(|r| r.loss[1].1).sum::<f64>();
    assert!(epoch_mse(2) < epoch_mse(0), "{} vs {}", epoch_mse(2), epoch_mse(0));
    // ... and a step of two batches is not a step of one: the runs differ.
    let mut single = trainer(TrainConfig { epochs: 3, ..config(1, 1) });
    let mut p1 = CollectProgress::default();
    single.run(&mut p1).unwrap();
    assert_eq!(p1.steps.len(), 24);
    assert_ne!(var_bits(single.vars()), var_bits(serial.vars()));
}

#[test]
fn a_step_of_two_micro_batches_has_their_mean_loss_and_mean_gradient() {
    // A deterministic loss (no noise), no clipping: the first step's logged loss and gradient
    // norm against the two batches computed by hand.
    let vars = mlp_vars(3);
    let loss_of = |vars: &[(String, candle_core::Var)], b: &Batch| (forward(vars, &b.x)? - &b.y)?.sqr()?.mean_all();
    let mut data = SynthData::new(7);
    data.seek(0, 0).unwrap();
    let (b0, b1) = (data.next_batch().unwrap(), data.next_batch().unwrap());
    let (l0, l1) = (loss_of(&vars, &b0).unwrap(), loss_of(&vars, &b1).unwrap());
    let (g0, g1) = (l0.backward().unwrap(), l1.backward().unwrap());
    let mut sq = 0.0f64;
    for (_, v) in &vars {
        let g = ((g0.get(v.as_tensor()).unwrap() + g1.get(v.as_tensor()).unwrap()).unwrap() * 0.5).unwrap();
        sq += g.sqr().unwrap().sum_all().unwrap().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
    }
    let scalar = |t: &Tensor| t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap();
    let expected_loss = (scalar(&l0) + scalar(&l1)) / 2.0;

    let v2 = vars.clone();
    let task = FnTask::new(move |b: &Batch, _c: &StepContext| Ok(LossTerms::new().with("mse", loss_of(&v2, b)?)));
    let cfg = TrainConfig { grad_clip: None, ..config(2, 2) };
    let mut t = Trainer::new(cfg, vars, task, SynthData::new(7)).unwrap();
    let mut p = CollectProgress::default();
    t.run_until(1, &mut p).unwrap();
    let r = &p.steps[0];
    assert_eq!(r.loss[1], ("mse".to_string(), expected_loss));
    assert_eq!(r.loss[0].1, expected_loss, "total");
    let norm = sq.sqrt();
    assert!((r.grad_norm - norm).abs() <= 1e-6 * norm, "grad norm {} vs {norm}", r.grad_norm);
    assert_eq!(r.samples, 16);
    assert_eq!(t.schedule().max_iters(), 12);
}

#[test]
fn resume_with_parallel_micro_batches_reproduces_the_uninterrupted_run() {
    let dir_a = tempfile::tempdir().unwrap();
    let mut a = trainer(config(2, 2)).with_checkpoint_dir(dir_a.path()).unwrap();
    let mut pa = CollectProgress::default();
    a.run(&mut pa).unwrap();

    // Stopped at step 5: epoch 1, step 1 of it (data batch 2 of the epoch).
    let dir_b = tempfile::tempdir().unwrap();
    let mut b1 = trainer(config(2, 2)).with_checkpoint_dir(dir_b.path()).unwrap();
    let mut pb = CollectProgress::default();
    b1.run_until(5, &mut pb).unwrap();
    assert_eq!(b1.position(), (1, 1));
    drop(b1);
    let mut b2 = {
        let vars = mlp_vars(50);
        Trainer::new(config(2, 2), vars.clone(), MlpTask::new(vars, 51), SynthData::new(7)).unwrap().with_checkpoint_dir(dir_b.path()).unwrap()
    };
    assert!(b2.resume_latest().unwrap());
    b2.run(&mut pb).unwrap();
    assert_eq!(bits(&pa), bits(&pb));
    assert_eq!(var_bits(a.vars()), var_bits(b2.vars()));

    // A run with another number of micro-batches a step refuses the checkpoint, naming the key.
    let mut c = trainer(config(1, 1));
    let err = c.resume_from(dir_b.path()).unwrap_err();
    assert!(matches!(&err, TrainError::Config { key, .. } if key == "micro_batches"), "{err}");
    assert!(err.to_string().contains("2 micro-batches") && err.to_string().contains("this run has 1"), "{err}");
    assert_eq!(c.step(), 0, "nothing was restored");
}

#[test]
fn a_non_finite_micro_batch_stops_the_parallel_step_naming_the_step_and_term_before_the_update() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = trainer(config(2, 2)).with_checkpoint_dir(dir.path()).unwrap();
    t.task_mut().nan_at = Some(5);
    t.task_mut().nan_term = "l2";
    let err = t.run(&mut CollectProgress::default()).unwrap_err();
    match &err {
        TrainError::NonFiniteLoss { step, term, last_checkpoint, .. } => {
            // the 6th step (index 5), counted from 1 as in the log (issue 26)
            assert_eq!((*step, term.as_str()), (6, "l2"));
            assert_eq!(last_checkpoint.as_deref(), Some(dir.path().join("step-0000000004").as_path()));
        }
        other => panic!("unexpected {other}"),
    }
    assert_eq!(t.step(), 5);
    assert!(t.vars().iter().all(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|x| x.is_finite())));
}

#[test]
fn micro_batch_settings_are_validated_and_parsed() {
    for (cfg, key) in [(config(0, 1), "micro_batches"), (config(1, 0), "workers")] {
        let vars = mlp_vars(1);
        let err = Trainer::new(cfg, vars.clone(), MlpTask::new(vars, 2), SynthData::new(7)).err().unwrap();
        assert!(matches!(&err, TrainError::Config { key: k, .. } if k == key), "{err}");
    }
    // More micro-batches than the epoch has batches.
    let vars = mlp_vars(1);
    let err = Trainer::new(config(9, 1), vars.clone(), MlpTask::new(vars, 2), SynthData::new(7)).err().unwrap();
    assert!(err.to_string().contains("only 8 batches an epoch"), "{err}");
    // Serde: both keys, defaults 1, unknown keys still rejected.
    let c: TrainConfig = serde_json::from_str(r#"{"micro_batches": 4, "workers": 2}"#).unwrap();
    assert_eq!((c.micro_batches, c.workers), (4, 2));
    let d: TrainConfig = serde_json::from_str("{}").unwrap();
    assert_eq!((d.micro_batches, d.workers), (1, 1));
    assert!(serde_json::from_str::<TrainConfig>(r#"{"micro_batch": 4}"#).is_err());
}
