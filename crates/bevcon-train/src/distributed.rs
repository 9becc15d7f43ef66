//! Data parallelism over processes (one per GPU) or threads: the gradient reduction behind a
//! [`crate::Trainer`] step.
//!
//! A run of `W` ranks with `micro_batches = m` each is the run of one process with `W * m`
//! micro-batches a step:
//!
//! - **Data**: every rank computes the same seeded epoch order; rank `r` takes micro-batches `r`,
//!   `r + W`, ... of each step's `W * m` batches (batch index `step_in_epoch * W * m + r + k * W`
//!   for its `k`-th micro-batch, [`crate::DataSource::seek_strided`]). An epoch is
//!   `floor(batches / (W * m))` steps.
//! - **Step context**: [`crate::StepContext::micro_batch`] is the global index `k * W + r`, so
//!   seeded dropout streams match the one-process run and only rank 0's first micro-batch is
//!   micro-batch 0 (the BatchNorm rule of the CPU workers: running statistics from micro-batch 0
//!   only). After every optimizer step, before `after_step` (the EMA update), the floating
//!   variables the optimizer does not step (BatchNorm running statistics, frozen parameters) are
//!   made rank 0's on every rank (an all-reduce to which the others contribute `-0.0`), so every
//!   rank's state is rank 0's, which is the one-process run's.
//! - **Gradient**: each rank sums its micro-batches' gradients (in its micro-batch order, as
//!   today); the sums of the optimised variables are packed into one f32 bucket (variables
//!   sorted by name, each flattened, a variable without a gradient on a rank contributing
//!   `-0.0`, the exact additive identity, followed by one presence flag per variable), summed
//!   over ranks by [`GradReducer::all_reduce_sum`], unpacked, and multiplied by
//!   `1 / (loss_scale * W * m)`; a variable without a gradient on every rank stays without one.
//!   Clipping, the f16 overflow check (every rank sees the same reduced gradient, so all skip a
//!   step together), the optimizer step and `after_step` then run identically on every rank.
//! - **Logged values**: each term's and log value's mean over the micro-batches of all ranks
//!   that have it (names in rank 0's first-seen order, then the other ranks' new ones), the
//!   samples of all ranks; the same record on every rank.
//! - **Failures**: a rank whose data, forward or backward fails (a non-finite loss) returns its
//!   own error; the others return [`crate::TrainError::PeerFailed`] naming it, after the same
//!   agreement ([`GradReducer::all_reduce_sum_f64`] of one flag per rank), so no rank waits
//!   forever in a collective. The end of a step (optimizer, hooks, log, validation, checkpoint)
//!   is agreed the same way.
//! - **Rank 0 only**: the JSONL log, validation ([`crate::TrainTask::validate`]) and checkpoint
//!   writes; the other ranks never open or clean the checkpoint root, and resume from the same
//!   checkpoint (its position, RNG state and the sharding are a function of the step, so resume
//!   is exact).
//!
//! Exactness: with `W = 2` and `m = 1` the reduced gradient and the logged values equal the
//! one-process run with `m = 2` bit for bit (one addition each, and IEEE addition commutes);
//! otherwise the summation order differs (`(g0 + g2) + (g1 + g3)` against
//! `((g0 + g1) + g2) + g3`), so the last bits do.
//!
//! Reducers: [`SingleRank`] (the default: one rank, nothing reduced, the engine's single-process
//! path unchanged), [`LocalReducer`] (ranks as threads of one process sharing CPU or GPU
//! tensors: tests), and `nccl::NcclReducer` (feature `nccl`: one process per GPU, NCCL's
//! all-reduce). [`DistEnv`] reads the rank layout a launcher sets, and [`write_id_file`] /
//! [`wait_for_id_file`] hand rank 0's NCCL id to the others.

use crate::error::{Result, TrainError};
use candle_core::{DType, Tensor};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime};

