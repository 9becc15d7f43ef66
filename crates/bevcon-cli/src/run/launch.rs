//! `bevcon train --gpus N` on one node, no launcher: the flag validated into [`Gpus`], the
//! ranks' command lines ([`child_plan`]) and their supervision ([`run_children`]).
//!
//! With `N > 1` the parent does not train: it starts its own binary `N` times with its own
//! arguments minus `--gpus`, plus `--set train.device=cuda:i`, each with the variables a
//! torchrun-style launcher sets (`RANK` = `LOCAL_RANK` = `i`, `WORLD_SIZE` = `N`) and one
//! `BEVCON_RUN_ID` for the launch, so the ranks take the path of `crate::run::distributed`
//! (rank 0 writes the NCCL id to `OUT/nccl_id` for this session, the others read it; an id left
//! there by an earlier launch is another session's and never joined). It waits for every rank;
//! once one fails, the others get [`GRACE`] to stop by themselves, then are killed.

use anyhow::{anyhow, bail, Context, Result};
use std::ffi::{OsStr, OsString};
use std::io::{BufRead, BufReader, Read, Write};
use std::process::{Child, Command, Stdio};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The flag, as errors and the plan spell it.
pub const GPUS_FLAG: &str = "--gpus";

/// The config key of the training device (`--set train.device=cuda:i`).
pub const DEVICE_KEY: &str = "train.device";

/// The variable that tells one launch's ranks from an earlier launch's (`DistEnv::session`).
const RUN_ID_ENV: &str = "BEVCON_RUN_ID";

/// The variables that make `bevcon train` one rank of a launcher's run (`DistEnv`): torchrun's
/// always, SLURM's when it asks for more than one task (`SLURM_NTASKS` != 1).
const TORCHRUN_VARS: [&str; 3] = ["RANK", "WORLD_SIZE", "LOCAL_RANK"];
const SLURM_VARS: [&str; 3] = ["SLURM_PROCID", "SLURM_NTASKS", "SLURM_LOCALID"];

/// `--gpus`, validated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Gpus {
    /// No `--gpus`: the run as without the flag (`train.device` from the config, a
    /// launcher's rank variables honoured).
    Unset,
    /// `--gpus 1`: this process trains, on `cuda:0`.
    One,
    /// `--gpus N`, `N >= 2`: this process starts `N` ranks and waits for them.
    Spawn(usize),
}

impl Gpus {
    /// The `--set` override this process applies itself (`--gpus 1`: `train.device=cuda:0`).
    pub fn device_override(self) -> Option<String> {
        match self {
            Gpus::One => Some(format!("{DEVICE_KEY}=cuda:0")),
            Gpus::Unset | Gpus::Spawn(_) => None,
        }
    }
}

/// Validates `--gpus` (`flag`) against the environment (`get`: a variable's value) and the
/// build (`nccl_built`: the binary has the `nccl` feature): `0` is refused; any `N` is refused
/// under a launcher that already sets rank variables (one or the other); `N > 1` needs the
/// `nccl` feature. Every error names the flag.
pub fn validate_gpus(flag: Option<usize>, get: impl Fn(&str) -> Option<String>, nccl_built: bool) -> Result<Gpus> {
    let Some(n) = flag else {
        return Ok(Gpus::Unset);
    };
    if n == 0 {
        bail!("{GPUS_FLAG} 0: the number of GPUs must be at least 1 (leave {GPUS_FLAG} out to train on train.device)");
    }
    let set = launcher_vars(&get);
    if !set.is_empty() {
        bail!(
            "{GPUS_FLAG} {n} starts its own ranks, but a launcher's rank variables are set ({}): use one or the other (under a launcher, leave {GPUS_FLAG} out: it starts one bevcon train per GPU; for {GPUS_FLAG}, unset them)",
            set.join(", ")
        );
    }
    if n == 1 {
        return Ok(Gpus::One);
    }
    if !nccl_built {
        bail!("{GPUS_FLAG} {n}: several GPUs need NCCL, and this bevcon was built without the `nccl` feature: build it with scripts/cuda_build.sh --nccl (or use {GPUS_FLAG} 1)");
    }
    Ok(Gpus::Spawn(n))
}

