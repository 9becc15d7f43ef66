//! The BEVDet family: parameter names of the r50 config, the frustum geometry against the rig,
//! lifting by hand, BEVDet4D's alignment, forward + backward of the full-size channels, config
//! errors naming their key.

use std::collections::BTreeSet;

use bevcon_bevdet::config::{BevDetConfig, GridConfig, ViewTransformerConfig};
use bevcon_bevdet::view::{AUX_ADJACENT, AUX_DEPTH};
use bevcon_bevdet::{BevDet, LssView};
use bevcon_core::detector::{Detector, DetectorInput, FrameInput};
use bevcon_core::rig::RigTensors;
use bevcon_core::targets::BoxTargets;
use bevcon_core::view::{ImageFeatures, SceneRepr, ViewInput, ViewTransform};
use bevcon_layers::fpn::{FpnConfig, FpnLssConfig};
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::{BevResNetConfig, ResNetConfig};
use bevcon_train::init::seeded_var_builder;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

type M4 = [[f64; 4]; 4];

fn mat4_mul(a: &M4, b: &M4) -> M4 {
    let mut o = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            o[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    o
}

fn flat(m: &M4) -> Vec<f32> {
    m.iter().flatten().map(|&x| x as f32).collect()
}

/// Camera -> BEV frame of a camera at height 1.5 m at the origin looking along `yaw` (x right,
/// y down, z forward in the camera).
fn cam_to_ego(yaw: f64) -> M4 {
    let fwd = [yaw.cos(), yaw.sin(), 0.0];
    let right = [yaw.sin(), -yaw.cos(), 0.0];
    let down = [0.0, 0.0, -1.0];
    let mut m = [[0.0; 4]; 4];
    for r in 0..3 {
        m[r][0] = right[r];
        m[r][1] = down[r];
        m[r][2] = fwd[r];
    }
    m[2][3] = 1.5;
    m[3][3] = 1.0;
    m
}

/// A consistent rig of `n` cameras evenly spaced in yaw on an original image of `src` (h, w),
/// with the image augmentation `aug` (3x3 row-major, original -> network pixel) and the BEV
/// augmentation `bda` (4x4) folded in; network input `hw`.
fn ring_rig(b: usize, n: usize, src: (usize, usize), hw: (usize, usize), aug: [[f64; 3]; 3], bda: M4, dev: &Device) -> RigTensors {
    let (sh, sw) = (src.0 as f64, src.1 as f64);
    let f = sw / 2.0 / (35f64.to_radians()).tan();
    let k = [[f, 0.0, sw / 2.0], [0.0, f, sh / 2.0], [0.0, 0.0, 1.0]];
    let (mut ks, mut c2b, mut augs, mut b2i, mut bev) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..b {
        bev.extend(flat(&bda));
        for i in 0..n {
            let yaw = i as f64 * 2.0 * std::f64::consts::PI / n as f64;
            let c = mat4_mul(&bda, &cam_to_ego(yaw));
            ks.extend(k.iter().flatten().map(|&x| x as f32));
            c2b.extend(flat(&c));
            augs.extend(aug.iter().flatten().map(|&x| x as f32));
            // bev -> img = lift(aug) * K4 * inv(c)
            let mut lift = [[0.0; 4]; 4];
            let mut k4 = [[0.0; 4]; 4];
            for r in 0..3 {
                for cc in 0..3 {
                    k4[r][cc] = k[r][cc];
                }
            }
            k4[3][3] = 1.0;
            // pixel (u d, v d, d): the 2D affine acts on (u d, v d) with its translation times d
            lift[0] = [aug[0][0], aug[0][1], aug[0][2], 0.0];
            lift[1] = [aug[1][0], aug[1][1], aug[1][2], 0.0];
            lift[2] = [0.0, 0.0, 1.0, 0.0];
            lift[3] = [0.0, 0.0, 0.0, 1.0];
            let inv = inv4(&c);
            b2i.extend(flat(&mat4_mul(&mat4_mul(&lift, &k4), &inv)));
        }
    }
    RigTensors {
        intrinsics: Tensor::from_vec(ks, (b, n, 3, 3), dev).unwrap(),
        cam_to_bev: Tensor::from_vec(c2b, (b, n, 4, 4), dev).unwrap(),
        img_aug: Tensor::from_vec(augs, (b, n, 3, 3), dev).unwrap(),
        bev_aug: Tensor::from_vec(bev, (b, 4, 4), dev).unwrap(),
        bev_to_img: Tensor::from_vec(b2i, (b, n, 4, 4), dev).unwrap(),
        image_hw: hw,
    }
}

fn inv4(m: &M4) -> M4 {
    let f: Vec<f64> = m.iter().flatten().copied().collect();
    let i = bevcon_core::rig::mat4_inv(&f).unwrap();
    let mut o = [[0.0; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            o[r][c] = i[r * 4 + c];
        }
    }
    o
}

fn eye4() -> M4 {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

const EYE3: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

fn rand_tensor(shape: &[usize], seed: u64, dev: &Device) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, dev).unwrap()
}

/// `n` random boxes inside +-30 m, labels cycling through the ten classes (every task group
/// has objects from `n >= 10` on).
fn random_targets(n: usize, seed: u64, dev: &Device) -> BoxTargets {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rows = Vec::new();
    let mut labels = Vec::new();
    for _ in 0..n {
        rows.extend([
            rng.random_range(-30.0f32..30.0),
            rng.random_range(-30.0f32..30.0),
            rng.random_range(-1.5f32..1.0),
            rng.random_range(0.5f32..3.0),
            rng.random_range(0.5f32..6.0),
            rng.random_range(0.8f32..3.0),
            rng.random_range(-3.1f32..3.1),
            rng.random_range(-5.0f32..5.0),
            rng.random_range(-5.0f32..5.0),
        ]);
        labels.push(labels.len() as u32 % 10);
    }
    BoxTargets { boxes: Tensor::from_vec(rows, (n, 9), dev).unwrap(), labels, velocity_valid: vec![true; n], instance_ids: (0..n as u64).collect() }
}

