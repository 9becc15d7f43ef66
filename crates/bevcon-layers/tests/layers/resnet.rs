//! ResNet (torchvision parity with deterministic weights), weight loading and key errors,
//! BatchNorm running statistics, frozen stages, FPN / BEVDet necks, DCNv2.

use std::collections::HashMap;

use bevcon_layers::dcn::{deform_conv2d, deform_conv2d_composed, DeformConvConfig, ModulatedDeformConv2d};
use bevcon_layers::fpn::{ExtraConvs, Fpn, FpnConfig, FpnLss, FpnLssConfig};
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::{BevResNet, BevResNetConfig, ResNet, ResNetConfig};
use bevcon_layers::weights::{build_checked, expected_shapes, load_checked, load_into_varmap, read_weights, strip_prefix};
use bevcon_layers::LayerError;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use crate::common::*;

fn det_weights(cfg: &ResNetConfig) -> HashMap<String, Tensor> {
    expected_shapes(&Device::Cpu, |vb| ResNet::new(cfg, vb)).unwrap().into_iter().map(|(k, s)| {
        let t = det_tensor(&k, &s);
        (k, t)
    }).collect()
}

fn build(cfg: &ResNetConfig, w: HashMap<String, Tensor>) -> ResNet {
    build_checked(w, "<det>", ResNet::IGNORED_KEYS, DType::F32, &Device::Cpu, |vb| ResNet::new(cfg, vb)).unwrap()
}

#[test]
fn resnet_keys_equal_torchvision_state_dict_names() {
    let names: Vec<String> = expected_shapes(&Device::Cpu, |vb| ResNet::new(&ResNetConfig::with_depth(50), vb)).unwrap().into_iter().map(|(k, _)| k).collect();
    for k in ["conv1.weight", "bn1.running_var", "layer1.0.conv1.weight", "layer1.0.downsample.0.weight", "layer1.0.downsample.1.bias", "layer3.5.bn3.weight", "layer4.2.conv3.weight"] {
        assert!(names.contains(&k.to_string()), "{k} missing");
    }
    // torchvision state_dict sizes without `fc.*` and `num_batches_tracked` (counted with
    // torchvision 0.29): (keys, parameters + buffers)
    for (depth, keys, numel) in [(18, 100, 11_186_112usize), (34, 180, 21_301_696), (50, 265, 23_561_152), (101, 520, 42_605_504)] {
        let s = expected_shapes(&Device::Cpu, |vb| ResNet::new(&ResNetConfig::with_depth(depth), vb)).unwrap();
        let n: usize = s.iter().map(|(_, d)| d.iter().product::<usize>()).sum();
        assert_eq!((s.len(), n), (keys, numel), "resnet{depth}");
    }
}

#[test]
fn resnet18_matches_torchvision_features_and_input_gradient() {
    let fx = Fx::load("resnet18.safetensors");
    let cfg = ResNetConfig::with_depth(18);
    let m = build(&cfg, det_weights(&cfg));
    let x = Var::from_tensor(&fx.t("r18_x")).unwrap();
    let c = m.forward_t(x.as_tensor(), false).unwrap();
    for i in 0..4 {
        assert_close(&c[i], &fx.t(&format!("r18_c{}", i + 2)), 1e-4, 1e-4, &format!("r18 C{}", i + 2));
    }
    let l = (c[0].mul(&fx.t("r18_g2")).unwrap().sum_all().unwrap() + c[3].mul(&fx.t("r18_g5")).unwrap().sum_all().unwrap()).unwrap();
    let g = l.backward().unwrap();
    assert_close(g.get(x.as_tensor()).unwrap(), &fx.t("r18_gx"), 1e-4, 1e-3, "r18 d input");
}

