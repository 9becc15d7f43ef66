//! The dense CenterPoint head (`bevcon_heads::CenterHead`) in BEVFormer (`head: center`): its box code, its losses against hand-computed
//! values, its max-pool-NMS decoding, the whole model with it, fitting a box, and its config.

mod common;

use bevcon_heads::center::{decode_center, encode_center, pixel_shuffle, CenterHead, CenterOutputs, TaskOutputs};
use bevcon_bevformer::config::{CenterHeadConfig, HeadType};
use bevcon_bevformer::BevFormerConfig;
use bevcon_core::rig::BevGrid;
use bevcon_core::targets::BoxTargets;
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};

/// 8 x 8 cells of 4 m over [-16, 16): the BEV grid of [`center_cfg`].
fn grid8() -> BevGrid {
    BevGrid { x_min: -16.0, x_max: 16.0, y_min: -16.0, y_max: 16.0, h: 8, w: 8 }
}

/// The small test model with the dense head on [`grid8`], 3 classes, 8-channel branches.
fn center_cfg() -> BevFormerConfig {
    let mut cfg = common::small_cfg();
    cfg.head = HeadType::Center;
    cfg.pc_range = [-16.0, -16.0, -5.0, 16.0, 16.0, 3.0];
    cfg.num_classes = 3;
    cfg.center_head = CenterHeadConfig { share_conv_channels: 8, head_conv: 8, min_radius: 1, ..CenterHeadConfig::default() };
    cfg
}

fn head(cfg: &BevFormerConfig, vm: &VarMap) -> CenterHead {
    CenterHead::new(&cfg.center_spec(), VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu).pp("pts_bbox_head")).unwrap()
}

/// The outputs of a head with one task group.
fn one(heatmap: Tensor, boxes: Tensor) -> CenterOutputs {
    CenterOutputs { tasks: vec![TaskOutputs { heatmap, boxes }] }
}

fn targets(rows: &[[f32; 9]], labels: &[u32], vel: &[bool]) -> BoxTargets {
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    BoxTargets {
        boxes: Tensor::from_vec(flat, (rows.len(), 9), &Device::Cpu).unwrap(),
        labels: labels.to_vec(),
        velocity_valid: vel.to_vec(),
        instance_ids: (0..rows.len() as u64).collect(),
    }
}

#[test]
fn center_code_is_the_offset_in_the_centre_cell_and_decodes_back_to_the_box() {
    let g = grid8();
    // (1, -3): col (1 + 16) / 4 = 4.25, row (-3 + 16) / 4 = 3.25 -> cell 3 * 8 + 4 = 28
    let b = [1.0f32, -3.0, 0.5, 1.9, 4.6, 1.7, 0.3, 2.0, -1.0];
    let (cell, code) = encode_center(&g, &b).unwrap();
    assert_eq!(cell, 28);
    let want = [0.25f32, 0.25, 0.5, 1.9f32.ln(), 4.6f32.ln(), 1.7f32.ln(), 0.3f32.sin(), 0.3f32.cos(), 2.0, -1.0];
    for (k, (a, w)) in code.iter().zip(want).enumerate() {
        assert!((a - w).abs() < 1e-6, "code[{k}] {a} vs {w}");
    }
    let back = decode_center(&g, cell, &code);
    for (k, (a, w)) in back.iter().zip(b).enumerate() {
        assert!((a - w).abs() < 1e-5, "box[{k}] {a} vs {w}");
    }
    // outside the grid, on its far edge, or not finite: no target
    assert!(encode_center(&g, &[16.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]).is_none());
    assert!(encode_center(&g, &[-20.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]).is_none());
    assert!(encode_center(&g, &[0.0, f32::NAN, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]).is_none());
    // the near edge belongs to cell 0
    assert_eq!(encode_center(&g, &[-16.0, -16.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]).unwrap().0, 0);
}

