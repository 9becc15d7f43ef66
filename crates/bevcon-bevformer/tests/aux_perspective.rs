//! The auxiliary perspective head (`aux_perspective`): its targets against hand-computed
//! projections, the model's terms and gradient with it on and off, fitting a target, config.

mod common;

use bevcon_bevformer::config::{AuxPerspectiveConfig, CenterHeadConfig, HeadType};
use bevcon_heads::aux_perspective::{perspective_targets, LevelGeometry, AuxPerspectiveHead};
use bevcon_bevformer::BevFormerConfig;
use bevcon_core::detector::Detector;
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::ImageFeatures;
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};

/// 96x64 images, stride 4 (24x16 cells), two cameras: 0 looks along +x, 1 along -x (fov 70).
const HW: (usize, usize) = (64, 96);
const GEO: LevelGeometry = LevelGeometry { image_hw: HW, feat_hw: (16, 24), stride: 4 };

fn mats() -> Vec<[f64; 16]> {
    [0.0, std::f64::consts::PI]
        .iter()
        .map(|&yaw| {
            let m = common::bev_to_img(yaw, 70f64.to_radians(), HW);
            std::array::from_fn(|i| m[i / 4][i % 4])
        })
        .collect()
}

fn cfg(min_radius: usize) -> AuxPerspectiveConfig {
    AuxPerspectiveConfig { enabled: true, min_radius, ..AuxPerspectiveConfig::default() }
}

/// Heatmap value of (sample 0, camera, class, row, col) with 3 classes.
fn at(hm: &[f32], cam: usize, class: usize, row: usize, col: usize) -> f32 {
    hm[((cam * 3 + class) * 16 + row) * 24 + col]
}

// By hand: camera 0 at (0, 0, 1.5) looking along +x, f = 48 / tan(35 deg) = 68.552 px. The
// centre (20, 2, 0.8) has depth 20 m, u = 48 - f * 2 / 20 = 41.14, v = 32 + f * 0.7 / 20 =
// 34.40: feature cell (col 10, row 8).
const CAR: [f32; 9] = [20.0, 2.0, 0.8, 1.9, 4.5, 1.6, 0.3, 0.0, 0.0];

#[test]
fn the_peak_is_the_cell_of_the_projected_centre_and_its_target_the_log_depth() {
    let t = perspective_targets(&[vec![CAR]], &[vec![1]], &mats(), 2, GEO, 3, &cfg(1));
    assert_eq!(t.heatmap.len(), 2 * 3 * 16 * 24);
    assert_eq!(at(&t.heatmap, 0, 1, 8, 10), 1.0);
    assert_eq!(t.peaks, 1, "camera 1 looks away");
    assert_eq!(t.depth, vec![(8 * 24 + 10, 20f32.ln())]);
    // the only peak; nothing in the other classes or in camera 1
    assert_eq!(t.heatmap.iter().filter(|&&v| v == 1.0).count(), 1);
    for (cam, class) in [(0, 0), (0, 2), (1, 0), (1, 1), (1, 2)] {
        assert!((0..16).all(|r| (0..24).all(|c| at(&t.heatmap, cam, class, r, c) == 0.0)), "camera {cam} class {class}");
    }
    // a box behind the ego vehicle peaks in camera 1 only, mirrored: (-20, -2, 0.8) is camera
    // 1's (20, 2, 0.8)
    let back = [-20.0, -2.0, 0.8, 1.9, 4.5, 1.6, 0.3, 0.0, 0.0];
    let t = perspective_targets(&[vec![back]], &[vec![2]], &mats(), 2, GEO, 3, &cfg(1));
    assert_eq!(at(&t.heatmap, 1, 2, 8, 10), 1.0);
    assert_eq!(t.depth, vec![(16 * 24 + 8 * 24 + 10, 20f32.ln())]);
}

#[test]
fn the_gaussian_has_the_minimum_radius_of_a_small_far_box() {
    // at 40 m a car spans ~8 x 4 px = 2 x 1 cells: CenterNet's radius is 0, so min_radius 3
    // holds, sigma = 7 / 6, and the Gaussian covers 7 x 7 cells
    let far = [40.0, 0.0, 0.8, 1.9, 4.5, 1.6, 0.0, 0.0, 0.0];
    let t = perspective_targets(&[vec![far]], &[vec![0]], &mats(), 2, GEO, 3, &cfg(3));
    // u = 48, v = 32 + f * 0.7 / 40 = 33.2: cell (12, 8)
    assert_eq!(at(&t.heatmap, 0, 0, 8, 12), 1.0);
    assert_eq!(t.heatmap.iter().filter(|&&v| v > 0.0).count(), 49);
    let sigma = 7.0f64 / 6.0;
    let want = |d2: f64| (-d2 / (2.0 * sigma * sigma)).exp() as f32;
    assert!((at(&t.heatmap, 0, 0, 8, 13) - want(1.0)).abs() < 1e-6);
    assert!((at(&t.heatmap, 0, 0, 11, 15) - want(18.0)).abs() < 1e-6);
    assert_eq!(at(&t.heatmap, 0, 0, 12, 12), 0.0, "outside the radius");
}

