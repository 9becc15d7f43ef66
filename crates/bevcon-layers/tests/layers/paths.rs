//! Issue 6: ResNet / FPN run `bevcon_kernels`' fused CPU kernels by default; the composed-op
//! path (what CUDA and other devices run) must give the same values, gradients and running
//! statistics on the same network.

use std::collections::HashMap;

use bevcon_layers::fpn::{ExtraConvs, Fpn, FpnConfig};
use bevcon_layers::resnet::{BevResNet, BevResNetConfig, ResNet, ResNetConfig};
use bevcon_layers::weights::{expected_shapes, load_into_varmap};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::common::*;

/// A backbone + FPN in training mode, built in a fresh `VarMap` with deterministic weights.
struct Net {
    vm: VarMap,
    resnet: ResNet,
    fpn: Fpn,
}

fn shapes(rc: &ResNetConfig, fc: &FpnConfig) -> Vec<(String, Vec<usize>)> {
    let mut s: Vec<(String, Vec<usize>)> = expected_shapes(&Device::Cpu, |vb| ResNet::new(rc, vb)).unwrap().into_iter().map(|(k, d)| (format!("backbone.{k}"), d)).collect();
    s.extend(expected_shapes(&Device::Cpu, |vb| Fpn::new(fc, vb)).unwrap().into_iter().map(|(k, d)| (format!("neck.{k}"), d)));
    s
}

fn build(rc: &ResNetConfig, fc: &FpnConfig) -> Net {
    let vm = VarMap::new();
    let resnet = ResNet::new(rc, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("backbone")).unwrap();
    let fpn = Fpn::new(fc, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("neck")).unwrap();
    load_into_varmap(&vm, &det_weights(shapes(rc, fc)), "<det>", &[]).unwrap();
    Net { vm, resnet, fpn }
}

/// Deterministic weights for `shapes`; BN running variances kept positive, the first two BN
/// scales of each block shifted to around 1.
fn det_weights(shapes: Vec<(String, Vec<usize>)>) -> HashMap<String, Tensor> {
    shapes
        .into_iter()
        .map(|(k, d)| {
            let t = det_tensor(&k, &d);
            let t = if k.ends_with("running_var") { (t.abs().unwrap() + 0.5).unwrap() } else if k.ends_with("bn1.weight") || k.ends_with("bn2.weight") { (t + 1.0).unwrap() } else { t };
            (k, t)
        })
        .collect()
}

/// Forward (training mode: batch statistics, running update) + backward of a weighted sum of
/// every FPN level. Returns the levels, the input gradient, every variable's gradient and every
/// variable's value after the step (running statistics included).
fn step(net: &Net, x: &Tensor, train: bool) -> (Vec<Tensor>, Tensor, HashMap<String, Tensor>, HashMap<String, Tensor>) {
    let xv = candle_core::Var::from_tensor(x).unwrap();
    let feats = net.resnet.forward_t(xv.as_tensor(), train).unwrap();
    let levels = net.fpn.forward(&feats).unwrap();
    let mut loss = Tensor::new(0f32, &Device::Cpu).unwrap();
    for (i, l) in levels.iter().enumerate() {
        let g = prand(l.dims(), 500 + i as u64, -1.0, 1.0).to_dtype(DType::F32).unwrap();
        loss = (loss + l.mul(&g).unwrap().sum_all().unwrap()).unwrap();
    }
    let grads = loss.backward().unwrap();
    let gx = grads.get(xv.as_tensor()).unwrap().clone();
    let data = net.vm.data().lock().unwrap();
    let mut gv = HashMap::new();
    let mut vals = HashMap::new();
    for (k, v) in data.iter() {
        if let Some(g) = grads.get(v.as_tensor()) {
            gv.insert(k.clone(), g.clone());
        }
        vals.insert(k.clone(), v.as_tensor().clone());
    }
    (levels, gx, gv, vals)
}