#[test]
fn center_losses_equal_the_hand_computed_focal_and_l1_values() {
    let cfg = center_cfg();
    let h = head(&cfg, &VarMap::new());
    let dev = Device::Cpu;
    // logits 0 everywhere (p = 1/2), codes 0.1 everywhere
    let out = one(Tensor::zeros((1, 3, 8, 8), DType::F32, &dev).unwrap(), Tensor::full(0.1f32, (1, 10, 8, 8), &dev).unwrap());
    let rows = [
        [1.0f32, -3.0, 0.5, 1.9, 4.6, 1.7, 0.3, 2.0, -1.0], // class 2, cell (3, 4), velocity known
        [-11.0, 9.0, -0.5, 0.6, 0.8, 1.8, -1.0, 0.0, 0.0],  // class 0, cell (6, 1), velocity unknown
        [40.0, 0.0, 0.5, 1.9, 4.6, 1.7, 0.0, 0.0, 0.0],     // outside: neither term sees it
    ];
    let t = targets(&rows, &[2, 0, 1], &[true, false, true]);
    let l = h.losses_of(&out, &[t]).unwrap();
    let names: Vec<&str> = l.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["center.hm", "center.bbox"]);
    let get = |n: &str| -> f64 { l.terms.iter().find(|(k, _)| k == n).unwrap().1.to_scalar::<f32>().unwrap() as f64 };
    // focal: 2 peaks, each with 4 side cells exp(-2) and 4 diagonal exp(-4) in its class, all
    // inside the grid; every other cell of the 3 x 64 is 0
    let p = 0.5f64;
    let pos = -(p + 1e-12).ln() * (1.0 - p).powi(2);
    let neg = |t: f64| -(1.0 - p + 1e-12).ln() * p * p * (1.0 - t).powi(4);
    let hm = (2.0 * pos + 2.0 * (4.0 * neg((-2f64).exp()) + 4.0 * neg((-4f64).exp())) + (192.0 - 18.0) * neg(0.0)) / 2.0;
    assert!((get("center.hm") - hm).abs() < 1e-5 * hm, "{} vs {hm}", get("center.hm"));
    // L1 against the codes, code_weights [1 x 8, 0.2, 0.2], velocity of box 2 weighted 0
    let cw = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2];
    let mut sum = 0.0;
    for (j, r) in rows[..2].iter().enumerate() {
        let (_, code) = encode_center(&grid8(), r).unwrap();
        for k in 0..10 {
            if k < 8 || j == 0 {
                sum += cw[k] * (0.1 - code[k] as f64).abs();
            }
        }
    }
    let bbox = 0.25 * sum / (2.0 + 1e-4);
    assert!((get("center.bbox") - bbox).abs() < 1e-5 * bbox, "{} vs {bbox}", get("center.bbox"));
    // no object: the box term is 0 (not NaN) and the heatmap term only has negatives
    let none = h.losses_of(&out, &[targets(&[], &[], &[])]).unwrap();
    assert_eq!(none.terms[1].1.to_scalar::<f32>().unwrap(), 0.0);
    let hm0 = none.terms[0].1.to_scalar::<f32>().unwrap() as f64;
    assert!((hm0 - 192.0 * neg(0.0)).abs() < 1e-5 * hm0);
    // a label beyond num_classes is an error naming it
    let bad = targets(&rows[..1], &[3], &[true]);
    assert!(h.losses_of(&out, &[bad]).unwrap_err().to_string().contains("label 3 >= num_classes 3"));
}

