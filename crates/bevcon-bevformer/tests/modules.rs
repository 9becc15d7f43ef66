//! Shapes and finite outputs of every module, and the geometry they rely on.

mod common;

use bevcon_bevformer::attention::{CustomMsDeformableAttention, MsDeformableAttention3D, SpatialCrossAttention, TemporalSelfAttention, TsaValue};
use bevcon_bevformer::decoder::DetrDecoderLayer;
use bevcon_bevformer::encoder::{BevFormerLayer, EncoderInputs};
use bevcon_bevformer::geometry::{pillar_points, ref_2d, CameraHits, TemporalAlign};
use bevcon_layers::nn::MultiheadAttention;
use bevcon_bevformer::{build_encoder, BevFormer, DetrHead, BevFormerView};
use bevcon_core::detector::{DetectionHead, Detector};
use bevcon_core::view::{History, SceneRepr, ViewInput, ViewTransform};
use bevcon_train::init::seeded_var_builder;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::*;

fn vb(vm: &VarMap) -> VarBuilder<'static> {
    VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu)
}

fn all_finite(t: &Tensor) -> bool {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|x| x.is_finite())
}

fn hits_for(b: usize, n: usize, hw: (usize, usize), bev: usize) -> CameraHits {
    let dev = Device::Cpu;
    let cfg = bevcon_bevformer::BevFormerConfig { bev_h: bev, bev_w: bev, ..small_cfg() };
    let rig = ring_rig(b, n, hw, &dev);
    let m: Vec<f32> = rig.bev_to_img.flatten_all().unwrap().to_vec1().unwrap();
    CameraHits::compute(&m, b, n, hw, &pillar_points(&cfg.grid(), (-5.0, 3.0), 4))
}

#[test]
fn pillar_heights_follow_the_reference_linspace() {
    let g = small_cfg().grid();
    let p = pillar_points(&g, (-5.0, 3.0), 4);
    assert_eq!(p.len(), 64);
    let zs: Vec<f64> = p[0].iter().map(|q| q[2]).collect();
    // linspace(0.5, 7.5, 4) / 8 of [-5, 3]
    for (z, want) in zs.iter().zip([-4.5, -2.1666666, 0.1666666, 2.5]) {
        assert!((z - want).abs() < 1e-5, "{zs:?}");
    }
    // row 0 / col 0 cell centre; query 1 is one column (x) further
    assert!((p[0][0][0] + 51.2 - 6.4).abs() < 1e-9 && (p[0][0][1] + 51.2 - 6.4).abs() < 1e-9);
    assert!((p[1][0][0] - p[0][0][0] - 12.8).abs() < 1e-9 && p[1][0][1] == p[0][0][1]);
    let r = ref_2d(8, 8);
    assert_eq!(r[9], [1.5 / 8.0, 1.5 / 8.0]);
}

#[test]
fn camera_hits_see_queries_in_front_of_each_camera_only() {
    let hw = (32, 48);
    let hits = hits_for(1, 2, hw, 8);
    // camera 0 looks along +x, camera 1 along -x: the query at row 3 / col 7 (x = +44.8, y ~ -6.4)
    // lies in front of camera 0 only.
    let q = 3 * 8 + 7;
    let ml = hits.max_len;
    let cam0: Vec<u32> = hits.scatter[0..ml].to_vec();
    let cam1: Vec<u32> = hits.scatter[ml..2 * ml].to_vec();
    assert!(cam0.contains(&(q as u32)) && !cam1.contains(&(q as u32)));
    let q_back = 3 * 8; // x = -44.8
    assert!(cam1.contains(&(q_back as u32)) && !cam0.contains(&(q_back as u32)));
    assert!(hits.hits[0][0] > 0 && hits.hits[0][0] < 64);
    assert_eq!(hits.count.len(), 64);
    assert!(hits.count.iter().all(|&c| c >= 1.0));
    // valid slots carry uv in (0, 1) for at least one pillar point
    for s in 0..hits.hits[0][0] {
        let uv = &hits.refs[s * 8..s * 8 + 8];
        assert!((0..4).any(|z| uv[2 * z] > 0.0 && uv[2 * z] < 1.0 && uv[2 * z + 1] > 0.0 && uv[2 * z + 1] < 1.0));
    }
}

