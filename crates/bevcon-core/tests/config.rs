//! BEVCon's configuration: defaults of method.md, strict parsing, validation.

use bevcon_core::bevcon::config::{BevconConfig, LayerWeighting, PoolKind};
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
    for bad in [r#"{"lambda": 1}"#, r#"{"ins": {"gamma": 0.6}}"#, r#"{"pers": {"tau_": 0.1}}"#, r#"{"ins": {"pool": "max"}}"#] {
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
    let mut c = BevconConfig::default();
    c.ins.tau = 0.0;
    cases.push((c, "ins.tau"));
    let mut c = BevconConfig::default();
    c.pers.gamma = 0.0;
    cases.push((c, "pers.gamma"));
    let mut c = BevconConfig::default();
    c.pers.levels = Some(vec![1, 1]);
    cases.push((c, "pers.levels"));
    let mut c = BevconConfig::default();
    c.ins.epsilon = 0.0;
    cases.push((c, "ins.epsilon"));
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
