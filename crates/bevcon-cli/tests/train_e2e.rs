//! End-to-end tests of `bevcon train / predict / eval` through the binary, on a small
//! synthetic dataset and the tiny BEVFormer of `configs/test/bevformer_e2e.yaml` (BEVCon on).

mod common;

use bevcon_eval::results::read_results;
use common::*;
use serde_json::Value;
use std::path::Path;

#[test]
fn train_with_bevcon_synthesises_data_trains_validates_and_writes_every_output() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, run) = (tmp.path().join("data"), tmp.path().join("run"));
    let cfg = s(&e2e_config());
    let stdout = ok(&["train", "--quiet", "--config", &cfg, "--set", &format!("data.dataroot={}", s(&data)), "--out", &s(&run)]).stdout;
    let stdout = String::from_utf8_lossy(&stdout);
    assert!(stdout.contains("final evaluation on `synth_val` at step 30: NDS"), "{stdout}");
    assert!(data.join("v1.0-synth/sample.json").is_file(), "the dataset was not synthesised");

    // the resolved config is saved and loads again
    let resolved = std::fs::read_to_string(run.join("config.yaml")).unwrap();
    assert!(resolved.contains("backbone_lr_mult: 0.1") && resolved.contains("enabled: true"), "{resolved}");

    // log: 30 steps (5 epochs x 6 samples), every detection and contrast term finite
    let log = run.join("train.jsonl");
    let train = records(&log, "train");
    assert_eq!(train.len(), 30);
    assert_eq!(train.last().unwrap()["step"], 30);
    for r in &train {
        let loss = r["loss"].as_object().unwrap();
        for key in ["total", "d0.cls", "d0.bbox", "d1.cls", "d1.bbox", "ins.l0", "ins.l1", "pers.p0"] {
            assert!(loss[key].as_f64().unwrap().is_finite(), "{key} in {r}");
        }
        assert!(r["extra"]["ins.pairs"].as_f64().unwrap() >= 0.0);
        assert_eq!(r["lr"].as_object().unwrap().len(), 4, "backbone / default groups with and without decay: {r}");
    }
    // it learns: the total loss of the last 5 steps is below that of the first 5
    let mean = |r: &[Value]| r.iter().map(|x| x["loss"]["total"].as_f64().unwrap()).sum::<f64>() / r.len() as f64;
    let (first, last) = (mean(&train[..5]), mean(&train[25..]));
    assert!(last < first, "total loss did not fall: first 5 steps {first}, last 5 {last}");
    let lr = &train[10]["lr"];
    let ratio = lr["backbone"].as_f64().unwrap() / lr["default"].as_f64().unwrap();
    assert!((ratio - 0.1).abs() < 1e-9, "backbone lr multiplier: {lr}");
    // periodic validation at steps 15 and 30, plus the final evaluation
    let val = records(&log, "val");
    let steps: Vec<u64> = val.iter().map(|v| v["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, vec![15, 30, 30], "{val:?}");
    for v in &val {
        let nds = v["metrics"]["nds"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&nds));
    }
    assert!(run.join("val/step-0000000015/metrics_summary.json").is_file());

    // checkpoints: model, optimizer, EMA twin set; keep_last 2
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    assert_eq!(latest.trim(), "step-0000000030");
    let ck = run.join("checkpoints/step-0000000030");
    for f in ["model.safetensors", "optimizer.safetensors", "extra.ema.safetensors", "meta.json", "config.txt"] {
        assert!(ck.join(f).is_file(), "{f} missing");
    }
    assert!(run.join("checkpoints/step-0000000020").is_dir() && !run.join("checkpoints/step-0000000010").exists());

    // outputs of the final evaluation
    for f in ["loss.png", "metrics.json", "results_nusc.json", "eval/metrics_summary.json", "eval/metrics_details.json"] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    let sub = read_results(&run.join("results_nusc.json"), 500).unwrap();
    assert_eq!(sub.results.samples.len(), 6, "every synth_val sample is in the results");
    assert!(sub.results.num_boxes() > 0);
    let metrics: Value = serde_json::from_str(&std::fs::read_to_string(run.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["step"], 30);
    assert!(metrics["nds"].as_f64().is_some() && metrics["map"].as_f64().is_some());

    // predict with the checkpoint: the same validated results as the final evaluation
    let res = tmp.path().join("pred/results.json");
    let resolved_cfg = s(&run.join("config.yaml"));
    ok(&["predict", "--quiet", "--config", &resolved_cfg, "--checkpoint", &s(&run), "--out", &s(&res)]);
    let pred = read_results(&res, 500).unwrap();
    assert_eq!(pred.results, sub.results, "predict from the last checkpoint equals the final evaluation's predictions");
    for b in pred.results.all() {
        assert!(b.size.iter().all(|&x| x > 0.0));
        let q = b.rotation;
        assert!(((q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt() - 1.0).abs() < 1e-6);
        assert!(b.attribute_name.is_empty() || b.detection_name.attributes().contains(&b.attribute_name));
    }

    // eval --config --checkpoint: predict + evaluate into a folder
    let ev = tmp.path().join("eval_model");
    let out = ok(&["eval", "--quiet", "--config", &resolved_cfg, "--checkpoint", &s(&ck), "--out", &s(&ev)]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("NDS"));
    for f in ["results_nusc.json", "metrics_summary.json", "metrics_details.json", "metrics.json"] {
        assert!(ev.join(f).is_file(), "{f} missing");
    }
    let a: Value = serde_json::from_str(&std::fs::read_to_string(ev.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(a["nds"], metrics["nds"], "eval --checkpoint reproduces the final evaluation");

    // a second `train` into the same folder without --resume is refused
    let e = failing(&["train", "--quiet", "--config", &cfg, "--set", &format!("data.dataroot={}", s(&data)), "--out", &s(&run)]);
    assert!(e.contains("--resume"), "{e}");
}

#[test]
fn resumed_run_logs_exactly_the_losses_of_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    // with BEVFormer's temporal queue (2 frames, the reference's random draw of the previous one)
    let common = [
        "--set",
        "train.epochs=2",
        "--set",
        "train.validation.every_epoch=false",
        "--set",
        "train.validation.every_n_steps=0",
        "--set",
        "train.final_eval=false",
        "--set",
        "model.bevformer.queue_length=2",
    ];
    let (full, part) = (tmp.path().join("full"), tmp.path().join("part"));

    let mut a = vec!["train", "--quiet", "--config", &cfg, "--set", &data, "--set", "train.save_initial_weights=true"];
    let full_s = s(&full);
    a.extend(common);
    a.extend(["--out", &full_s]);
    ok(&a);

    let init = format!("train.init_weights={}", s(&full.join("initial_weights.safetensors")));
    let part_s = s(&part);
    let mut b = vec!["train", "--quiet", "--config", &cfg, "--set", &data, "--set", &init, "--set", "train.max_steps=6"];
    b.extend(common);
    b.extend(["--out", &part_s]);
    ok(&b);
    assert_eq!(records(&part.join("train.jsonl"), "train").len(), 6);
    assert_eq!(std::fs::read_to_string(part.join("checkpoints/latest")).unwrap().trim(), "step-0000000006");

    let mut c = vec!["train", "--quiet", "--config", &cfg, "--set", &data, "--set", &init];
    c.extend(common);
    c.extend(["--resume", &part_s]);
    ok(&c);

    let straight = records(&full.join("train.jsonl"), "train");
    let resumed = records(&part.join("train.jsonl"), "train");
    assert_eq!(straight.len(), 12);
    assert_eq!(resumed.len(), 12);
    for (x, y) in straight.iter().zip(&resumed) {
        assert_eq!(x["step"], y["step"]);
        assert_eq!(x["loss"], y["loss"], "step {}: losses differ", x["step"]);
        assert_eq!(x["extra"], y["extra"], "step {}: BEVCon logs differ", x["step"]);
        assert_eq!(x["grad_norm"], y["grad_norm"], "step {}", x["step"]);
        assert_eq!(x["lr"], y["lr"], "step {}", x["step"]);
    }
}

#[test]
fn absurd_learning_rate_stops_naming_the_step_and_term_and_keeps_the_last_good_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("nan");
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    // normal for the first epoch (6 steps), then lr x 1e15
    let e = failing(&[
        "train",
        "--quiet",
        "--config",
        &cfg,
        "--set",
        &data,
        "--set",
        "train.schedule={policy: {type: step, epochs: [1], gamma: 1.0e15}, warmup: {iters: 0}}",
        "--set",
        "train.grad_clip=null",
        "--set",
        "train.checkpoint.every_n_steps=2",
        "--out",
        &s(&run),
    ]);
    // 7 steps logged, the 8th failed: every error message counts steps from 1, as train.jsonl
    // does (issue 26; it said "step 7 (0-based)")
    assert!(e.contains("non-finite loss at step 8 of the run (1 = the first, as in train.jsonl), term `"), "{e}");
    assert!(e.contains("step-0000000006 is kept"), "{e}");
    assert_eq!(std::fs::read_to_string(run.join("checkpoints/latest")).unwrap().trim(), "step-0000000006");
    assert!(run.join("checkpoints/step-0000000006/model.safetensors").is_file());
    let errors = records(&run.join("train.jsonl"), "error");
    assert_eq!(errors.len(), 1);
    assert_eq!(errors[0]["step"], 7);
    assert_eq!(records(&run.join("train.jsonl"), "train").len(), 7);
    // the kept checkpoint resumes into the same run folder (and fails again at the same step
    // with the same lr)
    let kept = run.join("checkpoints/step-0000000006");
    let e2 = failing(&["train", "--quiet", "--config", &s(&run.join("config.yaml")), "--resume", &s(&kept)]);
    assert!(e2.contains("non-finite loss at step 8 of the run"), "{e2}");
    assert_eq!(records(&run.join("train.jsonl"), "error").len(), 2, "the resumed run logs into the same folder");
}

#[test]
fn unknown_config_key_is_an_error_naming_the_key_and_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(e2e_config()).unwrap().replace("    lr: 1.0e-3", "    lrr: 1.0e-3");
    let bad = tmp.path().join("bad.yaml");
    std::fs::write(&bad, text).unwrap();
    let e = failing(&["train", "--config", &s(&bad), "--out", &s(&tmp.path().join("run"))]);
    assert!(e.contains("bad.yaml"), "{e}");
    assert!(e.contains("train.optimizer") && e.contains("unknown field `lrr`"), "{e}");

    // in the family's own section too
    let text = std::fs::read_to_string(e2e_config()).unwrap().replace("    bev_h: 8", "    bev_hh: 8");
    std::fs::write(&bad, text).unwrap();
    let e = failing(&["predict", "--config", &s(&bad), "--checkpoint", "x", "--out", "y.json"]);
    assert!(e.contains("bad.yaml") && e.contains("model.bevformer") && e.contains("`bev_hh`"), "{e}");
}

#[test]
fn bad_set_path_is_an_error_naming_the_override() {
    let cfg = s(&e2e_config());
    let e = failing(&["train", "--config", &cfg, "--set", "train.optimizr.lr=1e-3"]);
    assert!(e.contains("--set train.optimizr.lr=1e-3") && e.contains("`optimizr`"), "{e}");
    let e = failing(&["train", "--config", &cfg, "--set", "train.epochs.x=3"]);
    assert!(e.contains("`train.epochs` is not a section"), "{e}");
    let e = failing(&["train", "--config", &cfg, "--set", "train.epochs"]);
    assert!(e.contains("KEY.PATH=VALUE"), "{e}");
    let e = failing(&["train", "--config", &cfg, "--set", "train.epochs=many"]);
    assert!(e.contains("--set train.epochs=many") && e.contains("train.epochs"), "{e}");
}

#[test]
fn unknown_family_is_an_error_listing_the_built_families() {
    let e = failing(&["train", "--config", &s(&e2e_config()), "--set", "model.family=fakefam", "--set", &format!("data.dataroot={}", s(shared_dataroot()))]);
    assert!(e.contains("model.family `fakefam`") && e.contains("bevformer (feature `bevformer`)"), "{e}");
}

#[test]
fn pretrained_backbone_weights_are_loaded_strictly_by_prefix() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let quick = ["--set", "train.max_steps=1", "--set", "train.final_eval=false", "--set", "train.validation.every_epoch=false", "--set", "train.save_initial_weights=true"];
    let (a, b, c) = (s(&tmp.path().join("a")), s(&tmp.path().join("b")), s(&tmp.path().join("c")));
    let mut args = vec!["train", "--quiet", "--config", &cfg, "--set", &data, "--out", &a];
    args.extend(quick);
    ok(&args);
    let source = tmp.path().join("a/initial_weights.safetensors");

    // the whole-model file, read under `img_backbone.`, initialises exactly the backbone (run b
    // has another seed: the seeded initialisation would otherwise equal run a's everywhere)
    let pre = format!("train.pretrained=[{{path: {}, file_prefix: img_backbone.}}]", s(&source));
    let mut args = vec!["train", "--quiet", "--config", &cfg, "--set", &data, "--set", &pre, "--set", "train.seed=1", "--out", &b];
    args.extend(quick);
    ok(&args);
    let load = |p: &Path| candle_core::safetensors::load(p, &candle_core::Device::Cpu).unwrap();
    let (wa, wb) = (load(&source), load(&tmp.path().join("b/initial_weights.safetensors")));
    let values = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_dtype(candle_core::DType::F64).unwrap().to_vec1::<f64>().unwrap();
    let mut backbone = 0;
    for (k, t) in &wa {
        if k.starts_with("img_backbone.") {
            assert_eq!(values(t), values(&wb[k]), "{k} was not loaded");
            backbone += 1;
        }
    }
    assert!(backbone > 50, "{backbone} backbone tensors");
    let neck = wa.keys().find(|k| k.starts_with("img_neck.") && k.ends_with("weight")).unwrap();
    assert_ne!(values(&wa[neck]), values(&wb[neck]), "{neck} is outside the prefix and keeps its own (seed 1) init");

    // without the file prefix, the other tensors (bevcon.*, img_neck.*, ...) are unused: refused, naming them
    let pre = format!("train.pretrained=[{{path: {}}}]", s(&source));
    let mut args = vec!["train", "--quiet", "--config", &cfg, "--set", &data, "--set", &pre, "--out", &c];
    args.extend(quick);
    let e = failing(&args);
    assert!(e.contains("train.pretrained") && e.contains("  unused: ") && e.contains("bevcon.ins.proj.fc1.bias, "), "{e}");
}