/// The r50 structure with every channel count cut, at test size: R50/8 (C4 128, C5 256), neck
/// 32, 8 context channels, 16x16 BEV of 6.4 m, 15 depth bins, BEV encoder [1, 1, 1] x 16.
fn small_cfg() -> BevDetConfig {
    let r = BevDetConfig::r50();
    BevDetConfig {
        img_backbone: ResNetConfig { base_channels: 8, norm: BatchNormConfig::default(), ..r.img_backbone.clone() },
        img_neck: FpnConfig { in_channels: vec![128, 256], out_channels: 32, ..r.img_neck.clone() },
        input_hw: None,
        grid: GridConfig { x: [-51.2, 51.2, 6.4], y: [-51.2, 51.2, 6.4], z: [-5.0, 3.0, 8.0], depth: [1.0, 60.0, 4.0] },
        img_view_transformer: ViewTransformerConfig { out_channels: 8, ..ViewTransformerConfig::default() },
        img_bev_encoder_backbone: BevResNetConfig { in_channels: 8, num_layers: vec![1, 1, 1], num_channels: Some(vec![16, 16, 16]), ..r.img_bev_encoder_backbone.clone() },
        img_bev_encoder_neck: FpnLssConfig { in_channels: 32, out_channels: 16, ..r.img_bev_encoder_neck.clone() },
        center_head: bevcon_bevdet::config::CenterHeadConfig { share_conv_channels: 8, head_conv: 8, min_radius: 1, ..r.center_head.clone() },
        ..r
    }
}

fn input(cfg: &BevDetConfig, b: usize, hw: (usize, usize), seed: u64, dev: &Device) -> DetectorInput {
    let rig = ring_rig(b, cfg.num_cams, (hw.0 * 2, hw.1 * 2), hw, [[0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 1.0]], eye4(), dev);
    DetectorInput { current: FrameInput::new(rand_tensor(&[b, cfg.num_cams, 3, hw.0, hw.1], seed, dev), rig), previous: Vec::new() }
}

/// Issue 23: a user's BEVDet checkpoint loads by name: the r50 config's variables are the
/// public BEVDet-R50 checkpoint's keys (mmdet3d module paths; BatchNorm's
/// `num_batches_tracked` is not kept, the ResNet's `fc` is not built).
#[test]
fn r50_parameter_names_are_the_public_bevdet_checkpoint_keys() {
    let cfg = BevDetConfig::r50();
    let vm = VarMap::new();
    let _m = BevDet::fresh(&cfg, &vm, &Device::Cpu).unwrap();
    let got: BTreeSet<String> = vm.data().lock().unwrap().keys().cloned().collect();
    let mut want = BTreeSet::new();
    let bn = |p: &str, w: &mut BTreeSet<String>| {
        for s in ["weight", "bias", "running_mean", "running_var"] {
            w.insert(format!("{p}.{s}"));
        }
    };
    // torchvision ResNet-50 trunk
    want.insert("img_backbone.conv1.weight".to_string());
    bn("img_backbone.bn1", &mut want);
    for (l, n) in [(1, 3), (2, 4), (3, 6), (4, 3)] {
        for b in 0..n {
            let p = format!("img_backbone.layer{l}.{b}");
            for c in 1..=3 {
                want.insert(format!("{p}.conv{c}.weight"));
                bn(&format!("{p}.bn{c}"), &mut want);
            }
            if b == 0 {
                want.insert(format!("{p}.downsample.0.weight"));
                bn(&format!("{p}.downsample.1"), &mut want);
            }
        }
    }
    // CustomFPN: two laterals, one output conv
    for k in ["img_neck.lateral_convs.0.conv", "img_neck.lateral_convs.1.conv", "img_neck.fpn_convs.0.conv", "img_view_transformer.depth_net"] {
        want.insert(format!("{k}.weight"));
        want.insert(format!("{k}.bias"));
    }
    // CustomResNet [2, 2, 2] of basic blocks with a plain-conv downsample
    for i in 0..3 {
        for j in 0..2 {
            let p = format!("img_bev_encoder_backbone.layers.{i}.{j}");
            for c in 1..=2 {
                want.insert(format!("{p}.conv{c}.weight"));
                bn(&format!("{p}.bn{c}"), &mut want);
            }
            if j == 0 {
                want.insert(format!("{p}.downsample.weight"));
                want.insert(format!("{p}.downsample.bias"));
            }
        }
    }
    // FPN_LSS
    for c in ["conv.0", "conv.3", "up2.1"] {
        want.insert(format!("img_bev_encoder_neck.{c}.weight"));
    }
    for c in ["conv.1", "conv.4", "up2.2"] {
        bn(&format!("img_bev_encoder_neck.{c}"), &mut want);
    }
    want.insert("img_bev_encoder_neck.up2.4.weight".to_string());
    want.insert("img_bev_encoder_neck.up2.4.bias".to_string());
    // CenterHead: shared conv, six tasks of six separate heads
    want.insert("pts_bbox_head.shared_conv.conv.weight".to_string());
    bn("pts_bbox_head.shared_conv.bn", &mut want);
    for t in 0..6 {
        for h in ["reg", "height", "dim", "rot", "vel", "heatmap"] {
            let p = format!("pts_bbox_head.task_heads.{t}.{h}");
            want.insert(format!("{p}.0.conv.weight"));
            bn(&format!("{p}.0.bn"), &mut want);
            want.insert(format!("{p}.1.weight"));
            want.insert(format!("{p}.1.bias"));
        }
    }
    let missing: Vec<_> = want.difference(&got).collect();
    let extra: Vec<_> = got.difference(&want).collect();
    assert!(missing.is_empty() && extra.is_empty(), "missing {missing:?}\nunexpected {extra:?}");
    // shapes of the view transformer and a head output (59 bins + 64 context; group sizes)
    let data = vm.data().lock().unwrap();
    assert_eq!(data["img_view_transformer.depth_net.weight"].dims(), &[59 + 64, 512, 1, 1]);
    assert_eq!(data["img_bev_encoder_neck.conv.0.weight"].dims(), &[512, 640, 3, 3]);
    assert_eq!(data["pts_bbox_head.shared_conv.conv.weight"].dims(), &[64, 256, 3, 3]);
    let groups: Vec<usize> = (0..6).map(|t| data[&format!("pts_bbox_head.task_heads.{t}.heatmap.1.bias")].dims()[0]).collect();
    assert_eq!(groups, vec![1, 2, 2, 1, 2, 2]);
}

