//! `bevcon ablate --config C --variants V.yaml (--seeds N | --seed-list 0,1,2) --out DIR
//! [--set k=v ...] [--only a,b] [--dry-run]`: the paper's ablation tables in miniature.
//!
//! Every variant of the variants file (a set of config overrides) is trained for every seed by
//! the code path of `bevcon train`, in this process, then evaluated on the evaluation split.
//! The config of a run is the base config + the variant's `set` + `--set` + the seed
//! (`train.seed=S`, `data.loader.seed=S`), applied in that order exactly like `--set` overrides;
//! every run's config is parsed and validated before the first run starts.
//!
//! ```text
//! DIR/runs/<variant>/seed<S>/   one `bevcon train --out` folder per run (config.yaml,
//!                               train.jsonl, checkpoints/, eval/, metrics.json, loss.png, ...)
//! DIR/results.md                the table: NDS, mAP, mATE, mASE, mAOE, mAVE, mAAE as mean ± std;
//!                               per variant against the baseline (`--baseline`, default the
//!                               first), each seed's ΔmAP / ΔNDS and the mean with a 95 % paired-t
//!                               interval, on the main held-out split and on the `--fresh-set` one
//! DIR/runs.json                 every run: variant, seed, status, metrics, per-class AP, ...
//! DIR/curves.png                loss curves per variant (mean over seeds, smoothed), validation
//! ```
//!
//! Resume: a run whose `metrics.json` and `eval/metrics_summary.json` exist is done (skipped); a
//! run with a checkpoint but no final metrics is resumed (`bevcon train --resume`); any other
//! starts fresh (a log left by an attempt that wrote no checkpoint is removed first). A run
//! folder whose `config.yaml` differs from the run's config now is an error (the results would
//! not be comparable). The tables are rewritten after every run, and cover every seed with a run
//! folder under `--out` as well as this invocation's (so `--seed-list 0`, then `--seed-list 1`
//! tabulate both seeds); a seed whose folders hold another config is left out of them.

use anyhow::{anyhow, bail, Context, Result};
use bevcon_eval::pyjson::{from_py_slice, PyFloat};
use bevcon_train::plot::{series_from_records, Series};
use bevcon_train::{plot_panels, read_jsonl, Panel, PlotConfig};
use serde::Deserialize;
use serde_json::{json, Map, Value as Json};
use serde_norway::{Mapping, Value};
use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::cmd::train::{train, TrainJob};
use crate::config::{Override, RunConfig};

/// Arguments of `bevcon ablate`.
#[derive(clap::Args, Debug)]
pub struct AblateArgs {
    /// The base run config (YAML), shared by every variant.
    #[arg(long)]
    pub config: PathBuf,
    /// The variants file (YAML: `title`, `variants: [{name, label, set: {KEY.PATH: VALUE}}]`).
    #[arg(long)]
    pub variants: PathBuf,
    /// Train every variant with the seeds 0..N.
    #[arg(long, value_name = "N", conflicts_with = "seed_list")]
    pub seeds: Option<u64>,
    /// Train every variant with these seeds (comma-separated).
    #[arg(long = "seed-list", value_name = "S,S,...", value_delimiter = ',')]
    pub seed_list: Option<Vec<u64>>,
    /// Output folder (runs/<variant>/seed<S>/, results.md, runs.json, curves.png).
    #[arg(long)]
    pub out: PathBuf,
    /// Override a config value of every variant: KEY.PATH=VALUE (VALUE is YAML), repeatable;
    /// applied after the variant's own `set`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Train only these variants (comma-separated names); the tables show every variant.
    #[arg(long, value_name = "NAME,...", value_delimiter = ',')]
    pub only: Option<Vec<String>>,
    /// Validate every config and print what would run (done, resumed, fresh); train nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// No progress bars (the per-run lines are still printed).
    #[arg(long)]
    pub quiet: bool,
    /// The variant every other is compared with, seed by seed (default: the first variant).
    #[arg(long, value_name = "NAME")]
    pub baseline: Option<String>,
    /// A second held-out set: every done run's checkpoint is also evaluated with its config
    /// plus these overrides (KEY.PATH=VALUE, repeatable; e.g. `data.dataroot=W2` and the
    /// `data.synth.*` keys of a freshly generated world), into `runs/<variant>/seed<S>/eval_fresh/`.
    #[arg(long = "fresh-set", value_name = "KEY=VALUE")]
    pub fresh_set: Vec<String>,
}

/// A variants file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantsFile {
    /// The table's title (the heading of `results.md`).
    #[serde(default)]
    pub title: Option<String>,
    /// The variants, in table order.
    pub variants: Vec<VariantSpec>,
}

/// One variant: a name (its run folder), a label (the table's setting column) and overrides.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantSpec {
    /// Letters, digits, `_`, `-` and `.` (not first).
    pub name: String,
    /// Default: the name.
    #[serde(default)]
    pub label: Option<String>,
    /// `KEY.PATH: VALUE` overrides, applied like `--set KEY.PATH=VALUE`, in order.
    #[serde(default)]
    pub set: Mapping,
}

/// The config keys the seeds set (a variant or `--set` must not).
const SEED_KEYS: [&str; 2] = ["train.seed", "data.loader.seed"];

/// The table's metrics: key in `runs.json`, column header.
const METRICS: [(&str, &str); 7] =
    [("nds", "NDS ↑"), ("map", "mAP ↑"), ("mate", "mATE ↓"), ("mase", "mASE ↓"), ("maoe", "mAOE ↓"), ("mave", "mAVE ↓"), ("maae", "mAAE ↓")];

/// The devkit's `tp_errors` keys of mATE .. mAAE.
const TP_KEYS: [&str; 5] = ["trans_err", "scale_err", "orient_err", "vel_err", "attr_err"];

/// A checked variant.
struct Variant {
    name: String,
    label: String,
    /// Its `set`, as `key=value` texts.
    overrides: Vec<String>,
}

