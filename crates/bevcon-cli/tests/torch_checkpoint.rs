//! Issue 25: `bevcon eval --checkpoint X.pth` (and `predict`) load a PyTorch checkpoint in
//! mmdet3d's layout (`{"meta", "state_dict"}`) with the public BEVFormer's names, by the rules
//! of `train.pretrained`, and report which keys were ignored, unused and missing. The fixture
//! `tests/fixtures/bevformer_e2e_mmdet.pth` (scripts/bevformer_mmdet_fixture.py, torch) is
//! the reference's state dict at the width of configs/test/bevformer_e2e.yaml with the CAN bus.

mod common;

use common::*;

fn fixture() -> String {
    format!("{}/tests/fixtures/bevformer_e2e_mmdet.pth", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn an_mmdet3d_checkpoint_loads_through_eval_with_nothing_missing_but_what_the_report_names() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = s(&e2e_config());
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let out = s(&tmp.path().join("eval"));
    let pth = fixture();
    let can = "model.bevformer.use_can_bus=true";
    let o = ok(&["eval", "--quiet", "--config", &cfg, "--set", &data, "--set", can, "--set", "eval.plots=false", "--checkpoint", &pth, "--out", &out]);
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    // ResNet-50's 53 BatchNorm counters and the head's code_weights, ignored by rule; nothing
    // else unused or missing
    assert!(text.contains("PyTorch checkpoint"), "{text}");
    assert!(text.contains("ignored by rule: 54 (1 x code_weights, 53 x num_batches_tracked)"), "{text}");
    assert!(text.contains("  unused: none") && text.contains("  missing: none") && text.contains("  wrong shape: none"), "{text}");
    assert!(text.contains("  loaded: 411 model variables"), "{text}");
    assert!(tmp.path().join("eval/metrics.json").is_file());

    // predict takes it too
    let res = s(&tmp.path().join("pred.json"));
    let o = ok(&["predict", "--quiet", "--config", &cfg, "--set", &data, "--set", can, "--checkpoint", &pth, "--out", &res]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("  missing: none"));

    // without use_can_bus the model lacks the MLP: its six keys are named as unused, an error
    let e = failing(&["eval", "--quiet", "--config", &cfg, "--set", &data, "--checkpoint", &pth, "--out", &s(&tmp.path().join("e2"))]);
    assert!(e.contains("unused: 6 (pts_bbox_head.transformer.can_bus_mlp.0.bias"), "{e}");

    // a state dict that lacks a learned key: named as missing, an error
    let fewer = tmp.path().join("fewer.pth");
    let py = "/work/venvs/torch/bin/python";
    if std::path::Path::new(py).is_file() {
        let code = format!(
            "import torch; c = torch.load('{pth}', weights_only=False); del c['state_dict']['pts_bbox_head.bev_embedding.weight']; torch.save(c, '{}')",
            s(&fewer)
        );
        let st = std::process::Command::new(py).args(["-c", &code]).status().unwrap();
        assert!(st.success());
        let e = failing(&["eval", "--quiet", "--config", &cfg, "--set", &data, "--set", can, "--checkpoint", &s(&fewer), "--out", &s(&tmp.path().join("e3"))]);
        assert!(e.contains("  missing: 1 (pts_bbox_head.bev_embedding.weight)"), "{e}");
    }
}
