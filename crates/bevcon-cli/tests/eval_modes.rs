//! `bevcon eval` picks its mode from its flags and says what is missing.

use std::process::Command;

fn eval(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_bevcon")).arg("eval").args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn eval_without_results_or_checkpoint_names_both_modes() {
    let (ok, err) = eval(&["--out", "/tmp/never"]);
    assert!(!ok);
    assert!(err.contains("--results") && err.contains("--checkpoint"), "{err}");
}

#[test]
fn model_mode_needs_the_run_config_and_no_results_file() {
    let (ok, err) = eval(&["--checkpoint", "runs/x", "--out", "/tmp/never"]);
    assert!(!ok);
    assert!(err.contains("--config RUN.yaml"), "{err}");
    let (ok, err) = eval(&["--checkpoint", "runs/x", "--config", "c.yaml", "--results", "r.json", "--out", "/tmp/never"]);
    assert!(!ok);
    assert!(err.contains("drop --results"), "{err}");
}

#[test]
fn set_overrides_belong_to_the_model_mode() {
    let (ok, err) = eval(&["--results", "r.json", "--dataroot", "d", "--set", "a.b=1", "--out", "/tmp/never"]);
    assert!(!ok);
    assert!(err.contains("--set"), "{err}");
}

/// Issue 26: a results file with samples outside the evaluated (custom) split was evaluated
/// without a word (the devkit drops them); `bevcon eval` warns with their count.
#[test]
fn results_with_samples_outside_the_split_are_counted_in_a_warning_issue_26() {
    use bevcon_eval::results::{camera_meta, write_results, Submission};
    let dir = tempfile::tempdir().unwrap();
    bevcon_data::testkit::TinyWorld::default().write(dir.path(), "v1.0-tiny").unwrap();
    let nusc = bevcon_data::NuScenes::open(dir.path(), "v1.0-tiny").unwrap();
    let results = dir.path().join("results.json");
    let run = |splits: &[&str]| {
        let mut pred = bevcon_eval::EvalBoxes::new();
        for split in splits {
            for i in nusc.split_samples(split).unwrap() {
                pred.add_boxes(&nusc.samples[i].token.to_string(), []);
            }
        }
        write_results(&results, &Submission { meta: camera_meta(), results: pred }).unwrap();
        let args = ["--results", &results.display().to_string(), "--dataroot", &dir.path().display().to_string(), "--version", "v1.0-tiny", "--split", "tiny_val", "--no-plots", "--out", &dir.path().join("out").display().to_string()];
        eval(&args)
    };
    let (ok, err) = run(&["tiny_val"]);
    assert!(ok, "{err}");
    assert!(!err.contains("not in split"), "{err}");
    let (ok, err) = run(&["tiny_val", "tiny_train"]);
    assert!(ok, "{err}");
    let n = nusc.split_samples("tiny_train").unwrap().len();
    assert!(n > 0);
    assert!(err.contains(&format!("warning: {n} sample(s) of {} are not in split `tiny_val` and were not evaluated", results.display())), "{err}");
}
