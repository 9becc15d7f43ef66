//! `bevcon ablate` end to end: variants x seeds trained through `bevcon train`'s code path on
//! the tiny e2e config (4 steps a run), the tables, resume, and the checks before training.

mod common;

use common::*;
use serde_json::Value;
use std::path::Path;

/// Two variants of the e2e config (BEVCon on with both branches): the baseline and instance
/// contrast only.
const VARIANTS: &str = r#"
title: "Tiny: baseline vs instance"
variants:
  - name: baseline
    label: "no contrast"
    set: {bevcon.enabled: false}
  - name: instance
    set: {bevcon.enabled: true, bevcon.lambda_pers: 0.0}
"#;

/// `bevcon ablate` on the e2e config: 4 steps per run, validation at steps 2 and 4, checkpoints
/// at 2 and 4.
fn ablate(variants: &Path, out: &Path, extra: &[&str]) -> String {
    ablate_seeds(variants, out, &["--seeds", "2"], extra)
}

/// [`ablate`] with other seed flags.
fn ablate_seeds(variants: &Path, out: &Path, seeds: &[&str], extra: &[&str]) -> String {
    let (cfg, v, o) = (s(&e2e_config()), s(variants), s(out));
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let mut args = vec!["ablate", "--quiet", "--config", &cfg, "--variants", &v];
    args.extend(seeds);
    args.extend(["--out", &o, "--set", &data]);
    args.extend(["--set", "train.max_steps=4", "--set", "train.validation={every_n_steps: 2, every_epoch: false}", "--set", "train.checkpoint.every_n_steps=2"]);
    args.extend(extra);
    String::from_utf8_lossy(&ok(&args).stdout).to_string()
}

fn runs_json(out: &Path) -> Vec<Value> {
    let v: Value = serde_json::from_str(&std::fs::read_to_string(out.join("runs.json")).unwrap()).unwrap();
    v["runs"].as_array().unwrap().clone()
}

fn run_of<'a>(runs: &'a [Value], variant: &str, seed: u64) -> &'a Value {
    runs.iter().find(|r| r["variant"] == variant && r["seed"] == seed).unwrap_or_else(|| panic!("no run {variant} seed {seed}"))
}

fn table_row<'a>(md: &'a str, variant: &str) -> &'a str {
    md.lines().find(|l| l.starts_with(&format!("| {variant} |"))).unwrap_or_else(|| panic!("no row {variant} in\n{md}"))
}

fn png_height(path: &Path) -> u32 {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n");
    u32::from_be_bytes(b[20..24].try_into().unwrap())
}

fn train_steps(log: &Path) -> Vec<u64> {
    records(log, "train").iter().map(|r| r["step"].as_u64().unwrap()).collect()
}