/// The launcher rank variables that are set, as `NAME=value`: `RANK`, `WORLD_SIZE`,
/// `LOCAL_RANK` whenever set; SLURM's (`SLURM_PROCID`, `SLURM_NTASKS`, `SLURM_LOCALID`) when
/// `SLURM_NTASKS` is set and not `1` (a one-task allocation is where `--gpus` belongs).
pub fn launcher_vars(get: impl Fn(&str) -> Option<String>) -> Vec<String> {
    let mut out: Vec<String> = TORCHRUN_VARS.iter().filter_map(|k| get(k).map(|v| format!("{k}={v}"))).collect();
    if get("SLURM_NTASKS").is_some_and(|v| v.trim() != "1") {
        out.extend(SLURM_VARS.iter().filter_map(|k| get(k).map(|v| format!("{k}={v}"))));
    }
    out
}

/// One process to start: what [`run_children`] runs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChildSpec {
    /// How errors name it (`rank 1`).
    pub name: String,
    /// The program.
    pub program: OsString,
    /// Its arguments (without the program).
    pub args: Vec<OsString>,
    /// Variables set on top of the parent's environment.
    pub env: Vec<(String, String)>,
    /// The parent's variables it does not inherit.
    pub env_remove: Vec<String>,
    /// `None`: stdout and stderr are the parent's; `Some(p)`: each line of them goes to the
    /// parent's with `p` in front.
    pub prefix: Option<String>,
}

/// The ranks of `bevcon train --gpus n`: `program` (this binary) with `args` (this process'
/// arguments after the program name) minus every `--gpus N` / `--gpus=N`, plus
/// `--set train.device=cuda:i`; `RANK` = `LOCAL_RANK` = `i`, `WORLD_SIZE` = `n`,
/// `BEVCON_RUN_ID` = `session` (the id file's session), `BEVCON_NCCL_ID` not inherited (the id
/// goes through `OUT/nccl_id`). Rank 0 keeps the terminal (its progress bar); the other ranks'
/// lines are prefixed `[rank i] `.
pub fn child_plan(n: usize, program: &OsStr, args: &[OsString], session: &str) -> Result<Vec<ChildSpec>> {
    let base = strip_gpus(args)?;
    Ok((0..n)
        .map(|i| {
            let mut a = base.clone();
            a.push("--set".into());
            a.push(format!("{DEVICE_KEY}=cuda:{i}").into());
            ChildSpec {
                name: format!("rank {i}"),
                program: program.to_os_string(),
                args: a,
                env: vec![
                    ("RANK".into(), i.to_string()),
                    ("LOCAL_RANK".into(), i.to_string()),
                    ("WORLD_SIZE".into(), n.to_string()),
                    (RUN_ID_ENV.into(), session.to_string()),
                ],
                env_remove: vec![bevcon_train::distributed::NCCL_ID_ENV.into()],
                prefix: (i > 0).then(|| format!("[rank {i}] ")),
            }
        })
        .collect())
}

/// `args` without `--gpus N` and `--gpus=N` (an error when there is none: the plan is for a
/// command line that has the flag).
fn strip_gpus(args: &[OsString]) -> Result<Vec<OsString>> {
    let eq = format!("{GPUS_FLAG}=");
    let mut out = Vec::with_capacity(args.len());
    let mut found = false;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if a == GPUS_FLAG {
            it.next().ok_or_else(|| anyhow!("{GPUS_FLAG} without a value"))?;
            found = true;
        } else if a.to_str().is_some_and(|s| s.starts_with(&eq)) {
            found = true;
        } else {
            out.push(a.clone());
        }
    }
    if !found {
        bail!("{GPUS_FLAG} is not in the command line {args:?} (spell it `{GPUS_FLAG} N`)");
    }
    Ok(out)
}

/// Copies `from` to `to` line by line, `prefix` before each line (a last line without a
/// newline gets one); each line is one write, so lines of several copiers do not interleave.
pub fn copy_prefixed(from: impl Read, mut to: impl Write, prefix: &str) -> std::io::Result<()> {
    let mut r = BufReader::new(from);
    let mut line = Vec::new();
    loop {
        line.clear();
        if r.read_until(b'\n', &mut line)? == 0 {
            return Ok(());
        }
        let mut out = Vec::with_capacity(prefix.len() + line.len() + 1);
        out.extend_from_slice(prefix.as_bytes());
        out.extend_from_slice(&line);
        if !line.ends_with(b"\n") {
            out.push(b'\n');
        }
        to.write_all(&out)?;
        to.flush()?;
    }
}

/// How often [`run_children`] looks at the children.
const POLL: Duration = Duration::from_millis(50);

/// How long the ranks still running get, once one has failed, to end by themselves (a rank
/// that learns of a peer's failure stops with its own message) before they are killed.
pub const GRACE: Duration = Duration::from_secs(2);

struct Running {
    name: String,
    child: Child,
    /// Exited (or no longer waitable).
    done: bool,
}