/// The collective operations a data-parallel step needs. Every rank calls the same methods in
/// the same order with buffers of the same length; a call returns when every rank has made it.
/// `Send`, so a rank's trainer may be built on one thread and run on another.
pub trait GradReducer: Send {
    /// Number of ranks `W` (>= 1).
    fn world_size(&self) -> usize;
    /// This rank, in `0..W`.
    fn rank(&self) -> usize;
    /// The element-wise sum over the ranks of `bucket`, a 1-D f32 tensor of the same length on
    /// every rank (on the rank's device), as a new tensor of that shape, dtype and device
    /// (`bucket` itself is not changed). Every rank gets the same values.
    fn all_reduce_sum(&self, bucket: &Tensor) -> Result<Tensor>;
    /// Replaces `values` (the same length on every rank) by their element-wise sum over the
    /// ranks. Small host-side vectors: the engine's step agreement, logged values, name lists.
    fn all_reduce_sum_f64(&self, values: &mut [f64]) -> Result<()>;
    /// Returns when every rank has called it (default: a sum of one zero).
    fn barrier(&self) -> Result<()> {
        self.all_reduce_sum_f64(&mut [0.0])
    }
}

impl<R: GradReducer + ?Sized> GradReducer for Box<R> {
    fn world_size(&self) -> usize {
        (**self).world_size()
    }
    fn rank(&self) -> usize {
        (**self).rank()
    }
    fn all_reduce_sum(&self, bucket: &Tensor) -> Result<Tensor> {
        (**self).all_reduce_sum(bucket)
    }
    fn all_reduce_sum_f64(&self, values: &mut [f64]) -> Result<()> {
        (**self).all_reduce_sum_f64(values)
    }
    fn barrier(&self) -> Result<()> {
        (**self).barrier()
    }
}

/// One rank: nothing to reduce. The trainer takes its single-process path (bit for bit the
/// engine without data parallelism).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SingleRank;

impl GradReducer for SingleRank {
    fn world_size(&self) -> usize {
        1
    }
    fn rank(&self) -> usize {
        0
    }
    fn all_reduce_sum(&self, bucket: &Tensor) -> Result<Tensor> {
        Ok(bucket.clone())
    }
    fn all_reduce_sum_f64(&self, _values: &mut [f64]) -> Result<()> {
        Ok(())
    }
}

/// Ranks as threads of one process: each thread owns one `LocalReducer` of a group made by
/// [`LocalReducer::group`]. Sums are taken in rank order (`((b0 + b1) + b2) ...`, on rank 0's
/// device), so every rank gets the same bits. A collective fails (instead of waiting forever)
/// when another rank's reducer was dropped (its thread ended) or after the group's timeout.
#[derive(Debug)]
pub struct LocalReducer {
    rank: usize,
    shared: Arc<LocalShared>,
}

#[derive(Debug)]
struct LocalShared {
    world: usize,
    timeout: Duration,
    state: Mutex<LocalState>,
    turn: Condvar,
}

#[derive(Debug)]
struct LocalState {
    /// Ranks waiting in the current barrier.
    arrived: usize,
    /// Barriers completed (a waiter leaves when it changes).
    generation: u64,
    /// Ranks whose reducer was dropped.
    gone: Vec<usize>,
    tensors: Vec<Option<Tensor>>,
    values: Vec<Option<Vec<f64>>>,
}

impl LocalReducer {
    /// The default time a collective waits for the other ranks: 10 minutes.
    pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(600);

    /// `world_size` reducers, rank `i` at index `i`, with [`LocalReducer::DEFAULT_TIMEOUT`].
    pub fn group(world_size: usize) -> Result<Vec<LocalReducer>> {
        Self::group_with_timeout(world_size, Self::DEFAULT_TIMEOUT)
    }

    /// [`LocalReducer::group`] with the time a collective waits for the other ranks.
    pub fn group_with_timeout(world_size: usize, timeout: Duration) -> Result<Vec<LocalReducer>> {
        if world_size == 0 {
            return Err(TrainError::config("world_size", "must be > 0"));
        }
        let shared = Arc::new(LocalShared {
            world: world_size,
            timeout,
            state: Mutex::new(LocalState { arrived: 0, generation: 0, gone: Vec::new(), tensors: vec![None; world_size], values: vec![None; world_size] }),
            turn: Condvar::new(),
        });
        Ok((0..world_size).map(|rank| LocalReducer { rank, shared: Arc::clone(&shared) }).collect())
    }

