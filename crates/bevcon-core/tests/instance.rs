//! Instance Feature Contrast: pooling from BEV maps, matching, the loss against hand-computed
//! values, multi-layer weights.

mod fixtures;

use bevcon_core::bevcon::config::{InstanceConfig, LayerWeighting, PoolKind};
use bevcon_core::instance::{layer_weights, match_instances, pool_bev, BevFootprint, InstanceContrast};
use bevcon_core::rig::BevGrid;
use bevcon_core::view::{SceneRepr, ViewOutput};
use bevcon_layers::contrastive::{ContrastForm, Negatives};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use fixtures::{targets, uniform};

fn fp(sample: usize, cx: f64, cy: f64, length: f64, width: f64, yaw: f64) -> BevFootprint {
    BevFootprint { sample, cx, cy, length, width, yaw }
}

fn cfg(pool: PoolKind) -> InstanceConfig {
    InstanceConfig { pool, ..InstanceConfig::default() }
}

/// 8 x 8 cells, dx = 2 m, dy = 1 m (non-square on purpose).
fn grid8() -> BevGrid {
    BevGrid { x_min: -8.0, x_max: 8.0, y_min: -4.0, y_max: 4.0, h: 8, w: 8 }
}

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

#[test]
fn roi_align_pooling_of_a_cell_aligned_box_equals_the_mean_of_the_cells_inside() {
    let g = grid8();
    let (b, c) = (2, 3);
    let vals = uniform(7, b * c * g.h * g.w, -1.0, 1.0);
    let map = Tensor::from_vec(vals.clone(), (b, c, g.h, g.w), &Device::Cpu).unwrap();
    // Columns 2..6 (x in [-4, 4)), rows 1..5 (y in [-3, 1)): centre (0, -1), length 8 m along x
    // (yaw 0), width 4 m. With roi_size 2 and sampling_ratio 2 the samples are the 16 cell
    // centres, so the pooled value is their mean for any map.
    let boxes = [fp(1, 0.0, -1.0, 8.0, 4.0, 0.0), fp(0, 0.0, -1.0, 4.0, 8.0, std::f64::consts::FRAC_PI_2)];
    let got: Vec<Vec<f32>> = pool_bev(&map, &g, &boxes, &cfg(PoolKind::RoiAlign)).unwrap().to_vec2().unwrap();
    for (k, s) in [(0usize, 1usize), (1, 0)] {
        let want: Vec<f32> = (0..c)
            .map(|ch| {
                let mut acc = 0.0;
                for r in 1..5 {
                    for col in 2..6 {
                        acc += vals[((s * c + ch) * g.h + r) * g.w + col];
                    }
                }
                acc / 16.0
            })
            .collect();
        assert!(close(&got[k], &want, 1e-5), "box {k}: {:?} vs {want:?}", got[k]);
    }
}

#[test]
fn roi_align_pooling_of_a_constant_region_returns_the_constant() {
    let g = grid8();
    let mut vals = vec![0f32; g.h * g.w];
    for r in 2..7 {
        for col in 1..6 {
            vals[r * g.w + col] = 5.0;
        }
    }
    let map = Tensor::from_vec(vals, (1, 1, g.h, g.w), &Device::Cpu).unwrap();
    // A rotated box well inside the region (its enclosing rectangle too, with a margin).
    let got: Vec<Vec<f32>> = pool_bev(&map, &g, &[fp(0, -2.0, 0.5, 2.5, 1.0, 0.4)], &cfg(PoolKind::RoiAlign)).unwrap().to_vec2().unwrap();
    assert!((got[0][0] - 5.0).abs() < 1e-6, "{got:?}");
}