#[test]
fn center_decode_keeps_local_maxima_best_first_and_undoes_the_code() {
    let mut cfg = center_cfg();
    cfg.decode.max_num = 3;
    let dev = Device::Cpu;
    let mut heat = vec![-10f32; 3 * 64];
    heat[2 * 64 + 28] = 2.0; // class 2, cell 28: the best peak
    heat[2 * 64 + 29] = 1.0; // its neighbour: suppressed by the 3x3 window
    heat[29] = 0.5; // class 0 (offset 0) beside it: another class, kept
    heat[64 + 63] = 1.5; // class 1, far corner: kept, second
    let mut code = vec![0f32; 10 * 64];
    for (k, v) in [0.25f32, 0.75, 0.5, 0.0, 1.0, 0.5, 0.0, 1.0, 2.0, -1.0].iter().enumerate() {
        code[k * 64 + 28] = *v;
    }
    let out = one(Tensor::from_vec(heat.clone(), (1, 3, 8, 8), &dev).unwrap(), Tensor::from_vec(code.clone(), (1, 10, 8, 8), &dev).unwrap());
    let h = head(&cfg, &VarMap::new());
    let d = &h.decode_of(&out).unwrap()[0];
    let got: Vec<(u32, f32)> = d.iter().map(|x| (x.label, x.score)).collect();
    let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
    assert_eq!(got, vec![(2, sig(2.0)), (1, sig(1.5)), (0, sig(0.5))]);
    // cell 28 = (row 3, col 4): x = -16 + 4.25 * 4 = 1, y = -16 + 3.75 * 4 = -1
    let b = d[0].bev_box;
    let want = [1.0f32, -1.0, 0.5, 1.0, 1f32.exp(), 0.5f32.exp(), 0.0, 2.0, -1.0];
    for k in 0..9 {
        assert!((b[k] - want[k]).abs() < 1e-5, "box[{k}] {} vs {}", b[k], want[k]);
    }
    // cell 63 with a zero code: the corner cell's corner (12, 12), unit size
    assert_eq!(&d[1].bev_box[..2], &[12.0, 12.0]);
    // without NMS the suppressed neighbour comes back (third, pushing class 0 out of max_num 3)
    cfg.center_head.nms_kernel = 1;
    let d1 = &head(&cfg, &VarMap::new()).decode_of(&out).unwrap()[0];
    assert_eq!(d1.iter().map(|x| (x.label, x.score)).collect::<Vec<_>>(), vec![(2, sig(2.0)), (1, sig(1.5)), (2, sig(1.0))]);
    // a score threshold and the centre range filter
    cfg.center_head.nms_kernel = 3;
    cfg.decode.score_threshold = Some(0.7);
    cfg.decode.post_center_range = [-20.0, -20.0, -10.0, 10.0, 10.0, 10.0];
    let d2 = &head(&cfg, &VarMap::new()).decode_of(&out).unwrap()[0];
    assert_eq!(d2.len(), 1, "class 1 at (12, 12) is outside the range, class 0 below the threshold");
    assert_eq!(d2[0].label, 2);
}

