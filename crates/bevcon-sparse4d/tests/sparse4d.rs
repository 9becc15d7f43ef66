//! The Sparse4D family: parameter names of the r101 config, keypoints and the depth
//! confidence by hand, probes that leave the learned queries bit-identical, gradients to every
//! trainable variable, the full-size structure forward + backward at test size, config errors;
//! the optional denoising queries and image-guided queries (not Sparse4D v1).

use std::collections::BTreeMap;

use bevcon_core::detector::{Detector, DetectorInput, FrameInput};
use bevcon_core::rig::RigTensors;
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::SceneRepr;
use bevcon_layers::dropout::seeded_dropout;
use bevcon_layers::fpn::FpnConfig;
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::ResNetConfig;
use bevcon_sparse4d::aggregation::DepthReweight;
use bevcon_sparse4d::anchor::{anchor_to_code, keypoints};
use bevcon_sparse4d::config::{DenoisingConfig, DepthModuleConfig, ImageQueriesConfig, Sparse4dConfig};
use bevcon_sparse4d::Sparse4d;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// BEV frame -> image of a pinhole camera at height 1.5 m looking along `yaw`, fov 70 deg.
fn bev_to_img(yaw: f64, hw: (usize, usize)) -> [[f64; 4]; 4] {
    let (h, w) = (hw.0 as f64, hw.1 as f64);
    let f = w / 2.0 / (35f64.to_radians()).tan();
    let (fwd, right, down) = ([yaw.cos(), yaw.sin(), 0.0], [yaw.sin(), -yaw.cos(), 0.0], [0.0, 0.0, -1.0]);
    let c = [0.0, 0.0, 1.5];
    let row = |a: [f64; 3]| [a[0], a[1], a[2], -(a[0] * c[0] + a[1] * c[1] + a[2] * c[2])];
    let (r, d, z) = (row(right), row(down), row(fwd));
    let mut m = [[0.0; 4]; 4];
    for k in 0..4 {
        m[0][k] = f * r[k] + w / 2.0 * z[k];
        m[1][k] = f * d[k] + h / 2.0 * z[k];
        m[2][k] = z[k];
    }
    m[3][3] = 1.0;
    m
}

/// `n` cameras evenly spaced in yaw (only `bev_to_img` and `image_hw` matter to Sparse4D).
fn ring_rig(b: usize, n: usize, hw: (usize, usize), dev: &Device) -> RigTensors {
    let m: Vec<f32> = (0..b * n).flat_map(|i| bev_to_img((i % n) as f64 * std::f64::consts::TAU / n as f64, hw).into_iter().flatten().map(|x| x as f32)).collect();
    let eye = |k: usize, d: usize| -> Tensor { Tensor::eye(d, DType::F32, dev).unwrap().unsqueeze(0).unwrap().broadcast_as((k, d, d)).unwrap().contiguous().unwrap() };
    RigTensors {
        intrinsics: eye(b * n, 3).reshape((b, n, 3, 3)).unwrap(),
        cam_to_bev: eye(b * n, 4).reshape((b, n, 4, 4)).unwrap(),
        img_aug: eye(b * n, 3).reshape((b, n, 3, 3)).unwrap(),
        bev_aug: eye(b, 4),
        bev_to_img: Tensor::from_vec(m, (b, n, 4, 4), dev).unwrap(),
        image_hw: hw,
    }
}

fn rand_tensor(shape: &[usize], seed: u64, dev: &Device) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..shape.iter().product::<usize>()).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, dev).unwrap()
}

/// `n` boxes within 25 m, labels cycling through the classes.
fn targets(n: usize, seed: u64, dev: &Device) -> BoxTargets {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rows = Vec::new();
    for _ in 0..n {
        rows.extend([
            rng.random_range(-25.0f32..25.0),
            rng.random_range(-25.0f32..25.0),
            rng.random_range(-1.5f32..0.5),
            rng.random_range(0.5f32..3.0),
            rng.random_range(0.5f32..6.0),
            rng.random_range(0.8f32..3.0),
            rng.random_range(-3.1f32..3.1),
            rng.random_range(-5.0f32..5.0),
            rng.random_range(-5.0f32..5.0),
        ]);
    }
    BoxTargets {
        boxes: Tensor::from_vec(rows, (n, 9), dev).unwrap(),
        labels: (0..n as u32).map(|i| i % 10).collect(),
        velocity_valid: (0..n).map(|i| i != 0).collect(),
        instance_ids: (0..n as u64).collect(),
    }
}

/// The r101 structure with every size cut: R101/8 bottlenecks (no DCN), FPN 32, 2 cameras,
/// 40 anchors, 2 decoder layers, 4 groups.
fn small_cfg() -> Sparse4dConfig {
    let r = Sparse4dConfig::r101();
    Sparse4dConfig {
        img_backbone: ResNetConfig { depth: 50, base_channels: 8, frozen_stages: -1, norm: BatchNormConfig::default(), stage_with_dcn: [false; 4], ..r.img_backbone.clone() },
        img_neck: FpnConfig { in_channels: vec![32, 64, 128, 256], out_channels: 32, ..r.img_neck.clone() },
        num_cams: 2,
        input_hw: None,
        embed_dims: 32,
        num_anchor: 40,
        num_decoder: 2,
        num_groups: 4,
        ffn_channels: 64,
        ..r
    }
}

fn input(cfg: &Sparse4dConfig, b: usize, hw: (usize, usize), seed: u64, dev: &Device) -> DetectorInput {
    DetectorInput { current: FrameInput::new(rand_tensor(&[b, cfg.num_cams, 3, hw.0, hw.1], seed, dev), ring_rig(b, cfg.num_cams, hw, dev)), previous: Vec::new() }
}

/// The head's variables of the reference Sparse4D v1 R101 config (from its module structure:
/// `InstanceBank`, `SparseBox3DEncoder`, the operation order `gnn, norm, deformable, norm, ffn,
/// norm, refine` x 6, `DepthReweightModule`), with their shapes.
fn reference_head_keys() -> BTreeMap<String, Vec<usize>> {
    let mut k = BTreeMap::new();
    let mut add = |n: String, s: &[usize]| {
        k.insert(format!("head.{n}"), s.to_vec());
    };
    add("instance_bank.anchor".into(), &[900, 11]);
    add("instance_bank.instance_feature".into(), &[900, 256]);
    for (fc, inp) in [("pos_fc", 3), ("size_fc", 3), ("yaw_fc", 2), ("vel_fc", 3), ("output_fc", 256)] {
        add(format!("anchor_encoder.{fc}.0.weight"), &[256, inp]);
        add(format!("anchor_encoder.{fc}.0.bias"), &[256]);
        add(format!("anchor_encoder.{fc}.3.weight"), &[256, 256]);
        add(format!("anchor_encoder.{fc}.3.bias"), &[256]);
        for ln in [2, 5] {
            add(format!("anchor_encoder.{fc}.{ln}.weight"), &[256]);
            add(format!("anchor_encoder.{fc}.{ln}.bias"), &[256]);
        }
    }
    for i in 0..6 {
        let l = |j: usize| format!("layers.{}", 7 * i + j);
        add(format!("{}.attn.in_proj_weight", l(0)), &[768, 256]);
        add(format!("{}.attn.in_proj_bias", l(0)), &[768]);
        add(format!("{}.attn.out_proj.weight", l(0)), &[256, 256]);
        add(format!("{}.attn.out_proj.bias", l(0)), &[256]);
        for j in [1, 3, 5] {
            add(format!("{}.weight", l(j)), &[256]);
            add(format!("{}.bias", l(j)), &[256]);
        }
        add(format!("{}.kps_generator.learnable_fc.weight", l(2)), &[18, 256]);
        add(format!("{}.kps_generator.learnable_fc.bias", l(2)), &[18]);
        add(format!("{}.weights_fc.weight", l(2)), &[8 * 6 * 4 * 13, 256]);
        add(format!("{}.weights_fc.bias", l(2)), &[8 * 6 * 4 * 13]);
        add(format!("{}.output_proj.weight", l(2)), &[256, 256]);
        add(format!("{}.output_proj.bias", l(2)), &[256]);
        add(format!("{}.layers.0.0.weight", l(4)), &[512, 256]);
        add(format!("{}.layers.0.0.bias", l(4)), &[512]);
        add(format!("{}.layers.1.weight", l(4)), &[256, 512]);
        add(format!("{}.layers.1.bias", l(4)), &[256]);
        for j in [0, 2, 5, 7] {
            add(format!("{}.layers.{j}.weight", l(6)), &[256, 256]);
            add(format!("{}.layers.{j}.bias", l(6)), &[256]);
        }
        for j in [4, 9] {
            add(format!("{}.layers.{j}.weight", l(6)), &[256]);
            add(format!("{}.layers.{j}.bias", l(6)), &[256]);
        }
        add(format!("{}.layers.10.weight", l(6)), &[11, 256]);
        add(format!("{}.layers.10.bias", l(6)), &[11]);
        add(format!("{}.layers.11.scale", l(6)), &[11]);
        for j in [0, 3] {
            add(format!("{}.cls_layers.{j}.weight", l(6)), &[256, 256]);
            add(format!("{}.cls_layers.{j}.bias", l(6)), &[256]);
        }
        for j in [2, 5] {
            add(format!("{}.cls_layers.{j}.weight", l(6)), &[256]);
            add(format!("{}.cls_layers.{j}.bias", l(6)), &[256]);
        }
        add(format!("{}.cls_layers.6.weight", l(6)), &[10, 256]);
        add(format!("{}.cls_layers.6.bias", l(6)), &[10]);
    }
    for f in 0..2 {
        add(format!("depth_module.depth_fc.{f}.layers.0.0.weight"), &[256, 256]);
        add(format!("depth_module.depth_fc.{f}.layers.0.0.bias"), &[256]);
        add(format!("depth_module.depth_fc.{f}.layers.1.weight"), &[256, 256]);
        add(format!("depth_module.depth_fc.{f}.layers.1.bias"), &[256]);
    }
    add("depth_module.depth_fc.2.weight".into(), &[12, 256]);
    add("depth_module.depth_fc.2.bias".into(), &[12]);
    k
}