#[test]
fn video_inference_carries_the_bev_through_the_scene_and_equals_the_queue_for_two_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let run = s(&tmp.path().join("run"));
    let temporal = ["--set", "model.bevformer.queue_length=2", "--set", "data.test_batch_size=1"];
    let mut args = vec!["train", "--quiet", "--config", &cfg, "--set", &data, "--set", "train.max_steps=3", "--set", "train.final_eval=false"];
    args.extend(["--set", "train.validation.every_epoch=false", "--set", "bevcon.enabled=false", "--out", &run]);
    args.extend(temporal);
    ok(&args);
    let resolved = s(&tmp.path().join("run/config.yaml"));
    let (video, queue) = (tmp.path().join("video.json"), tmp.path().join("queue.json"));
    ok(&["predict", "--quiet", "--config", &resolved, "--checkpoint", &run, "--out", &s(&video)]);
    ok(&["predict", "--quiet", "--config", &resolved, "--set", "eval.temporal=queue", "--checkpoint", &run, "--out", &s(&queue)]);
    let (v, q) = (read_results(&video, 500).unwrap().results, read_results(&queue, 500).unwrap().results);
    let tokens: Vec<&str> = v.sample_tokens().collect();
    assert_eq!(tokens, q.sample_tokens().collect::<Vec<_>>());
    assert_eq!(tokens.len(), 6, "one validation scene of 6 samples");
    // frame 0 has no history in either mode; frame 1 gets frame 0's BEV (computed without
    // history) in both; from frame 2 on, video mode carries the whole chain
    assert_eq!(v.get(tokens[0]), q.get(tokens[0]));
    assert_eq!(v.get(tokens[1]), q.get(tokens[1]));
    assert!(tokens[2..].iter().any(|t| v.get(t) != q.get(t)), "video mode carried nothing beyond one frame");
}