/// Starts every spec, then waits for all of them. When one exits unsuccessfully, the others
/// get `grace` to end by themselves, then those still running are killed and reaped; when one
/// fails to start, those started are killed at once. The error names each failed child with
/// its exit status, and those stopped. `Ok` when every child exited 0.
pub fn run_children(specs: Vec<ChildSpec>, grace: Duration) -> Result<()> {
    let mut running: Vec<Running> = Vec::with_capacity(specs.len());
    let mut copiers: Vec<JoinHandle<()>> = Vec::new();
    for spec in specs {
        let mut cmd = Command::new(&spec.program);
        cmd.args(&spec.args).stdin(Stdio::null());
        for k in &spec.env_remove {
            cmd.env_remove(k);
        }
        cmd.envs(spec.env.iter().map(|(k, v)| (k, v)));
        if spec.prefix.is_some() {
            cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
        }
        let mut child = match cmd.spawn() {
            Ok(c) => c,
            Err(e) => {
                let mut failed = vec![format!("starting {} ({}): {e}", spec.name, spec.program.to_string_lossy())];
                let stopped = stop(&mut running, &mut failed);
                join(copiers);
                return Err(anyhow!("{}{}", failed.join("; "), stopped_note(&stopped)));
            }
        };
        if let Some(p) = &spec.prefix {
            if let Some(o) = child.stdout.take() {
                let p = p.clone();
                copiers.push(std::thread::spawn(move || {
                    let _ = copy_prefixed(o, std::io::stdout(), &p);
                }));
            }
            if let Some(e) = child.stderr.take() {
                let p = p.clone();
                copiers.push(std::thread::spawn(move || {
                    let _ = copy_prefixed(e, std::io::stderr(), &p);
                }));
            }
        }
        running.push(Running { name: spec.name, child, done: false });
    }
    let mut failed = Vec::new();
    let mut deadline: Option<Instant> = None;
    loop {
        for r in running.iter_mut().filter(|r| !r.done) {
            match r.child.try_wait() {
                Ok(Some(s)) => {
                    r.done = true;
                    if !s.success() {
                        failed.push(format!("{} exited with {s}", r.name));
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    failed.push(format!("{}: waiting for it failed: {e}", r.name));
                    let _ = r.child.kill();
                    r.done = true;
                }
            }
        }
        let all_done = running.iter().all(|r| r.done);
        if !failed.is_empty() {
            let until = *deadline.get_or_insert_with(|| Instant::now() + grace);
            if all_done || Instant::now() >= until {
                let stopped = stop(&mut running, &mut failed);
                join(copiers);
                return Err(anyhow!("{}{}", failed.join("; "), stopped_note(&stopped)));
            }
        } else if all_done {
            join(copiers);
            return Ok(());
        }
        std::thread::sleep(POLL);
    }
}

/// Kills and reaps every child still running; their names. One that has meanwhile failed by
/// itself is added to `failed` instead.
fn stop(running: &mut [Running], failed: &mut Vec<String>) -> Vec<String> {
    let mut stopped = Vec::new();
    for r in running.iter_mut().filter(|r| !r.done) {
        r.done = true;
        if let Ok(Some(s)) = r.child.try_wait() {
            if !s.success() {
                failed.push(format!("{} exited with {s}", r.name));
            }
            continue;
        }
        // Gone between the look and here: the kill hits the zombie, the wait reaps it.
        let _ = r.child.kill();
        let _ = r.child.wait();
        stopped.push(r.name.clone());
    }
    stopped
}

fn stopped_note(stopped: &[String]) -> String {
    if stopped.is_empty() {
        String::new()
    } else {
        format!("; stopped {}", stopped.join(", "))
    }
}

fn join(copiers: Vec<JoinHandle<()>>) {
    for c in copiers {
        let _ = c.join();
    }
}

/// A session id for one `--gpus` launch (process id and clock), never an earlier launch's.
pub fn new_session() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    format!("bevcon-gpus-{}-{nanos}", std::process::id())
}