    fn lock(&self) -> Result<MutexGuard<'_, LocalState>> {
        self.shared.state.lock().map_err(|_| distributed("a rank panicked while holding the local reducer's state"))
    }

    /// Waits until every rank has arrived (a reusable barrier), failing when a rank is gone or
    /// after the timeout.
    fn wait<'a>(&'a self, mut s: MutexGuard<'a, LocalState>, what: &str) -> Result<MutexGuard<'a, LocalState>> {
        if let Some(g) = s.gone.first() {
            return Err(distributed(format!("rank {} left the group before {what} (rank {})", g, self.rank)));
        }
        let generation = s.generation;
        s.arrived += 1;
        if s.arrived == self.shared.world {
            s.arrived = 0;
            s.generation += 1;
            self.shared.turn.notify_all();
            return Ok(s);
        }
        let deadline = Instant::now() + self.shared.timeout;
        while s.generation == generation {
            if let Some(g) = s.gone.first() {
                return Err(distributed(format!("rank {} left the group while rank {} waited in {what}", g, self.rank)));
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(distributed(format!("rank {} waited {:?} in {what} for the other ranks", self.rank, self.shared.timeout)));
            }
            s = self.shared.turn.wait_timeout(s, deadline - now).map_err(|_| distributed("a rank panicked while holding the local reducer's state"))?.0;
        }
        Ok(s)
    }
}

impl Drop for LocalReducer {
    fn drop(&mut self) {
        let mut s = match self.shared.state.lock() {
            Ok(s) => s,
            Err(p) => p.into_inner(),
        };
        s.gone.push(self.rank);
        self.shared.turn.notify_all();
    }
}

impl GradReducer for LocalReducer {
    fn world_size(&self) -> usize {
        self.shared.world
    }

    fn rank(&self) -> usize {
        self.rank
    }

    fn all_reduce_sum(&self, bucket: &Tensor) -> Result<Tensor> {
        check_bucket(bucket)?;
        let mut s = self.lock()?;
        s.tensors[self.rank] = Some(bucket.clone());
        let s = self.wait(s, "all_reduce_sum (deposit)")?;
        let parts: Vec<Tensor> = s.tensors.iter().flatten().cloned().collect();
        drop(s);
        if parts.len() != self.shared.world {
            return Err(distributed("all_reduce_sum: a rank's bucket is missing"));
        }
        let mut parts = parts.into_iter();
        let first = parts.next().ok_or_else(|| distributed("all_reduce_sum: no bucket"))?;
        let device = bucket.device().clone();
        let mut acc = first;
        for (r, p) in parts.enumerate() {
            if p.dims() != acc.dims() || p.dtype() != acc.dtype() {
                return Err(distributed(format!(
                    "all_reduce_sum: rank {} has a bucket of {:?} {:?}, rank 0 of {:?} {:?}",
                    r + 1,
                    p.dims(),
                    p.dtype(),
                    acc.dims(),
                    acc.dtype()
                )));
            }
            let p = p.to_device(acc.device())?;
            acc = (acc + p)?;
        }
        let acc = acc.to_device(&device)?;
        // Nobody deposits the next bucket before every rank has read this one.
        let s = self.lock()?;
        let mut s = self.wait(s, "all_reduce_sum (read)")?;
        s.tensors[self.rank] = None;
        Ok(acc)
    }

    fn all_reduce_sum_f64(&self, values: &mut [f64]) -> Result<()> {
        let mut s = self.lock()?;
        s.values[self.rank] = Some(values.to_vec());
        let s = self.wait(s, "all_reduce_sum_f64 (deposit)")?;
        let mut sum: Option<Vec<f64>> = None;
        for (r, v) in s.values.iter().enumerate() {
            let v = v.as_ref().ok_or_else(|| distributed(format!("all_reduce_sum_f64: rank {r}'s values are missing")))?;
            if v.len() != values.len() {
                return Err(distributed(format!("all_reduce_sum_f64: rank {r} gave {} values, rank {} {}", v.len(), self.rank, values.len())));
            }
            match sum.as_mut() {
                None => sum = Some(v.clone()),
                Some(acc) => acc.iter_mut().zip(v).for_each(|(a, b)| *a += b),
            }
        }
        drop(s);
        if let Some(sum) = sum {
            values.copy_from_slice(&sum);
        }
        let s = self.lock()?;
        let mut s = self.wait(s, "all_reduce_sum_f64 (read)")?;
        s.values[self.rank] = None;
        Ok(())
    }
}

