//! Mixed precision in the engine, on the CPU: f32 masters of half-precision working weights,
//! the f16 loss scale's back-off and skipped steps (with injected non-finite gradients), and
//! bf16 / f16 runs tracking the f32 run.

use bevcon_train::{
    BoxError, CollectProgress, DataSource, FnTask, LossScaleConfig, LossTerms, Precision, StepContext, TrainConfig, TrainError, Trainer,
};
use candle_core::{DType, Device, Tensor, Var};

/// 8 fixed batches of 4 rows of y = x . [1, -2, 3] + 0.5.
struct Data {
    xs: Tensor,
    ys: Tensor,
    pos: usize,
}

impl Data {
    fn new() -> Self {
        let dev = Device::Cpu;
        let xs = Tensor::arange(0f32, 96f32, &dev).unwrap().reshape((32, 3)).unwrap().affine(0.37, -1.0).unwrap().sin().unwrap();
        let w = Tensor::new(&[[1f32], [-2.], [3.]], &dev).unwrap();
        let ys = (xs.matmul(&w).unwrap() + 0.5).unwrap();
        Self { xs, ys, pos: 0 }
    }
}

impl DataSource for Data {
    type Batch = (Tensor, Tensor);
    fn batches_per_epoch(&self) -> u64 {
        8
    }
    fn seek(&mut self, _epoch: u64, step: u64) -> Result<(), BoxError> {
        self.pos = step as usize;
        Ok(())
    }
    fn next_batch(&mut self) -> Result<Self::Batch, BoxError> {
        let b = (self.xs.narrow(0, 4 * self.pos, 4)?, self.ys.narrow(0, 4 * self.pos, 4)?);
        self.pos += 1;
        Ok(b)
    }
}

fn config(precision: Precision) -> TrainConfig {
    serde_json::from_value(serde_json::json!({
        "epochs": 4,
        "optimizer": {"lr": 0.05, "weight_decay": 0.0, "groups": {"backbone_prefixes": []}},
        "schedule": {"warmup": {"iters": 2}},
        "grad_clip": null,
        "precision": precision,
        "loss_scale": {"init_scale": 1024.0, "growth_interval": 4},
    }))
    .unwrap()
}

/// A linear model `x . w + b` with `w` in the compute dtype and `b` in f32 (its own master).
/// `poison(step)` makes that step's gradient non-finite while its loss stays finite (see
/// [`poison_term`]).
type Task = FnTask<(Tensor, Tensor), Box<dyn Fn(&(Tensor, Tensor), &StepContext) -> Result<LossTerms, BoxError> + Sync>>;

fn run(
    precision: Precision,
    steps: u64,
    poison: fn(u64) -> bool,
) -> (Result<bevcon_train::TrainSummary, TrainError>, CollectProgress, Trainer<Task, Data>, Var) {
    let dt = precision.compute_dtype();
    let dev = Device::Cpu;
    let w = Var::from_tensor(&Tensor::new(&[[0.1f32], [0.2], [-0.1]], &dev).unwrap().to_dtype(dt).unwrap()).unwrap();
    let b = Var::new(&[0.0f32], &dev).unwrap();
    let (wt, bt) = (w.as_tensor().clone(), b.as_tensor().clone());
    let f: Box<dyn Fn(&(Tensor, Tensor), &StepContext) -> Result<LossTerms, BoxError> + Sync> = Box::new(move |(x, y), ctx| {
        let pred = x.to_dtype(dt)?.matmul(&wt)?.to_dtype(DType::F32)?.broadcast_add(&bt)?;
        let mut det = (pred - y)?.sqr()?.mean_all()?;
        if poison(ctx.step) {
            det = (det + poison_term(&wt)?)?;
        }
        Ok(LossTerms::new().with("det", det))
    });
    let vars = vec![("head.w".to_string(), w.clone()), ("head.b".to_string(), b)];
    let mut t = Trainer::new(config(precision), vars, FnTask::new(f), Data::new()).unwrap();
    let mut p = CollectProgress::default();
    let r = t.run_until(steps, &mut p);
    (r, p, t, w)
}

/// Exactly 0 in value, with an infinite gradient (even in f32): `b - detach(b)` where
/// `b = s * f32::MAX + s * f32::MAX`, `s = sum(w)`, whose gradient `2 * f32::MAX` overflows.
fn poison_term(w: &Tensor) -> candle_core::Result<Tensor> {
    let s = w.sum_all()?.to_dtype(DType::F32)?;
    let big = (s.affine(f32::MAX as f64, 0.0)? + s.affine(f32::MAX as f64, 0.0)?)?;
    big.clone() - big.detach()
}

fn losses(p: &CollectProgress) -> Vec<f64> {
    p.steps.iter().map(|r| r.loss.iter().find(|(k, _)| k == "total").map(|(_, v)| *v).unwrap()).collect()
}

fn extra(p: &CollectProgress, key: &str) -> Vec<f64> {
    p.steps.iter().map(|r| r.extra.iter().find(|(k, _)| k == key).map(|(_, v)| *v).unwrap()).collect()
}

