//! Perspective Regional Contrast: matching, scale-aware shrinking, pooling on image levels, the
//! mean over levels.

mod fixtures;

use bevcon_core::bevcon::config::PerspectiveConfig;
use bevcon_core::perspective::{match_regions, pool_regions, shrink_rect, PerspectiveContrast};
use bevcon_core::view::ImageFeatures;
use bevcon_layers::contrastive::{contrastive_loss, l2_normalize};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use fixtures::{b2, pair_boxes2d, scalar, uniform};

#[test]
fn boxes_visible_in_only_one_view_are_excluded() {
    let (a, b) = pair_boxes2d();
    let p = match_regions(&a, &b).unwrap();
    let keys: Vec<(usize, usize, u64)> = p.iter().map(|p| (p.sample, p.camera, p.instance_id)).collect();
    // (0, 1, 1) is only in view a; (1, 0, 12) only in view b (object 12 is in both views, but
    // in camera 0 only in b).
    assert_eq!(keys, vec![(0, 0, 1), (0, 0, 2), (0, 1, 3), (1, 0, 11), (1, 1, 12), (1, 1, 13)]);
    assert_eq!(p[0].online, [1.0, 1.0, 9.0, 9.0]);
    assert_eq!(p[0].target, [2.0, 1.0, 10.0, 9.0]);
    assert!(match_regions(&[b2(0, 0, 1, [0.0; 4]), b2(0, 0, 1, [1.0; 4])], &[]).is_err());
}

#[test]
fn shrinking_scales_width_and_height_about_the_centre_by_gamma() {
    assert_eq!(shrink_rect([10.0, 20.0, 30.0, 60.0], 0.6), [14.0, 28.0, 26.0, 52.0]);
    assert_eq!(shrink_rect([10.0, 20.0, 30.0, 60.0], 1.0), [10.0, 20.0, 30.0, 60.0]);
    assert_eq!(shrink_rect([-4.0, 0.0, 4.0, 2.0], 0.5), [-2.0, 0.5, 2.0, 1.5]);
}

#[test]
fn region_pooling_uses_the_level_stride_and_the_sample_camera_entry() {
    // [B = 2, N = 3, C = 1, 16, 16]; only entry (sample 1, camera 2) holds a ramp value = x.
    let (b, n, h, w) = (2, 3, 16, 16);
    let mut v = vec![0f32; b * n * h * w];
    let e = 3 + 2;
    for y in 0..h {
        for x in 0..w {
            v[(e * h + y) * w + x] = x as f32;
        }
    }
    let level = Tensor::from_vec(v, (b, n, 1, h, w), &Device::Cpu).unwrap();
    // Pixels x in [8, 24] at stride 4 -> feature x in [1.5, 5.5] (aligned): the mean of a linear
    // ramp is its centre, 3.5.
    let rect = [8.0, 8.0, 24.0, 40.0];
    let got: Vec<Vec<f32>> = pool_regions(&level, 4, &[(1, 2, rect), (0, 2, rect), (1, 1, rect)], 2, 2).unwrap().to_vec2().unwrap();
    assert!((got[0][0] - 3.5).abs() < 1e-5, "{got:?}");
    assert_eq!((got[1][0], got[2][0]), (0.0, 0.0));
    assert!(pool_regions(&level, 4, &[(2, 0, rect)], 2, 2).is_err());
}

/// Random 2-level features `[2, 2, 4, 8, 8]` (stride 2) and `[2, 2, 4, 4, 4]` (stride 4).
fn features(seed: u64) -> ImageFeatures {
    let l0 = Tensor::from_vec(uniform(seed, 2 * 2 * 4 * 64, -1.0, 1.0), (2, 2, 4, 8, 8), &Device::Cpu).unwrap();
    let l1 = Tensor::from_vec(uniform(seed + 1, 2 * 2 * 4 * 16, -1.0, 1.0), (2, 2, 4, 4, 4), &Device::Cpu).unwrap();
    ImageFeatures { levels: vec![l0, l1], strides: vec![2, 4] }
}