fn distributed(message: impl Into<String>) -> TrainError {
    TrainError::Distributed(message.into())
}

/// A bucket must be 1-D f32.
pub(crate) fn check_bucket(bucket: &Tensor) -> Result<()> {
    if bucket.rank() != 1 || bucket.dtype() != DType::F32 {
        return Err(distributed(format!("a gradient bucket must be a 1-D f32 tensor, got {:?} {:?}", bucket.dims(), bucket.dtype())));
    }
    Ok(())
}

/// The rank layout a launcher gives a process.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DistEnv {
    /// This process' rank, `0..world_size`.
    pub rank: usize,
    /// Number of processes.
    pub world_size: usize,
    /// The rank within this node: the CUDA device ordinal (`cuda:LOCAL_RANK`).
    pub local_rank: usize,
    /// What tells this launch from an earlier one, shared by its ranks (empty when the
    /// launcher sets nothing suitable): `BEVCON_RUN_ID`, else `SLURM_JOB_ID.SLURM_STEP_ID`,
    /// else `TORCHELASTIC_RUN_ID` (unless `none`), else `MASTER_ADDR:MASTER_PORT`. The id file
    /// carries it, so a file left by an earlier launch is never taken for this one's.
    pub session: String,
}

impl DistEnv {
    /// From the process environment ([`DistEnv::from_lookup`] of `std::env::var`).
    pub fn from_env() -> Result<Option<DistEnv>> {
        Self::from_lookup(|k| std::env::var(k).ok())
    }

    /// From `RANK` / `WORLD_SIZE` / `LOCAL_RANK` (torchrun), else `SLURM_PROCID` /
    /// `SLURM_NTASKS` / `SLURM_LOCALID` (srun); `None` when neither `WORLD_SIZE` nor
    /// `SLURM_NTASKS` is set. `LOCAL_RANK` (`SLURM_LOCALID`) defaults to the rank. Errors name the
    /// variable that is missing, not a number, or out of range. [`DistEnv::session`] as
    /// documented there.
    pub fn from_lookup(get: impl Fn(&str) -> Option<String>) -> Result<Option<DistEnv>> {
        let keys = if get("WORLD_SIZE").is_some() {
            ["RANK", "WORLD_SIZE", "LOCAL_RANK"]
        } else if get("SLURM_NTASKS").is_some() {
            ["SLURM_PROCID", "SLURM_NTASKS", "SLURM_LOCALID"]
        } else {
            return Ok(None);
        };
        let num = |k: &str| -> Result<Option<usize>> {
            match get(k) {
                None => Ok(None),
                Some(v) => v.trim().parse::<usize>().map(Some).map_err(|_| TrainError::config(k, format!("`{v}` is not a non-negative integer"))),
            }
        };
        let world_size = num(keys[1])?.ok_or_else(|| TrainError::config(keys[1], "not set"))?;
        let rank = num(keys[0])?.ok_or_else(|| TrainError::config(keys[0], format!("not set (but {} is)", keys[1])))?;
        let local_rank = num(keys[2])?.unwrap_or(rank);
        if world_size == 0 {
            return Err(TrainError::config(keys[1], "must be > 0"));
        }
        if rank >= world_size {
            return Err(TrainError::config(keys[0], format!("{rank} is not below {} = {world_size}", keys[1])));
        }
        let session = if let Some(id) = get("BEVCON_RUN_ID") {
            id
        } else if let Some(job) = get("SLURM_JOB_ID") {
            format!("{job}.{}", get("SLURM_STEP_ID").unwrap_or_default())
        } else if let Some(id) = get("TORCHELASTIC_RUN_ID").filter(|id| id != "none") {
            id
        } else if let (Some(addr), Some(port)) = (get("MASTER_ADDR"), get("MASTER_PORT")) {
            format!("{addr}:{port}")
        } else {
            String::new()
        };
        Ok(Some(DistEnv { rank, world_size, local_rank, session: session.trim().to_string() }))
    }
}

/// The environment variable that may carry rank 0's NCCL id as hex (256 digits), instead of
/// the id file.
pub const NCCL_ID_ENV: &str = "BEVCON_NCCL_ID";