#[test]
fn resnet18_training_mode_uses_batch_stats_and_updates_running_stats_like_pytorch() {
    let fx = Fx::load("resnet18.safetensors");
    let cfg = ResNetConfig::with_depth(18);
    // Training path: weights in a VarMap (as a trainer holds them), loaded with the key check.
    let vm = VarMap::new();
    let m = ResNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let w = det_weights(&cfg);
    load_into_varmap(&vm, &w, "<det>", ResNet::IGNORED_KEYS).unwrap();
    let c = m.forward_t(&fx.t("r18_x"), true).unwrap();
    for i in 0..4 {
        assert_close(&c[i], &fx.t(&format!("r18t_c{}", i + 2)), 1e-4, 1e-4, &format!("r18 train C{}", i + 2));
    }
    let data = vm.data().lock().unwrap();
    for k in ["bn1", "layer1.0.bn1", "layer2.0.downsample.1", "layer4.1.bn2"] {
        for s in ["running_mean", "running_var"] {
            let key = format!("{k}.{s}");
            // the VarMap holds the updated buffer (checkpointable, EMA-copyable)
            assert_close(data[&key].as_tensor(), &fx.t(&format!("r18t_{key}")), 1e-5, 1e-4, &key);
        }
    }
}

#[test]
fn resnet50_matches_torchvision_features_at_every_stage() {
    let fx = Fx::load("resnet50.safetensors");
    let cfg = ResNetConfig::with_depth(50);
    let m = build(&cfg, det_weights(&cfg));
    let c = m.forward_t(&fx.t("r50_x"), false).unwrap();
    for i in 0..4 {
        assert_close(&c[i], &fx.t(&format!("r50_c{}", i + 2)), 1e-4, 1e-4, &format!("r50 C{}", i + 2));
    }
}

