//! The Hungarian matcher against brute force, the box code round trip, and decoding.

mod common;

use bevcon_heads::assign::solve_min;
use bevcon_heads::box_code::{decode_box, encode_box};
use bevcon_bevformer::config::LossConfig;
use bevcon_bevformer::detr_head::HeadOutputs;
use bevcon_bevformer::{BevFormerConfig, DetrHead};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Minimum total cost over all injective maps of the smaller side into the larger.
fn brute_force(cost: &[f64], nr: usize, nc: usize) -> f64 {
    fn rec(cost: &[f64], nr: usize, nc: usize, i: usize, used: &mut Vec<bool>, transpose: bool) -> f64 {
        let (a, b) = if transpose { (nc, nr) } else { (nr, nc) };
        if i == a {
            return 0.0;
        }
        let mut best = f64::INFINITY;
        for j in 0..b {
            if !used[j] {
                used[j] = true;
                let c = if transpose { cost[j * nc + i] } else { cost[i * nc + j] };
                best = best.min(c + rec(cost, nr, nc, i + 1, used, transpose));
                used[j] = false;
            }
        }
        best
    }
    let transpose = nr > nc;
    let b = if transpose { nr } else { nc };
    rec(cost, nr, nc, 0, &mut vec![false; b], transpose)
}

#[test]
fn hungarian_matches_the_brute_force_optimum_on_random_costs() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for trial in 0..60 {
        let nr = rng.random_range(1..7);
        let nc = rng.random_range(1..7);
        let cost: Vec<f64> = (0..nr * nc).map(|_| if trial % 5 == 0 { rng.random_range(0..4) as f64 } else { rng.random_range(-2.0..5.0) }).collect();
        let pairs = solve_min(&cost, nr, nc).unwrap();
        assert_eq!(pairs.len(), nr.min(nc));
        let mut rows: Vec<usize> = pairs.iter().map(|p| p.0).collect();
        let mut cols: Vec<usize> = pairs.iter().map(|p| p.1).collect();
        rows.dedup();
        cols.sort_unstable();
        cols.dedup();
        assert_eq!(rows.len(), pairs.len(), "rows used twice");
        assert_eq!(cols.len(), pairs.len(), "cols used twice");
        let total: f64 = pairs.iter().map(|&(i, j)| cost[i * nc + j]).sum();
        let best = brute_force(&cost, nr, nc);
        assert!((total - best).abs() < 1e-9, "trial {trial}: {total} vs brute force {best} ({nr}x{nc})");
    }
}

#[test]
fn matching_cost_prefers_the_prediction_on_the_box_with_the_right_class() {
    let a = LossConfig::default().assigner();
    let gt = [encode_box(&[10.0, 5.0, 0.0, 2.0, 4.0, 1.5, 0.3, 1.0, 0.0]), encode_box(&[-20.0, 0.0, 0.0, 0.6, 0.6, 1.7, 0.0, 0.0, 0.0])];
    // prediction 0 sits on gt 1 and says class 5; prediction 1 sits on gt 0 and says class 0;
    // prediction 2 is far away.
    let mut codes = Vec::new();
    codes.extend(gt[1]);
    codes.extend(gt[0]);
    codes.extend(encode_box(&[40.0, 40.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]));
    let mut logits = vec![-5f32; 30];
    logits[5] = 3.0;
    logits[10] = 3.0;
    let pairs = a.assign(&logits, 10, &codes, &[0, 5], &gt).unwrap();
    assert_eq!(pairs, vec![(0, 1), (1, 0)]);
}

#[test]
fn box_code_round_trip_gives_back_the_target_box() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..200 {
        let b = [
            rng.random_range(-50.0f32..50.0),
            rng.random_range(-50.0f32..50.0),
            rng.random_range(-4.0f32..2.0),
            rng.random_range(0.3f32..4.0),
            rng.random_range(0.3f32..12.0),
            rng.random_range(0.5f32..4.0),
            rng.random_range(-3.1f32..3.1),
            rng.random_range(-10.0f32..10.0),
            rng.random_range(-10.0f32..10.0),
        ];
        let c = encode_box(&b);
        assert_eq!([c[0], c[1], c[4]], [b[0], b[1], b[2]], "centre stays metric (gravity centre)");
        let d = decode_box(&c);
        for k in 0..9 {
            assert!((d[k] - b[k]).abs() < 1e-4 * (1.0 + b[k].abs()), "dim {k}: {} vs {}", d[k], b[k]);
        }
    }
}