/// One run: a variant and a seed, with its resolved config.
struct RunPlan {
    variant: usize,
    seed: u64,
    dir: PathBuf,
    config: RunConfig,
    /// The config of the second held-out evaluation (`--fresh-set`), when asked.
    fresh: Option<RunConfig>,
}

/// Everything `ablate` runs, validated.
struct Plan {
    title: String,
    variants: Vec<Variant>,
    /// The seeds of this invocation (`--seeds` / `--seed-list`).
    seeds: Vec<u64>,
    /// The seeds of the tables: this invocation's and every other seed with a run folder of
    /// the same config under `--out` (sorted).
    table_seeds: Vec<u64>,
    /// Every variant x table seed, variant-major, seed-ascending.
    runs: Vec<RunPlan>,
    /// Indices into `runs` to train: this invocation's seeds (and `--only`).
    selected: Vec<usize>,
    /// The variant the paired differences are taken against.
    baseline: usize,
    /// `--fresh-set`, as given.
    fresh_set: Vec<String>,
}

/// A variant x seed of the tables while planning: a run, or a run folder of another config left
/// by an earlier invocation (its seed is then left out of the tables).
enum Slot {
    Run(RunPlan),
    Foreign(u64),
}

/// Where a run folder stands.
enum State {
    /// Final metrics written.
    Done,
    /// A checkpoint and no final metrics: resume from it.
    Partial(PathBuf),
    /// Nothing to continue.
    Fresh,
}

/// What this invocation did with a run.
#[derive(Debug, Clone, PartialEq)]
enum Action {
    Trained,
    Resumed,
    Skipped,
    Failed(String),
}

fn seeds_of(a: &AblateArgs) -> Result<Vec<u64>> {
    let seeds = match (&a.seed_list, a.seeds) {
        (Some(l), _) => l.clone(),
        (None, Some(n)) => (0..n).collect(),
        (None, None) => bail!("give the seeds: --seeds N (0..N) or --seed-list 0,1,2"),
    };
    if seeds.is_empty() {
        bail!("--seeds / --seed-list: at least one seed");
    }
    let mut sorted = seeds.clone();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() != seeds.len() {
        bail!("--seed-list {seeds:?}: a seed is repeated");
    }
    Ok(seeds)
}

/// Reads and checks a variants file: at least one variant, names usable as folder names and
/// unique, `set` keys strings.
pub fn read_variants(path: &Path) -> Result<VariantsFile> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading variants file {}", path.display()))?;
    let file: VariantsFile = serde_norway::from_str(&text).map_err(|e| anyhow!("variants file {}: {e}", path.display()))?;
    if file.variants.is_empty() {
        bail!("variants file {}: `variants` is empty", path.display());
    }
    let mut seen = Vec::new();
    for v in &file.variants {
        let ok = !v.name.is_empty() && !v.name.starts_with('.') && v.name.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c));
        if !ok {
            bail!("variants file {}: variant name `{}`: use letters, digits, `_`, `-` and `.` (not first)", path.display(), v.name);
        }
        if seen.contains(&v.name.as_str()) {
            bail!("variants file {}: the variant name `{}` is used twice", path.display(), v.name);
        }
        seen.push(&v.name);
    }
    Ok(file)
}

/// A seed key set by hand is an error: the seeds come from `--seeds` / `--seed-list`.
fn reject_seed_key(o: &Override) -> Result<()> {
    let key = o.key();
    if SEED_KEYS.contains(&key.as_str()) {
        bail!("{} {}: `{key}` is set per run from --seeds / --seed-list", o.origin, o.text);
    }
    Ok(())
}

/// The overrides of a variant's `set` (errors say `set KEY=VALUE`; the caller names the
/// variant).
fn variant_overrides(spec: &VariantSpec) -> Result<Vec<Override>> {
    let origin = "set";
    let mut out = Vec::new();
    for (k, v) in &spec.set {
        let Value::String(key) = k else {
            bail!("{origin}: the key {k:?} is not a KEY.PATH string");
        };
        let o = Override::from_value(key, v.clone(), origin)?;
        reject_seed_key(&o)?;
        out.push(o);
    }
    Ok(out)
}

/// The overrides that make a run of seed `seed`.
fn seed_overrides(seed: u64) -> Result<Vec<Override>> {
    SEED_KEYS.iter().map(|k| Override::from_value(k, Value::from(seed), "--seeds")).collect()
}

/// Whether a run folder's saved `config.yaml`, written by an earlier build, is the config `now`
/// once read by this build: keys added since then take their defaults (a new key's default
/// keeps the behaviour the run had), every key the file does write must keep its value.
fn same_config_with_later_defaults(saved: &Path, now: &str) -> bool {
    RunConfig::load_with(saved, &[]).ok().and_then(|c| c.config.to_yaml().ok()).is_some_and(|y| y == now)
}

/// The first line where two texts differ (1-based), with both lines.
fn first_difference(a: &str, b: &str) -> String {
    let (la, lb): (Vec<&str>, Vec<&str>) = (a.lines().collect(), b.lines().collect());
    let n = la.len().max(lb.len());
    for i in 0..n {
        let (x, y) = (la.get(i).copied().unwrap_or("<end>"), lb.get(i).copied().unwrap_or("<end>"));
        if x != y {
            return format!("line {}: `{}` there, `{}` now", i + 1, x.trim(), y.trim());
        }
    }
    "none".into()
}