#[test]
fn metres_map_to_cells_as_bev_grid_says_row_y_col_x() {
    // 10 columns of 2 m over x in [-10, 10), 6 rows of 1 m over y in [-3, 3).
    let g = BevGrid { x_min: -10.0, x_max: 10.0, y_min: -3.0, y_max: 3.0, h: 6, w: 10 };
    let c = 2;
    let mut vals = vec![0f32; c * g.h * g.w];
    // Paint the 3 x 3 block around (row 4, col 7) with (3, -2).
    for r in 3..6 {
        for col in 6..9 {
            vals[r * g.w + col] = 3.0;
            vals[(g.h + r) * g.w + col] = -2.0;
        }
    }
    let map = Tensor::from_vec(vals, (1, c, g.h, g.w), &Device::Cpu).unwrap();
    // Cell (row 4, col 7) has its centre at x = -10 + 7.5 * 2 = 5, y = -3 + 4.5 * 1 = 1.5.
    let (col, row) = g.to_cell(5.0, 1.5);
    assert_eq!((col, row), (7.5, 4.5));
    let here = fp(0, 5.0, 1.5, 2.0, 1.0, 0.0);
    let transposed = fp(0, 1.5, 5.0, 2.0, 1.0, 0.0); // out of the grid's y range: reads nothing painted
    for pool in [PoolKind::RoiAlign, PoolKind::Center] {
        let got: Vec<Vec<f32>> = pool_bev(&map, &g, &[here, transposed], &cfg(pool)).unwrap().to_vec2().unwrap();
        assert!(close(&got[0], &[3.0, -2.0], 1e-6), "{pool:?}: {:?}", got[0]);
        assert!(close(&got[1], &[0.0, 0.0], 1e-6), "{pool:?}: {:?}", got[1]);
    }
}

#[test]
fn center_pooling_equals_bilinear_sampling_at_the_box_centre() {
    let g = grid8();
    let c = 2;
    let vals = uniform(3, c * g.h * g.w, -1.0, 1.0);
    let map = Tensor::from_vec(vals.clone(), (1, c, g.h, g.w), &Device::Cpu).unwrap();
    // x = 1.3 -> col 4.65 -> pixel 4.15; y = -0.7 -> row 3.3 -> pixel 2.8.
    let got: Vec<Vec<f32>> = pool_bev(&map, &g, &[fp(0, 1.3, -0.7, 3.0, 2.0, 0.9)], &cfg(PoolKind::Center)).unwrap().to_vec2().unwrap();
    let (px, py) = (4.15f32, 2.8f32);
    let (x0, y0) = (px.floor() as usize, py.floor() as usize);
    let (fx, fy) = (px - x0 as f32, py - y0 as f32);
    for ch in 0..c {
        let v = |r: usize, col: usize| vals[(ch * g.h + r) * g.w + col];
        let want = v(y0, x0) * (1.0 - fx) * (1.0 - fy) + v(y0, x0 + 1) * fx * (1.0 - fy) + v(y0 + 1, x0) * (1.0 - fx) * fy + v(y0 + 1, x0 + 1) * fx * fy;
        assert!((got[0][ch] - want).abs() < 1e-5, "channel {ch}: {} vs {want}", got[0][ch]);
    }
}

#[test]
fn rotated_roi_align_at_quarter_turn_equals_the_enclosing_axis_aligned_pooling() {
    let g = BevGrid { x_min: -8.0, x_max: 8.0, y_min: -8.0, y_max: 8.0, h: 8, w: 8 };
    let map = Tensor::from_vec(uniform(5, 3 * 64, -1.0, 1.0), (1, 3, 8, 8), &Device::Cpu).unwrap();
    let rotated = pool_bev(&map, &g, &[fp(0, 1.0, -2.0, 6.0, 3.0, std::f64::consts::FRAC_PI_2)], &cfg(PoolKind::RotatedRoiAlign)).unwrap();
    let aligned = pool_bev(&map, &g, &[fp(0, 1.0, -2.0, 3.0, 6.0, 0.0)], &cfg(PoolKind::RoiAlign)).unwrap();
    let (r, a): (Vec<Vec<f32>>, Vec<Vec<f32>>) = (rotated.to_vec2().unwrap(), aligned.to_vec2().unwrap());
    assert!(close(&r[0], &a[0], 1e-5), "{r:?} vs {a:?}");
    // At a general angle it differs from the enclosing rectangle.
    let r45 = pool_bev(&map, &g, &[fp(0, 1.0, -2.0, 6.0, 1.0, 0.6)], &cfg(PoolKind::RotatedRoiAlign)).unwrap().to_vec2::<f32>().unwrap();
    let a45 = pool_bev(&map, &g, &[fp(0, 1.0, -2.0, 6.0, 1.0, 0.6)], &cfg(PoolKind::RoiAlign)).unwrap().to_vec2::<f32>().unwrap();
    assert!(!close(&r45[0], &a45[0], 1e-4));
    // Non-square cells are refused for the rotated pooling.
    let err = pool_bev(&Tensor::zeros((1, 3, 8, 8), DType::F32, &Device::Cpu).unwrap(), &grid8(), &[fp(0, 0.0, 0.0, 1.0, 1.0, 0.0)], &cfg(PoolKind::RotatedRoiAlign));
    assert!(matches!(err, Err(bevcon_core::CoreError::Config { .. })));
}

