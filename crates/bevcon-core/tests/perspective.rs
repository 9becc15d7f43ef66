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

/// The module with seeded weights (the same for every call: tests compare two modules' losses
/// on the same features).
fn module(cfg: &PerspectiveConfig, prefix: &str) -> PerspectiveContrast {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let m = PerspectiveContrast::new(cfg, 16, &[4, 4], vb.pp(prefix)).unwrap();
    fixtures::seed_varmap(&vm, 5);
    m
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

// ---- issue 22: the sampling defects ----------------------------------------------------------

/// The mean over the two levels of the contrast of given regions, computed from the public
/// building blocks with `m`'s heads (frame ids all 0; `mask` drops those false negatives).
fn two_level_loss(m: &PerspectiveContrast, fa: &ImageFeatures, fb: &ImageFeatures, ra: &[(usize, usize, [f32; 4])], rb: &[(usize, usize, [f32; 4])], mask: Option<&bevcon_layers::contrastive::NotNegatives>) -> f64 {
    let frames = vec![0u32; ra.len()];
    let mut tot = 0.0;
    for (k, lvl) in [0usize, 1].into_iter().enumerate() {
        let s = fa.strides[lvl];
        let head = m.head(k).unwrap();
        let za = l2_normalize(&head.forward(&pool_regions(&fa.levels[lvl], s, ra, 2, 2).unwrap()).unwrap(), 1e-12).unwrap();
        let zb = l2_normalize(&head.forward(&pool_regions(&fb.levels[lvl], s, rb, 2, 2).unwrap()).unwrap(), 1e-12).unwrap();
        tot += scalar(&bevcon_layers::contrastive::contrastive_loss_masked(&za, &zb, &frames, mask, &m.config().contrastive()).unwrap());
    }
    tot / 2.0
}

fn b2f(sample: usize, camera: usize, id: u64, rect: [f32; 4], full: [f32; 4]) -> bevcon_core::targets::Box2d {
    bevcon_core::targets::Box2d { sample, camera, instance_id: id, rect, full }
}

#[test]
fn a_truncated_region_is_shrunk_about_the_projected_centre_then_clipped_issue_22() {
    use bevcon_core::bevcon::config::ShrinkCenter;
    use bevcon_core::perspective::pooled_region;
    // The object spans x in [-40, 40] but the image starts at 0: the visible box is [0, 40].
    let (rect, full) = ([0.0, 10.0, 40.0, 30.0], [-40.0, 10.0, 40.0, 30.0]);
    // Projected: shrink [-40, 40] about 0 by 0.6 -> [-24, 24], clipped -> [0, 24].
    assert_eq!(pooled_region(rect, full, 0.6, ShrinkCenter::Projected), Some([0.0, 14.0, 24.0, 26.0]));
    // Clipped (the defect): shrink [0, 40] about 20 -> [8, 32], a part of the object the
    // projected region does not cover.
    assert_eq!(pooled_region(rect, full, 0.6, ShrinkCenter::Clipped), Some([8.0, 14.0, 32.0, 26.0]));
    // An object wholly in view pools the same region either way.
    let inside = [4.0, 4.0, 14.0, 12.0];
    assert_eq!(pooled_region(inside, inside, 0.6, ShrinkCenter::Projected), Some(shrink_rect(inside, 0.6)));
    // A shrunk core that lies outside the image leaves nothing to pool.
    assert_eq!(pooled_region([0.0, 0.0, 5.0, 10.0], [-100.0, 0.0, 5.0, 10.0], 0.6, ShrinkCenter::Projected), None);

    // In the module: view a sees the object whole, view b cut in half at the left edge. The
    // pooled regions follow the projected box in both views.
    let (fa, fb) = (features(21), features(22));
    let m = module(&PerspectiveConfig { max_visibility_gap: 1.0, ..PerspectiveConfig::default() }, "pers");
    let a = vec![b2(0, 0, 1, [2.0, 2.0, 10.0, 10.0]), b2(0, 0, 2, [8.0, 6.0, 14.0, 14.0])];
    let b = vec![b2f(0, 0, 1, [0.0, 2.0, 4.0, 10.0], [-4.0, 2.0, 4.0, 10.0]), b2(0, 0, 2, [8.0, 6.0, 14.0, 14.0])];
    let out = m.forward(&fa, &fb, &a, &b).unwrap();
    assert_eq!((out.pairs, out.dropped), (2, 0));
    let want = |m: &PerspectiveContrast, rb0: [f32; 4]| {
        let ra = [(0, 0, shrink_rect(a[0].rect, 0.6)), (0, 0, shrink_rect(a[1].rect, 0.6))];
        let rb = [(0, 0, rb0), (0, 0, shrink_rect(b[1].rect, 0.6))];
        two_level_loss(m, &fa, &fb, &ra, &rb, None)
    };
    let projected = want(&m, [0.0, 3.6, 2.4, 8.4]);
    assert!((scalar(&out.total) - projected).abs() < 1e-5, "{} vs {projected}", scalar(&out.total));
    let clipped = want(&m, shrink_rect([0.0, 2.0, 4.0, 10.0], 0.6));
    assert!((projected - clipped).abs() > 1e-4, "the two rules must pool different regions");
    // The old rule, kept as `shrink_about: clipped`, pools the clipped box's shrunk centre.
    let old = module(&PerspectiveConfig { max_visibility_gap: 1.0, shrink_about: ShrinkCenter::Clipped, ..PerspectiveConfig::default() }, "pers");
    let out_old = old.forward(&fa, &fb, &a, &b).unwrap();
    let want_old = want(&old, shrink_rect([0.0, 2.0, 4.0, 10.0], 0.6));
    assert!((scalar(&out_old.total) - want_old).abs() < 1e-5);
}

#[test]
fn pairs_whose_visible_fractions_differ_too_much_are_dropped_issue_22() {
    let (fa, fb) = (features(23), features(24));
    // Object 1: whole in view a, a quarter visible in view b (gap 0.75); object 2: whole in
    // both; object 3: half visible in both (gap 0).
    let a = vec![b2(0, 0, 1, [2.0, 2.0, 10.0, 10.0]), b2(0, 0, 2, [8.0, 6.0, 14.0, 14.0]), b2f(0, 1, 3, [0.0, 0.0, 4.0, 8.0], [-4.0, 0.0, 4.0, 8.0])];
    let b = vec![
        b2f(0, 0, 1, [0.0, 2.0, 2.0, 10.0], [-6.0, 2.0, 2.0, 10.0]),
        b2(0, 0, 2, [8.0, 6.0, 14.0, 14.0]),
        b2f(0, 1, 3, [12.0, 0.0, 16.0, 8.0], [12.0, 0.0, 20.0, 8.0]),
    ];
    let pairs = match_regions(&a, &b).unwrap();
    let (va, vb) = pairs[0].visible_fractions();
    assert!((va - 1.0).abs() < 1e-9 && (vb - 0.25).abs() < 1e-9, "{va} {vb}");
    for (gap, kept, dropped) in [(0.5, 2, 1), (1.0, 3, 0), (0.0, 2, 1)] {
        let m = module(&PerspectiveConfig { max_visibility_gap: gap, ..PerspectiveConfig::default() }, "pers");
        let out = m.forward(&fa, &fb, &a, &b).unwrap();
        assert_eq!((out.pairs, out.dropped), (kept, dropped), "gap {gap}");
    }
    let bad = PerspectiveConfig { max_visibility_gap: 1.5, ..PerspectiveConfig::default() };
    assert!(matches!(bad.validate(), Err(bevcon_core::CoreError::Config { key, .. }) if key == "pers.max_visibility_gap"));
}

#[test]
fn the_same_object_in_two_cameras_is_not_its_own_negative_issue_22() {
    use bevcon_layers::contrastive::NotNegatives;
    let (fa, fb) = (features(25), features(26));
    // Object 1 is seen by cameras 0 and 1 of sample 0 in both views; object 2 by camera 0.
    let a = vec![b2(0, 0, 1, [0.0, 2.0, 6.0, 10.0]), b2(0, 1, 1, [10.0, 2.0, 16.0, 10.0]), b2(0, 0, 2, [8.0, 6.0, 14.0, 14.0])];
    let b = vec![b2(0, 0, 1, [1.0, 2.0, 7.0, 10.0]), b2(0, 1, 1, [9.0, 2.0, 15.0, 10.0]), b2(0, 0, 2, [7.0, 6.0, 13.0, 14.0])];
    let by_hand = |m: &PerspectiveContrast, mask: bool| {
        let ra: Vec<_> = a.iter().map(|x| (x.sample, x.camera, shrink_rect(x.rect, 0.6))).collect();
        let rb: Vec<_> = b.iter().map(|x| (x.sample, x.camera, shrink_rect(x.rect, 0.6))).collect();
        let nn = NotNegatives::same_group(&[1u64, 1, 2]);
        two_level_loss(m, &fa, &fb, &ra, &rb, mask.then_some(&nn))
    };
    let m = module(&PerspectiveConfig::default(), "pers");
    let out = m.forward(&fa, &fb, &a, &b).unwrap();
    assert_eq!((out.pairs, out.masked), (3, 2));
    let masked = by_hand(&m, true);
    assert!((scalar(&out.total) - masked).abs() < 1e-5, "{} vs {masked}", scalar(&out.total));
    // The defect: without the mask the object's other camera is one of its negatives.
    let unmasked = by_hand(&m, false);
    assert!((masked - unmasked).abs() > 1e-4);
    let m_old = module(&PerspectiveConfig { mask_same_object: false, ..PerspectiveConfig::default() }, "pers");
    let out_old = m_old.forward(&fa, &fb, &a, &b).unwrap();
    assert_eq!(out_old.masked, 0);
    assert!((scalar(&out_old.total) - by_hand(&m_old, false)).abs() < 1e-5);
}