#[test]
fn deformable_attention_3d_gives_one_vector_per_rebatched_query() {
    let vm = VarMap::new();
    let a = MsDeformableAttention3D::new(32, 4, 1, 8, vb(&vm).pp("a")).unwrap();
    let dev = Device::Cpu;
    let q = rand_tensor(&[3, 5, 32], 1, &dev);
    let v = rand_tensor(&[3, 12, 32], 2, &dev);
    let r = rand_tensor(&[3, 5, 4, 2], 3, &dev).affine(0.5, 0.5).unwrap();
    let o = a.forward(&q, &v, &r, &[(3, 4)]).unwrap();
    assert_eq!(o.dims(), &[3, 5, 32]);
    assert!(all_finite(&o));
    assert!(a.forward(&q, &v, &r, &[(4, 4)]).is_err(), "wrong spatial shapes must be rejected");
}

#[test]
fn spatial_cross_attention_keeps_bev_shape_and_leaves_unseen_queries_to_the_residual() {
    let vm = VarMap::new();
    let sca = SpatialCrossAttention::new(32, 4, 1, 8, 0.1, vb(&vm).pp("sca")).unwrap();
    let dev = Device::Cpu;
    let hw = (32, 48);
    // one camera looking along +x: queries behind it are seen by none
    let hits = hits_for(2, 1, hw, 8);
    let q = rand_tensor(&[2, 64, 32], 4, &dev);
    let v = rand_tensor(&[2, 12, 32], 5, &dev);
    let o = sca.forward(&q, &v, &hits, &[(3, 4)], false).unwrap();
    assert_eq!(o.dims(), &[2, 64, 32]);
    assert!(all_finite(&o));
    // unseen query -> output = output_proj(0) + residual = bias (zero) + query
    let back = 3 * 8;
    let d = (o.get(0).unwrap().get(back).unwrap() - q.get(0).unwrap().get(back).unwrap()).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(d < 1e-6, "unseen query changed by {d}");
    let front = 3 * 8 + 7;
    let d = (o.get(0).unwrap().get(front).unwrap() - q.get(0).unwrap().get(front).unwrap()).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(d > 1e-4, "seen query unchanged");
}

#[test]
fn temporal_self_attention_runs_with_and_without_history() {
    let vm = VarMap::new();
    let tsa = TemporalSelfAttention::new(32, 4, 4, 0.1, vb(&vm).pp("tsa")).unwrap();
    let dev = Device::Cpu;
    let q = rand_tensor(&[2, 20, 32], 6, &dev);
    let pos = rand_tensor(&[2, 20, 32], 7, &dev);
    let refs = rand_tensor(&[4, 20, 2], 8, &dev).affine(0.5, 0.5).unwrap();
    let o1 = tsa.forward(&q, &pos, TsaValue::Current, &refs, (4, 5), true).unwrap();
    assert_eq!(o1.dims(), &[2, 20, 32]);
    assert!(all_finite(&o1));
    let prev = rand_tensor(&[2, 20, 32], 9, &dev);
    let bq = rand_tensor(&[2, 20, 32], 10, &dev);
    let o2 = tsa.forward(&q, &pos, TsaValue::History { prev: &prev, bev_query: &bq }, &refs, (4, 5), false).unwrap();
    assert_eq!(o2.dims(), &[2, 20, 32]);
    assert!(all_finite(&o2));
    let o3 = tsa.forward(&q, &pos, TsaValue::Current, &refs, (4, 5), false).unwrap();
    let diff = (o2 - o3).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff > 1e-3, "history must change the output");
    assert!(tsa.forward(&q, &pos, TsaValue::Current, &refs, (5, 5), false).is_err());
}

