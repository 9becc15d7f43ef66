//! Issue 25: the BEVFormer reference configs are complete run configs: each trains one step on a
//! nuScenes-format dataset with only the dataset, the splits and the input size overridden (the
//! full-width models; BEVDet's are in bevdet_e2e.rs), so none can rot.
#![cfg(feature = "bevformer")]

mod common;

use common::*;

fn one_step(cfg: &str, input: &[&str]) -> serde_json::Value {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let cfg = s(&repo_root().join(cfg));
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let mut sets = vec![
        data.as_str(),
        "data.version=v1.0-synth",
        "data.train_split=synth_train",
        "data.val_split=synth_val",
        "data.loader.threads=2",
        "train.max_steps=1",
        "train.final_eval=false",
        "train.validation.every_epoch=false",
    ];
    sets.extend_from_slice(input);
    let out = s(&run);
    let mut args = vec!["train", "--quiet", "--config", cfg.as_str(), "--out", out.as_str()];
    for x in &sets {
        args.extend(["--set", x]);
    }
    ok(&args);
    let train = records(&run.join("train.jsonl"), "train");
    assert_eq!(train.len(), 1, "{cfg}");
    train[0].clone()
}

#[test]
fn bevformer_reference_configs_train_one_step_on_a_nuscenes_format_dataset_issue_25() {
    // tiny: 800x450 -> a 192x64 input (C5 of 6x2 cells), the queue of 3 frames as the reference
    let r = one_step("configs/bevformer_tiny.yaml", &["data.pipeline.image.final_size=[192, 64]", "model.bevformer.input_hw=[64, 192]"]);
    let loss = r["loss"].as_object().unwrap();
    assert!(loss["total"].as_f64().is_some_and(f64::is_finite), "{r}");
    // the reference's six decoder layers, BEVCon on (as the paper trains it)
    assert!(loss.contains_key("d5.cls") && loss.contains_key("ins.l2") && loss.contains_key("pers.p0"), "{r}");
    // the backbone at 0.1 of the rate, weight decay on every parameter (mmcv's paramwise_cfg)
    let lr = r["lr"].as_object().unwrap();
    assert_eq!(lr.keys().collect::<Vec<_>>(), ["backbone", "default"], "{lr:?}");
    assert!((lr["backbone"].as_f64().unwrap() / lr["default"].as_f64().unwrap() - 0.1).abs() < 1e-9);
    // base: R101-DCN, three FPN levels, six encoder layers, a queue of 4 frames, BEVCon; its
    // 200x200 BEV is cut to 50x50 here: one training step at 200x200 needs more than this
    // machine's 23 GB even on 64x192 images and without BEVCon (killed at 21.4 GB resident;
    // the reference trains it on 32 GB GPUs at one sample each)
    let r = one_step(
        "configs/bevformer_base.yaml",
        &["data.pipeline.image.final_size=[192, 64]", "model.bevformer.input_hw=[64, 192]", "model.bevformer.bev_h=50", "model.bevformer.bev_w=50"],
    );
    let loss = r["loss"].as_object().unwrap();
    assert!(loss["total"].as_f64().is_some_and(f64::is_finite) && loss.contains_key("ins.l5"), "{r}");
}