/// Every frustum point maps back to its own network-input pixel and depth through the rig's
/// `bev_to_img`, with an image augmentation (scale, flip, shift) and a BEV augmentation
/// (rotation, scale, flip) folded in: the lift undoes exactly what the projection does.
#[test]
fn frustum_points_project_back_to_their_pixels_under_image_and_bev_augmentation() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let view = LssView::new(&cfg, VarBuilder::zeros(DType::F32, &dev).pp("img_view_transformer")).unwrap();
    let hw = (64, 128);
    // flip + scale 0.55 + shift
    let aug = [[-0.55, 0.0, 127.0 + 3.0], [0.0, 0.55, -4.0], [0.0, 0.0, 1.0]];
    let (c, s) = (0.3f64.cos() * 1.04, 0.3f64.sin() * 1.04);
    let bda = [[c, -s, 0.0, 0.0], [-s, -c, 0.0, 0.0], [0.0, 0.0, 1.04, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let rig = ring_rig(1, 6, (120, 230), hw, aug, bda, &dev);
    let (fh, fw) = (4, 8);
    let pts = view.geometry(&rig, fh, fw, None).unwrap();
    assert_eq!(pts.dims(), &[1, 6, 15, fh, fw, 3]);
    let p: Vec<f32> = pts.flatten_all().unwrap().to_vec1().unwrap();
    let b2i: Vec<f32> = rig.bev_to_img.flatten_all().unwrap().to_vec1().unwrap();
    let depths = view.depths().to_vec();
    assert_eq!(depths.len(), 15);
    assert_eq!((depths[0], depths[14]), (1.0, 57.0));
    let mut i = 0;
    for cam in 0..6 {
        let m = &b2i[cam * 16..cam * 16 + 16];
        for &d in &depths {
            for v in 0..fh {
                for u in 0..fw {
                    let q = &p[i * 3..i * 3 + 3];
                    let r: Vec<f64> = (0..3).map(|k| (0..3).map(|j| m[k * 4 + j] as f64 * q[j] as f64).sum::<f64>() + m[k * 4 + 3] as f64).collect();
                    let (pu, pv, pd) = (r[0] / r[2], r[1] / r[2], r[2]);
                    // BEVDet's frustum: linspace(0, W - 1, fW), linspace(0, H - 1, fH)
                    let (eu, ev) = (u as f64 * 127.0 / 7.0, v as f64 * 63.0 / 3.0);
                    assert!((pu - eu).abs() < 2e-3 * (1.0 + eu) && (pv - ev).abs() < 2e-3 * (1.0 + ev) && (pd - d).abs() < 1e-4 * d, "cam {cam} d {d} ({u}, {v}): ({pu}, {pv}, {pd})");
                    i += 1;
                }
            }
        }
    }
}

/// Lifting by hand: one camera looking along +x, a depth distribution that puts all mass on
/// one bin, context 1 on the centre feature column: the map holds that column's sum in the cell
/// at that depth straight ahead, and nothing behind the camera.
#[test]
fn lifting_puts_each_feature_at_its_depth_in_the_right_cell() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    cfg.num_cams = 1;
    let vm = VarMap::new();
    let view = LssView::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("img_view_transformer")).unwrap();
    let hw = (64, 128);
    let rig = ring_rig(1, 1, hw, hw, EYE3, eye4(), &dev);
    // a 1x1 depth net that outputs: logit 30 for depth bin 0 (1 m), context channel 0 = 1
    let nd = 15;
    let c = 8;
    let w = vec![0f32; (nd + c) * 32];
    let mut bias = vec![0f32; nd + c];
    bias[0] = 30.0;
    bias[nd] = 1.0;
    {
        let data = vm.data().lock().unwrap();
        data["img_view_transformer.depth_net.weight"].set(&Tensor::from_vec(w, (nd + c, 32, 1, 1), &dev).unwrap()).unwrap();
        data["img_view_transformer.depth_net.bias"].set(&Tensor::from_vec(bias, nd + c, &dev).unwrap()).unwrap();
    }
    let feats = Tensor::zeros((1, 1, 32, 4, 8), DType::F32, &dev).unwrap();
    let (bev, depth) = view.lift(&feats, &rig, None, false).unwrap();
    assert_eq!(bev.dims(), &[1, 8, 16, 16]);
    assert_eq!(depth.dims(), &[1, 1, nd, 4, 8]);
    let m: Vec<Vec<Vec<f32>>> = bev.squeeze(0).unwrap().to_vec3().unwrap();
    // every one of the 32 frustum rays at depth 1 m (x = 1 m straight ahead, |y| < 0.8 m,
    // z within 1.5 +- 0.4 m) with context 1: mass 32 in channel 0, all in column
    // floor((1 + 51.2) / 6.4) = 8, rows 7 and 8 (y either side of 0)
    let total: f32 = m[0].iter().flatten().sum();
    assert!((total - 32.0).abs() < 1e-3, "{total}");
    for ch in &m[1..] {
        assert!(ch.iter().flatten().all(|&v| v == 0.0));
    }
    let col8: f32 = m[0].iter().map(|row| row[8]).sum();
    assert!((col8 - 32.0).abs() < 1e-3, "{col8}");
    assert!((m[0][7][8] - 16.0).abs() < 1e-3 && (m[0][8][8] - 16.0).abs() < 1e-3, "{} {}", m[0][7][8], m[0][8][8]);
}