#[test]
fn detr_decode_with_max_per_class_skips_a_full_class_without_using_a_slot() {
    let mut cfg = BevFormerConfig { num_query: 4, decoder: bevcon_bevformer::config::DecoderConfig { num_layers: 1, ..Default::default() }, decode: bevcon_bevformer::config::DecodeConfig { max_num: 3, ..Default::default() }, ..BevFormerConfig::tiny() };
    let code: Vec<f32> = (0..4).flat_map(|_| encode_box(&[0.0f32, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0])).collect();
    let mut logits = vec![-9f32; 40];
    logits[3] = 4.0; // queries 0, 1, 2: class 3, best first; query 3: class 5
    logits[13] = 3.0;
    logits[23] = 2.0;
    logits[35] = 1.0;
    let out = HeadOutputs {
        cls: vec![Tensor::from_vec(logits, (1, 4, 10), &Device::Cpu).unwrap()],
        boxes: vec![Tensor::from_vec(code, (1, 4, 10), &Device::Cpu).unwrap()],
    };
    let labels = |cfg: &BevFormerConfig| {
        let head = DetrHead::new(cfg, VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu).pp("pts_bbox_head")).unwrap();
        head.decode_of(&out).unwrap()[0].iter().map(|d| d.label).collect::<Vec<_>>()
    };
    assert_eq!(labels(&cfg), vec![3, 3, 3]);
    cfg.decode.max_per_class = Some(2);
    assert_eq!(labels(&cfg), vec![3, 3, 5]);
}

#[test]
fn decode_takes_the_top_scores_undoes_the_code_and_filters_the_centre_range() {
    let cfg = BevFormerConfig { num_query: 4, decoder: bevcon_bevformer::config::DecoderConfig { num_layers: 1, ..Default::default() }, decode: bevcon_bevformer::config::DecodeConfig { max_num: 3, ..Default::default() }, ..BevFormerConfig::tiny() };
    let vm = VarMap::new();
    let head = DetrHead::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("pts_bbox_head")).unwrap();
    let boxes = [
        [1.0f32, 2.0, 0.5, 2.0, 4.0, 1.6, 0.7, 1.0, -1.0],
        [70.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0], // outside +-61.2 m
        [-5.0, -6.0, -1.0, 0.5, 0.5, 1.8, -2.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
    ];
    let code: Vec<f32> = boxes.iter().flat_map(encode_box).collect();
    let mut logits = vec![-9f32; 40];
    logits[3] = 4.0; // query 0, class 3
    logits[10] = 3.0; // query 1, class 0 (filtered)
    logits[27] = 2.0; // query 2, class 7
    logits[29] = 1.0; // query 2, class 9 (beyond top-3)
    let out = HeadOutputs {
        cls: vec![Tensor::from_vec(logits, (1, 4, 10), &Device::Cpu).unwrap()],
        boxes: vec![Tensor::from_vec(code, (1, 4, 10), &Device::Cpu).unwrap()],
    };
    let d = head.decode_of(&out).unwrap();
    assert_eq!(d[0].len(), 2);
    assert_eq!(d[0][0].label, 3);
    assert!((d[0][0].score - 1.0 / (1.0 + (-4f32).exp())).abs() < 1e-6);
    for (got, want) in d[0][0].bev_box.iter().zip(&boxes[0]) {
        assert!((got - want).abs() < 1e-4, "gravity-centre box expected");
    }
    assert_eq!(d[0][1].label, 7);
    assert!((d[0][1].bev_box[6] - -2.0).abs() < 1e-5);
}

// ---- the auxiliary BEV centre heatmap (model.bevformer.aux_heatmap) ----

use bevcon_bevformer::aux_heatmap::{draw_heatmap, AuxHeatmapHead};
use bevcon_heads::gaussian::{gaussian_radius, HEATMAP_INIT_BIAS};
use bevcon_bevformer::config::AuxHeatmapConfig;
use bevcon_core::rig::BevGrid;
use bevcon_core::targets::BoxTargets;