#[test]
fn instances_are_matched_by_id_whatever_the_order_and_missing_ones_are_dropped() {
    let (a, b) = fixtures::pair_targets().unwrap();
    let p = match_instances(&a, &b).unwrap();
    let got: Vec<(usize, usize, usize, u64)> = p.iter().map(|p| (p.sample, p.online, p.target, p.instance_id)).collect();
    assert_eq!(got, vec![(0, 0, 1, 1), (0, 1, 2, 2), (0, 2, 0, 3), (1, 0, 2, 11), (1, 1, 1, 12), (1, 2, 0, 13)]);
    let dup = vec![targets(&[(1, 0.0, 0.0, 1.0, 1.0, 0.0), (1, 1.0, 1.0, 1.0, 1.0, 0.0)]).unwrap()];
    assert!(match_instances(&dup, &dup).is_err());
}

#[test]
fn multi_layer_weights_with_three_layers_are_4_2_1_for_paper_1_2_4_for_inverse_and_ones_for_uniform() {
    assert_eq!(layer_weights(LayerWeighting::Paper, 0.5, 3), vec![4.0, 2.0, 1.0]);
    assert_eq!(layer_weights(LayerWeighting::Inverse, 0.5, 3), vec![1.0, 2.0, 4.0]);
    assert_eq!(layer_weights(LayerWeighting::Uniform, 0.5, 3), vec![1.0, 1.0, 1.0]);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let m = InstanceContrast::new(&InstanceConfig::default(), 8, &[4; 3], vb.pp("a")).unwrap();
    assert_eq!((m.used_layers(), m.weights()), (&[0usize, 1, 2][..], &[4.0, 2.0, 1.0][..]));
    let last = InstanceContrast::new(&InstanceConfig { multi_layer: false, ..InstanceConfig::default() }, 8, &[4; 3], vb.pp("b")).unwrap();
    assert_eq!((last.used_layers(), last.weights()), (&[2usize][..], &[1.0][..]));
}

/// Issue 23: a dense representation whose layers differ in channels and resolution (a BEV
/// encoder's stages over the grid's extent) gets one projection head per layer of that layer's
/// width, and each layer is pooled on its own cells; one shared head over such layers is refused.
#[test]
fn layers_of_other_channels_and_resolution_are_pooled_on_their_own_cells() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let cfg = InstanceConfig { layer_weighting: LayerWeighting::Uniform, share_proj: false, ..InstanceConfig::default() };
    let m = InstanceContrast::new(&cfg, 4, &[5, 3], vb.pp("ins")).unwrap();
    let data = vm.data().lock().unwrap();
    assert_eq!(data["ins.proj.l0.fc1.weight"].dims(), &[5, 5]);
    assert_eq!(data["ins.proj.l1.fc1.weight"].dims(), &[3, 3]);
    drop(data);
    let shared = InstanceContrast::new(&InstanceConfig { share_proj: true, ..cfg.clone() }, 4, &[5, 3], vb.pp("shared"));
    assert!(shared.unwrap_err().to_string().contains("ins.share_proj"));
    // layer 0: 5 channels on 2 x 2 cells; layer 1: 3 channels on the 4 x 4 grid
    let rnd = |shape: &[usize], seed: u64| Tensor::from_vec(uniform(seed, shape.iter().product(), 0.0, 1.0), shape, &dev).unwrap();
    let coarse = rnd(&[2, 5, 2, 2], 1);
    let fine = rnd(&[2, 3, 4, 4], 2);
    let grid = hand_grid();
    let view = |a: &Tensor, b: &Tensor| ViewOutput::dense(vec![a.clone(), b.clone()], grid);
    let t = vec![targets(&[(1, 1.0, 0.5, 1.0, 1.0, 0.0), (2, 7.0, 3.5, 1.0, 1.0, 0.0)]).unwrap(), targets(&[(3, 3.0, 1.5, 1.0, 1.0, 0.0), (4, 5.0, 2.5, 1.0, 1.0, 0.0)]).unwrap()];
    let out = m.forward(&view(&coarse, &fine), &view(&coarse, &fine), &t, &t).unwrap();
    assert_eq!(out.layers.len(), 2);
    assert!(out.layers.iter().all(|l| fixtures::scalar(&l.loss).is_finite()));
    // the coarse layer's pooling is pool_bev on the 2 x 2 grid of the same extent
    let g2 = BevGrid { h: 2, w: 2, ..grid };
    let fps = BevFootprint::of_targets(&t).unwrap();
    let a = pool_bev(&coarse, &g2, &[fps[0][0]], &cfg).unwrap();
    let b = pool_bev(&coarse, &g2, &[fps[0][1]], &cfg).unwrap();
    assert_ne!(a.to_vec2::<f32>().unwrap(), b.to_vec2::<f32>().unwrap(), "two boxes in different coarse cells");
    // a layer whose channels differ from the declared ones is refused, naming the layer
    let wrong = rnd(&[2, 4, 2, 2], 3);
    let e = m.forward(&view(&wrong, &fine), &view(&wrong, &fine), &t, &t).unwrap_err().to_string();
    assert!(e.contains("DenseBev layer 0"), "{e}");
}

