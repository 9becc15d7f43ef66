//! Parity with a PyTorch reference of the Sparse4D v1 pieces written from
//! `shared/spec/families.md` ("Sparse4D v1") and the conventions this crate documents:
//! `scripts/sparse4d_fixtures.py` writes `tests/fixtures/sparse4d.safetensors` (weights under
//! bevcon's names below `head.`, the inputs, outputs and gradients of a fixed random cotangent;
//! see the script's docstring). Every comparison: max |rust - reference| <= 1e-4 * max
//! |reference| (+ 1e-7), in f32.

use std::collections::HashMap;
use std::path::PathBuf;

use bevcon_core::rig::RigTensors;
use bevcon_layers::deform_agg::AggregationMaps;
use bevcon_layers::fpn::FpnConfig;
use bevcon_layers::weights::load_into_varmap;
use bevcon_sparse4d::aggregation::{depth_loss, DepthReweight, FeatureAggregation};
use bevcon_sparse4d::anchor::{anchor_to_code, fixed_scale, keypoints, project_points, AnchorEncoder};
use bevcon_sparse4d::config::{DepthModuleConfig, Sparse4dConfig};
use bevcon_sparse4d::decoder::{ClsBranch, Refinement};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

const REL: f64 = 1e-4;
const PREFIXES: &[&str] = &["input.", "output.", "grad.", "g."];

fn fixture() -> HashMap<String, Tensor> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests").join("fixtures").join("sparse4d.safetensors");
    candle_core::safetensors::load(&p, &Device::Cpu).unwrap_or_else(|e| panic!("{}: {e} (run scripts/sparse4d_fixtures.py)", p.display()))
}

fn t<'a>(fx: &'a HashMap<String, Tensor>, k: &str) -> &'a Tensor {
    fx.get(k).unwrap_or_else(|| panic!("fixture key {k} missing"))
}