/// Issue 24: a user's Sparse4D v1 checkpoint loads by name: the head's variables of the r101
/// config are the reference's keys with their shapes, and the backbone has the DCNv2 offsets
/// of stages 3-4 (`conv2.conv_offset`) and none in stages 1-2.
#[test]
fn r101_parameter_names_are_the_public_sparse4d_checkpoint_keys() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let _m = Sparse4d::new(&Sparse4dConfig::r101(), VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let data = vm.data().lock().unwrap();
    let head: BTreeMap<String, Vec<usize>> = data.iter().filter(|(n, _)| n.starts_with("head.")).map(|(n, v)| (n.clone(), v.dims().to_vec())).collect();
    let want = reference_head_keys();
    let missing: Vec<_> = want.keys().filter(|k| !head.contains_key(*k)).collect();
    let extra: Vec<_> = head.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(missing.is_empty() && extra.is_empty(), "missing {missing:?}\nextra {extra:?}");
    for (k, s) in &want {
        assert_eq!(&head[k], s, "{k}");
    }
    assert!(data.contains_key("img_backbone.layer3.0.conv2.conv_offset.weight"), "DCN in stage 3");
    assert!(data.contains_key("img_backbone.layer4.2.conv2.conv_offset.weight"), "DCN in stage 4");
    assert!(!data.contains_key("img_backbone.layer2.0.conv2.conv_offset.weight"), "no DCN in stage 2");
    assert!(data.contains_key("img_backbone.layer3.22.conv3.weight"), "ResNet-101: 23 blocks in stage 3");
    for k in ["img_neck.lateral_convs.0.conv.weight", "img_neck.lateral_convs.2.conv.weight", "img_neck.fpn_convs.3.conv.weight"] {
        assert!(data.contains_key(k), "{k}");
    }
    assert_eq!(data["img_neck.lateral_convs.0.conv.weight"].dims(), &[256, 512, 1, 1], "the FPN starts at C3");
}

/// The keypoints of an anchor: fractions of `[l, w, h]` in the box frame, rotated by the yaw
/// (devkit convention: the heading axis carries the length), moved to the centre.
#[test]
fn keypoints_are_scaled_by_length_width_height_rotated_and_centred() {
    let dev = Device::Cpu;
    let yaw = std::f32::consts::FRAC_PI_2;
    let (w, l, h) = (2.0f32, 4.0f32, 1.5f32);
    let anchor = Tensor::from_vec(vec![10.0f32, -3.0, -1.0, w.ln(), l.ln(), h.ln(), yaw.sin(), yaw.cos(), 0.0, 0.0, 0.0], (1, 1, 11), &dev).unwrap();
    let scale = Tensor::from_vec(vec![0.45f32, 0.0, 0.0, 0.0, 0.45, 0.0, 0.0, 0.0, -0.45, 0.2, -0.3, 0.1], (1, 1, 4, 3), &dev).unwrap();
    let kp: Vec<Vec<f32>> = keypoints(&anchor, &scale).unwrap().squeeze(0).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
    // heading along +y: the length axis maps to +y, the width axis to -x
    let want = [[10.0, -3.0 + 0.45 * l, -1.0], [10.0 - 0.45 * w, -3.0, -1.0], [10.0, -3.0, -1.0 - 0.45 * h], [10.0 + 0.3 * w, -3.0 + 0.2 * l, -1.0 + 0.1 * h]];
    for (g, e) in kp.iter().zip(want) {
        for k in 0..3 {
            assert!((g[k] - e[k]).abs() < 1e-5, "{g:?} vs {e:?}");
        }
    }
    // the code order of the shared heads: [x, y, log w, log l, z, log h, sin, cos, vx, vy]
    let code: Vec<f32> = anchor_to_code(&anchor).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(code, vec![10.0, -3.0, w.ln(), l.ln(), -1.0, h.ln(), yaw.sin(), yaw.cos(), 0.0, 0.0]);
}

/// The depth confidence at the anchor's range: the softmax over the 12 bins (1, 6, .., 56 m)
/// interpolated between the two nearest bins and divided by the sum of the squared weights.
#[test]
fn depth_confidence_interpolates_the_two_nearest_bins() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let cfg = DepthModuleConfig { ffn_layers: 0, ..DepthModuleConfig::default() };
    let d = DepthReweight::new(&cfg, 4, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    assert_eq!(d.depths(), &[1.0, 6.0, 11.0, 16.0, 21.0, 26.0, 31.0, 36.0, 41.0, 46.0, 51.0, 56.0]);
    let feat = rand_tensor(&[1, 2, 3, 4], 3, &dev);
    // ranges 14 m (between 11 and 16: weights 0.4, 0.6) and 80 m (clamped to the last bin)
    let xy = Tensor::from_vec(vec![14.0f32 * 0.6, 14.0 * 0.8, 80.0, 0.0], (1, 2, 2), &dev).unwrap();
    let conf: Vec<f32> = d.confidence(&feat, &xy).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    // by hand: logits = feat W^T + b of the bin classifier
    let data = vm.data().lock().unwrap();
    let w: Vec<Vec<f32>> = data["depth_fc.0.weight"].as_tensor().to_vec2().unwrap();
    let bias: Vec<f32> = data["depth_fc.0.bias"].as_tensor().to_vec1().unwrap();
    let f: Vec<f32> = feat.flatten_all().unwrap().to_vec1().unwrap();
    for a in 0..2 {
        for p in 0..3 {
            let x = &f[(a * 3 + p) * 4..(a * 3 + p + 1) * 4];
            let logits: Vec<f64> = (0..12).map(|k| (0..4).map(|c| (w[k][c] * x[c]) as f64).sum::<f64>() + bias[k] as f64).collect();
            let mx = logits.iter().cloned().fold(f64::MIN, f64::max);
            let z: f64 = logits.iter().map(|v| (v - mx).exp()).sum();
            let prob: Vec<f64> = logits.iter().map(|v| (v - mx).exp() / z).collect();
            let want = if a == 0 { (0.4 * prob[2] + 0.6 * prob[3]) / (0.16 + 0.36) } else { prob[11] * (1.0 - 1e-5 / 5.0) / (1.0 - 1e-5 / 5.0f64).powi(2) };
            assert!((conf[a * 3 + p] as f64 - want).abs() < 1e-5, "anchor {a} point {p}: {} vs {want}", conf[a * 3 + p]);
        }
    }
}

/// Issue 24: adding BEVCon's probes leaves the learned queries' outputs bit-identical (in
/// training mode, with the step's seeded dropout), the probes are not in the sparse instances,
/// and each probe has a feature per layer.
#[test]
fn probes_leave_the_learned_queries_bit_identical() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let vm = VarMap::new();
    let m = Sparse4d::fresh(&cfg, &vm, &dev, None).unwrap();
    let inp = input(&cfg, 2, (64, 96), 4, &dev);
    let probes = vec![targets(3, 1, &dev), targets(5, 2, &dev)];
    let run = |p: Option<&[BoxTargets]>| {
        let _scope = seeded_dropout(7, 3);
        m.lift(&inp, p, true).unwrap().1
    };
    let plain = run(None);
    let with = run(Some(&probes));
    let (SceneRepr::Sparse(a), SceneRepr::Sparse(b)) = (&plain.repr, &with.repr) else { panic!("sparse") };
    assert_eq!(a.features.len(), 2);
    for l in 0..2 {
        assert_eq!(b.features[l].dims(), &[2, 40, 32], "only the learned queries");
        let fa: Vec<f32> = a.features[l].flatten_all().unwrap().to_vec1().unwrap();
        let fb: Vec<f32> = b.features[l].flatten_all().unwrap().to_vec1().unwrap();
        assert!(fa.iter().zip(&fb).all(|(x, y)| x.to_bits() == y.to_bits()), "layer {l} features differ");
        let aa: Vec<f32> = a.anchors[l].flatten_all().unwrap().to_vec1().unwrap();
        let ab: Vec<f32> = b.anchors[l].flatten_all().unwrap().to_vec1().unwrap();
        assert!(aa.iter().zip(&ab).all(|(x, y)| x.to_bits() == y.to_bits()), "layer {l} anchors differ");
    }
    assert!(plain.probe_features.is_none());
    let pf = with.probe_features.as_ref().unwrap();
    assert_eq!(pf.len(), 2);
    assert_eq!(pf[1][0].dims(), &[3, 32]);
    assert_eq!(pf[1][1].dims(), &[5, 32]);
    // a probe's feature depends on its box: the first probe of sample 1 alone gives the same
    let alone = vec![targets(3, 1, &dev), BoxTargets { boxes: probes[1].boxes.narrow(0, 0, 1).unwrap(), labels: vec![0], velocity_valid: vec![false], instance_ids: vec![0] }];
    let one = run(Some(&alone));
    let x: Vec<f32> = one.probe_features.as_ref().unwrap()[1][1].flatten_all().unwrap().to_vec1().unwrap();
    let y: Vec<f32> = pf[1][1].narrow(0, 0, 1).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    for (p, q) in x.iter().zip(&y) {
        assert!((p - q).abs() < 1e-5, "{p} vs {q}");
    }
    assert!(m.view_transform().answers_probes());
}