#[test]
fn a_size_prior_makes_the_size_code_relative_to_the_class_and_decodes_back() {
    let mut cfg = center_cfg();
    let prior = [[1.9, 4.6, 1.7], [0.4, 0.4, 1.0], [2.5, 0.5, 1.0]];
    cfg.center_head.size_prior = Some(prior.to_vec());
    cfg.decode.score_threshold = Some(0.5);
    assert!(cfg.validate().is_ok());
    let h = head(&cfg, &VarMap::new());
    let dev = Device::Cpu;
    // codes 0 everywhere but the branches' targets: a class-1 cone of its prior's size and a
    // class-0 car twice its prior's length
    let rows = [[1.0f32, -3.0, 0.5, 0.4, 0.4, 1.0, 0.0, 0.0, 0.0], [-11.0, 9.0, -0.5, 1.9, 9.2, 1.7, 0.0, 0.0, 0.0]];
    let t = targets(&rows, &[1, 0], &[true, true]);
    let mut code = vec![0f32; 10 * 64];
    for (r, cell) in rows.iter().zip([28usize, 49]) {
        let (c, _) = encode_center(&grid8(), r).unwrap();
        assert_eq!(c, cell);
        let (fc, fr) = grid8().to_cell(r[0] as f64, r[1] as f64);
        code[cell] = (fc - fc.floor()) as f32;
        code[64 + cell] = (fr - fr.floor()) as f32;
        code[2 * 64 + cell] = r[2];
        code[7 * 64 + cell] = 1.0; // cos 0
    }
    code[4 * 64 + 49] = 2f32.ln(); // the car's log(l / l_c)
    let boxes = Tensor::from_vec(code.clone(), (1, 10, 8, 8), &dev).unwrap();
    let out = one(Tensor::zeros((1, 3, 8, 8), DType::F32, &dev).unwrap(), boxes);
    let bbox = |h: &CenterHead| h.losses_of(&out, &[t.clone()]).unwrap().terms[1].1.to_scalar::<f32>().unwrap();
    assert!(bbox(&h) < 1e-6, "the exact residual codes cost nothing: {}", bbox(&h));
    // without the prior the same outputs miss by |log size| (summed over the two boxes' 6 sizes)
    let plain = head(&center_cfg(), &VarMap::new());
    let miss: f32 = [0.4f32, 0.4, 1.0, 1.9, 4.6, 1.7].iter().map(|v| v.ln().abs()).sum();
    assert!((bbox(&plain) - 0.25 * miss / (2.0 + 1e-4)).abs() < 1e-5, "{} vs {}", bbox(&plain), 0.25 * miss / 2.0);
    // decoding multiplies by the decoded class's prior
    let mut heat = vec![-10f32; 3 * 64];
    heat[64 + 28] = 2.0;
    heat[49] = 1.0;
    let out = one(Tensor::from_vec(heat, (1, 3, 8, 8), &dev).unwrap(), out.tasks[0].boxes.clone());
    let d = &h.decode_of(&out).unwrap()[0];
    assert_eq!(d.iter().map(|x| x.label).collect::<Vec<_>>(), [1, 0]);
    for (det, r) in d.iter().zip(&rows) {
        for k in 0..6 {
            assert!((det.bev_box[k] - r[k]).abs() < 1e-5, "class {} box[{k}] {} vs {}", det.label, det.bev_box[k], r[k]);
        }
    }
    // bad priors name the key
    for (p, want) in [(vec![[1.0, 1.0, 1.0]], "center_head.size_prior"), (vec![[1.0, 1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0]], "class 1")] {
        cfg.center_head.size_prior = Some(p);
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains(want), "{e}");
    }
}

/// Decoded (label, score) pairs of one sample.
fn labels_scores(cfg: &BevFormerConfig, out: &CenterOutputs) -> Vec<(u32, f32)> {
    head(cfg, &VarMap::new()).decode_of(out).unwrap()[0].iter().map(|x| (x.label, x.score)).collect()
}

#[test]
fn per_class_nms_windows_keep_neighbouring_small_objects_and_still_suppress_the_others() {
    let mut cfg = center_cfg();
    cfg.decode.max_num = 10;
    cfg.decode.score_threshold = Some(0.1); // not the flat background's ties
    let dev = Device::Cpu;
    let mut heat = vec![-10f32; 3 * 64];
    heat[2 * 64 + 28] = 2.0; // class 2 (a "barrier"), cell 28, and its neighbour: two objects
    heat[2 * 64 + 29] = 1.0;
    heat[10] = 1.5; // class 0 (a "car") and its neighbour: one object
    heat[11] = 0.5;
    let out = one(Tensor::from_vec(heat, (1, 3, 8, 8), &dev).unwrap(), Tensor::zeros((1, 10, 8, 8), DType::F32, &dev).unwrap());
    let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
    assert_eq!(labels_scores(&cfg, &out), vec![(2, sig(2.0)), (0, sig(1.5))]);
    cfg.center_head.nms_kernel_per_class = Some(vec![3, 3, 1]);
    assert_eq!(labels_scores(&cfg, &out), vec![(2, sig(2.0)), (0, sig(1.5)), (2, sig(1.0))]);
    // the per-class list replaces nms_kernel for every class
    cfg.center_head.nms_kernel = 1;
    assert_eq!(labels_scores(&cfg, &out), vec![(2, sig(2.0)), (0, sig(1.5)), (2, sig(1.0))]);
    cfg.center_head.nms_kernel_per_class = None;
    assert_eq!(labels_scores(&cfg, &out), vec![(2, sig(2.0)), (0, sig(1.5)), (2, sig(1.0)), (0, sig(0.5))]);
}