/// Loads, overrides and validates every run's config; every problem of every variant is
/// reported at once.
fn plan(a: &AblateArgs) -> Result<Plan> {
    let seeds = seeds_of(a)?;
    let vpath = &a.variants;
    let file = read_variants(vpath)?;
    if let Some(only) = &a.only {
        let unknown: Vec<&String> = only.iter().filter(|n| !file.variants.iter().any(|v| &v.name == *n)).collect();
        if !unknown.is_empty() {
            let names: Vec<&str> = file.variants.iter().map(|v| v.name.as_str()).collect();
            bail!("--only: no variant {unknown:?} in {} (its variants: {})", vpath.display(), names.join(", "));
        }
    }
    let global: Vec<Override> = a.set.iter().map(|s| Override::parse(s)).collect::<Result<_>>()?;
    for o in &global {
        reject_seed_key(o)?;
    }
    let fresh: Vec<Override> = a.fresh_set.iter().map(|s| Override::parse(s).with_context(|| format!("--fresh-set {s}"))).collect::<Result<_>>()?;
    for o in &fresh {
        reject_seed_key(o)?;
    }
    let baseline = match &a.baseline {
        None => 0,
        Some(name) => file.variants.iter().position(|v| &v.name == name).ok_or_else(|| {
            let names: Vec<&str> = file.variants.iter().map(|v| v.name.as_str()).collect();
            anyhow!("--baseline: no variant `{name}` in {} (its variants: {})", vpath.display(), names.join(", "))
        })?,
    };
    // Seeds of earlier invocations into the same --out: tabulated with this one's when their
    // run folders hold the config this invocation would give them (never trained here).
    let mut table_seeds = seeds.clone();
    for spec in &file.variants {
        for seed in seeds_on_disk(&a.out.join("runs").join(&spec.name))? {
            if !table_seeds.contains(&seed) {
                table_seeds.push(seed);
            }
        }
    }
    table_seeds.sort_unstable();
    let mut problems = Vec::new();
    let mut foreign: Vec<u64> = Vec::new();
    let mut runs = Vec::new();
    for (vi, spec) in file.variants.iter().enumerate() {
        let checked = (|| -> Result<Vec<Slot>> {
            let own = variant_overrides(spec)?;
            let mut out = Vec::new();
            for &seed in &table_seeds {
                let mut all = own.clone();
                all.extend(global.iter().cloned());
                all.extend(seed_overrides(seed)?);
                let config = RunConfig::load_with(&a.config, &all)?.config;
                let fresh_config = if fresh.is_empty() {
                    None
                } else {
                    let mut with = all.clone();
                    with.extend(fresh.iter().cloned());
                    Some(RunConfig::load_with(&a.config, &with).context("with --fresh-set")?.config)
                };
                if !config.train.final_eval {
                    bail!("train.final_eval is false: an ablation needs the final evaluation of every run");
                }
                let dir = a.out.join("runs").join(&spec.name).join(format!("seed{seed}"));
                let saved = dir.join("config.yaml");
                if saved.is_file() {
                    let there = std::fs::read_to_string(&saved).with_context(|| format!("reading {}", saved.display()))?;
                    let now = config.to_yaml()?;
                    if there != now && !same_config_with_later_defaults(&saved, &now) {
                        if !seeds.contains(&seed) {
                            // another invocation's run of another config: not this table's
                            out.push(Slot::Foreign(seed));
                            continue;
                        }
                        bail!(
                            "{} holds a run of another config (first difference: {}): ablate into another --out, or remove {} to train it again",
                            saved.display(),
                            first_difference(&there, &now),
                            dir.display()
                        );
                    }
                }
                out.push(Slot::Run(RunPlan { variant: vi, seed, dir, config, fresh: fresh_config }));
            }
            Ok(out)
        })();
        match checked {
            Ok(slots) => {
                for slot in slots {
                    match slot {
                        Slot::Run(p) => runs.push(p),
                        Slot::Foreign(seed) => foreign.push(seed),
                    }
                }
            }
            Err(e) => problems.push(format!("variant `{}`: {e:#}", spec.name)),
        }
    }
    if !problems.is_empty() {
        bail!("variants file {} (base config {}): {} of {} variants are invalid, nothing was trained:\n  {}", vpath.display(), a.config.display(), problems.len(), file.variants.len(), problems.join("\n  "));
    }
    // A seed another config's runs hold in any variant is left out of the tables entirely.
    if !foreign.is_empty() {
        foreign.sort_unstable();
        foreign.dedup();
        println!("seeds {foreign:?} under {} hold runs of another config: left out of the tables", a.out.display());
        table_seeds.retain(|s| !foreign.contains(s));
        runs.retain(|r| !foreign.contains(&r.seed));
    }
    let selected = (0..runs.len())
        .filter(|&i| seeds.contains(&runs[i].seed) && a.only.as_ref().is_none_or(|o| o.contains(&file.variants[runs[i].variant].name)))
        .collect();
    let variants = file
        .variants
        .iter()
        .map(|v| {
            let overrides = variant_overrides(v).map(|o| o.into_iter().map(|o| o.text).collect()).unwrap_or_default();
            Variant { name: v.name.clone(), label: v.label.clone().unwrap_or_else(|| v.name.clone()), overrides }
        })
        .collect();
    let title = file.title.clone().unwrap_or_else(|| format!("Ablation {}", vpath.display()));
    Ok(Plan { title, variants, seeds, table_seeds, runs, selected, baseline, fresh_set: a.fresh_set.clone() })
}

/// The seeds `S` of the `seed<S>` folders in a variant's folder (none when it does not exist).
fn seeds_on_disk(variant_dir: &Path) -> Result<Vec<u64>> {
    let entries = match std::fs::read_dir(variant_dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("listing {}", variant_dir.display())),
    };
    let mut seeds = Vec::new();
    for e in entries {
        let e = e.with_context(|| format!("listing {}", variant_dir.display()))?;
        let seed = e.file_name().to_str().and_then(|n| n.strip_prefix("seed")).and_then(|n| n.parse::<u64>().ok());
        if let (Some(seed), true) = (seed, e.path().join("config.yaml").is_file()) {
            seeds.push(seed);
        }
    }
    seeds.sort_unstable();
    Ok(seeds)
}

fn state(dir: &Path) -> Result<State> {
    if dir.join("metrics.json").is_file() && dir.join("eval/metrics_summary.json").is_file() {
        return Ok(State::Done);
    }
    let ckpt = bevcon_train::checkpoint::latest_in(&dir.join("checkpoints")).map_err(|e| anyhow!("{}: {e}", dir.display()))?;
    Ok(ckpt.map_or(State::Fresh, State::Partial))
}