#[test]
fn ablation_trains_every_variant_and_seed_tabulates_and_resumes_where_it_stopped() {
    let tmp = tempfile::tempdir().unwrap();
    let variants = tmp.path().join("variants.yaml");
    std::fs::write(&variants, VARIANTS).unwrap();
    let out = tmp.path().join("abl");

    // 1. only the baseline: its two seeds train; the table shows the instance row as pending
    let stdout = ablate(&variants, &out, &["--only", "baseline"]);
    assert!(stdout.contains("[1/2] variant `baseline` (no contrast), seed 0: starting fresh"), "{stdout}");
    assert!(stdout.contains("[2/2] variant `baseline` (no contrast), seed 1: starting fresh"), "{stdout}");
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(table_row(&md, "baseline").contains("| 2/2 |"), "{md}");
    assert!(table_row(&md, "instance").contains("| 0/2 | – |"), "{md}");
    let runs = runs_json(&out);
    assert_eq!(runs.len(), 4);
    assert_eq!(run_of(&runs, "instance", 1)["status"], "pending");
    let base_log = out.join("runs/baseline/seed0/train.jsonl");
    let base_log_before = std::fs::read_to_string(&base_log).unwrap();

    // 2. the full ablation trains only the missing runs; every done run is also evaluated on a
    //    second held-out world (`--fresh-set`, synthesised on first use)
    let fresh_root = tmp.path().join("fresh");
    let fresh_data = format!("data.dataroot={}", s(&fresh_root));
    let stdout = ablate(&variants, &out, &["--fresh-set", &fresh_data, "--fresh-set", "data.synth.seed=9"]);
    for (i, seed) in [(1, 0), (2, 1)] {
        assert!(stdout.contains(&format!("[{i}/4] variant `baseline` (no contrast), seed {seed}: skipped (done)")), "{stdout}");
    }
    for (i, seed) in [(3, 0), (4, 1)] {
        assert!(stdout.contains(&format!("[{i}/4] variant `instance` (instance), seed {seed}: starting fresh")), "{stdout}");
    }
    assert_eq!(std::fs::read_to_string(&base_log).unwrap(), base_log_before, "a finished run was trained again");

    // results.md: one row per variant, every metric as mean ± std over 2 seeds, the command
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.starts_with("# Tiny: baseline vs instance\n"), "{md}");
    assert!(md.contains("| variant | setting | seeds | NDS ↑ | mAP ↑ | mATE ↓ | mASE ↓ | mAOE ↓ | mAVE ↓ | mAAE ↓ |"), "{md}");
    for v in ["baseline", "instance"] {
        let row = table_row(&md, v);
        assert!(row.contains("| 2/2 |"), "{row}");
        assert_eq!(row.matches(" ± ").count(), 7, "{row}");
    }
    assert!(md.contains("bevcon ablate --quiet --config") && md.contains("--seeds 2"), "{md}");
    assert!(md.contains("after 4 steps"), "{md}");
    // issue 22: the paired differences against the baseline, on both held-out sets
    assert!(stdout.contains("--fresh-set `synth_val`"), "{stdout}");
    assert!(md.contains("## Paired against `baseline`") && md.contains("### main held-out split") && md.contains("### `--fresh-set"), "{md}");
    let paired_rows: Vec<&str> = md.lines().filter(|l| l.starts_with("| instance | ΔmAP |") || l.starts_with("| instance | ΔNDS |")).collect();
    assert_eq!(paired_rows.len(), 4, "{md}");
    for row in &paired_rows {
        // two seeds, then the mean with its interval
        assert_eq!(row.matches(" | ").count(), 4, "{row}");
        assert!(row.contains(" [") && row.contains(", "), "{row}");
    }
    let report: Value = serde_json::from_str(&std::fs::read_to_string(out.join("runs.json")).unwrap()).unwrap();
    assert_eq!(report["baseline"], "baseline");
    for (set, key) in [("main", "metrics"), ("fresh", "fresh_metrics")] {
        let p = &report["paired"]["instance"][set]["map"];
        let per = p["per_seed"].as_array().unwrap();
        assert_eq!(per.len(), 2, "{p}");
        let runs = report["runs"].as_array().unwrap();
        for d in per {
            let seed = d["seed"].as_u64().unwrap();
            let m = |v: &str| run_of(runs, v, seed)[key]["map"].as_f64().unwrap();
            assert!((d["diff"].as_f64().unwrap() - (m("instance") - m("baseline"))).abs() < 1e-12, "{d}");
        }
        let mean = (per[0]["diff"].as_f64().unwrap() + per[1]["diff"].as_f64().unwrap()) / 2.0;
        assert!((p["mean"].as_f64().unwrap() - mean).abs() < 1e-12);
        let ci = p["ci95"].as_array().unwrap();
        assert!(ci[0].as_f64().unwrap() <= mean && mean <= ci[1].as_f64().unwrap(), "{p}");
    }
    for v in ["baseline", "instance"] {
        for seed in [0, 1] {
            assert!(out.join(format!("runs/{v}/seed{seed}/eval_fresh/metrics_summary.json")).is_file(), "{v} {seed}");
        }
    }

    // runs.json: every run with its metrics, per-class AP, time, steps, final losses
    let runs = runs_json(&out);
    assert_eq!(runs.len(), 4);
    for r in &runs {
        assert_eq!(r["status"], "done", "{r}");
        assert_eq!(r["steps"], 4, "{r}");
        assert_eq!(r["split"], "synth_val", "{r}");
        for k in ["nds", "map", "mate", "mase", "maoe", "mave", "maae"] {
            assert!(r["metrics"][k].is_number(), "{k} in {r}");
        }
        assert_eq!(r["class_ap"].as_object().unwrap().len(), 10, "{r}");
        assert!(r["train_time_s"].as_f64().unwrap() > 0.0);
    }
    assert_eq!(run_of(&runs, "baseline", 0)["this_invocation"], "skipped (done)");
    assert_eq!(run_of(&runs, "instance", 1)["this_invocation"], "trained");
    // lambda_pers 0 computes no perspective term; BEVCon off none at all
    let terms = |r: &Value| r["final_loss"].as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    let base = terms(run_of(&runs, "baseline", 1));
    assert!(base.iter().any(|k| k == "d0.cls") && !base.iter().any(|k| k.starts_with("ins") || k.starts_with("pers")), "{base:?}");
    let ins = terms(run_of(&runs, "instance", 0));
    assert!(ins.iter().any(|k| k == "ins.l0") && !ins.iter().any(|k| k.starts_with("pers")), "{ins:?}");
    // the seeds reach the run configs
    let cfg1 = std::fs::read_to_string(out.join("runs/instance/seed1/config.yaml")).unwrap();
    assert!(cfg1.contains("seed: 1") && !cfg1.contains("seed: 0"), "{cfg1}");
    assert!(std::fs::read_to_string(out.join("runs/baseline/seed0/config.yaml")).unwrap().contains("enabled: false"));
    // curves: the total-loss panel, one panel per variant, validation NDS and mAP
    assert_eq!(png_height(&out.join("curves.png")), 5 * 400);

    // 3. an interrupted run (checkpoint at step 2, no final metrics) is resumed from it
    let run = out.join("runs/instance/seed1");
    std::fs::remove_file(run.join("metrics.json")).unwrap();
    std::fs::remove_dir_all(run.join("checkpoints/step-0000000004")).unwrap();
    std::fs::write(run.join("checkpoints/latest"), "step-0000000002").unwrap();
    let stdout = ablate(&variants, &out, &[]);
    assert!(stdout.contains("[4/4] variant `instance` (instance), seed 1: resuming from"), "{stdout}");
    assert_eq!(stdout.matches("skipped (done)").count(), 3, "{stdout}");
    assert_eq!(train_steps(&run.join("train.jsonl")), [1, 2, 3, 4, 3, 4], "steps 3 and 4 trained again after the resume");
    let runs = runs_json(&out);
    let r = run_of(&runs, "instance", 1);
    assert_eq!((r["status"].as_str(), r["this_invocation"].as_str(), r["steps"].as_u64()), (Some("done"), Some("resumed"), Some(4)));

    // 3b. one seed again: it is considered alone, but the tables keep every seed on disk
    let stdout = ablate_seeds(&variants, &out, &["--seed-list", "1"], &[]);
    assert!(stdout.contains("2 variants x 1 seeds; 2 runs to consider"), "{stdout}");
    assert_eq!(stdout.matches("skipped (done)").count(), 2, "{stdout}");
    let all: Value = serde_json::from_str(&std::fs::read_to_string(out.join("runs.json")).unwrap()).unwrap();
    assert_eq!((all["seeds"].clone(), all["seeds_this_invocation"].clone()), (serde_json::json!([0, 1]), serde_json::json!([1])));
    let runs = runs_json(&out);
    assert_eq!(runs.len(), 4);
    assert_eq!(run_of(&runs, "baseline", 0)["this_invocation"], "not run");
    assert_eq!(run_of(&runs, "baseline", 1)["this_invocation"], "skipped (done)");
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    for v in ["baseline", "instance"] {
        assert!(table_row(&md, v).contains("| 2/2 |") && table_row(&md, v).matches(" ± ").count() == 7, "{md}");
    }

    // 3c. a run written by an earlier build, before a key existed (here `train.precision`,
    // added later with its default f32): the same config, still done (fourteenth session:
    // every run folder of earlier sessions was refused after each new key)
    let saved = out.join("runs/baseline/seed1/config.yaml");
    let text = std::fs::read_to_string(&saved).unwrap();
    assert!(text.contains("  precision: f32\n"), "{text}");
    std::fs::write(&saved, text.replace("  precision: f32\n", "")).unwrap();
    let stdout = ablate_seeds(&variants, &out, &["--seed-list", "1"], &[]);
    assert_eq!(stdout.matches("skipped (done)").count(), 2, "{stdout}");

    // 4. another schedule into the same folder would mix incomparable runs: refused
    let e = failing(&[
        "ablate",
        "--config",
        &s(&e2e_config()),
        "--variants",
        &s(&variants),
        "--seeds",
        "2",
        "--out",
        &s(&out),
        "--set",
        &format!("data.dataroot={}", s(shared_dataroot())),
    ]);
    assert!(e.contains("holds a run of another config") && e.contains("max_steps"), "{e}");

    // 5. a new seed of another config: the old seeds' runs are not mixed into its tables
    let stdout = ablate_seeds(&variants, &out, &["--seed-list", "2"], &["--set", "train.max_steps=3", "--dry-run"]);
    assert!(stdout.contains("seeds [0, 1] under") && stdout.contains("hold runs of another config: left out of the tables"), "{stdout}");
    assert!(stdout.contains("variant `baseline` (no contrast), seed 2: would be starting fresh"), "{stdout}");
    assert!(!stdout.contains("seed 0:") && !stdout.contains("seed 1:"), "{stdout}");
}