#[test]
fn circle_nms_drops_boxes_near_a_better_box_of_their_class_and_they_take_no_slot() {
    let mut cfg = center_cfg();
    cfg.center_head.nms_kernel = 1;
    cfg.decode.max_num = 3;
    let dev = Device::Cpu;
    let mut heat = vec![-10f32; 3 * 64];
    // class 1: cells 28 and 29 (4 m apart at zero offsets), cell 30 another 4 m on
    heat[64 + 28] = 2.0;
    heat[64 + 29] = 1.0;
    heat[64 + 30] = 0.8;
    heat[29] = 0.5; // class 0 at cell 29: another class, never suppressed by class 1
    let mut code = vec![0f32; 10 * 64];
    code[29] = -0.75; // cell 29's x offset: its centre 1 m from cell 28's (offset 0 at cell 28)
    let out = one(Tensor::from_vec(heat, (1, 3, 8, 8), &dev).unwrap(), Tensor::from_vec(code, (1, 10, 8, 8), &dev).unwrap());
    let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
    assert_eq!(labels_scores(&cfg, &out), vec![(1, sig(2.0)), (1, sig(1.0)), (1, sig(0.8))]);
    // radius 1.5 m for class 1: cell 29 (1 m away) goes, cell 30 (5 m from 28, 4 m from the
    // dropped 29) stays, and the freed slot takes class 0 (whose own radius 0 means none)
    cfg.center_head.circle_nms_radius = Some(vec![0.0, 1.5, 0.0]);
    assert_eq!(labels_scores(&cfg, &out), vec![(1, sig(2.0)), (1, sig(0.8)), (0, sig(0.5))]);
    // on the radius: dropped (distance <= radius, as CenterPoint's circle_nms)
    cfg.center_head.circle_nms_radius = Some(vec![0.0, 1.0, 0.0]);
    assert_eq!(labels_scores(&cfg, &out), vec![(1, sig(2.0)), (1, sig(0.8)), (0, sig(0.5))]);
    cfg.center_head.circle_nms_radius = Some(vec![0.0, 0.99, 0.0]);
    assert_eq!(labels_scores(&cfg, &out), vec![(1, sig(2.0)), (1, sig(1.0)), (1, sig(0.8))]);
}

#[test]
fn max_per_class_keeps_one_class_from_taking_every_slot() {
    let mut cfg = center_cfg();
    cfg.center_head.nms_kernel = 1;
    cfg.decode.max_num = 4;
    let dev = Device::Cpu;
    let mut heat = vec![-10f32; 3 * 64];
    for (k, cell) in [3usize, 17, 40, 52, 60].iter().enumerate() {
        heat[2 * 64 + cell] = 3.0 - k as f32 * 0.1; // five class-2 boxes above everything else
    }
    heat[5] = 0.5; // class 0
    heat[64 + 9] = 0.2; // class 1
    let out = one(Tensor::from_vec(heat, (1, 3, 8, 8), &dev).unwrap(), Tensor::zeros((1, 10, 8, 8), DType::F32, &dev).unwrap());
    let labels = |cfg: &BevFormerConfig| labels_scores(cfg, &out).iter().map(|x| x.0).collect::<Vec<_>>();
    assert_eq!(labels(&cfg), vec![2, 2, 2, 2]);
    cfg.decode.max_per_class = Some(2);
    assert_eq!(labels(&cfg), vec![2, 2, 0, 1]);
    cfg.decode.max_per_class = Some(3);
    assert_eq!(labels(&cfg), vec![2, 2, 2, 0]);
}

