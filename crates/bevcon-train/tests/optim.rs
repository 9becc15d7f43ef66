//! AdamW with parameter groups: maths, groups, state export/import.

use bevcon_train::{AdamWConfig, ParamGroupsConfig, TrainError};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::Optimizer;

fn var64(v: &[f64]) -> Var {
    Var::from_slice(v, v.len(), &Device::Cpu).unwrap()
}

fn vals(v: &Var) -> Vec<f64> {
    v.as_tensor().to_dtype(DType::F64).unwrap().to_vec1().unwrap()
}

/// Hand-computed PyTorch AdamW (torch.optim.AdamW formula) in f64.
fn torch_adamw(p: &mut [f64], m: &mut [f64], v: &mut [f64], g: &[f64], step: i32, lr: f64, wd: f64) {
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
    let bc1 = 1.0 - b1.powi(step);
    let bc2 = 1.0 - b2.powi(step);
    for i in 0..p.len() {
        p[i] *= 1.0 - lr * wd;
        m[i] = b1 * m[i] + (1.0 - b1) * g[i];
        v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
        let denom = (v[i].sqrt() / bc2.sqrt()) + eps;
        p[i] -= (lr / bc1) * m[i] / denom;
    }
}

#[test]
fn adamw_step_matches_hand_computed_torch_formula_over_three_steps() {
    let w = var64(&[1.0, -2.0, 0.5]);
    let cfg = AdamWConfig { lr: 0.1, weight_decay: 0.05, groups: ParamGroupsConfig::single_group(), ..Default::default() };
    let mut opt = cfg.build(&[("w".to_string(), w.clone())]).unwrap();
    let (mut p, mut m, mut v) = (vec![1.0, -2.0, 0.5], vec![0.0; 3], vec![0.0; 3]);
    for step in 1..=3 {
        // loss = sum(c * w^2) -> grad 2 c w
        let c = Tensor::new(&[1.0f64, 3.0, -0.5], &Device::Cpu).unwrap();
        let loss = (w.as_tensor().sqr().unwrap() * &c).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let g: Vec<f64> = p.iter().zip([1.0, 3.0, -0.5]).map(|(p, c)| 2.0 * c * p).collect();
        opt.step(&grads, 0.1).unwrap();
        torch_adamw(&mut p, &mut m, &mut v, &g, step, 0.1, 0.05);
        for (a, b) in vals(&w).iter().zip(&p) {
            assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "step {step}: {a} vs {b}");
        }
    }
    // First step has a known closed form: p - lr * sign(g) after decay (m_hat / sqrt(v_hat) = sign).
    let w1 = var64(&[2.0]);
    let mut opt = cfg.build(&[("w".to_string(), w1.clone())]).unwrap();
    let grads = (w1.as_tensor() * 4.0).unwrap().sum_all().unwrap().backward().unwrap();
    opt.step(&grads, 0.1).unwrap();
    let expect = 2.0 * (1.0 - 0.1 * 0.05) - 0.1 * 4.0 / (4.0 + 1e-8);
    assert!((vals(&w1)[0] - expect).abs() < 1e-14);
}

#[test]
fn adamw_single_group_equals_candle_nn_adamw_bit_for_bit() {
    let init: Vec<f32> = (0..12).map(|i| (i as f32 * 0.37).sin()).collect();
    let a = Var::from_vec(init.clone(), (3, 4), &Device::Cpu).unwrap();
    let b = Var::from_vec(init, (3, 4), &Device::Cpu).unwrap();
    let params = candle_nn::ParamsAdamW { lr: 3e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 };
    let mut reference = candle_nn::AdamW::new(vec![b.clone()], params).unwrap();
    let cfg = AdamWConfig { lr: 3e-3, weight_decay: 0.01, groups: ParamGroupsConfig::single_group(), ..Default::default() };
    let mut ours = cfg.build(&[("a".to_string(), a.clone())]).unwrap();
    let target = Tensor::arange(0f32, 12f32, &Device::Cpu).unwrap().reshape((3, 4)).unwrap();
    for _ in 0..5 {
        let la = (a.as_tensor() - &target).unwrap().sqr().unwrap().sum_all().unwrap();
        let lb = (b.as_tensor() - &target).unwrap().sqr().unwrap().sum_all().unwrap();
        ours.step(&la.backward().unwrap(), 3e-3).unwrap();
        reference.step(&lb.backward().unwrap()).unwrap();
        let xa: Vec<u32> = a.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect();
        let xb: Vec<u32> = b.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect();
        assert_eq!(xa, xb);
    }
}