#[test]
fn resnet_out_indices_select_stages_and_frozen_stages_get_no_gradient() {
    let cfg = ResNetConfig { depth: 18, base_channels: 8, out_indices: vec![1, 3], frozen_stages: 1, ..Default::default() };
    let vm = VarMap::new();
    let m = ResNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let x = prand(&[1, 3, 37, 45], 71, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    let c = m.forward_t(&x, true).unwrap();
    assert_eq!(c.len(), 2);
    assert_eq!(c[0].dims(), &[1, 16, 5, 6]);
    assert_eq!(c[1].dims(), &[1, 64, 2, 2]);
    assert_eq!(cfg.out_channels().unwrap(), vec![16, 64]);
    let l = (c[0].sum_all().unwrap() + c[1].sum_all().unwrap()).unwrap();
    let g = l.backward().unwrap();
    let data = vm.data().lock().unwrap();
    for (k, v) in data.iter() {
        let frozen = k.starts_with("conv1") || k.starts_with("bn1") || k.starts_with("layer1.");
        let buffer = k.contains("running_");
        let has = g.get(v.as_tensor()).is_some();
        assert_eq!(has, !frozen && !buffer, "{k}: gradient present = {has}");
    }
    // frozen BN keeps its running statistics in training mode
    assert_eq!(scalar(&data["bn1.running_mean"].as_tensor().abs().unwrap()), 0.0);
    assert!(scalar(&data["layer2.0.bn1.running_mean"].as_tensor().abs().unwrap()) > 0.0);
}

#[test]
fn frozen_batchnorm_uses_running_stats_in_training_and_has_no_gradient() {
    let cfg = ResNetConfig { depth: 18, norm: BatchNormConfig::frozen(), ..Default::default() };
    let vm = VarMap::new();
    let m = ResNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    load_into_varmap(&vm, &det_weights(&cfg), "<det>", ResNet::IGNORED_KEYS).unwrap();
    let fx = Fx::load("resnet18.safetensors");
    let c = m.forward_t(&fx.t("r18_x"), true).unwrap();
    // equal to the eval-mode features
    assert_close(&c[3], &fx.t("r18_c5"), 1e-4, 1e-4, "frozen BN in train mode == eval");
    let g = c[3].sum_all().unwrap().backward().unwrap();
    let data = vm.data().lock().unwrap();
    assert!(g.get(data["layer4.1.bn2.weight"].as_tensor()).is_none(), "frozen BN weight got a gradient");
    assert!(g.get(data["bn1.bias"].as_tensor()).is_none(), "frozen BN bias got a gradient");
    assert!(g.get(data["layer4.1.conv2.weight"].as_tensor()).is_some(), "convs still train");
    // and the running statistics did not move
    assert_close(data["layer4.1.bn2.running_mean"].as_tensor(), &det_tensor("layer4.1.bn2.running_mean", &[512]), 0.0, 0.0, "running mean kept");
}

#[test]
fn missing_and_unexpected_keys_are_listed_in_one_typed_error() {
    let cfg = ResNetConfig { depth: 18, base_channels: 8, ..Default::default() };
    let mut w = det_weights(&cfg);
    w.remove("layer2.1.bn2.running_var");
    w.remove("conv1.weight");
    w.insert("layer9.0.conv1.weight".into(), Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap());
    w.insert("fc.weight".into(), Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap()); // ignored (torchvision head)
    w.insert("bn1.num_batches_tracked".into(), Tensor::zeros((), DType::I64, &Device::Cpu).unwrap()); // ignored
    w.insert("layer1.0.bn1.weight".into(), Tensor::zeros(5, DType::F32, &Device::Cpu).unwrap());
    let e = build_checked(w.clone(), "mem", ResNet::IGNORED_KEYS, DType::F32, &Device::Cpu, |vb| ResNet::new(&cfg, vb)).unwrap_err();
    match &e {
        LayerError::WeightKeys { missing, unexpected, mismatched, .. } => {
            assert_eq!(missing, &vec!["conv1.weight".to_string(), "layer2.1.bn2.running_var".to_string()]);
            assert_eq!(unexpected, &vec!["layer9.0.conv1.weight".to_string()]);
            assert_eq!(mismatched.len(), 1);
            assert!(mismatched[0].starts_with("layer1.0.bn1.weight"));
        }
        other => panic!("wrong error {other:?}"),
    }
    let msg = e.to_string();
    assert!(msg.contains("conv1.weight") && msg.contains("layer9.0.conv1.weight"), "{msg}");
    // the VarMap path reports the same and writes nothing
    let vm = VarMap::new();
    let _m = ResNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    assert!(matches!(load_into_varmap(&vm, &w, "mem", ResNet::IGNORED_KEYS), Err(LayerError::WeightKeys { .. })));
}

#[test]
fn fpn_loads_from_pth_state_dict_and_matches_mmdet_semantics() {
    let fx = Fx::load("necks.safetensors");
    let cfg = FpnConfig { in_channels: vec![8, 16, 32], out_channels: 8, num_outs: 5, start_level: 0, end_level: -1, add_extra_convs: ExtraConvs::OnInput, relu_before_extra_convs: true, out_ids: None };
    let fpn = load_checked(fixture_path("fpn_a.pth"), &[], DType::F32, &Device::Cpu, |vb| Fpn::new(&cfg, vb)).unwrap();
    let ins: Vec<Tensor> = (0..3).map(|i| fx.t(&format!("fpn_in{i}"))).collect();
    let vars: Vec<Var> = ins.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
    let vt: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let outs = fpn.forward(&vt).unwrap();
    assert_eq!(outs.len(), 5);
    let mut l = Tensor::zeros((), DType::F32, &Device::Cpu).unwrap();
    for (i, o) in outs.iter().enumerate() {
        assert_close(o, &fx.t(&format!("fpna_out{i}")), 1e-5, 1e-5, &format!("fpn a out {i}"));
        l = (l + o.mul(&fx.t(&format!("fpna_gout{i}"))).unwrap().sum_all().unwrap()).unwrap();
    }
    let g = l.backward().unwrap();
    for (i, v) in vars.iter().enumerate() {
        assert_close(g.get(v.as_tensor()).unwrap(), &fx.t(&format!("fpna_gin{i}")), 1e-5, 1e-4, &format!("fpn a d input {i}"));
    }
}

#[test]
fn fpn_extra_level_variants_and_bevdet_custom_fpn_match_reference() {
    let fx = Fx::load("necks.safetensors");
    let w = read_weights(fixture_path("necks_weights.safetensors"), &Device::Cpu).unwrap();
    let ins: Vec<Tensor> = (0..3).map(|i| fx.t(&format!("fpn_in{i}"))).collect();
    let base = FpnConfig { in_channels: vec![8, 16, 32], out_channels: 8, num_outs: 4, start_level: 0, end_level: -1, add_extra_convs: ExtraConvs::None, relu_before_extra_convs: false, out_ids: None };
    let cases = [
        ("b", FpnConfig { start_level: 1, add_extra_convs: ExtraConvs::OnOutput, ..base.clone() }),
        ("c", base.clone()),
        ("d", FpnConfig { add_extra_convs: ExtraConvs::OnLateral, relu_before_extra_convs: true, ..base.clone() }),
    ];
    for (k, cfg) in cases {
        let fpn = build_checked(strip_prefix(w.clone(), &format!("fpn{k}.")), k, &[], DType::F32, &Device::Cpu, |vb| Fpn::new(&cfg, vb)).unwrap();
        let outs = fpn.forward(&ins).unwrap();
        assert_eq!(outs.len(), 4);
        for (i, o) in outs.iter().enumerate() {
            assert_close(o, &fx.t(&format!("fpn{k}_out{i}")), 1e-5, 1e-5, &format!("fpn {k} out {i}"));
        }
    }
    let cfg = FpnConfig { in_channels: vec![16, 32], out_channels: 12, num_outs: 1, out_ids: Some(vec![0]), ..base };
    let fpn = build_checked(strip_prefix(w, "cfpn."), "cfpn", &[], DType::F32, &Device::Cpu, |vb| Fpn::new(&cfg, vb)).unwrap();
    let outs = fpn.forward(&[fx.t("cfpn_in0"), fx.t("cfpn_in1")]).unwrap();
    assert_eq!(outs.len(), 1);
    assert_close(&outs[0], &fx.t("cfpn_out0"), 1e-5, 1e-5, "BEVDet CustomFPN");
}

#[test]
fn bev_encoder_resnet_and_fpn_lss_match_bevdet_reference_with_gradient() {
    let fx = Fx::load("necks.safetensors");
    let w = read_weights(fixture_path("necks_weights.safetensors"), &Device::Cpu).unwrap();
    let ecfg = BevResNetConfig { in_channels: 4, num_layers: vec![2, 2, 2], num_channels: None, strides: vec![2, 2, 2], out_indices: vec![0, 1, 2], norm: BatchNormConfig::default() };
    let enc = build_checked(strip_prefix(w.clone(), "enc."), "enc", &[], DType::F32, &Device::Cpu, |vb| BevResNet::new(&ecfg, vb)).unwrap();
    let ncfg = FpnLssConfig { in_channels: 40, out_channels: 6, scale_factor: 4, input_feature_index: (0, 2), extra_upsample: 2, norm: BatchNormConfig::default() };
    let neck = build_checked(strip_prefix(w, "lss."), "lss", &[], DType::F32, &Device::Cpu, |vb| FpnLss::new(&ncfg, vb)).unwrap();
    let x = Var::from_tensor(&fx.t("bev_x")).unwrap();
    let f = enc.forward_t(x.as_tensor(), false).unwrap();
    for i in 0..3 {
        assert_close(&f[i], &fx.t(&format!("bev_f{i}")), 1e-5, 1e-5, &format!("bev stage {i}"));
    }
    let y = neck.forward_t(&f, false).unwrap();
    assert_close(&y, &fx.t("lss_y"), 1e-5, 1e-5, "FPN_LSS");
    let g = y.mul(&fx.t("lss_gout")).unwrap().sum_all().unwrap().backward().unwrap();
    assert_close(g.get(x.as_tensor()).unwrap(), &fx.t("lss_gx"), 1e-5, 1e-4, "FPN_LSS d input");
}

#[test]
fn dcn_v2_matches_torchvision_deform_conv2d_with_mmcv_offset_layout() {
    let fx = Fx::load("dcn.safetensors");
    for k in 0..2 {
        let cfgv: Vec<i64> = fx.t(&format!("dcn{k}_cfg")).to_vec1().unwrap();
        let (stride, dg) = (cfgv[0] as usize, cfgv[1] as usize);
        let cfg = DeformConvConfig { in_channels: 4, out_channels: 6, kernel: 3, stride, padding: 1, dilation: 1, deform_groups: dg, bias: false };
        let mut w = HashMap::new();
        for n in ["weight", "conv_offset.weight", "conv_offset.bias"] {
            w.insert(n.to_string(), fx.t(&format!("dcn{k}_{n}")));
        }
        let vm = VarMap::new();
        let m = ModulatedDeformConv2d::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        load_into_varmap(&vm, &w, "dcn", &[]).unwrap();
        let x = Var::from_tensor(&fx.t(&format!("dcn{k}_x"))).unwrap();
        let y = m.forward(x.as_tensor()).unwrap();
        assert_close(&y, &fx.t(&format!("dcn{k}_y")), 1e-5, 1e-5, &format!("dcn {k}"));
        let g = y.mul(&fx.t(&format!("dcn{k}_gout"))).unwrap().sum_all().unwrap().backward().unwrap();
        assert_close(g.get(x.as_tensor()).unwrap(), &fx.t(&format!("dcn{k}_gx")), 1e-4, 1e-4, "dcn d x");
        let data = vm.data().lock().unwrap();
        assert_close(g.get(data["weight"].as_tensor()).unwrap(), &fx.t(&format!("dcn{k}_gw")), 1e-4, 1e-4, "dcn d weight");
        assert_close(g.get(data["conv_offset.weight"].as_tensor()).unwrap(), &fx.t(&format!("dcn{k}_gow")), 1e-4, 1e-4, "dcn d offset weight");
    }
}

#[test]
fn dcn_v2_gradients_equal_finite_differences() {
    let x = prand(&[1, 2, 5, 4], 81, -1.0, 1.0);
    let off = prand(&[1, 18, 3, 2], 82, -1.5, 1.5);
    let mask = prand(&[1, 9, 3, 2], 83, 0.0, 1.0);
    let w = prand(&[3, 2, 3, 3], 84, -1.0, 1.0);
    let go = prand(&[1, 3, 3, 2], 85, -1.0, 1.0);
    let ins = [x, off, mask, w];
    fd_check(&ins, &[true, true, true, true], |t| deform_conv2d(&t[0], &t[1], &t[2], &t[3], None, 2, 1, 1).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 60);
    fd_check(&ins, &[true, true, true, true], |t| deform_conv2d_composed(&t[0], &t[1], &t[2], &t[3], None, 2, 1, 1).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 60);
}

#[test]
fn batchnorm_training_step_updates_running_stats_with_unbiased_variance_and_has_exact_gradients() {
    use bevcon_layers::norm::BatchNorm2d;
    let vm = VarMap::new();
    let bn = BatchNorm2d::new(2, BatchNormConfig::default(), VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu)).unwrap();
    let x = Tensor::from_vec(vec![1.0, 2.0, 3.0, 6.0, -1.0, 0.0, 1.0, 4.0], (2, 2, 2, 1), &Device::Cpu).unwrap();
    let _ = bn.forward_t(&x, true).unwrap();
    // channel 0: [1, 2, -1, 0] mean 0.5, unbiased var 5/3; channel 1: [3, 6, 1, 4] mean 3.5, var 13/3
    let rm: Vec<f64> = bn.running_mean().as_tensor().to_vec1().unwrap();
    let rv: Vec<f64> = bn.running_var().as_tensor().to_vec1().unwrap();
    assert!((rm[0] - 0.05).abs() < 1e-12 && (rm[1] - 0.35).abs() < 1e-12, "{rm:?}");
    assert!((rv[0] - (0.9 + 0.1 * 5.0 / 3.0)).abs() < 1e-12 && (rv[1] - (0.9 + 0.1 * 13.0 / 3.0)).abs() < 1e-12, "{rv:?}");
    let x = prand(&[3, 2, 2, 2], 86, -1.0, 1.0);
    let go = prand(&[3, 2, 2, 2], 87, -1.0, 1.0);
    fd_check(&[x.clone()], &[true], |t| bn.forward_t(&t[0], false).unwrap().sqr().unwrap().sum_all().unwrap(), 1e-6, 1e-6, 50);
    // training mode: the batch statistics are differentiated too
    fd_check(&[x], &[true], |t| bn.forward_t(&t[0], true).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-6, 50);
}