fn grid8() -> BevGrid {
    // 8 x 8 cells of 4 m over [-16, 16)
    BevGrid { x_min: -16.0, x_max: 16.0, y_min: -16.0, y_max: 16.0, h: 8, w: 8 }
}

fn heat_cfg() -> AuxHeatmapConfig {
    AuxHeatmapConfig { enabled: true, ..AuxHeatmapConfig::default() }
}

#[test]
fn gaussian_radius_is_the_smallest_corner_case_root() {
    // h 10, w 20, overlap 0.1: roots 22.83 / 43.42 / 6 (case 3: (-6 + sqrt(36 + 288)) / 2 = 6)
    assert!((gaussian_radius(10.0, 20.0, 0.1) - 6.0).abs() < 1e-12);
    // overlap 0.7: case 3 again, (-4.2 * 30 / 10 + sqrt(...)) -> 3.67793
    assert!((gaussian_radius(10.0, 20.0, 0.7) - 3.6779253585061333).abs() < 1e-9);
    // a car on 4 m cells (1.15 x 0.49 cells) is far below one cell
    assert!((gaussian_radius(1.15, 0.49, 0.1) - 0.3153286972422995).abs() < 1e-9);
}

#[test]
fn heatmap_puts_a_unit_peak_at_the_centre_cell_and_a_radius_one_gaussian_around_it() {
    let g = grid8();
    // centre (1, -3) m -> col (1 + 16) / 4 = 4.25 -> 4, row (-3 + 16) / 4 = 3.25 -> 3; class 2
    let b = [[1.0f32, -3.0, 0.5, 1.9, 4.6, 1.7, 0.3, 0.0, 0.0]];
    let (hm, peaks) = draw_heatmap(&g, &b, &[2], 3, &heat_cfg());
    assert_eq!(peaks, 1);
    assert_eq!(hm.len(), 8 * 8 * 3);
    let at = |r: usize, c: usize, k: usize| hm[(r * 8 + c) * 3 + k];
    assert_eq!(at(3, 4, 2), 1.0);
    // radius 1 -> sigma 0.5: exp(-1 / 0.5) = exp(-2) beside, exp(-4) diagonal, 0 beyond
    let (side, diag) = ((-2.0f32).exp(), (-4.0f32).exp());
    for (r, c) in [(2, 4), (4, 4), (3, 3), (3, 5)] {
        assert!((at(r, c, 2) - side).abs() < 1e-6, "({r}, {c}) {}", at(r, c, 2));
    }
    for (r, c) in [(2, 3), (2, 5), (4, 3), (4, 5)] {
        assert!((at(r, c, 2) - diag).abs() < 1e-6);
    }
    assert_eq!(at(1, 4, 2), 0.0);
    assert_eq!(at(3, 6, 2), 0.0);
    // other classes untouched
    assert!(hm.iter().enumerate().filter(|(i, _)| i % 3 != 2).all(|(_, &v)| v == 0.0));
}

#[test]
fn heatmap_takes_the_maximum_of_overlapping_gaussians_and_skips_boxes_outside_the_grid() {
    let g = grid8();
    let b = [
        [1.0f32, -3.0, 0.5, 1.9, 4.6, 1.7, 0.0, 0.0, 0.0], // cell (3, 4)
        [5.0, -3.0, 0.5, 1.9, 4.6, 1.7, 0.0, 0.0, 0.0],    // cell (3, 5)
        [40.0, 0.0, 0.5, 1.9, 4.6, 1.7, 0.0, 0.0, 0.0],    // outside
        [0.0, f32::NAN, 0.5, 1.9, 4.6, 1.7, 0.0, 0.0, 0.0], // not finite
    ];
    let (hm, peaks) = draw_heatmap(&g, &b, &[0, 0, 0, 0], 1, &heat_cfg());
    assert_eq!(peaks, 2);
    assert_eq!(hm[3 * 8 + 4], 1.0);
    assert_eq!(hm[3 * 8 + 5], 1.0);
    assert!((hm[2 * 8 + 4] - (-2.0f32).exp()).abs() < 1e-6);
    assert_eq!(hm.iter().filter(|&&v| v == 1.0).count(), 2);
    // a large box gets a larger radius: 20 m x 20 m on 4 m cells -> gaussian_radius(5, 5) = 2.16 -> 2
    let big = [[0.0f32, 0.0, 0.5, 20.0, 20.0, 3.0, 0.0, 0.0, 0.0]];
    let (hm, _) = draw_heatmap(&g, &big, &[0], 1, &heat_cfg());
    let r = gaussian_radius(5.0, 5.0, 0.1).floor();
    assert_eq!(r, 2.0);
    let sigma = 5.0f32 / 6.0;
    assert!((hm[4 * 8 + 6] - (-4.0 / (2.0 * sigma * sigma)).exp()).abs() < 1e-6); // two cells right of (4, 4)
    assert_eq!(hm[4 * 8 + 7], 0.0);
}