fn named(names: &[&str]) -> Vec<(String, Var)> {
    names.iter().map(|n| (n.to_string(), var64(&[1.0]))).collect()
}

#[test]
fn groups_split_backbone_no_decay_and_frozen_by_name_rules() {
    let vars = named(&[
        "backbone.layer1.conv.weight",
        "backbone.layer1.bn.weight",
        "backbone.layer1.conv.bias",
        "backbone.stem.weight",
        "head.fc.weight",
        "head.fc.bias",
        "head.norm1.weight",
        "encoder.ln2.weight",
        "backbone.layer1.bn.running_mean",
        "neck.bn.running_var",
    ]);
    let cfg = AdamWConfig {
        groups: ParamGroupsConfig { backbone_prefixes: vec!["backbone.".into()], frozen_prefixes: vec!["backbone.stem.".into()], ..Default::default() },
        ..Default::default()
    };
    let opt = cfg.build(&vars).unwrap();
    let globbed = AdamWConfig {
        groups: ParamGroupsConfig { backbone_prefixes: vec!["backbone.".into()], frozen_globs: vec!["backbone.*.bn.*".into(), "*running_var".into()], ..Default::default() },
        ..Default::default()
    };
    let names: Vec<String> = globbed.build(&vars).unwrap().vars().map(|(n, _)| n.to_string()).collect();
    assert!(!names.contains(&"backbone.layer1.bn.weight".to_string()) && names.len() == 7);
    let g: Vec<(String, f64, f64, Vec<String>)> =
        opt.groups().iter().map(|g| (g.name().to_string(), g.lr_mult(), g.weight_decay(), g.var_names().map(String::from).collect())).collect();
    assert_eq!(
        g,
        vec![
            ("backbone".into(), 0.1, 0.01, vec!["backbone.layer1.conv.weight".into()]),
            ("backbone.no_decay".into(), 0.1, 0.0, vec!["backbone.layer1.bn.weight".into(), "backbone.layer1.conv.bias".into()]),
            ("default".into(), 1.0, 0.01, vec!["head.fc.weight".into()]),
            ("default.no_decay".into(), 1.0, 0.0, vec!["head.fc.bias".into(), "head.norm1.weight".into(), "encoder.ln2.weight".into()]),
        ]
    );
    assert_eq!(opt.vars().count(), 7, "the frozen variable and the BatchNorm buffers are excluded");
    let lrs = opt.group_lrs(2e-4);
    assert_eq!(lrs[0], ("backbone".to_string(), 2e-4 * 0.1));
    assert_eq!(lrs[2], ("default".to_string(), 2e-4));
}

#[test]
fn group_lr_multiplier_and_no_decay_change_the_update_and_frozen_vars_do_not_move() {
    let vars = named(&["backbone.w", "head.bias", "head.w", "frozen.w"]);
    let cfg = AdamWConfig {
        lr: 0.1,
        weight_decay: 0.5,
        groups: ParamGroupsConfig { backbone_prefixes: vec!["backbone.".into()], frozen_prefixes: vec!["frozen.".into()], ..Default::default() },
        ..Default::default()
    };
    let mut opt = cfg.build(&vars).unwrap();
    let loss = vars.iter().map(|(_, v)| (v.as_tensor() * 2.0).unwrap().sum_all().unwrap()).reduce(|a, b| (a + b).unwrap()).unwrap();
    opt.step(&loss.backward().unwrap(), 0.1).unwrap();
    let step = 2.0 / (2.0 + 1e-8);
    let v = |i: usize| vals(&vars[i].1)[0];
    assert!((v(0) - (1.0 * (1.0 - 0.01 * 0.5) - 0.01 * step)).abs() < 1e-14, "backbone: lr x0.1, decay");
    assert!((v(1) - (1.0 - 0.1 * step)).abs() < 1e-14, "bias: no decay");
    assert!((v(2) - (1.0 * (1.0 - 0.1 * 0.5) - 0.1 * step)).abs() < 1e-14, "head weight: full lr and decay");
    assert_eq!(v(3), 1.0, "frozen variable untouched although it has a gradient");
}

