//! The joint model on the mock families: gradient routing, the EMA twin, BEVCon off = the
//! baseline, the loss terms.

mod fixtures;

use std::collections::HashMap;

use bevcon_core::bevcon::{Bevcon, BevconConfig, BevconLosses, PairView, ScheduleKind, WeightSchedule};
use bevcon_core::detector::{Detector, DetectorInput, LossTerms};
use bevcon_core::ema::EmaTwin;
use bevcon_core::targets::{Box2d, BoxTargets};
use bevcon_train::init::seeded_var_builder;
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use fixtures::{max_abs, mock_detector, mock_sparse_detector, scalar, MockDetector, MockEncoder, MockSparseDetector};

struct Views {
    ia: DetectorInput,
    ib: DetectorInput,
    ta: Vec<BoxTargets>,
    tb: Vec<BoxTargets>,
    ba: Vec<Box2d>,
    bb: Vec<Box2d>,
}

impl Views {
    fn new() -> Self {
        let (ta, tb) = fixtures::pair_targets().unwrap();
        let (ba, bb) = fixtures::pair_boxes2d();
        Self { ia: fixtures::input(1).unwrap(), ib: fixtures::input(2).unwrap(), ta, tb, ba, bb }
    }
    fn a(&self) -> PairView<'_> {
        PairView { input: &self.ia, targets: &self.ta, boxes2d: &self.ba }
    }
    fn b(&self) -> PairView<'_> {
        PairView { input: &self.ib, targets: &self.tb, boxes2d: &self.bb }
    }
}

fn on() -> BevconConfig {
    BevconConfig { enabled: true, proj_dim: 8, ..BevconConfig::default() }
}

fn twin(vm: &VarMap, cfg: &BevconConfig) -> EmaTwin {
    EmaTwin::new(vm, DType::F32, &Device::Cpu, cfg.ema_momentum, cfg.ema_train_mode, |vb| MockEncoder::new(vb.pp("encoder"))).unwrap()
}

fn build(det: &MockDetector, vm: &VarMap, cfg: BevconConfig) -> Bevcon {
    build_in(det, vm, cfg, VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu))
}

/// [`build`] with the projection heads drawn from the engine's seeded store (with
/// `fixtures::mock_detector_seeded`, the whole model's initial values are a function of `seed`).
fn build_seeded(det: &MockDetector, vm: &VarMap, cfg: BevconConfig, seed: u64) -> Bevcon {
    build_in(det, vm, cfg, seeded_var_builder(vm, seed, DType::F32, &Device::Cpu))
}

fn build_in(det: &MockDetector, vm: &VarMap, cfg: BevconConfig, vb: VarBuilder) -> Bevcon {
    let ema = if cfg.active() { Some(twin(vm, &cfg)) } else { None };
    Bevcon::new(cfg, det, &[fixtures::C_IMG, fixtures::C_IMG], ema, vb.pp("bevcon")).unwrap()
}

/// The sum of the terms whose name starts with `prefix`.
fn part(l: &BevconLosses, prefix: &str) -> Tensor {
    let mut t = LossTerms::default();
    for (n, v) in &l.terms.terms {
        if n.starts_with(prefix) {
            t.push(n.clone(), v.clone());
        }
    }
    t.total().unwrap_or_else(|_| panic!("no term {prefix}*"))
}

/// The online variables by name.
fn vars(vm: &VarMap) -> HashMap<String, Tensor> {
    vm.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect()
}

/// Whether `g` has a non-zero gradient for variable `t`.
fn reaches(g: &GradStore, t: &Tensor) -> bool {
    g.get(t).map(|x| max_abs(x) > 0.0).unwrap_or(false)
}

fn log(l: &BevconLosses, name: &str) -> f64 {
    l.logs.iter().find(|(n, _)| n == name).map(|x| x.1).unwrap_or_else(|| panic!("no log {name}"))
}