fn assert_paths_agree(rc: &ResNetConfig, fc: &FpnConfig, x: &Tensor, train: bool) {
    let fused = build(rc, fc);
    let composed = build(rc, fc);
    let (lf, gxf, gvf, vf) = step(&fused, x, train);
    let (lc, gxc, gvc, vc) = bevcon_kernels::with_composed_ops(|| step(&composed, x, train));
    assert_eq!(lf.len(), lc.len());
    for (i, (a, b)) in lf.iter().zip(&lc).enumerate() {
        assert_close(a, b, 1e-4, 1e-4, &format!("FPN level {i}"));
    }
    assert_close(&gxf, &gxc, 1e-4, 1e-3, "input gradient");
    // Frozen parts have no gradient on either path; everything else has one on both.
    let mut kf: Vec<&String> = gvf.keys().collect();
    let mut kc: Vec<&String> = gvc.keys().collect();
    kf.sort();
    kc.sort();
    assert_eq!(kf, kc, "the same variables get gradients on both paths");
    assert!(kf.iter().any(|k| k.contains("conv1.weight")) && kf.iter().any(|k| k.starts_with("neck.")));
    for k in kf {
        let (a, b) = (&gvf[k], &gvc[k]);
        let scale = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() as f64;
        assert_close(a, b, 1e-4 * scale.max(1.0), 1e-3, &format!("gradient of {k}"));
    }
    for (k, v) in &vf {
        assert_close(v, &vc[k], 1e-5, 1e-4, &format!("value of {k} after the step"));
    }
    if train {
        let moved = vf.iter().filter(|(k, v)| k.ends_with("running_mean") && v.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0).count();
        assert!(moved > 0, "training mode updates running statistics");
    }
}

#[test]
fn resnet50_bottlenecks_and_fpn_agree_on_fused_kernels_and_composed_path() {
    // Bottlenecks (stride on the 3x3), odd input size (stride-2 parity), stem frozen so the
    // frozen BN path runs in training mode too, FPN with an extra stride-2 conv.
    let rc = ResNetConfig { depth: 50, base_channels: 4, out_indices: vec![1, 2, 3], frozen_stages: 0, ..ResNetConfig::default() };
    let fc = FpnConfig { in_channels: vec![32, 64, 128], out_channels: 16, num_outs: 4, start_level: 0, end_level: -1, add_extra_convs: ExtraConvs::OnOutput, relu_before_extra_convs: true, out_ids: None };
    let x = prand(&[2, 3, 67, 45], 11, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    assert_paths_agree(&rc, &fc, &x, true);
}

#[test]
fn resnet18_basic_blocks_agree_on_both_paths_in_eval_mode() {
    let rc = ResNetConfig { depth: 18, base_channels: 8, out_indices: vec![0, 1, 2, 3], ..ResNetConfig::default() };
    let fc = FpnConfig { in_channels: vec![8, 16, 32, 64], out_channels: 8, num_outs: 5, start_level: 0, end_level: -1, add_extra_convs: ExtraConvs::None, relu_before_extra_convs: false, out_ids: None };
    let x = prand(&[1, 3, 48, 80], 12, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    assert_paths_agree(&rc, &fc, &x, false);
}

#[test]
fn bev_encoder_resnet_agrees_on_both_paths() {
    let cfg = BevResNetConfig { in_channels: 8, num_layers: vec![2, 1], num_channels: Some(vec![16, 32]), strides: vec![2, 2], out_indices: vec![0, 1], norm: Default::default() };
    let run = |composed: bool| {
        let vm = VarMap::new();
        let m = BevResNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        load_into_varmap(&vm, &det_weights(expected_shapes(&Device::Cpu, |vb| BevResNet::new(&cfg, vb)).unwrap()), "<det>", &[]).unwrap();
        let x = candle_core::Var::from_tensor(&prand(&[2, 8, 25, 31], 13, -1.0, 1.0).to_dtype(DType::F32).unwrap()).unwrap();
        let f = || {
            let outs = m.forward_t(x.as_tensor(), true).unwrap();
            let loss = (outs[0].sqr().unwrap().sum_all().unwrap() + outs[1].sum_all().unwrap()).unwrap();
            let g = loss.backward().unwrap();
            (outs, g.get(x.as_tensor()).unwrap().clone())
        };
        if composed { bevcon_kernels::with_composed_ops(f) } else { f() }
    };
    let (of, gf) = run(false);
    let (oc, gc) = run(true);
    for (a, b) in of.iter().zip(&oc) {
        assert_close(a, b, 1e-4, 1e-4, "BEV encoder stage");
    }
    assert_close(&gf, &gc, 1e-3, 1e-3, "BEV encoder input gradient");
}