// ---- the loss against hand-computed values ---------------------------------------------------

/// Grid 4 x 4 with dx = 2, dy = 1 over [0, 8) x [0, 4); features painted at cells.
fn hand_grid() -> BevGrid {
    BevGrid { x_min: 0.0, x_max: 8.0, y_min: 0.0, y_max: 4.0, h: 4, w: 4 }
}

/// The metric centre of cell (row, col) of `hand_grid`.
fn centre(row: usize, col: usize) -> (f32, f32) {
    ((col as f32 + 0.5) * 2.0, row as f32 + 0.5)
}

/// A `[B, 3, 4, 4]` map with `feats[s][k]` painted at `cells[s][k]`.
fn painted(cells: &[Vec<(usize, usize)>], feats: &[Vec<[f32; 3]>]) -> Var {
    let g = hand_grid();
    let b = cells.len();
    let mut v = vec![0f32; b * 3 * g.h * g.w];
    for s in 0..b {
        for (&(r, col), f) in cells[s].iter().zip(&feats[s]) {
            for ch in 0..3 {
                v[((s * 3 + ch) * g.h + r) * g.w + col] = f[ch];
            }
        }
    }
    Var::from_tensor(&Tensor::from_vec(v, (b, 3, g.h, g.w), &Device::Cpu).unwrap()).unwrap()
}

fn dense(map: &Var) -> ViewOutput {
    ViewOutput::dense(vec![map.as_tensor().clone()], hand_grid())
}

/// An InstanceContrast on 1 layer, C = 3, with an identity projection head (features >= 0, so
/// the ReLU is the identity too).
fn identity_module(cfg: InstanceConfig) -> InstanceContrast {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let m = InstanceContrast::new(&cfg, 3, &[3], vb.pp("ins")).unwrap();
    let eye = Tensor::eye(3, DType::F32, &Device::Cpu).unwrap();
    let zero = Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap();
    let mut vm = vm;
    for (n, t) in [("ins.proj.fc1.weight", &eye), ("ins.proj.fc2.weight", &eye), ("ins.proj.fc1.bias", &zero), ("ins.proj.fc2.bias", &zero)] {
        vm.set_one(n, t).unwrap();
    }
    m
}

fn norm(v: &[f32; 3]) -> [f64; 3] {
    let n = v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    [v[0] as f64 / n, v[1] as f64 / n, v[2] as f64 / n]
}

/// Hand computation: `s_ij = f_i . f'_j / tau`; paper: `-s_ii + log sum_{j != i} exp(s_ij)`;
/// infonce: `-s_ii + log sum_j exp(s_ij)` averaged over rows and columns. `groups` lists the
/// rows allowed as negatives of each other (frames), rows with no negative skipped.
fn hand_loss(fa: &[[f32; 3]], fb: &[[f32; 3]], groups: &[usize], tau: f64, infonce: bool) -> f64 {
    let n = fa.len();
    let za: Vec<[f64; 3]> = fa.iter().map(norm).collect();
    let zb: Vec<[f64; 3]> = fb.iter().map(norm).collect();
    let s = |i: usize, j: usize| (0..3).map(|k| za[i][k] * zb[j][k]).sum::<f64>() / tau;
    let dir = |s: &dyn Fn(usize, usize) -> f64| {
        let mut tot = 0.0;
        let mut cnt = 0;
        for i in 0..n {
            let negs: Vec<usize> = (0..n).filter(|&j| j != i && groups[j] == groups[i]).collect();
            if negs.is_empty() {
                continue;
            }
            let mut den: f64 = negs.iter().map(|&j| s(i, j).exp()).sum();
            if infonce {
                den += s(i, i).exp();
            }
            tot += -s(i, i) + den.ln();
            cnt += 1;
        }
        tot / cnt as f64
    };
    if infonce {
        (dir(&s) + dir(&|i, j| s(j, i))) / 2.0
    } else {
        dir(&s)
    }
}

