//! Checkpoints: round trip, atomic writes, latest pointer, keep-last-K, refusal of NaN.

use bevcon_train::checkpoint::{checkpoint_name, latest_in, load_into_vars};
use bevcon_train::{AdamWConfig, Checkpoint, CheckpointManager, TensorMap, TrainError};
use candle_core::{DType, Device, Tensor, Var};
use std::collections::BTreeMap;
use std::fs;

fn t(v: &[f32]) -> Tensor {
    Tensor::from_slice(v, v.len(), &Device::Cpu).unwrap()
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()
}

fn sample(step: u64) -> Checkpoint {
    let vars = vec![("img_backbone.w".to_string(), Var::from_tensor(&t(&[1.5, -0.25, 3.0e-7])).unwrap()), ("head.b".to_string(), Var::from_tensor(&t(&[0.1])).unwrap())];
    let mut opt = AdamWConfig::default().build(&vars).unwrap();
    let loss = (vars[0].1.as_tensor().sqr().unwrap().sum_all().unwrap() + vars[1].1.as_tensor().sum_all().unwrap()).unwrap();
    opt.step(&loss.backward().unwrap(), 1e-3).unwrap();
    let mut model = TensorMap::new();
    for (n, v) in &vars {
        model.insert(n.clone(), v.as_detached_tensor());
    }
    let ema: TensorMap = BTreeMap::from([("img_backbone.w".to_string(), t(&[1.0, 2.0, 3.0]))]);
    let bn: TensorMap = BTreeMap::from([
        ("bn1.running_mean".to_string(), t(&[0.5])),
        ("bn1.running_var".to_string(), Tensor::new(&[2.0f64], &Device::Cpu).unwrap()),
    ]);
    Checkpoint {
        step,
        epoch: step / 10,
        step_in_epoch: step % 10,
        micro_batches: 2,
        model,
        extra: BTreeMap::from([("ema".to_string(), ema), ("bn_stats".to_string(), bn)]),
        optimizer: opt.state(),
        rng: BTreeMap::from([("data".to_string(), vec![0u8, 1, 255, 7]), ("empty".to_string(), vec![])]),
        config_text: "epochs: 24\nlr: 2e-4\n".to_string(),
    }
}

fn assert_same(a: &Checkpoint, b: &Checkpoint) {
    assert_eq!((a.step, a.epoch, a.step_in_epoch, a.micro_batches), (b.step, b.epoch, b.step_in_epoch, b.micro_batches));
    assert_eq!(a.model.keys().collect::<Vec<_>>(), b.model.keys().collect::<Vec<_>>());
    for (k, v) in &a.model {
        assert_eq!(bits(v), bits(&b.model[k]), "{k}");
    }
    assert_eq!(a.extra.keys().collect::<Vec<_>>(), b.extra.keys().collect::<Vec<_>>());
    for (set, m) in &a.extra {
        for (k, v) in m {
            let w = &b.extra[set][k];
            assert_eq!(v.dtype(), w.dtype());
            assert_eq!(v.to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap(), w.to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap());
        }
    }
    assert_eq!(a.optimizer.params.keys().collect::<Vec<_>>(), b.optimizer.params.keys().collect::<Vec<_>>());
    for (k, p) in &a.optimizer.params {
        let q = &b.optimizer.params[k];
        assert_eq!(p.step, q.step);
        assert_eq!(bits(&p.m), bits(&q.m));
        assert_eq!(bits(&p.v), bits(&q.v));
    }
    assert_eq!(a.rng, b.rng);
    assert_eq!(a.config_text, b.config_text);
}

#[test]
fn checkpoint_round_trips_every_field_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 3).unwrap();
    let ck = sample(17);
    let path = mgr.save(&ck).unwrap();
    assert_eq!(path, dir.path().join("step-0000000017"));
    let mut files: Vec<String> = fs::read_dir(&path).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    files.sort();
    assert_eq!(files, ["config.txt", "extra.bn_stats.safetensors", "extra.ema.safetensors", "meta.json", "model.safetensors", "optimizer.safetensors"]);
    assert_eq!(fs::read_to_string(dir.path().join("latest")).unwrap(), "step-0000000017");
    let back = Checkpoint::load(&path, &Device::Cpu).unwrap();
    assert_same(&ck, &back);
    // The root resolves to its latest.
    assert_same(&ck, &Checkpoint::load(dir.path(), &Device::Cpu).unwrap());
}