/// `img_view_transformer.pool: mean` divides each cell's sum by its frustum-point count: with a
/// uniform depth distribution and a constant context every non-empty cell holds context / D,
/// whatever its distance from the camera, where the sum (BEVDet's) grows with the cell's point
/// count (near cells hold many more points than far ones).
#[test]
fn mean_pooling_makes_a_cells_value_independent_of_its_point_count() {
    use bevcon_bevdet::config::VoxelPoolMode;
    let dev = Device::Cpu;
    let hw = (64, 128);
    let nd = 15;
    let c = 8;
    let mut maps = Vec::new();
    for pool in [VoxelPoolMode::Sum, VoxelPoolMode::Mean] {
        let mut cfg = small_cfg();
        cfg.num_cams = 1;
        cfg.img_view_transformer.pool = pool;
        let vm = VarMap::new();
        let view = LssView::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("img_view_transformer")).unwrap();
        let rig = ring_rig(1, 1, hw, hw, EYE3, eye4(), &dev);
        // depth logits all 0 (uniform over the 15 bins), context channel 0 = 2
        let mut bias = vec![0f32; nd + c];
        bias[nd] = 2.0;
        {
            let data = vm.data().lock().unwrap();
            data["img_view_transformer.depth_net.weight"].set(&Tensor::zeros((nd + c, 32, 1, 1), DType::F32, &dev).unwrap()).unwrap();
            data["img_view_transformer.depth_net.bias"].set(&Tensor::from_vec(bias, nd + c, &dev).unwrap()).unwrap();
        }
        let feats = Tensor::zeros((1, 1, 32, 4, 8), DType::F32, &dev).unwrap();
        let (bev, _) = view.lift(&feats, &rig, None, false).unwrap();
        assert_eq!(bev.dims(), &[1, 8, 16, 16]);
        maps.push(bev.squeeze(0).unwrap().get(0).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap());
    }
    let (sum, mean) = (&maps[0], &maps[1]);
    let nonempty: Vec<usize> = (0..sum.len()).filter(|&i| sum[i] > 0.0).collect();
    assert!(nonempty.len() >= 5, "{} non-empty cells", nonempty.len());
    // the sum follows the count: its non-empty cells differ by more than 4x
    let (lo, hi) = nonempty.iter().fold((f32::MAX, 0f32), |(lo, hi), &i| (lo.min(sum[i]), hi.max(sum[i])));
    assert!(hi > 4.0 * lo, "sum pooling: cells from {lo} to {hi}");
    // the mean is context / D = 2 / 15 in every non-empty cell, 0 elsewhere
    for (i, (&m, &s)) in mean.iter().zip(sum).enumerate() {
        let want = if s > 0.0 { 2.0 / nd as f32 } else { 0.0 };
        assert!((m - want).abs() < 1e-5, "cell {i}: mean {m}, want {want} (sum {s})");
    }
}

/// `depth_input: features_and_ground_depth`: each feature cell's channels peak at the depth
/// where its ray meets the road, by hand for a camera 1.5 m above the road looking level (a
/// pixel row `v` below the principal point meets it at `1.5 f / (v - c_y)`); rows at or above
/// the horizon get no channel; a BEV augmentation (yaw and scale) leaves them unchanged; and the
/// depth net reads D + 1 more input channels.
#[test]
fn ground_depth_channels_peak_where_each_ray_meets_the_road() {
    use bevcon_bevdet::config::DepthNetInput;
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    cfg.num_cams = 1;
    cfg.grid.depth = [1.0, 60.0, 1.0];
    cfg.img_view_transformer.depth_input = DepthNetInput::FeaturesAndGroundDepth;
    let vm = VarMap::new();
    let view = LssView::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("img_view_transformer")).unwrap();
    let nd = 59;
    let w = vm.data().lock().unwrap()["img_view_transformer.depth_net.weight"].as_tensor().dims().to_vec();
    assert_eq!(w, vec![nd + 8, 32 + nd + 1, 1, 1]);
    let (h, wd) = (64usize, 128usize);
    let (fh, fw) = (16, 32);
    let rig = ring_rig(1, 1, (h, wd), (h, wd), EYE3, eye4(), &dev);
    let g = view.ground_depth_channels(&rig, fh, fw).unwrap();
    assert_eq!(g.dims(), &[1, nd + 1, fh, fw]);
    let g: Vec<Vec<Vec<f32>>> = g.squeeze(0).unwrap().to_vec3().unwrap();
    let f = wd as f64 / 2.0 / (35f64.to_radians()).tan();
    let cy = h as f64 / 2.0;
    let mut checked = 0;
    for i in 0..fh {
        // linspace frustum rows
        let v = i as f64 * (h as f64 - 1.0) / (fh as f64 - 1.0);
        for j in [0, fw / 2, fw - 1] {
            if v <= cy {
                assert!((0..=nd).all(|k| g[k][i][j] == 0.0), "row {i} (v {v}) is at or above the horizon");
                continue;
            }
            let dg = 1.5 * f / (v - cy);
            for k in 0..nd {
                let want = (-0.5 * (1.0 + k as f64 - dg).powi(2)).exp() as f32;
                assert!((g[k][i][j] - want).abs() < 1e-5, "row {i} bin {k}: {} against {want} (d_g {dg})", g[k][i][j]);
            }
            let flag = if dg <= 60.0 { 1.0 } else { 0.0 };
            assert_eq!(g[nd][i][j], flag, "row {i}: d_g {dg}");
            checked += 1;
        }
    }
    assert!(checked >= 20, "{checked} cells below the horizon");
    // a rotated and scaled BEV frame: the road is still z = 0 and the ray meets it at the same depth
    let (c, sn, sc) = (0.3f64.cos(), 0.3f64.sin(), 1.05);
    let mut bda = eye4();
    bda[0] = [sc * c, -sc * sn, 0.0, 0.0];
    bda[1] = [sc * sn, sc * c, 0.0, 0.0];
    bda[2][2] = sc;
    let rig_aug = ring_rig(1, 1, (h, wd), (h, wd), EYE3, bda, &dev);
    let ga = view.ground_depth_channels(&rig_aug, fh, fw).unwrap();
    let base = view.ground_depth_channels(&rig, fh, fw).unwrap();
    let diff = (ga - base).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff < 1e-4, "{diff}");
    // and the lifting runs with them
    let feats = rand_tensor(&[1, 1, 32, fh, fw], 3, &dev);
    let (bev, _) = view.lift(&feats, &rig, None, false).unwrap();
    assert_eq!(bev.dims(), &[1, 8, 16, 16]);
}

