//! Parity with a PyTorch reference of BEVDet written from `shared/spec/families.md` ("BEVDet"):
//! `scripts/bevdet_fixtures.py` writes `tests/fixtures/lss.safetensors` (weights under the
//! public checkpoints' names, the inputs, outputs and gradients; see the script's docstring).
//! Every comparison: max |rust - reference| <= 1e-4 * max |reference| (+ 1e-7), in f32.

use std::collections::HashMap;
use std::path::PathBuf;

use bevcon_bevdet::config::{BevDetConfig, FrustumPixels, GridConfig, ViewTransformerConfig};
use bevcon_bevdet::{BevDetHead, LssView};
use bevcon_core::rig::RigTensors;
use bevcon_core::view::ViewOutput;
use bevcon_layers::fpn::{FpnConfig, FpnLssConfig};
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::{BevResNetConfig, ResNetConfig};
use bevcon_layers::weights::load_into_varmap;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

const REL: f64 = 1e-4;
const PREFIXES: &[&str] = &["input.", "output.", "grad.", "g."];

fn fixture() -> HashMap<String, Tensor> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests").join("fixtures").join("lss.safetensors");
    candle_core::safetensors::load(&p, &Device::Cpu).unwrap_or_else(|e| panic!("{}: {e} (run scripts/bevdet_fixtures.py)", p.display()))
}

fn t<'a>(fx: &'a HashMap<String, Tensor>, k: &str) -> &'a Tensor {
    fx.get(k).unwrap_or_else(|| panic!("fixture key {k} missing"))
}

/// max |a - b| and max |b|.
fn diff(a: &Tensor, b: &Tensor, what: &str) -> (f64, f64) {
    assert_eq!(a.dims(), b.dims(), "{what}: shapes differ");
    let a = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
    let b = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
    let d = (&a - &b).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap();
    let s = b.abs().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap();
    (d, s)
}

/// Asserts max |a - b| <= 1e-4 max |b| + 1e-7 (and that b is not all zero); prints the numbers.
fn assert_close(a: &Tensor, b: &Tensor, what: &str) {
    let (d, s) = diff(a, b, what);
    eprintln!("{what}: max abs diff {d:.3e}, max |ref| {s:.3e}, ratio {:.3e}", d / s.max(1e-30));
    assert!(s > 0.0, "{what}: the reference is all zero");
    assert!(d <= REL * s + 1e-7, "{what}: max abs diff {d} > {REL} * {s}");
}

/// The reference's sizes as a `BevDetConfig` (the structure of `BevDetConfig::r50()`, sizes of
/// the script): neck 16 channels at stride 16 of a 64 x 96 input, 8 depth bins [1, 41, 5], 8
/// context channels, 16 x 16 BEV of 6.4 m, BEV encoder [1, 1, 1] x 16, FPN_LSS 32 -> 16, head
/// share 8 / head_conv 8, two cameras.
fn cfg() -> BevDetConfig {
    let r = BevDetConfig::r50();
    let c = BevDetConfig {
        img_backbone: ResNetConfig { base_channels: 8, norm: BatchNormConfig::default(), ..r.img_backbone.clone() },
        img_neck: FpnConfig { in_channels: vec![128, 256], out_channels: 16, ..r.img_neck.clone() },
        num_cams: 2,
        input_hw: Some([64, 96]),
        grid: GridConfig { x: [-51.2, 51.2, 6.4], y: [-51.2, 51.2, 6.4], z: [-5.0, 3.0, 8.0], depth: [1.0, 41.0, 5.0] },
        img_view_transformer: ViewTransformerConfig { out_channels: 8, downsample: 16, frustum: FrustumPixels::Linspace, ..ViewTransformerConfig::default() },
        img_bev_encoder_backbone: BevResNetConfig { in_channels: 8, num_layers: vec![1, 1, 1], num_channels: Some(vec![16, 16, 16]), ..r.img_bev_encoder_backbone.clone() },
        img_bev_encoder_neck: FpnLssConfig { in_channels: 32, out_channels: 16, ..r.img_bev_encoder_neck.clone() },
        center_head: bevcon_bevdet::config::CenterHeadConfig { share_conv_channels: 8, head_conv: 8, ..r.center_head.clone() },
        ..r
    };
    c.validate().unwrap();
    c
}

