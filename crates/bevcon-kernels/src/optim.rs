//! AdamW with a fused single-pass CPU update (candle_nn's AdamW runs about a dozen tensor ops,
//! each allocating, per parameter and step). Same update as `candle_nn::AdamW` / PyTorch's
//! `torch.optim.AdamW`; moments are readable (and settable) for checkpoint / resume.

use std::sync::Mutex;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, InplaceOp2, Layout, Tensor, Var};
use rayon::prelude::*;

use crate::error::{internal_err, param_err, shape_err, Result};
use crate::util::{contiguous, kernel_dtype, Real};

/// AdamW hyper-parameters (defaults as `candle_nn::ParamsAdamW`: lr 1e-3, betas 0.9 / 0.999,
/// eps 1e-8, weight decay 0.01).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWParams {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator term.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

impl Default for AdamWParams {
    fn default() -> Self {
        Self { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// Moments of one parameter: host vectors on CPU (updated in the fused pass), `Var`s elsewhere.
#[derive(Debug)]
enum Moments {
    F32(Vec<f32>, Vec<f32>),
    F64(Vec<f64>, Vec<f64>),
    Device(Var, Var),
}

#[derive(Debug)]
struct Slot {
    var: Var,
    moments: Moments,
}

/// AdamW over a list of `Var`s (non-float vars are ignored, as candle_nn does).
#[derive(Debug)]
pub struct AdamW {
    slots: Vec<Slot>,
    step_t: usize,
    params: AdamWParams,
}

/// Per-step coefficients.
#[derive(Debug, Clone, Copy)]
struct Coef {
    lr: f64,
    decay: f64,
    b1: f64,
    b2: f64,
    scale_m: f64,
    scale_v: f64,
    eps: f64,
}

/// The fused update of one parameter, in place on `theta`, with `grad` as the source.
struct FusedStep<'a, T> {
    m: Mutex<&'a mut [T]>,
    v: Mutex<&'a mut [T]>,
    c: Coef,
}

trait StorageMut: Real {
    fn vec_mut(s: &mut CpuStorage) -> Option<&mut Vec<Self>>;
}

impl StorageMut for f32 {
    fn vec_mut(s: &mut CpuStorage) -> Option<&mut Vec<Self>> {
        match s {
            CpuStorage::F32(v) => Some(v),
            _ => None,
        }
    }
}

impl StorageMut for f64 {
    fn vec_mut(s: &mut CpuStorage) -> Option<&mut Vec<Self>> {
        match s {
            CpuStorage::F64(v) => Some(v),
            _ => None,
        }
    }
}

fn fused_typed<T: StorageMut>(op: &FusedStep<'_, T>, ts: &mut CpuStorage, tl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<()> {
    const OP: &str = "adamw";
    let (a, b) = tl.contiguous_offsets().ok_or_else(|| internal_err(OP, "parameter is not contiguous"))?;
    if gl.dims() != tl.dims() {
        return Err(shape_err(OP, "grad", format!("{:?}", tl.dims()), gl.dims()));
    }
    let g = contiguous::<T>(gs, gl)?;
    let theta = T::vec_mut(ts).ok_or_else(|| internal_err(OP, "parameter dtype"))?.get_mut(a..b).ok_or_else(|| internal_err(OP, "parameter range"))?;
    let mut m = op.m.lock().map_err(|_| internal_err(OP, "moment lock poisoned"))?;
    let mut v = op.v.lock().map_err(|_| internal_err(OP, "moment lock poisoned"))?;
    if m.len() != theta.len() || v.len() != theta.len() {
        return Err(internal_err(OP, "moment length"));
    }
    let c = op.c;
    let (b1, b2, ob1, ob2) = (T::from_f64(c.b1), T::from_f64(c.b2), T::from_f64(1.0 - c.b1), T::from_f64(1.0 - c.b2));
    let (sm, sv, eps, lr, decay) = (T::from_f64(c.scale_m), T::from_f64(c.scale_v), T::from_f64(c.eps), T::from_f64(c.lr), T::from_f64(c.decay));
    const CH: usize = 16 * 1024;
    theta.par_chunks_mut(CH).zip(m.par_chunks_mut(CH)).zip(v.par_chunks_mut(CH)).zip(g.par_chunks(CH)).for_each(|(((th, mm), vv), gg)| {
        for (((t, m1), v1), g1) in th.iter_mut().zip(mm.iter_mut()).zip(vv.iter_mut()).zip(gg) {
            *m1 = *m1 * b1 + *g1 * ob1;
            *v1 = *v1 * b2 + *g1 * *g1 * ob2;
            let vh = (*v1 * sv).sqrt_();
            *t = *t * decay - lr * (*m1 * sm) / (vh + eps);
        }
    });
    Ok(())
}

impl<T: StorageMut> InplaceOp2 for FusedStep<'_, T> {
    fn name(&self) -> &'static str {
        "bevcon-adamw"
    }

    fn cpu_fwd(&self, ts: &mut CpuStorage, tl: &Layout, gs: &CpuStorage, gl: &Layout) -> candle_core::Result<()> {
        let _t = crate::profile::timer("bevcon-adamw");
        Ok(fused_typed(self, ts, tl, gs, gl)?)
    }
}