#[test]
fn temporal_alignment_is_identity_without_motion_and_shifts_by_the_translation() {
    let g = small_cfg().grid();
    let dev = Device::Cpu;
    let id: Vec<f32> = se2(1, 0.0, 0.0, 0.0, &dev).flatten_all().unwrap().to_vec1().unwrap();
    let a = TemporalAlign::compute(&id, 1, &g);
    assert_eq!(a.gather, (0..64u32).collect::<Vec<_>>());
    assert_eq!(a.shift[0], [0.0, 0.0]);
    // the ego moved +12.8 m (one cell) along x: the current cell at x reads the previous map at
    // x + 12.8 -> normalised shift -1/8 of the TSA reference.
    let t: Vec<f32> = se2(1, 0.0, -12.8, 0.0, &dev).flatten_all().unwrap().to_vec1().unwrap();
    let a = TemporalAlign::compute(&t, 1, &g);
    assert!((a.shift[0][0] - 0.125).abs() < 1e-6 && a.shift[0][1] == 0.0);
    // a 90 degree turn: rotated cell (row r, col c) reads previous cell A^-1 q
    let t: Vec<f32> = se2(1, std::f64::consts::FRAC_PI_2, 0.0, 0.0, &dev).flatten_all().unwrap().to_vec1().unwrap();
    let a = TemporalAlign::compute(&t, 1, &g);
    // current q = (x, y) -> prev (y, -x): current (row 7, col 4) = (x 6.4, y 44.8) -> prev (44.8, -6.4) = (row 3, col 7)
    assert_eq!(a.gather[7 * 8 + 4], 3 * 8 + 7);
}

#[test]
fn encoder_layer_maps_bev_queries_to_bev_queries() {
    let cfg = small_cfg();
    let vm = VarMap::new();
    let layer = BevFormerLayer::new(&cfg, vb(&vm).pp("l")).unwrap();
    let dev = Device::Cpu;
    let hits = hits_for(1, 2, (32, 48), 8);
    let q = rand_tensor(&[1, 64, 32], 11, &dev);
    let pos = rand_tensor(&[1, 64, 32], 12, &dev);
    let v = rand_tensor(&[2, 2, 32], 13, &dev);
    let refs = Tensor::from_vec(ref_2d(8, 8).iter().flat_map(|r| [r[0], r[1]]).cycle().take(2 * 64 * 2).collect::<Vec<_>>(), (2, 64, 2), &dev).unwrap();
    let inp = EncoderInputs { bev_query: &q, bev_pos: &pos, value: &v, shapes: &[(1, 2)], hits: &hits, tsa_refs: &refs, prev: None, bev_hw: (8, 8), train: true };
    let o = layer.forward(&q, &inp).unwrap();
    assert_eq!(o.dims(), &[1, 64, 32]);
    assert!(all_finite(&o));
    // post-norm: every output row is layer-normalised (mean 0 with unit weights, zero bias)
    let m = o.mean(2).unwrap().abs().unwrap().max(1).unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(m < 1e-4);
}

#[test]
fn decoder_layer_and_multihead_attention_keep_query_shape() {
    let cfg = small_cfg();
    let vm = VarMap::new();
    let dev = Device::Cpu;
    let mha = MultiheadAttention::new(32, 4, 0.1, vb(&vm).pp("m")).unwrap();
    let q = rand_tensor(&[2, 24, 32], 14, &dev);
    let pos = rand_tensor(&[2, 24, 32], 15, &dev);
    let o = mha.forward(&q, &pos, true).unwrap();
    assert_eq!(o.dims(), &[2, 24, 32]);
    assert!(all_finite(&o));
    let ca = CustomMsDeformableAttention::new(32, 4, 4, 0.1, vb(&vm).pp("c")).unwrap();
    let bev = rand_tensor(&[2, 64, 32], 16, &dev);
    let r = rand_tensor(&[2, 24, 2], 17, &dev).affine(0.5, 0.5).unwrap();
    let o = ca.forward(&q, &pos, &bev, &r, (8, 8), false).unwrap();
    assert_eq!(o.dims(), &[2, 24, 32]);
    let layer = DetrDecoderLayer::new(&cfg, vb(&vm).pp("d")).unwrap();
    let o = layer.forward(&q, &pos, &bev, &r, (8, 8), true).unwrap();
    assert_eq!(o.dims(), &[2, 24, 32]);
    assert!(all_finite(&o));
}

