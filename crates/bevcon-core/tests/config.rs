//! BEVCon's configuration: defaults of method.md, strict parsing, validation.

use bevcon_core::bevcon::config::{BevconConfig, LayerWeighting, PoolKind, ScheduleKind, WeightSchedule};
use bevcon_layers::contrastive::{ContrastForm, Negatives};

#[test]
fn defaults_are_the_ones_of_the_method_spec() {
    let c = BevconConfig::default();
    assert!(!c.enabled);
    assert_eq!((c.lambda_in, c.lambda_pers, c.ema_momentum, c.proj_dim), (1.0, 1.0, 0.999, 128));
    assert!(c.ema_train_mode);
    let i = &c.ins;
    assert_eq!((i.pool, i.roi_size, i.sampling_ratio, i.proj_hidden, i.share_proj), (PoolKind::RoiAlign, 2, 2, None, true));
    assert_eq!((i.loss, i.negatives, i.tau, i.layer_weighting, i.epsilon), (ContrastForm::Paper, Negatives::Frame, 0.2, LayerWeighting::Paper, 0.5));
    assert!(i.multi_layer && i.target_grad);
    let p = &c.pers;
    assert_eq!((p.gamma, p.scale_aware, p.levels.clone(), p.roi_size, p.sampling_ratio, p.share_proj), (0.6, true, None, 2, 2, false));
    assert_eq!((p.loss, p.negatives, p.tau), (ContrastForm::Paper, Negatives::Frame, 0.2));
    assert!(c.validate().is_ok());
    assert!(!c.active());
}

#[test]
fn a_partial_config_fills_defaults_and_names_parse_in_snake_case() {
    let c: BevconConfig = serde_json::from_str(
        r#"{"enabled": true, "lambda_pers": 0.5, "ins": {"pool": "rotated_roi_align", "loss": "infonce", "negatives": "batch", "tau": 0.05, "layer_weighting": "inverse"}, "pers": {"levels": [0, 2], "scale_aware": false}}"#,
    )
    .unwrap();
    assert!(c.enabled && c.active() && c.builds_ins() && c.builds_pers());
    assert_eq!((c.lambda_in, c.lambda_pers), (1.0, 0.5));
    assert_eq!((c.ins.pool, c.ins.loss, c.ins.negatives, c.ins.tau, c.ins.layer_weighting), (PoolKind::RotatedRoiAlign, ContrastForm::Infonce, Negatives::Batch, 0.05, LayerWeighting::Inverse));
    assert_eq!(c.ins.epsilon, 0.5);
    assert_eq!((c.pers.levels.clone(), c.pers.scale_aware, c.pers.scale()), (Some(vec![0, 2]), false, 1.0));
    let round: BevconConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
    assert_eq!(round, c);
}

#[test]
fn unknown_keys_are_rejected_at_every_level() {
    for bad in [r#"{"weight_schedule": {"kind": "exp"}}"#, r#"{"weight_schedule": {"end": 0}}"#, r#"{"lambda": 1}"#, r#"{"ins": {"gamma": 0.6}}"#, r#"{"pers": {"tau_": 0.1}}"#, r#"{"ins": {"pool": "max"}}"#] {
        assert!(serde_json::from_str::<BevconConfig>(bad).is_err(), "{bad}");
    }
}

#[test]
fn invalid_values_are_config_errors_naming_the_key() {
    let cases: Vec<(BevconConfig, &str)> = vec![
        (BevconConfig { ema_momentum: 1.5, ..BevconConfig::default() }, "ema_momentum"),
        (BevconConfig { lambda_in: -1.0, ..BevconConfig::default() }, "lambda_in"),
        (BevconConfig { proj_dim: 0, ..BevconConfig::default() }, "proj_dim"),
    ];
    let mut cases = cases;
    // One key changed from the defaults, and the key its error must name.
    type Edit = fn(&mut BevconConfig);
    let edits: [(Edit, &str); 6] = [
        (|c| c.ins.tau = 0.0, "ins.tau"),
        (|c| c.pers.gamma = 0.0, "pers.gamma"),
        (|c| c.pers.levels = Some(vec![1, 1]), "pers.levels"),
        (|c| c.ins.epsilon = 0.0, "ins.epsilon"),
        (|c| c.weight_schedule.until = 0.0, "weight_schedule.until"),
        (|c| c.weight_schedule.end_factor = 1.5, "weight_schedule.end_factor"),
    ];
    for (edit, key) in edits {
        let mut c = BevconConfig::default();
        edit(&mut c);
        cases.push((c, key));
    }
    for (c, key) in cases {
        match c.validate() {
            Err(bevcon_core::CoreError::Config { key: k, .. }) => assert_eq!(k, key),
            other => panic!("{key}: {other:?}"),
        }
    }
    // Both lambdas 0 = BEVCon off even when enabled.
    let c = BevconConfig { enabled: true, lambda_in: 0.0, lambda_pers: 0.0, ..BevconConfig::default() };
    assert!(!c.active());
}

#[test]
fn the_weight_schedule_is_constant_by_default_and_each_shape_has_its_values() {
    let c = BevconConfig::default();
    assert_eq!(c.weight_schedule, WeightSchedule { kind: ScheduleKind::Constant, end_factor: 0.0, until: 1.0 });
    for p in [0.0, 0.3, 1.0] {
        assert_eq!(c.weight_schedule.factor(p), 1.0);
    }
    let s: WeightSchedule = serde_json::from_str(r#"{"kind": "cosine", "end_factor": 0.1}"#).unwrap();
    assert_eq!((s.kind, s.end_factor, s.until), (ScheduleKind::Cosine, 0.1, 1.0));
    let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
    // Cosine from 1 to 0.1 over the whole run: half-way 0.55, a quarter 0.1 + 0.9 (1 + cos(pi/4)) / 2.
    assert!(close(s.factor(0.0), 1.0) && close(s.factor(0.5), 0.55) && close(s.factor(1.0), 0.1));
    assert!(close(s.factor(0.25), 0.1 + 0.9 * 0.5 * (1.0 + std::f64::consts::FRAC_1_SQRT_2)));
    // Progress outside [0, 1] is clamped.
    assert!(close(s.factor(-1.0), 1.0) && close(s.factor(2.0), 0.1));
    let lin = WeightSchedule { kind: ScheduleKind::Linear, end_factor: 0.0, until: 0.8 };
    assert!(close(lin.factor(0.2), 0.75) && close(lin.factor(0.4), 0.5) && close(lin.factor(0.8), 0.0) && close(lin.factor(0.95), 0.0));
    let step = WeightSchedule { kind: ScheduleKind::Step, end_factor: 0.25, until: 0.5 };
    assert!(close(step.factor(0.0), 1.0) && close(step.factor(0.4999), 1.0) && close(step.factor(0.5), 0.25) && close(step.factor(1.0), 0.25));
}