#[test]
fn seeded_runs_log_bit_identical_losses_and_another_seed_differs() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    // 3 steps with dropout on (BEVCon on): initialisation and dropout masks both from the seed
    let run = |name: &str, seed: u64| {
        let out = tmp.path().join(name);
        let (seed, out_s) = (format!("train.seed={seed}"), s(&out));
        #[rustfmt::skip]
        let args: Vec<&str> = vec![
            "train", "--quiet", "--config", &cfg, "--set", &data, "--set", &seed,
            "--set", "train.max_steps=3", "--set", "train.final_eval=false",
            "--set", "train.validation.every_epoch=false", "--set", "train.validation.every_n_steps=0",
            "--set", "train.checkpoint.every_n_steps=0", "--set", "train.checkpoint.at_end=false",
            "--set", "train.save_initial_weights=true",
            "--set", "model.bevformer.encoder.dropout=0.1", "--set", "model.bevformer.decoder.dropout=0.1",
            "--out", &out_s,
        ];
        ok(&args);
        let t = candle_core::safetensors::load(out.join("initial_weights.safetensors"), &candle_core::Device::Cpu).unwrap();
        let weights: std::collections::BTreeMap<String, Vec<u32>> = t
            .into_iter()
            .map(|(k, v)| (k, v.flatten_all().unwrap().to_dtype(candle_core::DType::F32).unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()))
            .collect();
        (records(&out.join("train.jsonl"), "train"), weights)
    };
    let (a, wa) = run("a", 5);
    let (b, wb) = run("b", 5);
    let (c, wc) = run("c", 6);
    assert_eq!(a.len(), 3);
    assert!(!wa.is_empty() && wa == wb, "same seed: the initial weights differ");
    assert!(wa.keys().eq(wc.keys()) && wa != wc, "another seed: the same initial weights");
    for (x, y) in a.iter().zip(&b) {
        // serde_json writes the shortest round-tripping form: equal values are equal f64 bits
        assert_eq!(x["loss"], y["loss"], "step {}: losses differ between two runs of seed 5", x["step"]);
        assert_eq!(x["extra"], y["extra"], "step {}", x["step"]);
        assert_eq!(x["grad_norm"], y["grad_norm"], "step {}", x["step"]);
    }
    for (x, z) in a.iter().zip(&c) {
        assert_ne!(x["loss"]["total"], z["loss"]["total"], "step {}: seeds 5 and 6 give the same loss", x["step"]);
    }
}