#[test]
fn gradients_reach_exactly_the_parameter_groups_each_loss_should_reach() {
    let (det, vm) = mock_detector().unwrap();
    let bc = build(&det, &vm, on());
    let v = Views::new();
    let out = bc.losses(&det, &v.a(), &v.b()).unwrap();
    let names: Vec<&str> = out.terms.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, vec!["mock.mse", "ins.l0", "ins.l1", "ins.l2", "pers.p0", "pers.p1"]);
    let g_all = out.terms.total().unwrap().backward().unwrap();
    let g_ins = part(&out, "ins.").backward().unwrap();
    let g_pers = part(&out, "pers.").backward().unwrap();
    let g_det = part(&out, "mock.").backward().unwrap();
    // The EMA twin: no gradient at all, from any loss.
    let ema = bc.ema().unwrap();
    assert!(!ema.names().is_empty());
    for var in ema.varmap().all_vars() {
        for g in [&g_all, &g_ins, &g_pers] {
            assert!(g.get(var.as_tensor()).is_none(), "an EMA variable got a gradient");
        }
    }
    let on = vars(&vm);
    let t = |n: &str| on.get(n).unwrap_or_else(|| panic!("no variable {n}"));
    // Online backbone: from L_in (through the view transform on the online branch; the mock
    // lifts level 0 only) and from L_pers (both levels).
    for n in ["encoder.conv0.weight", "encoder.conv0.bias", "encoder.bn0.weight", "encoder.bn0.bias"] {
        assert!(reaches(&g_ins, t(n)), "L_in does not reach {n}");
        assert!(reaches(&g_pers, t(n)), "L_pers does not reach {n}");
    }
    assert!(reaches(&g_pers, t("encoder.conv1.weight")), "L_pers does not reach the level-1 conv");
    // BatchNorm running statistics never get gradient.
    for n in ["encoder.bn0.running_mean", "encoder.bn0.running_var"] {
        assert!(g_all.get(t(n)).is_none(), "{n} got a gradient");
    }
    // View transform: from L_in and L_det, not from L_pers.
    for n in ["vt.lift.weight", "vt.mix1.weight", "vt.mix2.weight"] {
        assert!(reaches(&g_ins, t(n)), "L_in does not reach {n}");
        assert!(reaches(&g_det, t(n)), "L_det does not reach {n}");
        assert!(g_pers.get(t(n)).is_none(), "L_pers reached {n}");
    }
    // Head: L_det only.
    for n in ["head.out.weight", "head.out.bias"] {
        assert!(reaches(&g_det, t(n)));
        assert!(g_ins.get(t(n)).is_none() && g_pers.get(t(n)).is_none(), "a contrast loss reached {n}");
    }
    // Projection heads: each from its own loss.
    let ins_heads: Vec<&String> = on.keys().filter(|k| k.starts_with("bevcon.ins.")).collect();
    let pers_heads: Vec<&String> = on.keys().filter(|k| k.starts_with("bevcon.pers.")).collect();
    assert_eq!((ins_heads.len(), pers_heads.len()), (4, 8));
    for n in ins_heads {
        assert!(g_ins.get(t(n)).is_some() && g_pers.get(t(n)).is_none(), "{n}");
    }
    for n in pers_heads {
        assert!(g_pers.get(t(n)).is_some() && g_ins.get(t(n)).is_none(), "{n}");
    }
}