const FA: [[f32; 3]; 3] = [[1.0, 2.0, 0.0], [0.0, 1.0, 1.0], [2.0, 0.0, 1.0]];
const FB: [[f32; 3]; 3] = [[1.0, 1.0, 0.0], [0.0, 2.0, 1.0], [1.0, 0.0, 2.0]];

/// One sample: ids 10, 20, 30 at cells in view a; in view b the order is 30, 99 (absent in a),
/// 10, 20 and the positions differ.
fn three_instance_views() -> (Var, Var, Vec<bevcon_core::targets::BoxTargets>, Vec<bevcon_core::targets::BoxTargets>) {
    let cells_a = vec![(0, 0), (1, 2), (3, 3)];
    let cells_b = vec![(2, 1), (0, 3), (1, 0), (3, 2)];
    let feats_b = vec![FB[2], [5.0, 5.0, 5.0], FB[0], FB[1]];
    let ma = painted(std::slice::from_ref(&cells_a), &[FA.to_vec()]);
    let mb = painted(std::slice::from_ref(&cells_b), &[feats_b]);
    let bx = |(r, c): (usize, usize), id: u64| {
        let (x, y) = centre(r, c);
        (id, x, y, 1.0, 1.0, 0.0)
    };
    let ta = vec![targets(&[bx(cells_a[0], 10), bx(cells_a[1], 20), bx(cells_a[2], 30)]).unwrap()];
    let tb = vec![targets(&[bx(cells_b[0], 30), bx(cells_b[1], 99), bx(cells_b[2], 10), bx(cells_b[3], 20)]).unwrap()];
    (ma, mb, ta, tb)
}

#[test]
fn paper_loss_of_three_instances_matches_the_hand_computation() {
    let (ma, mb, ta, tb) = three_instance_views();
    let m = identity_module(InstanceConfig { pool: PoolKind::Center, tau: 0.2, ..InstanceConfig::default() });
    let out = m.forward(&dense(&ma), &dense(&mb), &ta, &tb).unwrap();
    assert_eq!(out.pairs, 3);
    let want = hand_loss(&FA, &FB, &[0, 0, 0], 0.2, false);
    let got = fixtures::scalar(&out.total);
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
}

#[test]
fn infonce_loss_of_three_instances_matches_the_hand_computation() {
    let (ma, mb, ta, tb) = three_instance_views();
    let m = identity_module(InstanceConfig { pool: PoolKind::Center, tau: 0.5, loss: ContrastForm::Infonce, ..InstanceConfig::default() });
    let out = m.forward(&dense(&ma), &dense(&mb), &ta, &tb).unwrap();
    let want = hand_loss(&FA, &FB, &[0, 0, 0], 0.5, true);
    let got = fixtures::scalar(&out.total);
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
}

#[test]
fn frame_negatives_ignore_other_samples_and_batch_negatives_use_them() {
    // Sample 0: 2 instances; sample 1: 1 instance.
    let cells = vec![vec![(0, 0), (2, 2)], vec![(1, 1)]];
    let feats_a = vec![vec![FA[0], FA[1]], vec![FA[2]]];
    let feats_b = vec![vec![FB[0], FB[1]], vec![FB[2]]];
    let (ma, mb) = (painted(&cells, &feats_a), painted(&cells, &feats_b));
    let bx = |(r, c): (usize, usize), id: u64| {
        let (x, y) = centre(r, c);
        (id, x, y, 1.0, 1.0, 0.0)
    };
    let t = vec![targets(&[bx(cells[0][0], 1), bx(cells[0][1], 2)]).unwrap(), targets(&[bx(cells[1][0], 3)]).unwrap()];
    for (neg, groups) in [(Negatives::Frame, [0usize, 0, 1]), (Negatives::Batch, [0, 0, 0])] {
        let m = identity_module(InstanceConfig { pool: PoolKind::Center, negatives: neg, ..InstanceConfig::default() });
        let got = fixtures::scalar(&m.forward(&dense(&ma), &dense(&mb), &t, &t).unwrap().total);
        let want = hand_loss(&FA, &FB, &groups, 0.2, false);
        assert!((got - want).abs() < 1e-5, "{neg:?}: {got} vs {want}");
    }
}