/// Every trainable variable gets a gradient from the detection loss (the anchors, the learned
/// keypoints, the aggregation weights, the depth module through its loss and the re-weighting,
/// the classifiers, the backbone), the frozen initial instance features none; decoding gives at
/// most 300 boxes per sample.
///
/// Two facts of the reference shape the test: at initialisation no matched query's score
/// exceeds `cls_threshold_to_reg` (prior 0.01 < 0.05), so the regression loss is off (the
/// threshold is lifted here), and the zero biases of a fresh model make some inputs zero (set
/// to small values here, as after a step). One weight never learns by construction, in the
/// reference too: the first self-attention reads the zero initial instance features, so its
/// values are one bias row and its query / key / value projections get no gradient.
#[test]
fn every_trainable_variable_gets_a_gradient_and_decoding_runs() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    cfg.loss.cls_threshold_to_reg = None;
    let vm = VarMap::new();
    let m = Sparse4d::fresh(&cfg, &vm, &dev, None).unwrap();
    {
        let data = vm.data().lock().unwrap();
        for (i, (name, var)) in data.iter().enumerate() {
            if (name.ends_with(".bias") || name.ends_with("in_proj_bias")) && !name.contains("img_") && !name.contains("cls_layers.6") {
                var.set(&(rand_tensor(var.dims(), 100 + i as u64, &dev) * 0.1).unwrap()).unwrap();
            }
        }
    }
    let inp = input(&cfg, 2, (64, 96), 1, &dev);
    let t = vec![targets(7, 1, &dev), targets(11, 2, &dev)];
    let terms = m.losses(&inp, &t).unwrap();
    let names: Vec<&str> = terms.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, vec!["d0.cls", "d0.bbox", "d1.cls", "d1.bbox", "depth"]);
    let total = terms.total().unwrap();
    assert!(total.to_scalar::<f32>().unwrap().is_finite());
    let grads = total.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let mut without = Vec::new();
    for (name, var) in data.iter() {
        if name.ends_with("running_mean") || name.ends_with("running_var") || name == "head.instance_bank.instance_feature" || name == "head.layers.0.attn.in_proj_weight" {
            continue;
        }
        let nz = grads.get(var.as_tensor()).is_some_and(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        if !nz {
            without.push(name.clone());
        }
    }
    assert!(without.is_empty(), "no gradient for {without:?}");
    assert!(grads.get(data["head.instance_bank.instance_feature"].as_tensor()).is_none(), "the initial instance features are frozen (reference)");
    drop(data);
    let dets = m.predict(&inp).unwrap();
    assert_eq!(dets.len(), 2);
    assert!(dets.iter().all(|d| d.len() == 300), "top-300 without a threshold");
}

/// The full-size r101 structure (ResNet-101 with DCNv2, 4 FPN levels of 256, 900 anchors x 13
/// keypoints, 6 cameras, 6 decoder layers) runs forward and backward; only the images are
/// small (6 cameras of 64 x 128) and the batch is one sample.
#[test]
fn full_size_r101_forward_and_backward_run_at_test_size() {
    let dev = Device::Cpu;
    let cfg = Sparse4dConfig { input_hw: Some([64, 128]), ..Sparse4dConfig::r101() };
    let vm = VarMap::new();
    let m = Sparse4d::fresh(&cfg, &vm, &dev, None).unwrap();
    let inp = input(&cfg, 1, (64, 128), 5, &dev);
    let (feats, view) = m.lift(&inp, None, true).unwrap();
    assert_eq!(feats.levels.iter().map(|l| l.dims().to_vec()).collect::<Vec<_>>(), vec![vec![1, 6, 256, 8, 16], vec![1, 6, 256, 4, 8], vec![1, 6, 256, 2, 4], vec![1, 6, 256, 1, 2]]);
    let terms = m.detection_losses(&feats, &view, &inp, &[targets(5, 3, &dev)]).unwrap();
    let grads = terms.total().unwrap().backward().unwrap();
    let data = vm.data().lock().unwrap();
    for k in ["img_backbone.layer4.0.conv2.conv_offset.weight", "img_neck.fpn_convs.3.conv.weight", "head.instance_bank.anchor", "head.layers.37.weights_fc.weight", "head.layers.41.cls_layers.6.bias", "head.depth_module.depth_fc.2.weight"] {
        let g = grads.get(data[k].as_tensor()).unwrap_or_else(|| panic!("no gradient for {k}"));
        assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0, "{k}");
    }
    assert!(grads.get(data["img_backbone.layer1.0.conv1.weight"].as_tensor()).is_none(), "stage 1 is frozen");
}

/// The reference trains on the boxes within 55 m (`CircleObjectRangeFilter`): boxes beyond
/// `target_range` are neither matched nor in the depth loss, so adding one changes no loss.
/// One forward serves both target sets (two forwards may differ in the last bits beside other
/// tests), so the terms must be equal exactly.
#[test]
fn boxes_beyond_the_target_range_are_not_targets() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let vm = VarMap::new();
    let m = Sparse4d::new(&cfg, bevcon_train::init::seeded_var_builder(&vm, 0, DType::F32, &dev)).unwrap();
    let inp = input(&cfg, 1, (64, 96), 1, &dev);
    let near = targets(4, 5, &dev);
    let mut rows: Vec<f32> = near.boxes.flatten_all().unwrap().to_vec1().unwrap();
    rows.extend([50.0, 30.0, -0.5, 2.0, 4.0, 1.5, 0.3, 1.0, 0.0]); // 58.3 m away
    // the near boxes exactly as they are (labels, velocity flags, ids) plus the far one: an
    // earlier version set every velocity valid, which changed box 0's matching cost, so the test
    // failed whenever that flipped an assignment (CI of stop 31)
    let far = BoxTargets {
        boxes: Tensor::from_vec(rows, (5, 9), &dev).unwrap(),
        labels: near.labels.iter().copied().chain([4]).collect(),
        velocity_valid: near.velocity_valid.iter().copied().chain([true]).collect(),
        instance_ids: near.instance_ids.iter().copied().chain([4]).collect(),
    };
    let (features, view) = {
        let _scope = seeded_dropout(1, 1);
        m.lift(&inp, None, true).unwrap()
    };
    let loss = |t: &BoxTargets| -> Vec<(String, f32)> {
        m.detection_losses(&features, &view, &inp, std::slice::from_ref(t)).unwrap().terms.iter().map(|(n, v)| (n.clone(), v.to_scalar::<f32>().unwrap())).collect()
    };
    let (a, b) = (loss(&near), loss(&far));
    assert!(a.len() == 5 && a.iter().any(|(n, _)| n == "depth"), "{a:?}");
    assert_eq!(a, b, "the far box changed a term");
    let all = bevcon_sparse4d::anchor::within_range(&far, None).unwrap();
    assert_eq!(all.len(), 5);
    assert_eq!(bevcon_sparse4d::anchor::within_range(&far, Some(55.0)).unwrap().instance_ids, vec![0, 1, 2, 3]);
}

/// The reference's `anchor_projection`: the centre moved back by velocity x dt, then the
/// current-to-previous transform; heading and velocity rotated; sizes kept.
#[test]
fn anchors_project_into_an_earlier_frame_by_velocity_and_ego_motion() {
    let dev = Device::Cpu;
    let yaw = 0.3f32;
    let anchor = Tensor::from_vec(vec![10.0f32, 2.0, -1.0, 0.5, 1.2, 0.4, yaw.sin(), yaw.cos(), 4.0, -2.0, 0.0], (1, 1, 11), &dev).unwrap();
    // current -> previous: rotation by +90 degrees about z, then translation (1, -3, 0)
    let m = Tensor::from_vec(vec![0.0f32, -1.0, 0.0, 1.0, 1.0, 0.0, 0.0, -3.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], (1, 4, 4), &dev).unwrap();
    let dt = Tensor::from_vec(vec![0.5f64], 1, &dev).unwrap();
    let p: Vec<f32> = bevcon_sparse4d::aggregation::project_anchor(&anchor, &m, &dt).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    // centre (10 - 2, 2 + 1, -1) = (8, 3, -1) -> R (8, 3) = (-3, 8), + (1, -3) = (-2, 5)
    let yaw2 = yaw + std::f32::consts::FRAC_PI_2;
    let want = [-2.0, 5.0, -1.0, 0.5, 1.2, 0.4, yaw2.sin(), yaw2.cos(), 2.0, 4.0, 0.0];
    for (g, w) in p.iter().zip(want) {
        assert!((g - w).abs() < 1e-5, "{p:?} vs {want:?}");
    }
}