#[test]
fn a_checkpoint_written_before_micro_batches_existed_loads_as_one_batch_a_step() {
    let dir = tempfile::tempdir().unwrap();
    let path = CheckpointManager::open(dir.path(), 0).unwrap().save(&sample(5)).unwrap();
    assert_eq!(remove_from_meta(&path, "micro_batches"), 2);
    let back = Checkpoint::load(&path, &Device::Cpu).unwrap();
    assert_eq!((back.step, back.micro_batches), (5, 1));
}

/// Removes `key` from a checkpoint's meta.json (as a checkpoint written before it existed);
/// returns its value.
fn remove_from_meta(ck: &std::path::Path, key: &str) -> serde_json::Value {
    let meta_path = ck.join("meta.json");
    let mut meta: serde_json::Value = serde_json::from_str(&fs::read_to_string(&meta_path).unwrap()).unwrap();
    let value = meta.as_object_mut().unwrap().remove(key).unwrap();
    fs::write(&meta_path, serde_json::to_string_pretty(&meta).unwrap()).unwrap();
    value
}

#[test]
fn meta_json_holds_position_step_counts_and_hex_rng() {
    let dir = tempfile::tempdir().unwrap();
    let path = CheckpointManager::open(dir.path(), 0).unwrap().save(&sample(23)).unwrap();
    let meta: serde_json::Value = serde_json::from_str(&fs::read_to_string(path.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["format"], "bevcon-train-checkpoint");
    assert_eq!(meta["version"], 1);
    assert_eq!((meta["step"].as_u64(), meta["epoch"].as_u64(), meta["step_in_epoch"].as_u64()), (Some(23), Some(2), Some(3)));
    assert_eq!(meta["optimizer_steps"]["img_backbone.w"], 1);
    assert_eq!(meta["rng"]["data"], "0001ff07");
    assert_eq!(meta["extra_files"]["ema"], "extra.ema.safetensors");
}

#[test]
fn killed_write_leaves_previous_checkpoint_loadable_and_partial_temp_is_ignored_then_cleaned() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 3).unwrap();
    let good = sample(10);
    mgr.save(&good).unwrap();
    // Simulate a process killed in the middle of writing step 20: a temp folder with a
    // truncated tensor file and no meta, plus a half-written pointer temp file.
    let full = sample(20);
    let tmp = dir.path().join(format!(".tmp-{}-4242", checkpoint_name(20)));
    fs::create_dir(&tmp).unwrap();
    let bytes = safetensors::serialize(full.model.iter().map(|(k, v)| (k.clone(), v.clone())), None).unwrap();
    fs::write(tmp.join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    fs::write(dir.path().join(".tmp-latest-4242"), "step-00000").unwrap();

    // Readers ignore the leftovers.
    assert_eq!(latest_in(dir.path()).unwrap(), Some(dir.path().join("step-0000000010")));
    assert_same(&good, &Checkpoint::load(dir.path(), &Device::Cpu).unwrap());
    assert_eq!(mgr.list().unwrap().len(), 1);

    // Re-opening (what a restarted run does) removes them, and training can save again.
    let mgr = CheckpointManager::open(dir.path(), 3).unwrap();
    assert!(!tmp.exists());
    assert!(!dir.path().join(".tmp-latest-4242").exists());
    mgr.save(&full).unwrap();
    assert_same(&full, &Checkpoint::load(dir.path(), &Device::Cpu).unwrap());
}