/// Seeded initial weights (the engine's store): the top initial score is a draw of the
/// classifier around its prior, and candle's own draws are unseeded.
#[test]
fn view_transform_returns_every_encoder_layer_on_the_grid_and_the_head_predicts_every_decoder_layer() {
    let cfg = small_cfg();
    let vm = VarMap::new();
    let dev = Device::Cpu;
    let svb = seeded_var_builder(&vm, 0, DType::F32, &dev);
    let enc = build_encoder(&cfg, svb.clone()).unwrap();
    let view = BevFormerView::new(&cfg, svb.pp("pts_bbox_head")).unwrap();
    let head = DetrHead::new(&cfg, svb.pp("pts_bbox_head")).unwrap();
    let inp = frame_input(&cfg, 2, (64, 96), 18, &dev);
    let feats = bevcon_core::detector::ImageEncoder::forward(&enc, &inp.current.images, false).unwrap();
    assert_eq!(feats.levels.len(), 1);
    assert_eq!(feats.levels[0].dims(), &[2, 2, 32, 2, 3]);
    assert_eq!(feats.strides, vec![32]);
    let out = view.forward(&ViewInput { features: &feats, rig: &inp.current.rig, history: None, probes: None, train: false }).unwrap();
    assert_eq!(out.num_layers(), 2);
    let SceneRepr::Dense(d) = &out.repr else { panic!("dense expected") };
    assert_eq!(d.grid, cfg.grid());
    for l in &d.layers {
        assert_eq!(l.dims(), &[2, 32, 8, 8]);
        assert!(all_finite(l));
    }
    let prev = d.layers[1].clone();
    let hist = History::new(prev, se2(2, 0.1, 1.0, -0.5, &dev));
    let out2 = view.forward(&ViewInput { features: &feats, rig: &inp.current.rig, history: Some(&hist), probes: None, train: false }).unwrap();
    assert_eq!(out2.num_layers(), 2);
    let ho = head.forward(&d.layers[1], false).unwrap();
    assert_eq!(ho.cls.len(), 2);
    for (c, b) in ho.cls.iter().zip(&ho.boxes) {
        assert_eq!(c.dims(), &[2, 24, 10]);
        assert_eq!(b.dims(), &[2, 24, 10]);
        assert!(all_finite(c) && all_finite(b));
    }
    let dets = head.decode(&out).unwrap();
    assert_eq!(dets.len(), 2);
    assert!(dets[0].len() <= 240 && !dets[0].is_empty());
    // initial classifier: prior 0.01
    let s = dets[0][0].score;
    assert!(s > 0.001 && s < 0.2, "score {s}");
}

#[test]
fn detector_losses_name_every_decoder_layer_and_are_finite() {
    let cfg = small_cfg();
    let vm = VarMap::new();
    let dev = Device::Cpu;
    let m = BevFormer::fresh(&cfg, &vm, &dev).unwrap();
    let inp = frame_input(&cfg, 2, (64, 96), 19, &dev);
    let t = vec![random_targets(3, 1, &dev), random_targets(0, 2, &dev)];
    let l = m.losses(&inp, &t).unwrap();
    let names: Vec<&str> = l.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["d0.cls", "d0.bbox", "d1.cls", "d1.bbox"]);
    for (_, v) in &l.terms {
        let x = v.to_scalar::<f32>().unwrap();
        assert!(x.is_finite() && x >= 0.0);
    }
    let p = m.predict(&inp).unwrap();
    assert_eq!(p.len(), 2);
}