#[test]
fn the_contrast_weight_schedule_follows_the_progress_of_the_whole_schedule() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let out = tmp.path().join("sched");
    let out_s = s(&out);
    // 2 epochs of 6 samples = 12 steps in the schedule; the run stops after 8. A step schedule
    // to 0 at half the schedule: steps 1-6 (progress 0/12 .. 5/12) weight 1, steps 7-8 weight 0.
    #[rustfmt::skip]
    let args: Vec<&str> = vec![
        "train", "--quiet", "--config", &cfg, "--set", &data, "--set", "train.epochs=2", "--set", "train.max_steps=8",
        "--set", "train.final_eval=false", "--set", "train.validation.every_epoch=false",
        "--set", "train.validation.every_n_steps=0", "--set", "train.checkpoint.every_n_steps=0",
        "--set", "train.checkpoint.at_end=false",
        "--set", "bevcon.weight_schedule={kind: step, until: 0.5, end_factor: 0.0}",
        "--out", &out_s,
    ];
    ok(&args);
    let train = records(&out.join("train.jsonl"), "train");
    assert_eq!(train.len(), 8);
    for r in &train {
        let step = r["step"].as_u64().unwrap();
        let want = if step <= 6 { 1.0 } else { 0.0 };
        assert_eq!(r["extra"]["bevcon.weight"].as_f64(), Some(want), "step {step}: {}", r["extra"]);
        let (ins, raw) = (r["loss"]["ins.l0"].as_f64().unwrap(), r["extra"]["ins.raw.l0"].as_f64().unwrap());
        assert!(raw.is_finite() && raw != 0.0, "step {step}: the contrast is still computed: {raw}");
        if step <= 6 {
            assert!(ins != 0.0, "step {step}: weighted in");
        } else {
            assert_eq!(ins, 0.0, "step {step}: weighted out");
        }
    }
    // A bad schedule is a config error naming the key.
    let e = failing(&["train", "--quiet", "--config", &cfg, "--set", &data, "--set", "bevcon.weight_schedule.until=0", "--out", &s(&tmp.path().join("bad"))]);
    assert!(e.contains("weight_schedule.until"), "{e}");
}