/// `depth_oracle`: a feature cell with a lidar target lifts with the one-hot of its bin (the
/// nearest point of the cell), the others keep the predicted distribution and its gradient; the
/// oracle without lidar points is an error naming the key.
#[test]
fn depth_oracle_replaces_the_distribution_of_cells_with_lidar_by_their_bin() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    cfg.num_cams = 1;
    cfg.img_view_transformer.depth_oracle = true;
    let vm = VarMap::new();
    let view = LssView::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("img_view_transformer")).unwrap();
    let nd = 15; // bins 1, 5, ..., 57 m
    let (fh, fw) = (4, 8);
    let hw = (64, 128); // 16-pixel cells
    let depth = candle_core::Var::from_tensor(&candle_nn::ops::softmax(&rand_tensor(&[1, 1, nd, fh, fw], 5, &dev), 2).unwrap()).unwrap();
    // cell (1, 2) has two points, 12 m and 7 m: the nearer wins (bin 1: [5, 9) m); cell (3, 7)
    // one at 58.5 m (bin 14); a point behind the camera is ignored
    let pts = Tensor::from_vec(vec![40.0f32, 20.0, 12.0, 47.0, 31.0, 7.0, 120.0, 60.0, 58.5, 10.0, 10.0, -3.0], (1, 1, 4, 3), &dev).unwrap();
    let out = view.oracle_depth(depth.as_tensor(), &pts, hw).unwrap();
    assert_eq!(out.dims(), &[1, 1, nd, fh, fw]);
    let o: Vec<Vec<Vec<f32>>> = out.squeeze(0).unwrap().squeeze(0).unwrap().to_vec3().unwrap();
    let d: Vec<Vec<Vec<f32>>> = depth.as_tensor().squeeze(0).unwrap().squeeze(0).unwrap().to_vec3().unwrap();
    for i in 0..fh {
        for j in 0..fw {
            for k in 0..nd {
                let want = match (i, j) {
                    (1, 2) => f32::from(k == 1),
                    (3, 7) => f32::from(k == 14),
                    _ => d[k][i][j],
                };
                assert_eq!(o[k][i][j], want, "cell ({i}, {j}) bin {k}");
            }
        }
    }
    // the gradient reaches the kept cells only
    let g = out.sum_all().unwrap().backward().unwrap();
    let g: Vec<Vec<Vec<f32>>> = g.get(depth.as_tensor()).unwrap().squeeze(0).unwrap().squeeze(0).unwrap().to_vec3().unwrap();
    assert_eq!(g[0][1][2], 0.0);
    assert_eq!(g[14][3][7], 0.0);
    assert_eq!(g[3][0][0], 1.0);
    // without the batch's lidar points the oracle is an error naming its key
    let rig = ring_rig(1, 1, hw, hw, EYE3, eye4(), &dev);
    let feats = ImageFeatures { levels: vec![rand_tensor(&[1, 1, 32, fh, fw], 3, &dev)], strides: vec![16] };
    let err = view.forward_with_depth(&ViewInput { features: &feats, rig: &rig, history: None, probes: None, train: false }, None).unwrap_err().to_string();
    assert!(err.contains("depth_oracle") && err.contains("lidar_depth"), "{err}");
    assert!(view.forward_with_depth(&ViewInput { features: &feats, rig: &rig, history: None, probes: None, train: false }, Some(&pts)).is_ok());
}

/// BEVDet4D: an adjacent frame seen from an ego 12.8 m (two cells) behind is lifted straight
/// onto the current grid: its map equals the current frame's map shifted by two columns.
#[test]
fn bevdet4d_adjacent_map_is_aligned_to_the_current_frame_by_the_ego_motion() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    cfg.num_adj = 1;
    cfg.img_bev_encoder_backbone.in_channels = 16;
    let vm = VarMap::new();
    let m = BevDet::fresh(&cfg, &vm, &Device::Cpu).unwrap();
    let hw = (64, 128);
    let inp = input(&cfg, 1, hw, 3, &dev);
    // the same images and rig one frame earlier; its BEV frame is 12.8 m behind along x
    let mut shift = eye4();
    shift[0][3] = 12.8;
    let to_cur = Tensor::from_vec(flat(&shift), (1, 4, 4), &dev).unwrap();
    let with_prev = DetectorInput { current: inp.current.clone(), previous: vec![(inp.current.clone(), to_cur)] };
    let (_, view) = m.lift(&with_prev, None, false).unwrap();
    let cur = match &view.repr {
        SceneRepr::Dense(d) => d.layers[0].clone(),
        _ => panic!("dense"),
    };
    let adj = view.aux(AUX_ADJACENT).unwrap();
    assert_eq!(adj.dims(), cur.dims());
    let a: Vec<Vec<Vec<f32>>> = adj.squeeze(0).unwrap().to_vec3().unwrap();
    let c: Vec<Vec<Vec<f32>>> = cur.squeeze(0).unwrap().to_vec3().unwrap();
    let mut compared = 0;
    for ch in 0..a.len() {
        for r in 0..16 {
            for col in 2..16 {
                let (x, y) = (a[ch][r][col], c[ch][r][col - 2]);
                assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "ch {ch} ({r}, {col}): {x} vs {y}");
                compared += (y != 0.0) as usize;
            }
        }
    }
    assert!(compared > 100, "{compared} non-zero cells compared");
    // without a previous frame the adjacent map is the current one (detached)
    let (_, v0) = m.lift(&inp, None, false).unwrap();
    let diff = (v0.aux(AUX_ADJACENT).unwrap() - &cur).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(diff, 0.0);
}

/// One training step's graph at test size reaches every trainable variable: a gradient for
/// each (candle drops some silently, shared/spec/candle.md), and decoding runs.
#[test]
fn every_trainable_variable_gets_a_gradient_and_decoding_runs() {
    every_variable_gets_a_gradient(small_cfg());
}

/// The same with the depth net reading the ground-depth channels.
#[test]
fn every_trainable_variable_gets_a_gradient_with_ground_depth_input() {
    let mut cfg = small_cfg();
    cfg.img_view_transformer.depth_input = bevcon_bevdet::config::DepthNetInput::FeaturesAndGroundDepth;
    every_variable_gets_a_gradient(cfg);
}

/// The same with a depth tower (`img_view_transformer.depth_tower`): its reduce conv, every
/// basic block and its output conv get gradients, through the depth distribution alone.
#[test]
fn every_trainable_variable_gets_a_gradient_with_a_depth_tower() {
    let mut cfg = small_cfg();
    cfg.img_view_transformer.depth_tower = bevcon_bevdet::config::DepthTowerConfig { blocks: 2, channels: 16 };
    every_variable_gets_a_gradient(cfg);
}