#[test]
fn half_precision_runs_track_the_f32_run_with_f32_masters() {
    let never = |_| false;
    let (r32, p32, t32, _) = run(Precision::F32, 32, never);
    r32.unwrap();
    let l32 = losses(&p32);
    assert!(l32[31] < 0.2 * l32[0], "the f32 run learns: {l32:?}");
    assert!(p32.steps[0].extra.is_empty(), "f32 logs no loss scale");
    assert!(t32.loss_scale().is_none());
    for (precision, tol) in [(Precision::Bf16, 0.05), (Precision::F16, 0.01)] {
        let (r, p, t, w) = run(precision, 32, never);
        r.unwrap();
        let l = losses(&p);
        for (s, (a, b)) in l.iter().zip(&l32).enumerate() {
            assert!((a - b).abs() <= tol * b.abs().max(0.1), "{precision:?} step {}: {a} vs f32 {b}", s + 1);
        }
        // The optimizer and checkpoints hold f32 masters; the working weights are their casts.
        let master = &t.vars()[0].1;
        assert_eq!(master.dtype(), DType::F32);
        assert_eq!(w.dtype(), precision.compute_dtype());
        let back = master.as_tensor().to_dtype(precision.compute_dtype()).unwrap().to_dtype(DType::F32).unwrap();
        assert_eq!(back.flatten_all().unwrap().to_vec1::<f32>().unwrap(), w.as_tensor().to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert_eq!(t.snapshot().unwrap().model["head.w"].dtype(), DType::F32);
    }
}

#[test]
fn f16_overflow_skips_the_step_and_backs_the_scale_off() {
    // Steps 3 and 4 (0-based 2, 3) have a non-finite gradient.
    let (r, p, t, w) = run(Precision::F16, 10, |s| s == 2 || s == 3);
    r.unwrap();
    let skipped = extra(&p, "skipped_step");
    assert_eq!(skipped, vec![0., 0., 1., 1., 0., 0., 0., 0., 0., 0.]);
    let scale = extra(&p, "loss_scale");
    // 1024 for two steps, halved at each skip, then x2 after 4 finite steps in a row.
    assert_eq!(scale, vec![1024., 1024., 1024., 512., 256., 256., 256., 256., 512., 512.]);
    let s = t.loss_scale().unwrap();
    assert_eq!((s.scale(), s.skipped()), (512.0, 2));
    assert_eq!(t.step(), 10, "skipped steps still count");
    assert!(w.as_tensor().to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|v| v.is_finite()));
    // The skipped steps left the weights alone: the same run with those two steps' updates
    // never applied (f32 optimizer moments untouched) is what the loss sequence shows.
    let l = losses(&p);
    assert!(l.iter().all(|v| v.is_finite()));
    // The loss scale state goes into checkpoints under the engine's own key.
    let ck = t.snapshot().unwrap();
    assert!(ck.rng.contains_key(bevcon_train::precision::LOSS_SCALE_STATE_KEY));
}

#[test]
fn a_skipped_step_changes_no_weight() {
    let (r, _, t2, w2) = run(Precision::F16, 2, |_| false);
    r.unwrap();
    let before = w2.as_tensor().to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let m_before = t2.vars()[0].1.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    drop(t2);
    let (r, _, t3, w3) = run(Precision::F16, 3, |s| s == 2);
    r.unwrap();
    assert_eq!(w3.as_tensor().to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(), before);
    assert_eq!(t3.vars()[0].1.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap(), m_before);
}

#[test]
fn without_loss_scaling_a_non_finite_gradient_stops_training() {
    for precision in [Precision::F32, Precision::Bf16] {
        let (r, p, _, _) = run(precision, 10, |s| s == 2);
        match r {
            Err(TrainError::NonFiniteGradNorm { step: 3, .. }) => {}
            other => panic!("{precision:?}: expected a non-finite gradient norm at step 3, got {other:?}"),
        }
        assert_eq!(p.steps.len(), 2);
    }
}

#[test]
fn a_gradient_non_finite_at_every_scale_is_an_error() {
    let mut cfg = config(Precision::F16);
    cfg.loss_scale = LossScaleConfig { init_scale: 4.0, min_scale: 1.0, ..Default::default() };
    let dev = Device::Cpu;
    let w = Var::from_tensor(&Tensor::new(&[0.25f32], &dev).unwrap().to_dtype(DType::F16).unwrap()).unwrap();
    let wt = w.as_tensor().clone();
    let task = FnTask::new(move |_: &(Tensor, Tensor), _: &StepContext| -> Result<LossTerms, BoxError> {
        Ok(LossTerms::new().with("det", poison_term(&wt)?))
    });
    let mut t = Trainer::new(cfg, vec![("w".into(), w)], task, Data::new()).unwrap();
    let r = t.run_until(10, &mut CollectProgress::default());
    // 4 -> 2 -> 1 (skips at steps 1, 2), then the third would go below min_scale.
    assert!(matches!(r, Err(TrainError::NonFiniteGradNorm { step: 3, .. })), "{r:?}");
}