#[test]
fn a_changed_synth_spec_on_an_existing_dataset_is_an_error_not_the_old_data() {
    // the shared dataset has 2 scenes x 6 samples and no recorded spec: counts decide
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let tmp = tempfile::tempdir().unwrap();
    let e = failing(&["train", "--quiet", "--config", &cfg, "--set", &data, "--set", "data.synth.scenes=3", "--set", "train.max_steps=1", "--out", &s(&tmp.path().join("run0"))]);
    assert!(e.contains("data.synth asks for 3 scenes x 6 samples") && e.contains("holds 2 scenes and 12 samples"), "{e}");
    assert!(e.contains("remove the folder"), "{e}");

    // a dataset synthesised by a run records its spec: any other value (here the seed) fails
    let root = tmp.path().join("data");
    let own = format!("data.dataroot={}", s(&root));
    let run = tmp.path().join("run");
    ok(&["train", "--quiet", "--config", &cfg, "--set", &own, "--set", "train.max_steps=1", "--set", "train.final_eval=false", "--out", &s(&run)]);
    let stamp: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root.join(".bevcon-synth.json")).unwrap()).unwrap();
    assert_eq!(stamp["scenes"], 2);
    assert_eq!(stamp["seed"], 3);
    let e = failing(&["train", "--quiet", "--config", &cfg, "--set", &own, "--set", "data.synth.seed=4", "--set", "train.max_steps=1", "--out", &s(&tmp.path().join("run2"))]);
    assert!(e.contains("differs from the spec that synthesised") && e.contains("seed: 4") && e.contains("seed: 3"), "{e}");
}