/// The depth tower's logits are added to the 1x1 depth net's before the softmax, and only to
/// the depth: with the 1x1 net's depth logits flat (weight 0, bias 0) and the tower's output
/// bias one-hot at bin 3 (its weight 0), every cell's distribution peaks at bin 3 and equals
/// softmax(tower bias); the context (the 1x1 net's bias) lifts unchanged. Parameter names: the
/// tower lives under `img_view_transformer.depth_tower.{reduce, layers.i, out}`.
#[test]
fn depth_tower_logits_add_to_the_depth_nets_before_the_softmax() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    cfg.num_cams = 1;
    cfg.img_view_transformer.depth_tower = bevcon_bevdet::config::DepthTowerConfig { blocks: 1, channels: 8 };
    let vm = VarMap::new();
    let view = LssView::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("img_view_transformer")).unwrap();
    let nd = 15;
    let c = 8;
    {
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().filter(|k| k.contains("depth_tower")).collect();
        names.sort();
        assert!(names.iter().any(|k| k.as_str() == "img_view_transformer.depth_tower.reduce.conv.weight"), "{names:?}");
        assert!(names.iter().any(|k| k.as_str() == "img_view_transformer.depth_tower.layers.0.conv2.weight"), "{names:?}");
        assert!(names.iter().any(|k| k.as_str() == "img_view_transformer.depth_tower.out.bias"), "{names:?}");
        let mut bias = vec![0f32; nd + c];
        bias[nd] = 1.0;
        data["img_view_transformer.depth_net.weight"].set(&Tensor::zeros((nd + c, 32, 1, 1), DType::F32, &dev).unwrap()).unwrap();
        data["img_view_transformer.depth_net.bias"].set(&Tensor::from_vec(bias, nd + c, &dev).unwrap()).unwrap();
        let mut tb = vec![0f32; nd];
        tb[3] = 5.0;
        data["img_view_transformer.depth_tower.out.weight"].set(&Tensor::zeros((nd, 8, 1, 1), DType::F32, &dev).unwrap()).unwrap();
        data["img_view_transformer.depth_tower.out.bias"].set(&Tensor::from_vec(tb, nd, &dev).unwrap()).unwrap();
    }
    let rig = ring_rig(1, 1, (64, 128), (64, 128), EYE3, eye4(), &dev);
    let feats = rand_tensor(&[1, 1, 32, 4, 8], 3, &dev);
    let (bev, depth) = view.lift(&feats, &rig, None, true).unwrap();
    let p3 = 5f64.exp() / (5f64.exp() + 14.0);
    let d: Vec<f32> = depth.flatten_all().unwrap().to_vec1().unwrap();
    for (i, &v) in d.iter().enumerate() {
        let bin = (i / 32) % nd;
        let want = if bin == 3 { p3 } else { 1.0 / (5f64.exp() + 14.0) };
        assert!((v as f64 - want).abs() < 1e-6, "cell {i} bin {bin}: {v} vs {want}");
    }
    // the context: channel 0 = 1 everywhere, so the lifted mass of channel 0 is the kept points'
    // depth mass and the other channels are 0
    let m: Vec<Vec<Vec<f32>>> = bev.squeeze(0).unwrap().to_vec3().unwrap();
    assert!(m[0].iter().flatten().sum::<f32>() > 1.0);
    assert!(m[1..].iter().all(|ch| ch.iter().flatten().all(|&v| v == 0.0)));
}

fn every_variable_gets_a_gradient(cfg: BevDetConfig) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let m = BevDet::fresh(&cfg, &vm, &dev).unwrap();
    let inp = input(&cfg, 2, (64, 128), 1, &dev);
    // three objects of every task group over the batch: an L1 gradient of an output bias is a
    // sum of +-1 terms per object, which an odd count cannot cancel
    let mut targets = vec![random_targets(6, 1, &dev), random_targets(12, 2, &dev)];
    targets[0].labels = vec![0, 1, 2, 9, 6, 5];
    targets[1].labels = vec![0, 0, 1, 4, 2, 3, 9, 9, 6, 7, 5, 8];
    let terms = m.losses(&inp, &targets).unwrap();
    let names: Vec<&str> = terms.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names.len(), 12, "{names:?}");
    assert!(names.contains(&"center.hm.t0") && names.contains(&"center.bbox.t5"), "{names:?}");
    let total = terms.total().unwrap();
    assert!(total.to_scalar::<f32>().unwrap().is_finite());
    let grads = total.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let mut without = Vec::new();
    for (name, var) in data.iter() {
        if name.ends_with("running_mean") || name.ends_with("running_var") {
            continue;
        }
        let g = grads.get(var.as_tensor());
        let nz = g.map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0).unwrap_or(false);
        if !nz {
            without.push(name.clone());
        }
    }
    assert!(without.is_empty(), "no gradient for {without:?}");
    drop(data);
    let dets = m.predict(&inp).unwrap();
    assert_eq!(dets.len(), 2);
}

/// CenterPoint's initialisation: every heatmap output bias starts at the prior -2.19, so at
/// initialisation, in training mode (batch statistics), the heatmap logits average about the
/// prior and the scores about sigmoid(-2.19) = 0.1 on random images. One group's map is nearly
/// one draw of its output conv (most BEV cells see the same features), so a single group's mean
/// spreads widely with the initialisation (0.08-0.28 measured); the mean over the six groups is
/// what sits at the prior. Seeded initialisations (the engine's store): candle's own draws are
/// unseeded, and asserting on one group once failed CI (stop 31).
#[test]
fn initial_heatmap_scores_sit_near_the_prior_in_every_task_group() {
    use bevcon_core::detector::Detector;
    let dev = Device::Cpu;
    let cfg = small_cfg();
    for seed in [0u64, 1, 2] {
        let vm = VarMap::new();
        let m = BevDet::new(&cfg, seeded_var_builder(&vm, seed, DType::F32, &dev)).unwrap();
        let biases: Vec<(String, Vec<f32>)> = {
            let data = vm.data().lock().unwrap();
            data.iter()
                .filter(|(n, _)| n.contains("heatmap") && n.ends_with("bias") && !n.contains("bn"))
                .map(|(n, v)| (n.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()))
                .collect()
        };
        let out_biases: Vec<&(String, Vec<f32>)> = biases.iter().filter(|(_, b)| b.iter().all(|v| (v + 2.19).abs() < 1e-6)).collect();
        assert_eq!(out_biases.len(), 6, "one output bias at -2.19 per task group: {:?}", biases.iter().map(|(n, _)| n).collect::<Vec<_>>());
        let inp = input(&cfg, 1, (64, 128), 3, &dev);
        let (_, view) = m.lift(&inp, None, true).unwrap();
        let bev = m.bev_head().bev_features(&view, true).unwrap();
        let out = m.bev_head().center().forward(&bev, true).unwrap();
        assert_eq!(out.tasks.len(), 6);
        let (mut logit, mut score) = (0.0f32, 0.0f32);
        for (t, to) in out.tasks.iter().enumerate() {
            let l = to.heatmap.mean_all().unwrap().to_scalar::<f32>().unwrap();
            let p = candle_nn::ops::sigmoid(&to.heatmap).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
            eprintln!("seed {seed} task {t}: mean logit {l:.3}, mean score {p:.4}");
            logit += l / 6.0;
            score += p / 6.0;
        }
        assert!((logit + 2.19).abs() < 0.8, "seed {seed}: mean initial logit {logit} far from the prior -2.19");
        assert!((0.05..0.2).contains(&score), "seed {seed}: mean initial score {score}");
    }
}

