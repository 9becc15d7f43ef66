//! Faults around a run folder, through the binary (issue 26): a refused resume changes nothing,
//! damaged checkpoints are passed over on resume and named by predict / eval, a file that holds
//! no model weights given as `--checkpoint` says what it is, a stale log is not appended to.

mod common;

use common::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Every file under `dir` with its length and a hash of its bytes.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, (usize, u64)> {
    let mut out = BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                todo.push(p);
            } else {
                let bytes = std::fs::read(&p).unwrap();
                let mut h = std::collections::hash_map::DefaultHasher::new();
                std::hash::Hash::hash(&bytes, &mut h);
                out.insert(p.clone(), (bytes.len(), std::hash::Hasher::finish(&h)));
            }
        }
    }
    out
}

/// `bevcon train` on the e2e config and the shared dataset, no validation or final
/// evaluation, a checkpoint every 2 steps (all kept), plus `extra` arguments.
fn train(extra: &[&str]) -> std::process::Output {
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let mut args = vec!["train", "--quiet", "--config", &cfg, "--set", &data];
    for set in ["train.final_eval=false", "train.validation.every_n_steps=0", "train.validation.every_epoch=false", "train.checkpoint={every_n_steps: 2, keep_last: 0, at_end: true}"] {
        args.extend(["--set", set]);
    }
    args.extend(extra);
    bevcon(&args)
}

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A run of `max_steps` steps ([`train`]) in a new temporary folder: (the folder, RUN).
fn trained(max_steps: u32) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let o = train(&["--set", &format!("train.max_steps={max_steps}"), "--out", &s(&run)]);
    assert!(o.status.success(), "{}", stderr(&o));
    (tmp, run)
}