/// Lowercase hex of `bytes`.
pub fn id_to_hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The bytes of a hex string of exactly `len` bytes (surrounding whitespace ignored).
pub fn id_from_hex(text: &str, len: usize) -> Result<Vec<u8>> {
    let t = text.trim();
    if t.len() != 2 * len || !t.is_ascii() {
        return Err(distributed(format!("an id must be {} hex digits, got {} characters", 2 * len, t.len())));
    }
    (0..len)
        .map(|i| u8::from_str_radix(&t[2 * i..2 * i + 2], 16).map_err(|_| distributed(format!("an id must be hex digits, got `{}`", &t[2 * i..2 * i + 2]))))
        .collect()
}

/// Writes `bytes` (rank 0's id) to `path` atomically as a line of hex and a line of `session`
/// ([`DistEnv::session`]): a temporary file in the same folder, synced, renamed into place, so
/// a poller never reads half an id.
pub fn write_id_file(path: &Path, bytes: &[u8], session: &str) -> Result<()> {
    use std::io::Write;
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "nccl_id".into());
    let tmp: PathBuf = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let mut f = std::fs::File::create(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    f.write_all(format!("{}\n{}\n", id_to_hex(bytes), session.trim()).as_bytes()).map_err(|e| TrainError::io(&tmp, e))?;
    f.sync_all().map_err(|e| TrainError::io(&tmp, e))?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(|e| TrainError::io(path, e))
}