/// Seeded initial weights (the engine's store): the target branch's share of the view
/// transform's gradient depends on the initialisation (0.10 to 0.99 of it over 30 of candle's
/// unseeded draws; nothing keeps a bad draw above the 1e-3 bound).
#[test]
fn the_view_transform_gets_gradient_from_both_branches_the_backbone_from_the_online_one_only() {
    let seed = 0;
    let (det, vm) = fixtures::mock_detector_seeded(seed).unwrap();
    let cfg = BevconConfig { lambda_pers: 0.0, ..on() };
    let mut detached = cfg.clone();
    detached.ins.target_grad = false;
    // Both share the projection head (same names in the same map) and start from the same twin.
    let both = build_seeded(&det, &vm, cfg, seed);
    let online_only = build_seeded(&det, &vm, detached, seed);
    let v = Views::new();
    let l1 = part(&both.losses(&det, &v.a(), &v.b()).unwrap(), "ins.");
    let l2 = part(&online_only.losses(&det, &v.a(), &v.b()).unwrap(), "ins.");
    assert!((scalar(&l1) - scalar(&l2)).abs() < 1e-6, "detaching must not change the value");
    let (g1, g2) = (l1.backward().unwrap(), l2.backward().unwrap());
    let on = vars(&vm);
    for n in ["vt.lift.weight", "vt.mix1.weight", "vt.mix2.weight"] {
        let (a, b) = (g1.get(&on[n]).unwrap(), g2.get(&on[n]).unwrap());
        let diff = max_abs(&(a - b).unwrap());
        assert!(diff > 1e-3 * max_abs(a), "{n}: the EMA branch adds no gradient to the view transform ({diff})");
    }
    // The backbone's gradient is the same with and without the target branch's gradient: the
    // EMA branch never reaches it.
    for n in ["encoder.conv0.weight", "encoder.bn0.weight"] {
        let (a, b) = (g1.get(&on[n]).unwrap(), g2.get(&on[n]).unwrap());
        assert!(max_abs(&(a - b).unwrap()) <= 1e-5 * max_abs(a).max(1e-12), "{n}");
    }
}

#[test]
fn the_ema_twin_starts_as_a_copy_of_the_online_encoder_under_the_same_names() {
    let (_det, vm) = mock_detector().unwrap();
    let ema = twin(&vm, &on());
    let on = vars(&vm);
    let mut enc: Vec<&String> = on.keys().filter(|k| k.starts_with("encoder.")).collect();
    enc.sort();
    assert_eq!(ema.names().iter().collect::<Vec<_>>(), enc);
    assert!(ema.names().iter().any(|n| n == "encoder.bn0.running_mean") && ema.names().iter().any(|n| n == "encoder.bn0.running_var"));
    for (n, t) in ema.named_tensors().unwrap() {
        assert_eq!(max_abs(&(t - &on[&n]).unwrap()), 0.0, "{n}");
    }
}

#[test]
fn the_ema_update_applies_the_formula_to_every_variable_running_statistics_included() {
    let (det, vm) = mock_detector().unwrap();
    let cfg = BevconConfig { ema_momentum: 0.9, ..on() };
    let bc = build(&det, &vm, cfg);
    let v = Views::new();
    let out = bc.losses(&det, &v.a(), &v.b()).unwrap();
    let mut opt = candle_nn::SGD::new(vm.all_vars(), 0.5).unwrap();
    opt.backward_step(&out.terms.total().unwrap()).unwrap();
    let ema = bc.ema().unwrap();
    let before = ema.named_tensors().unwrap();
    let online: HashMap<String, Tensor> = vars(&vm).into_iter().map(|(k, t)| (k, t.copy().unwrap())).collect();
    // Non-trivial: the step moved the weights and both forwards moved their running statistics
    // (on different images), so the twin and the online encoder differ before the update.
    for n in ["encoder.conv0.weight", "encoder.bn0.weight", "encoder.bn0.running_mean", "encoder.bn0.running_var"] {
        assert!(max_abs(&(&before[n] - &online[n]).unwrap()) > 1e-6, "{n} equal before the update");
    }
    bc.after_step().unwrap();
    let after = ema.named_tensors().unwrap();
    assert_eq!(after.len(), ema.names().len());
    for (n, a) in &after {
        let want = ((&before[n] * 0.9).unwrap() + (&online[n] * 0.1).unwrap()).unwrap();
        assert!(max_abs(&(a - want).unwrap()) < 1e-6, "{n} does not follow the EMA formula");
    }
}