#[test]
fn fresh_dcn_has_zero_offsets_and_half_mask_so_equals_half_plain_conv() {
    let cfg = DeformConvConfig { in_channels: 3, out_channels: 4, kernel: 3, stride: 2, padding: 1, dilation: 1, deform_groups: 1, bias: false };
    let vm = VarMap::new();
    let m = ModulatedDeformConv2d::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let x = prand(&[1, 3, 7, 6], 87, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    let w = vm.data().lock().unwrap()["weight"].as_tensor().clone();
    let plain = bevcon_layers::ops::conv2d(&x, &w, None, 2, 1, 1, 1).unwrap();
    assert_close(&m.forward(&x).unwrap(), &(plain * 0.5).unwrap(), 1e-5, 1e-5, "fresh DCN = 0.5 conv (sigmoid(0) mask)");
}

#[test]
fn resnet_with_dcn_stages_has_mmcv_offset_keys_and_runs() {
    let cfg = ResNetConfig { depth: 50, base_channels: 8, stage_with_dcn: [false, false, true, true], out_indices: vec![3], ..Default::default() };
    let names: Vec<String> = expected_shapes(&Device::Cpu, |vb| ResNet::new(&cfg, vb)).unwrap().into_iter().map(|(k, _)| k).collect();
    assert!(names.contains(&"layer3.0.conv2.conv_offset.weight".to_string()));
    assert!(names.contains(&"layer4.2.conv2.conv_offset.bias".to_string()));
    assert!(!names.iter().any(|k| k.starts_with("layer2") && k.contains("conv_offset")));
    let vm = VarMap::new();
    let m = ResNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let out = m.forward_t(&prand(&[1, 3, 64, 64], 88, -1.0, 1.0).to_dtype(DType::F32).unwrap(), true).unwrap();
    assert_eq!(out[0].dims(), &[1, 256, 2, 2]);
    let basic = ResNetConfig { depth: 18, stage_with_dcn: [false, false, true, false], ..Default::default() };
    assert!(matches!(ResNet::new(&basic, VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu)), Err(LayerError::Config { .. })));
}

