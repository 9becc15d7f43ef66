//! Shared test helpers: fixture loading, closeness checks, finite differences.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor, Var};

pub fn fixture_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests").join("fixtures").join(name)
}

pub struct Fx(pub HashMap<String, Tensor>);

impl Fx {
    pub fn load(name: &str) -> Fx {
        Fx(candle_core::safetensors::load(fixture_path(name), &Device::Cpu).unwrap())
    }
    pub fn t(&self, k: &str) -> Tensor {
        self.0.get(k).unwrap_or_else(|| panic!("fixture key {k} missing")).clone()
    }
    pub fn f64(&self, k: &str) -> Tensor {
        self.t(k).to_dtype(DType::F64).unwrap()
    }
}

/// max |a - b| <= atol + rtol * max |b|
pub fn assert_close(a: &Tensor, b: &Tensor, atol: f64, rtol: f64, what: &str) {
    assert_eq!(a.dims(), b.dims(), "{what}: shapes differ");
    let a = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
    let b = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
    let diff = (&a - &b).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap();
    let scale = b.abs().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap();
    assert!(diff <= atol + rtol * scale, "{what}: max abs diff {diff} > {atol} + {rtol} * {scale}");
}

pub fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
}

/// Central finite differences of scalar `f` w.r.t. each input (f64), compared with autograd.
/// `checked[k]` = whether input k is checked; at most `max_elems` elements per input (spread).
pub fn fd_check<F>(inputs: &[Tensor], checked: &[bool], f: F, eps: f64, tol: f64, max_elems: usize)
where
    F: Fn(&[Tensor]) -> Tensor,
{
    let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(&t.to_dtype(DType::F64).unwrap()).unwrap()).collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let loss = f(&ts);
    assert_eq!(loss.elem_count(), 1, "fd_check needs a scalar");
    let grads = loss.backward().unwrap();
    let base: Vec<Vec<f64>> = inputs.iter().map(|t| t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()).collect();
    for (k, v) in vars.iter().enumerate() {
        if !checked[k] {
            continue;
        }
        let g = grads
            .get(v.as_tensor())
            .map(|g| g.flatten_all().unwrap().to_vec1::<f64>().unwrap())
            .unwrap_or_else(|| vec![0.0; base[k].len()]);
        let n = base[k].len();
        let step = (n / max_elems.max(1)).max(1);
        let mut worst: f64 = 0.0;
        for i in (0..n).step_by(step) {
            let eval = |delta: f64| -> f64 {
                let args: Vec<Tensor> = (0..inputs.len())
                    .map(|j| {
                        if j == k {
                            let mut b = base[j].clone();
                            b[i] += delta;
                            Tensor::from_vec(b, inputs[j].dims(), &Device::Cpu).unwrap()
                        } else {
                            Tensor::from_vec(base[j].clone(), inputs[j].dims(), &Device::Cpu).unwrap()
                        }
                    })
                    .collect();
                scalar(&f(&args))
            };
            let num = (eval(eps) - eval(-eps)) / (2.0 * eps);
            let err = (num - g[i]).abs() / (1.0 + num.abs());
            worst = worst.max(err);
            assert!(err <= tol, "input {k} elem {i}: fd {num} vs autograd {} (rel err {err})", g[i]);
        }
        let _ = worst;
    }
}

/// A deterministic pseudo-random f64 tensor in [lo, hi).
pub fn prand(shape: &[usize], seed: u64, lo: f64, hi: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15).wrapping_add(1);
    let v: Vec<f64> = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            lo + (hi - lo) * ((s >> 11) as f64 / (1u64 << 53) as f64)
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// sum(out * gout) and its gradients w.r.t. `inputs` (as Vars, f32).
pub fn grads_of<F>(inputs: &[Tensor], gout: &Tensor, f: F) -> (Tensor, Vec<Option<Tensor>>)
where
    F: Fn(&[Tensor]) -> Tensor,
{
    let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let out = f(&ts);
    let l = out.mul(gout).unwrap().sum_all().unwrap();
    let g = l.backward().unwrap();
    (out, vars.iter().map(|v| g.get(v.as_tensor()).cloned()).collect())
}

/// Deterministic weights shared with scripts/layers_fixtures.py (`det_uniform` / `det_tensor`):
/// splitmix64(fnv1a(key) + (i + 1) * golden) -> [0, 1) with 53 bits.
pub fn det_uniform(key: &str, n: usize) -> Vec<f64> {
    let mut h: u64 = 0xCBF29CE484222325;
    for b in key.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001B3);
    }
    (1..=n as u64)
        .map(|i| {
            let mut z = h.wrapping_add(i.wrapping_mul(0x9E3779B97F4A7C15));
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            z ^= z >> 31;
            (z >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
        })
        .collect()
}

pub fn det_tensor(key: &str, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let u = det_uniform(key, n);
    let v: Vec<f32> = if key.ends_with("running_mean") || key.ends_with("bias") {
        u.iter().map(|x| (0.2 * (x - 0.5)) as f32).collect()
    } else if key.ends_with("running_var") {
        u.iter().map(|x| (0.5 + x) as f32).collect()
    } else if shape.len() == 1 {
        u.iter().map(|x| (0.8 + 0.4 * x) as f32).collect()
    } else {
        let fan_in: usize = shape[1..].iter().product();
        let a = (6.0 / fan_in as f64).sqrt();
        u.iter().map(|x| ((2.0 * x - 1.0) * a) as f32).collect()
    };
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}