#[test]
fn the_ema_checkpoint_round_trips_and_rejects_missing_or_unknown_names() {
    let (_det, vm) = mock_detector().unwrap();
    let ema = twin(&vm, &BevconConfig { ema_momentum: 0.5, ..on() });
    let saved = ema.named_tensors().unwrap();
    // Move the online weights, then the twin.
    for var in vm.all_vars() {
        var.set(&(var.as_tensor() + 1.0).unwrap()).unwrap();
    }
    ema.update().unwrap();
    let moved = ema.named_tensors().unwrap();
    assert!(moved.iter().all(|(n, t)| max_abs(&(t - &saved[n]).unwrap()) > 0.4));
    ema.load_named(&saved).unwrap();
    for (n, t) in ema.named_tensors().unwrap() {
        assert_eq!(max_abs(&(t - &saved[&n]).unwrap()), 0.0, "{n}");
    }
    let mut missing = saved.clone();
    missing.remove("encoder.bn0.running_var");
    assert!(ema.load_named(&missing).is_err());
    let mut extra = saved.clone();
    extra.insert("encoder.nope".into(), Tensor::zeros(1, DType::F32, &Device::Cpu).unwrap());
    assert!(ema.load_named(&extra).is_err());
}

#[test]
fn bevcon_off_is_exactly_the_baseline_detector() {
    let off_cfgs = [BevconConfig::default(), BevconConfig { enabled: true, lambda_in: 0.0, lambda_pers: 0.0, ..BevconConfig::default() }];
    for cfg in off_cfgs {
        let (det, vm) = mock_detector().unwrap();
        let n0 = vm.all_vars().len();
        let bc = build(&det, &vm, cfg.clone());
        assert_eq!(vm.all_vars().len(), n0, "{cfg:?}: BEVCon off added variables");
        assert!(bc.ema().is_none() && bc.instance().is_none() && bc.perspective().is_none());
        let v = Views::new();
        let got = bc.losses(&det, &v.a(), &v.b()).unwrap();
        let base = det.losses(&v.ia, &v.ta).unwrap();
        let gn: Vec<&String> = got.terms.terms.iter().map(|t| &t.0).collect();
        let bn: Vec<&String> = base.terms.iter().map(|t| &t.0).collect();
        assert_eq!(gn, bn);
        assert_eq!(scalar(&got.terms.total().unwrap()).to_bits(), scalar(&base.total().unwrap()).to_bits());
        assert!(got.logs.is_empty());
        // An EMA twin handed to an inactive BEVCon is refused (it would be extra parameters).
        let r = Bevcon::new(cfg, &det, &[4, 4], Some(twin(&vm, &on())), VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu));
        assert!(r.is_err());
    }
    // On, it adds the projection heads and needs a twin.
    let (det, vm) = mock_detector().unwrap();
    let n0 = vm.all_vars().len();
    let _bc = build(&det, &vm, on());
    assert_eq!(vm.all_vars().len(), n0 + 4 + 8);
    assert!(Bevcon::new(on(), &det, &[4, 4], None, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).is_err());
}

#[test]
fn a_detectors_image_loss_is_part_of_the_detection_loss_on_and_off_and_reaches_the_online_encoder_only() {
    let v = Views::new();
    for cfg in [BevconConfig::default(), on()] {
        let (mut det, vm) = mock_detector().unwrap();
        det.image_loss = true;
        let bc = build(&det, &vm, cfg.clone());
        let got = bc.losses(&det, &v.a(), &v.b()).unwrap();
        let names: Vec<&str> = got.terms.terms.iter().map(|t| t.0.as_str()).collect();
        assert_eq!(names.iter().filter(|n| **n == "mock.img").count(), 1, "{cfg:?}: {names:?}");
        assert_eq!(names[..2], ["mock.mse", "mock.img"], "the image loss follows the head's terms");
        // Its value is the online view's (features of view a), as the detector alone computes it.
        let base = det.losses(&v.ia, &v.ta).unwrap();
        assert_eq!(base.terms.iter().map(|t| t.0.as_str()).collect::<Vec<_>>(), ["mock.mse", "mock.img"]);
        assert_eq!(scalar(&part(&got, "mock.img")).to_bits(), scalar(&base.terms[1].1).to_bits());
        let g = part(&got, "mock.img").backward().unwrap();
        let vs = vars(&vm);
        assert!(vs.iter().any(|(k, t)| k.starts_with("encoder.") && reaches(&g, t)), "no gradient to the online encoder");
        for (k, t) in &vs {
            if !k.starts_with("encoder.") {
                assert!(!reaches(&g, t), "{cfg:?}: the image loss reached {k}");
            }
        }
        if let Some(ema) = bc.ema() {
            for t in ema.varmap().all_vars() {
                assert!(!reaches(&g, t.as_tensor()), "the image loss reached the EMA twin");
            }
        }
    }
}