/// Runs `bevcon ablate`.
pub fn run(a: AblateArgs) -> Result<()> {
    let plan = plan(&a)?;
    let command = command_line();
    let n = plan.selected.len();
    println!(
        "{}: {} variants x {} seeds; {n} runs to consider{} -> {}",
        plan.title,
        plan.variants.len(),
        plan.seeds.len(),
        if a.only.is_some() { " (--only)" } else { "" },
        a.out.display()
    );
    for v in &plan.variants {
        println!("  {} ({}): {}", v.name, v.label, if v.overrides.is_empty() { "the base config".into() } else { v.overrides.join(" ") });
    }
    if !a.set.is_empty() {
        println!("  every variant: --set {}", a.set.join(" --set "));
    }
    let mut actions: HashMap<usize, Action> = HashMap::new();
    for (i, &r) in plan.selected.iter().enumerate() {
        let run = &plan.runs[r];
        let v = &plan.variants[run.variant];
        let head = format!("[{}/{n}] variant `{}` ({}), seed {}", i + 1, v.name, v.label, run.seed);
        let resume = match state(&run.dir)? {
            State::Done => {
                println!("{head}: skipped (done) {}", run.dir.display());
                if !a.dry_run {
                    if let Err(e) = evaluate_fresh(run, &head, a.quiet) {
                        eprintln!("{head}: the --fresh-set evaluation failed: {e:#}");
                        actions.insert(r, Action::Failed(format!("--fresh-set evaluation: {e:#}")));
                        write_reports(&plan, &a, &command, &actions)?;
                        continue;
                    }
                }
                actions.insert(r, Action::Skipped);
                continue;
            }
            State::Partial(c) => Some(c),
            State::Fresh => None,
        };
        let what = resume.as_ref().map_or("starting fresh".to_string(), |c| format!("resuming from {}", c.display()));
        if a.dry_run {
            println!("{head}: would be {what} in {}", run.dir.display());
            continue;
        }
        println!("{head}: {what} in {}", run.dir.display());
        let log = run.dir.join("train.jsonl");
        if resume.is_none() && log.is_file() {
            // An attempt that wrote no checkpoint: nothing of it can be continued.
            std::fs::remove_file(&log).with_context(|| format!("removing the stale log {}", log.display()))?;
        }
        let job = TrainJob {
            config: run.config.clone(),
            source: format!("{} + variant `{}` of {} + seed {}", a.config.display(), v.name, a.variants.display(), run.seed),
            out: run.dir.clone(),
            resume: resume.clone(),
            quiet: a.quiet,
            print_config: false,
        };
        let action = match train(&job) {
            Ok(o) => {
                let m = o.final_metrics.map_or(String::new(), |(nds, map)| format!(": NDS {nds:.4}, mAP {map:.4}"));
                println!("{head}: done after {} steps{m}", o.steps);
                match evaluate_fresh(run, &head, a.quiet) {
                    Err(e) => {
                        eprintln!("{head}: the --fresh-set evaluation failed: {e:#}");
                        Action::Failed(format!("--fresh-set evaluation: {e:#}"))
                    }
                    Ok(()) if resume.is_some() => Action::Resumed,
                    Ok(()) => Action::Trained,
                }
            }
            Err(e) => {
                eprintln!("{head}: failed: {e:#}");
                Action::Failed(format!("{e:#}"))
            }
        };
        actions.insert(r, action);
        write_reports(&plan, &a, &command, &actions)?;
    }
    if a.dry_run {
        return Ok(());
    }
    write_reports(&plan, &a, &command, &actions)?;
    println!("tables: {} {} {}", a.out.join("results.md").display(), a.out.join("runs.json").display(), a.out.join("curves.png").display());
    let failed: Vec<String> = plan
        .selected
        .iter()
        .filter(|r| matches!(actions.get(r), Some(Action::Failed(_))))
        .map(|&r| format!("{} seed {}", plan.variants[plan.runs[r].variant].name, plan.runs[r].seed))
        .collect();
    if !failed.is_empty() {
        bail!("{} of {n} runs failed ({}); the others are in the tables; run the same command again to retry them", failed.len(), failed.join(", "));
    }
    Ok(())
}

/// The folder of a run's second held-out evaluation (`--fresh-set`).
const FRESH_DIR: &str = "eval_fresh";

/// Evaluates a done run's final checkpoint with its `--fresh-set` config into
/// `DIR/eval_fresh/`, unless that evaluation is there already (or none was asked).
fn evaluate_fresh(run: &RunPlan, head: &str, quiet: bool) -> Result<()> {
    let Some(cfg) = &run.fresh else { return Ok(()) };
    let out = run.dir.join(FRESH_DIR);
    if out.join("metrics_summary.json").is_file() {
        return Ok(());
    }
    let split = cfg.eval_split().to_string();
    let o = crate::cmd::model_eval::evaluate_model(cfg, &run.dir, &split, &out, quiet)?;
    println!("{head}: --fresh-set `{split}` of {}: NDS {:.4}, mAP {:.4}", cfg.data.dataroot.display(), o.metrics.nd_score(), o.metrics.mean_ap());
    Ok(())
}

/// The command line as typed (shell-quoted where needed).
fn command_line() -> String {
    let mut args: Vec<String> = std::env::args().collect();
    if let Some(first) = args.first_mut() {
        *first = "bevcon".into();
    }
    args.iter().map(|s| shell_quote(s)).collect::<Vec<_>>().join(" ")
}