/// Regression (noticed in an earlier stop): a run whose dataset or split was wrong left an output
/// folder with a `config.yaml` behind; now everything that can fail on the data runs first.
#[test]
fn a_bad_split_is_named_and_leaves_no_run_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let (cfg, out) = (s(&e2e_config()), tmp.path().join("run"));
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let e = failing(&["train", "--quiet", "--config", &cfg, "--set", &data, "--set", "data.train_split=nosuch", "--out", &s(&out)]);
    assert!(e.contains("data.train_split") && e.contains("nosuch"), "{e}");
    assert!(!out.exists(), "{} was created", out.display());
    let e = failing(&["train", "--quiet", "--config", &cfg, "--set", &data, "--set", "data.val_split=nosuch_val", "--out", &s(&out)]);
    assert!(e.contains("evaluation split") && e.contains("nosuch_val"), "{e}");
    assert!(!out.exists(), "{} was created", out.display());
}

/// Every tensor of a checkpoint file as f32 bits, by name.
fn tensor_bits(path: &Path) -> std::collections::BTreeMap<String, Vec<u32>> {
    candle_core::safetensors::load(path, &candle_core::Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(k, v)| (k, v.flatten_all().unwrap().to_dtype(candle_core::DType::F32).unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()))
        .collect()
}

#[test]
fn two_workers_train_the_detector_bit_for_bit_as_one_at_the_same_threads_and_batch_norm_keeps_the_first_micro_batchs_statistics() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    // BEVCon on (EMA twin), dropout on: 3 steps of 2 micro-batches, or 1 step of 1 or 2. Each
    // worker of 2 on 2 threads runs its ops at one thread: the serial runs get one thread too
    // (reductions split by thread count, so another count changes the last bits).
    let run = |name: &str, micro: usize, workers: usize, steps: u64, threads: &str| {
        let out = tmp.path().join(name);
        let (m, w, st, out_s) = (format!("train.micro_batches={micro}"), format!("train.workers={workers}"), format!("train.max_steps={steps}"), s(&out));
        #[rustfmt::skip]
        let args: Vec<&str> = vec![
            "train", "--quiet", "--config", &cfg, "--set", &data, "--set", &m, "--set", &w, "--set", &st,
            "--set", "train.final_eval=false", "--set", "train.validation.every_epoch=false",
            "--set", "train.checkpoint.every_n_steps=0", "--set", "train.checkpoint.at_end=true",
            "--set", "model.bevformer.encoder.dropout=0.1", "--set", "model.bevformer.decoder.dropout=0.1",
            "--out", &out_s,
        ];
        ok_with_env(&args, &[("RAYON_NUM_THREADS", threads)]);
        let ck = out.join(format!("checkpoints/step-{steps:010}"));
        (records(&out.join("train.jsonl"), "train"), tensor_bits(&ck.join("model.safetensors")), tensor_bits(&ck.join("extra.ema.safetensors")))
    };
    let (serial, model_s, ema_s) = run("serial", 2, 1, 3, "1");
    let (parallel, model_p, ema_p) = run("parallel", 2, 2, 3, "2");
    assert_eq!(serial.len(), 3);
    for (x, y) in serial.iter().zip(&parallel) {
        assert_eq!(x["samples"], 2, "two micro-batches of one sample");
        assert_eq!(x["loss"], y["loss"], "step {}: losses differ between one and two workers", x["step"]);
        assert_eq!(x["extra"], y["extra"], "step {}", x["step"]);
        assert_eq!(x["grad_norm"], y["grad_norm"], "step {}", x["step"]);
    }
    assert!(!model_s.is_empty() && model_s == model_p, "the trained weights (BatchNorm statistics included) differ");
    assert!(!ema_s.is_empty() && ema_s == ema_p, "the EMA twins differ");

    // After one step the running statistics are those of micro-batch 0 alone: the same sample
    // (batch 0 of epoch 0), the same dropout masks and weights as a step of one batch.
    let (_, one, _) = run("one", 1, 1, 1, "1");
    let (_, two, _) = run("two", 2, 2, 1, "2");
    let stats: Vec<&String> = one.keys().filter(|k| k.contains("running_")).collect();
    assert!(stats.len() > 10, "BatchNorm statistics in the checkpoint: {}", stats.len());
    for k in &stats {
        assert_eq!(one[*k], two[*k], "{k}: micro-batch 1 changed the running statistics");
    }
    assert_ne!(one, two, "the second micro-batch's gradient changed nothing");
}