#[test]
fn the_model_with_the_center_head_trains_end_to_end_and_has_no_decoder() {
    use bevcon_core::detector::Detector;
    let dev = Device::Cpu;
    let cfg = center_cfg();
    let (m, vm) = common::seeded_model(&cfg, 3);
    let keys: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    assert!(!keys.iter().any(|k| k.contains("transformer.decoder") || k.contains("query_embedding") || k.contains("cls_branches")), "DETR parameters built");
    for k in ["pts_bbox_head.shared_conv.conv.weight", "pts_bbox_head.shared_conv.bn.running_var", "pts_bbox_head.task_heads.0.heatmap.0.conv.weight", "pts_bbox_head.task_heads.0.heatmap.1.bias", "pts_bbox_head.task_heads.0.vel.1.weight"] {
        assert!(keys.iter().any(|x| x == k), "{k} missing from {keys:?}");
    }
    let hb: Vec<f32> = vm.data().lock().unwrap()["pts_bbox_head.task_heads.0.heatmap.1.bias"].as_tensor().to_vec1().unwrap();
    assert!(hb.iter().all(|&b| (b + 2.19).abs() < 1e-6), "heatmap prior bias {hb:?}");
    let inp = common::frame_input(&cfg, 1, (64, 96), 2, &dev);
    let rows = [[1.0f32, -3.0, 0.5, 1.9, 4.6, 1.7, 0.3, 2.0, -1.0], [-11.0, 9.0, -0.5, 0.6, 0.8, 1.8, -1.0, 0.0, 0.0]];
    let t = vec![targets(&rows, &[2, 0], &[true, true])];
    let l = m.losses(&inp, &t).unwrap();
    let names: Vec<&str> = l.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["center.hm", "center.bbox"]);
    let g = l.total().unwrap().backward().unwrap();
    let data = vm.data().lock().unwrap();
    for k in ["img_neck.fpn_convs.0.conv.weight", "pts_bbox_head.bev_embedding.weight", "pts_bbox_head.task_heads.0.reg.1.weight", "pts_bbox_head.task_heads.0.heatmap.0.conv.weight"] {
        let s: f32 = g.get(data[k].as_tensor()).unwrap_or_else(|| panic!("no gradient to {k}")).abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(s > 0.0, "zero gradient to {k}");
    }
    drop(data);
    let dets = m.predict(&inp).unwrap();
    assert_eq!(dets.len(), 1);
    assert!(!dets[0].is_empty() && dets[0].len() <= cfg.decode.max_num);
    assert!(dets[0].windows(2).all(|w| w[0].score >= w[1].score));
}

#[test]
fn the_center_head_fits_a_box_and_decodes_it_at_its_place() {
    let cfg = center_cfg();
    let dev = Device::Cpu;
    let bev = common::rand_tensor(&[1, 32, 8, 8], 11, &dev);
    let seed = 5;
    // seeded initial weights (candle's CPU RNG cannot be seeded): the test is deterministic
    let vm = VarMap::new();
    let vb = VarBuilder::from_backend(Box::new(common::SeededBackend::new(vm.clone(), seed)), DType::F32, Device::Cpu);
    let h = CenterHead::new(&cfg.center_spec(), vb.pp("pts_bbox_head")).unwrap();
    let rows = [[5.3f32, -7.1, 0.4, 1.9, 4.6, 1.6, 0.7, 1.0, 0.5]];
    let t = vec![targets(&rows, &[1], &[true])];
    let mut opt = candle_nn::AdamW::new(vm.all_vars(), candle_nn::ParamsAdamW { lr: 1e-2, weight_decay: 0.0, ..Default::default() }).unwrap();
    for _ in 0..200 {
        let l = h.losses_of(&h.forward(&bev, true).unwrap(), &t).unwrap();
        opt.backward_step(&l.total().unwrap()).unwrap();
    }
    let d = &h.decode_of(&h.forward(&bev, false).unwrap()).unwrap()[0];
    let top = &d[0];
    assert_eq!(top.label, 1);
    assert!(top.score > 0.5, "score {}", top.score);
    let b = top.bev_box;
    assert!((b[0] - 5.3).abs() < 0.3 && (b[1] + 7.1).abs() < 0.3, "centre {:?}", &b[..2]);
    assert!((b[4] - 4.6).abs() < 0.5, "length {}", b[4]);
    assert!(d[1..].iter().all(|x| x.score < 0.3), "a second confident box: {:?}", d.get(1));
}