#[test]
fn offset_biases_are_grid_initialised() {
    let cfg = small_cfg();
    let vm = VarMap::new();
    let m = BevFormer::fresh(&cfg, &vm, &Device::Cpu).unwrap();
    let inits = m.offset_inits();
    // 2 encoder layers x (TSA + SCA) + 2 decoder layers
    assert_eq!(inits.len(), 6);
    let data = vm.data().lock().unwrap();
    let sca = data.get("pts_bbox_head.transformer.encoder.layers.0.attentions.1.deformable_attention.sampling_offsets.bias").unwrap();
    let v: Vec<f32> = sca.as_tensor().to_vec1().unwrap();
    // head 0 points along +x: (1, 0), (2, 0), ... (8, 0)
    assert_eq!(&v[0..4], &[1.0, 0.0, 2.0, 0.0]);
    assert_eq!(v[14], 8.0);
    // head 1 (of 4) along +y
    assert!((v[16] - 0.0).abs() < 1e-6 && (v[17] - 1.0).abs() < 1e-6);
    let tsa = data.get("pts_bbox_head.transformer.encoder.layers.1.attentions.0.sampling_offsets.bias").unwrap();
    assert_eq!(tsa.as_tensor().dims(), &[2 * 4 * 4 * 2]);
    let t: Vec<f32> = tsa.as_tensor().to_vec1().unwrap();
    // both queue entries of head 0 start at (1,0), (2,0), ...
    assert_eq!(&t[0..2], &[1.0, 0.0]);
    assert_eq!(&t[8..10], &[1.0, 0.0]);
}

#[test]
fn spatial_cross_attention_rebatching_equals_masking_all_queries_and_dividing_by_the_hit_count() {
    let vm = VarMap::new();
    let sca = SpatialCrossAttention::new(32, 4, 1, 8, 0.0, vb(&vm).pp("sca")).unwrap();
    let dev = Device::Cpu;
    let (b, n, hw) = (2, 6, (32, 48));
    let cfg = small_cfg();
    let rig = ring_rig(b, n, hw, &dev);
    let m: Vec<f32> = rig.bev_to_img.flatten_all().unwrap().to_vec1().unwrap();
    let pillars = pillar_points(&cfg.grid(), (-5.0, 3.0), 4);
    let hits = CameraHits::compute(&m, b, n, hw, &pillars);
    let q = rand_tensor(&[b, 64, 32], 20, &dev);
    let v = rand_tensor(&[b * n, 12, 32], 21, &dev);
    let got = sca.slots(&q, &v, &hits, &[(3, 4)]).unwrap();
    // brute force: every query attends in every camera; mask, sum, divide
    let mut want = vec![0f32; b * 64 * 32];
    let mut cnt = vec![0f32; b * 64];
    for s in 0..b {
        for cam in 0..n {
            let mm = &m[(s * n + cam) * 16..(s * n + cam + 1) * 16];
            let mut refs = Vec::new();
            let mut valid = Vec::new();
            for p in &pillars {
                let mut any = false;
                for pt in p {
                    let x = mm[0] as f64 * pt[0] + mm[1] as f64 * pt[1] + mm[2] as f64 * pt[2] + mm[3] as f64;
                    let y = mm[4] as f64 * pt[0] + mm[5] as f64 * pt[1] + mm[6] as f64 * pt[2] + mm[7] as f64;
                    let z = mm[8] as f64 * pt[0] + mm[9] as f64 * pt[1] + mm[10] as f64 * pt[2] + mm[11] as f64;
                    let (u, vv) = (x / z.max(1e-5) / 48.0, y / z.max(1e-5) / 32.0);
                    any |= z > 1e-5 && u > 0.0 && u < 1.0 && vv > 0.0 && vv < 1.0;
                    refs.extend([u.clamp(-1e4, 1e4) as f32, vv.clamp(-1e4, 1e4) as f32]);
                }
                valid.push(any);
            }
            let r = Tensor::from_vec(refs, (1, 64, 4, 2), &dev).unwrap();
            let o = sca.deformable_attention().forward(&q.narrow(0, s, 1).unwrap(), &v.narrow(0, s * n + cam, 1).unwrap(), &r, &[(3, 4)]).unwrap();
            let o: Vec<f32> = o.flatten_all().unwrap().to_vec1().unwrap();
            for (qi, ok) in valid.iter().enumerate() {
                if *ok {
                    cnt[s * 64 + qi] += 1.0;
                    for ch in 0..32 {
                        want[(s * 64 + qi) * 32 + ch] += o[qi * 32 + ch];
                    }
                }
            }
        }
    }
    for (i, w) in want.iter_mut().enumerate() {
        *w /= cnt[i / 32].max(1.0);
    }
    let got: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
    let max = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(max < 1e-5, "max difference {max}");
    assert!(cnt.iter().any(|&c| c >= 2.0), "the test rig should have overlapping cameras");
}