#[test]
fn boxes_sharing_a_cell_keep_the_nearer_depth_and_invisible_centres_are_skipped() {
    // (20.3, 2.03, 0.8) projects into the car's cell (10, 8) at depth 20.3
    let near = [20.3, 2.03, 0.8, 1.9, 4.5, 1.6, 0.0, 0.0, 0.0];
    // depth 0.2 m (< min_depth 0.5), far outside the image, a label >= num_classes
    let close = [0.2, 0.0, 0.8, 1.9, 4.5, 1.6, 0.0, 0.0, 0.0];
    let aside = [10.0, 30.0, 0.8, 1.9, 4.5, 1.6, 0.0, 0.0, 0.0];
    let t = perspective_targets(&[vec![near, CAR, close, aside, CAR]], &[vec![0, 1, 0, 0, 3]], &mats(), 2, GEO, 3, &cfg(1));
    assert_eq!(t.peaks, 2);
    assert_eq!(t.depth, vec![(8 * 24 + 10, 20f32.ln())]);
    assert_eq!(at(&t.heatmap, 0, 0, 8, 10), 1.0);
    assert_eq!(at(&t.heatmap, 0, 1, 8, 10), 1.0);
    // two samples: the second sample's planes follow the first's two cameras
    let t = perspective_targets(&[vec![], vec![CAR]], &[vec![], vec![1]], &[mats(), mats()].concat(), 2, GEO, 3, &cfg(1));
    assert_eq!(t.depth, vec![(2 * 16 * 24 + 8 * 24 + 10, 20f32.ln())]);
}

fn targets(rows: &[[f32; 9]], labels: &[u32]) -> BoxTargets {
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    BoxTargets {
        boxes: Tensor::from_vec(flat, (rows.len(), 9), &Device::Cpu).unwrap(),
        labels: labels.to_vec(),
        velocity_valid: vec![true; rows.len()],
        instance_ids: (0..rows.len() as u64).collect(),
    }
}

fn center_cfg(aux: bool) -> BevFormerConfig {
    let mut cfg = common::small_cfg();
    cfg.head = HeadType::Center;
    cfg.num_classes = 3;
    cfg.center_head = CenterHeadConfig { share_conv_channels: 8, head_conv: 8, min_radius: 1, ..CenterHeadConfig::default() };
    cfg.aux_perspective = AuxPerspectiveConfig { enabled: aux, head_conv: 8, ..AuxPerspectiveConfig::default() };
    cfg
}

#[test]
fn with_the_perspective_head_the_model_adds_two_terms_whose_gradient_reaches_the_backbone_not_the_view() {
    let dev = Device::Cpu;
    let inp = common::frame_input(&center_cfg(true), 1, HW, 2, &dev);
    let t = vec![targets(&[CAR, [-20.0, -2.0, 0.8, 1.9, 4.5, 1.6, 0.3, 0.0, 0.0]], &[1, 2])];
    // off: no parameter, the head's terms only
    let (m, vm) = common::seeded_model(&center_cfg(false), 3);
    assert!(!vm.data().lock().unwrap().keys().any(|k| k.starts_with("aux_perspective.")));
    assert!(m.perspective_head().is_none());
    let names: Vec<String> = m.losses(&inp, &t).unwrap().terms.into_iter().map(|x| x.0).collect();
    assert_eq!(names, ["center.hm", "center.bbox"]);
    // on
    let (m, vm) = common::seeded_model(&center_cfg(true), 3);
    let keys: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    for k in [
        "aux_perspective.shared.conv.weight",
        "aux_perspective.shared.bn.running_mean",
        "aux_perspective.hm.weight",
        "aux_perspective.hm.bias",
        "aux_perspective.depth.bias",
    ] {
        assert!(keys.iter().any(|x| x == k), "{k} missing");
    }
    let data = vm.data().lock().unwrap();
    let hb: Vec<f32> = data["aux_perspective.hm.bias"].as_tensor().to_vec1().unwrap();
    assert!(hb.len() == 3 && hb.iter().all(|&b| (b + 2.19).abs() < 1e-6), "{hb:?}");
    let db: Vec<f32> = data["aux_perspective.depth.bias"].as_tensor().to_vec1().unwrap();
    assert!((db[0] - 20f32.ln()).abs() < 1e-6, "{db:?}");
    drop(data);
    let l = m.losses(&inp, &t).unwrap();
    let names: Vec<&str> = l.terms.iter().map(|x| x.0.as_str()).collect();
    assert_eq!(names, ["center.hm", "center.bbox", "aux.persp.hm", "aux.persp.depth"]);
    let aux = (&l.terms[2].1 + &l.terms[3].1).unwrap();
    for (n, v) in &l.terms[2..] {
        let x: f32 = v.to_scalar().unwrap();
        assert!(x.is_finite() && x > 0.0, "{n} = {x}");
    }
    let g = aux.backward().unwrap();
    let data = vm.data().lock().unwrap();
    for k in ["img_backbone.layer4.2.conv3.weight", "img_neck.fpn_convs.0.conv.weight", "aux_perspective.hm.weight", "aux_perspective.depth.weight"] {
        let s: f32 = g.get(data[k].as_tensor()).unwrap_or_else(|| panic!("no gradient to {k}")).abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(s > 0.0, "zero gradient to {k}");
    }
    for k in ["pts_bbox_head.bev_embedding.weight", "pts_bbox_head.shared_conv.conv.weight"] {
        assert!(g.get(data[k].as_tensor()).is_none(), "the perspective loss reached {k}");
    }
}