#[test]
fn dangling_or_missing_latest_pointer_falls_back_to_the_newest_complete_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 0).unwrap();
    mgr.save(&sample(5)).unwrap();
    mgr.save(&sample(9)).unwrap();
    fs::write(dir.path().join("latest"), "step-0000000099").unwrap();
    assert_eq!(latest_in(dir.path()).unwrap(), Some(dir.path().join("step-0000000009")));
    fs::remove_file(dir.path().join("latest")).unwrap();
    assert_eq!(latest_in(dir.path()).unwrap(), Some(dir.path().join("step-0000000009")));
    // A step folder without meta.json (not a completed checkpoint) is not a candidate.
    fs::create_dir(dir.path().join("step-0000000100")).unwrap();
    assert_eq!(latest_in(dir.path()).unwrap(), Some(dir.path().join("step-0000000009")));
    let empty = tempfile::tempdir().unwrap();
    assert_eq!(latest_in(empty.path()).unwrap(), None);
    assert!(matches!(Checkpoint::load(empty.path(), &Device::Cpu), Err(TrainError::NoCheckpoint(_))));
}

#[test]
fn keep_last_k_prunes_the_oldest_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 2).unwrap();
    for s in [1, 2, 3, 4] {
        mgr.save(&sample(s)).unwrap();
    }
    let steps: Vec<u64> = mgr.list().unwrap().into_iter().map(|(s, _)| s).collect();
    assert_eq!(steps, vec![3, 4]);
    assert_eq!(mgr.latest().unwrap(), Some(dir.path().join("step-0000000004")));
}

#[test]
fn saving_the_same_step_again_replaces_it() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 0).unwrap();
    mgr.save(&sample(4)).unwrap();
    let mut ck = sample(4);
    ck.config_text = "second".into();
    mgr.save(&ck).unwrap();
    assert_eq!(Checkpoint::load(dir.path(), &Device::Cpu).unwrap().config_text, "second");
    assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 2, "step folder and latest only");
}

#[test]
fn a_checkpoint_moved_aside_by_a_killed_re_save_is_restored_on_open() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 0).unwrap();
    mgr.save(&sample(3)).unwrap();
    let ck = sample(4);
    mgr.save(&ck).unwrap();
    // Killed between "move the old step-4 aside" and "rename the new one in".
    fs::rename(dir.path().join("step-0000000004"), dir.path().join(".tmp-old-step-0000000004-777")).unwrap();
    fs::create_dir(dir.path().join(".tmp-step-0000000004-777")).unwrap();
    assert_eq!(latest_in(dir.path()).unwrap(), Some(dir.path().join("step-0000000003")), "dangling pointer falls back");
    CheckpointManager::open(dir.path(), 0).unwrap();
    assert_same(&ck, &Checkpoint::load(dir.path(), &Device::Cpu).unwrap());
    assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 3, "step-3, step-4, latest");
}

#[test]
fn non_finite_tensors_are_never_written() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 0).unwrap();
    mgr.save(&sample(1)).unwrap();
    let mut bad = sample(2);
    bad.model.insert("head.b".into(), t(&[f32::NAN]));
    let e = mgr.save(&bad).unwrap_err();
    assert!(matches!(&e, TrainError::NonFiniteCheckpoint { set, name } if set == "model" && name == "head.b"), "{e}");
    let mut bad = sample(2);
    bad.extra.get_mut("ema").unwrap().insert("x".into(), t(&[f32::INFINITY]));
    assert!(matches!(mgr.save(&bad), Err(TrainError::NonFiniteCheckpoint { .. })));
    assert_eq!(mgr.list().unwrap().len(), 1);
    assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 2, "no temp leftovers");
    assert_eq!(mgr.latest().unwrap(), Some(dir.path().join("step-0000000001")));
}

#[test]
fn bad_extra_set_names_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 0).unwrap();
    let mut ck = sample(1);
    ck.extra.insert("../evil".into(), TensorMap::new());
    assert!(matches!(mgr.save(&ck), Err(TrainError::Config { .. })));
}

#[test]
fn loading_into_vars_checks_names_and_shapes() {
    let ck = sample(1);
    let good = vec![
        ("img_backbone.w".to_string(), Var::zeros(3, DType::F32, &Device::Cpu).unwrap()),
        ("head.b".to_string(), Var::zeros(1, DType::F32, &Device::Cpu).unwrap()),
    ];
    load_into_vars(&ck.model, &good, "model").unwrap();
    assert_eq!(bits(good[0].1.as_tensor()), bits(&ck.model["img_backbone.w"]));
    let missing = vec![("img_backbone.w".to_string(), Var::zeros(3, DType::F32, &Device::Cpu).unwrap())];
    assert!(matches!(load_into_vars(&ck.model, &missing, "model"), Err(TrainError::CheckpointMismatch { .. })));
    let shape = vec![
        ("img_backbone.w".to_string(), Var::zeros(4, DType::F32, &Device::Cpu).unwrap()),
        ("head.b".to_string(), Var::zeros(1, DType::F32, &Device::Cpu).unwrap()),
    ];
    assert!(matches!(load_into_vars(&ck.model, &shape, "model"), Err(TrainError::CheckpointMismatch { .. })));
}