/// The full-size r50 channels (512-channel neck, 59 bins x 64 context, 128x128 BEV of 0.8 m,
/// 640 -> 512 -> 256 BEV neck, six task groups) run forward and backward; only the images are
/// small (6 cameras of 64 x 176) and the batch is one sample.
#[test]
fn full_size_r50_forward_and_backward_run_at_test_size() {
    let dev = Device::Cpu;
    let cfg = BevDetConfig { input_hw: Some([64, 176]), ..BevDetConfig::r50() };
    let vm = VarMap::new();
    let m = BevDet::fresh(&cfg, &vm, &dev).unwrap();
    let inp = input(&cfg, 1, (64, 176), 5, &dev);
    let (feats, view) = m.lift(&inp, None, true).unwrap();
    assert_eq!(feats.levels[0].dims(), &[1, 6, 512, 4, 11]);
    assert_eq!(view.aux(AUX_DEPTH).unwrap().dims(), &[1, 6, 59, 4, 11]);
    let terms = m.detection_losses(&feats, &view, &inp, &[random_targets(5, 3, &dev)]).unwrap();
    let total = terms.total().unwrap();
    let grads = total.backward().unwrap();
    let data = vm.data().lock().unwrap();
    for k in ["img_backbone.conv1.weight", "img_view_transformer.depth_net.weight", "img_bev_encoder_neck.up2.4.weight", "pts_bbox_head.task_heads.5.heatmap.1.bias"] {
        let g = grads.get(data[k].as_tensor()).unwrap_or_else(|| panic!("no gradient for {k}"));
        assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0, "{k}");
    }
}

/// The view transform receives gradient through both inputs of the pooling: the depth
/// distribution (depth logits) and the context (context rows of the depth net).
#[test]
fn the_depth_net_learns_from_both_depth_and_context() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let vm = VarMap::new();
    let view = LssView::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("img_view_transformer")).unwrap();
    let hw = (64, 128);
    let rig = ring_rig(1, 6, hw, hw, EYE3, eye4(), &dev);
    let feats = Var::from_tensor(&rand_tensor(&[1, 6, 32, 4, 8], 9, &dev)).unwrap();
    let f = ImageFeatures { levels: vec![feats.as_tensor().clone()], strides: vec![16] };
    let out = view.forward(&ViewInput { features: &f, rig: &rig, history: None, probes: None, train: true }).unwrap();
    let bev = match &out.repr {
        SceneRepr::Dense(d) => d.layers[0].clone(),
        _ => panic!("dense"),
    };
    let g = rand_tensor(bev.dims(), 4, &dev);
    let grads = (bev * g).unwrap().sum_all().unwrap().backward().unwrap();
    let w = vm.data().lock().unwrap()["img_view_transformer.depth_net.bias"].as_tensor().clone();
    let gb: Vec<f32> = grads.get(&w).unwrap().to_vec1().unwrap();
    assert!(gb[..15].iter().any(|v| v.abs() > 0.0), "no gradient to the depth logits: {gb:?}");
    assert!(gb[15..].iter().all(|v| v.abs() > 0.0), "no gradient to a context channel: {gb:?}");
    assert!(grads.get(feats.as_tensor()).is_some());
}

/// Bad configs name their key.
#[test]
fn config_errors_name_the_key() {
    let bad = |f: &dyn Fn(&mut BevDetConfig)| {
        let mut c = BevDetConfig::r50();
        f(&mut c);
        c.validate().unwrap_err().to_string()
    };
    assert!(bad(&|c| c.grid.x = [-51.2, 51.2, 0.7]).contains("grid.x"));
    assert!(bad(&|c| c.grid.depth = [0.0, 60.0, 1.0]).contains("grid.depth"));
    assert!(bad(&|c| c.img_view_transformer.downsample = 32).contains("img_view_transformer.downsample"));
    assert!(bad(&|c| c.num_adj = 1).contains("img_bev_encoder_backbone.in_channels"));
    assert!(bad(&|c| c.img_bev_encoder_neck.in_channels = 600).contains("img_bev_encoder_neck.in_channels"));
    assert!(bad(&|c| c.input_hw = Some([250, 704])).contains("input_hw"));
    assert!(bad(&|c| c.img_neck.in_channels = vec![512, 2048]).contains("img_neck.in_channels"));
    BevDetConfig::r50().validate().unwrap();
    BevDetConfig::bevdet4d_r50().validate().unwrap();
    // YAML: unknown keys are refused
    let e = serde_norway::from_str::<BevDetConfig>("num_adjj: 1\n").unwrap_err().to_string();
    assert!(e.contains("num_adjj"), "{e}");
}

