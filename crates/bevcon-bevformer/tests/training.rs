//! Forward + backward of the full-size configs, gradient reach, and learning (overfitting a few
//! fixed samples).

mod common;

use bevcon_bevformer::{BevFormer, BevFormerConfig};
use bevcon_core::detector::Detector;
use candle_core::{Device, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use common::*;

/// Parameters that get no gradient by design: frozen stem + layer1 (frozen_stages 1), every
/// frozen BatchNorm (weight, bias) and every BN running statistic.
fn frozen(name: &str, cfg: &BevFormerConfig) -> bool {
    if !name.starts_with("img_backbone.") {
        return false;
    }
    if name.contains("running_") {
        return true;
    }
    let bn = name.contains(".bn") || name.starts_with("img_backbone.bn1") || name.contains("downsample.1");
    if bn && !cfg.img_backbone.norm.requires_grad {
        return true;
    }
    let fs = cfg.img_backbone.frozen_stages;
    if fs >= 0 && (name.starts_with("img_backbone.conv1") || name.starts_with("img_backbone.bn1")) {
        return true;
    }
    (1..=fs.max(0)).any(|s| name.starts_with(&format!("img_backbone.layer{s}.")))
}

fn grad_abs(g: &candle_core::backprop::GradStore, v: &Var) -> Option<f32> {
    g.get(v.as_tensor()).map(|t| t.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
}

/// One forward + backward; returns the loss and the gradient store.
fn step(m: &BevFormer, cfg: &BevFormerConfig, hw: (usize, usize), seed: u64) -> (f32, candle_core::backprop::GradStore) {
    let dev = Device::Cpu;
    let inp = frame_input(cfg, 1, hw, seed, &dev);
    let t = vec![random_targets(5, seed, &dev)];
    let l = m.losses(&inp, &t).unwrap();
    let total = l.total().unwrap();
    let v = total.to_scalar::<f32>().unwrap();
    (v, total.backward().unwrap())
}

fn check_groups(vm: &VarMap, g: &candle_core::backprop::GradStore, groups: &[&str]) {
    let data = vm.data().lock().unwrap();
    for grp in groups {
        let hit = data.iter().filter(|(k, _)| k.starts_with(grp)).any(|(_, v)| grad_abs(g, v).is_some_and(|x| x > 0.0));
        assert!(hit, "no gradient reaches {grp}");
    }
}

const GROUPS: &[&str] = &[
    "img_backbone.layer4.",
    "img_neck.",
    "pts_bbox_head.bev_embedding.",
    "pts_bbox_head.transformer.cams_embeds",
    "pts_bbox_head.transformer.level_embeds",
    "pts_bbox_head.transformer.encoder.layers.0.attentions.0.", // TSA
    "pts_bbox_head.transformer.encoder.layers.0.attentions.1.", // SCA
    "pts_bbox_head.transformer.encoder.layers.0.ffns.",
    "pts_bbox_head.query_embedding.",
    "pts_bbox_head.transformer.reference_points.",
    "pts_bbox_head.transformer.decoder.layers.0.attentions.0.",
    "pts_bbox_head.transformer.decoder.layers.5.attentions.1.",
    "pts_bbox_head.cls_branches.5.",
    "pts_bbox_head.reg_branches.0.",
];

#[test]
fn full_tiny_config_runs_forward_and_backward_on_a_small_image() {
    // the reference tiny config with only the image shrunk (6 cameras at 64x96 -> C5 2x3)
    let cfg = BevFormerConfig { input_hw: None, ..BevFormerConfig::tiny() };
    let vm = VarMap::new();
    let m = BevFormer::fresh(&cfg, &vm, &Device::Cpu).unwrap();
    let (loss, g) = step(&m, &cfg, (64, 96), 1);
    assert!(loss.is_finite() && loss > 0.0);
    check_groups(&vm, &g, GROUPS);
}

// Ignored: the full base config (200x200 BEV x 6 encoder layers, R101-DCN) needs about a
// TFLOP per forward + backward, minutes on the 2-core test machine. Run with `--ignored`.
#[test]
#[ignore]
fn full_base_config_runs_forward_and_backward_on_a_small_image() {
    let cfg = BevFormerConfig { input_hw: None, ..BevFormerConfig::base() };
    let vm = VarMap::new();
    let m = BevFormer::fresh(&cfg, &vm, &Device::Cpu).unwrap();
    let (loss, g) = step(&m, &cfg, (64, 96), 2);
    assert!(loss.is_finite() && loss > 0.0);
    check_groups(&vm, &g, GROUPS);
}

#[test]
fn gradient_reaches_every_trainable_parameter() {
    let cfg = small_cfg();
    let vm = VarMap::new();
    let m = BevFormer::fresh(&cfg, &vm, &Device::Cpu).unwrap();
    let mut opt = AdamW::new(vm.all_vars(), ParamsAdamW { lr: 1e-3, ..Default::default() }).unwrap();
    // At initialisation the offset / weight Linears of the attentions are zero, so the BEV
    // positional encoding (which only enters TSA through them) has a zero gradient, exactly as
    // in the reference: take one step first.
    let (_, g) = step(&m, &cfg, (64, 96), 3);
    opt.step(&g).unwrap();
    let (_, g) = step(&m, &cfg, (64, 96), 4);
    let data = vm.data().lock().unwrap();
    let mut missing = Vec::new();
    let mut checked = 0;
    for (name, v) in data.iter() {
        if frozen(name, &cfg) {
            assert!(grad_abs(&g, v).is_none_or(|x| x == 0.0), "frozen {name} got a gradient");
            continue;
        }
        checked += 1;
        if !grad_abs(&g, v).is_some_and(|x| x > 0.0) {
            missing.push(name.clone());
        }
    }
    assert!(checked > 100, "only {checked} trainable parameters");
    assert!(missing.is_empty(), "no gradient: {missing:?}");
}

#[test]
fn loss_falls_and_the_model_overfits_fixed_samples() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    // deterministic training signal for the overfit: no dropout
    cfg.encoder.dropout = 0.0;
    cfg.decoder.dropout = 0.0;
    let vm = VarMap::new();
    let m = BevFormer::fresh(&cfg, &vm, &dev).unwrap();
    let inp = frame_input(&cfg, 2, (64, 96), 5, &dev);
    let targets = vec![random_targets(3, 10, &dev), random_targets(2, 11, &dev)];
    let mut opt = AdamW::new(vm.all_vars(), ParamsAdamW { lr: 2e-3, weight_decay: 0.01, ..Default::default() }).unwrap();
    let mut hist = Vec::new();
    for _ in 0..60 {
        let l = m.losses(&inp, &targets).unwrap();
        let total = l.total().unwrap();
        hist.push(total.to_scalar::<f32>().unwrap());
        opt.backward_step(&total).unwrap();
    }
    eprintln!("loss history: {hist:?}");
    let first = hist[0];
    let last5: f32 = hist[hist.len() - 5..].iter().sum::<f32>() / 5.0;
    let mid5: f32 = hist[25..30].iter().sum::<f32>() / 5.0;
    assert!(hist.iter().all(|x| x.is_finite()), "{hist:?}");
    assert!(mid5 < first, "loss did not fall by step 30: {hist:?}");
    assert!(last5 < 0.5 * first, "final loss {last5} not below half the initial {first}: {hist:?}");
    assert!(last5 < mid5, "loss stopped falling: {hist:?}");
}