#[test]
fn frames_with_fewer_than_two_instances_give_a_zero_that_backpropagates() {
    let m = identity_module(InstanceConfig { pool: PoolKind::RoiAlign, ..InstanceConfig::default() });
    let cells = vec![vec![(1, 1)]];
    let ma = painted(&cells, &[vec![FA[0]]]);
    let mb = painted(&cells, &[vec![FB[0]]]);
    let (x, y) = centre(1, 1);
    let one = vec![targets(&[(7, x, y, 2.0, 1.0, 0.0)]).unwrap()];
    let none_a = vec![targets(&[]).unwrap()];
    let other = vec![targets(&[(8, x, y, 2.0, 1.0, 0.0)]).unwrap()];
    for (name, ta, tb) in [("one instance", &one, &one), ("no box", &none_a, &none_a), ("no common id", &one, &other)] {
        let out = m.forward(&dense(&ma), &dense(&mb), ta, tb).unwrap();
        let v = fixtures::scalar(&out.total);
        assert_eq!(v, 0.0, "{name}");
        let grads = out.total.backward().unwrap();
        let g = grads.get(ma.as_tensor()).unwrap_or_else(|| panic!("{name}: the zero loss lost its graph"));
        assert!(g.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|x| *x == 0.0), "{name}");
    }
}

#[test]
fn layer_losses_are_weighted_and_summed_and_each_layer_is_pooled_from_its_own_map() {
    let (ma, mb, ta, tb) = three_instance_views();
    // Three layers: the hand features, the same scaled by 2 (same loss: features are normalised),
    // and a map with the views swapped (a different loss).
    let la = vec![ma.as_tensor().clone(), (ma.as_tensor() * 2.0).unwrap(), mb.as_tensor().clone()];
    let lb = vec![mb.as_tensor().clone(), (mb.as_tensor() * 2.0).unwrap(), ma.as_tensor().clone()];
    let va = ViewOutput::dense(la, hand_grid());
    let vb_ = ViewOutput::dense(lb, hand_grid());
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let m = InstanceContrast::new(&InstanceConfig { pool: PoolKind::Center, ..InstanceConfig::default() }, 3, &[3; 3], vb.pp("ins")).unwrap();
    let mut vm = vm;
    let eye = Tensor::eye(3, DType::F32, &Device::Cpu).unwrap();
    let zero = Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap();
    for (n, t) in [("ins.proj.fc1.weight", &eye), ("ins.proj.fc2.weight", &eye), ("ins.proj.fc1.bias", &zero), ("ins.proj.fc2.bias", &zero)] {
        vm.set_one(n, t).unwrap();
    }
    let out = m.forward(&va, &vb_, &ta, &tb).unwrap();
    let l0 = hand_loss(&FA, &FB, &[0, 0, 0], 0.2, false);
    // Layer 2 pools view a's boxes from map b's cells: zeros there except where b painted, so
    // compare against the module's own value for that layer, but check layers 0 and 1 by hand.
    let per: Vec<f64> = out.layers.iter().map(|l| fixtures::scalar(&l.loss)).collect();
    assert!((per[0] - l0).abs() < 1e-5 && (per[1] - l0).abs() < 1e-5, "{per:?} vs {l0}");
    assert!((per[2] - l0).abs() > 1e-3, "layer 2 must be pooled from its own map: {per:?}");
    let want = 4.0 * per[0] + 2.0 * per[1] + per[2];
    assert!((fixtures::scalar(&out.total) - want).abs() < 1e-5);
}