#[test]
fn a_zero_lambda_builds_and_runs_only_the_other_branch() {
    // The ablation rows "instance only" and "perspective only" (lambda_pers 0 / lambda_in 0).
    for (cfg, ins, pers) in [(BevconConfig { lambda_pers: 0.0, ..on() }, true, false), (BevconConfig { lambda_in: 0.0, ..on() }, false, true)] {
        let (det, vm) = mock_detector().unwrap();
        let n0 = vm.all_vars().len();
        let bc = build(&det, &vm, cfg.clone());
        assert_eq!((bc.instance().is_some(), bc.perspective().is_some()), (ins, pers), "{cfg:?}");
        assert!(bc.ema().is_some(), "either branch needs the EMA twin");
        assert_eq!(vm.all_vars().len(), n0 + if ins { 4 } else { 8 }, "{cfg:?}: only the active branch's projection heads");
        let v = Views::new();
        let got = bc.losses(&det, &v.a(), &v.b()).unwrap();
        let names: Vec<&str> = got.terms.terms.iter().map(|t| t.0.as_str()).chain(got.logs.iter().map(|l| l.0.as_str())).collect();
        assert_eq!(names.iter().any(|n| n.starts_with("ins")), ins, "{names:?}");
        assert_eq!(names.iter().any(|n| n.starts_with("pers")), pers, "{names:?}");
    }
}

/// Seeded initial weights (the engine's store): the tolerances are absolute, and the size of
/// the terms (the mock head's squared error above all) depends on the initialisation; with
/// candle's unseeded draws the f32 total of a large draw missed 1e-5 (9 of 3000 draws).
#[test]
fn the_terms_are_the_detector_loss_plus_lambda_weighted_contrast_terms() {
    let seed = 0;
    let (det, vm) = fixtures::mock_detector_seeded(seed).unwrap();
    let cfg = BevconConfig { lambda_in: 0.5, lambda_pers: 2.0, ..on() };
    let bc = build_seeded(&det, &vm, cfg, seed);
    let v = Views::new();
    let out = bc.losses(&det, &v.a(), &v.b()).unwrap();
    let (ins, pers) = (scalar(&part(&out, "ins.")), scalar(&part(&out, "pers.")));
    assert_eq!(log(&out, "ins.pairs"), 6.0);
    assert_eq!(log(&out, "pers.pairs"), 6.0);
    let raw_in = 4.0 * log(&out, "ins.raw.l0") + 2.0 * log(&out, "ins.raw.l1") + log(&out, "ins.raw.l2");
    assert!((log(&out, "ins.raw") - raw_in).abs() < 1e-5);
    assert!((ins - 0.5 * raw_in).abs() < 1e-5 && (log(&out, "ins") - ins).abs() < 1e-5);
    let raw_pers = (log(&out, "pers.raw.p0") + log(&out, "pers.raw.p1")) / 2.0;
    assert!((pers - 2.0 * raw_pers).abs() < 1e-5 && (log(&out, "pers") - pers).abs() < 1e-5);
    let det_term = scalar(&part(&out, "mock."));
    assert!((scalar(&out.terms.total().unwrap()) - (det_term + ins + pers)).abs() < 1e-5);
    // (Eq. 1 without the positive in the denominator can be negative: only non-zero, finite.)
    assert!(raw_in.is_finite() && raw_pers.is_finite() && raw_in != 0.0 && raw_pers != 0.0);
}

