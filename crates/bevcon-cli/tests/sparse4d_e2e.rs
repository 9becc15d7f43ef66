//! Issue 24: the Sparse4D family through the binary, unchanged commands: `bevcon data anchors`
//! then `bevcon train` (BEVCon on: probe queries for the instance contrast) on the small
//! synthetic dataset with `configs/test/sparse4d_e2e.yaml`, `predict` and `eval --checkpoint`;
//! the reference config `configs/sparse4d_r101.yaml` trains one step (issue 25).
#![cfg(feature = "sparse4d")]

mod common;

use bevcon_eval::results::read_results;
use common::*;
use serde_json::Value;

#[test]
fn sparse4d_with_bevcon_trains_from_kmeans_anchors_predicts_and_evaluates() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let cfg = s(&repo_root().join("configs/test/sparse4d_e2e.yaml"));
    let root = s(shared_dataroot());
    let anchors = tmp.path().join("anchors.npy");
    ok(&["data", "anchors", "--quiet", "--dataroot", &root, "--version", "v1.0-synth", "--split", "synth_train", "--num", "60", "--out", &s(&anchors)]);
    let data = format!("data.dataroot={root}");
    let anc = format!("model.sparse4d.anchors={}", s(&anchors));
    let stdout = ok(&["train", "--quiet", "--config", &cfg, "--set", &data, "--set", &anc, "--out", &s(&run)]).stdout;
    let stdout = String::from_utf8_lossy(&stdout);
    assert!(stdout.contains("final evaluation on `synth_val` at step 30: NDS"), "{stdout}");
    let train = records(&run.join("train.jsonl"), "train");
    assert_eq!(train.len(), 30);
    for r in &train {
        let loss = r["loss"].as_object().unwrap();
        // both decoder layers' matched losses, the depth loss, the instance contrast of the
        // probes on both layers, the perspective contrast on the four levels
        for key in ["total", "d0.cls", "d0.bbox", "d1.cls", "d1.bbox", "depth", "ins.l0", "ins.l1", "pers.p0", "pers.p3"] {
            assert!(loss.get(key).and_then(|v| v.as_f64()).is_some_and(f64::is_finite), "{key} in {r}");
        }
    }
    // the classification loss falls; the regression loss is off until a matched query's score
    // passes `cls_threshold_to_reg` (0.05, the prior is 0.01), so the total first rises
    let mean = |r: &[Value], k: &str| r.iter().map(|x| x["loss"][k].as_f64().unwrap()).sum::<f64>() / r.len() as f64;
    let (first, last) = (mean(&train[..5], "d1.cls"), mean(&train[25..], "d1.cls"));
    assert!(last < 0.8 * first, "the classification loss did not fall: first 5 steps {first}, last 5 {last}");
    assert!(mean(&train[..1], "d0.bbox") == 0.0 && mean(&train[25..], "d0.bbox") > 0.0, "the regression starts once scores pass the threshold");
    let ck = run.join("checkpoints/step-0000000030");
    assert!(ck.join("extra.ema.safetensors").is_file());
    // the learned anchors are in the checkpoint and moved from the k-means initialisation
    let model = std::fs::read(ck.join("model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&model).unwrap();
    let a = st.tensor("head.instance_bank.anchor").unwrap();
    assert_eq!(a.shape(), &[60, 11]);
    let init = bevcon_data::anchors::read_anchors(&anchors).unwrap();
    let trained: Vec<f32> = a.data().chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    let moved = init.iter().flatten().zip(&trained).any(|(x, y)| (x - y).abs() > 1e-6);
    assert!(moved, "the anchors are learnable");
    let sub = read_results(&run.join("results_nusc.json"), 500).unwrap();
    assert_eq!(sub.results.samples.len(), 6);
    let resolved = s(&run.join("config.yaml"));
    let res = tmp.path().join("pred.json");
    ok(&["predict", "--quiet", "--config", &resolved, "--checkpoint", &s(&run), "--out", &s(&res)]);
    assert_eq!(read_results(&res, 500).unwrap().results, sub.results);
    let ev = tmp.path().join("eval");
    ok(&["eval", "--quiet", "--config", &resolved, "--checkpoint", &s(&ck), "--out", &s(&ev)]);
    let a: Value = serde_json::from_str(&std::fs::read_to_string(ev.join("metrics.json")).unwrap()).unwrap();
    let b: Value = serde_json::from_str(&std::fs::read_to_string(run.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(a["nds"], b["nds"]);
    assert_eq!(a["map"], b["map"]);
}

#[test]
fn a_missing_anchors_file_names_the_key_and_the_command_that_writes_it() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = s(&repo_root().join("configs/test/sparse4d_e2e.yaml"));
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let err = failing(&["train", "--quiet", "--config", &cfg, "--set", &data, "--set", "model.sparse4d.anchors=no/such.npy", "--out", &s(&tmp.path().join("r"))]);
    assert!(err.contains("model.sparse4d.anchors") && err.contains("bevcon data anchors"), "{err}");
    assert!(!tmp.path().join("r").join("train.jsonl").exists());
}

/// Issue 25: the Sparse4D reference config is a complete run config: it trains one step on a
/// nuScenes-format dataset with only the dataset and the input size overridden (the full-size
/// model: R101-DCN, 4 FPN levels, 900 anchors x 13 keypoints, 6 decoder layers, BEVCon).
#[test]
fn sparse4d_reference_config_trains_one_step_on_a_nuscenes_format_dataset_issue_25() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let cfg = s(&repo_root().join("configs/sparse4d_r101.yaml"));
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let sets = [
        data.as_str(),
        "data.version=v1.0-synth",
        "data.train_split=synth_train",
        "data.val_split=synth_val",
        "data.loader.threads=2",
        "data.pipeline.image.final_size=[128, 64]",
        "model.sparse4d.input_hw=[64, 128]",
        "train.max_steps=1",
        "train.final_eval=false",
    ];
    let mut args = vec!["train", "--quiet", "--config", &cfg];
    let out = s(&run);
    args.extend(["--out", &out]);
    for x in &sets {
        args.extend(["--set", x]);
    }
    ok(&args);
    let train = records(&run.join("train.jsonl"), "train");
    assert_eq!(train.len(), 1);
    let r = &train[0];
    let loss = r["loss"].as_object().unwrap();
    assert!(["d5.cls", "d5.bbox", "depth", "ins.l5", "pers.p3"].iter().all(|k| loss.get(*k).and_then(|v| v.as_f64()).is_some_and(f64::is_finite)), "{r}");
    let lr = r["lr"].as_object().unwrap();
    assert!((lr["backbone"].as_f64().unwrap() / lr["default"].as_f64().unwrap() - 0.1).abs() < 1e-9, "{lr:?}");
}

/// The multi-frame version (`num_frames: 2`, the reference's H = 2 with the linear fusion):
/// the CLI attaches the previous key frame with its timestamp, training reads it (BEVCon on),
/// and prediction gives each sample its previous frame.
#[test]
fn multi_frame_sparse4d_trains_with_the_previous_frame_and_predicts() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let cfg = s(&repo_root().join("configs/test/sparse4d_e2e.yaml"));
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let sets = ["--set", &data, "--set", "model.sparse4d.num_frames=2", "--set", "data.temporal_sampling=latest", "--set", "train.epochs=1"];
    let out = s(&run);
    let mut args = vec!["train", "--quiet", "--config", &cfg, "--out", &out];
    args.extend(sets.iter().copied());
    let stdout = String::from_utf8_lossy(&ok(&args).stdout).to_string();
    assert!(stdout.contains("final evaluation on `synth_val` at step 6: NDS"), "{stdout}");
    let train = records(&run.join("train.jsonl"), "train");
    assert!(train.iter().all(|r| ["total", "d1.cls", "depth", "ins.l1", "pers.p0"].iter().all(|k| r["loss"][k].as_f64().is_some_and(f64::is_finite))), "{train:?}");
    let resolved = std::fs::read_to_string(run.join("config.yaml")).unwrap();
    assert!(resolved.contains("num_frames: 2"), "{resolved}");
    let model = std::fs::read(run.join("checkpoints/step-0000000006/model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&model).unwrap();
    assert!(st.tensor("head.layers.2.temp_module.fusion_layer.weight").is_ok());
    let res = tmp.path().join("pred.json");
    ok(&["predict", "--quiet", "--config", &s(&run.join("config.yaml")), "--checkpoint", &s(&run), "--out", &s(&res)]);
    assert_eq!(read_results(&res, 500).unwrap().results.samples.len(), 6);
}
