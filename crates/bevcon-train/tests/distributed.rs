//! Data parallelism over ranks (`Trainer::new_distributed`), here ranks as threads sharing a
//! `LocalReducer` (the CPU stand-in for NCCL): W ranks of m micro-batches are one process of
//! W x m micro-batches (bit for bit for W = 2, m = 1; to summation order otherwise), each rank
//! reads its shard of the step's batches, only rank 0 writes checkpoints, logs and validates,
//! resume is exact (also across layouts with the same batches a step), and a failure on one rank
//! stops every rank instead of leaving the others waiting.

mod common;

use bevcon_train::{
    AdamWConfig, BoxError, CheckpointConfig, CollectProgress, DataSource, GradClipConfig, LocalReducer, ScheduleConfig, TrainConfig, TrainError, TrainSummary,
    Trainer, ValidationConfig, WarmupConfig, WORLD_SIZE_STATE_KEY,
};
use common::*;
use std::path::{Path, PathBuf};

/// 3 epochs of 8 batches (as micro_batches.rs).
fn config(micro_batches: usize, every_epoch: bool) -> TrainConfig {
    TrainConfig {
        epochs: 3,
        optimizer: AdamWConfig { lr: 1e-2, ..Default::default() },
        schedule: ScheduleConfig { warmup: WarmupConfig { iters: 3, ratio: 1.0 / 3.0 }, ..Default::default() },
        grad_clip: Some(GradClipConfig { max_norm: 0.5 }),
        checkpoint: CheckpointConfig { every_n_steps: 4, keep_last: 0, at_end: true },
        log_every: 1,
        validation: ValidationConfig { every_n_steps: 0, every_epoch },
        micro_batches,
        workers: 1,
        ..TrainConfig::default()
    }
}

type Bits = Vec<(Vec<(String, u64)>, u64, Vec<(String, u64)>, usize)>;

fn bits(p: &CollectProgress) -> Bits {
    p.steps
        .iter()
        .map(|r| {
            let loss = r.loss.iter().map(|(k, v)| (k.clone(), v.to_bits())).collect();
            let extra = r.extra.iter().map(|(k, v)| (k.clone(), v.to_bits())).collect();
            (loss, r.grad_norm.to_bits(), extra, r.samples)
        })
        .collect()
}

/// `SynthData` that walks a rank's stride itself (instead of the trainer seeking before every
/// batch), recording its `seek_strided` calls.
struct StridedData {
    inner: SynthData,
    epoch: u64,
    next: u64,
    stride: u64,
    calls: Vec<(u64, u64, u64)>,
}

impl DataSource for StridedData {
    type Batch = Batch;
    fn batches_per_epoch(&self) -> u64 {
        self.inner.batches_per_epoch()
    }
    fn seek(&mut self, epoch: u64, step: u64) -> Result<(), BoxError> {
        self.seek_strided(epoch, step, 1).map(|_| ())
    }
    fn seek_strided(&mut self, epoch: u64, first: u64, stride: u64) -> Result<bool, BoxError> {
        self.calls.push((epoch, first, stride));
        (self.epoch, self.next, self.stride) = (epoch, first, stride);
        Ok(true)
    }
    fn next_batch(&mut self) -> Result<Batch, BoxError> {
        self.inner.seek(self.epoch, self.next)?;
        self.next += self.stride;
        self.inner.next_batch()
    }
    fn batch_samples(&self, b: &Batch) -> usize {
        b.x.dims()[0]
    }
}

/// What one rank ended with.
struct RankRun {
    result: Result<TrainSummary, TrainError>,
    progress: CollectProgress,
    vars: Vec<(String, Vec<u32>)>,
    ema: Vec<(String, Vec<u32>)>,
    validations: u64,
    seeks: Vec<(u64, u64)>,
    strided_calls: Vec<(u64, u64, u64)>,
    step: u64,
}