#[test]
fn batchnorm_running_stats_live_in_the_varmap_and_survive_save_and_load() {
    let cfg = ResNetConfig { depth: 18, base_channels: 8, ..Default::default() };
    let vm = VarMap::new();
    let m = ResNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let _ = m.forward_t(&prand(&[2, 3, 40, 40], 89, -1.0, 1.0).to_dtype(DType::F32).unwrap(), true).unwrap();
    let rm = m.batch_norms()[0].running_mean().as_tensor().clone();
    assert!(scalar(&rm.abs().unwrap()) > 0.0, "training step must move the running mean");
    let path = std::env::temp_dir().join(format!("bevcon_layers_bn_{}.safetensors", std::process::id()));
    vm.save(&path).unwrap();
    let mut vm2 = VarMap::new();
    let m2 = ResNet::new(&cfg, VarBuilder::from_varmap(&vm2, DType::F32, &Device::Cpu)).unwrap();
    vm2.load(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    assert_close(m2.batch_norms()[0].running_mean().as_tensor(), &rm, 0.0, 0.0, "loaded running mean");
    // an EMA twin copies buffers like parameters: ema = m * ema + (1 - m) * online
    let online = vm.data().lock().unwrap()["bn1.running_var"].as_tensor().clone();
    let ema = &vm2.data().lock().unwrap()["bn1.running_var"];
    ema.set(&((ema.as_tensor() * 0.999).unwrap() + (online.clone() * 0.001).unwrap()).unwrap()).unwrap();
    assert_close(m2.batch_norms()[0].running_var().as_tensor(), &online, 1e-6, 0.0, "EMA update reaches the module's buffer");
}

#[test]
fn torchvision_pth_with_fp16_weights_loads_into_a_c2_only_backbone() {
    let fx = Fx::load("resnet18_pth.safetensors");
    // out_indices [0]: only the stem and layer1 are built, so exactly those keys are required;
    // `fc.*` is ignored and `num_batches_tracked` never required.
    let cfg = ResNetConfig { depth: 18, out_indices: vec![0], ..Default::default() };
    let m = load_checked(fixture_path("resnet18_c2_fp16.pth"), ResNet::IGNORED_KEYS, DType::F32, &Device::Cpu, |vb| ResNet::new(&cfg, vb)).unwrap();
    let c = m.forward_t(&fx.t("x"), false).unwrap();
    assert_close(&c[0], &fx.t("c2"), 1e-4, 1e-4, "C2 from the .pth");
    // the same file is rejected by a deeper backbone, naming what is missing
    let deep = ResNetConfig { depth: 18, out_indices: vec![0, 1], ..Default::default() };
    match load_checked(fixture_path("resnet18_c2_fp16.pth"), ResNet::IGNORED_KEYS, DType::F32, &Device::Cpu, |vb| ResNet::new(&deep, vb)) {
        Err(LayerError::WeightKeys { missing, unexpected, .. }) => {
            assert!(missing.contains(&"layer2.0.downsample.0.weight".to_string()), "{missing:?}");
            assert!(unexpected.is_empty(), "{unexpected:?}");
        }
        other => panic!("expected a key error, got {:?}", other.map(|_| ())),
    }
    assert!(matches!(read_weights("weights.onnx", &Device::Cpu), Err(LayerError::WeightFile { .. })));
}

/// candle.md: scatter_add backward is wrong; our sampling gathers with index_select, whose
/// backward (index_add) accumulates every point that reads the same pixel.
#[test]
fn points_sharing_a_pixel_accumulate_their_gradients() {
    use bevcon_layers::sampling::{grid_sample, grid_sample_composed};
    let x = Var::from_tensor(&Tensor::ones((1, 1, 2, 2), DType::F32, &Device::Cpu).unwrap()).unwrap();
    // five points all exactly at pixel (0, 0) (align_corners=true: grid -1, -1)
    let grid = Tensor::full(-1f32, (1, 1, 5, 2), &Device::Cpu).unwrap();
    for composed in [true, false] {
        let y = if composed { grid_sample_composed(x.as_tensor(), &grid, true) } else { grid_sample(x.as_tensor(), &grid, true) }.unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let v: Vec<f32> = g.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(v, vec![5.0, 0.0, 0.0, 0.0], "composed={composed}");
    }
}

#[test]
fn dcn_fused_sampling_agrees_with_composed_sampling() {
    let x = prand(&[2, 4, 8, 9], 96, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    let off = prand(&[2, 36, 4, 5], 97, -2.5, 2.5).to_dtype(DType::F32).unwrap();
    let mask = prand(&[2, 18, 4, 5], 98, 0.0, 1.0).to_dtype(DType::F32).unwrap();
    let w = prand(&[3, 4, 3, 3], 99, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    let b = prand(&[3], 100, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    let go = prand(&[2, 3, 4, 5], 101, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    let ins = [x, off, mask, w, b];
    let (ya, ga) = grads_of(&ins, &go, |t| deform_conv2d(&t[0], &t[1], &t[2], &t[3], Some(&t[4]), 2, 1, 1).unwrap());
    let (yb, gb) = grads_of(&ins, &go, |t| deform_conv2d_composed(&t[0], &t[1], &t[2], &t[3], Some(&t[4]), 2, 1, 1).unwrap());
    assert_close(&ya, &yb, 1e-5, 1e-5, "dcn fused vs composed");
    for i in 0..5 {
        assert_close(ga[i].as_ref().unwrap(), gb[i].as_ref().unwrap(), 1e-4, 1e-5, &format!("dcn grad {i}"));
    }
}

/// Issue 25: an mmcv / mmdet3d checkpoint (`{"meta", "state_dict"}`, written by
/// scripts/mmdet_checkpoint_fixture.py with torch) is read as its state dict, and loading it
/// ignores BatchNorm's `num_batches_tracked` and the head's non-learned `code_weights` by rule,
/// while a missing key is still named.
#[test]
fn an_mmdet3d_checkpoint_loads_its_state_dict_ignoring_counters_and_code_weights_issue_25() {
    let path = format!("{}/tests/fixtures/mmdet_layout.pth", env!("CARGO_MANIFEST_DIR"));
    let w = read_weights(&path, &Device::Cpu).unwrap();
    let mut keys: Vec<&str> = w.keys().map(String::as_str).collect();
    keys.sort();
    assert_eq!(keys.len(), 7, "{keys:?}");
    assert!(keys.contains(&"img_backbone.bn1.num_batches_tracked") && keys.contains(&"pts_bbox_head.code_weights"));
    let conv: Vec<f32> = w["img_backbone.conv1.weight"].flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(conv, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5]);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    vb.get((2, 3, 1, 1), "img_backbone.conv1.weight").unwrap();
    for n in ["weight", "bias", "running_mean", "running_var"] {
        vb.get(2, &format!("img_backbone.bn1.{n}")).unwrap();
    }
    load_into_varmap(&vm, &w, &path, &[]).unwrap();
    let rv: Vec<f32> = vm.data().lock().unwrap()["img_backbone.bn1.running_var"].as_tensor().to_vec1().unwrap();
    assert_eq!(rv, vec![1.5, 2.5]);
    // a key the file lacks is named
    vb.get(2, "img_neck.missing.bias").unwrap();
    let e = load_into_varmap(&vm, &w, &path, &[]).unwrap_err().to_string();
    assert!(e.contains("img_neck.missing.bias"), "{e}");
}
