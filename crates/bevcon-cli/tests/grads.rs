//! `bevcon grads` end to end on the tiny e2e config (BEVCon on, DETR head): which parameter
//! groups each loss branch reaches, and that weights load exactly.

mod common;

use common::*;
use serde_json::Value;
use std::path::Path;

fn grads(out: &Path, extra: &[&str]) -> Value {
    let (cfg, o) = (s(&e2e_config()), s(out));
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    let mut args = vec!["grads", "--quiet", "--config", &cfg, "--set", &data, "--samples", "2", "--out", &o];
    args.extend(extra);
    let stdout = String::from_utf8_lossy(&ok(&args).stdout).to_string();
    assert!(stdout.contains("| group | params |"), "{stdout}");
    serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap()
}

/// (det, ins, pers) norms of the first group whose name starts with `prefix`.
fn norms(report: &Value, prefix: &str) -> (f64, f64, f64) {
    let rows = report["report"]["rows"].as_array().unwrap();
    let r = rows.iter().find(|r| r["group"].as_str().unwrap().starts_with(prefix)).unwrap_or_else(|| panic!("no group {prefix} in {rows:?}"));
    let n = r["norm"].as_array().unwrap();
    (n[0].as_f64().unwrap(), n[1].as_f64().unwrap(), n[2].as_f64().unwrap())
}

#[test]
fn each_branch_reaches_exactly_the_parameters_it_should() {
    let tmp = tempfile::tempdir().unwrap();
    let r = grads(&tmp.path().join("g.json"), &[]);
    assert_eq!(r["report"]["branches"], serde_json::json!(["det", "ins", "pers"]));
    assert_eq!(r["samples"], 2);
    // the backbone and neck: all three branches (online view of both contrasts)
    for g in ["img_backbone.layer1", "img_neck.fpn_convs"] {
        let (d, i, p) = norms(&r, g);
        assert!(d > 0.0 && i > 0.0 && p > 0.0, "{g}: {d} {i} {p}");
    }
    // the view transform: detection and instance contrast, never the perspective contrast
    let (d, i, p) = norms(&r, "pts_bbox_head.transformer.encoder.layers.0");
    assert!(d > 0.0 && i > 0.0 && p == 0.0, "encoder: {d} {i} {p}");
    // the DETR decoder and branches: detection only
    for g in ["pts_bbox_head.transformer.decoder.layers.0", "pts_bbox_head.cls_branches"] {
        let (d, i, p) = norms(&r, g);
        assert!(d > 0.0 && i == 0.0 && p == 0.0, "{g}: {d} {i} {p}");
    }
    // each projection head: its own branch only
    let (d, i, p) = norms(&r, "bevcon.ins");
    assert!(d == 0.0 && i > 0.0 && p == 0.0, "bevcon.ins: {d} {i} {p}");
    let (d, i, p) = norms(&r, "bevcon.pers");
    assert!(d == 0.0 && i == 0.0 && p > 0.0, "bevcon.pers: {d} {i} {p}");
    // cosines are cosines; the `all` row sums every group
    let rows = r["report"]["rows"].as_array().unwrap();
    for row in rows {
        for c in row["cos"].as_array().unwrap().iter().chain(row["mean_grad_cos"].as_array().unwrap()) {
            if let Some(c) = c.as_f64() {
                assert!((-1.0..=1.0).contains(&c), "{row}");
            }
        }
    }
    let all = rows.last().unwrap();
    assert_eq!(all["group"], "all");
    let params: u64 = rows[..rows.len() - 1].iter().map(|r| r["params"].as_u64().unwrap()).sum();
    assert_eq!(all["params"].as_u64().unwrap(), params);
    for b in ["det", "ins", "pers"] {
        assert!(r["mean_loss"][b].as_f64().unwrap().is_finite(), "{b}");
        // every batch of the tiny data has instances: each mean is over all of them
        assert_eq!(r["loss_batches"][b], r["samples"], "{b}");
    }

    // one branch per term: the instance contrast's layers and the perspective levels apart
    let t = grads(&tmp.path().join("t.json"), &["--per-term", "--depth", "1"]);
    let names: Vec<&str> = t["report"]["branches"].as_array().unwrap().iter().map(|b| b.as_str().unwrap()).collect();
    assert!(names.contains(&"ins.l0") && names.contains(&"ins.l1") && names.iter().any(|n| n.starts_with("pers.p")), "{names:?}");
    let groups: Vec<&str> = t["report"]["rows"].as_array().unwrap().iter().map(|r| r["group"].as_str().unwrap()).collect();
    assert!(groups.contains(&"img_backbone") && groups.contains(&"bevcon"), "{groups:?}");
}

#[test]
fn weights_load_exactly_from_a_model_file_and_from_a_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let (cfg, run) = (s(&e2e_config()), s(&tmp.path().join("run")));
    let data = format!("data.dataroot={}", s(shared_dataroot()));
    ok(&[
        "train",
        "--quiet",
        "--config",
        &cfg,
        "--set",
        &data,
        "--out",
        &run,
        "--set",
        "train.max_steps=1",
        "--set",
        "train.final_eval=false",
        "--set",
        "train.validation.every_epoch=false",
        "--set",
        "train.validation.every_n_steps=0",
        "--set",
        "train.save_initial_weights=true",
    ]);
    let fresh = grads(&tmp.path().join("fresh.json"), &[]);
    let init_file = s(&tmp.path().join("run/initial_weights.safetensors"));
    let from_file = grads(&tmp.path().join("file.json"), &["--checkpoint", &init_file]);
    // the initial weights are the seeded initialisation, and the twin copied from them is the
    // initial twin: the same gradients to the last bit
    assert_eq!(fresh["report"], from_file["report"]);
    assert_eq!(fresh["mean_loss"], from_file["mean_loss"]);
    let trained = grads(&tmp.path().join("ckpt.json"), &["--checkpoint", &run]);
    assert_eq!(trained["step"], 1);
    assert_ne!(trained["report"], fresh["report"]);
    // errors name the flag
    let e = failing(&["grads", "--config", &cfg, "--set", &data, "--samples", "0"]);
    assert!(e.contains("--samples"), "{e}");
    let e = failing(&["grads", "--config", &cfg, "--set", &data, "--checkpoint", &s(&tmp.path().join("nothing"))]);
    assert!(e.contains("nothing"), "{e}");
}