/// With `sum` fusion, a previous frame identical to the current one (same features, same
/// cameras, no motion, age 0) doubles the aggregated keypoint features: the output's update
/// (the output projection has zero bias at initialisation) is twice the single frame's.
#[test]
fn a_previous_frame_adds_its_keypoint_features_to_the_aggregation() {
    use bevcon_layers::deform_agg::AggregationMaps;
    use bevcon_sparse4d::aggregation::{FeatureAggregation, PrevFrame};
    use bevcon_sparse4d::config::{FusionKind, TemporalFusionConfig};
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    cfg.num_frames = 2;
    cfg.temporal_fusion = TemporalFusionConfig { kind: FusionKind::Sum, ..TemporalFusionConfig::default() };
    let vm = VarMap::new();
    let agg = FeatureAggregation::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("layers.2")).unwrap();
    // non-uniform aggregation weights
    for (name, var) in vm.data().lock().unwrap().iter() {
        if name.contains("weights_fc") {
            var.set(&(rand_tensor(var.dims(), 9, &dev) * 0.2).unwrap()).unwrap();
        }
    }
    let levels: Vec<Tensor> = [(8usize, 12usize), (4, 6), (2, 3), (1, 2)].iter().enumerate().map(|(i, &(h, w))| rand_tensor(&[1, 2, 32, h, w], 20 + i as u64, &dev)).collect();
    let maps = AggregationMaps::new(&levels).unwrap();
    let rig = ring_rig(1, 2, (64, 96), &dev);
    let t = targets(6, 4, &dev);
    let anchor = bevcon_sparse4d::anchor::anchors_of_targets(&t, &levels[0]).unwrap();
    let feature = rand_tensor(&[1, 6, 32], 5, &dev);
    let embed = rand_tensor(&[1, 6, 32], 6, &dev);
    let eye = Tensor::eye(4, DType::F32, &dev).unwrap().unsqueeze(0).unwrap();
    let prev = vec![PrevFrame { maps: maps.clone(), rig: rig.clone(), cur_to_prev: eye, dt: Tensor::zeros(1, DType::F64, &dev).unwrap() }];
    let one = agg.forward_frames(&feature, &anchor, &embed, &maps, &rig, &[], None, None, false).unwrap();
    let two = agg.forward_frames(&feature, &anchor, &embed, &maps, &rig, &prev, None, None, false).unwrap();
    let d1: Vec<f32> = (one - &feature).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let d2: Vec<f32> = (two - &feature).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!(d1.iter().any(|v| v.abs() > 1e-3), "the single frame aggregates something");
    for (a, b) in d1.iter().zip(&d2) {
        assert!((2.0 * a - b).abs() < 1e-4, "{b} vs 2 x {a}");
    }
}

/// A multi-frame model (`num_frames: 2`, the reference's linear fusion) reads the previous
/// frame's features through its history: the fusion layer exists under the reference's name
/// and learns, the detections differ from the single-frame history-less forward, and a frame
/// without timestamps is refused naming the key.
#[test]
fn multi_frame_model_fuses_the_previous_frame_and_needs_timestamps() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    cfg.num_frames = 2;
    let vm = VarMap::new();
    let m = Sparse4d::fresh(&cfg, &vm, &dev, None).unwrap();
    assert!(vm.data().lock().unwrap().contains_key("head.layers.2.temp_module.fusion_layer.weight"));
    let mut inp = input(&cfg, 1, (64, 96), 1, &dev);
    let mut prev = input(&cfg, 1, (64, 96), 2, &dev).current;
    prev.timestamp = Some(Tensor::from_vec(vec![100.0f64], 1, &dev).unwrap());
    inp.current.timestamp = Some(Tensor::from_vec(vec![100.5f64], 1, &dev).unwrap());
    let shift = Tensor::from_vec(vec![1.0f32, 0., 0., 2.0, 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.], (1, 4, 4), &dev).unwrap();
    inp.previous = vec![(prev.clone(), shift)];
    let h = m.compute_history(&inp).unwrap().unwrap();
    let dt: Vec<f64> = h.get("s4d.0.dt").unwrap().to_vec1().unwrap();
    assert!((dt[0] - 0.5).abs() < 1e-9);
    let c2p: Vec<f32> = h.get("s4d.0.cur_to_prev").unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!((c2p[3] + 2.0).abs() < 1e-6, "the inverse of the previous-to-current transform");
    let t = vec![targets(5, 3, &dev)];
    let terms = m.losses(&inp, &t).unwrap();
    let grads = terms.total().unwrap().backward().unwrap();
    let data = vm.data().lock().unwrap();
    let g = grads.get(data["head.layers.2.temp_module.fusion_layer.weight"].as_tensor()).unwrap();
    assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
    drop(data);
    let with = m.predict(&inp).unwrap();
    let alone = m.predict(&DetectorInput { current: inp.current.clone(), previous: Vec::new() }).unwrap();
    assert_ne!(with[0][0].bev_box, alone[0][0].bev_box, "the previous frame changes the detections");
    let mut no_ts = inp.clone();
    no_ts.current.timestamp = None;
    let e = m.losses(&no_ts, &t).unwrap_err().to_string();
    assert!(e.contains("num_frames") && e.contains("timestamp"), "{e}");
}

/// The optional perspective head (not the reference) adds its two terms, on the level it
/// names, only when enabled.
#[test]
fn the_perspective_head_adds_its_terms_only_when_enabled() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    let inp = input(&cfg, 1, (64, 96), 1, &dev);
    let t = vec![targets(5, 3, &dev)];
    let names = |cfg: &Sparse4dConfig| -> Vec<String> {
        let vm = VarMap::new();
        let m = Sparse4d::fresh(cfg, &vm, &dev, None).unwrap();
        m.losses(&inp, &t).unwrap().terms.into_iter().map(|(n, _)| n).collect()
    };
    assert!(!names(&cfg).iter().any(|n| n.starts_with("aux.")));
    cfg.aux_perspective.enabled = true;
    let n = names(&cfg);
    assert!(n.contains(&"aux.persp.hm".to_string()) && n.contains(&"aux.persp.depth".to_string()), "{n:?}");
    cfg.aux_perspective.level = 4;
    assert!(cfg.validate().unwrap_err().to_string().contains("aux_perspective.level"));
}

/// Config errors name their key.
#[test]
fn config_errors_name_the_key() {
    let bad = |f: &dyn Fn(&mut Sparse4dConfig)| {
        let mut c = Sparse4dConfig::r101();
        f(&mut c);
        c.validate().unwrap_err().to_string()
    };
    assert!(bad(&|c| c.num_groups = 7).contains("num_groups"));
    assert!(bad(&|c| c.img_neck.out_channels = 128).contains("img_neck.out_channels"));
    assert!(bad(&|c| c.loss.reg_weights = vec![1.0; 3]).contains("loss.reg_weights"));
    assert!(bad(&|c| c.loss.class_reg_weights = vec![("cone".into(), vec![1.0; 10])]).contains("`cone` is not a detection class"));
    assert!(bad(&|c| c.depth_module.max_depth = 3.0).contains("depth_module"));
    assert!(bad(&|c| c.anchors = Some(" ".into())).contains("anchors"));
    let e = serde_norway::from_str::<Sparse4dConfig>("num_anchors: 900").unwrap_err().to_string();
    assert!(e.contains("num_anchors"), "{e}");
}

/// The small config with denoising queries on (2 groups, negatives on, the default noise).
fn dn_cfg() -> Sparse4dConfig {
    let mut cfg = small_cfg();
    cfg.denoising = DenoisingConfig { enabled: true, groups: 2, ..DenoisingConfig::default() };
    cfg
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all().unwrap().to_dtype(DType::F32).unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect()
}

/// Denoising queries (not Sparse4D v1) leave the learned queries bit-identical: the same
/// variables with denoising on and off give the same learned outputs (training mode, the step's
/// seeded dropout) and the same `d{l}.*` and `depth` terms; the denoising adds `dn{l}.cls` and
/// `dn{l}.bbox` for every layer, finite and positive, and no variable.
#[test]
fn denoising_leaves_the_learned_queries_and_their_terms_bit_identical() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let off = Sparse4d::fresh(&small_cfg(), &vm, &dev, None).unwrap();
    let n_vars = vm.all_vars().len();
    let on = Sparse4d::new(&dn_cfg(), VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    assert_eq!(vm.all_vars().len(), n_vars, "denoising adds no variable");
    let inp = input(&small_cfg(), 2, (64, 96), 4, &dev);
    let t = vec![targets(7, 1, &dev), targets(11, 2, &dev)];
    let lifted = |m: &Sparse4d| {
        let _scope = seeded_dropout(7, 3);
        let (f, v) = m.lift(&inp, None, true).unwrap();
        let terms = m.detection_losses(&f, &v, &inp, &t).unwrap();
        (v, terms)
    };
    let (va, ta) = lifted(&off);
    let (vb, tb) = lifted(&on);
    let (SceneRepr::Sparse(a), SceneRepr::Sparse(b)) = (&va.repr, &vb.repr) else { panic!("sparse") };
    for l in 0..2 {
        assert_eq!(b.features[l].dims(), &[2, 40, 32], "only the learned queries");
        assert_eq!(bits(&a.features[l]), bits(&b.features[l]), "layer {l} features differ");
        assert_eq!(bits(&a.anchors[l]), bits(&b.anchors[l]), "layer {l} anchors differ");
    }
    let names: Vec<&str> = tb.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, vec!["d0.cls", "d0.bbox", "d1.cls", "d1.bbox", "depth", "dn0.cls", "dn0.bbox", "dn1.cls", "dn1.bbox"]);
    assert_eq!(ta.terms.len(), 5);
    for ((na, xa), (nb, xb)) in ta.terms.iter().zip(&tb.terms) {
        assert_eq!(na, nb);
        assert_eq!(bits(xa), bits(xb), "{na} differs with denoising on");
    }
    for (n, v) in &tb.terms[5..] {
        let v = v.to_scalar::<f32>().unwrap();
        assert!(v.is_finite() && v > 0.0, "{n} = {v}");
    }
    // the plain training entry point adds them too; a batch without boxes gives zeros
    let _scope = seeded_dropout(7, 4);
    assert_eq!(on.losses(&inp, &t).unwrap().terms.len(), 9);
    let none = vec![targets(0, 1, &dev), targets(0, 2, &dev)];
    let z = on.losses(&inp, &none).unwrap();
    let dn: Vec<f32> = z.terms.iter().filter(|(n, _)| n.starts_with("dn")).map(|(_, v)| v.to_scalar::<f32>().unwrap()).collect();
    assert_eq!(dn, vec![0.0; 4]);
}