impl AdamW {
    /// Optimises `vars` (float ones; others are skipped) with `params`; moments start at zero.
    pub fn new(vars: Vec<Var>, params: AdamWParams) -> Result<Self> {
        if !(params.lr >= 0.0 && (0.0..1.0).contains(&params.beta1) && (0.0..1.0).contains(&params.beta2) && params.eps >= 0.0) {
            return Err(param_err("adamw", format!("invalid hyper-parameters {params:?}")));
        }
        let mut slots = Vec::new();
        for var in vars.into_iter().filter(|v| v.dtype().is_float()) {
            let n = var.elem_count();
            let fused = var.device().is_cpu() && kernel_dtype(var.dtype()) && var.as_tensor().is_contiguous();
            let moments = match (fused, var.dtype()) {
                (true, DType::F32) => Moments::F32(vec![0.0; n], vec![0.0; n]),
                (true, DType::F64) => Moments::F64(vec![0.0; n], vec![0.0; n]),
                _ => Moments::Device(Var::zeros(var.shape(), var.dtype(), var.device())?, Var::zeros(var.shape(), var.dtype(), var.device())?),
            };
            slots.push(Slot { var, moments });
        }
        Ok(Self { slots, step_t: 0, params })
    }

    /// The hyper-parameters.
    pub fn params(&self) -> &AdamWParams {
        &self.params
    }

    /// Sets the learning rate (schedules).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// Number of steps taken.
    pub fn step_count(&self) -> usize {
        self.step_t
    }

    /// The optimised vars, in order.
    pub fn vars(&self) -> Vec<&Var> {
        self.slots.iter().map(|s| &s.var).collect()
    }

    /// First and second moments of var `i` (shape of the var), for checkpoints.
    pub fn moments(&self, i: usize) -> Result<(Tensor, Tensor)> {
        let s = self.slots.get(i).ok_or_else(|| param_err("adamw", format!("no var {i}")))?;
        let sh = s.var.shape();
        Ok(match &s.moments {
            Moments::F32(m, v) => (Tensor::from_slice(m, sh, s.var.device())?, Tensor::from_slice(v, sh, s.var.device())?),
            Moments::F64(m, v) => (Tensor::from_slice(m, sh, s.var.device())?, Tensor::from_slice(v, sh, s.var.device())?),
            Moments::Device(m, v) => (m.as_tensor().clone(), v.as_tensor().clone()),
        })
    }

    /// Restores the state of a checkpoint: the step count and every var's moments
    /// (`moments[i]` = (first, second), shapes of the vars).
    pub fn restore(&mut self, step_count: usize, moments: &[(Tensor, Tensor)]) -> Result<()> {
        if moments.len() != self.slots.len() {
            return Err(param_err("adamw", format!("{} moment pairs for {} vars", moments.len(), self.slots.len())));
        }
        for (s, (m, v)) in self.slots.iter_mut().zip(moments) {
            if m.dims() != s.var.dims() || v.dims() != s.var.dims() {
                return Err(shape_err("adamw", "moment", format!("{:?}", s.var.dims()), m.dims()));
            }
            match &mut s.moments {
                Moments::F32(a, b) => {
                    *a = m.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
                    *b = v.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
                }
                Moments::F64(a, b) => {
                    *a = m.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
                    *b = v.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
                }
                Moments::Device(a, b) => {
                    a.set(&m.to_dtype(a.dtype())?)?;
                    b.set(&v.to_dtype(b.dtype())?)?;
                }
            }
        }
        self.step_t = step_count;
        Ok(())
    }

    /// One AdamW step with the gradients of `grads` (vars without a gradient are left alone):
    /// `m = b1 m + (1 - b1) g; v = b2 v + (1 - b2) g^2;
    /// theta = theta (1 - lr wd) - lr m_hat / (sqrt(v_hat) + eps)`, bias-corrected hats.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_t += 1;
        let p = self.params;
        let t = self.step_t as i32;
        let c = Coef { lr: p.lr, decay: 1.0 - p.lr * p.weight_decay, b1: p.beta1, b2: p.beta2, scale_m: 1.0 / (1.0 - p.beta1.powi(t)), scale_v: 1.0 / (1.0 - p.beta2.powi(t)), eps: p.eps };
        for s in self.slots.iter_mut() {
            let theta = s.var.as_tensor();
            let Some(g) = grads.get(theta) else { continue };
            let g = g.to_dtype(theta.dtype())?;
            match &mut s.moments {
                Moments::F32(m, v) => theta.inplace_op2(&g, &FusedStep { m: Mutex::new(&mut m[..]), v: Mutex::new(&mut v[..]), c })?,
                Moments::F64(m, v) => theta.inplace_op2(&g, &FusedStep { m: Mutex::new(&mut m[..]), v: Mutex::new(&mut v[..]), c })?,
                Moments::Device(m, v) => {
                    let next_m = ((m.as_tensor() * c.b1)? + (&g * (1.0 - c.b1))?)?;
                    let next_v = ((v.as_tensor() * c.b2)? + (g.sqr()? * (1.0 - c.b2))?)?;
                    let adj = ((&next_m * c.scale_m)? / ((&next_v * c.scale_v)?.sqrt()? + c.eps)?)?;
                    let next = ((theta * c.decay)? - (adj * c.lr)?)?;
                    m.set(&next_m)?;
                    v.set(&next_v)?;
                    s.var.set(&next)?;
                }
            }
        }
        Ok(())
    }
}