const CRASH_ROOT_ENV: &str = "BEVCON_TRAIN_CRASH_ROOT";

fn filled(step: u64) -> Checkpoint {
    let v = step as f32;
    let d = Device::Cpu;
    Checkpoint {
        step,
        epoch: step,
        step_in_epoch: 0,
        micro_batches: 1,
        model: BTreeMap::from([("w".to_string(), Tensor::full(v, 1 << 20, &d).unwrap())]),
        extra: BTreeMap::from([("ema".to_string(), BTreeMap::from([("w".to_string(), Tensor::full(v, 1 << 18, &d).unwrap())]))]),
        optimizer: Default::default(),
        rng: BTreeMap::from([("s".to_string(), step.to_le_bytes().to_vec())]),
        config_text: format!("step {step}"),
    }
}

/// Not a test by itself: the child process of
/// `process_killed_while_writing_leaves_a_consistent_latest_checkpoint`, which runs this test
/// binary with `--ignored --exact` and kills it at some point of its write loop.
#[test]
#[ignore = "helper process, run by process_killed_while_writing_leaves_a_consistent_latest_checkpoint"]
fn crash_child_writer() {
    // Without the parent's folder (e.g. `--include-ignored`) there is nothing to do.
    let Ok(root) = std::env::var(CRASH_ROOT_ENV) else { return };
    let mgr = CheckpointManager::open(&root, 2).unwrap();
    for step in 1..100_000 {
        mgr.save(&filled(step)).unwrap();
    }
}

#[test]
fn process_killed_while_writing_leaves_a_consistent_latest_checkpoint() {
    let exe = std::env::current_exe().unwrap();
    let mut leftovers_seen = 0;
    for delay_ms in [5u64, 23, 41, 67] {
        let dir = tempfile::tempdir().unwrap();
        let mut child = std::process::Command::new(&exe)
            .args(["--exact", "crash_child_writer", "--ignored", "--test-threads=1"])
            .env(CRASH_ROOT_ENV, dir.path())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let t0 = std::time::Instant::now();
        while !dir.path().join("latest").exists() {
            assert!(t0.elapsed().as_secs() < 30, "child never wrote a checkpoint");
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        child.kill().unwrap(); // SIGKILL: no destructor, no cleanup
        child.wait().unwrap();

        leftovers_seen += fs::read_dir(dir.path()).unwrap().filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with(".tmp-")).count();
        // The latest checkpoint loads and is internally consistent (every value from one step).
        let ck = Checkpoint::load(dir.path(), &Device::Cpu).unwrap();
        let s = ck.step as f32;
        assert!(ck.model["w"].to_vec1::<f32>().unwrap().iter().all(|&x| x == s));
        assert!(ck.extra["ema"]["w"].to_vec1::<f32>().unwrap().iter().all(|&x| x == s));
        assert_eq!(ck.rng["s"], ck.step.to_le_bytes().to_vec());
        assert_eq!(ck.config_text, format!("step {}", ck.step));
        // Every completed checkpoint still there loads too.
        for (step, p) in bevcon_train::checkpoint::list_checkpoints(dir.path()).unwrap() {
            assert_eq!(Checkpoint::load(&p, &Device::Cpu).unwrap().step, step);
        }
        // Re-opening cleans the leftovers and saving continues.
        let mgr = CheckpointManager::open(dir.path(), 2).unwrap();
        assert_eq!(fs::read_dir(dir.path()).unwrap().filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with(".tmp-")).count(), 0);
        mgr.save(&filled(ck.step + 1)).unwrap();
        assert_eq!(Checkpoint::load(dir.path(), &Device::Cpu).unwrap().step, ck.step + 1);
    }
    eprintln!("temp leftovers of killed writes seen: {leftovers_seen}");
}