#[test]
fn pixel_shuffle_sends_channel_c_u_u_plus_i_u_plus_j_to_sub_cell_i_j_as_pytorch() {
    let dev = Device::Cpu;
    // [1, 2 * 4, 2, 3] with value = 1000 * channel + 10 * row + col
    let (c, u, h, w) = (2usize, 2usize, 2usize, 3usize);
    let v: Vec<f32> = (0..c * u * u).flat_map(|ch| (0..h * w).map(move |p| (1000 * ch + 10 * (p / w) + p % w) as f32)).collect();
    let x = Tensor::from_vec(v, (1, c * u * u, h, w), &dev).unwrap();
    let y = pixel_shuffle(&x, u).unwrap();
    assert_eq!(y.dims(), &[1, c, h * u, w * u]);
    let y: Vec<Vec<Vec<f32>>> = y.squeeze(0).unwrap().to_vec3().unwrap();
    for ch in 0..c {
        for r in 0..h * u {
            for q in 0..w * u {
                let (i, j) = (r % u, q % u);
                let want = (1000 * (ch * u * u + i * u + j) + 10 * (r / u) + q / u) as f32;
                assert_eq!(y[ch][r][q], want, "out ({ch}, {r}, {q})");
            }
        }
    }
    assert_eq!(pixel_shuffle(&x, 1).unwrap().dims(), x.dims());
    assert!(pixel_shuffle(&x, 3).unwrap_err().to_string().contains("center_head.upsample"));
}

#[test]
fn the_upsampled_center_head_predicts_on_the_finer_grid_and_fits_a_box_there() {
    let mut cfg = center_cfg();
    cfg.center_head.upsample = 2;
    let dev = Device::Cpu;
    let bev = common::rand_tensor(&[1, 32, 8, 8], 11, &dev);
    let vm = VarMap::new();
    let vb = VarBuilder::from_backend(Box::new(common::SeededBackend::new(vm.clone(), 5)), DType::F32, Device::Cpu);
    let h = CenterHead::new(&cfg.center_spec(), vb.pp("pts_bbox_head")).unwrap();
    assert_eq!(h.grid(), BevGrid { h: 16, w: 16, ..grid8() });
    let out = h.forward(&bev, true).unwrap();
    assert_eq!(out.tasks[0].heatmap.dims(), &[1, 3, 16, 16]);
    assert_eq!(out.tasks[0].boxes.dims(), &[1, 10, 16, 16]);
    // the output convs carry u^2 times the channels, the hidden ones are unchanged
    let data = vm.data().lock().unwrap();
    assert_eq!(data["pts_bbox_head.task_heads.0.heatmap.1.weight"].as_tensor().dims(), &[12, 8, 3, 3]);
    assert_eq!(data["pts_bbox_head.task_heads.0.reg.1.weight"].as_tensor().dims(), &[8, 8, 3, 3]);
    assert_eq!(data["pts_bbox_head.task_heads.0.reg.0.conv.weight"].as_tensor().dims(), &[8, 8, 3, 3]);
    drop(data);
    // the BEV map keeps its size: a map of the output grid's size is refused
    assert!(h.forward(&common::rand_tensor(&[1, 32, 16, 16], 1, &dev), false).is_err());
    // two boxes 2.5 m apart share one 4 m BEV cell but not a 2 m output cell: both are decoded
    let rows = [[5.3f32, -7.1, 0.4, 1.9, 4.6, 1.6, 0.7, 1.0, 0.5], [6.5, -5.0, 0.4, 0.6, 0.6, 1.7, 0.0, 0.0, 0.0]];
    let t = vec![targets(&rows, &[1, 2], &[true, true])];
    let mut opt = candle_nn::AdamW::new(vm.all_vars(), candle_nn::ParamsAdamW { lr: 1e-2, weight_decay: 0.0, ..Default::default() }).unwrap();
    for _ in 0..300 {
        let l = h.losses_of(&h.forward(&bev, true).unwrap(), &t).unwrap();
        opt.backward_step(&l.total().unwrap()).unwrap();
    }
    let d = &h.decode_of(&h.forward(&bev, false).unwrap()).unwrap()[0];
    for (row, label) in rows.iter().zip([1u32, 2]) {
        let hit = d.iter().find(|x| x.label == label).unwrap_or_else(|| panic!("class {label} not decoded"));
        assert!(hit.score > 0.5, "class {label} score {}", hit.score);
        assert!((hit.bev_box[0] - row[0]).abs() < 0.3 && (hit.bev_box[1] - row[1]).abs() < 0.3, "class {label} centre {:?}", &hit.bev_box[..2]);
    }
    assert!(d.iter().filter(|x| x.score > 0.3).count() == 2, "other confident boxes: {:?}", &d[..3]);
}