fn shell_quote(s: &str) -> String {
    if !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "_-./=:,+@%".contains(c)) {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

// ---------------------------------------------------------------------------------------------
// Results of the runs on disk

/// What a run folder holds.
struct RunResult {
    /// `done` (final metrics), `partial` (a log, no final metrics) or `pending` (nothing).
    status: &'static str,
    steps: Option<u64>,
    split: Option<String>,
    /// The [`METRICS`] values, when done.
    metrics: Option<[f64; 7]>,
    /// The [`METRICS`] values on the `--fresh-set` held-out set, when evaluated.
    fresh_metrics: Option<[f64; 7]>,
    /// Per-class AP (mean over the distance thresholds), devkit order.
    class_ap: Map<String, Json>,
    train_time_s: Option<f64>,
    final_loss: Option<Json>,
    losses: Series,
    val: Series,
}

fn number(v: &Json) -> Option<f64> {
    serde_json::from_value::<PyFloat>(v.clone()).ok().map(|p| p.0)
}

/// NDS, mAP, the five TP errors and the per-class APs of a `metrics_summary.json`.
fn read_summary(path: &Path) -> Result<([f64; 7], Map<String, Json>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let s: Json = from_py_slice(&bytes).with_context(|| format!("parsing {}", path.display()))?;
    let get = |v: Option<&Json>, what: &str| v.and_then(number).ok_or_else(|| anyhow!("{}: no number `{what}`", path.display()));
    let mut m = [0.0; 7];
    m[0] = get(s.get("nd_score"), "nd_score")?;
    m[1] = get(s.get("mean_ap"), "mean_ap")?;
    for (i, k) in TP_KEYS.iter().enumerate() {
        m[2 + i] = get(s.get("tp_errors").and_then(|t| t.get(k)), &format!("tp_errors.{k}"))?;
    }
    let mut aps = Map::new();
    if let Some(obj) = s.get("mean_dist_aps").and_then(Json::as_object) {
        for (c, v) in obj {
            aps.insert(c.clone(), number(v).map_or(Json::Null, |x| json!(x)));
        }
    }
    Ok((m, aps))
}

/// Wall time of the training loop summed over the log's segments (a resume restarts `time_s`).
fn train_time(records: &[Json]) -> Option<f64> {
    let mut total = 0.0;
    let mut prev: Option<f64> = None;
    for t in records.iter().filter_map(|r| r.get("time_s").and_then(Json::as_f64)) {
        if let Some(p) = prev.filter(|&p| t < p) {
            total += p;
        }
        prev = Some(t);
    }
    prev.map(|p| total + p)
}

fn read_result(dir: &Path) -> Result<RunResult> {
    let log = dir.join("train.jsonl");
    let records = if log.is_file() { read_jsonl(&log).map_err(|e| anyhow!("{}: {e}", log.display()))? } else { Vec::new() };
    let (losses, val) = series_from_records(&records);
    let last_train = records.iter().rev().find(|r| r.get("kind").and_then(Json::as_str) == Some("train"));
    let mut r = RunResult {
        status: if records.is_empty() { "pending" } else { "partial" },
        steps: last_train.and_then(|t| t.get("step")).and_then(Json::as_u64),
        split: None,
        metrics: None,
        fresh_metrics: None,
        class_ap: Map::new(),
        train_time_s: train_time(&records),
        final_loss: last_train.and_then(|t| t.get("loss")).cloned(),
        losses,
        val,
    };
    if let State::Done = state(dir)? {
        let mpath = dir.join("metrics.json");
        let text = std::fs::read_to_string(&mpath).with_context(|| format!("reading {}", mpath.display()))?;
        let m: Json = serde_json::from_str(&text).with_context(|| format!("parsing {}", mpath.display()))?;
        let (metrics, aps) = read_summary(&dir.join("eval/metrics_summary.json"))?;
        r.status = "done";
        r.steps = m.get("step").and_then(Json::as_u64).or(r.steps);
        r.split = m.get("split").and_then(Json::as_str).map(String::from);
        r.metrics = Some(metrics);
        r.class_ap = aps;
        let fresh = dir.join(FRESH_DIR).join("metrics_summary.json");
        if fresh.is_file() {
            r.fresh_metrics = Some(read_summary(&fresh)?.0);
        }
    }
    Ok(r)
}

// ---------------------------------------------------------------------------------------------
// Reports

/// `mean ± std` (sample standard deviation, n - 1) with 4 decimals; one value alone; `–` for none.
pub fn mean_std(values: &[f64]) -> String {
    match values.len() {
        0 => "–".into(),
        1 => format!("{:.4}", values[0]),
        n => {
            let mean = values.iter().sum::<f64>() / n as f64;
            let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1) as f64;
            format!("{mean:.4} ± {:.4}", var.sqrt())
        }
    }
}

/// The 0.975 quantile of Student's t with `df` degrees of freedom (df 1..30 tabulated, the
/// normal's 1.96 beyond); `None` for df 0.
pub fn t975(df: usize) -> Option<f64> {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069,
        2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => None,
        d if d <= 30 => Some(T[d - 1]),
        _ => Some(1.96),
    }
}

/// A paired comparison over seeds: the mean of the per-seed differences and the half-width of
/// its 95 % paired-t interval (`mean ± t_{0.975, n-1} * sd / sqrt(n)`; `None` with one seed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairedDiff {
    /// Seeds paired.
    pub n: usize,
    /// Mean difference (variant - baseline).
    pub mean: f64,
    /// Half-width of the 95 % interval.
    pub half_width: Option<f64>,
}

/// [`PairedDiff`] of per-seed differences; `None` with none.
pub fn paired_diff(diffs: &[f64]) -> Option<PairedDiff> {
    let n = diffs.len();
    if n == 0 {
        return None;
    }
    let mean = diffs.iter().sum::<f64>() / n as f64;
    let half_width = t975(n - 1).map(|t| {
        let var = diffs.iter().map(|d| (d - mean) * (d - mean)).sum::<f64>() / (n - 1) as f64;
        t * (var / n as f64).sqrt()
    });
    Some(PairedDiff { n, mean, half_width })
}

fn paired_text(p: Option<PairedDiff>) -> String {
    match p {
        None => "–".into(),
        Some(PairedDiff { mean, half_width: None, .. }) => format!("{mean:+.4} (1 seed)"),
        Some(PairedDiff { mean, half_width: Some(h), .. }) => format!("{mean:+.4} [{:+.4}, {:+.4}]", mean - h, mean + h),
    }
}