#[test]
fn the_perspective_head_fits_a_centre_and_its_depth() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_backend(Box::new(common::SeededBackend::new(vm.clone(), 4)), DType::F32, dev.clone());
    let c = AuxPerspectiveConfig { enabled: true, head_conv: 8, ..AuxPerspectiveConfig::default() };
    let head = AuxPerspectiveHead::new(&c, 8, 3, vb.pp("aux_perspective")).unwrap();
    let feats = ImageFeatures { levels: vec![common::rand_tensor(&[1, 2, 8, 16, 24], 9, &dev)], strides: vec![4] };
    let rig = common::ring_rig(1, 2, HW, &dev);
    let t = vec![targets(&[CAR], &[1])];
    let mut opt = candle_nn::AdamW::new(vm.all_vars(), candle_nn::ParamsAdamW { lr: 2e-2, weight_decay: 0.0, ..Default::default() }).unwrap();
    let first = head.losses(&feats, &rig, &t, true).unwrap();
    let (hm0, d0): (f32, f32) = (first.terms[0].1.to_scalar().unwrap(), first.terms[1].1.to_scalar().unwrap());
    for _ in 0..150 {
        let l = head.losses(&feats, &rig, &t, true).unwrap();
        opt.backward_step(&l.total().unwrap()).unwrap();
    }
    let l = head.losses(&feats, &rig, &t, true).unwrap();
    let (hm1, d1): (f32, f32) = (l.terms[0].1.to_scalar().unwrap(), l.terms[1].1.to_scalar().unwrap());
    assert!(hm1 < 0.3 * hm0 && d1 < 0.3 * d0.max(0.05), "heatmap {hm0} -> {hm1}, depth {d0} -> {d1}");
    let out = head.forward(&feats.levels[0], false).unwrap();
    let hm: Vec<f32> = out.heatmap.i_flat();
    let best = (0..hm.len()).max_by(|&a, &b| hm[a].total_cmp(&hm[b])).unwrap();
    assert_eq!(best, 16 * 24 + 8 * 24 + 10, "peak at camera 0, class 1, cell (10, 8)");
    let ld: Vec<f32> = out.log_depth.i_flat();
    assert!((ld[8 * 24 + 10].exp() - 20.0).abs() < 2.0, "depth {}", ld[8 * 24 + 10].exp());
}

trait Flat {
    fn i_flat(&self) -> Vec<f32>;
}
impl Flat for Tensor {
    fn i_flat(&self) -> Vec<f32> {
        self.flatten_all().unwrap().to_vec1().unwrap()
    }
}

#[test]
fn aux_perspective_config_parses_with_defaults_and_names_bad_keys() {
    let c: BevFormerConfig = serde_norway::from_str("{aux_perspective: {enabled: true, depth_weight: 0.5}}").unwrap();
    assert_eq!(c.aux_perspective, AuxPerspectiveConfig { enabled: true, depth_weight: 0.5, ..AuxPerspectiveConfig::default() });
    assert!(!AuxPerspectiveConfig::default().enabled);
    let e = serde_norway::from_str::<BevFormerConfig>("{aux_perspective: {enabled: true, radius: 2}}").unwrap_err().to_string();
    assert!(e.contains("radius"), "{e}");
    let mut bad = center_cfg(true);
    bad.aux_perspective.level = 1;
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("aux_perspective.level"), "{e}");
    let mut bad = center_cfg(true);
    bad.aux_perspective.min_depth = 0.0;
    assert!(bad.validate().unwrap_err().to_string().contains("aux_perspective.min_depth"));
    let mut bad = center_cfg(false);
    bad.aux_perspective.weight = -1.0;
    assert!(bad.validate().unwrap_err().to_string().contains("aux_perspective.weight"));
}