#[test]
fn sparse_families_contrast_their_probe_features_matched_by_id() {
    use bevcon_core::view::SparseInstances;
    let (_, _, ta, tb) = three_instance_views();
    // Probe features in each view's own box order: view b is (30, 99, 10, 20).
    let pa = Tensor::new(&FA, &Device::Cpu).unwrap();
    let pb = Tensor::new(&[FB[2], [5.0, 5.0, 5.0], FB[0], FB[1]], &Device::Cpu).unwrap();
    let sparse = |p: &Tensor| ViewOutput {
        repr: SceneRepr::Sparse(SparseInstances { features: vec![Tensor::zeros((1, 4, 3), DType::F32, &Device::Cpu).unwrap()], anchors: vec![Tensor::zeros((1, 4, 11), DType::F32, &Device::Cpu).unwrap()] }),
        probe_features: Some(vec![vec![p.clone()]]),
        aux: Vec::new(),
    };
    let m = identity_module(InstanceConfig::default());
    let out = m.forward(&sparse(&pa), &sparse(&pb), &ta, &tb).unwrap();
    let want = hand_loss(&FA, &FB, &[0, 0, 0], 0.2, false);
    assert!((fixtures::scalar(&out.total) - want).abs() < 1e-5);
    // Without probe features the contract is broken.
    let mut bare = sparse(&pa);
    bare.probe_features = None;
    assert!(matches!(m.forward(&bare, &sparse(&pb), &ta, &tb), Err(bevcon_core::CoreError::Contract(_))));
}

// ---- issue 22: the sampling defects ----------------------------------------------------------

/// `hand_loss` (paper form, one frame) with some pairs of rows not negatives of each other.
fn hand_loss_masked(fa: &[[f32; 3]], fb: &[[f32; 3]], tau: f64, excluded: &[(usize, usize)]) -> f64 {
    let n = fa.len();
    let za: Vec<[f64; 3]> = fa.iter().map(norm).collect();
    let zb: Vec<[f64; 3]> = fb.iter().map(norm).collect();
    let s = |i: usize, j: usize| (0..3).map(|k| za[i][k] * zb[j][k]).sum::<f64>() / tau;
    let ex = |i: usize, j: usize| excluded.contains(&(i, j)) || excluded.contains(&(j, i));
    let (mut tot, mut cnt) = (0.0, 0);
    for i in 0..n {
        let negs: Vec<usize> = (0..n).filter(|&j| j != i && !ex(i, j)).collect();
        if negs.is_empty() {
            continue;
        }
        tot += -s(i, i) + negs.iter().map(|&j| s(i, j).exp()).sum::<f64>().ln();
        cnt += 1;
    }
    tot / cnt as f64
}

#[test]
fn boxes_whose_pooled_region_is_outside_the_grid_are_not_contrasted_issue_22() {
    use bevcon_core::bevcon::config::InGridRule;
    let g = hand_grid(); // [0, 8) x [0, 4), cells 2 m x 1 m
    // The footprint test: inside, straddling the edge (centre inside), beyond the grid.
    let inside = fp(0, 3.0, 1.5, 1.0, 1.0, 0.0);
    let straddle = fp(0, 7.5, 1.5, 2.0, 1.0, 0.0); // x in [6.5, 8.5]
    let beyond = fp(0, 9.0, 1.5, 1.0, 1.0, 0.0);
    for (b, region, center) in [(inside, true, true), (straddle, false, true), (beyond, false, false)] {
        assert_eq!(b.in_grid(&g, PoolKind::RoiAlign, InGridRule::Region), region, "{b:?}");
        assert_eq!(b.in_grid(&g, PoolKind::RoiAlign, InGridRule::Center), center, "{b:?}");
        assert!(b.in_grid(&g, PoolKind::RoiAlign, InGridRule::Any));
        // centre pooling's region is its centre point
        assert_eq!(b.in_grid(&g, PoolKind::Center, InGridRule::Region), center, "{b:?}");
    }
    // The three hand instances plus id 40 beyond the grid in both views (it pools zeros there).
    let (ma, mb, mut ta, mut tb) = three_instance_views();
    let add = |t: &bevcon_core::targets::BoxTargets, extra: (u64, f32, f32, f32, f32, f32)| {
        let rows: Vec<Vec<f32>> = t.boxes.to_vec2().unwrap();
        let mut list: Vec<(u64, f32, f32, f32, f32, f32)> = rows.iter().zip(&t.instance_ids).map(|(r, &id)| (id, r[0], r[1], r[3], r[4], r[6])).collect();
        list.push(extra);
        targets(&list).unwrap()
    };
    ta[0] = add(&ta[0], (40, 9.5, 2.0, 1.0, 1.0, 0.0));
    tb[0] = add(&tb[0], (40, 9.0, 3.0, 1.0, 1.0, 0.0));
    let m = identity_module(InstanceConfig { pool: PoolKind::Center, ..InstanceConfig::default() });
    let out = m.forward(&dense(&ma), &dense(&mb), &ta, &tb).unwrap();
    assert_eq!((out.pairs, out.out_of_grid), (3, 1));
    let want = hand_loss(&FA, &FB, &[0, 0, 0], 0.2, false);
    assert!((fixtures::scalar(&out.total) - want).abs() < 1e-5, "{} vs {want}", fixtures::scalar(&out.total));
    // The defect, kept as `in_grid: any`: the unseen object is contrasted with a zero feature.
    let old = identity_module(InstanceConfig { pool: PoolKind::Center, in_grid: InGridRule::Any, ..InstanceConfig::default() });
    let out_old = old.forward(&dense(&ma), &dense(&mb), &ta, &tb).unwrap();
    assert_eq!((out_old.pairs, out_old.out_of_grid), (4, 0));
    assert!((fixtures::scalar(&out_old.total) - want).abs() > 1e-4);
    // Out in one view only is out.
    let mut tb_in = tb.clone();
    tb_in[0] = add(&three_instance_views().3[0], (40, 3.0, 2.5, 1.0, 1.0, 0.0));
    assert_eq!(m.forward(&dense(&ma), &dense(&mb), &ta, &tb_in).unwrap().out_of_grid, 1);
}