/// The seed-by-seed differences of variant `vi` against the baseline for metric `k` (index into
/// [`METRICS`]) on the main (`fresh` false) or the `--fresh-set` held-out set: `(seed, diff)`
/// for the seeds where both runs are done.
fn seed_diffs(plan: &Plan, results: &[RunResult], vi: usize, k: usize, fresh: bool) -> Vec<(u64, f64)> {
    let get = |v: usize, seed: u64| {
        plan.runs.iter().zip(results).find(|(p, _)| p.variant == v && p.seed == seed).and_then(|(_, r)| if fresh { r.fresh_metrics } else { r.metrics }).map(|m| m[k])
    };
    plan.table_seeds.iter().filter_map(|&s| Some((s, get(vi, s)? - get(plan.baseline, s)?))).collect()
}

/// The paired section of `results.md`: per variant against the baseline, each seed's difference
/// in mAP and NDS and the mean difference with its 95 % paired-t interval, per held-out set.
fn paired_markdown(plan: &Plan, results: &[RunResult]) -> String {
    let base = &plan.variants[plan.baseline];
    let mut md = format!(
        "\n## Paired against `{}`\n\nFor each seed the variant and `{}` share the initialisation of every shared parameter and the data order (the seed sets both); a cell is the variant's value minus the baseline's at the same seed, and **mean** is the mean difference with its 95 % paired-t interval `[lo, hi]` (t with n − 1 degrees of freedom over the seeds where both are done).\n",
        base.name, base.name
    );
    let sets: Vec<(bool, String)> = std::iter::once((false, "main held-out split".to_string()))
        .chain((!plan.fresh_set.is_empty()).then(|| (true, format!("`--fresh-set {}`", plan.fresh_set.join(" ")))))
        .collect();
    for (fresh, label) in sets {
        let _ = write!(md, "\n### {label}\n\n| variant | metric |");
        for s in &plan.table_seeds {
            let _ = write!(md, " seed {s} |");
        }
        md.push_str(" mean [95 % CI] |\n| --- | --- |");
        md.push_str(&" ---: |".repeat(plan.table_seeds.len() + 1));
        md.push('\n');
        for (vi, v) in plan.variants.iter().enumerate() {
            if vi == plan.baseline {
                continue;
            }
            for (k, name) in [(1usize, "ΔmAP"), (0, "ΔNDS")] {
                let d = seed_diffs(plan, results, vi, k, fresh);
                let _ = write!(md, "| {} | {name} |", md_cell(&v.name));
                for s in &plan.table_seeds {
                    match d.iter().find(|(x, _)| x == s) {
                        Some((_, x)) => {
                            let _ = write!(md, " {x:+.4} |");
                        }
                        None => md.push_str(" – |"),
                    }
                }
                let vals: Vec<f64> = d.iter().map(|(_, x)| *x).collect();
                let _ = writeln!(md, " {} |", paired_text(paired_diff(&vals)));
            }
        }
    }
    md
}

fn md_cell(s: &str) -> String {
    s.replace('|', "\\|")
}

/// Distinct values, in first-seen order, joined.
fn distinct<T: PartialEq + std::fmt::Display>(items: impl Iterator<Item = T>) -> String {
    let mut seen: Vec<T> = Vec::new();
    for x in items {
        if !seen.contains(&x) {
            seen.push(x);
        }
    }
    seen.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", ")
}

/// The Markdown of `results.md`.
fn results_markdown(plan: &Plan, results: &[RunResult], a: &AblateArgs, command: &str) -> String {
    let mut md = format!("# {}\n\n", plan.title);
    let done: Vec<&RunResult> = results.iter().filter(|r| r.metrics.is_some()).collect();
    let _ = writeln!(
        md,
        "Base config `{}`, variants `{}`, seeds {:?}. Each cell is the mean ± sample standard deviation (n − 1) over the seeds done (one seed: its value), evaluated on `{}` after {} steps.\n",
        a.config.display(),
        a.variants.display(),
        plan.table_seeds,
        if done.is_empty() { "-".into() } else { distinct(done.iter().filter_map(|r| r.split.as_deref())) },
        if done.is_empty() { "-".into() } else { distinct(done.iter().filter_map(|r| r.steps)) },
    );
    md.push_str("| variant | setting | seeds |");
    for (_, h) in METRICS {
        let _ = write!(md, " {h} |");
    }
    md.push_str("\n| --- | --- | ---: |");
    md.push_str(&" ---: |".repeat(METRICS.len()));
    md.push('\n');
    for (vi, v) in plan.variants.iter().enumerate() {
        let rows: Vec<&[f64; 7]> = plan.runs.iter().zip(results).filter(|(p, _)| p.variant == vi).filter_map(|(_, r)| r.metrics.as_ref()).collect();
        let _ = write!(md, "| {} | {} | {}/{} |", md_cell(&v.name), md_cell(&v.label), rows.len(), plan.table_seeds.len());
        for k in 0..METRICS.len() {
            let vals: Vec<f64> = rows.iter().map(|m| m[k]).collect();
            let _ = write!(md, " {} |", mean_std(&vals));
        }
        md.push('\n');
    }
    if !plan.fresh_set.is_empty() {
        let _ = write!(md, "\nOn the `--fresh-set {}` held-out set:\n\n| variant | seeds | NDS ↑ | mAP ↑ |\n| --- | ---: | ---: | ---: |\n", plan.fresh_set.join(" "));
        for (vi, v) in plan.variants.iter().enumerate() {
            let rows: Vec<&[f64; 7]> = plan.runs.iter().zip(results).filter(|(p, _)| p.variant == vi).filter_map(|(_, r)| r.fresh_metrics.as_ref()).collect();
            let nds: Vec<f64> = rows.iter().map(|m| m[0]).collect();
            let map: Vec<f64> = rows.iter().map(|m| m[1]).collect();
            let _ = writeln!(md, "| {} | {}/{} | {} | {} |", md_cell(&v.name), rows.len(), plan.table_seeds.len(), mean_std(&nds), mean_std(&map));
        }
    }
    if plan.variants.len() > 1 {
        md.push_str(&paired_markdown(plan, results));
    }
    let _ = write!(
        md,
        "\nEvery run: `runs.json`; loss and validation curves: `curves.png`; run folders: `runs/<variant>/seed<S>/`.\n\nCommand:\n\n```sh\n{command}\n```\n"
    );
    md
}