/// The denoising terms' gradient reaches every decoder layer (self-attention, aggregation,
/// FFN, norms, refinement), the anchor encoder, the image features and every classification
/// branch; inference builds nothing of it (predictions with denoising on and off are equal).
#[test]
fn denoising_loss_reaches_the_decoder_and_the_classifiers_and_leaves_predictions_alone() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let off = Sparse4d::fresh(&small_cfg(), &vm, &dev, None).unwrap();
    let on = Sparse4d::new(&dn_cfg(), VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    {
        // small biases, as after a step (zero biases of a fresh model zero some inputs)
        let data = vm.data().lock().unwrap();
        for (i, (name, var)) in data.iter().enumerate() {
            if (name.ends_with(".bias") || name.ends_with("in_proj_bias")) && !name.contains("img_") && !name.contains("cls_layers.6") {
                var.set(&(rand_tensor(var.dims(), 100 + i as u64, &dev) * 0.1).unwrap()).unwrap();
            }
        }
    }
    let inp = input(&small_cfg(), 2, (64, 96), 1, &dev);
    let t = vec![targets(7, 1, &dev), targets(11, 2, &dev)];
    let terms = {
        let _scope = seeded_dropout(2, 5);
        on.losses(&inp, &t).unwrap()
    };
    let mut dn = None::<Tensor>;
    for (n, v) in &terms.terms {
        if n.starts_with("dn") {
            dn = Some(match dn {
                Some(acc) => (acc + v).unwrap(),
                None => v.clone(),
            });
        }
    }
    let grads = dn.unwrap().backward().unwrap();
    let data = vm.data().lock().unwrap();
    let mut keys = vec!["head.anchor_encoder.pos_fc.0.weight".to_string(), "img_neck.fpn_convs.0.conv.weight".to_string()];
    for i in 0..2 {
        let k = |j: usize, rest: &str| format!("head.layers.{}.{rest}", 7 * i + j);
        keys.extend([
            k(0, "attn.in_proj_weight"),
            k(0, "attn.out_proj.weight"),
            k(1, "weight"),
            k(2, "weights_fc.weight"),
            k(2, "kps_generator.learnable_fc.weight"),
            k(2, "output_proj.weight"),
            k(4, "layers.0.0.weight"),
            k(5, "weight"),
            k(6, "layers.10.weight"),
            k(6, "layers.11.scale"),
            k(6, "cls_layers.0.weight"),
            k(6, "cls_layers.6.weight"),
            k(6, "cls_layers.6.bias"),
        ]);
    }
    let without: Vec<&String> = keys.iter().filter(|k| !grads.get(data[k.as_str()].as_tensor()).is_some_and(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0)).collect();
    assert!(without.is_empty(), "no denoising gradient for {without:?}");
    assert!(grads.get(data["head.instance_bank.instance_feature"].as_tensor()).is_none(), "frozen initial instance features");
    drop(data);
    let (pa, pb) = (off.predict(&inp).unwrap(), on.predict(&inp).unwrap());
    assert_eq!(pa, pb, "inference is the same with denoising on");
}

/// Without noise (and negatives off) every positive query starts exactly at its box's anchor
/// (`anchors_of_targets`, velocity 0), the layout is group-major with padding rows of weight 0;
/// with the default noise the queries stay within their documented bounds, are a function of
/// the seeded (seed, step) scope and change with the step.
#[test]
fn denoising_queries_start_at_the_boxes_and_follow_the_seeded_stream() {
    use bevcon_sparse4d::anchor::anchors_of_targets;
    use bevcon_sparse4d::denoising::build_queries;
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let loss = cfg.loss.set_loss().unwrap();
    let like = Tensor::zeros(1, DType::F32, &dev).unwrap();
    let t = vec![targets(3, 1, &dev), targets(5, 2, &dev)];
    let exact = DenoisingConfig { enabled: true, groups: 2, center_noise: 0.0, size_noise: 0.0, yaw_noise_deg: 0.0, negatives: false, weight: 1.0 };
    let q = build_queries(&exact, 10, &loss, &t, &like).unwrap().unwrap();
    assert_eq!((q.per_sample, q.boxes_per_sample, q.num_pos), (10, 5, 16));
    assert_eq!(q.anchor.dims(), &[2, 10, 11]);
    let got: Vec<Vec<Vec<f32>>> = q.anchor.to_vec3().unwrap();
    for (s, ts) in t.iter().enumerate() {
        let want: Vec<Vec<f32>> = anchors_of_targets(ts, &like).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
        for g in 0..2 {
            for j in 0..5 {
                let row = &got[s][g * 5 + j];
                let r = s * 10 + g * 5 + j;
                if j < ts.len() {
                    assert_eq!(row[..8], want[j][..8], "sample {s} group {g} box {j}");
                    assert_eq!(row[8..], [0.0; 3], "velocity 0");
                    assert_eq!((q.labels[r], q.cls_weights[r]), (ts.labels[j], 1.0));
                    assert!(q.code_weights[r * 10..r * 10 + 8].iter().all(|&w| w > 0.0 || ts.labels[j] == 9));
                } else {
                    assert_eq!(row, &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], "padding");
                    assert_eq!((q.labels[r], q.cls_weights[r]), (10, 0.0));
                    assert!(q.code_weights[r * 10..(r + 1) * 10].iter().all(|&w| w == 0.0));
                }
            }
        }
    }
    // noise from the seeded stream: bounds per axis in the box frame, same scope same queries
    let noisy = DenoisingConfig { groups: 3, ..exact.clone() };
    let noisy = DenoisingConfig { center_noise: 0.5, size_noise: 0.2, yaw_noise_deg: 20.0, negatives: true, ..noisy };
    let draw = |step: u64| {
        let _scope = seeded_dropout(11, step);
        build_queries(&noisy, 10, &loss, &t, &like).unwrap().unwrap()
    };
    let (a, b, c) = (draw(1), draw(1), draw(2));
    assert_eq!(bits(&a.anchor), bits(&b.anchor), "same (seed, step), same queries");
    assert_ne!(bits(&a.anchor), bits(&c.anchor), "another step, other noise");
    assert_eq!((a.per_sample, a.num_pos), (30, 24));
    let got: Vec<Vec<Vec<f32>>> = a.anchor.to_vec3().unwrap();
    for (s, ts) in t.iter().enumerate() {
        let want: Vec<Vec<f32>> = anchors_of_targets(ts, &like).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
        for g in 0..3 {
            for k in 0..2 {
                for (j, w) in want.iter().enumerate() {
                    let row = &got[s][(g * 2 + k) * 5 + j];
                    let (dx, dy) = (row[0] - w[0], row[1] - w[1]);
                    let along = (dx * w[7] + dy * w[6]) / w[4].exp();
                    let across = (-dx * w[6] + dy * w[7]) / w[3].exp();
                    let up = (row[2] - w[2]) / w[5].exp();
                    for v in [along, across, up] {
                        let m = v.abs();
                        if k == 0 {
                            assert!(m <= 0.5 + 1e-4, "positive offset {v}");
                        } else {
                            assert!((0.5 - 1e-4..=1.0 + 1e-4).contains(&m), "negative offset {v}");
                        }
                    }
                    for v in 3..6 {
                        assert!((row[v] - w[v]).abs() <= 0.2 + 1e-5);
                    }
                    let dyaw = (row[6] * w[7] - row[7] * w[6]).atan2(row[7] * w[7] + row[6] * w[6]);
                    assert!(dyaw.abs() <= 20f32.to_radians() + 1e-4, "yaw noise {dyaw}");
                    let r = s * 30 + (g * 2 + k) * 5 + j;
                    assert_eq!(a.labels[r], if k == 0 { ts.labels[j] } else { 10 }, "negatives are background");
                    assert!(k == 0 || a.code_weights[r * 10..(r + 1) * 10].iter().all(|&w| w == 0.0), "no box loss on negatives");
                }
            }
        }
    }
}