/// The per-level loss computed piece by piece from the public building blocks.
fn by_hand(m: &PerspectiveContrast, k: usize, level: usize, fa: &ImageFeatures, fb: &ImageFeatures, scale: f64) -> f64 {
    let (a, b) = pair_boxes2d();
    let pairs = match_regions(&a, &b).unwrap();
    let ra: Vec<_> = pairs.iter().map(|p| (p.sample, p.camera, shrink_rect(p.online, scale))).collect();
    let rb: Vec<_> = pairs.iter().map(|p| (p.sample, p.camera, shrink_rect(p.target, scale))).collect();
    let ids: Vec<u32> = pairs.iter().map(|p| p.sample as u32).collect();
    let s = fa.strides[level];
    let head = m.head(k).unwrap();
    let za = l2_normalize(&head.forward(&pool_regions(&fa.levels[level], s, &ra, 2, 2).unwrap()).unwrap(), 1e-12).unwrap();
    let zb = l2_normalize(&head.forward(&pool_regions(&fb.levels[level], s, &rb, 2, 2).unwrap()).unwrap(), 1e-12).unwrap();
    scalar(&contrastive_loss(&za, &zb, &ids, &m.config().contrastive()).unwrap())
}

fn module(cfg: &PerspectiveConfig, prefix: &str) -> PerspectiveContrast {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    PerspectiveContrast::new(cfg, 16, &[4, 4], vb.pp(prefix)).unwrap()
}

#[test]
fn the_loss_is_the_mean_over_levels_of_the_contrast_of_gamma_shrunk_boxes() {
    let (fa, fb) = (features(1), features(9));
    let (a, b) = pair_boxes2d();
    let cfg = PerspectiveConfig::default();
    let m = module(&cfg, "pers");
    assert_eq!(m.levels(), &[0, 1]);
    let out = m.forward(&fa, &fb, &a, &b).unwrap();
    assert_eq!(out.pairs, 6);
    let l0 = by_hand(&m, 0, 0, &fa, &fb, 0.6);
    let l1 = by_hand(&m, 1, 1, &fa, &fb, 0.6);
    let per: Vec<f64> = out.levels.iter().map(|(_, t)| scalar(t)).collect();
    assert!((per[0] - l0).abs() < 1e-5 && (per[1] - l1).abs() < 1e-5, "{per:?} vs {l0}, {l1}");
    assert!((scalar(&out.total) - (l0 + l1) / 2.0).abs() < 1e-5);
    // The unshrunk boxes give another value (the shrink is applied, and only when asked).
    let u0 = by_hand(&m, 0, 0, &fa, &fb, 1.0);
    assert!((u0 - l0).abs() > 1e-4);
}

#[test]
fn scale_aware_off_pools_the_unshrunk_boxes_and_levels_selects_levels() {
    let (fa, fb) = (features(3), features(4));
    let (a, b) = pair_boxes2d();
    let cfg = PerspectiveConfig { scale_aware: false, levels: Some(vec![1]), ..PerspectiveConfig::default() };
    let m = module(&cfg, "pers");
    assert_eq!(m.levels(), &[1]);
    let out = m.forward(&fa, &fb, &a, &b).unwrap();
    assert_eq!(out.levels.len(), 1);
    assert_eq!(out.levels[0].0, 1);
    let want = by_hand(&m, 0, 1, &fa, &fb, 1.0);
    assert!((scalar(&out.total) - want).abs() < 1e-5);
    // A level the neck does not have is a config error.
    let bad = PerspectiveConfig { levels: Some(vec![2]), ..PerspectiveConfig::default() };
    let vm = VarMap::new();
    let r = PerspectiveContrast::new(&bad, 16, &[4, 4], VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu));
    assert!(matches!(r, Err(bevcon_core::CoreError::Config { .. })));
}

#[test]
fn no_common_region_gives_a_zero_that_backpropagates_to_the_online_features() {
    let fa = features(5);
    let v = Var::from_tensor(&fa.levels[0]).unwrap();
    let fa = ImageFeatures { levels: vec![v.as_tensor().clone(), fa.levels[1].clone()], strides: fa.strides.clone() };
    let fb = features(6);
    let m = module(&PerspectiveConfig::default(), "pers");
    let a = vec![b2(0, 0, 1, [0.0, 0.0, 8.0, 8.0])];
    let b = vec![b2(0, 1, 1, [0.0, 0.0, 8.0, 8.0])];
    let out = m.forward(&fa, &fb, &a, &b).unwrap();
    assert_eq!((out.pairs, scalar(&out.total)), (0, 0.0));
    let g = out.total.backward().unwrap();
    let gv = g.get(v.as_tensor()).expect("the zero keeps the graph");
    assert_eq!(fixtures::max_abs(gv), 0.0);
}