#[test]
fn center_head_config_parses_and_names_bad_keys() {
    let c: BevFormerConfig = serde_norway::from_str("{head: center, center_head: {min_radius: 1, nms_kernel: 5}}").unwrap();
    assert_eq!(c.head, HeadType::Center);
    assert_eq!(c.center_head, CenterHeadConfig { min_radius: 1, nms_kernel: 5, ..CenterHeadConfig::default() });
    assert_eq!(serde_norway::from_str::<BevFormerConfig>("{}").unwrap().head, HeadType::Detr);
    assert!(serde_norway::from_str::<BevFormerConfig>("{center_head: {radius: 1}}").unwrap_err().to_string().contains("radius"));
    assert!(serde_norway::from_str::<BevFormerConfig>("{head: dense}").is_err());
    let mut cfg = center_cfg();
    assert!(cfg.validate().is_ok());
    cfg.center_head.nms_kernel = 2;
    assert!(cfg.validate().unwrap_err().to_string().contains("center_head.nms_kernel"));
    cfg.center_head.nms_kernel = 3;
    cfg.center_head.upsample = 0;
    assert!(cfg.validate().unwrap_err().to_string().contains("center_head.upsample"));
    cfg.center_head.upsample = 1;
    for (ks, rs, key) in [
        (Some(vec![3, 1]), None, "center_head.nms_kernel_per_class"),
        (Some(vec![3, 1, 2]), None, "class 2: 2 must be odd"),
        (None, Some(vec![1.0, 0.5]), "center_head.circle_nms_radius"),
        (None, Some(vec![1.0, -0.5, 0.0]), "class 1: -0.5 must be finite"),
        (None, Some(vec![1.0, f64::NAN, 0.0]), "center_head.circle_nms_radius"),
    ] {
        cfg.center_head.nms_kernel_per_class = ks;
        cfg.center_head.circle_nms_radius = rs;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains(key), "{e}");
    }
    cfg.center_head.nms_kernel_per_class = Some(vec![3, 3, 1]);
    cfg.center_head.circle_nms_radius = Some(vec![2.0, 0.0, 1.0]);
    assert!(cfg.validate().is_ok());
    cfg.decode.max_per_class = Some(0);
    assert!(cfg.validate().unwrap_err().to_string().contains("decode.max_per_class"));
    cfg.decode.max_per_class = Some(50);
    assert!(cfg.validate().is_ok());
    let c: BevFormerConfig = serde_norway::from_str("{center_head: {nms_kernel_per_class: [3, 1], circle_nms_radius: [2.0, 0.5]}, decode: {max_per_class: 7}}").unwrap();
    assert_eq!((c.center_head.nms_kernel_per_class, c.center_head.circle_nms_radius, c.decode.max_per_class), (Some(vec![3, 1]), Some(vec![2.0, 0.5]), Some(7)));
    cfg.center_head.num_convs = 0;
    assert!(cfg.validate().unwrap_err().to_string().contains("center_head.num_convs"));
    cfg.center_head.num_convs = 2;
    cfg.aux_heatmap.enabled = true;
    assert!(cfg.validate().unwrap_err().to_string().contains("aux_heatmap.enabled"));
}