/// The `denoising` section: errors name the key, unknown keys are refused, multi-frame is
/// refused naming both keys, and a config at the default serialises without the section.
#[test]
fn denoising_config_errors_name_the_key_and_the_default_is_not_serialised() {
    let bad = |f: &dyn Fn(&mut DenoisingConfig)| {
        let mut c = Sparse4dConfig::r101();
        c.denoising.enabled = true;
        f(&mut c.denoising);
        c.validate().unwrap_err().to_string()
    };
    assert!(bad(&|d| d.groups = 0).contains("denoising.groups"));
    assert!(bad(&|d| d.center_noise = -0.1).contains("denoising.center_noise"));
    assert!(bad(&|d| d.size_noise = f64::NAN).contains("denoising.size_noise"));
    assert!(bad(&|d| d.yaw_noise_deg = f64::INFINITY).contains("denoising.yaw_noise_deg"));
    assert!(bad(&|d| d.weight = -1.0).contains("denoising.weight"));
    assert!(bad(&|d| d.center_noise = 0.0).contains("denoising.negatives"));
    let mut c = Sparse4dConfig::r101();
    c.denoising.enabled = true;
    c.num_frames = 2;
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("denoising.enabled") && e.contains("num_frames"), "{e}");
    let e = serde_norway::from_str::<Sparse4dConfig>("denoising: {group: 5}").unwrap_err().to_string();
    assert!(e.contains("group"), "{e}");
    let text = serde_norway::to_string(&Sparse4dConfig::r101()).unwrap();
    assert!(!text.contains("denoising"), "the default is not serialised");
    let mut on = Sparse4dConfig::r101();
    on.denoising.enabled = true;
    let text = serde_norway::to_string(&on).unwrap();
    assert!(text.contains("denoising"));
    assert_eq!(serde_norway::from_str::<Sparse4dConfig>(&text).unwrap(), on, "round trip");
    let parsed: Sparse4dConfig = serde_norway::from_str("denoising: {enabled: true, groups: 3}").unwrap();
    assert_eq!(parsed.denoising, DenoisingConfig { enabled: true, groups: 3, ..DenoisingConfig::default() });
    parsed.validate().unwrap();
}

/// BEVCon's online branch assembles `L_det` through `Detector::detection_losses`, so the
/// denoising terms join it (and equal the plain training step's in the same seeded scope: the
/// probes and the EMA branch do not move the noise), beside the instance contrast.
#[test]
fn denoising_terms_join_bevcons_online_branch() {
    use bevcon_core::bevcon::{Bevcon, BevconConfig, PairView};
    use bevcon_core::ema::EmaTwin;
    let dev = Device::Cpu;
    let cfg = dn_cfg();
    let vm = VarMap::new();
    let m = Sparse4d::fresh(&cfg, &vm, &dev, None).unwrap();
    let bc = BevconConfig { enabled: true, lambda_pers: 0.0, ..BevconConfig::default() };
    let c = cfg.clone();
    let ema = EmaTwin::new(&vm, DType::F32, &dev, bc.ema_momentum, bc.ema_train_mode, move |vb| bevcon_sparse4d::build_encoder(&c, vb).map_err(bevcon_core::CoreError::from)).unwrap();
    let bevcon = Bevcon::new(bc, &m, &[32; 4], Some(ema), VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("bevcon")).unwrap();
    let inp = input(&cfg, 1, (64, 96), 3, &dev);
    let t = vec![targets(6, 4, &dev)];
    let view = PairView { input: &inp, targets: &t, boxes2d: &[] };
    let with = {
        let _scope = seeded_dropout(5, 9);
        bevcon.losses(&m, &view, &view).unwrap().terms
    };
    let plain = {
        let _scope = seeded_dropout(5, 9);
        m.losses(&inp, &t).unwrap()
    };
    let dn = |terms: &bevcon_core::detector::LossTerms| -> Vec<(String, Vec<u32>)> { terms.terms.iter().filter(|(n, _)| n.starts_with("dn")).map(|(n, v)| (n.clone(), bits(v))).collect() };
    assert_eq!(dn(&with).len(), 4);
    assert_eq!(dn(&with), dn(&plain));
    assert!(with.terms.iter().any(|(n, _)| n.starts_with("ins.")), "the instance contrast ran");
}

/// The small config with the perspective head and `num` image-guided queries on.
fn iq_cfg(num: usize, min_score: f64) -> Sparse4dConfig {
    let mut cfg = small_cfg();
    cfg.aux_perspective.enabled = true;
    cfg.image_queries = ImageQueriesConfig { enabled: true, num, min_score, ..ImageQueriesConfig::default() };
    cfg
}

/// A seeded model (`bevcon_train::init::seeded_var_builder`) with the grid anchors.
fn seeded(cfg: &Sparse4dConfig, vm: &VarMap, seed: u64) -> Sparse4d {
    let dev = Device::Cpu;
    let m = Sparse4d::new(cfg, bevcon_train::init::seeded_var_builder(vm, seed, DType::F32, &dev)).unwrap();
    m.init_anchors(vm, None).unwrap();
    m
}

fn set_var(vm: &VarMap, name: &str, t: Tensor) {
    let data = vm.data().lock().unwrap();
    let var = data.get(name).unwrap_or_else(|| panic!("no variable {name}"));
    var.set(&t.reshape(var.dims()).unwrap()).unwrap();
}

/// `m` (row-major rows of `bev_to_img`) applied to `p`: `(u, v, d)`.
fn project(m: &[[f64; 4]; 4], p: [f64; 3]) -> (f64, f64, f64) {
    let r = |i: usize| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3];
    (r(0) / r(2), r(1) / r(2), r(2))
}

