//! Issue 23: the BEVDet family through the binary, unchanged commands: `bevcon train` (BEVCon on)
//! on the small synthetic dataset with `configs/test/bevdet_e2e.yaml`, then `predict` and `eval
//! --checkpoint`; BEVDet4D (`num_adj: 1`) trains with its previous frames and lidar depth
//! supervision.
#![cfg(feature = "bevdet")]

mod common;

use bevcon_eval::results::read_results;
use common::*;
use serde_json::Value;
use std::path::PathBuf;

fn bevdet_config() -> PathBuf {
    repo_root().join("configs/test/bevdet_e2e.yaml")
}

#[test]
fn bevdet_with_bevcon_trains_predicts_and_evaluates_through_the_unchanged_commands() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let cfg = s(&bevdet_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let stdout = ok(&["train", "--quiet", "--config", &cfg, "--set", &data, "--out", &s(&run)]).stdout;
    let stdout = String::from_utf8_lossy(&stdout);
    assert!(stdout.contains("final evaluation on `synth_val` at step 30: NDS"), "{stdout}");
    let train = records(&run.join("train.jsonl"), "train");
    assert_eq!(train.len(), 30);
    for r in &train {
        let loss = r["loss"].as_object().unwrap();
        // the six task groups' terms, the instance contrast on the LSS map, the perspective contrast
        for key in ["total", "center.hm.t0", "center.bbox.t0", "center.hm.t5", "center.bbox.t5", "ins.l0", "pers.p0"] {
            assert!(loss.get(key).and_then(|v| v.as_f64()).is_some_and(f64::is_finite), "{key} in {r}");
        }
    }
    let mean = |r: &[Value]| r.iter().map(|x| x["loss"]["total"].as_f64().unwrap()).sum::<f64>() / r.len() as f64;
    let (first, last) = (mean(&train[..5]), mean(&train[25..]));
    assert!(last < first, "total loss did not fall: first 5 steps {first}, last 5 {last}");
    let ck = run.join("checkpoints/step-0000000030");
    for f in ["model.safetensors", "extra.ema.safetensors"] {
        assert!(ck.join(f).is_file(), "{f} missing");
    }
    let sub = read_results(&run.join("results_nusc.json"), 500).unwrap();
    assert_eq!(sub.results.samples.len(), 6);

    // predict from the run: the final evaluation's predictions
    let resolved = s(&run.join("config.yaml"));
    let res = tmp.path().join("pred.json");
    ok(&["predict", "--quiet", "--config", &resolved, "--checkpoint", &s(&run), "--out", &s(&res)]);
    assert_eq!(read_results(&res, 500).unwrap().results, sub.results);
    // eval --checkpoint reproduces the final evaluation
    let ev = tmp.path().join("eval");
    ok(&["eval", "--quiet", "--config", &resolved, "--checkpoint", &s(&ck), "--out", &s(&ev)]);
    let a: Value = serde_json::from_str(&std::fs::read_to_string(ev.join("metrics.json")).unwrap()).unwrap();
    let b: Value = serde_json::from_str(&std::fs::read_to_string(run.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(a["nds"], b["nds"]);
    assert_eq!(a["map"], b["map"]);
}

#[test]
fn bevdet4d_with_bevcon_and_depth_supervision_trains_with_the_previous_frame_and_predicts() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let cfg = s(&bevdet_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let sets = [
        "--set",
        &data,
        "--set",
        "model.bevdet.num_adj=1",
        "--set",
        "model.bevdet.img_bev_encoder_backbone.in_channels=16",
        "--set",
        "data.temporal_sampling=latest",
        "--set",
        "train.epochs=1",
        // depth supervision: the CLI asks the pipeline for lidar depth
        "--set",
        "model.bevdet.depth_supervision.enabled=true",
    ];
    let mut args = vec!["train", "--quiet", "--config", &cfg, "--out"];
    let out = s(&run);
    args.push(&out);
    args.extend(sets.iter().copied());
    let stdout = String::from_utf8_lossy(&ok(&args).stdout).to_string();
    assert!(stdout.contains("final evaluation on `synth_val` at step 6: NDS"), "{stdout}");
    let train = records(&run.join("train.jsonl"), "train");
    assert_eq!(train.len(), 6);
    assert!(train.iter().all(|r| ["total", "center.hm.t0", "depth", "ins.l0", "pers.p0"].iter().all(|k| r["loss"][k].as_f64().is_some_and(f64::is_finite))), "{train:?}");
    // the BEV encoder reads two frames' maps: 16 input channels
    let resolved = std::fs::read_to_string(run.join("config.yaml")).unwrap();
    assert!(resolved.contains("num_adj: 1"), "{resolved}");
    let res = tmp.path().join("pred.json");
    ok(&["predict", "--quiet", "--config", &s(&run.join("config.yaml")), "--checkpoint", &s(&run), "--out", &s(&res)]);
    assert_eq!(read_results(&res, 500).unwrap().results.samples.len(), 6);
}

/// Issue 25: the BEVDet reference configs are complete run configs: each trains one step on a
/// nuScenes-format dataset with only the dataset and the input size overridden (the full-size
/// model: R50, 512-channel neck, 59 bins x 64 channels, 128x128 BEV, six task groups).
#[test]
fn bevdet_reference_configs_train_one_step_on_a_nuscenes_format_dataset_issue_25() {
    for cfg in ["configs/bevdet_r50.yaml", "configs/bevdet4d_r50.yaml"] {
        let tmp = tempfile::tempdir().unwrap();
        let run = tmp.path().join("run");
        let cfg = s(&repo_root().join(cfg));
        let data = format!("data.dataroot={}", s(shared_dataroot()));
        let sets = [
            data.as_str(),
            "data.version=v1.0-synth",
            "data.train_split=synth_train",
            "data.val_split=synth_val",
            "data.loader.batch_size=1",
            "data.loader.threads=2",
            "data.pipeline.image.final_size=[192, 64]",
            "model.bevdet.input_hw=[64, 192]",
            "train.max_steps=1",
            "train.final_eval=false",
            "train.validation.every_epoch=false",
        ];
        let mut args = vec!["train", "--quiet", "--config", &cfg];
        let out = s(&run);
        args.extend(["--out", &out]);
        for x in &sets {
            args.extend(["--set", x]);
        }
        ok(&args);
        let train = records(&run.join("train.jsonl"), "train");
        assert_eq!(train.len(), 1, "{cfg}");
        let r = &train[0];
        assert!(r["loss"]["center.hm.t5"].as_f64().is_some_and(f64::is_finite), "{cfg}: {r}");
        // BEVCon is on, as the reference configs say
        assert!(r["loss"]["ins.l0"].as_f64().is_some() && r["loss"]["pers.p0"].as_f64().is_some(), "{cfg}: {r}");
        // one parameter group (and its no-decay twin is empty): mmcv's AdamW without paramwise_cfg
        assert_eq!(r["lr"].as_object().unwrap().len(), 1, "{cfg}: {}", r["lr"]);
    }
}