#[test]
fn bad_variants_are_rejected_before_any_training_naming_the_file_the_variant_and_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let variants = tmp.path().join("bad_variants.yaml");
    let out = tmp.path().join("abl");
    let cfg = s(&e2e_config());
    let text = format!("{VARIANTS}  - name: typo\n    set: {{bevcon.ins.pol: center}}\n  - name: negative\n    set: {{bevcon.lambda_in: -1.0}}\n");
    std::fs::write(&variants, text).unwrap();
    let args = ["ablate", "--config", &cfg, "--variants", &s(&variants), "--seeds", "1", "--out", &s(&out)];
    let e = failing(&args);
    assert!(e.contains("bad_variants.yaml") && e.contains("2 of 4 variants are invalid"), "{e}");
    assert!(e.contains("variant `typo`") && e.contains("bevcon.ins.pol=center") && e.contains("unknown field `pol`"), "{e}");
    assert!(e.contains("variant `negative`") && e.contains("lambda_in"), "{e}");
    assert!(!out.exists(), "nothing may be written before every variant is valid");

    // an unknown key of the variants file itself, a seed key, an unknown --only, no seeds
    std::fs::write(&variants, "variants:\n  - name: a\n    sett: {}\n").unwrap();
    let e = failing(&args);
    assert!(e.contains("bad_variants.yaml") && e.contains("unknown field `sett`"), "{e}");
    std::fs::write(&variants, "variants:\n  - name: a\n    set: {train.seed: 3}\n").unwrap();
    let e = failing(&args);
    assert!(e.contains("variant `a`") && e.contains("train.seed") && e.contains("--seeds"), "{e}");
    std::fs::write(&variants, VARIANTS).unwrap();
    let mut only = args.to_vec();
    only.extend(["--only", "instanse"]);
    let e = failing(&only);
    assert!(e.contains("--only") && e.contains("instanse") && e.contains("baseline, instance"), "{e}");
    let e = failing(&["ablate", "--config", &cfg, "--variants", &s(&variants), "--out", &s(&out)]);
    assert!(e.contains("--seeds N"), "{e}");
    assert!(!out.exists());
}