/// Image-guided queries (not Sparse4D v1): with the perspective head forced (its conv passes a
/// feature cell through, its heatmap is -8 everywhere but `+4` for class 5 on the one hot cell,
/// its log depth `ln 17` everywhere) and features zero but one cell per sample (sample 0: camera
/// 1, cell (5, 7); sample 1: camera 0, cell (2, 3)), each sample gets exactly one query (the
/// others score below `min_score`): the point that projects through its camera's `bev_to_img`
/// back to the cell centre `((col + 0.5) 8, (row + 0.5) 8)` at depth 17 m (to 1e-3), the class's
/// size, yaw 0, velocity 0. It takes slot `A - K` of the initial queries with a zero feature;
/// the other slots keep the learned anchors. The peak test by hand: ties are all peaks, a
/// higher neighbour in the window removes a cell.
#[test]
fn image_queries_lift_a_forced_peak_to_the_point_that_projects_to_its_pixel_at_its_depth() {
    use bevcon_core::view::ImageFeatures;
    use bevcon_sparse4d::image_queries::window_peaks;
    use bevcon_sparse4d::view::{AUX_INITIAL_ANCHOR, AUX_INITIAL_FEATURE};
    let dev = Device::Cpu;
    let cfg = iq_cfg(4, 0.1);
    let vm = VarMap::new();
    let m = seeded(&cfg, &vm, 0);
    let (c, hc, ncls) = (cfg.embed_dims, cfg.aux_perspective.head_conv, cfg.num_classes);
    let mut w = vec![0f32; hc * c * 9];
    for o in 0..hc {
        for i in 0..c {
            w[(o * c + i) * 9 + 4] = 1.0 / c as f32; // the centre tap
        }
    }
    set_var(&vm, "aux_perspective.shared.conv.weight", Tensor::from_vec(w, (hc, c, 3, 3), &dev).unwrap());
    for (k, v) in [("weight", 1.0f32), ("bias", 0.0), ("running_mean", 0.0), ("running_var", 1.0)] {
        set_var(&vm, &format!("aux_perspective.shared.bn.{k}"), Tensor::full(v, hc, &dev).unwrap());
    }
    let mut hw = vec![0f32; ncls * hc];
    for j in 0..hc {
        hw[5 * hc + j] = 12.0 / hc as f32;
    }
    set_var(&vm, "aux_perspective.hm.weight", Tensor::from_vec(hw, (ncls, hc, 1, 1), &dev).unwrap());
    set_var(&vm, "aux_perspective.hm.bias", Tensor::full(-8f32, ncls, &dev).unwrap());
    set_var(&vm, "aux_perspective.depth.weight", Tensor::zeros((1, hc, 1, 1), DType::F32, &dev).unwrap());
    set_var(&vm, "aux_perspective.depth.bias", Tensor::full(17f32.ln(), 1, &dev).unwrap());
    let img = (64, 96);
    let strides = cfg.feature_strides();
    assert_eq!(strides, vec![8, 16, 32, 64]);
    let hot = [(1usize, 5usize, 7usize), (0, 2, 3)]; // per sample: camera, row, column
    let levels: Vec<Tensor> = strides
        .iter()
        .enumerate()
        .map(|(l, s)| {
            let (h, wd) = (img.0 / s, img.1 / s);
            let mut v = vec![0f32; 2 * 2 * c * h * wd];
            if l == 0 {
                for (smp, &(cam, r, col)) in hot.iter().enumerate() {
                    for ch in 0..c {
                        v[(((smp * 2 + cam) * c + ch) * h + r) * wd + col] = 1.0;
                    }
                }
            }
            Tensor::from_vec(v, (2, 2, c, h, wd), &dev).unwrap()
        })
        .collect();
    let feats = ImageFeatures { levels, strides };
    let rig = ring_rig(2, 2, img, &dev);
    let (out, q) = m.image_queries_of(&feats, &rig, false).unwrap().unwrap();
    let hm: Vec<f32> = out.heatmap.flatten_all().unwrap().to_vec1().unwrap();
    let (fh, fw) = (8, 12);
    assert!((hm[((ncls + 5) * fh + 5) * fw + 7] - 4.0).abs() < 1e-3, "the forced peak logit");
    assert_eq!(q.anchor.dims(), &[2, 4, 11]);
    assert_eq!(q.counts, vec![1, 1], "one peak passes min_score per sample");
    let rows: Vec<Vec<Vec<f32>>> = q.anchor.to_vec3().unwrap();
    let size = cfg.image_queries.class_sizes[5];
    for (smp, &(cam, r, col)) in hot.iter().enumerate() {
        let p = q.peaks[smp][0];
        assert_eq!((p.camera, p.row, p.col, p.class), (cam, r, col, 5));
        assert!((p.score - 1.0 / (1.0 + (-4f32).exp())).abs() < 1e-4);
        assert!((p.depth - 17.0).abs() < 1e-4);
        let a = &rows[smp][0];
        let yaw = cam as f64 * std::f64::consts::TAU / 2.0;
        let (u, v, d) = project(&bev_to_img(yaw, img), [a[0] as f64, a[1] as f64, a[2] as f64]);
        let want = ((col as f64 + 0.5) * 8.0, (r as f64 + 0.5) * 8.0);
        assert_eq!(p.pixel, [want.0, want.1]);
        assert!((u - want.0).abs() < 1e-3 && (v - want.1).abs() < 1e-3 && (d - 17.0).abs() < 1e-3, "sample {smp}: ({u}, {v}, {d}) for {want:?} at 17 m");
        for (k, s) in size.iter().enumerate() {
            assert!((a[3 + k] - s.ln() as f32).abs() < 1e-6, "log size {k}");
        }
        assert_eq!(a[6..], [0.0, 1.0, 0.0, 0.0, 0.0], "yaw 0, velocity 0");
        for j in 1..4 {
            assert_eq!(rows[smp][j], vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], "filler row");
        }
    }
    // slot A - K holds the query, the other slots the learned anchors; its feature is zero
    let (a, k) = (cfg.num_anchor, 4);
    let learned: Vec<Vec<f32>> = m.decoder().anchor_var().to_vec2().unwrap();
    let (f0, a0) = m.decoder().initial_queries(2, Some(&q)).unwrap();
    assert_eq!(a0.dims(), &[2, a, 11]);
    let init: Vec<Vec<Vec<f32>>> = a0.to_vec3().unwrap();
    for smp in 0..2 {
        for (i, row) in init[smp].iter().enumerate() {
            if i == a - k {
                assert_eq!(row, &rows[smp][0]);
            } else {
                assert_eq!(row, &learned[i], "slot {i} keeps its learned anchor");
            }
        }
    }
    assert_eq!(f0.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
    // the lift keeps the initial queries and the perspective outputs for the denoising and the loss
    let frame = FrameInput::new(Tensor::zeros((2, 2, 3, 64, 96), DType::F32, &dev).unwrap(), rig.clone());
    let view = m.lift_features(&feats, &frame, None, None, false).unwrap();
    assert_eq!(bits(view.aux(AUX_INITIAL_ANCHOR).unwrap()), bits(&a0));
    assert_eq!(view.aux(AUX_INITIAL_FEATURE).unwrap().dims(), &[2, a, c]);
    assert_eq!(bits(view.aux(bevcon_sparse4d::model::AUX_PERSP_HEATMAP).unwrap()), bits(&out.heatmap));
    // the peak test: equal neighbours are both peaks, a larger one in the window removes a cell,
    // the window is clipped at the borders, a non-finite cell is never a peak (nor higher)
    let sc = [1.0f32, 1.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, f32::NAN];
    assert_eq!(window_peaks(&sc, 3, 4, 3).unwrap(), vec![0, 1, 3, 8, 10]);
    assert_eq!(window_peaks(&sc, 3, 4, 1).unwrap(), (0..11).collect::<Vec<_>>());
    assert!(window_peaks(&sc, 3, 4, 2).unwrap_err().to_string().contains("image_queries.nms_kernel"));
}

/// With `image_queries.enabled: false` (other values set) every loss term and every prediction
/// is bit-identical to a model of the same seed without the section, with the perspective head
/// on (its loss path is shared with the image-guided queries), and the section is written only
/// when not at its default.
#[test]
fn image_queries_off_leave_losses_and_predictions_bit_identical() {
    let dev = Device::Cpu;
    let mut plain = small_cfg();
    plain.aux_perspective.enabled = true;
    let off = Sparse4dConfig { image_queries: ImageQueriesConfig { enabled: false, num: 7, nms_kernel: 5, min_score: 0.3, ..ImageQueriesConfig::default() }, ..plain.clone() };
    off.validate().unwrap();
    let (va, vb) = (VarMap::new(), VarMap::new());
    let (ma, mb) = (seeded(&plain, &va, 3), seeded(&off, &vb, 3));
    let inp = input(&plain, 2, (64, 96), 4, &dev);
    let t = vec![targets(7, 1, &dev), targets(11, 2, &dev)];
    let run = |m: &Sparse4d| {
        let _scope = seeded_dropout(7, 3);
        let terms = m.losses(&inp, &t).unwrap();
        terms.terms.iter().map(|(n, v)| (n.clone(), bits(v))).collect::<Vec<_>>()
    };
    let (la, lb) = (run(&ma), run(&mb));
    assert_eq!(la.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(), vec!["d0.cls", "d0.bbox", "d1.cls", "d1.bbox", "depth", "aux.persp.hm", "aux.persp.depth"]);
    assert_eq!(la, lb);
    let (pa, pb) = (ma.predict(&inp).unwrap(), mb.predict(&inp).unwrap());
    let flat = |p: &Vec<Vec<bevcon_core::detector::Detection>>| -> Vec<u32> { p.iter().flatten().flat_map(|d| d.bev_box.iter().chain([&d.score]).map(|v| v.to_bits()).chain([d.label])).collect() };
    assert_eq!(flat(&pa), flat(&pb));
    let (_, view) = ma.lift(&inp, None, true).unwrap();
    assert!(view.aux.is_empty(), "nothing kept without image queries");
    assert!(!serde_norway::to_string(&plain).unwrap().contains("image_queries"), "the default is not serialised");
    let text = serde_norway::to_string(&off).unwrap();
    assert!(text.contains("image_queries"));
    assert_eq!(serde_norway::from_str::<Sparse4dConfig>(&text).unwrap(), off, "round trip");
}

/// Image-guided queries on: the terms are finite, every trainable variable gets a gradient (the
/// exceptions of `every_trainable_variable_gets_a_gradient_and_decoding_runs`), decoding gives
/// top-300, and no gradient reaches the perspective head through the queries: its gradient from
/// the total loss equals the one from its own two terms alone. The lift's initial queries hold
/// the queries of the lift's own perspective forward in the last slots.
#[test]
fn image_queries_train_every_variable_and_the_perspective_head_only_through_its_loss() {
    use bevcon_heads::aux_perspective::AuxPerspectiveOutputs;
    use bevcon_sparse4d::image_queries::build_image_queries;
    use bevcon_sparse4d::model::{AUX_PERSP_HEATMAP, AUX_PERSP_LOG_DEPTH};
    use bevcon_sparse4d::view::AUX_INITIAL_ANCHOR;
    let dev = Device::Cpu;
    let mut cfg = iq_cfg(8, 0.0);
    cfg.loss.cls_threshold_to_reg = None;
    let vm = VarMap::new();
    let m = seeded(&cfg, &vm, 1);
    {
        let data = vm.data().lock().unwrap();
        for (i, (name, var)) in data.iter().enumerate() {
            if (name.ends_with(".bias") || name.ends_with("in_proj_bias")) && !name.contains("img_") && !name.contains("cls_layers.6") && !name.starts_with("aux_perspective") {
                var.set(&(rand_tensor(var.dims(), 100 + i as u64, &dev) * 0.1).unwrap()).unwrap();
            }
        }
    }
    let inp = input(&cfg, 2, (64, 96), 1, &dev);
    let t = vec![targets(7, 1, &dev), targets(11, 2, &dev)];
    let (feats, view) = {
        let _scope = seeded_dropout(3, 1);
        m.lift(&inp, None, true).unwrap()
    };
    // the lift's initial queries are those of its own perspective forward (kept in `aux`)
    let out = AuxPerspectiveOutputs { heatmap: view.aux(AUX_PERSP_HEATMAP).unwrap().clone(), log_depth: view.aux(AUX_PERSP_LOG_DEPTH).unwrap().clone() };
    assert_eq!(out.heatmap.dims(), &[4, 10, 8, 12]);
    let q = build_image_queries(&cfg.image_queries, &out, 2, 2, 8, &inp.current.rig, cfg.aux_perspective.min_depth).unwrap();
    assert_eq!(q.counts, vec![8, 8], "min_score 0: the 8 best peaks fill the slots");
    assert!(q.peaks.iter().all(|p| p.windows(2).all(|w| w[0].score >= w[1].score)), "best first");
    let init: Vec<Vec<Vec<f32>>> = view.aux(AUX_INITIAL_ANCHOR).unwrap().to_vec3().unwrap();
    let rows: Vec<Vec<Vec<f32>>> = q.anchor.to_vec3().unwrap();
    for s in 0..2 {
        assert_eq!(init[s][32..], rows[s][..], "sample {s}: the last 8 slots hold the queries");
    }
    let terms = m.detection_losses(&feats, &view, &inp, &t).unwrap();
    let names: Vec<&str> = terms.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, vec!["d0.cls", "d0.bbox", "d1.cls", "d1.bbox", "depth", "aux.persp.hm", "aux.persp.depth"]);
    for (n, v) in &terms.terms {
        assert!(v.to_scalar::<f32>().unwrap().is_finite(), "{n}");
    }
    // the loss of the lift's forward equals a fresh training-mode forward's (batch statistics)
    let fresh = m.image_losses(&feats, &inp, &t).unwrap();
    assert_eq!(fresh.terms.iter().map(|(n, v)| (n.clone(), bits(v))).collect::<Vec<_>>(), terms.terms[4..].iter().map(|(n, v)| (n.clone(), bits(v))).collect::<Vec<_>>());
    let total = terms.total().unwrap();
    let grads = total.backward().unwrap();
    let persp = (&terms.terms[5].1 + &terms.terms[6].1).unwrap();
    let own = persp.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let mut without = Vec::new();
    for (name, var) in data.iter() {
        if name.ends_with("running_mean") || name.ends_with("running_var") || name == "head.instance_bank.instance_feature" || name == "head.layers.0.attn.in_proj_weight" {
            continue;
        }
        let nz = grads.get(var.as_tensor()).is_some_and(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        if !nz {
            without.push(name.clone());
        }
        if name.starts_with("aux_perspective.") {
            let (g, o) = (grads.get(var.as_tensor()).unwrap(), own.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient from its loss")));
            let diff = (g - o).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            let scale = o.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff <= 1e-6 * scale.max(1e-12), "{name}: the total's gradient differs from its own loss's by {diff} (scale {scale})");
        }
    }
    assert!(without.is_empty(), "no gradient for {without:?}");
    // the replaced rows of the anchors variable get none (the queries stand in for them)
    let ga: Vec<Vec<f32>> = grads.get(data["head.instance_bank.anchor"].as_tensor()).unwrap().to_vec2().unwrap();
    assert!(ga[32..].iter().all(|r| r.iter().all(|&v| v == 0.0)), "replaced rows get no gradient");
    assert!(ga[..32].iter().any(|r| r.iter().any(|&v| v != 0.0)));
    drop(data);
    let dets = m.predict(&inp).unwrap();
    assert_eq!(dets.len(), 2);
    assert!(dets.iter().all(|d| d.len() == 300), "top-300 without a threshold");
}