struct Setup {
    fx: HashMap<String, Tensor>,
    vm: VarMap,
    cfg: BevDetConfig,
    view: LssView,
    head: BevDetHead,
}

/// LssView and BevDetHead built in one VarMap, every variable set from the fixture with the
/// strict key check (no missing, unexpected or mis-shaped key).
fn setup() -> Setup {
    let fx = fixture();
    let cfg = cfg();
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let view = LssView::new(&cfg, vb.pp("img_view_transformer")).unwrap();
    let head = BevDetHead::new(&cfg, vb).unwrap();
    load_into_varmap(&vm, &fx, "lss.safetensors", PREFIXES).unwrap();
    Setup { fx, vm, cfg, view, head }
}

impl Setup {
    fn var(&self, name: &str) -> Var {
        self.vm.data().lock().unwrap().get(name).unwrap_or_else(|| panic!("no variable {name}")).clone()
    }
}

type M4 = [f64; 16];

fn rows(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

fn to_f32(v: &[f64], shape: &[usize]) -> Tensor {
    Tensor::from_vec(v.iter().map(|&x| x as f32).collect::<Vec<f32>>(), shape, &Device::Cpu).unwrap()
}

/// The rig as the data pipeline builds it: `intrinsics` = K; `img_aug` = [post_rot 2x2 |
/// post_tran; 0 0 1] (original -> network pixel); `cam_to_bev` = bda4 @ sensor2ego;
/// `bev_to_img` = lift(img_aug) @ K4 @ inverse(cam_to_bev); `bev_aug` = bda4.
fn rig(fx: &HashMap<String, Tensor>) -> RigTensors {
    let k = rows(t(fx, "input.intrinsics"));
    let pr = rows(t(fx, "input.post_rot"));
    let pt = rows(t(fx, "input.post_tran"));
    let s2e = rows(t(fx, "input.sensor2ego"));
    let bda = rows(t(fx, "input.bda"));
    let (b, n) = (t(fx, "input.bda").dim(0).unwrap(), t(fx, "input.intrinsics").dim(1).unwrap());
    let (mut augs, mut c2b, mut b2i, mut bev) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for bi in 0..b {
        let mut bda4: M4 = [0.0; 16];
        for r in 0..3 {
            for c in 0..3 {
                bda4[r * 4 + c] = bda[bi * 9 + r * 3 + c];
            }
        }
        bda4[15] = 1.0;
        bev.extend(bda4);
        for ci in 0..n {
            let o3 = (bi * n + ci) * 9;
            let a = [pr[o3], pr[o3 + 1], pt[(bi * n + ci) * 3], pr[o3 + 3], pr[o3 + 4], pt[(bi * n + ci) * 3 + 1], 0.0, 0.0, 1.0];
            augs.extend(a);
            let o4 = (bi * n + ci) * 16;
            let c = bevcon_core::rig::mat4_mul(&bda4, &s2e[o4..o4 + 16]);
            c2b.extend(c);
            let mut k4: M4 = [0.0; 16];
            for r in 0..3 {
                for cc in 0..3 {
                    k4[r * 4 + cc] = k[o3 + r * 3 + cc];
                }
            }
            k4[15] = 1.0;
            // (u d, v d, d): the 2D affine acts on (u d, v d) with its translation times d
            let lift: M4 = [a[0], a[1], a[2], 0.0, a[3], a[4], a[5], 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
            let inv = bevcon_core::rig::mat4_inv(&c).unwrap();
            b2i.extend(bevcon_core::rig::mat4_mul(&bevcon_core::rig::mat4_mul(&lift, &k4), &inv));
        }
    }
    RigTensors {
        intrinsics: t(fx, "input.intrinsics").clone(),
        cam_to_bev: to_f32(&c2b, &[b, n, 4, 4]),
        img_aug: to_f32(&augs, &[b, n, 3, 3]),
        bev_aug: to_f32(&bev, &[b, 4, 4]),
        bev_to_img: to_f32(&b2i, &[b, n, 4, 4]),
        image_hw: (64, 96),
    }
}

/// The fixture's weights are the checkpoint's keys of exactly these modules: `load_into_varmap`
/// (strict: missing, unexpected and mis-shaped keys are errors) accepts them, and it refuses a
/// fixture that lacks one.
#[test]
fn fixture_weights_load_by_checkpoint_name_with_no_missing_or_extra_key() {
    let s = setup();
    let n = s.vm.data().lock().unwrap().len();
    assert!(n > 200, "{n} variables");
    let w = rows(s.var("pts_bbox_head.task_heads.5.heatmap.1.bias").as_tensor());
    assert_eq!(w, rows(t(&s.fx, "pts_bbox_head.task_heads.5.heatmap.1.bias")));
    let mut fx = s.fx.clone();
    fx.remove("img_bev_encoder_neck.up2.2.running_var");
    assert!(load_into_varmap(&s.vm, &fx, "lss", PREFIXES).is_err());
}

/// `LssView::geometry` places every frustum point (linspace pixels, 8 depth bins) where the
/// reference does under a non-trivial image augmentation (scale ~0.5, flip, rotation, shift)
/// and BEV augmentation (rotation, scale, x / y flip), two samples of two cameras.
#[test]
fn frustum_geometry_matches_reference_under_image_and_bev_augmentation() {
    let s = setup();
    let rig = rig(&s.fx);
    let want = t(&s.fx, "output.geometry");
    let (fh, fw) = (want.dim(3).unwrap(), want.dim(4).unwrap());
    let got = s.view.geometry(&rig, fh, fw, None).unwrap();
    assert_close(&got, want, "frustum points [B, N, D, fH, fW, 3]");
}

/// `LssView::lift`: the depth distribution (softmax over the depth logits of the 1x1 depth net)
/// and the lifted BEV map (sum of depth x context per cell, points outside the grid dropped)
/// equal the reference's. The comparison has teeth: the `centres` frustum misses it.
#[test]
fn lss_lift_depth_distribution_and_bev_map_match_reference() {
    let s = setup();
    let rig = rig(&s.fx);
    let (bev, depth) = s.view.lift(t(&s.fx, "input.feats"), &rig, None, false).unwrap();
    assert_close(&depth, t(&s.fx, "output.depth"), "depth distribution [B, N, D, fH, fW]");
    assert_close(&bev, t(&s.fx, "output.bev"), "lifted BEV map [B, C, 16, 16]");
    // negative control: the same weights with the feature-cell-centre frustum
    let mut c2 = s.cfg.clone();
    c2.img_view_transformer.frustum = FrustumPixels::Centres;
    let vm = VarMap::new();
    let v2 = LssView::new(&c2, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("img_view_transformer")).unwrap();
    load_into_varmap(&vm, &s.fx, "lss", &["input.", "output.", "grad.", "g.", "img_bev", "pts_bbox"]).unwrap();
    let (bev2, _) = v2.lift(t(&s.fx, "input.feats"), &rig, None, false).unwrap();
    let (d, sc) = diff(&bev2, t(&s.fx, "output.bev"), "centres");
    assert!(d > 1e-2 * sc, "the centres frustum should not match the reference: {d} vs {sc}");
}

/// Gradients of sum(bev * g) through the voxel pooling (both depth and context paths) and the
/// depth net: w.r.t. the neck features and `depth_net.weight` / `.bias`.
#[test]
fn lss_lift_gradients_to_features_and_depth_net_match_reference() {
    let s = setup();
    let rig = rig(&s.fx);
    let feats = Var::from_tensor(t(&s.fx, "input.feats")).unwrap();
    let (bev, _) = s.view.lift(feats.as_tensor(), &rig, None, false).unwrap();
    let grads = (bev * t(&s.fx, "g.bev")).unwrap().sum_all().unwrap().backward().unwrap();
    assert_close(grads.get(feats.as_tensor()).expect("no gradient for the features"), t(&s.fx, "grad.lift.feats"), "d/d features");
    for p in ["img_view_transformer.depth_net.weight", "img_view_transformer.depth_net.bias"] {
        let v = s.var(p);
        assert_close(grads.get(v.as_tensor()).unwrap_or_else(|| panic!("no gradient for {p}")), t(&s.fx, &format!("grad.lift.{p}")), &format!("d/d {p}"));
    }
}

fn head_outputs(s: &Setup, bev: &Tensor) -> (Tensor, Vec<(Tensor, Tensor)>) {
    let view = ViewOutput::dense(vec![bev.clone()], s.cfg.bev_grid());
    let feats = s.head.bev_features(&view, false).unwrap();
    let out = s.head.center().forward(&feats, false).unwrap();
    (feats, out.tasks.into_iter().map(|t| (t.heatmap, t.boxes)).collect())
}

/// Eval mode (BN running statistics): the BEV encoder (CustomResNet + FPN_LSS) on the lifted
/// map and every task group's heatmap logits and box codes (reg, height, dim, rot, vel).
#[test]
fn bev_encoder_and_center_head_outputs_match_reference_in_eval_mode() {
    let s = setup();
    let (feats, tasks) = head_outputs(&s, t(&s.fx, "output.bev"));
    assert_close(&feats, t(&s.fx, "output.bev_features"), "BEV encoder output [B, 16, 16, 16]");
    assert_eq!(tasks.len(), 6);
    let sizes: Vec<usize> = tasks.iter().map(|(h, _)| h.dim(1).unwrap()).collect();
    assert_eq!(sizes, vec![1, 2, 2, 1, 2, 2]);
    for (i, (hm, bx)) in tasks.iter().enumerate() {
        assert_close(hm, t(&s.fx, &format!("output.task{i}.heatmap")), &format!("task {i} heatmap"));
        assert_close(bx, t(&s.fx, &format!("output.task{i}.boxes")), &format!("task {i} boxes"));
    }
}

/// Gradients of sum_t sum(heatmap_t * gh_t) + sum(boxes_t * gb_t) through head and encoder:
/// w.r.t. the lifted map and parameters of the encoder's first and last stage, the neck and
/// the head.
#[test]
fn bev_encoder_and_center_head_gradients_match_reference() {
    let s = setup();
    let bev = Var::from_tensor(t(&s.fx, "output.bev")).unwrap();
    let (_, tasks) = head_outputs(&s, bev.as_tensor());
    let mut loss = Tensor::zeros((), DType::F32, &Device::Cpu).unwrap();
    for (i, (hm, bx)) in tasks.iter().enumerate() {
        loss = (loss + (hm * t(&s.fx, &format!("g.task{i}.heatmap"))).unwrap().sum_all().unwrap()).unwrap();
        loss = (loss + (bx * t(&s.fx, &format!("g.task{i}.boxes"))).unwrap().sum_all().unwrap()).unwrap();
    }
    let grads = loss.backward().unwrap();
    assert_close(grads.get(bev.as_tensor()).expect("no gradient for the BEV map"), t(&s.fx, "grad.head.bev"), "d/d lifted BEV map");
    let mut names: Vec<String> = s.fx.keys().filter_map(|k| k.strip_prefix("grad.head.").filter(|p| *p != "bev").map(str::to_string)).collect();
    names.sort();
    assert!(names.len() >= 3, "{names:?}");
    for p in names {
        let v = s.var(&p);
        assert_close(grads.get(v.as_tensor()).unwrap_or_else(|| panic!("no gradient for {p}")), t(&s.fx, &format!("grad.head.{p}")), &format!("d/d {p}"));
    }
}