#[test]
fn the_weight_schedule_scales_both_contrast_terms_and_leaves_the_detection_terms_alone() {
    let seed = 0;
    let (det, vm) = fixtures::mock_detector_seeded(seed).unwrap();
    let mut cfg = BevconConfig { lambda_in: 0.5, lambda_pers: 2.0, ..on() };
    cfg.weight_schedule = WeightSchedule { kind: ScheduleKind::Linear, end_factor: 0.2, until: 0.5 };
    let bc = build_seeded(&det, &vm, cfg, seed);
    let v = Views::new();
    let at = |p: f64| bc.losses_at(&det, &v.a(), &v.b(), p).unwrap();
    let (start, mid, end, after) = (at(0.0), at(0.25), at(0.5), at(0.9));
    // Progress 0 is `losses` exactly (the weights themselves).
    let plain = bc.losses(&det, &v.a(), &v.b()).unwrap();
    assert_eq!(scalar(&plain.terms.total().unwrap()), scalar(&start.terms.total().unwrap()));
    for (out, f) in [(&start, 1.0), (&mid, 0.6), (&end, 0.2), (&after, 0.2)] {
        assert!((log(out, "bevcon.weight") - f).abs() < 1e-12, "factor {f}");
        // The raw losses do not depend on the schedule; the weighted terms are f times them.
        assert!((log(out, "ins.raw") - log(&start, "ins.raw")).abs() < 1e-5);
        assert!((scalar(&part(out, "ins.")) - f * 0.5 * log(&start, "ins.raw")).abs() < 1e-5, "ins at {f}");
        assert!((scalar(&part(out, "pers.")) - f * 2.0 * log(&start, "pers.raw")).abs() < 1e-5, "pers at {f}");
        assert!((log(out, "ins") - scalar(&part(out, "ins."))).abs() < 1e-5);
        assert_eq!(scalar(&part(out, "mock.")), scalar(&part(&start, "mock.")));
    }
}

/// Seeded initial weights (the engine's store): with candle's unseeded draws how far 30 steps
/// lower the contrast losses depends on the draw.
#[test]
fn a_few_optimizer_steps_with_ema_updates_lower_the_contrast_losses() {
    let seed = 0;
    let (det, vm) = fixtures::mock_detector_seeded(seed).unwrap();
    let bc = build_seeded(&det, &vm, BevconConfig { ema_momentum: 0.9, ..on() }, seed);
    let v = Views::new();
    let mut opt = candle_nn::AdamW::new(vm.all_vars(), candle_nn::ParamsAdamW { lr: 0.01, ..Default::default() }).unwrap();
    let mut first = None;
    let mut last = 0.0;
    for _ in 0..30 {
        let out = bc.losses(&det, &v.a(), &v.b()).unwrap();
        let c = (part(&out, "ins.") + part(&out, "pers.")).unwrap();
        last = scalar(&c);
        assert!(last.is_finite());
        first.get_or_insert(last);
        opt.backward_step(&out.terms.total().unwrap()).unwrap();
        bc.after_step().unwrap();
    }
    let first = first.unwrap();
    eprintln!("contrast losses {first} -> {last}");
    assert!(last < first - 0.1, "contrast losses {first} -> {last}");
}

// ---- issue 21: a sparse family through BEVCon, and the view transform's own losses -----------

fn build_sparse(det: &MockSparseDetector, vm: &VarMap, cfg: BevconConfig) -> Bevcon {
    let ema = if cfg.active() { Some(twin(vm, &cfg)) } else { None };
    Bevcon::new(cfg, det, &[fixtures::C_IMG, fixtures::C_IMG], ema, VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu).pp("bevcon")).unwrap()
}