fn action_text(a: Option<&Action>) -> &'static str {
    match a {
        Some(Action::Trained) => "trained",
        Some(Action::Resumed) => "resumed",
        Some(Action::Skipped) => "skipped (done)",
        Some(Action::Failed(_)) => "failed",
        None => "not run",
    }
}

/// The JSON of `runs.json`.
fn runs_json(plan: &Plan, results: &[RunResult], a: &AblateArgs, command: &str, actions: &HashMap<usize, Action>) -> Json {
    let runs: Vec<Json> = plan
        .runs
        .iter()
        .zip(results)
        .enumerate()
        .map(|(i, (p, r))| {
            let v = &plan.variants[p.variant];
            let metrics = r.metrics.map(|m| {
                let mut o = Map::new();
                for (k, (key, _)) in METRICS.iter().enumerate() {
                    o.insert(key.to_string(), json!(m[k]));
                }
                Json::Object(o)
            });
            let mut o = json!({
                "variant": v.name,
                "label": v.label,
                "seed": p.seed,
                "dir": p.dir.strip_prefix(&a.out).unwrap_or(&p.dir),
                "status": r.status,
                "this_invocation": action_text(actions.get(&i)),
                "steps": r.steps,
                "split": r.split,
                "metrics": metrics,
                "fresh_metrics": r.fresh_metrics.map(|m| {
                    let mut o = Map::new();
                    for (k, (key, _)) in METRICS.iter().enumerate() {
                        o.insert(key.to_string(), json!(m[k]));
                    }
                    Json::Object(o)
                }),
                "class_ap": r.class_ap,
                "train_time_s": r.train_time_s,
                "final_loss": r.final_loss,
            });
            if let (Some(Action::Failed(e)), Some(obj)) = (actions.get(&i), o.as_object_mut()) {
                obj.insert("error".into(), json!(e));
            }
            o
        })
        .collect();
    json!({
        "title": plan.title,
        "config": a.config,
        "variants": a.variants,
        "seeds": plan.table_seeds,
        "seeds_this_invocation": plan.seeds,
        "command": command,
        "baseline": plan.variants[plan.baseline].name,
        "fresh_set": plan.fresh_set,
        "paired": paired_json(plan, results),
        "runs": runs,
    })
}

/// The paired differences of `runs.json`: per variant (not the baseline), per set (`main`,
/// `fresh`), per metric (`map`, `nds`): the per-seed differences, the mean and the interval.
fn paired_json(plan: &Plan, results: &[RunResult]) -> Json {
    let mut out = Map::new();
    for (vi, v) in plan.variants.iter().enumerate() {
        if vi == plan.baseline {
            continue;
        }
        let mut sets = Map::new();
        for (fresh, set) in [(false, "main"), (true, "fresh")] {
            let mut metrics = Map::new();
            for (k, name) in [(1usize, "map"), (0, "nds")] {
                let d = seed_diffs(plan, results, vi, k, fresh);
                let vals: Vec<f64> = d.iter().map(|(_, x)| *x).collect();
                let p = paired_diff(&vals);
                metrics.insert(
                    name.into(),
                    json!({
                        "per_seed": d.iter().map(|(s, x)| json!({"seed": s, "diff": x})).collect::<Vec<_>>(),
                        "mean": p.map(|p| p.mean),
                        "ci95": p.and_then(|p| p.half_width.map(|h| [p.mean - h, p.mean + h])),
                        "method": "paired t over seeds (n - 1 degrees of freedom)",
                    }),
                );
            }
            sets.insert(set.into(), Json::Object(metrics));
        }
        out.insert(v.name.clone(), Json::Object(sets));
    }
    Json::Object(out)
}

/// The mean of several runs' series, name by name (first-seen order), step by step (over the
/// runs that have the step).
fn mean_series(runs: &[&Series]) -> Series {
    let mut names: Vec<String> = Vec::new();
    let mut acc: Vec<BTreeMap<u64, (f64, usize)>> = Vec::new();
    for s in runs {
        for (name, pts) in s.iter() {
            let k = match names.iter().position(|n| n == name) {
                Some(k) => k,
                None => {
                    names.push(name.clone());
                    acc.push(BTreeMap::new());
                    names.len() - 1
                }
            };
            for &(x, y) in pts {
                let e = acc[k].entry(x.round() as u64).or_insert((0.0, 0));
                e.0 += y;
                e.1 += 1;
            }
        }
    }
    names.into_iter().zip(acc).map(|(n, m)| (n, m.into_iter().map(|(x, (s, c))| (x as f64, s / c as f64)).collect())).collect()
}