#[test]
fn shipped_variant_sets_validate_against_the_synthetic_main_config() {
    let root = repo_root();
    let main = s(&root.join("configs/synth/bevformer_tiny.yaml"));
    let mut files: Vec<_> = std::fs::read_dir(root.join("configs/ablations")).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|x| x == "yaml")).collect();
    files.sort();
    let names: Vec<String> = files.iter().map(|p| p.file_name().unwrap().to_string_lossy().to_string()).collect();
    assert!(names.contains(&"table1.yaml".into()) && names.contains(&"table2.yaml".into()), "{names:?}");
    let tmp = tempfile::tempdir().unwrap();
    // a family's own variant sets (`bevdet_*.yaml`, `sparse4d_*.yaml`) validate against its
    // synthetic job
    let bevdet = s(&root.join("configs/synth/bevdet_tiny.yaml"));
    let sparse4d = s(&root.join("configs/synth/sparse4d_tiny.yaml"));
    for f in &files {
        let out = tmp.path().join("abl");
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        let base = if name.starts_with("bevdet_") {
            &bevdet
        } else if name.starts_with("sparse4d_") {
            &sparse4d
        } else {
            &main
        };
        let mut args = vec!["ablate", "--dry-run", "--config", base, "--variants", f.to_str().unwrap(), "--seed-list", "0,1,2"];
        if name.starts_with("sparse4d_") {
            // the k-means anchors file is made by `bevcon data anchors` on the user's data; the
            // grid fallback validates the same variants
            args.extend(["--set", "model.sparse4d.anchors=null"]);
        }
        let out_s = s(&out);
        args.extend(["--out", &out_s]);
        let stdout = String::from_utf8_lossy(&ok(&args).stdout).to_string();
        assert!(stdout.contains("would be starting fresh"), "{stdout}");
        assert!(!out.exists(), "--dry-run writes nothing");
        if f.ends_with("table1.yaml") {
            assert!(stdout.contains("[12/12] variant `both`"), "{stdout}");
        }
        if f.ends_with("table2.yaml") {
            assert!(stdout.contains("[24/24] variant `all`"), "{stdout}");
            assert!(stdout.contains("bevcon.ins.pool=center") && stdout.contains("bevcon.pers.scale_aware=false"), "{stdout}");
        }
    }
}