#[test]
fn a_sparse_family_runs_through_bevcon_with_probes_that_leave_the_detection_loss_untouched() {
    let (det, vm) = mock_sparse_detector().unwrap();
    let bc = build_sparse(&det, &vm, on());
    let v = Views::new();
    let out = bc.losses(&det, &v.a(), &v.b()).unwrap();
    let names: Vec<&str> = out.terms.terms.iter().map(|t| t.0.as_str()).collect();
    // the head's term, the view transform's own term, then the contrast of every decoder layer
    assert_eq!(names[..2], ["mock.sparse", "mock.vt"], "{names:?}");
    for l in 0..fixtures::SPARSE_LAYERS {
        assert!(names.contains(&format!("ins.l{l}").as_str()), "{names:?}");
    }
    assert_eq!(log(&out, "ins.pairs"), 6.0);
    // probes are not in the learned queries' loss: L_det with probes (BEVCon's online branch)
    // equals the detector's own, without probes, bit for bit
    let base = det.losses(&v.ia, &v.ta).unwrap();
    assert_eq!(base.terms.iter().map(|t| t.0.as_str()).collect::<Vec<_>>(), ["mock.sparse", "mock.vt"]);
    for (k, (n, t)) in base.terms.iter().enumerate() {
        assert_eq!(scalar(&out.terms.terms[k].1).to_bits(), scalar(t).to_bits(), "{n}");
    }
    // the learned queries' features do not depend on the probes
    let lift = |probes: Option<&[BoxTargets]>| {
        let (_, vo) = det.lift(&v.ia, probes, true).unwrap();
        match vo.repr {
            bevcon_core::view::SceneRepr::Sparse(s) => s.features,
            _ => unreachable!(),
        }
    };
    let (with, without) = (lift(Some(&v.ta)), lift(None));
    for (a, b) in with.iter().zip(&without) {
        assert_eq!(max_abs(&(a - b).unwrap()), 0.0, "the learned queries saw the probes");
    }
    // the instance contrast reaches the probe path of the view transform (both branches), never
    // the head or the twin
    let g = part(&out, "ins.").backward().unwrap();
    let vs = vars(&vm);
    for k in ["vt.probe.weight", "vt.layers.0.weight", "vt.img.weight"] {
        assert!(reaches(&g, &vs[k]), "no contrast gradient to {k}");
    }
    assert!(!reaches(&g, &vs["head.w"]), "the contrast reached the head");
    for t in bc.ema().unwrap().varmap().all_vars() {
        assert!(!reaches(&g, t.as_tensor()), "the contrast reached the EMA twin");
    }
}

#[test]
fn the_view_transforms_own_losses_are_part_of_the_detection_loss_on_and_off() {
    let (det, vm) = mock_sparse_detector().unwrap();
    let v = Views::new();
    for cfg in [BevconConfig::default(), BevconConfig { lambda_in: 0.0, ..on() }] {
        let bc = build_sparse(&det, &vm, cfg.clone());
        let got = bc.losses(&det, &v.a(), &v.b()).unwrap();
        let names: Vec<&str> = got.terms.terms.iter().map(|t| t.0.as_str()).collect();
        assert_eq!(names.iter().filter(|n| **n == "mock.vt").count(), 1, "{cfg:?}: {names:?}");
        // the term reaches the view transform (and through it the online encoder) only
        let g = part(&got, "mock.vt").backward().unwrap();
        let vs = vars(&vm);
        assert!(reaches(&g, &vs["vt.img.weight"]));
        assert!(!reaches(&g, &vs["head.w"]));
    }
    // the same assembly serves Detector::losses
    let (features, view) = det.lift(&v.ia, None, true).unwrap();
    let direct = det.detection_losses(&features, &view, &v.ia, &v.ta).unwrap();
    let via = det.losses(&v.ia, &v.ta).unwrap();
    assert_eq!(direct.terms.len(), via.terms.len());
    for ((n, a), (_, b)) in direct.terms.iter().zip(&via.terms) {
        assert_eq!(scalar(a).to_bits(), scalar(b).to_bits(), "{n}");
    }
}