#[test]
fn variables_without_gradient_are_skipped_and_keep_their_step_count() {
    let vars = named(&["a", "b"]);
    let cfg = AdamWConfig { lr: 0.1, groups: ParamGroupsConfig::single_group(), ..Default::default() };
    let mut opt = cfg.build(&vars).unwrap();
    let loss = (vars[0].1.as_tensor() * 3.0).unwrap().sum_all().unwrap();
    opt.step(&loss.backward().unwrap(), 0.1).unwrap();
    assert_eq!(vals(&vars[1].1), vec![1.0], "no gradient: no weight decay either");
    let st = opt.state();
    assert_eq!(st.params["a"].step, 1);
    assert_eq!(st.params["b"].step, 0);
}

#[test]
fn exported_state_resumes_bit_for_bit_in_a_new_optimizer() {
    let cfg = AdamWConfig { lr: 0.05, groups: ParamGroupsConfig { backbone_prefixes: Vec::new(), ..Default::default() }, ..Default::default() };
    let run = |split: Option<usize>| -> Vec<u64> {
        let w = Var::from_slice(&[0.3f32, -1.2, 2.0], 3, &Device::Cpu).unwrap();
        let vars = vec![("head.w".to_string(), w.clone())];
        let mut opt = cfg.build(&vars).unwrap();
        for i in 0..6 {
            if split == Some(i) {
                let state = opt.state();
                // Round-trip the moments through fresh tensors, as a checkpoint would.
                let mut copy = state.clone();
                for pm in copy.params.values_mut() {
                    pm.m = Tensor::from_vec(pm.m.to_vec1::<f32>().unwrap(), 3, &Device::Cpu).unwrap();
                    pm.v = Tensor::from_vec(pm.v.to_vec1::<f32>().unwrap(), 3, &Device::Cpu).unwrap();
                }
                opt = cfg.build(&vars).unwrap();
                opt.load_state(&copy).unwrap();
            }
            let loss = (w.as_tensor().sqr().unwrap() * (i as f64 + 1.0)).unwrap().sum_all().unwrap();
            opt.step(&loss.backward().unwrap(), 0.05).unwrap();
        }
        w.as_tensor().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits() as u64).collect()
    };
    assert_eq!(run(None), run(Some(3)));
}

#[test]
fn loading_state_with_wrong_names_or_shapes_is_a_typed_error() {
    let cfg = AdamWConfig { groups: ParamGroupsConfig::single_group(), ..Default::default() };
    let a = cfg.build(&[("x".to_string(), var64(&[1.0, 2.0]))]).unwrap();
    let mut b = cfg.build(&[("y".to_string(), var64(&[1.0, 2.0]))]).unwrap();
    assert!(matches!(b.load_state(&a.state()), Err(TrainError::OptimizerState(_))));
    let mut c = cfg.build(&[("x".to_string(), var64(&[1.0, 2.0, 3.0]))]).unwrap();
    assert!(matches!(c.load_state(&a.state()), Err(TrainError::OptimizerState(_))));
}

#[test]
fn duplicate_variable_names_are_rejected() {
    let cfg = AdamWConfig::default();
    let r = cfg.build(&[("x".to_string(), var64(&[1.0])), ("x".to_string(), var64(&[2.0]))]);
    assert!(matches!(r, Err(TrainError::DuplicateVariable(n)) if n == "x"));
}