/// Polls `path` (every 50 ms, up to `timeout`) for an id of `len` bytes that [`write_id_file`]
/// wrote for `session`. With an empty `session` (a launcher that sets nothing to tell launches
/// apart) the file must also be modified no earlier than `not_before`; a file of another
/// session, or older, is an earlier launch's and is waited past. Errors name the file and what
/// was found.
pub fn wait_for_id_file(path: &Path, len: usize, session: &str, not_before: SystemTime, timeout: Duration) -> Result<Vec<u8>> {
    let deadline = Instant::now() + timeout;
    let session = session.trim();
    loop {
        let last: String;
        match std::fs::metadata(path).and_then(|m| m.modified()) {
            Ok(modified) if !session.is_empty() || modified >= not_before => match std::fs::read_to_string(path) {
                Ok(text) => {
                    let mut lines = text.lines();
                    let (hex, theirs) = (lines.next().unwrap_or(""), lines.next().unwrap_or("").trim());
                    if theirs != session {
                        last = format!("only the id of session `{theirs}` (this is `{session}`: an earlier launch's)");
                    } else {
                        match id_from_hex(hex, len) {
                            Ok(id) => return Ok(id),
                            Err(e) => last = e.to_string(),
                        }
                    }
                }
                Err(e) => last = e.to_string(),
            },
            Ok(_) => last = "only a file older than this rank's start (an earlier launch's)".into(),
            Err(e) => last = e.to_string(),
        }
        if Instant::now() >= deadline {
            return Err(distributed(format!("no id from rank 0 in {} after {timeout:?}: {last}", path.display())));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Concatenates every rank's `local` (each may have its own length) in rank order: two sums
/// of zero-padded vectors, each slot written by one rank only (so the sums are exact).
pub(crate) fn all_gather_f64(reducer: &dyn GradReducer, local: &[f64]) -> Result<Vec<Vec<f64>>> {
    let (w, r) = (reducer.world_size(), reducer.rank());
    let mut lens = vec![0.0; w];
    lens[r] = local.len() as f64;
    reducer.all_reduce_sum_f64(&mut lens)?;
    let lens: Vec<usize> = lens.iter().map(|&l| l as usize).collect();
    let max = lens.iter().copied().max().unwrap_or(0);
    let mut buf = vec![0.0; w * max];
    buf[r * max..r * max + local.len()].copy_from_slice(local);
    reducer.all_reduce_sum_f64(&mut buf)?;
    Ok(lens.iter().enumerate().map(|(i, &l)| buf[i * max..i * max + l].to_vec()).collect())
}

/// Name lists as f64s: per list its length, then per name its byte count and bytes.
pub(crate) fn encode_names(lists: &[Vec<&str>]) -> Vec<f64> {
    let mut out = Vec::new();
    for list in lists {
        out.push(list.len() as f64);
        for name in list {
            out.push(name.len() as f64);
            out.extend(name.bytes().map(f64::from));
        }
    }
    out
}

/// The inverse of [`encode_names`] for `lists` lists.
pub(crate) fn decode_names(v: &[f64], lists: usize) -> Result<Vec<Vec<String>>> {
    let bad = || distributed("a rank sent a malformed list of loss names");
    let mut it = v.iter().map(|&x| x as usize);
    let mut out = Vec::with_capacity(lists);
    for _ in 0..lists {
        let n = it.next().ok_or_else(bad)?;
        let mut names = Vec::with_capacity(n);
        for _ in 0..n {
            let len = it.next().ok_or_else(bad)?;
            let bytes: Vec<u8> = (0..len).map(|_| it.next().and_then(|b| u8::try_from(b).ok()).ok_or_else(bad)).collect::<Result<_>>()?;
            names.push(String::from_utf8(bytes).map_err(|_| bad())?);
        }
        out.push(names);
    }
    if it.next().is_some() {
        return Err(bad());
    }
    Ok(out)
}

#[cfg(feature = "nccl")]
pub mod nccl {
    //! [`NcclReducer`]: one process per GPU, gradients summed by NCCL (cudarc's
    //! `nccl::safe::Comm::all_reduce` with `ReduceOp::Sum`) on the device's own candle stream,
    //! so the reduction is ordered after the backward kernels and before the optimizer's.
    use super::{distributed, wait_for_id_file, write_id_file, DistEnv, GradReducer, NCCL_ID_ENV};
    use crate::error::{Result, TrainError};
    use candle_core::backend::BackendStorage;
    use candle_core::cuda_backend::cudarc::nccl::safe::{Comm, Id, ReduceOp};
    use candle_core::cuda_backend::{CudaDevice, CudaStorage};
    use candle_core::{CpuStorage, CustomOp1, Device, Layout, Shape, Tensor};
    use std::path::Path;
    use std::time::{Duration, SystemTime};

    /// Bytes of an NCCL unique id.
    pub const ID_BYTES: usize = 128;

    /// A rank of an NCCL communicator over one CUDA device per process.
    pub struct NcclReducer {
        comm: Comm,
        device: CudaDevice,
    }

    // SAFETY: NCCL communicators may be used from any thread, one call at a time (NCCL user
    // guide, "Thread safety"); `NcclReducer` is `Send` but not `Sync`, and its methods take
    // `&self` from the one thread that owns it.
    unsafe impl Send for NcclReducer {}

    impl std::fmt::Debug for NcclReducer {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "NcclReducer(rank {} of {}, {:?})", self.comm.rank(), self.comm.world_size(), self.device)
        }
    }

    fn nccl_err(what: &str, e: candle_core::cuda_backend::cudarc::nccl::result::NcclError) -> TrainError {
        distributed(format!("NCCL {what} failed: {:?}", e.0))
    }

    /// A fresh NCCL unique id (rank 0 makes it once per run) as its 128 bytes.
    pub fn new_id() -> Result<[u8; ID_BYTES]> {
        let id = Id::new().map_err(|e| nccl_err("ncclGetUniqueId", e))?;
        Ok(id.internal().map(|c| c as u8))
    }

    impl NcclReducer {
        /// Joins the communicator of `world_size` ranks identified by `id` (rank 0's
        /// [`new_id`], the same bytes on every rank) as `rank`, on `device` (must be CUDA; the
        /// reductions run on its candle stream). Blocks until every rank has joined.
        pub fn new(device: &Device, rank: usize, world_size: usize, id: &[u8; ID_BYTES]) -> Result<Self> {
            let Device::Cuda(cuda) = device else {
                return Err(distributed(format!("NCCL needs a CUDA device, got {device:?}")));
            };
            if rank >= world_size {
                return Err(TrainError::config("rank", format!("{rank} is not below the world size {world_size}")));
            }
            let id = Id::uninit(id.map(|b| b as _));
            let comm = Comm::from_rank(cuda.cuda_stream(), rank, world_size, id).map_err(|e| nccl_err("ncclCommInitRank", e))?;
            Ok(Self { comm, device: cuda.clone() })
        }

        /// Joins the communicator described by the launcher's environment ([`DistEnv`]) on
        /// `device` (normally `cuda:LOCAL_RANK`): rank 0 makes the id and, unless it came in
        /// [`NCCL_ID_ENV`] (hex), writes it to `id_file` ([`write_id_file`]); the others take
        /// it from [`NCCL_ID_ENV`] or poll `id_file` for the id of this launch's
        /// [`DistEnv::session`] (with no session: a file written after `started`) for up to
        /// `timeout` ([`wait_for_id_file`]). After the communicator is up, a barrier, then rank 0
        /// removes the file.
        pub fn from_env(env: &DistEnv, device: &Device, id_file: &Path, started: SystemTime, timeout: Duration) -> Result<Self> {
            let from_env = match std::env::var(NCCL_ID_ENV) {
                Ok(hex) => Some(super::id_from_hex(&hex, ID_BYTES)?),
                Err(_) => None,
            };
            let bytes: Vec<u8> = match (from_env, env.rank) {
                (Some(b), _) => b,
                (None, 0) => {
                    let id = new_id()?;
                    write_id_file(id_file, &id, &env.session)?;
                    id.to_vec()
                }
                (None, _) => wait_for_id_file(id_file, ID_BYTES, &env.session, started, timeout)?,
            };
            let id: [u8; ID_BYTES] = bytes.as_slice().try_into().map_err(|_| distributed("the NCCL id is not 128 bytes"))?;
            let r = Self::new(device, env.rank, env.world_size, &id)?;
            r.barrier()?;
            if env.rank == 0 && std::env::var_os(NCCL_ID_ENV).is_none() {
                let _ = std::fs::remove_file(id_file);
            }
            Ok(r)
        }
    }

    /// The all-reduce as a candle op: reads the bucket's contiguous CUDA slice and writes the
    /// sum into a fresh one.
    struct AllReduce<'a> {
        comm: &'a Comm,
    }

    impl CustomOp1 for AllReduce<'_> {
        fn name(&self) -> &'static str {
            "nccl-all-reduce-sum"
        }

        fn cpu_fwd(&self, _storage: &CpuStorage, _layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
            candle_core::bail!("the NCCL all-reduce needs a CUDA tensor, got a CPU one")
        }

        fn cuda_fwd(&self, storage: &CudaStorage, layout: &Layout) -> candle_core::Result<(CudaStorage, Shape)> {
            let Some((start, end)) = layout.contiguous_offsets() else { candle_core::bail!("the NCCL all-reduce needs a contiguous tensor") };
            let src = storage.as_cuda_slice::<f32>()?;
            let src = src.slice(start..end);
            let device = storage.device().clone();
            // SAFETY: every element is written by the all-reduce before it is read.
            let mut dst = unsafe { device.alloc::<f32>(end - start)? };
            self.comm.all_reduce(&src, &mut dst, &ReduceOp::Sum).map_err(|e| candle_core::Error::Msg(format!("NCCL all_reduce failed: {:?}", e.0)))?;
            Ok((CudaStorage::wrap_cuda_slice(dst, device), layout.shape().clone()))
        }
    }

    impl GradReducer for NcclReducer {
        fn world_size(&self) -> usize {
            self.comm.world_size()
        }

        fn rank(&self) -> usize {
            self.comm.rank()
        }

        fn all_reduce_sum(&self, bucket: &Tensor) -> Result<Tensor> {
            super::check_bucket(bucket)?;
            let bucket = bucket.contiguous()?;
            Ok(bucket.apply_op1_no_bwd(&AllReduce { comm: &self.comm })?)
        }

        fn all_reduce_sum_f64(&self, values: &mut [f64]) -> Result<()> {
            if values.is_empty() {
                return Ok(());
            }
            let stream = self.device.cuda_stream();
            let mut buf = stream.clone_htod(&*values).map_err(|e| distributed(format!("copying {} values to the GPU: {e:?}", values.len())))?;
            self.comm.all_reduce_in_place(&mut buf, &ReduceOp::Sum).map_err(|e| nccl_err("all_reduce (f64)", e))?;
            stream.memcpy_dtoh(&buf, values).map_err(|e| distributed(format!("copying {} values from the GPU: {e:?}", values.len())))?;
            Ok(())
        }
    }
}