/// Runs the ranks of `bevcon train --gpus n` (this binary, this command line) and waits for
/// them ([`run_children`] with [`GRACE`]); `id_file` (`OUT/nccl_id`) is removed before (an
/// earlier launch's) and after (left by a rank 0 that died before removing it).
pub fn spawn_ranks(n: usize, id_file: &std::path::Path, quiet: bool) -> Result<()> {
    let program = std::env::current_exe().context("locating this bevcon binary to start the ranks")?;
    let args: Vec<OsString> = std::env::args_os().skip(1).collect();
    let session = new_session();
    let specs = child_plan(n, program.as_os_str(), &args, &session)?;
    let _ = std::fs::remove_file(id_file);
    if !quiet {
        eprintln!("{GPUS_FLAG} {n}: starting {n} ranks of {} on cuda:0 .. cuda:{} (session {session}, NCCL id through {})", program.display(), n.saturating_sub(1), id_file.display());
    }
    let result = run_children(specs, GRACE);
    let _ = std::fs::remove_file(id_file);
    result.with_context(|| format!("bevcon train {GPUS_FLAG} {n}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;
    use std::path::Path;
    use std::time::Instant;

    fn env(vars: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = vars.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        move |k| m.get(k).cloned()
    }

    fn os(v: &[&str]) -> Vec<OsString> {
        v.iter().map(OsString::from).collect()
    }

    #[test]
    fn absent_gpus_changes_nothing_and_one_gpu_is_cuda_0_here() {
        // Unset, whatever the environment or the build: no override, no ranks.
        for e in [env(&[]), env(&[("RANK", "1"), ("WORLD_SIZE", "4")])] {
            for nccl in [false, true] {
                let g = validate_gpus(None, &e, nccl).unwrap();
                assert_eq!(g, Gpus::Unset);
                assert_eq!(g.device_override(), None);
            }
        }
        for nccl in [false, true] {
            let g = validate_gpus(Some(1), env(&[]), nccl).unwrap();
            assert_eq!(g, Gpus::One);
            assert_eq!(g.device_override().as_deref(), Some("train.device=cuda:0"));
        }
        assert_eq!(validate_gpus(Some(4), env(&[]), true).unwrap(), Gpus::Spawn(4));
        assert_eq!(Gpus::Spawn(4).device_override(), None);
    }

    #[test]
    fn gpus_errors_name_the_flag() {
        let e = validate_gpus(Some(0), env(&[]), true).unwrap_err().to_string();
        assert!(e.contains("--gpus 0") && e.contains("at least 1"), "{e}");
        let e = validate_gpus(Some(2), env(&[]), false).unwrap_err().to_string();
        assert!(e.contains("--gpus 2") && e.contains("`nccl` feature") && e.contains("scripts/cuda_build.sh --nccl"), "{e}");
        for n in [1, 2] {
            let e = validate_gpus(Some(n), env(&[("RANK", "1")]), true).unwrap_err().to_string();
            assert!(e.contains(&format!("--gpus {n}")) && e.contains("RANK=1") && e.contains("one or the other"), "{e}");
        }
        // Under a launcher, the launcher error comes first even without NCCL.
        let e = validate_gpus(Some(2), env(&[("WORLD_SIZE", "2"), ("LOCAL_RANK", "0")]), false).unwrap_err().to_string();
        assert!(e.contains("WORLD_SIZE=2, LOCAL_RANK=0") && !e.contains("nccl"), "{e}");
        // srun with several tasks is a launcher; a one-task SLURM allocation is not.
        let e = validate_gpus(Some(2), env(&[("SLURM_NTASKS", "8"), ("SLURM_PROCID", "3")]), true).unwrap_err().to_string();
        assert!(e.contains("SLURM_PROCID=3, SLURM_NTASKS=8"), "{e}");
        assert_eq!(validate_gpus(Some(2), env(&[("SLURM_NTASKS", "1"), ("SLURM_PROCID", "0")]), true).unwrap(), Gpus::Spawn(2));
    }

    #[test]
    fn the_plan_for_two_gpus_is_the_command_line_without_gpus_one_rank_per_device() {
        let args = os(&["train", "--config", "c.yaml", "--gpus", "2", "--set", "train.max_steps=5", "--out", "runs/x"]);
        let plan = child_plan(2, OsStr::new("/bin/bevcon"), &args, "s1").unwrap();
        assert_eq!(plan.len(), 2);
        for (i, c) in plan.iter().enumerate() {
            assert_eq!(c.name, format!("rank {i}"));
            assert_eq!(c.program, "/bin/bevcon");
            let want = ["train", "--config", "c.yaml", "--set", "train.max_steps=5", "--out", "runs/x", "--set", &format!("train.device=cuda:{i}")];
            assert_eq!(c.args, os(&want));
            let e: Vec<(&str, &str)> = c.env.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
            let (r, w) = (i.to_string(), "2".to_string());
            assert_eq!(e, [("RANK", r.as_str()), ("LOCAL_RANK", r.as_str()), ("WORLD_SIZE", w.as_str()), ("BEVCON_RUN_ID", "s1")]);
            assert_eq!(c.env_remove, ["BEVCON_NCCL_ID"]);
        }
        assert_eq!(plan[0].prefix, None);
        assert_eq!(plan[1].prefix.as_deref(), Some("[rank 1] "));
        // `--gpus=N` is removed the same way; the plan needs the flag.
        let plan = child_plan(3, OsStr::new("b"), &os(&["train", "--gpus=3", "--quiet"]), "s").unwrap();
        assert_eq!(plan[2].args, os(&["train", "--quiet", "--set", "train.device=cuda:2"]));
        assert!(child_plan(2, OsStr::new("b"), &os(&["train"]), "s").unwrap_err().to_string().contains("--gpus is not in"));
    }

    #[test]
    fn prefixed_copy_keeps_lines_whole() {
        let mut out = Vec::new();
        copy_prefixed(&b"a\nbc\n\nlast"[..], &mut out, "[rank 1] ").unwrap();
        assert_eq!(String::from_utf8(out).unwrap(), "[rank 1] a\n[rank 1] bc\n[rank 1] \n[rank 1] last\n");
    }

    fn sh(name: &str, script: &str, prefix: Option<&str>) -> ChildSpec {
        ChildSpec {
            name: name.into(),
            program: "sh".into(),
            args: os(&["-c", script]),
            env: vec![("BEVCON_LAUNCH_TEST".into(), name.into())],
            env_remove: vec![],
            prefix: prefix.map(String::from),
        }
    }

    #[test]
    fn every_child_succeeding_is_ok_and_each_gets_its_environment() {
        let dir = tempfile::tempdir().unwrap();
        let specs: Vec<ChildSpec> = (0..3)
            .map(|i| {
                let f = dir.path().join(format!("{i}.txt"));
                sh(&format!("rank {i}"), &format!("sleep 0.{i}; echo \"$BEVCON_LAUNCH_TEST\" > '{}'; echo out-{i}", f.display()), (i > 0).then_some("[x] "))
            })
            .collect();
        run_children(specs, GRACE).unwrap();
        for i in 0..3 {
            assert_eq!(std::fs::read_to_string(dir.path().join(format!("{i}.txt"))).unwrap(), format!("rank {i}\n"));
        }
    }

    #[test]
    fn a_failing_child_stops_the_others_after_the_grace_and_is_named_with_its_status() {
        let dir = tempfile::tempdir().unwrap();
        let pid_file = dir.path().join("sleeper.pid");
        let sleeper = sh("rank 0", &format!("echo $$ > '{}'; exec sleep 30", pid_file.display()), None);
        let failer = sh("rank 1", "sleep 0.5; exit 3", Some("[rank 1] "));
        let t = Instant::now();
        let e = run_children(vec![sleeper, failer], Duration::from_millis(300)).unwrap_err().to_string();
        let took = t.elapsed();
        assert!(took >= Duration::from_millis(800) && took < Duration::from_secs(5), "took {took:?}");
        assert_eq!(e, "rank 1 exited with exit status: 3; stopped rank 0");
        // The sleeper is gone (killed and reaped), not left running its 30 s.
        let pid = std::fs::read_to_string(&pid_file).unwrap().trim().to_string();
        assert!(!pid.is_empty());
        assert!(!Path::new(&format!("/proc/{pid}")).exists(), "the sleeping child {pid} still exists");
    }

    #[test]
    fn a_child_failing_within_the_grace_is_named_too_and_one_that_succeeds_is_not() {
        let t = Instant::now();
        let specs = vec![
            sh("rank 0", "sleep 0.2; exit 3", None),
            sh("rank 1", "sleep 0.4; exit 0", None),
            sh("rank 2", "sleep 0.6; exit 4", None),
            sh("rank 3", "exec sleep 30", None),
        ];
        let e = run_children(specs, Duration::from_secs(2)).unwrap_err().to_string();
        assert!(t.elapsed() < Duration::from_secs(5), "took {:?}", t.elapsed());
        assert_eq!(e, "rank 0 exited with exit status: 3; rank 2 exited with exit status: 4; stopped rank 3");
    }

    #[test]
    fn a_child_that_cannot_start_stops_those_already_started() {
        let t = Instant::now();
        let missing = ChildSpec { program: "/nonexistent/bevcon-launch-test".into(), ..sh("rank 1", "", None) };
        let e = run_children(vec![sh("rank 0", "exec sleep 30", None), missing], GRACE).unwrap_err().to_string();
        assert!(t.elapsed() < Duration::from_secs(5));
        assert!(e.starts_with("starting rank 1 (/nonexistent/bevcon-launch-test)") && e.ends_with("; stopped rank 0"), "{e}");
    }
}