#[test]
fn optimizer_config_defaults_and_unknown_fields() {
    let cfg: AdamWConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(cfg, AdamWConfig::default());
    assert_eq!((cfg.lr, cfg.weight_decay, cfg.eps, cfg.groups.backbone_lr_mult), (2e-4, 0.01, 1e-8, 0.1));
    assert_eq!(cfg.groups.no_decay_patterns, vec![".bias", "bn", "norm", "ln"]);
    assert_eq!(cfg.groups.frozen_globs, vec!["*running_mean", "*running_var", "*num_batches_tracked"]);
    assert!(serde_json::from_str::<AdamWConfig>(r#"{"learning_rate": 1}"#).is_err());
    assert!(serde_json::from_str::<AdamWConfig>(r#"{"groups": {"frozen": []}}"#).is_err());
    let bad = AdamWConfig { beta2: 1.0, ..Default::default() };
    assert!(matches!(bad.build(&[]), Err(TrainError::Config { .. })));
}

#[test]
fn named_vars_of_a_varmap_are_sorted_by_name() {
    let vm = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let _ = vb.get_with_hints(2, "z.w", candle_nn::Init::Const(0.0)).unwrap();
    let _ = vb.get_with_hints(2, "a.w", candle_nn::Init::Const(0.0)).unwrap();
    let names: Vec<String> = bevcon_train::named_vars(&vm).into_iter().map(|(n, _)| n).collect();
    assert_eq!(names, vec!["a.w", "z.w"]);
}

#[test]
fn eps_is_added_outside_the_square_root() {
    // With |g| = eps the first step is lr * g / (|g| + eps) = lr / 2; eps inside the root
    // would give about lr * 1e-4.
    let w = var64(&[0.0]);
    let cfg = AdamWConfig { lr: 1.0, weight_decay: 0.0, groups: ParamGroupsConfig::single_group(), ..Default::default() };
    let mut opt = cfg.build(&[("w".to_string(), w.clone())]).unwrap();
    let grads = (w.as_tensor() * 1e-8).unwrap().sum_all().unwrap().backward().unwrap();
    opt.step(&grads, 1.0).unwrap();
    assert!((vals(&w)[0] + 0.5).abs() < 1e-9, "{}", vals(&w)[0]);
}

/// Issue 25: a backbone prefix, frozen prefix or frozen glob that matches no parameter is an
/// error naming the key and the rule (a silent miss trained the backbone at 10x the reference's
/// rate); the default prefix is the families' `img_backbone.`, and the default BatchNorm-buffer
/// globs may match nothing.
#[test]
fn a_group_rule_that_matches_no_parameter_is_an_error_naming_it_issue_25() {
    let vars = named(&["img_backbone.conv1.weight", "img_neck.fpn.weight", "pts_bbox_head.cls.bias"]);
    let opt = AdamWConfig::default().build(&vars).unwrap();
    let g: Vec<&str> = opt.groups().iter().map(|g| g.name()).collect();
    assert_eq!(g, vec!["backbone", "default", "default.no_decay"]);
    let bad = |groups: ParamGroupsConfig| AdamWConfig { groups, ..Default::default() }.build(&vars).unwrap_err().to_string();
    let e = bad(ParamGroupsConfig { backbone_prefixes: vec!["backbone.".into()], ..Default::default() });
    assert!(e.contains("optimizer.groups.backbone_prefixes") && e.contains("`backbone.`") && e.contains("img_backbone., img_neck., pts_bbox_head."), "{e}");
    let e = bad(ParamGroupsConfig { frozen_prefixes: vec!["img_backbone.layer9.".into()], ..Default::default() });
    assert!(e.contains("optimizer.groups.frozen_prefixes") && e.contains("layer9"), "{e}");
    let e = bad(ParamGroupsConfig { frozen_globs: vec!["*.bn*.weight".into()], ..Default::default() });
    assert!(e.contains("optimizer.groups.frozen_globs") && e.contains("*.bn*.weight"), "{e}");
}