#[test]
fn heatmap_loss_equals_the_hand_computed_gaussian_focal_loss_at_the_initial_bias() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let head = AuxHeatmapHead::new(&AuxHeatmapConfig { weight: 0.5, ..heat_cfg() }, 4, 2, vb).unwrap();
    // zero the last weight: every logit is the bias -2.19
    {
        let data = vm.data().lock().unwrap();
        let w = &data["2.weight"];
        w.set(&w.as_tensor().zeros_like().unwrap()).unwrap();
        let b: Vec<f32> = data["2.bias"].as_tensor().to_vec1().unwrap();
        assert!(b.iter().all(|&x| (x as f64 - HEATMAP_INIT_BIAS).abs() < 1e-6));
    }
    let g = grid8();
    let bev = Tensor::ones((1, 4, 8, 8), DType::F32, &dev).unwrap();
    let t = BoxTargets {
        boxes: Tensor::new(&[[1.0f32, -3.0, 0.5, 1.9, 4.6, 1.7, 0.0, 0.0, 0.0]], &dev).unwrap(),
        labels: vec![1],
        velocity_valid: vec![true],
        instance_ids: vec![7],
    };
    let loss: f32 = head.loss(&bev, &g, &[t]).unwrap().to_scalar().unwrap();
    let p = 1.0 / (1.0 + (2.19f64).exp());
    let pos = -(p + 1e-12).ln() * (1.0 - p).powi(2);
    let neg_cell = |t: f64| -(1.0 - p + 1e-12).ln() * p * p * (1.0 - t).powi(4);
    // class 1: the peak, 4 side cells exp(-2), 4 diagonal exp(-4), 55 zeros; class 0: 64 zeros
    let neg = 4.0 * neg_cell((-2f64).exp()) + 4.0 * neg_cell((-4f64).exp()) + (55.0 + 64.0) * neg_cell(0.0);
    let want = 0.5 * (pos + neg) / 1.0;
    assert!((loss as f64 - want).abs() < 1e-5 * want, "{loss} vs {want}");
}

#[test]
fn heatmap_head_exists_only_when_enabled_and_adds_the_aux_term() {
    use bevcon_core::detector::Detector;
    let dev = Device::Cpu;
    let mut cfg = common::small_cfg();
    let (m, vm) = common::seeded_model(&cfg, 1);
    assert!(!vm.data().lock().unwrap().keys().any(|k| k.contains("aux_heatmap")));
    let inp = common::frame_input(&cfg, 1, (64, 96), 2, &dev);
    let t = vec![common::random_targets(5, 2, &dev)];
    let names: Vec<String> = m.losses(&inp, &t).unwrap().terms.iter().map(|(n, _)| n.clone()).collect();
    assert!(!names.iter().any(|n| n.starts_with("aux")));
    cfg.aux_heatmap.enabled = true;
    let (m, vm) = common::seeded_model(&cfg, 1);
    let keys: Vec<String> = vm.data().lock().unwrap().keys().filter(|k| k.contains("aux_heatmap")).cloned().collect();
    assert_eq!(keys.len(), 4, "{keys:?}");
    let l = m.losses(&inp, &t).unwrap();
    let aux = l.terms.iter().find(|(n, _)| n == "aux.hm").map(|(_, v)| v.clone()).expect("aux.hm term");
    let v: f32 = aux.to_scalar().unwrap();
    assert!(v.is_finite() && v > 0.0);
    // the aux loss alone reaches the BEV queries (the encoder) and the image backbone
    let g = aux.backward().unwrap();
    let data = vm.data().lock().unwrap();
    for k in ["pts_bbox_head.bev_embedding.weight", "img_neck.fpn_convs.0.conv.weight", "pts_bbox_head.aux_heatmap.0.weight"] {
        let gs = g.get(data[k].as_tensor()).unwrap_or_else(|| panic!("no gradient to {k}"));
        let s: f32 = gs.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(s > 0.0, "{k}");
    }
    assert!(cfg.validate().is_ok());
    cfg.aux_heatmap.min_overlap = 1.0;
    assert!(cfg.validate().unwrap_err().to_string().contains("aux_heatmap.min_overlap"));
}

