//! Global-norm gradient clipping (torch.nn.utils.clip_grad_norm_ semantics).

use bevcon_train::{clip_grad_norm, grad_norm, GradClipConfig};
use candle_core::{Device, Tensor, Var};

fn setup() -> (Var, Var, candle_core::backprop::GradStore) {
    // grads: a -> [3, 0], b -> [4]; global norm 5.
    let a = Var::from_slice(&[1.0f64, 2.0], 2, &Device::Cpu).unwrap();
    let b = Var::from_slice(&[1.0f64], 1, &Device::Cpu).unwrap();
    let c = Tensor::new(&[3.0f64, 0.0], &Device::Cpu).unwrap();
    let loss = ((a.as_tensor() * &c).unwrap().sum_all().unwrap() + (b.as_tensor() * 4.0).unwrap().sum_all().unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    (a, b, grads)
}

fn g(grads: &candle_core::backprop::GradStore, v: &Var) -> Vec<f64> {
    grads.get(v.as_tensor()).unwrap().to_vec1().unwrap()
}

#[test]
fn clip_scales_all_grads_by_max_norm_over_norm_plus_eps_and_returns_pre_clip_norm() {
    let (a, b, mut grads) = setup();
    let norm = clip_grad_norm(&mut grads, [&a, &b], 1.0).unwrap();
    assert_eq!(norm, 5.0);
    let coef = 1.0 / (5.0 + 1e-6);
    assert_eq!(g(&grads, &a), vec![3.0 * coef, 0.0]);
    assert_eq!(g(&grads, &b), vec![4.0 * coef]);
    assert!((grad_norm(&grads, [&a, &b]).unwrap() - 5.0 * coef).abs() < 1e-15);
}

#[test]
fn clip_leaves_grads_unchanged_below_max_norm() {
    let (a, b, mut grads) = setup();
    let norm = clip_grad_norm(&mut grads, [&a, &b], 35.0).unwrap();
    assert_eq!(norm, 5.0);
    assert_eq!(g(&grads, &a), vec![3.0, 0.0]);
    assert_eq!(g(&grads, &b), vec![4.0]);
    // max_norm == norm: coefficient 5 / (5 + 1e-6) < 1, so torch (and we) still scale slightly.
    let (a, b, mut grads) = setup();
    clip_grad_norm(&mut grads, [&a, &b], 5.0).unwrap();
    assert!(g(&grads, &b)[0] < 4.0);
}

#[test]
fn clip_counts_only_the_given_variables() {
    let (a, b, mut grads) = setup();
    let norm = clip_grad_norm(&mut grads, [&a], 1.0).unwrap();
    assert_eq!(norm, 3.0);
    assert_eq!(g(&grads, &b), vec![4.0], "b was not given: untouched");
}

#[test]
fn clip_returns_non_finite_norm_without_touching_grads() {
    let a = Var::from_slice(&[1.0f64], 1, &Device::Cpu).unwrap();
    let loss = (a.as_tensor() * f64::INFINITY).unwrap().sum_all().unwrap();
    let mut grads = loss.backward().unwrap();
    let norm = clip_grad_norm(&mut grads, [&a], 1.0).unwrap();
    assert!(!norm.is_finite());
    assert_eq!(g(&grads, &a), vec![f64::INFINITY]);
}

#[test]
fn clip_config_defaults_to_35_and_rejects_unknown_fields() {
    let c: GradClipConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(c.max_norm, 35.0);
    assert!(serde_json::from_str::<GradClipConfig>(r#"{"max": 1}"#).is_err());
    assert!(GradClipConfig { max_norm: 0.0 }.validate().is_err());
}
