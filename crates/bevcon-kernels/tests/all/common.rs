//! Test helpers: seeded random tensors, finite differences, comparisons.

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub type R<T> = std::result::Result<T, Box<dyn std::error::Error>>;

/// Seeded generator.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A tensor of uniform(-1, 1) values of `shape` and `dtype` on CPU.
pub fn rand_t(r: &mut ChaCha8Rng, shape: &[usize], dtype: DType) -> R<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| r.random_range(-1.0..1.0)).collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?.to_dtype(dtype)?)
}

/// Flattened f64 values.
pub fn vals(t: &Tensor) -> R<Vec<f64>> {
    Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
}

/// Largest absolute difference between two tensors of the same shape, relative to
/// max(1, largest magnitude of `b`).
pub fn rel_diff(a: &Tensor, b: &Tensor) -> R<f64> {
    if a.dims() != b.dims() {
        return Err(format!("shape mismatch {:?} vs {:?}", a.dims(), b.dims()).into());
    }
    let (va, vb) = (vals(a)?, vals(b)?);
    let scale = vb.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    let d = va.iter().zip(&vb).fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    Ok(d / scale)
}

/// Asserts `rel_diff(a, b) <= tol`, naming `what`.
pub fn assert_close(a: &Tensor, b: &Tensor, tol: f64, what: &str) -> R<()> {
    let d = rel_diff(a, b)?;
    assert!(d <= tol, "{what}: relative difference {d:e} > {tol:e}");
    Ok(())
}

/// Central finite-difference check of the gradients of scalar `f(inputs)` (f64 inputs).
/// Checks `samples` random entries of every input (all entries when fewer).
pub fn fd_check(f: &dyn Fn(&[Tensor]) -> R<Tensor>, inputs: &[Tensor], samples: usize, tol: f64, seed: u64) -> R<()> {
    let vars: Vec<Var> = inputs.iter().map(Var::from_tensor).collect::<Result<_, _>>()?;
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let loss = f(&ts)?;
    let grads = loss.backward()?;
    let mut r = rng(seed);
    let h = 1e-5;
    for (i, v) in vars.iter().enumerate() {
        let g = grads.get(v.as_tensor()).ok_or(format!("input {i}: no gradient"))?;
        assert_eq!(g.dims(), inputs[i].dims(), "input {i}: gradient shape");
        let gv = vals(g)?;
        let base = vals(&inputs[i])?;
        let n = base.len();
        let idx: Vec<usize> = if n <= samples { (0..n).collect() } else { (0..samples).map(|_| r.random_range(0..n)).collect() };
        for k in idx {
            let eval = |delta: f64| -> R<f64> {
                let mut p = base.clone();
                p[k] += delta;
                let t = Tensor::from_vec(p, inputs[i].dims(), &Device::Cpu)?;
                let mut args: Vec<Tensor> = inputs.to_vec();
                args[i] = t;
                Ok(f(&args)?.to_scalar::<f64>()?)
            };
            let num = (eval(h)? - eval(-h)?) / (2.0 * h);
            let ana = gv[k];
            let err = (num - ana).abs() / num.abs().max(ana.abs()).max(1.0);
            assert!(err <= tol, "input {i} entry {k}: analytic {ana} vs numeric {num} (rel err {err:e})");
        }
    }
    Ok(())
}

/// `sum(y * r)` for a fixed random `r` of y's shape: a scalar loss with a generic upstream
/// gradient.
pub fn weighted_sum(y: &Tensor, seed: u64) -> R<Tensor> {
    let r = rand_t(&mut rng(seed), y.dims(), y.dtype())?;
    Ok((y * r)?.sum_all()?)
}