fn f64s(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

/// max |a - b| and max |b| over the elements where `mask` (if given) is true.
fn diff_masked(a: &Tensor, b: &Tensor, mask: Option<&[bool]>, what: &str) -> (f64, f64) {
    assert_eq!(a.dims(), b.dims(), "{what}: shapes differ");
    let (a, b) = (f64s(a), f64s(b));
    let (mut d, mut s) = (0f64, 0f64);
    for i in 0..a.len() {
        if mask.is_none_or(|m| m[i]) {
            assert!(a[i].is_finite(), "{what}: element {i} is {}", a[i]);
            d = d.max((a[i] - b[i]).abs());
            s = s.max(b[i].abs());
        }
    }
    (d, s)
}

fn check(d: f64, s: f64, what: &str) {
    eprintln!("{what}: max abs diff {d:.3e}, max |ref| {s:.3e}, ratio {:.3e}", d / s.max(1e-30));
    assert!(s > 0.0, "{what}: the reference is all zero");
    assert!(d <= REL * s + 1e-7, "{what}: max abs diff {d} > {REL} * {s}");
}

/// Asserts max |a - b| <= 1e-4 max |b| + 1e-7 (and that b is not all zero); prints the numbers.
fn assert_close(a: &Tensor, b: &Tensor, what: &str) {
    let (d, s) = diff_masked(a, b, None, what);
    check(d, s, what);
}

/// The fixture's sizes as a `Sparse4dConfig` (the structure of `r101()`): 16 channels, 4
/// groups, 2 cameras, 3 fixed (asymmetric) + 2 learned keypoints, 3 neck levels, a depth module
/// of 1 FFN (12 bins 1 .. 56 step 5), 64 x 96 input.
fn cfg() -> Sparse4dConfig {
    let r = Sparse4dConfig::r101();
    let c = Sparse4dConfig {
        embed_dims: 16,
        num_groups: 4,
        num_cams: 2,
        input_hw: Some([64, 96]),
        fix_scale: vec![[0.0, 0.0, 0.0], [0.45, 0.0, 0.0], [0.0, -0.45, 0.3]],
        num_learnable_pts: 2,
        img_neck: FpnConfig { out_channels: 16, num_outs: 3, ..r.img_neck.clone() },
        depth_module: DepthModuleConfig { ffn_layers: 1, ..DepthModuleConfig::default() },
        ..r
    };
    c.validate().unwrap();
    c
}

struct Setup {
    fx: HashMap<String, Tensor>,
    vm: VarMap,
    cfg: Sparse4dConfig,
    encoder: AnchorEncoder,
    agg: FeatureAggregation,
    depth: DepthReweight,
    refine: Refinement,
    cls: ClsBranch,
    rig: RigTensors,
}

/// Every module built in one VarMap under its `head.`-relative path (`anchor_encoder`,
/// `layers.2`, `layers.6`, `layers.6.cls_layers`, `depth_module`), every variable set from the
/// fixture with the strict key check (no missing, unexpected or mis-shaped key).
fn setup() -> Setup {
    let fx = fixture();
    let cfg = cfg();
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let encoder = AnchorEncoder::new(cfg.embed_dims, vb.pp("anchor_encoder")).unwrap();
    let agg = FeatureAggregation::new(&cfg, vb.pp("layers.2")).unwrap();
    let refine = Refinement::new(&cfg, vb.pp("layers.6")).unwrap();
    let cls = ClsBranch::new(cfg.embed_dims, cfg.num_classes, vb.pp("layers.6.cls_layers")).unwrap();
    let depth = DepthReweight::new(&cfg.depth_module, cfg.embed_dims, vb.pp("depth_module")).unwrap();
    load_into_varmap(&vm, &fx, "sparse4d.safetensors", PREFIXES).unwrap();
    let fix = f64s(t(&fx, "input.fix_scale"));
    let want: Vec<f64> = cfg.fix_scale.iter().flatten().map(|&v| v as f32 as f64).collect();
    assert_eq!(fix, want, "the fixture's fixed keypoints");
    let rig = rig(&fx);
    Setup { fx, vm, cfg, encoder, agg, depth, refine, cls, rig }
}

impl Setup {
    fn var(&self, name: &str) -> Var {
        self.vm.data().lock().unwrap().get(name).unwrap_or_else(|| panic!("no variable {name}")).clone()
    }
    fn input(&self, k: &str) -> &Tensor {
        t(&self.fx, &format!("input.{k}"))
    }
    fn levels(&self) -> Vec<Tensor> {
        (0..self.cfg.num_levels()).map(|l| self.input(&format!("level{l}")).clone()).collect()
    }
    /// Compares the gradients in `grads` of `vars` (name, var) and of every parameter the
    /// fixture has under `grad.{piece}.` (other than the names in `vars`).
    fn check_grads(&self, grads: &GradStore, piece: &str, vars: &[(&str, &Var)]) {
        for (name, v) in vars {
            let got = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{piece}: no gradient for {name}"));
            assert_close(got, t(&self.fx, &format!("grad.{piece}.{name}")), &format!("{piece}: d/d {name}"));
        }
        let pre = format!("grad.{piece}.");
        let mut params: Vec<String> = self.fx.keys().filter_map(|k| k.strip_prefix(&pre)).filter(|p| p.contains('.')).map(str::to_string).collect();
        params.sort();
        assert!(!params.is_empty(), "{piece}: no parameter gradients in the fixture");
        for p in params {
            let v = self.var(&p);
            let got = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{piece}: no gradient for {p}"));
            assert_close(got, t(&self.fx, &format!("grad.{piece}.{p}")), &format!("{piece}: d/d {p}"));
        }
    }
}

/// The rig: only `bev_to_img` and `image_hw` matter to Sparse4D; the others are identities.
fn rig(fx: &HashMap<String, Tensor>) -> RigTensors {
    let m = t(fx, "input.bev_to_img").clone();
    let (b, n) = (m.dim(0).unwrap(), m.dim(1).unwrap());
    let hw = f64s(t(fx, "input.image_hw"));
    let eye = |d: usize, k: usize| Tensor::eye(d, DType::F32, &Device::Cpu).unwrap().unsqueeze(0).unwrap().broadcast_as((k, d, d)).unwrap().contiguous().unwrap();
    RigTensors {
        intrinsics: eye(3, b * n).reshape((b, n, 3, 3)).unwrap(),
        cam_to_bev: eye(4, b * n).reshape((b, n, 4, 4)).unwrap(),
        img_aug: eye(3, b * n).reshape((b, n, 3, 3)).unwrap(),
        bev_aug: eye(4, b),
        bev_to_img: m,
        image_hw: (hw[0] as usize, hw[1] as usize),
    }
}

fn var(t: &Tensor) -> Var {
    Var::from_tensor(t).unwrap()
}

fn dot(a: &Tensor, g: &Tensor) -> Tensor {
    (a * g).unwrap().sum_all().unwrap()
}

/// The fixture's weights are exactly the variables of the five modules built at their
/// `head.`-relative paths: the strict loader accepts them, and refuses a fixture that lacks one.
#[test]
fn sparse4d_fixture_weights_load_by_bevcon_name_with_no_missing_or_extra_key() {
    let s = setup();
    let n = s.vm.data().lock().unwrap().len();
    assert!(n > 60, "{n} variables");
    for k in ["layers.6.layers.11.scale", "depth_module.depth_fc.0.layers.0.0.weight", "layers.2.kps_generator.learnable_fc.weight"] {
        assert_eq!(f64s(s.var(k).as_tensor()), f64s(t(&s.fx, k)), "{k}");
    }
    let mut fx = s.fx.clone();
    fx.remove("anchor_encoder.output_fc.5.bias");
    assert!(load_into_varmap(&s.vm, &fx, "sparse4d", PREFIXES).is_err());
}

/// `AnchorEncoder`: the pos / size / yaw / vel `(Linear, ReLU, LN) x 2` embeddings summed,
/// then `output_fc`; values and gradients (anchor, first and last layers of the MLPs).
#[test]
fn sparse4d_anchor_encoder_sums_four_mlps_then_output_mlp_as_reference() {
    let s = setup();
    let anchor = var(s.input("anchor"));
    let enc = s.encoder.forward(anchor.as_tensor()).unwrap();
    assert_close(&enc, t(&s.fx, "output.enc"), "anchor embedding [B, A, C]");
    let grads = dot(&enc, t(&s.fx, "g.enc")).backward().unwrap();
    s.check_grads(&grads, "enc", &[("anchor", &anchor)]);
}

/// Keypoints: the scales (fixed, then `sigmoid(learnable_fc(f)) - 0.5`) times `[l, w, h]`,
/// rotated by the anchor's (sin, cos), moved to its centre: by `keypoints` on the reference's
/// scales and by `FeatureAggregation::keypoints` (learned part included).
#[test]
fn sparse4d_keypoints_scale_length_width_height_and_rotate_by_sin_cos_as_reference() {
    let s = setup();
    let (anchor, feature) = (s.input("anchor"), s.input("feature"));
    let (b, a) = (anchor.dim(0).unwrap(), anchor.dim(1).unwrap());
    let want = t(&s.fx, "output.kp");
    assert_close(&keypoints(anchor, s.input("scale")).unwrap(), want, "keypoints of the reference's scales [B, A, P, 3]");
    let fixed = fixed_scale(&s.cfg.fix_scale, b, a, DType::F32, &Device::Cpu).unwrap();
    assert_close(&fixed, &s.input("scale").narrow(2, 0, s.cfg.fix_scale.len()).unwrap(), "fixed scales");
    assert_close(&s.agg.keypoints(anchor, feature).unwrap(), want, "FeatureAggregation::keypoints [B, A, P, 3]");
    // negative control: the reference's own box convention (x scale on w) gives other points
    let swapped = Tensor::cat(&[&anchor.narrow(2, 0, 3).unwrap(), &anchor.narrow(2, 4, 1).unwrap(), &anchor.narrow(2, 3, 1).unwrap(), &anchor.narrow(2, 5, 6).unwrap()], 2).unwrap();
    let (d, sc) = diff_masked(&keypoints(&swapped, s.input("scale")).unwrap(), want, None, "swapped");
    assert!(d > 1e-2 * sc, "swapping w and l should move the keypoints: {d} vs {sc}");
}

/// `project_points`: `bev_to_img`, division by the depth clamped at 1e-5, normalised by the
/// network input's (W, H); points in front of a camera (in and outside the image) and behind
/// it (far outside), each compared against its own scale.
#[test]
fn sparse4d_projection_divides_by_clamped_depth_and_normalises_by_input_size_as_reference() {
    let s = setup();
    let kp = t(&s.fx, "output.kp");
    let (b, a, p, _) = kp.dims4().unwrap();
    let uv = project_points(&kp.reshape((b, a * p, 3)).unwrap(), &s.rig).unwrap();
    let want = t(&s.fx, "output.uv");
    let depth = f64s(t(&s.fx, "output.cam_depth"));
    let front: Vec<bool> = depth.iter().flat_map(|&d| [d > 1e-5; 2]).collect();
    let behind: Vec<bool> = front.iter().map(|f| !f).collect();
    assert!(front.iter().any(|&f| f) && behind.iter().any(|&f| f));
    let (d, sc) = diff_masked(&uv, want, Some(&front), "front");
    check(d, sc, "projected points in front of a camera [B, A P, N, 2]");
    let (d, sc) = diff_masked(&uv, want, Some(&behind), "behind");
    check(d, sc, "projected points behind a camera");
    assert!(sc > 1e4, "points behind a camera land far outside: {sc}");
    let inside = f64s(want).chunks(2).zip(depth.iter()).filter(|(c, &d)| d > 1e-5 && c.iter().all(|v| (0.0..=1.0).contains(v))).count();
    let outside = depth.iter().filter(|&&d| d > 1e-5).count() - inside;
    assert!(inside >= 10 && outside >= 10, "inside {inside}, outside in front {outside}");
}

/// Gradients of sum(kp g_kp) + sum(uv g_uv) (g_uv zero behind a camera) through the learned
/// scales, the keypoints and the projection: w.r.t. the anchors, the instance features and
/// `learnable_fc`.
#[test]
fn sparse4d_keypoint_and_projection_gradients_match_reference() {
    let s = setup();
    let (anchor, feature) = (var(s.input("anchor")), var(s.input("feature")));
    let kp = s.agg.keypoints(anchor.as_tensor(), feature.as_tensor()).unwrap();
    let (b, a, p, _) = kp.dims4().unwrap();
    let uv = project_points(&kp.reshape((b, a * p, 3)).unwrap(), &s.rig).unwrap();
    let loss = (dot(&kp, t(&s.fx, "g.kp")) + dot(&uv, t(&s.fx, "g.uv"))).unwrap();
    let grads = loss.backward().unwrap();
    s.check_grads(&grads, "kp", &[("anchor", &anchor), ("feature", &feature)]);
}

/// `DepthReweight::confidence`: softmax over the 12 bins of `depth_fc` (1 residual FFN +
/// Linear), at the anchor's range (one anchor at 59 m, clamped into the bins) by the two nearest
/// bins' linear weights over the sum of their squares.
#[test]
fn sparse4d_depth_confidence_at_anchor_range_matches_reference() {
    let s = setup();
    let anchor = s.input("anchor");
    assert_eq!(s.depth.depths().len(), 12);
    let conf = s.depth.confidence(s.input("conf_features"), &anchor.narrow(2, 0, 2).unwrap()).unwrap();
    assert_close(&conf, t(&s.fx, "output.conf"), "depth confidence [B, A, P, 1]");
}

fn aggregate(s: &Setup, levels: &[Tensor], feature: &Tensor, anchor: &Tensor, embed: &Tensor, depth: bool) -> Tensor {
    let maps = AggregationMaps::new(levels).unwrap();
    s.agg.forward(feature, anchor, embed, &maps, &s.rig, depth.then_some(&s.depth), false).unwrap()
}

/// One `FeatureAggregation` (eval): keypoints, weights_fc softmax jointly over (camera, level,
/// point) per group, bilinear sampling (zero padding, align_corners false) of 3 levels in 2
/// cameras, weighted sum, depth re-weighting per keypoint, sum over keypoints, output_proj,
/// residual; with and without the depth module.
#[test]
fn sparse4d_feature_aggregation_with_depth_reweighting_matches_reference() {
    let s = setup();
    let (f, a, e) = (s.input("feature"), s.input("anchor"), s.input("embed"));
    let out = aggregate(&s, &s.levels(), f, a, e, true);
    assert_close(&out, t(&s.fx, "output.agg"), "aggregation with depth re-weighting [B, A, C]");
    assert_close(&(&out - f).unwrap(), &(t(&s.fx, "output.agg") - f).unwrap(), "aggregation update (output - residual)");
    let out = aggregate(&s, &s.levels(), f, a, e, false);
    assert_close(&out, t(&s.fx, "output.agg_nodepth"), "aggregation without depth module [B, A, C]");
    // the re-weighting matters in this fixture
    let (d, sc) = diff_masked(t(&s.fx, "output.agg_nodepth"), t(&s.fx, "output.agg"), None, "depth effect");
    assert!(d > 0.1 * sc, "the depth re-weighting should change the output: {d} vs {sc}");
}

/// Gradients of sum(out g) through one aggregation: w.r.t. every level, the anchors, the
/// instance features, the anchor embedding, `weights_fc`, `learnable_fc`, `output_proj` and the
/// depth module.
#[test]
fn sparse4d_feature_aggregation_gradients_to_maps_anchor_feature_embed_and_weights_match_reference() {
    let s = setup();
    let lv: Vec<Var> = s.levels().iter().map(var).collect();
    let lt: Vec<Tensor> = lv.iter().map(|v| v.as_tensor().clone()).collect();
    let (f, a, e) = (var(s.input("feature")), var(s.input("anchor")), var(s.input("embed")));
    let out = aggregate(&s, &lt, f.as_tensor(), a.as_tensor(), e.as_tensor(), true);
    let grads = dot(&out, t(&s.fx, "g.agg")).backward().unwrap();
    let names: Vec<String> = (0..lv.len()).map(|l| format!("level{l}")).collect();
    let mut vars: Vec<(&str, &Var)> = names.iter().map(String::as_str).zip(lv.iter()).collect();
    vars.extend([("anchor", &a), ("feature", &f), ("embed", &e)]);
    s.check_grads(&grads, "agg", &vars);
}

/// `Refinement`: (Linear, ReLU, Linear, ReLU, LN) x 2, Linear(C, 11), per-value scale; x, y, z and
/// log sizes residual on the anchor, sin / cos direct, velocity = out / 0.5 s + the anchor's;
/// values and gradients (anchor, feature, embedding, weights, the scale).
#[test]
fn sparse4d_refinement_residual_centre_size_direct_yaw_velocity_over_dt_matches_reference() {
    let s = setup();
    let (f, a, e) = (var(s.input("feature")), var(s.input("anchor")), var(s.input("embed")));
    let out = s.refine.forward(f.as_tensor(), a.as_tensor(), e.as_tensor()).unwrap();
    assert_close(&out, t(&s.fx, "output.refine"), "refined anchor [B, A, 11]");
    let code = anchor_to_code(&out).unwrap();
    let want = anchor_to_code(t(&s.fx, "output.refine")).unwrap();
    assert_close(&code, &want, "box code of the refined anchor [B, A, 10]");
    let grads = dot(&out, t(&s.fx, "g.refine")).backward().unwrap();
    s.check_grads(&grads, "refine", &[("anchor", &a), ("feature", &f), ("embed", &e)]);
}

/// `ClsBranch`: (Linear, ReLU, LN) x 2 -> Linear(C, 10); logits and gradients.
#[test]
fn sparse4d_cls_branch_logits_and_gradients_match_reference() {
    let s = setup();
    let f = var(s.input("feature"));
    let out = s.cls.forward(f.as_tensor()).unwrap();
    assert_close(&out, t(&s.fx, "output.cls"), "class logits [B, A, 10]");
    let grads = dot(&out, t(&s.fx, "g.cls")).backward().unwrap();
    s.check_grads(&grads, "cls", &[("feature", &f)]);
}

/// `depth_loss`: the fixed keypoints of the ground-truth anchors (3 and 2 boxes, so the second
/// sample is padded), features the mean over cameras and levels of the bilinear samples,
/// `-log(conf)` summed, divided by the 5 boxes and the 3 fixed points; value and gradients
/// (maps, ground-truth anchors, depth module).
#[test]
fn sparse4d_depth_loss_value_and_gradients_match_reference() {
    let s = setup();
    let lv: Vec<Var> = s.levels().iter().map(var).collect();
    let lt: Vec<Tensor> = lv.iter().map(|v| v.as_tensor().clone()).collect();
    let maps = AggregationMaps::new(&lt).unwrap();
    let gt: Vec<Var> = (0..2).map(|i| var(s.input(&format!("gt{i}")))).collect();
    let gtt: Vec<Tensor> = gt.iter().map(|v| v.as_tensor().clone()).collect();
    assert_ne!(gtt[0].dim(1).unwrap(), gtt[1].dim(1).unwrap());
    let loss = depth_loss(&s.depth, &s.cfg.fix_scale, &gtt, &maps, &s.rig).unwrap();
    assert_close(&loss, t(&s.fx, "output.depth_loss"), "depth loss");
    let grads = loss.backward().unwrap();
    let names: Vec<String> = (0..lv.len()).map(|l| format!("level{l}")).chain((0..gt.len()).map(|i| format!("gt{i}"))).collect();
    let vars: Vec<(&str, &Var)> = names.iter().map(String::as_str).zip(lv.iter().chain(gt.iter())).collect();
    s.check_grads(&grads, "depth", &vars);
}