#[test]
fn parameter_names_and_shapes_follow_the_reference_checkpoint() {
    let cfg = small_cfg();
    let vm = VarMap::new();
    let _m = BevFormer::fresh(&cfg, &vm, &Device::Cpu).unwrap();
    let data = vm.data().lock().unwrap();
    let c = cfg.embed_dims;
    let e = "pts_bbox_head.transformer.encoder.layers.0.";
    let d = "pts_bbox_head.transformer.decoder.layers.1.";
    let want: Vec<(String, Vec<usize>)> = vec![
        ("img_backbone.layer4.2.conv3.weight".into(), vec![256, 64, 1, 1]),
        ("img_neck.lateral_convs.0.conv.weight".into(), vec![c, 256, 1, 1]),
        ("img_neck.fpn_convs.0.conv.weight".into(), vec![c, c, 3, 3]),
        ("pts_bbox_head.bev_embedding.weight".into(), vec![64, c]),
        ("pts_bbox_head.positional_encoding.row_embed.weight".into(), vec![8, c / 2]),
        ("pts_bbox_head.positional_encoding.col_embed.weight".into(), vec![8, c / 2]),
        ("pts_bbox_head.query_embedding.weight".into(), vec![24, 2 * c]),
        ("pts_bbox_head.transformer.level_embeds".into(), vec![4, c]),
        ("pts_bbox_head.transformer.cams_embeds".into(), vec![2, c]),
        ("pts_bbox_head.transformer.reference_points.weight".into(), vec![3, c]),
        (format!("{e}attentions.0.sampling_offsets.weight"), vec![2 * 4 * 4 * 2, 2 * c]),
        (format!("{e}attentions.0.attention_weights.weight"), vec![2 * 4 * 4, 2 * c]),
        (format!("{e}attentions.0.value_proj.weight"), vec![c, c]),
        (format!("{e}attentions.0.output_proj.weight"), vec![c, c]),
        (format!("{e}attentions.1.deformable_attention.sampling_offsets.weight"), vec![4 * 8 * 2, c]),
        (format!("{e}attentions.1.deformable_attention.attention_weights.weight"), vec![4 * 8, c]),
        (format!("{e}attentions.1.deformable_attention.value_proj.weight"), vec![c, c]),
        (format!("{e}attentions.1.output_proj.weight"), vec![c, c]),
        (format!("{e}norms.2.weight"), vec![c]),
        (format!("{e}ffns.0.layers.0.0.weight"), vec![64, c]),
        (format!("{e}ffns.0.layers.1.weight"), vec![c, 64]),
        (format!("{d}attentions.0.attn.in_proj_weight"), vec![3 * c, c]),
        (format!("{d}attentions.0.attn.in_proj_bias"), vec![3 * c]),
        (format!("{d}attentions.0.attn.out_proj.weight"), vec![c, c]),
        (format!("{d}attentions.1.sampling_offsets.weight"), vec![4 * 4 * 2, c]),
        (format!("{d}attentions.1.output_proj.bias"), vec![c]),
        ("pts_bbox_head.cls_branches.1.0.weight".into(), vec![c, c]),
        ("pts_bbox_head.cls_branches.1.1.weight".into(), vec![c]),
        ("pts_bbox_head.cls_branches.1.4.bias".into(), vec![c]),
        ("pts_bbox_head.cls_branches.1.6.bias".into(), vec![10]),
        ("pts_bbox_head.reg_branches.1.4.weight".into(), vec![10, c]),
    ];
    for (k, shape) in &want {
        let v = data.get(k).unwrap_or_else(|| panic!("missing {k}"));
        assert_eq!(v.as_tensor().dims(), shape.as_slice(), "{k}");
    }
    // no stray top-level names
    assert!(data.keys().all(|k| k.starts_with("img_backbone.") || k.starts_with("img_neck.") || k.starts_with("pts_bbox_head.")));
    // the classifier's prior bias
    let b: Vec<f32> = data["pts_bbox_head.cls_branches.0.6.bias"].as_tensor().to_vec1().unwrap();
    assert!((b[0] - (-(99f32).ln())).abs() < 1e-5);
}