#[test]
fn heatmap_proposals_are_the_best_cells_in_order_with_their_centres() {
    use bevcon_core::detector::Detector;
    let dev = Device::Cpu;
    let mut cfg = common::small_cfg(); // 8 x 8 BEV, 32 channels, 24 queries
    cfg.aux_heatmap = AuxHeatmapConfig { enabled: true, propose: true, ..AuxHeatmapConfig::default() };
    let vm = VarMap::new();
    let head = DetrHead::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("pts_bbox_head")).unwrap();
    let aux = AuxHeatmapHead::new(&cfg.aux_heatmap, 32, cfg.num_classes, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("probe")).unwrap();
    {
        let data = vm.data().lock().unwrap();
        let c = 32;
        let eye: Vec<f32> = (0..c * c).map(|i| if i / c == i % c { 1.0 } else { 0.0 }).collect();
        data["probe.0.weight"].set(&Tensor::from_vec(eye, (c, c), &dev).unwrap()).unwrap();
        data["probe.0.bias"].set(&Tensor::zeros(c, DType::F32, &dev).unwrap()).unwrap();
        // class 3 scores sum(relu(x)); every other class 0
        let w: Vec<f32> = (0..cfg.num_classes * c).map(|i| if i / c == 3 { 1.0 } else { 0.0 }).collect();
        data["probe.2.weight"].set(&Tensor::from_vec(w, (cfg.num_classes, c), &dev).unwrap()).unwrap();
        data["probe.2.bias"].set(&Tensor::zeros(cfg.num_classes, DType::F32, &dev).unwrap()).unwrap();
    }
    // sample 0: cell (row 5, col 2) = 42 strongest, then cell 7; sample 1: all equal
    let mut v = vec![0f32; 2 * 32 * 64];
    for ch in 0..32 {
        v[ch * 64 + 42] = 2.0;
        v[ch * 64 + 7] = 1.0;
    }
    let bev = Tensor::from_vec(v, (2, 32, 8, 8), &dev).unwrap();
    let (rows, xy) = head.proposals(&aux, &bev).unwrap();
    let rows: Vec<u32> = rows.to_vec1().unwrap();
    assert_eq!(rows.len(), 48);
    assert_eq!(&rows[..4], &[42, 7, 0, 1]);
    // sample 1: ties keep cell order, offset by 64 rows
    assert_eq!(&rows[24..27], &[64, 65, 66]);
    let xy: Vec<Vec<Vec<f32>>> = xy.to_vec3().unwrap();
    assert_eq!(xy[0][0], vec![2.5 / 8.0, 5.5 / 8.0]);
    assert_eq!(xy[0][1], vec![7.5 / 8.0, 0.5 / 8.0]);
    // the whole model trains and decodes with proposals
    let (m, _) = common::seeded_model(&cfg, 5);
    let inp = common::frame_input(&cfg, 1, (64, 96), 2, &dev);
    let t = vec![common::random_targets(5, 2, &dev)];
    let total: f32 = m.losses(&inp, &t).unwrap().total().unwrap().to_scalar().unwrap();
    assert!(total.is_finite());
    let dets = m.predict(&inp).unwrap();
    assert_eq!(dets.len(), 1);
    assert!(!dets[0].is_empty());
    // propose needs the head and enough cells
    cfg.num_query = 65;
    assert!(cfg.validate().unwrap_err().to_string().contains("num_query 65 exceeds the 64 BEV cells"));
    cfg.num_query = 24;
    cfg.aux_heatmap.enabled = false;
    assert!(cfg.validate().unwrap_err().to_string().contains("aux_heatmap.propose"));
}