#[test]
fn objects_closer_than_one_cell_are_masked_or_merged_not_pushed_apart_issue_22() {
    use bevcon_core::bevcon::config::NearRule;
    // Ids 10, 20, 30: 10 at cell (0, 0), 20 at cell (1, 0), 1 m away (a cell is 2 m x 1 m, so
    // "one cell" is 2 m), 30 far.
    let cells = vec![(0, 0), (1, 0), (3, 3)];
    let ma = painted(std::slice::from_ref(&cells), &[FA.to_vec()]);
    let mb = painted(std::slice::from_ref(&cells), &[FB.to_vec()]);
    let bx = |(r, c): (usize, usize), id: u64| {
        let (x, y) = centre(r, c);
        (id, x, y, 1.0, 1.0, 0.0)
    };
    let t = vec![targets(&[bx(cells[0], 10), bx(cells[1], 20), bx(cells[2], 30)]).unwrap()];
    let run = |near: NearRule, d: Option<f64>| {
        let m = identity_module(InstanceConfig { pool: PoolKind::Center, near, near_distance: d, ..InstanceConfig::default() });
        let out = m.forward(&dense(&ma), &dense(&mb), &t, &t).unwrap();
        (fixtures::scalar(&out.total), out.pairs, out.near)
    };
    // mask: rows 0 and 1 are not each other's negatives
    let (l, pairs, near) = run(NearRule::Mask, None);
    assert_eq!((pairs, near), (3, 2));
    let want = hand_loss_masked(&FA, &FB, 0.2, &[(0, 1)]);
    assert!((l - want).abs() < 1e-5, "{l} vs {want}");
    // keep: the old behaviour, every other object is a negative
    let (l_keep, _, near_keep) = run(NearRule::Keep, None);
    assert_eq!(near_keep, 0);
    assert!((l_keep - hand_loss(&FA, &FB, &[0, 0, 0], 0.2, false)).abs() < 1e-5);
    assert!((l_keep - want).abs() > 1e-4);
    // merge: 20 joins 10, two objects remain
    let (l_merge, pairs, merged) = run(NearRule::Merge, None);
    assert_eq!((pairs, merged), (2, 1));
    let want_merge = hand_loss(&[FA[0], FA[2]], &[FB[0], FB[2]], &[0, 0], 0.2, false);
    assert!((l_merge - want_merge).abs() < 1e-5, "{l_merge} vs {want_merge}");
    // an explicit distance under 1 m makes nothing near
    let (l_small, _, near_small) = run(NearRule::Mask, Some(0.5));
    assert_eq!(near_small, 0);
    assert!((l_small - l_keep).abs() < 1e-9);
    let bad = InstanceConfig { near_distance: Some(-1.0), ..InstanceConfig::default() };
    assert!(matches!(bad.validate(), Err(bevcon_core::CoreError::Config { key, .. }) if key == "ins.near_distance"));
}
