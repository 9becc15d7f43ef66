//! `bevcon train` as one rank of a data-parallel run: one process per GPU started by the
//! user's launcher (`torchrun`-style `RANK` / `WORLD_SIZE` / `LOCAL_RANK`, or srun's
//! `SLURM_PROCID` / `SLURM_NTASKS` / `SLURM_LOCALID`), gradients all-reduced by NCCL
//! (`bevcon_train::distributed`; feature `nccl`). Rank 0 alone writes the run folder (config,
//! log, checkpoints, plots, validation and the final evaluation); every rank reads the same
//! config, dataset and (on resume) checkpoint.

use anyhow::{anyhow, bail, Result};
use bevcon_train::{DistEnv, GradReducer};
use std::path::Path;

/// The launcher's rank layout, when it asks for more than one rank.
pub fn launcher_ranks() -> Result<Option<DistEnv>> {
    let env = DistEnv::from_env().map_err(|e| anyhow!("the launcher's rank environment: {e}"))?;
    Ok(env.filter(|e| e.world_size > 1))
}

/// The device of a rank: `cuda:LOCAL_RANK`, whatever CUDA device `train.device` names (each
/// rank has its own GPU); a CPU `train.device` is refused.
pub fn rank_device(env: &DistEnv, configured: &str) -> Result<String> {
    if configured != "cuda" && !configured.starts_with("cuda:") {
        bail!(
            "train.device `{configured}`: a run of {} ranks (WORLD_SIZE / SLURM_NTASKS) needs train.device cuda (rank {} takes cuda:{}); CPU data parallelism is train.workers",
            env.world_size,
            env.rank,
            env.local_rank
        );
    }
    Ok(format!("cuda:{}", env.local_rank))
}

/// Joins the run's NCCL communicator on `device` (rank 0's id through `OUT/nccl_id`, or
/// `BEVCON_NCCL_ID`; see `NcclReducer::from_env`). The other ranks wait up to 10 minutes for
/// rank 0's id.
#[cfg(feature = "nccl")]
pub fn join(env: &DistEnv, device: &candle_core::Device, out: &Path) -> Result<Box<dyn GradReducer>> {
    use bevcon_train::distributed::nccl::NcclReducer;
    use std::time::{Duration, SystemTime};
    // An id file older than this process (minus a margin for the launcher's spread) is an
    // earlier run's.
    let started = SystemTime::now() - Duration::from_secs(120);
    std::fs::create_dir_all(out).map_err(|e| anyhow!("creating {}: {e}", out.display()))?;
    let r = NcclReducer::from_env(env, device, &out.join("nccl_id"), started, Duration::from_secs(600))
        .map_err(|e| anyhow!("rank {} of {}: joining the NCCL communicator: {e}", env.rank, env.world_size))?;
    Ok(Box::new(r))
}

/// Without the `nccl` feature: refused, naming the feature.
#[cfg(not(feature = "nccl"))]
pub fn join(env: &DistEnv, _device: &candle_core::Device, _out: &Path) -> Result<Box<dyn GradReducer>> {
    bail!(
        "the launcher asks for {} ranks (WORLD_SIZE / SLURM_NTASKS) but this bevcon was built without the `nccl` feature (scripts/cuda_build.sh --nccl)",
        env.world_size
    )
}

/// One agreement over the ranks: every rank learns whether any failed (a failed rank returns
/// its own error, the others an error naming it), so no rank is left waiting in a collective.
pub fn agree<T>(reducer: &dyn GradReducer, what: &str, result: Result<T>) -> Result<T> {
    let (world, rank) = (reducer.world_size(), reducer.rank());
    let mut failed = vec![0.0; world];
    if result.is_err() {
        failed[rank] = 1.0;
    }
    let sync = reducer.all_reduce_sum_f64(&mut failed);
    let value = result?;
    sync.map_err(|e| anyhow!("rank {rank}: waiting for the other ranks ({what}): {e}"))?;
    let ranks: Vec<usize> = failed.iter().enumerate().filter(|(_, f)| **f > 0.0).map(|(r, _)| r).collect();
    if !ranks.is_empty() {
        bail!("rank(s) {ranks:?} failed {what} (their own output says why); rank {rank} stops too");
    }
    Ok(value)
}

/// Holds a rank's reducer while the run is set up: dropped early (an error returned with `?`),
/// it takes part in the agreement as failed, so the other ranks stop instead of waiting;
/// [`SetupGuard::ready`] agrees as succeeded and hands the reducer over.
pub struct SetupGuard {
    reducer: Option<Box<dyn GradReducer>>,
}

impl SetupGuard {
    /// Guards `reducer` (`None` for a single-process run: nothing to agree on).
    pub fn new(reducer: Option<Box<dyn GradReducer>>) -> Self {
        SetupGuard { reducer }
    }

    /// Agrees with the other ranks that every one is set up; the reducer.
    pub fn ready(mut self) -> Result<Option<Box<dyn GradReducer>>> {
        match self.reducer.take() {
            None => Ok(None),
            Some(r) => {
                agree(r.as_ref(), "while setting up the run", Ok(()))?;
                Ok(Some(r))
            }
        }
    }
}

impl Drop for SetupGuard {
    fn drop(&mut self) {
        if let Some(r) = self.reducer.take() {
            let _ = agree::<()>(r.as_ref(), "while setting up the run", Err(anyhow!("this rank's setup failed")));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bevcon_train::LocalReducer;

    #[test]
    fn a_rank_takes_its_local_gpu_and_a_cpu_device_is_refused() {
        let env = DistEnv { rank: 3, world_size: 4, local_rank: 1, session: String::new() };
        assert_eq!(rank_device(&env, "cuda:0").unwrap(), "cuda:1");
        assert_eq!(rank_device(&env, "cuda").unwrap(), "cuda:1");
        let e = rank_device(&env, "cpu").unwrap_err().to_string();
        assert!(e.contains("train.device `cpu`") && e.contains("4 ranks") && e.contains("cuda:1"), "{e}");
    }

    #[test]
    fn a_failed_setup_stops_the_other_ranks() {
        let group = LocalReducer::group(2).unwrap();
        let outs: Vec<Result<bool>> = std::thread::scope(|s| {
            let hs: Vec<_> = group
                .into_iter()
                .map(|r| {
                    s.spawn(move || {
                        let rank = r.rank();
                        let guard = SetupGuard::new(Some(Box::new(r)));
                        let setup = || -> Result<SetupGuard> {
                            if rank == 1 {
                                bail!("rank 1 has no dataset");
                            }
                            Ok(guard)
                        };
                        let guard = setup()?;
                        guard.ready().map(|r| r.is_some())
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert!(outs[1].as_ref().unwrap_err().to_string().contains("no dataset"));
        let e = outs[0].as_ref().unwrap_err().to_string();
        assert!(e.contains("rank(s) [1] failed while setting up the run"), "{e}");
    }
}