#[test]
fn encoder_built_from_another_varmap_has_the_same_names_for_an_ema_twin() {
    let cfg = small_cfg();
    let online = VarMap::new();
    let _m = BevFormer::fresh(&cfg, &online, &Device::Cpu).unwrap();
    let ema = VarMap::new();
    let enc = build_encoder(&cfg, vb(&ema)).unwrap();
    let mut a: Vec<String> = online.data().lock().unwrap().keys().filter(|k| k.starts_with("img_")).cloned().collect();
    let mut b: Vec<String> = ema.data().lock().unwrap().keys().cloned().collect();
    a.sort();
    b.sort();
    assert_eq!(a, b);
    let f = enc.run(&rand_tensor(&[1, 2, 3, 64, 96], 1, &Device::Cpu), false).unwrap();
    assert_eq!(f.levels[0].dims(), &[1, 2, 32, 2, 3]);
}

#[test]
fn a_batch_of_two_equals_each_sample_alone_with_history() {
    let cfg = small_cfg();
    let vm = VarMap::new();
    let dev = Device::Cpu;
    let m = BevFormer::fresh(&cfg, &vm, &dev).unwrap();
    let hw = (64, 96);
    let images = rand_tensor(&[2, 2, 3, hw.0, hw.1], 30, &dev);
    let mut rig = ring_rig(2, 2, hw, &dev);
    // sample 1 has other camera yaws (pi and 0.7 rad), so the samples' camera hits differ
    let flat = |yaw: f64| -> Vec<f32> { bev_to_img(yaw, 70f64.to_radians(), hw).iter().flatten().map(|&x| x as f32).collect() };
    let pi = std::f64::consts::PI;
    rig.bev_to_img = Tensor::from_vec([flat(0.0), flat(pi), flat(pi), flat(0.7)].concat(), (2, 2, 4, 4), &dev).unwrap();
    let prev = rand_tensor(&[2, cfg.embed_dims, 8, 8], 31, &dev);
    let p2c = Tensor::cat(&[&se2(1, 0.1, -3.0, 1.0, &dev), &se2(1, -0.2, 5.0, 0.0, &dev)], 0).unwrap();
    let feats = bevcon_core::detector::ImageEncoder::forward(m.image_encoder(), &images, false).unwrap();
    let hist = History::new(prev.clone(), p2c.clone());
    let both = m.bev_view().forward(&ViewInput { features: &feats, rig: &rig, history: Some(&hist), probes: None, train: false }).unwrap();
    let SceneRepr::Dense(both) = both.repr else { panic!() };
    let hb = m.detr_head().unwrap().forward(both.layers.last().unwrap(), false).unwrap();
    for s in 0..2 {
        let f1 = bevcon_core::view::ImageFeatures { levels: feats.levels.iter().map(|l| l.narrow(0, s, 1).unwrap()).collect(), strides: feats.strides.clone() };
        let rs = bevcon_core::rig::RigTensors {
            intrinsics: rig.intrinsics.narrow(0, s, 1).unwrap(),
            cam_to_bev: rig.cam_to_bev.narrow(0, s, 1).unwrap(),
            img_aug: rig.img_aug.narrow(0, s, 1).unwrap(),
            bev_aug: rig.bev_aug.narrow(0, s, 1).unwrap(),
            bev_to_img: rig.bev_to_img.narrow(0, s, 1).unwrap(),
            image_hw: hw,
        };
        let h1 = History::new(prev.narrow(0, s, 1).unwrap(), p2c.narrow(0, s, 1).unwrap());
        let one = m.bev_view().forward(&ViewInput { features: &f1, rig: &rs, history: Some(&h1), probes: None, train: false }).unwrap();
        let SceneRepr::Dense(one) = one.repr else { panic!() };
        for (a, b) in one.layers.iter().zip(&both.layers) {
            let d = (a - b.narrow(0, s, 1).unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(d < 1e-4, "sample {s}: BEV differs by {d}");
        }
        let ho = m.detr_head().unwrap().forward(one.layers.last().unwrap(), false).unwrap();
        let d = (&ho.boxes[1] - hb.boxes[1].narrow(0, s, 1).unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-3, "sample {s}: boxes differ by {d}");
    }
}