#[test]
fn pruning_never_leaves_a_half_deleted_checkpoint_that_looks_complete() {
    // Regression (stop 10): pruning deleted `step-*` folders in place, so a kill during the
    // deletion could leave `step-X/meta.json` without `model.safetensors`, listed as complete.
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 2).unwrap();
    for step in 1..=4 {
        mgr.save(&filled(step)).unwrap();
    }
    let steps: Vec<u64> = mgr.list().unwrap().into_iter().map(|(s, _)| s).collect();
    assert_eq!(steps, vec![3, 4]);
    assert!(fs::read_dir(dir.path()).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().starts_with(".tmp-")));
    // What a kill mid-prune leaves now: a renamed, partly deleted folder. Readers ignore it and
    // `open` removes it instead of restoring it.
    let doomed = dir.path().join(format!(".tmp-prune-{}-1", checkpoint_name(3)));
    fs::rename(dir.path().join(checkpoint_name(3)), &doomed).unwrap();
    fs::remove_file(doomed.join("model.safetensors")).unwrap();
    let listed: Vec<u64> = bevcon_train::checkpoint::list_checkpoints(dir.path()).unwrap().into_iter().map(|(s, _)| s).collect();
    assert_eq!(listed, vec![4]);
    CheckpointManager::open(dir.path(), 2).unwrap();
    assert!(!doomed.exists());
    assert!(!dir.path().join(checkpoint_name(2)).exists() && !dir.path().join(checkpoint_name(3)).exists());
    assert_eq!(Checkpoint::load(dir.path(), &Device::Cpu).unwrap().step, 4);
}

/// Damages `file` of a checkpoint folder: cut to `keep` of its bytes, or (None) one byte in
/// the middle overwritten, the length unchanged.
fn damage(file: &std::path::Path, keep: Option<f64>) {
    let mut bytes = fs::read(file).unwrap();
    match keep {
        Some(f) => bytes.truncate((bytes.len() as f64 * f) as usize),
        None => {
            let i = bytes.len() / 2;
            bytes[i] ^= 0x5a;
        }
    }
    fs::write(file, bytes).unwrap();
}

/// Issue 26: a truncated latest checkpoint stopped a resume with a safetensors message; a
/// same-size overwrite loaded silently. `meta.json` records each file's length and CRC-32,
/// verified on load, naming the file.
#[test]
fn checksums_in_meta_json_catch_a_truncated_or_overwritten_file_issue_26() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 0).unwrap();
    let path = mgr.save(&sample(9)).unwrap();
    let meta: serde_json::Value = serde_json::from_str(&fs::read_to_string(path.join("meta.json")).unwrap()).unwrap();
    for f in ["model.safetensors", "optimizer.safetensors", "extra.ema.safetensors", "extra.bn_stats.safetensors", "config.txt"] {
        let bytes = fs::read(path.join(f)).unwrap();
        assert_eq!(meta["files"][f]["bytes"], bytes.len() as u64, "{f}");
        assert_eq!(meta["files"][f]["crc32"], format!("{:08x}", crc32(&bytes)), "{f}");
    }
    assert_eq!(bevcon_train::checkpoint::verify(&path).unwrap(), true);
    for (file, keep, why) in [
        ("model.safetensors", Some(0.6), "cut short"),
        ("optimizer.safetensors", None, "its bytes changed"),
        ("extra.ema.safetensors", None, "its bytes changed"),
        ("config.txt", Some(0.5), "cut short"),
    ] {
        let p = mgr.save(&sample(10)).unwrap();
        let target = p.join(file);
        damage(&target, keep);
        for e in [Checkpoint::load(&p, &Device::Cpu).unwrap_err(), bevcon_train::checkpoint::verify(&p).unwrap_err()] {
            match &e {
                TrainError::DamagedCheckpoint { path, message } => {
                    assert_eq!(path, &target);
                    assert!(message.contains(why), "{file}: {message}");
                }
                other => panic!("{file}: {other}"),
            }
        }
        // inference reads the model file alone: verified too, and only it
        let model = bevcon_train::checkpoint::load_model(&p, &Device::Cpu);
        assert_eq!(model.is_err(), file == "model.safetensors", "{file}");
    }
}

