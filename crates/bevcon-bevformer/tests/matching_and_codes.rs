//! The Hungarian matcher against brute force, the box code round trip, and decoding.

mod common;

use bevcon_bevformer::assign::{solve_min, HungarianAssigner};
use bevcon_bevformer::box_code::{decode_box, encode_box};
use bevcon_bevformer::config::LossConfig;
use bevcon_bevformer::head::HeadOutputs;
use bevcon_bevformer::{BevFormerConfig, BevFormerHead};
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
    let a = HungarianAssigner::from_config(&LossConfig::default());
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
fn decode_takes_the_top_scores_undoes_the_code_and_filters_the_centre_range() {
    let cfg = BevFormerConfig { num_query: 4, decoder: bevcon_bevformer::config::DecoderConfig { num_layers: 1, ..Default::default() }, decode: bevcon_bevformer::config::DecodeConfig { max_num: 3, ..Default::default() }, ..BevFormerConfig::tiny() };
    let vm = VarMap::new();
    let head = BevFormerHead::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("pts_bbox_head")).unwrap();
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
