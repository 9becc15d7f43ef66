//! Learning-rate schedules (mmcv LrUpdaterHook semantics).

use bevcon_train::{PolicyConfig, ScheduleConfig, WarmupConfig};
use std::f64::consts::PI;

fn close(a: f64, b: f64) {
    assert!((a - b).abs() <= 1e-15 * b.abs().max(1e-300) * 10.0, "{a} vs {b}");
}

#[test]
fn cosine_with_linear_warmup_matches_mmcv_formulas() {
    // BEVFormer: 2e-4, 500 warm-up iterations from 1/3, min ratio 1e-3; 24 epochs x 100 iters.
    let s = ScheduleConfig::default().build(2e-4, 100, 24).unwrap();
    let max = 2400.0;
    let cos = |i: f64| 2e-7 + 0.5 * (2e-4 - 2e-7) * ((PI * i / max).cos() + 1.0);
    close(s.lr(0), cos(0.0) / 3.0);
    let k = (1.0 - 250.0 / 500.0) * (1.0 - 1.0 / 3.0);
    close(s.lr(250), cos(250.0) * (1.0 - k));
    close(s.lr(499), cos(499.0) * (1.0 - (1.0 - 499.0 / 500.0) * (2.0 / 3.0)));
    close(s.lr(500), cos(500.0));
    close(s.lr(1200), cos(1200.0));
    close(s.lr(1200), 2e-7 + 0.5 * (2e-4 - 2e-7));
    close(s.lr(2400), 2e-7);
    assert!(s.lr(500) > s.lr(1000) && s.lr(1000) > s.lr(2399));
}

#[test]
fn cosine_by_epoch_is_constant_within_an_epoch() {
    let cfg = ScheduleConfig { policy: PolicyConfig::Cosine { min_lr_ratio: 1e-3, by_epoch: true }, warmup: WarmupConfig { iters: 0, ratio: 1.0 } };
    let s = cfg.build(1.0, 10, 4).unwrap();
    assert_eq!(s.lr(0), 1.0);
    assert_eq!(s.lr(9), 1.0);
    close(s.lr(10), 1e-3 + 0.5 * (1.0 - 1e-3) * ((PI * 0.25).cos() + 1.0));
    assert_eq!(s.lr(10), s.lr(19));
}

#[test]
fn step_decay_multiplies_by_gamma_at_the_start_of_epochs_16_and_22() {
    let cfg = ScheduleConfig { policy: PolicyConfig::Step { epochs: vec![16, 22], gamma: 0.1 }, warmup: WarmupConfig { iters: 0, ratio: 1.0 } };
    let s = cfg.build(2e-4, 10, 24).unwrap();
    assert_eq!(s.lr(0), 2e-4);
    assert_eq!(s.lr(159), 2e-4);
    close(s.lr(160), 2e-5);
    close(s.lr(219), 2e-5);
    close(s.lr(220), 2e-6);
    close(s.lr(239), 2e-6);
}

#[test]
fn step_decay_keeps_the_linear_warmup() {
    let cfg = ScheduleConfig { policy: PolicyConfig::Step { epochs: vec![16, 22], gamma: 0.1 }, warmup: WarmupConfig::default() };
    let s = cfg.build(3.0, 1000, 24).unwrap();
    close(s.lr(0), 1.0);
    close(s.lr(500), 3.0);
}

#[test]
fn constant_policy_with_and_without_warmup() {
    let s = ScheduleConfig { policy: PolicyConfig::Constant, warmup: WarmupConfig { iters: 4, ratio: 0.5 } }.build(1.0, 10, 1).unwrap();
    assert_eq!([s.lr(0), s.lr(1), s.lr(2), s.lr(3), s.lr(4), s.lr(9)], [0.5, 0.625, 0.75, 0.875, 1.0, 1.0]);
    let s = ScheduleConfig { policy: PolicyConfig::Constant, warmup: WarmupConfig { iters: 0, ratio: 0.5 } }.build(1.0, 10, 1).unwrap();
    assert_eq!(s.lr(0), 1.0);
}

#[test]
fn schedule_config_parses_with_documented_defaults_and_rejects_unknown_fields() {
    let c: ScheduleConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(c.policy, PolicyConfig::Cosine { min_lr_ratio: 1e-3, by_epoch: false });
    assert_eq!(c.warmup, WarmupConfig { iters: 500, ratio: 1.0 / 3.0 });
    let c: ScheduleConfig = serde_json::from_str(r#"{"policy": {"type": "step", "epochs": [16, 22]}}"#).unwrap();
    assert_eq!(c.policy, PolicyConfig::Step { epochs: vec![16, 22], gamma: 0.1 });
    let c: ScheduleConfig = serde_json::from_str(r#"{"policy": {"type": "constant"}, "warmup": {"iters": 0}}"#).unwrap();
    assert_eq!(c.policy, PolicyConfig::Constant);
    assert!(serde_json::from_str::<ScheduleConfig>(r#"{"policy": {"type": "cosine", "min_lr": 0.1}}"#).is_err());
    assert!(serde_json::from_str::<ScheduleConfig>(r#"{"warmup": {"iterations": 3}}"#).is_err());
    assert!(serde_json::from_str::<ScheduleConfig>(r#"{"policy": {"type": "poly"}}"#).is_err());
    assert!(serde_json::from_str::<ScheduleConfig>(r#"{"warm_up": {}}"#).is_err());
}

#[test]
fn invalid_schedules_are_config_errors() {
    let bad = ScheduleConfig { policy: PolicyConfig::Step { epochs: vec![5, 3], gamma: 0.1 }, ..Default::default() };
    assert!(bad.build(1.0, 10, 10).is_err());
    assert!(ScheduleConfig::default().build(1.0, 0, 10).is_err());
    let bad = ScheduleConfig { warmup: WarmupConfig { iters: 5, ratio: 2.0 }, ..Default::default() };
    assert!(bad.build(1.0, 10, 10).is_err());
}