/// The panels of `curves.png`: the total loss of every variant; every variant's terms; the
/// validation NDS and mAP when some variant validated more than once.
fn curve_panels(plan: &Plan, results: &[RunResult]) -> Vec<Panel> {
    let mut total = Series::new();
    let mut per_variant = Vec::new();
    let (mut nds, mut map) = (Series::new(), Series::new());
    for (vi, v) in plan.variants.iter().enumerate() {
        let mine: Vec<&RunResult> = plan.runs.iter().zip(results).filter(|(p, r)| p.variant == vi && !r.losses.is_empty()).map(|(_, r)| r).collect();
        if mine.is_empty() {
            continue;
        }
        // raw means, drawn faint under their running mean (`Panel::losses`)
        let losses = mean_series(&mine.iter().map(|r| &r.losses).collect::<Vec<_>>());
        if let Some((_, p)) = losses.iter().find(|(n, _)| n == "total") {
            total.push((v.name.clone(), p.clone()));
        }
        let title = format!("{} ({}): loss terms, mean over {} run(s), smoothed", v.name, v.label, mine.len());
        per_variant.push(Panel::losses(title, losses));
        let val = mean_series(&mine.iter().map(|r| &r.val).collect::<Vec<_>>());
        for (name, out) in [("nds", &mut nds), ("map", &mut map)] {
            if let Some((_, p)) = val.iter().find(|(n, _)| n == name) {
                out.push((v.name.clone(), p.clone()));
            }
        }
    }
    let mut panels = vec![Panel::losses("total loss per variant (mean over seeds, smoothed)", total)];
    panels.extend(per_variant);
    if nds.iter().chain(&map).any(|(_, p)| p.len() >= 2) {
        panels.push(Panel::metrics("validation NDS per variant (mean over seeds)", nds));
        panels.push(Panel::metrics("validation mAP per variant (mean over seeds)", map));
    }
    panels
}

/// Writes `bytes` to `path` through a temporary file in the same folder.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// Rewrites `results.md`, `runs.json` and `curves.png` from the run folders.
fn write_reports(plan: &Plan, a: &AblateArgs, command: &str, actions: &HashMap<usize, Action>) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let results: Vec<RunResult> = plan.runs.iter().map(|p| read_result(&p.dir)).collect::<Result<_>>()?;
    write_atomic(&a.out.join("results.md"), results_markdown(plan, &results, a, command).as_bytes())?;
    let runs = serde_json::to_string_pretty(&runs_json(plan, &results, a, command, actions))?;
    write_atomic(&a.out.join("runs.json"), runs.as_bytes())?;
    let png = a.out.join("curves.png");
    // The bitmap backend picks the format from the extension: the temporary file keeps `.png`.
    let tmp = a.out.join("curves.tmp.png");
    plot_panels(&curve_panels(plan, &results), &tmp, &PlotConfig { width: 1000, panel_height: 400, log_scale: false })
        .map_err(|e| anyhow!("plotting {}: {e}", png.display()))?;
    std::fs::rename(&tmp, &png).with_context(|| format!("renaming {} to {}", tmp.display(), png.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_std_uses_the_sample_deviation_and_shows_one_value_alone() {
        assert_eq!(mean_std(&[]), "–");
        assert_eq!(mean_std(&[0.37482]), "0.3748");
        // mean 0.2, sample std sqrt(((0.1)^2 + 0 + (0.1)^2) / 2) = 0.1
        assert_eq!(mean_std(&[0.1, 0.2, 0.3]), "0.2000 ± 0.1000");
        assert_eq!(mean_std(&[0.5, 0.5]), "0.5000 ± 0.0000");
    }

    #[test]
    fn paired_differences_get_a_student_t_interval() {
        assert_eq!(paired_diff(&[]), None);
        let one = paired_diff(&[0.01]).unwrap();
        assert_eq!((one.n, one.mean, one.half_width), (1, 0.01, None));
        // diffs 0.01, 0.02, 0.03: mean 0.02, sd 0.01, t(2) = 4.303: half width 4.303 * 0.01 / sqrt 3
        let p = paired_diff(&[0.01, 0.02, 0.03]).unwrap();
        assert!((p.mean - 0.02).abs() < 1e-12);
        assert!((p.half_width.unwrap() - 4.303 * 0.01 / 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(t975(1), Some(12.706));
        assert_eq!(t975(30), Some(2.042));
        assert_eq!(t975(100), Some(1.96));
        assert_eq!(t975(0), None);
        assert_eq!(paired_text(Some(p)), "+0.0200 [-0.0048, +0.0448]");
    }

    #[test]
    fn series_are_averaged_per_step_over_the_runs_that_have_it() {
        let a: Series = vec![("total".into(), vec![(1.0, 1.0), (2.0, 2.0)]), ("x".into(), vec![(1.0, 5.0)])];
        let b: Series = vec![("total".into(), vec![(1.0, 3.0), (2.0, 4.0), (3.0, 6.0)])];
        let m = mean_series(&[&a, &b]);
        assert_eq!(m[0], ("total".to_string(), vec![(1.0, 2.0), (2.0, 3.0), (3.0, 6.0)]));
        assert_eq!(m[1], ("x".to_string(), vec![(1.0, 5.0)]));
    }

    #[test]
    fn resumed_logs_add_up_their_training_time() {
        let r = |t: f64| json!({"kind": "train", "time_s": t});
        assert_eq!(train_time(&[r(1.0), r(2.0), r(0.5), r(1.5)]), Some(3.5));
        assert_eq!(train_time(&[]), None);
    }

    #[test]
    fn shell_quoting_leaves_plain_words_alone() {
        assert_eq!(shell_quote("--set"), "--set");
        assert_eq!(shell_quote("train.max_steps=4"), "train.max_steps=4");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("{x: 1}"), "'{x: 1}'");
        assert_eq!(shell_quote("it's"), "'it'\\''s'");
    }

    #[test]
    fn variant_set_keys_become_overrides_and_seed_keys_are_refused() {
        let spec: VariantSpec = serde_norway::from_str("name: a\nset: {bevcon.enabled: false, bevcon.ins: {pool: center}}\n").unwrap();
        let o = variant_overrides(&spec).unwrap();
        assert_eq!(o[0].text, "bevcon.enabled=false");
        assert_eq!(o[1].path, ["bevcon", "ins"]);
        assert_eq!(o[1].text, r#"bevcon.ins={"pool":"center"}"#);
        let spec: VariantSpec = serde_norway::from_str("name: a\nset: {train.seed: 3}\n").unwrap();
        let e = variant_overrides(&spec).unwrap_err().to_string();
        assert!(e.contains("set train.seed=3") && e.contains("--seeds"), "{e}");
        assert!(serde_norway::from_str::<VariantSpec>("name: a\nsett: {}\n").is_err());
    }
}