/// CRC-32 (IEEE), bit by bit: the reference the recorded checksums are compared with.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 };
        }
    }
    !c
}

/// Issue 26: checkpoints written before the checksums load unverified.
#[test]
fn a_checkpoint_without_checksums_still_loads_issue_26() {
    let dir = tempfile::tempdir().unwrap();
    let path = CheckpointManager::open(dir.path(), 0).unwrap().save(&sample(5)).unwrap();
    assert!(remove_from_meta(&path, "files")["model.safetensors"]["crc32"].is_string());
    assert_same(&Checkpoint::load(&path, &Device::Cpu).unwrap(), &sample(5));
    assert_eq!(bevcon_train::checkpoint::verify(&path).unwrap(), false, "nothing to verify");
}

/// Issue 26: a damaged latest checkpoint makes the newest intact one the one to resume, and
/// the damaged ones are reported with their step and why.
#[test]
fn the_newest_intact_checkpoint_is_found_past_damaged_ones_issue_26() {
    use bevcon_train::checkpoint::{intact_checkpoints, load_newest_intact};
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::open(dir.path(), 0).unwrap();
    for step in [10, 20, 30] {
        mgr.save(&sample(step)).unwrap();
    }
    let root = dir.path();
    damage(&root.join("step-0000000030/model.safetensors"), Some(0.6));
    damage(&root.join("step-0000000020/optimizer.safetensors"), None);
    let (ck, found, skipped) = load_newest_intact(root, &Device::Cpu).unwrap();
    assert_eq!((ck.step, found), (10, root.join("step-0000000010")));
    assert_same(&ck, &sample(10));
    let seen: Vec<(u64, String)> = skipped.iter().map(|s| (s.step, s.error.to_string())).collect();
    assert_eq!(seen.len(), 2, "{seen:?}");
    assert_eq!(seen[0].0, 30);
    assert!(seen[0].1.contains("step-0000000030/model.safetensors") && seen[0].1.contains("cut short"), "{seen:?}");
    assert_eq!(seen[1].0, 20);
    assert!(seen[1].1.contains("step-0000000020/optimizer.safetensors") && seen[1].1.contains("bytes changed"), "{seen:?}");
    assert_eq!(intact_checkpoints(root).unwrap(), vec![(10, root.join("step-0000000010"))]);
    // a `latest` naming a missing folder is reported too, not passed over silently
    fs::write(root.join("latest"), "step-0000000040").unwrap();
    let (ck, _, skipped) = load_newest_intact(root, &Device::Cpu).unwrap();
    assert_eq!((ck.step, skipped.len(), skipped[0].step), (10, 3, 40));
    // none intact: an error naming each
    damage(&root.join("step-0000000010/config.txt"), Some(0.5));
    let e = load_newest_intact(root, &Device::Cpu).unwrap_err();
    assert!(matches!(e, TrainError::NoIntactCheckpoint { .. }), "{e}");
    assert!(e.to_string().contains("step-0000000010/config.txt"), "{e}");
}

/// Issue 26: a mismatch lists at most 8 names of each kind (an optimizer file given as model
/// weights listed every variable, 50 KB of them).
#[test]
fn a_name_mismatch_lists_a_few_names_and_counts_the_rest_issue_26() {
    let vars: Vec<(String, Var)> = (0..30).map(|i| (format!("layer{i:02}.w"), Var::zeros(1, DType::F32, &Device::Cpu).unwrap())).collect();
    let theirs: TensorMap = (0..20).map(|i| (format!("m.layer{i:02}.w"), t(&[0.0]))).collect();
    let e = load_into_vars(&theirs, &vars, "model").unwrap_err().to_string();
    assert!(e.contains("30 variables missing from the checkpoint [\"layer00.w\""), "{e}");
    assert!(e.contains("and 22 more, 20 unexpected [\"m.layer00.w\"") && e.contains("and 12 more"), "{e}");
    assert!(!e.contains("layer08.w"), "{e}");
}