/// Depth supervision by hand: lidar points give each feature cell the smallest depth among its
/// points, its bin `floor((d - first) / step)`, and the loss is weight x the binary
/// cross-entropy of the predicted distribution against the one-hot bin, summed over bins,
/// averaged over cells with a target; points outside the bins or the image give no target.
#[test]
fn depth_supervision_loss_equals_the_binary_cross_entropy_by_hand() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    cfg.depth_supervision.enabled = true;
    cfg.depth_supervision.weight = 3.0;
    let view = LssView::new(&cfg, VarBuilder::zeros(DType::F32, &dev).pp("img_view_transformer")).unwrap();
    // one sample, one camera, 2 x 3 cells of 16 px on a 32 x 48 input; bins at 1, 5, ..., 57 m
    let (nd, fh, fw) = (15, 2, 3);
    let logits = rand_tensor(&[1, 1, nd, fh, fw], 11, &dev);
    let depth = bevcon_layers::ops::softmax(&logits, 2).unwrap();
    // cell (0, 1): points at 9.5 m and 6.2 m -> 6.2 m -> bin 1; cell (1, 2): 57.5 m -> bin 14;
    // cell (1, 0): 0.5 m -> below the first bin, no target; a padding row (d = 0); a point
    // outside the image (u = 60)
    let rows = [[20.0f32, 3.0, 9.5], [30.0, 12.0, 6.2], [40.0, 20.0, 57.5], [2.0, 17.0, 0.5], [0.0, 0.0, 0.0], [60.0, 5.0, 20.0]];
    let pts = Tensor::from_vec(rows.iter().flatten().copied().collect::<Vec<f32>>(), (1, 1, 6, 3), &dev).unwrap();
    let (cells, bins) = view.depth_targets(&pts, fh, fw, (16.0, 16.0)).unwrap();
    assert_eq!((cells.clone(), bins.clone()), (vec![1, 5], vec![1, 14]));
    let loss = view.depth_loss(&depth, &pts, (32, 48)).unwrap().to_scalar::<f32>().unwrap();
    let p: Vec<f32> = depth.flatten_all().unwrap().to_vec1().unwrap();
    let mut want = 0.0f64;
    for (&cell, &bin) in cells.iter().zip(&bins) {
        for k in 0..nd {
            let q = p[k * fh * fw + cell as usize] as f64;
            want -= if k == bin { q.ln() } else { (1.0 - q).ln() };
        }
    }
    want = 3.0 * want / 2.0;
    assert!((loss as f64 - want).abs() < 1e-4 * want, "{loss} vs {want}");
    // a distribution with all mass on the right bins has (almost) no loss
    let mut sharp = vec![-30f32; nd * fh * fw];
    sharp[fh * fw + 1] = 30.0;
    sharp[14 * fh * fw + 5] = 30.0;
    let sharp = bevcon_layers::ops::softmax(&Tensor::from_vec(sharp, (1, 1, nd, fh, fw), &dev).unwrap(), 2).unwrap();
    let l = view.depth_loss(&sharp, &pts, (32, 48)).unwrap().to_scalar::<f32>().unwrap();
    assert!(l < 1e-3, "{l}");
}

/// `contrast_layers: lss_and_bev_encoder`: the representation's layers are the lifted map, the
/// BEV encoder's three stages and its output (channels and resolutions of each), the parameter
/// names are the same, and the detector computes exactly what the default placement does.
#[test]
fn bev_encoder_stages_as_contrast_layers_change_nothing_but_the_layers() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let vm = VarMap::new();
    let a = BevDet::fresh(&cfg, &vm, &dev).unwrap();
    let names_a: BTreeSet<String> = vm.data().lock().unwrap().keys().cloned().collect();
    let cfg_b = BevDetConfig { contrast_layers: bevcon_bevdet::config::ContrastLayers::LssAndBevEncoder, ..cfg.clone() };
    // the same variables: built from the same map, nothing new is created
    let b = BevDet::new(&cfg_b, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let names_b: BTreeSet<String> = vm.data().lock().unwrap().keys().cloned().collect();
    assert_eq!(names_a, names_b);
    assert_eq!(b.view_transform().layer_channels(), vec![8, 16, 16, 16, 16]);
    assert_eq!(a.view_transform().layer_channels(), vec![8]);
    let inp = input(&cfg, 1, (64, 128), 7, &dev);
    let (_, vb) = b.lift(&inp, None, false).unwrap();
    let SceneRepr::Dense(d) = &vb.repr else { panic!("dense") };
    let dims: Vec<Vec<usize>> = d.layers.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(dims, vec![vec![1, 8, 16, 16], vec![1, 16, 8, 8], vec![1, 16, 4, 4], vec![1, 16, 2, 2], vec![1, 16, 16, 16]]);
    // the head reads the same BEV features (the encoder's output) and decodes the same boxes
    let (_, va) = a.lift(&inp, None, false).unwrap();
    let fa = a.bev_head().bev_features(&va, false).unwrap();
    let fb = b.bev_head().bev_features(&vb, false).unwrap();
    let diff = (&fa - &fb).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    let scale = fa.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(diff == 0.0 && scale > 0.0, "{diff} of {scale}");
    assert_eq!(a.predict(&inp).unwrap(), b.predict(&inp).unwrap());
}

/// The optional perspective head (the BEVFormer synthetic job's, shared in bevcon-heads) adds its
/// terms to BEVDet's detection loss and its parameters under `aux_perspective.`; off, nothing.
#[test]
fn the_perspective_head_adds_its_terms_only_when_enabled() {
    let dev = Device::Cpu;
    let mut cfg = small_cfg();
    let names = |cfg: &BevDetConfig| {
        let vm = VarMap::new();
        let m = BevDet::fresh(cfg, &vm, &dev).unwrap();
        let inp = input(cfg, 1, (64, 128), 2, &dev);
        let terms: Vec<String> = m.losses(&inp, &[random_targets(10, 4, &dev)]).unwrap().terms.into_iter().map(|(n, _)| n).collect();
        let vars: Vec<String> = vm.data().lock().unwrap().keys().filter(|k| k.starts_with("aux_perspective.")).cloned().collect();
        (terms, vars)
    };
    let (off, off_vars) = names(&cfg);
    assert!(!off.iter().any(|n| n.starts_with("aux.")) && off_vars.is_empty(), "{off:?}");
    cfg.aux_perspective.enabled = true;
    let (on, on_vars) = names(&cfg);
    assert!(on.contains(&"aux.persp.hm".to_string()) && on.contains(&"aux.persp.depth".to_string()), "{on:?}");
    assert!(!on_vars.is_empty());
    assert_eq!(on.len(), off.len() + 2);
}