/// Image-guided queries with the rest of the detector: BEVCon's probes still leave the learned
/// queries bit-identical, the denoising queries read the same initial queries (their terms
/// finite), BEVCon's online and EMA branches run (instance contrast terms finite), and a
/// multi-frame model takes them too.
#[test]
fn image_queries_work_with_probes_denoising_bevcon_and_multi_frame() {
    use bevcon_core::bevcon::{Bevcon, BevconConfig, PairView};
    use bevcon_core::ema::EmaTwin;
    let dev = Device::Cpu;
    let mut cfg = iq_cfg(8, 0.0);
    cfg.denoising = DenoisingConfig { enabled: true, groups: 2, ..DenoisingConfig::default() };
    let vm = VarMap::new();
    let m = seeded(&cfg, &vm, 2);
    let inp = input(&cfg, 2, (64, 96), 4, &dev);
    let t = vec![targets(3, 1, &dev), targets(5, 2, &dev)];
    let run = |p: Option<&[BoxTargets]>| {
        let _scope = seeded_dropout(7, 3);
        m.lift(&inp, p, true).unwrap().1
    };
    let (plain, with) = (run(None), run(Some(&t)));
    let (SceneRepr::Sparse(a), SceneRepr::Sparse(b)) = (&plain.repr, &with.repr) else { panic!("sparse") };
    for l in 0..2 {
        assert_eq!(bits(&a.features[l]), bits(&b.features[l]), "layer {l} features differ with probes");
        assert_eq!(bits(&a.anchors[l]), bits(&b.anchors[l]), "layer {l} anchors differ with probes");
    }
    assert_eq!(with.probe_features.as_ref().unwrap()[1][1].dims(), &[5, 32]);
    let terms = {
        let _scope = seeded_dropout(7, 4);
        m.losses(&inp, &t).unwrap()
    };
    let names: Vec<&str> = terms.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, vec!["d0.cls", "d0.bbox", "d1.cls", "d1.bbox", "depth", "aux.persp.hm", "aux.persp.depth", "dn0.cls", "dn0.bbox", "dn1.cls", "dn1.bbox"]);
    assert!(terms.terms.iter().all(|(_, v)| v.to_scalar::<f32>().unwrap().is_finite()));
    let bc = BevconConfig { enabled: true, lambda_pers: 0.0, ..BevconConfig::default() };
    let c = cfg.clone();
    let ema = EmaTwin::new(&vm, DType::F32, &dev, bc.ema_momentum, bc.ema_train_mode, move |vb| bevcon_sparse4d::build_encoder(&c, vb).map_err(bevcon_core::CoreError::from)).unwrap();
    let bevcon = Bevcon::new(bc, &m, &[32; 4], Some(ema), VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("bevcon")).unwrap();
    let view = PairView { input: &inp, targets: &t, boxes2d: &[] };
    let out = {
        let _scope = seeded_dropout(5, 9);
        bevcon.losses(&m, &view, &view).unwrap().terms
    };
    assert!(out.terms.iter().any(|(n, _)| n.starts_with("ins.")), "the instance contrast ran");
    assert!(out.terms.iter().any(|(n, _)| n.starts_with("dn")) && out.terms.iter().any(|(n, _)| n == "aux.persp.hm"));
    for (n, v) in &out.terms {
        assert!(v.to_scalar::<f32>().unwrap().is_finite(), "{n}");
    }
    out.total().unwrap().backward().unwrap();
    // multi-frame: the queries come from the current frame
    let mut mf = iq_cfg(8, 0.0);
    mf.num_frames = 2;
    mf.validate().unwrap();
    let vm2 = VarMap::new();
    let m2 = seeded(&mf, &vm2, 2);
    let mut inp2 = input(&mf, 1, (64, 96), 1, &dev);
    let mut prev = input(&mf, 1, (64, 96), 2, &dev).current;
    prev.timestamp = Some(Tensor::from_vec(vec![100.0f64], 1, &dev).unwrap());
    inp2.current.timestamp = Some(Tensor::from_vec(vec![100.5f64], 1, &dev).unwrap());
    inp2.previous = vec![(prev, Tensor::eye(4, DType::F32, &dev).unwrap().unsqueeze(0).unwrap())];
    let terms = m2.losses(&inp2, &[targets(5, 3, &dev)]).unwrap();
    assert!(terms.total().unwrap().to_scalar::<f32>().unwrap().is_finite());
    assert_eq!(m2.predict(&inp2).unwrap()[0].len(), 300);
}

/// The `image_queries` section: errors name the key (the perspective head it needs, the count,
/// the window, the score, the class sizes), unknown keys are refused, and the defaults parse.
#[test]
fn image_queries_config_errors_name_the_key() {
    let bad = |f: &dyn Fn(&mut Sparse4dConfig)| {
        let mut c = Sparse4dConfig::r101();
        c.aux_perspective.enabled = true;
        c.image_queries.enabled = true;
        f(&mut c);
        c.validate().unwrap_err().to_string()
    };
    let e = bad(&|c| c.aux_perspective.enabled = false);
    assert!(e.contains("image_queries.enabled") && e.contains("aux_perspective.enabled"), "{e}");
    assert!(bad(&|c| c.image_queries.num = 0).contains("image_queries.num"));
    assert!(bad(&|c| c.image_queries.num = 901).contains("image_queries.num"));
    assert!(bad(&|c| c.image_queries.nms_kernel = 4).contains("image_queries.nms_kernel"));
    assert!(bad(&|c| c.image_queries.min_score = 1.0).contains("image_queries.min_score"));
    assert!(bad(&|c| c.image_queries.class_sizes.truncate(9)).contains("image_queries.class_sizes"));
    assert!(bad(&|c| c.image_queries.class_sizes[3][1] = -1.0).contains("image_queries.class_sizes"));
    // off, nothing is checked (a small model keeps the default num 100 > num_anchor)
    let mut off = Sparse4dConfig { num_anchor: 40, ..Sparse4dConfig::r101() };
    off.validate().unwrap();
    off.image_queries.enabled = true;
    assert!(off.validate().unwrap_err().to_string().contains("image_queries.enabled"));
    let e = serde_norway::from_str::<Sparse4dConfig>("image_queries: {nums: 5}").unwrap_err().to_string();
    assert!(e.contains("nums"), "{e}");
    let parsed: Sparse4dConfig = serde_norway::from_str("aux_perspective: {enabled: true}\nimage_queries: {enabled: true, num: 50}").unwrap();
    assert_eq!(parsed.image_queries, ImageQueriesConfig { enabled: true, num: 50, ..ImageQueriesConfig::default() });
    assert_eq!((parsed.image_queries.nms_kernel, parsed.image_queries.min_score, parsed.image_queries.class_sizes.len()), (3, 0.0, 10));
    parsed.validate().unwrap();
}