#[derive(Clone, Default)]
struct Setup {
    micro: usize,
    every_epoch: bool,
    /// Checkpoint root (shared) and per-rank log files `train-rank{r}.jsonl` beside it.
    dir: Option<PathBuf>,
    resume: bool,
    stop: Option<u64>,
    /// (rank, step): that rank's loss is NaN at that step.
    nan: Option<(usize, u64)>,
    strided: bool,
    /// Seed of the initial weights (a resumed run starts from others, overwritten by the restore).
    var_seed: u64,
}

fn run_ranks(world: usize, s: &Setup) -> Vec<RankRun> {
    let group = LocalReducer::group(world).unwrap();
    std::thread::scope(|scope| {
        let handles: Vec<_> = group
            .into_iter()
            .enumerate()
            .map(|(rank, reducer)| {
                let s = s.clone();
                scope.spawn(move || {
                    let vars = mlp_vars(s.var_seed);
                    let mut task = MlpTask::new(vars.clone(), 2);
                    if let Some((r, step)) = s.nan {
                        if r == rank {
                            task.nan_at = Some(step);
                        }
                    }
                    let cfg = config(s.micro, s.every_epoch);
                    let mut progress = CollectProgress::default();
                    macro_rules! go {
                        ($data:expr) => {{
                            let mut t = Trainer::new_distributed(cfg, vars, task, $data, reducer).unwrap();
                            assert_eq!(t.rank(), (rank, world));
                            if let Some(dir) = &s.dir {
                                t = t.with_checkpoint_dir(dir.join("checkpoints")).unwrap().with_log_file(dir.join(format!("train-rank{rank}.jsonl"))).unwrap();
                                if s.resume {
                                    assert!(t.resume_latest().unwrap(), "rank {rank} finds rank 0's checkpoint");
                                }
                            }
                            let result = t.run_until(s.stop.unwrap_or(u64::MAX), &mut progress);
                            let ema = t.task().ema.iter().map(|(n, e)| (n.clone(), tensor_bits(e))).collect();
                            (result, var_bits(t.vars()), ema, t.task().validations, t.step(), t)
                        }};
                    }
                    if s.strided {
                        let data = StridedData { inner: SynthData::new(7), epoch: 0, next: 0, stride: 1, calls: Vec::new() };
                        let (result, vars, ema, validations, step, t) = go!(data);
                        let strided_calls = t.data().calls.clone();
                        RankRun { result, progress, vars, ema, validations, seeks: Vec::new(), strided_calls, step }
                    } else {
                        let (result, vars, ema, validations, step, t) = go!(SynthData::new(7));
                        let seeks = t.data().seeks.clone();
                        RankRun { result, progress, vars, ema, validations, seeks, strided_calls: Vec::new(), step }
                    }
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

/// One process (`Trainer::new`) of `micro` micro-batches.
fn one_process(micro: usize, every_epoch: bool) -> (CollectProgress, Trainer<MlpTask, SynthData>) {
    let vars = mlp_vars(1);
    let mut t = Trainer::new(config(micro, every_epoch), vars.clone(), MlpTask::new(vars, 2), SynthData::new(7)).unwrap();
    let mut p = CollectProgress::default();
    t.run(&mut p).unwrap();
    (p, t)
}

fn ema_bits(t: &Trainer<MlpTask, SynthData>) -> Vec<(String, Vec<u32>)> {
    t.task().ema.iter().map(|(n, e)| (n.clone(), tensor_bits(e))).collect()
}

#[test]
fn two_ranks_of_one_micro_batch_are_one_process_of_two_bit_for_bit() {
    let (p1, one) = one_process(2, true);
    assert_eq!(p1.steps.len(), 12);
    let ranks = run_ranks(2, &Setup { micro: 1, every_epoch: true, var_seed: 1, ..Default::default() });
    for (r, run) in ranks.iter().enumerate() {
        let summary = run.result.as_ref().unwrap();
        assert_eq!(summary.steps, 12, "rank {r}: an epoch of 8 batches is 4 steps of 2 ranks x 1");
        // Every record (every loss term, log value, gradient norm, the samples of both ranks)
        // and every weight and EMA bit equal the one-process run's.
        assert_eq!(bits(&run.progress), bits(&p1), "rank {r}");
        assert!(run.progress.steps.iter().all(|s| s.samples == 16));
        assert_eq!(run.vars, var_bits(one.vars()), "rank {r}");
        assert_eq!(run.ema, ema_bits(&one), "rank {r}");
        // Rank r reads batches r, r + 2, ... of each step's 2: batch 2s + r of step s.
        let expected: Vec<(u64, u64)> = (0..3).flat_map(|e| (0..4).map(move |s| (e, 2 * s + r as u64))).collect();
        assert_eq!(run.seeks, expected, "rank {r}");
    }
    // Validation is rank 0's alone.
    assert_eq!((one.task().validations, ranks[0].validations, ranks[1].validations), (3, 3, 0));
    assert_eq!(ranks[0].progress.validations.len(), 3);
    assert!(ranks[1].progress.validations.is_empty());
}

#[test]
fn a_source_that_walks_its_stride_gives_the_same_run() {
    let (p1, one) = one_process(2, false);
    let ranks = run_ranks(2, &Setup { micro: 1, strided: true, var_seed: 1, ..Default::default() });
    for (r, run) in ranks.iter().enumerate() {
        run.result.as_ref().unwrap();
        assert_eq!(bits(&run.progress), bits(&p1), "rank {r}");
        assert_eq!(run.vars, var_bits(one.vars()), "rank {r}");
        // One strided seek per epoch: first batch r, stride 2.
        assert_eq!(run.strided_calls, vec![(0, r as u64, 2), (1, r as u64, 2), (2, r as u64, 2)], "rank {r}");
    }
}

#[test]
fn two_ranks_of_two_micro_batches_are_one_process_of_four_to_summation_order() {
    // (g0 + g2) + (g1 + g3) against ((g0 + g1) + g2) + g3: the last bits differ, nothing more.
    let (p1, one) = one_process(4, false);
    assert_eq!(p1.steps.len(), 6);
    let ranks = run_ranks(2, &Setup { micro: 2, var_seed: 1, ..Default::default() });
    let close = |a: f64, b: f64, what: &str| assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{what}: {a} vs {b}");
    for (r, run) in ranks.iter().enumerate() {
        run.result.as_ref().unwrap();
        assert_eq!(run.progress.steps.len(), 6);
        for (a, b) in run.progress.steps.iter().zip(&p1.steps) {
            assert_eq!(a.samples, 32);
            assert_eq!(a.loss.iter().map(|(k, _)| k).collect::<Vec<_>>(), b.loss.iter().map(|(k, _)| k).collect::<Vec<_>>());
            for ((k, x), (_, y)) in a.loss.iter().zip(&b.loss) {
                close(*x, *y, &format!("rank {r} step {} {k}", a.step));
            }
            close(a.grad_norm, b.grad_norm, &format!("rank {r} step {} grad norm", a.step));
        }
        for ((n, x), (_, y)) in run.vars.iter().zip(var_bits(one.vars())) {
            for (x, y) in x.iter().zip(&y) {
                close(f32::from_bits(*x) as f64, f32::from_bits(*y) as f64, &format!("rank {r} {n}"));
            }
        }
        // The ranks agree with each other bit for bit (the same reduced gradient).
        assert_eq!(run.vars, ranks[0].vars);
        assert_eq!(bits(&run.progress), bits(&ranks[0].progress));
        // Rank r's k-th micro-batch of step s is batch 4s + r + 2k.
        let expected: Vec<(u64, u64)> = (0..3).flat_map(|e| (0..2).flat_map(move |s| (0..2).map(move |k| (e, 4 * s + r as u64 + 2 * k)))).collect();
        assert_eq!(run.seeks, expected, "rank {r}");
    }
}

fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().to_string()).collect();
    v.sort();
    v
}

#[test]
fn only_rank_0_writes_and_a_resume_is_exact_across_layouts_with_the_same_batches_a_step() {
    let (p1, one) = one_process(2, false);
    // Cut after step 5 (epoch 1, step 1 of it), rank 0 writing step-4 and the end checkpoint.
    let dir = tempfile::tempdir().unwrap();
    let first = run_ranks(2, &Setup { micro: 1, dir: Some(dir.path().into()), stop: Some(5), var_seed: 1, ..Default::default() });
    assert!(first.iter().all(|r| r.step == 5));
    assert_eq!(entries(&dir.path().join("checkpoints")), ["latest", "step-0000000004", "step-0000000005"]);
    assert_eq!(entries(dir.path()), ["checkpoints", "train-rank0.jsonl"], "rank 1 opened no log");
    assert_eq!(first[0].progress.checkpoints, first[1].progress.checkpoints, "every rank names rank 0's checkpoints");
    let ck = bevcon_train::Checkpoint::load(&dir.path().join("checkpoints"), &candle_core::Device::Cpu).unwrap();
    assert_eq!((ck.step, ck.epoch, ck.step_in_epoch, ck.micro_batches), (5, 1, 1, 1));
    assert_eq!(ck.rng.get(WORLD_SIZE_STATE_KEY), Some(&2u64.to_le_bytes().to_vec()));

    // Two fresh ranks (other initial weights) resume from it and finish: the uninterrupted run.
    let second = run_ranks(2, &Setup { micro: 1, dir: Some(dir.path().into()), resume: true, var_seed: 50, ..Default::default() });
    for (r, run) in second.iter().enumerate() {
        run.result.as_ref().unwrap();
        let mut all = bits(&first[r].progress);
        all.extend(bits(&run.progress));
        assert_eq!(all, bits(&p1), "rank {r}");
        assert_eq!(run.vars, var_bits(one.vars()), "rank {r}");
    }

    // One process of 2 micro-batches (the same 2 batches a step) resumes the 2-rank checkpoint
    // exactly; one of 1 micro-batch refuses it, naming both layouts.
    let step5 = dir.path().join("checkpoints").join("step-0000000005");
    let vars = mlp_vars(60);
    let mut t = Trainer::new(config(2, false), vars.clone(), MlpTask::new(vars, 61), SynthData::new(7)).unwrap();
    t.resume_from(&step5).unwrap();
    let mut rest = CollectProgress::default();
    t.run(&mut rest).unwrap();
    assert_eq!(bits(&rest), bits(&p1)[5..].to_vec());
    assert_eq!(var_bits(t.vars()), var_bits(one.vars()));
    let vars = mlp_vars(1);
    let mut c = Trainer::new(config(1, false), vars.clone(), MlpTask::new(vars, 2), SynthData::new(7)).unwrap();
    let err = c.resume_from(&step5).unwrap_err();
    assert!(matches!(&err, TrainError::Config { key, .. } if key == "micro_batches"), "{err}");
    assert!(err.to_string().contains("2 rank(s) x 1 micro-batches") && err.to_string().contains("this run has 1 x 1"), "{err}");
    assert_eq!(c.step(), 0, "nothing was restored");
}

#[test]
fn a_non_finite_loss_on_one_rank_stops_every_rank_before_the_update() {
    let dir = tempfile::tempdir().unwrap();
    let ranks = run_ranks(2, &Setup { micro: 1, dir: Some(dir.path().into()), nan: Some((1, 5)), var_seed: 1, ..Default::default() });
    let step4 = dir.path().join("checkpoints").join("step-0000000004");
    match &ranks[1].result {
        Err(TrainError::NonFiniteLoss { step, term, last_checkpoint, .. }) => {
            assert_eq!((*step, term.as_str()), (6, "mse"));
            assert_eq!(last_checkpoint.as_deref(), Some(step4.as_path()), "rank 1 names rank 0's checkpoint");
        }
        other => panic!("rank 1: {:?}", other.as_ref().map(|s| s.steps)),
    }
    match &ranks[0].result {
        Err(e @ TrainError::PeerFailed { what, step, ranks }) => {
            assert_eq!((*what, *step, ranks.as_slice()), ("data, forward and backward", 6, &[1usize][..]));
            assert!(e.to_string().contains("rank(s) [1] failed in the data, forward and backward of step 6"), "{e}");
        }
        other => panic!("rank 0: {:?}", other.as_ref().map(|s| s.steps)),
    }
    for run in &ranks {
        assert_eq!(run.step, 5, "no rank stepped");
        assert_eq!(run.vars, ranks[0].vars);
    }
    // Rank 0 logged the failure; no checkpoint after step 4's.
    assert_eq!(entries(&dir.path().join("checkpoints")), ["latest", "step-0000000004"]);
    let log = std::fs::read_to_string(dir.path().join("train-rank0.jsonl")).unwrap();
    assert!(log.lines().last().unwrap().contains("\"kind\":\"error\""), "{log}");
}

#[test]
fn a_rank_layout_needs_enough_batches() {
    let mut group = LocalReducer::group(2).unwrap();
    let reducer = group.remove(0);
    let vars = mlp_vars(1);
    let err = Trainer::new_distributed(config(5, false), vars.clone(), MlpTask::new(vars, 2), SynthData::new(7), reducer).err().unwrap();
    assert!(matches!(&err, TrainError::Config { key, .. } if key == "micro_batches"), "{err}");
    assert!(err.to_string().contains("5 batches a step on each of 2 ranks, but the data source has only 8"), "{err}");
}

/// A task with a BatchNorm-like buffer: micro-batch 0 alone moves `head.bn.running_mean`
/// (frozen by the default `*running_mean` glob) towards its batch's target mean, and an
/// EMA-twin-like copy of it, updated in `after_step`, shifts the predictions.
struct BufferTask {
    vars: Vec<(String, candle_core::Var)>,
    ema: candle_core::Tensor,
}

impl bevcon_train::TrainTask for BufferTask {
    type Batch = Batch;
    fn losses(&self, b: &Batch, ctx: &bevcon_train::StepContext) -> Result<bevcon_train::LossTerms, BoxError> {
        let rm = get(&self.vars, "head.bn.running_mean");
        if ctx.micro_batch == 0 {
            let m = b.y.mean_all()?.reshape(1)?;
            rm.set(&((rm.as_tensor() * 0.9)? + (m * 0.1)?)?)?;
        }
        let pred = forward(&self.vars, &b.x)?.broadcast_add(&self.ema)?;
        Ok(bevcon_train::LossTerms::new().with("mse", (pred - &b.y)?.sqr()?.mean_all()?))
    }
    fn after_step(&mut self, _ctx: &bevcon_train::StepContext) -> Result<(), BoxError> {
        let rm = get(&self.vars, "head.bn.running_mean").as_tensor();
        self.ema = ((&self.ema * 0.5)? + (rm * 0.5)?)?;
        Ok(())
    }
}

fn buffer_vars() -> Vec<(String, candle_core::Var)> {
    let mut vars = mlp_vars(1);
    vars.push(("head.bn.running_mean".into(), candle_core::Var::zeros(1, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap()));
    vars
}

#[test]
fn buffers_follow_rank_0s_first_micro_batch_on_every_rank() {
    let ema0 = || candle_core::Tensor::zeros(1, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
    let vars = buffer_vars();
    let mut one = Trainer::new(config(2, false), vars.clone(), BufferTask { vars, ema: ema0() }, SynthData::new(7)).unwrap();
    let mut p1 = CollectProgress::default();
    one.run(&mut p1).unwrap();
    assert_eq!(one.optimizer().vars().count(), 4, "the buffer is not optimised");
    let group = LocalReducer::group(2).unwrap();
    let ranks: Vec<_> = std::thread::scope(|scope| {
        let hs: Vec<_> = group
            .into_iter()
            .map(|reducer| {
                scope.spawn(move || {
                    let vars = buffer_vars();
                    let mut t = Trainer::new_distributed(config(1, false), vars.clone(), BufferTask { vars, ema: ema0() }, SynthData::new(7), reducer).unwrap();
                    let mut p = CollectProgress::default();
                    t.run(&mut p).unwrap();
                    (bits(&p), var_bits(t.vars()), tensor_bits(&t.task().ema))
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let rm = |v: &[(String, Vec<u32>)]| v.iter().find(|(n, _)| n == "head.bn.running_mean").unwrap().1.clone();
    assert_ne!(rm(&var_bits(one.vars())), vec![0f32.to_bits()], "the buffer moved");
    for (r, (records, vars, ema)) in ranks.iter().enumerate() {
        assert_eq!(records, &bits(&p1), "rank {r}");
        assert_eq!(vars, &var_bits(one.vars()), "rank {r}: the weights and rank 0's buffer");
        assert_eq!(ema, &tensor_bits(&one.task().ema), "rank {r}");
    }
}

// The pieces around the reduction: the launcher's environment, rank 0's id hand-over, and the
// in-process reducer's collectives.

use bevcon_train::distributed::{id_from_hex, id_to_hex, wait_for_id_file, write_id_file, DistEnv, GradReducer};
use candle_core::{Device, Tensor};
use std::time::{Duration, SystemTime};

#[test]
fn nccl_ids_round_trip_as_hex() {
    let id: Vec<u8> = (0..128u32).map(|i| (i * 7 % 256) as u8).collect();
    assert_eq!(id_from_hex(&format!("{}\n", id_to_hex(&id)), 128).unwrap(), id);
    assert!(id_from_hex("abc", 128).unwrap_err().to_string().contains("256 hex digits"));
    assert!(id_from_hex(&"zz".repeat(128), 128).is_err());
}

#[test]
fn the_launcher_environment_is_read_and_checked() {
    let env = |pairs: &'static [(&'static str, &'static str)]| move |k: &str| pairs.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string());
    assert_eq!(DistEnv::from_lookup(env(&[])).unwrap(), None);
    assert_eq!(
        DistEnv::from_lookup(env(&[("RANK", "1"), ("WORLD_SIZE", "4"), ("LOCAL_RANK", "0")])).unwrap(),
        Some(DistEnv { rank: 1, world_size: 4, local_rank: 0, session: String::new() })
    );
    assert_eq!(
        DistEnv::from_lookup(env(&[("SLURM_PROCID", "3"), ("SLURM_NTASKS", "4"), ("SLURM_JOB_ID", "77"), ("SLURM_STEP_ID", "2")])).unwrap(),
        Some(DistEnv { rank: 3, world_size: 4, local_rank: 3, session: "77.2".into() })
    );
    let torchrun =
        DistEnv::from_lookup(env(&[("RANK", "0"), ("WORLD_SIZE", "2"), ("TORCHELASTIC_RUN_ID", "none"), ("MASTER_ADDR", "n1"), ("MASTER_PORT", "29500")]))
            .unwrap();
    assert_eq!(torchrun.unwrap().session, "n1:29500");
    let own = DistEnv::from_lookup(env(&[("RANK", "0"), ("WORLD_SIZE", "2"), ("BEVCON_RUN_ID", "r7"), ("SLURM_JOB_ID", "77")])).unwrap();
    assert_eq!(own.unwrap().session, "r7");
    let e = DistEnv::from_lookup(env(&[("RANK", "4"), ("WORLD_SIZE", "4")])).unwrap_err();
    assert!(e.to_string().contains("RANK") && e.to_string().contains("not below"), "{e}");
    let e = DistEnv::from_lookup(env(&[("WORLD_SIZE", "2")])).unwrap_err();
    assert!(e.to_string().contains("`RANK`"), "{e}");
    let e = DistEnv::from_lookup(env(&[("RANK", "x"), ("WORLD_SIZE", "2")])).unwrap_err();
    assert!(e.to_string().contains("not a non-negative integer"), "{e}");
}

#[test]
fn the_id_file_is_written_atomically_and_an_earlier_launchs_is_ignored() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run").join("nccl_id");
    let id: Vec<u8> = (0..128u8).collect();
    let before = SystemTime::now() - Duration::from_secs(5);
    let future = SystemTime::now() + Duration::from_secs(3600);
    // No session: the modification time tells launches apart.
    write_id_file(&path, &id, "").unwrap();
    assert_eq!(wait_for_id_file(&path, 128, "", before, Duration::from_secs(1)).unwrap(), id);
    // Only the id file is left (no temporary).
    assert_eq!(std::fs::read_dir(path.parent().unwrap()).unwrap().count(), 1);
    let e = wait_for_id_file(&path, 128, "", future, Duration::from_millis(120)).unwrap_err();
    assert!(e.to_string().contains("older than this rank's start"), "{e}");
    // A session: only its own id is taken, whatever the time.
    write_id_file(&path, &id, "job-1").unwrap();
    assert_eq!(wait_for_id_file(&path, 128, "job-1", future, Duration::from_secs(1)).unwrap(), id);
    let e = wait_for_id_file(&path, 128, "job-2", before, Duration::from_millis(120)).unwrap_err();
    assert!(e.to_string().contains("session `job-1`") && e.to_string().contains("nccl_id"), "{e}");
    // A late writer is waited for.
    let (p2, id2) = (path.clone(), id.clone());
    let writer = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(200));
        write_id_file(&p2, &id2, "job-2").unwrap();
    });
    assert_eq!(wait_for_id_file(&path, 128, "job-2", before, Duration::from_secs(10)).unwrap(), id);
    writer.join().unwrap();
}

#[test]
fn local_ranks_sum_in_rank_order_and_a_departed_rank_is_an_error() {
    let group = LocalReducer::group(3).unwrap();
    let outs: Vec<(Vec<f32>, Vec<f64>)> = std::thread::scope(|s| {
        let hs: Vec<_> = group
            .into_iter()
            .map(|r| {
                s.spawn(move || {
                    let k = r.rank() as f32;
                    let t = Tensor::new(&[k, 1.0, -0.0], &Device::Cpu).unwrap();
                    let sum = r.all_reduce_sum(&t).unwrap().to_vec1::<f32>().unwrap();
                    let mut v = vec![r.rank() as f64, 0.5];
                    r.all_reduce_sum_f64(&mut v).unwrap();
                    r.barrier().unwrap();
                    (sum, v)
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (sum, v) in &outs {
        assert_eq!(sum[..2], [3.0, 3.0]);
        assert!(sum[2] == 0.0 && sum[2].is_sign_negative(), "-0.0 is the identity");
        assert_eq!(v, &vec![3.0, 1.5]);
    }
    // A 1-D f32 bucket only.
    let g = LocalReducer::group(1).unwrap();
    assert!(g[0].all_reduce_sum(&Tensor::new(&[1.0f64], &Device::Cpu).unwrap()).is_err());
    // Rank 1 gone: rank 0 gets an error instead of waiting.
    let mut g = LocalReducer::group_with_timeout(2, Duration::from_secs(30)).unwrap();
    drop(g.pop());
    let e = g[0].barrier().unwrap_err();
    assert!(e.to_string().contains("rank 1 left"), "{e}");
    // Nobody comes: the timeout.
    let g = LocalReducer::group_with_timeout(2, Duration::from_millis(50)).unwrap();
    let e = g[0].barrier().unwrap_err();
    assert!(e.to_string().contains("waited"), "{e}");
}