#[test]
fn a_history_carries_named_tensors_besides_the_main_representation() {
    use bevcon_core::view::History;
    let z = |n: usize| Tensor::zeros((1, n), DType::F32, &Device::Cpu).unwrap();
    let h = History::new(z(3), z(16)).with("anchors", z(11)).with("scores", z(1)).with("anchors", z(7));
    assert_eq!(h.prev.dims(), &[1, 3]);
    assert_eq!(h.get("anchors").unwrap().dims(), &[1, 7], "a name set twice keeps the last");
    assert_eq!(h.get("scores").unwrap().dims(), &[1, 1]);
    assert!(h.get("features").is_none());
    assert_eq!(h.extra.len(), 2);
}

/// Issue 27: a twin built in bf16 (mixed-precision training) averages in f32. At m = 0.999 an
/// online move of 0.5 adds 5e-4 a step, under half a bf16 ulp of weights near 1: averaged in
/// bf16 the twin would never move. Its checkpoint tensors are the f32 averages; BatchNorm
/// statistics are f32 in both maps.
#[test]
fn a_bf16_ema_twin_averages_in_f32_issue_27() {
    let vm = VarMap::new();
    let _online = MockEncoder::new(candle_nn::VarBuilder::from_varmap(&vm, DType::BF16, &Device::Cpu).pp("encoder")).unwrap();
    let ema = EmaTwin::new(&vm, DType::BF16, &Device::Cpu, 0.999, true, |vb| MockEncoder::new(vb.pp("encoder"))).unwrap();
    let start = ema.named_tensors().unwrap();
    assert_eq!(start["encoder.bn0.weight"].dtype(), DType::F32, "checkpoints hold f32");
    assert_eq!(start["encoder.bn0.running_var"].dtype(), DType::F32);
    assert_eq!(vm.data().lock().unwrap()["encoder.bn0.weight"].dtype(), DType::BF16);
    assert_eq!(vm.data().lock().unwrap()["encoder.bn0.running_mean"].dtype(), DType::F32, "BatchNorm statistics stay f32");
    // bn0.weight starts at 1 (bf16 ulp 2^-7); move every online variable by 0.5.
    for var in vm.all_vars() {
        var.set(&(var.as_tensor() + 0.5).unwrap()).unwrap();
    }
    for _ in 0..10 {
        ema.update().unwrap();
    }
    let after = ema.named_tensors().unwrap();
    let moved = 0.5 * (1.0 - 0.999f64.powi(10));
    for n in ["encoder.bn0.weight", "encoder.conv0.weight", "encoder.bn0.running_mean"] {
        let d = (&after[n] - &start[n]).unwrap();
        let (lo, hi) = (d.min_all().unwrap(), d.max_all().unwrap());
        let (lo, hi) = (lo.to_scalar::<f32>().unwrap() as f64, hi.to_scalar::<f32>().unwrap() as f64);
        // f32 accumulation of the rounded online values: within bf16 rounding of 0.5 + w
        assert!((lo - moved).abs() < 0.1 * moved && (hi - moved).abs() < 0.1 * moved, "{n}: moved by [{lo}, {hi}], want {moved}");
    }
    // The twin's forward reads the average, cast to bf16.
    let w = ema.varmap().data().lock().unwrap()["encoder.bn0.weight"].as_tensor().to_dtype(DType::F32).unwrap();
    let want = after["encoder.bn0.weight"].to_dtype(DType::BF16).unwrap().to_dtype(DType::F32).unwrap();
    assert_eq!(max_abs(&(w - want).unwrap()), 0.0);
    // The f32 averages round-trip through a checkpoint.
    ema.load_named(&start).unwrap();
    assert_eq!(max_abs(&(&ema.named_tensors().unwrap()["encoder.bn0.weight"] - &start["encoder.bn0.weight"]).unwrap()), 0.0);
}