/// Issue 26: a `--resume` refused for a changed model rewrote RUN/config.yaml with the refused
/// overrides, so the plain `--resume RUN` then failed the same way.
#[test]
fn a_refused_resume_changes_nothing_in_the_run_folder_and_the_plain_resume_still_works_issue_26() {
    let (_tmp, run) = trained(2);
    let run_s = s(&run);
    let before = snapshot(&run);
    assert!(before.contains_key(&run.join("config.yaml")) && before.contains_key(&run.join("train.jsonl")));

    let o = train(&["--set", "train.max_steps=4", "--set", "model.bevformer.encoder.ffn_dims=48", "--resume", &run_s]);
    assert!(!o.status.success(), "a resume with another model width must be refused");
    let e = stderr(&o);
    assert!(e.contains("resuming from") && e.contains("step-0000000002"), "{e}");
    assert_eq!(snapshot(&run), before, "the refused resume changed the run folder");

    let o = train(&["--set", "train.max_steps=4", "--resume", &run_s]);
    assert!(o.status.success(), "{}", stderr(&o));
    let steps: Vec<u64> = records(&run.join("train.jsonl"), "train").iter().map(|r| r["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [1, 2, 3, 4]);
    let resolved = std::fs::read_to_string(run.join("config.yaml")).unwrap();
    assert!(resolved.contains("ffn_dims: 64") && !resolved.contains("ffn_dims: 48"), "{resolved}");
}

/// Cuts `file` to 60 % (`true`) or overwrites one byte in its middle, the size unchanged.
fn damage(file: &Path, truncate: bool) {
    let mut bytes = std::fs::read(file).unwrap();
    if truncate {
        bytes.truncate(bytes.len() * 6 / 10);
    } else {
        let i = bytes.len() / 2;
        bytes[i] ^= 0x5a;
    }
    std::fs::write(file, bytes).unwrap();
}

/// Issue 26: a truncated latest checkpoint stopped `--resume` with a safetensors message and no
/// way forward. Resume falls back to the newest intact checkpoint, saying which and why;
/// predict and eval name the damaged file and the intact ones. Same-size corruption is caught
/// by the checksum.
#[test]
fn a_damaged_latest_checkpoint_is_passed_over_on_resume_and_named_by_predict_and_eval_issue_26() {
    let (tmp, run) = trained(4);
    let run_s = s(&run);
    let (ck2, ck4) = (run.join("checkpoints/step-0000000002"), run.join("checkpoints/step-0000000004"));
    let damaged = ck4.join("model.safetensors");
    damage(&damaged, true);

    let cfg = s(&run.join("config.yaml"));
    let pred = s(&tmp.path().join("pred.json"));
    for args in [
        vec!["predict", "--quiet", "--config", &cfg, "--checkpoint", &run_s, "--out", &pred],
        vec!["eval", "--quiet", "--config", &cfg, "--checkpoint", &s(&ck4), "--out", &s(&tmp.path().join("ev"))],
    ] {
        let e = failing(&args);
        assert!(e.contains(&format!("damaged checkpoint file {}", damaged.display())) && e.contains("cut short"), "{e}");
        assert!(e.contains(&format!("intact checkpoints: {} (step 2)", ck2.display())), "{e}");
    }

    let o = train(&["--set", "train.max_steps=6", "--resume", &run_s]);
    let e = stderr(&o);
    assert!(o.status.success(), "{e}");
    assert!(e.contains(&format!("warning: not resuming from {} (step 4): damaged checkpoint file {}", ck4.display(), damaged.display())), "{e}");
    assert!(e.contains(&format!("resuming from the newest intact checkpoint instead: {} (step 2)", ck2.display())), "{e}");
    let steps: Vec<u64> = records(&run.join("train.jsonl"), "train").iter().map(|r| r["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [1, 2, 3, 4, 3, 4, 5, 6], "steps 3 and 4 run again from step 2's checkpoint");

    // same-size corruption of the new latest: caught by its checksum
    let (ck4, ck6) = (run.join("checkpoints/step-0000000004"), run.join("checkpoints/step-0000000006"));
    let damaged = ck6.join("optimizer.safetensors");
    let size = std::fs::metadata(&damaged).unwrap().len();
    damage(&damaged, false);
    assert_eq!(std::fs::metadata(&damaged).unwrap().len(), size);
    let o = train(&["--set", "train.max_steps=7", "--resume", &run_s]);
    let e = stderr(&o);
    assert!(o.status.success(), "{e}");
    assert!(e.contains(&format!("not resuming from {} (step 6): damaged checkpoint file {}", ck6.display(), damaged.display())) && e.contains("its bytes changed"), "{e}");
    assert!(e.contains(&format!("instead: {} (step 4)", ck4.display())), "{e}");
    // an explicit step-* folder that is damaged is refused, naming the intact ones
    damage(&ck2.join("config.txt"), true);
    let o = train(&["--set", "train.max_steps=7", "--resume", &s(&ck2)]);
    let e = stderr(&o);
    assert!(!o.status.success());
    assert!(e.contains(&format!("damaged checkpoint file {}", ck2.join("config.txt").display())) && e.contains(&format!("{} (step 4)", ck4.display())), "{e}");
}

/// Issue 26: a YAML file or an optimizer file given as `--checkpoint` said `header too large`
/// or listed every variable (50 KB); now the error says what the file is and what was
/// expected, and stays short.
#[test]
fn a_file_that_holds_no_model_weights_given_as_checkpoint_says_what_it_is_issue_26() {
    let (tmp, run) = trained(1);
    let cfg = s(&run.join("config.yaml"));
    let ck = run.join("checkpoints/step-0000000001");
    let pred = s(&tmp.path().join("pred.json"));
    let cases = [
        (run.join("config.yaml"), "is a run config (YAML: it belongs in --config), not a safetensors weights file"),
        (ck.join("meta.json"), "is a checkpoint's meta.json (give its folder), not a safetensors weights file"),
        (ck.join("optimizer.safetensors"), "optimizer moments (m.* / v.*, a checkpoint's optimizer.safetensors), not model weights"),
    ];
    for (file, what) in cases {
        let e = failing(&["predict", "--quiet", "--config", &cfg, "--checkpoint", &s(&file), "--out", &pred]);
        assert!(e.contains(&s(&file)) && e.contains(what), "{e}");
        assert!(e.contains("expected model weights: a model .safetensors file, a step-* folder, a checkpoint root or a run folder"), "{e}");
        assert!(e.len() < 1500, "{} bytes of error", e.len());
    }
}

/// Issue 26: a fresh `train` into a folder holding an old train.jsonl (no checkpoint) appended
/// to the stale log; it is refused, naming the file and the way out.
#[test]
fn a_fresh_run_into_a_folder_with_a_stale_log_is_refused_naming_it_issue_26() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    let log = run.join("train.jsonl");
    std::fs::write(&log, "{\"kind\":\"train\",\"step\":1}\n").unwrap();
    let o = train(&["--set", "train.max_steps=1", "--out", &s(&run)]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains(&format!("{} holds the log of an earlier run but no checkpoint", log.display())) && e.contains("remove it"), "{e}");
    assert_eq!(std::fs::read_to_string(&log).unwrap(), "{\"kind\":\"train\",\"step\":1}\n");
    assert!(!run.join("config.yaml").exists());
}

/// Issue 26: a killed synthesis left `.NAME.synth-tmp-PID` beside the dataroot forever; the
/// next synthesis removes those whose process is gone (and leaves a live one's, and other
/// dataroots', alone).
#[test]
fn a_synthesis_removes_the_temporary_folders_that_killed_ones_left_issue_26() {
    let tmp = tempfile::tempdir().unwrap();
    // no process has a PID above pid_max
    let pid_max: u64 = std::fs::read_to_string("/proc/sys/kernel/pid_max").map_or(4_194_304, |s| s.trim().parse().unwrap());
    let dead = tmp.path().join(format!(".data.synth-tmp-{}", pid_max + 1));
    let alive = tmp.path().join(format!(".data.synth-tmp-{}", std::process::id()));
    let other = tmp.path().join(format!(".other.synth-tmp-{}", pid_max + 1));
    for d in [&dead, &alive, &other] {
        std::fs::create_dir_all(d.join("v1.0-synth")).unwrap();
        std::fs::write(d.join("v1.0-synth/sample.json"), "[").unwrap();
    }
    let (cfg, root) = (s(&e2e_config()), tmp.path().join("data"));
    let o = bevcon(&["train", "--config", &cfg, "--set", &format!("data.dataroot={}", s(&root)), "--set", "train.max_steps=1", "--set", "train.final_eval=false", "--out", &s(&tmp.path().join("run"))]);
    let e = stderr(&o);
    assert!(o.status.success(), "{e}");
    assert!(root.join("v1.0-synth/sample.json").is_file());
    assert!(!dead.exists(), "{} is left", dead.display());
    assert!(e.contains(&format!("removed {}, left by a killed synthesis (process {} is gone)", dead.display(), pid_max + 1)), "{e}");
    assert!(alive.is_dir() && other.is_dir(), "a live synthesis' folder and another dataroot's are kept");
}
