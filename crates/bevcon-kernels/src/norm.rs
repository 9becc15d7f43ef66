//! Fused normalisation kernels (BatchNorm, GroupNorm, LayerNorm) as candle `CustomOp3`s on CPU,
//! each with a fused backward (input, weight and bias gradients in one op), and a composed
//! candle-op path on other devices.
//!
//! Statistics are accumulated in f64 (blocks of the input dtype, shifted by a sample of the
//! data for accuracy); work is spread over channels / groups / rows with rayon.

use std::sync::{Arc, OnceLock};

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, Var};
use rayon::prelude::*;

use crate::error::{internal_err, param_err, shape_err, KernelError, Result};
use crate::util::{check_like, contiguous, dispatch_real, fused_path, Real};

/// Elements handled per rayon task at least (keeps tiny chunks from becoming tiny tasks).
const MIN_TASK_ELEMS: usize = 16 * 1024;

/// `(sum (v - k), sum (v - k)^2)` in f64, summed in blocks of `T` lanes.
fn sum_shifted<T: Real>(v: &[T], k: T) -> (f64, f64) {
    let (mut s1, mut s2) = (0f64, 0f64);
    for blk in v.chunks(512) {
        let mut a = [T::zero(); 8];
        let mut b = [T::zero(); 8];
        let mut it = blk.chunks_exact(8);
        for c8 in &mut it {
            for l in 0..8 {
                let d = c8[l] - k;
                a[l] += d;
                b[l] += d * d;
            }
        }
        let (mut ta, mut tb) = (0f64, 0f64);
        for r in it.remainder() {
            let d = *r - k;
            ta += d.to_f64();
            tb += (d * d).to_f64();
        }
        for l in 0..8 {
            ta += a[l].to_f64();
            tb += b[l].to_f64();
        }
        s1 += ta;
        s2 += tb;
    }
    (s1, s2)
}

/// `(sum dy, sum dy (x - m))` in f64.
fn sum_dy_dyxm<T: Real>(dy: &[T], x: &[T], m: T) -> (f64, f64) {
    let (mut s1, mut s2) = (0f64, 0f64);
    for (bd, bx) in dy.chunks(512).zip(x.chunks(512)) {
        let mut a = [T::zero(); 8];
        let mut b = [T::zero(); 8];
        let mut id = bd.chunks_exact(8);
        let mut ix = bx.chunks_exact(8);
        for (d8, x8) in (&mut id).zip(&mut ix) {
            for l in 0..8 {
                a[l] += d8[l];
                b[l] += d8[l] * (x8[l] - m);
            }
        }
        let (mut ta, mut tb) = (0f64, 0f64);
        for (d, xv) in id.remainder().iter().zip(ix.remainder()) {
            ta += d.to_f64();
            tb += (*d * (*xv - m)).to_f64();
        }
        for l in 0..8 {
            ta += a[l].to_f64();
            tb += b[l].to_f64();
        }
        s1 += ta;
        s2 += tb;
    }
    (s1, s2)
}

/// `out = a * x + b` elementwise.
#[inline]
fn affine_into<T: Real>(out: &mut [T], x: &[T], a: T, b: T) {
    for (o, v) in out.iter_mut().zip(x) {
        *o = *v * a + b;
    }
}

/// `out = a * dy + b * x + c` elementwise.
#[inline]
fn affine2_into<T: Real>(out: &mut [T], dy: &[T], x: &[T], a: T, b: T, c: T) {
    for ((o, d), v) in out.iter_mut().zip(dy).zip(x) {
        *o = *d * a + *v * b + c;
    }
}

/// `(mean, biased variance)` of `n` values given shifted sums.
fn moments(k: f64, s1: f64, s2: f64, n: usize) -> (f64, f64) {
    let m = n.max(1) as f64;
    let ms = s1 / m;
    (k + ms, (s2 / m - ms * ms).max(0.0))
}

fn inv_std(var: f64, eps: f64) -> f64 {
    1.0 / (var + eps).sqrt()
}

/// (N, C, S) sizes of a (N, C, *) tensor.
fn ncs(op: &'static str, dims: &[usize]) -> Result<(usize, usize, usize)> {
    if dims.len() < 2 {
        return Err(shape_err(op, "x", "(N, C, *)", dims));
    }
    Ok((dims[0], dims[1], dims[2..].iter().product()))
}

fn check_vec(op: &'static str, arg: &'static str, t: &Tensor, x: &Tensor, len: usize) -> Result<()> {
    check_like(op, arg, t, x)?;
    if t.dims() != [len] {
        return Err(shape_err(op, arg, format!("({len})"), t.dims()));
    }
    Ok(())
}

/// `weight` or ones, `bias` or zeros, both (len) on x's device and dtype.
fn affine_or_identity(op: &'static str, x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, len: usize) -> Result<(Tensor, Tensor)> {
    let w = match weight {
        Some(w) => {
            check_vec(op, "weight", w, x, len)?;
            w.clone()
        }
        None => Tensor::ones(len, x.dtype(), x.device())?,
    };
    let b = match bias {
        Some(b) => {
            check_vec(op, "bias", b, x, len)?;
            b.clone()
        }
        None => Tensor::zeros(len, x.dtype(), x.device())?,
    };
    Ok((w, b))
}

/// Splits a packed backward result `[dx | dw | db]` into its three tensors.
fn unpack(packed: &Tensor, x: &Tensor, len: usize) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let numel = x.elem_count();
    let dx = packed.narrow(0, 0, numel)?.reshape(x.shape())?;
    let dw = packed.narrow(0, numel, len)?;
    let db = packed.narrow(0, numel + len, len)?;
    Ok((dx, dw, db))
}

fn some_if(track: bool, t: Tensor) -> Option<Tensor> {
    if track {
        Some(t)
    } else {
        None
    }
}

// ---------------------------------------------------------------------------------------------
// BatchNorm (optionally fused with a residual add and a ReLU)
// ---------------------------------------------------------------------------------------------

/// Running statistics of a BatchNorm, updated in place in training mode.
#[derive(Debug, Clone, Copy)]
pub struct RunningStats<'a> {
    /// Running mean, (C).
    pub mean: &'a Var,
    /// Running (unbiased) variance, (C).
    pub var: &'a Var,
}

/// Batch statistics the forward kernel hands to the backward op and the running update.
#[derive(Debug, Clone)]
struct BnStats {
    mean: Vec<f64>,
    /// Biased variance.
    var: Vec<f64>,
}

#[derive(Debug, Clone)]
enum BnMode {
    /// Normalise with the batch statistics and publish them.
    Train(Arc<OnceLock<BnStats>>),
    /// Normalise with fixed statistics.
    Eval(BnStats),
}

/// `y = act(bn(x) + residual)`: inputs (x, [weight | bias] (2C), residual or any placeholder).
struct BatchNormOp {
    eps: f64,
    mode: BnMode,
    relu: bool,
    residual: bool,
}

/// Inputs (x, y, grad); output `[dx | dresidual (when residual) | dweight | dbias]`.
struct BatchNormBackward {
    eps: f64,
    stats: BnStats,
    train: bool,
    relu: bool,
    residual: bool,
    weight: Vec<f64>,
}

fn bn_channel_stats<T: Real>(x: &[T], n: usize, c: usize, s: usize) -> BnStats {
    let st: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ci| {
            if n == 0 || s == 0 {
                return (0.0, 0.0);
            }
            let k = x[ci * s];
            let (mut s1, mut s2) = (0f64, 0f64);
            for ni in 0..n {
                let (a, b) = sum_shifted(&x[(ni * c + ci) * s..(ni * c + ci + 1) * s], k);
                s1 += a;
                s2 += b;
            }
            moments(k.to_f64(), s1, s2, n * s)
        })
        .collect();
    BnStats { mean: st.iter().map(|v| v.0).collect(), var: st.iter().map(|v| v.1).collect() }
}

#[allow(clippy::too_many_arguments)]
fn bn_fwd_typed<T: Real>(op: &BatchNormOp, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, rs: &CpuStorage, rl: &Layout) -> Result<CpuStorage> {
    let (n, c, s) = ncs("batch_norm", xl.dims())?;
    let x = contiguous::<T>(xs, xl)?;
    let wb = contiguous::<T>(ws, wl)?;
    if wb.len() != 2 * c {
        return Err(internal_err("batch_norm", "weight/bias length"));
    }
    let res = if op.residual {
        if rl.dims() != xl.dims() {
            return Err(shape_err("batch_norm", "residual", format!("{:?}", xl.dims()), rl.dims()));
        }
        Some(contiguous::<T>(rs, rl)?)
    } else {
        None
    };
    let stats = match &op.mode {
        BnMode::Train(_) => bn_channel_stats(&x, n, c, s),
        BnMode::Eval(st) => st.clone(),
    };
    let coef: Vec<(T, T)> = (0..c)
        .map(|ci| {
            let scale = wb[ci].to_f64() * inv_std(stats.var[ci], op.eps);
            (T::from_f64(scale), T::from_f64(wb[c + ci].to_f64() - stats.mean[ci] * scale))
        })
        .collect();
    let mut y = vec![T::zero(); x.len()];
    if s > 0 {
        let relu = op.relu;
        let zero = T::zero();
        y.par_chunks_mut(s).zip(x.par_chunks(s)).with_min_len(MIN_TASK_ELEMS.div_ceil(s)).enumerate().for_each(|(i, (yo, xi))| {
            let (a, bb) = coef[i % c];
            match (&res, relu) {
                (None, false) => affine_into(yo, xi, a, bb),
                (None, true) => {
                    for (o, v) in yo.iter_mut().zip(xi) {
                        let t = *v * a + bb;
                        *o = if t > zero { t } else { zero };
                    }
                }
                (Some(r), _) => {
                    let ri = &r[i * s..(i + 1) * s];
                    for ((o, v), rv) in yo.iter_mut().zip(xi).zip(ri) {
                        let t = *v * a + bb + *rv;
                        *o = if relu && t.partial_cmp(&zero) != Some(std::cmp::Ordering::Greater) { zero } else { t };
                    }
                }
            }
        });
    }
    if let BnMode::Train(slot) = &op.mode {
        // Set once per op instance (one forward); a second set cannot happen.
        let _ = slot.set(stats);
    }
    Ok(T::to_cpu_storage_owned(y))
}

impl CustomOp3 for BatchNormOp {
    fn name(&self) -> &'static str {
        "bevcon-batch-norm"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, rs: &CpuStorage, rl: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let out = dispatch_real!(self.name(), xs, bn_fwd_typed(self, xs, xl, ws, wl, rs, rl))?;
        Ok((out, xl.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, wb: &Tensor, r: &Tensor, res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (stats, train) = match &self.mode {
            BnMode::Train(slot) => (slot.get().cloned().ok_or_else(|| internal_err("batch_norm", "backward before forward"))?, true),
            BnMode::Eval(st) => (st.clone(), false),
        };
        let c = wb.elem_count() / 2;
        let weight = host_f64(&wb.narrow(0, 0, c)?)?;
        let op = BatchNormBackward { eps: self.eps, stats, train, relu: self.relu, residual: self.residual, weight };
        let packed = x.apply_op3_no_bwd(res, grad, &op)?;
        let numel = x.elem_count();
        let dx = packed.narrow(0, 0, numel)?.reshape(x.shape())?;
        let off = if self.residual { 2 * numel } else { numel };
        let dr = if self.residual && r.track_op() { Some(packed.narrow(0, numel, numel)?.reshape(x.shape())?) } else { None };
        let dwb = packed.narrow(0, off, 2 * c)?;
        Ok((some_if(x.track_op(), dx), some_if(wb.track_op(), dwb), dr))
    }
}

fn bn_bwd_typed<T: Real>(op: &BatchNormBackward, xs: &CpuStorage, xl: &Layout, ys: &CpuStorage, yl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<CpuStorage> {
    let (n, c, s) = ncs("batch_norm_backward", xl.dims())?;
    if gl.dims() != xl.dims() || yl.dims() != xl.dims() {
        return Err(shape_err("batch_norm_backward", "grad", format!("{:?}", xl.dims()), gl.dims()));
    }
    let x = contiguous::<T>(xs, xl)?;
    let dy = contiguous::<T>(gs, gl)?;
    let y = if op.relu { Some(contiguous::<T>(ys, yl)?) } else { None };
    let numel = x.len();
    let st = &op.stats;
    let zero = T::zero();
    // Upstream gradient through the ReLU: g' = g where y > 0.
    let masked = |d: &[T], yv: Option<&[T]>, buf: &mut Vec<T>| {
        buf.clear();
        match yv {
            None => buf.extend_from_slice(d),
            Some(yv) => buf.extend(d.iter().zip(yv).map(|(g, v)| if *v > zero { *g } else { zero })),
        }
    };
    // Per channel: (sum g', sum g' (x - mean)).
    let sums: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ci| {
            let m = T::from_f64(st.mean[ci]);
            let (mut a, mut b) = (0f64, 0f64);
            let mut buf = Vec::with_capacity(s);
            for ni in 0..n {
                let r = (ni * c + ci) * s..(ni * c + ci + 1) * s;
                let (p, q) = match &y {
                    None => sum_dy_dyxm(&dy[r.clone()], &x[r], m),
                    Some(yv) => {
                        masked(&dy[r.clone()], Some(&yv[r.clone()]), &mut buf);
                        sum_dy_dyxm(&buf, &x[r], m)
                    }
                };
                a += p;
                b += q;
            }
            (a, b)
        })
        .collect();
    let cnt = (n * s).max(1) as f64;
    // dx = A g' + B x + C per channel.
    let coef: Vec<(T, T, T)> = (0..c)
        .map(|ci| {
            let inv = inv_std(st.var[ci], op.eps);
            let alpha = op.weight[ci] * inv;
            if op.train {
                let beta = sums[ci].0 / cnt;
                let gamma = inv * inv * sums[ci].1 / cnt;
                (T::from_f64(alpha), T::from_f64(-alpha * gamma), T::from_f64(alpha * (st.mean[ci] * gamma - beta)))
            } else {
                (T::from_f64(alpha), T::zero(), T::zero())
            }
        })
        .collect();
    let extra = if op.residual { numel } else { 0 };
    let mut out = vec![T::zero(); numel + extra + 2 * c];
    let (dx, tail) = out.split_at_mut(numel);
    let (dres, tail) = tail.split_at_mut(extra);
    if s > 0 {
        let train = op.train;
        let work = |i: usize, o: &mut [T], dr: Option<&mut [T]>| {
            let (a, b, cc) = coef[i % c];
            let r = i * s..(i + 1) * s;
            let (d, xv) = (&dy[r.clone()], &x[r.clone()]);
            let mut buf = Vec::new();
            let g: &[T] = match &y {
                None => d,
                Some(yv) => {
                    masked(d, Some(&yv[r]), &mut buf);
                    &buf
                }
            };
            if train {
                affine2_into(o, g, xv, a, b, cc);
            } else {
                for (oo, gg) in o.iter_mut().zip(g) {
                    *oo = *gg * a;
                }
            }
            if let Some(dr) = dr {
                dr.copy_from_slice(g);
            }
        };
        let min = MIN_TASK_ELEMS.div_ceil(s);
        if op.residual {
            dx.par_chunks_mut(s).zip(dres.par_chunks_mut(s)).with_min_len(min).enumerate().for_each(|(i, (o, dr))| work(i, o, Some(dr)));
        } else {
            dx.par_chunks_mut(s).with_min_len(min).enumerate().for_each(|(i, o)| work(i, o, None));
        }
    }
    for ci in 0..c {
        tail[ci] = T::from_f64(inv_std(st.var[ci], op.eps) * sums[ci].1);
        tail[c + ci] = T::from_f64(sums[ci].0);
    }
    Ok(T::to_cpu_storage_owned(out))
}

impl CustomOp3 for BatchNormBackward {
    fn name(&self) -> &'static str {
        "bevcon-batch-norm-backward"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ys: &CpuStorage, yl: &Layout, gs: &CpuStorage, gl: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let out = dispatch_real!(self.name(), xs, bn_bwd_typed(self, xs, xl, ys, yl, gs, gl))?;
        let numel = xl.shape().elem_count();
        let len = numel + if self.residual { numel } else { 0 } + 2 * self.weight.len();
        Ok((out, Shape::from(len)))
    }
}

/// Values of a (C) tensor as f64 (any device / dtype).
fn host_f64(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.detach().to_dtype(DType::F64)?.to_device(&candle_core::Device::Cpu)?.to_vec1::<f64>()?)
}

thread_local! {
    /// Set by [`without_running_updates`].
    static RUNNING_FROZEN: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with the running-statistics update of every training-mode batch norm called on this
/// thread skipped (the batch statistics still normalise, and gradients are unchanged): for a
/// data-parallel step's second and later micro-batches, so that the running statistics follow
/// micro-batch 0 alone (as DDP keeps rank 0's buffers) and do not depend on which thread ran
/// first. Nests; restores the previous setting when `f` returns or panics.
pub fn without_running_updates<R>(f: impl FnOnce() -> R) -> R {
    crate::util::with_thread_flag(&RUNNING_FROZEN, f)
}

/// PyTorch's running update: `r = (1 - m) r + m batch`, with the unbiased batch variance
/// (nothing inside [`without_running_updates`]).
fn update_running(running: RunningStats<'_>, mean: &Tensor, var_biased: &Tensor, count: usize, momentum: f64) -> Result<()> {
    if RUNNING_FROZEN.with(|c| c.get()) {
        return Ok(());
    }
    let unb = count as f64 / (count as f64 - 1.0);
    let rm = running.mean.as_tensor();
    let rv = running.var.as_tensor();
    let bm = mean.detach().to_dtype(rm.dtype())?;
    let bv = (var_biased.detach().to_dtype(rv.dtype())? * unb)?;
    running.mean.set(&((rm.detach() * (1.0 - momentum))? + (bm * momentum)?)?)?;
    running.var.set(&((rv.detach() * (1.0 - momentum))? + (bv * momentum)?)?)?;
    Ok(())
}

fn check_bn(x: &Tensor, running: Option<RunningStats<'_>>, training: bool, residual: Option<&Tensor>) -> Result<(usize, usize, usize)> {
    const OP: &str = "batch_norm";
    let (n, c, s) = ncs(OP, x.dims())?;
    if let Some(r) = running {
        for (arg, v) in [("running_mean", r.mean), ("running_var", r.var)] {
            if v.dims() != [c] {
                return Err(shape_err(OP, arg, format!("({c})"), v.dims()));
            }
            if !v.device().same_device(x.device()) {
                return Err(KernelError::Device { op: OP, arg });
            }
        }
    } else if !training {
        return Err(param_err(OP, "evaluation mode needs running statistics"));
    }
    if training && n * s <= 1 {
        return Err(param_err(OP, format!("training needs more than one value per channel, got input {:?}", x.dims())));
    }
    if let Some(r) = residual {
        check_like(OP, "residual", r, x)?;
        if r.dims() != x.dims() {
            return Err(shape_err(OP, "residual", format!("{:?}", x.dims()), r.dims()));
        }
    }
    Ok((n, c, s))
}

/// How a BatchNorm normalises: batch statistics (training) or running statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchNormMode {
    /// Batch statistics (and a running-statistics update) when true; running statistics else.
    pub training: bool,
    /// PyTorch's momentum of the running update (0.1 in PyTorch).
    pub momentum: f64,
    /// Added to the variance (1e-5 in PyTorch).
    pub eps: f64,
}

impl BatchNormMode {
    /// Training mode with PyTorch's defaults (momentum 0.1, eps 1e-5).
    pub const TRAIN: Self = Self { training: true, momentum: 0.1, eps: 1e-5 };
    /// Evaluation mode with PyTorch's default eps 1e-5.
    pub const EVAL: Self = Self { training: false, momentum: 0.1, eps: 1e-5 };
}

fn bn_fused(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, running: Option<RunningStats<'_>>, mode: BatchNormMode, residual: Option<&Tensor>, relu: bool) -> Result<Tensor> {
    const OP: &str = "batch_norm";
    let (n, c, s) = check_bn(x, running, mode.training, residual)?;
    if !fused_path(x) {
        return bn_composed(x, weight, bias, running, mode, residual, relu);
    }
    let (w, b) = affine_or_identity(OP, x, weight, bias, c)?;
    let wb = Tensor::cat(&[&w, &b], 0)?;
    let r = residual.unwrap_or(x);
    let has_res = residual.is_some();
    let BatchNormMode { training, momentum, eps } = mode;
    if training {
        let slot = Arc::new(OnceLock::new());
        let y = x.apply_op3(&wb, r, BatchNormOp { eps, mode: BnMode::Train(slot.clone()), relu, residual: has_res })?;
        if let Some(run) = running {
            let st = slot.get().ok_or_else(|| internal_err(OP, "forward published no statistics"))?;
            let mean = Tensor::from_slice(&st.mean, c, x.device())?;
            let var = Tensor::from_slice(&st.var, c, x.device())?;
            update_running(run, &mean, &var, n * s, momentum)?;
        }
        Ok(y)
    } else {
        let run = running.ok_or_else(|| param_err(OP, "evaluation mode needs running statistics"))?;
        let stats = BnStats { mean: host_f64(run.mean.as_tensor())?, var: host_f64(run.var.as_tensor())? };
        Ok(x.apply_op3(&wb, r, BatchNormOp { eps, mode: BnMode::Eval(stats), relu, residual: has_res })?)
    }
}

fn bn_composed(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, running: Option<RunningStats<'_>>, mode: BatchNormMode, residual: Option<&Tensor>, relu: bool) -> Result<Tensor> {
    const OP: &str = "batch_norm_composed";
    let (n, c, s) = check_bn(x, running, mode.training, residual)?;
    let (w, b) = affine_or_identity(OP, x, weight, bias, c)?;
    if matches!(x.dtype(), DType::F16 | DType::BF16) {
        return bn_composed_half(x, (&w, &b), running, mode, residual, relu, (n, c, s));
    }
    let BatchNormMode { training, momentum, eps } = mode;
    let x3 = x.reshape((n, c, s))?;
    let w3 = w.reshape((1, c, 1))?;
    let b3 = b.reshape((1, c, 1))?;
    let y = if training {
        let mean = x3.mean_keepdim(2)?.mean_keepdim(0)?;
        let xc = x3.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(2)?.mean_keepdim(0)?;
        let inv = (var.clone() + eps)?.sqrt()?.recip()?;
        let y = xc.broadcast_mul(&inv.broadcast_mul(&w3)?)?.broadcast_add(&b3)?;
        if let Some(r) = running {
            update_running(r, &mean.flatten_all()?, &var.flatten_all()?, n * s, momentum)?;
        }
        y
    } else {
        let r = running.ok_or_else(|| param_err(OP, "evaluation mode needs running statistics"))?;
        let rm = r.mean.as_tensor().detach().to_dtype(x.dtype())?.reshape((1, c, 1))?;
        let rv = r.var.as_tensor().detach().to_dtype(x.dtype())?.reshape((1, c, 1))?;
        let scale = (rv + eps)?.sqrt()?.recip()?.broadcast_mul(&w3)?;
        let shift = b3.broadcast_sub(&rm.broadcast_mul(&scale)?)?;
        x3.broadcast_mul(&scale)?.broadcast_add(&shift)?
    };
    let y = y.reshape(x.shape())?;
    residual_relu(y, residual, relu)
}

/// The composed BatchNorms' epilogue: `y (+ residual)`, then the ReLU when `relu`.
fn residual_relu(y: Tensor, residual: Option<&Tensor>, relu: bool) -> Result<Tensor> {
    let y = match residual {
        Some(r) => (y + r)?,
        None => y,
    };
    if relu {
        crate::act::relu_composed(&y)
    } else {
        Ok(y)
    }
}

/// A half-precision (f16 / bf16) `x`: `f` on `x`, `weight` and `bias` cast to f32, its result
/// cast back to `x`'s dtype (`Some`); `None` for any other dtype (the caller computes in it).
/// Layer and group norms take their statistics over one row or group: in f32, as PyTorch's
/// autocast runs them.
fn half_in_f32(
    x: &Tensor,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    f: impl FnOnce(&Tensor, Option<&Tensor>, Option<&Tensor>) -> Result<Tensor>,
) -> Result<Option<Tensor>> {
    let dt = x.dtype();
    if !matches!(dt, DType::F16 | DType::BF16) {
        return Ok(None);
    }
    let up = |t: Option<&Tensor>| t.map(|t| t.to_dtype(DType::F32)).transpose();
    let (w, b) = (up(weight)?, up(bias)?);
    Ok(Some(f(&x.to_dtype(DType::F32)?, w.as_ref(), b.as_ref())?.to_dtype(dt)?))
}

/// [`bn_composed`] of a half-precision `x` (f16 / bf16): the statistics (batch mean and biased
/// variance, or the running ones) and the per-channel scale and shift in f32, the normalisation
/// `x * scale + shift` (and the residual, the ReLU) in `x`'s dtype. Summing thousands of values
/// per channel in half precision loses the mean's low bits; cuDNN and PyTorch's autocast keep
/// BatchNorm's statistics in f32 too. Gradients reach `x` through both the normalisation and the
/// f32 statistics, as in the f32 path.
fn bn_composed_half(
    x: &Tensor,
    wb: (&Tensor, &Tensor),
    running: Option<RunningStats<'_>>,
    mode: BatchNormMode,
    residual: Option<&Tensor>,
    relu: bool,
    ncs: (usize, usize, usize),
) -> Result<Tensor> {
    const OP: &str = "batch_norm_composed";
    let (n, c, s) = ncs;
    let dt = x.dtype();
    let BatchNormMode { training, momentum, eps } = mode;
    let x3 = x.reshape((n, c, s))?;
    let w3 = wb.0.to_dtype(DType::F32)?.reshape((1, c, 1))?;
    let b3 = wb.1.to_dtype(DType::F32)?.reshape((1, c, 1))?;
    let (mean, var) = if training {
        let x32 = x3.to_dtype(DType::F32)?;
        let mean = x32.mean_keepdim(2)?.mean_keepdim(0)?;
        let var = x32.broadcast_sub(&mean)?.sqr()?.mean_keepdim(2)?.mean_keepdim(0)?;
        if let Some(r) = running {
            update_running(r, &mean.flatten_all()?, &var.flatten_all()?, n * s, momentum)?;
        }
        (mean, var)
    } else {
        let r = running.ok_or_else(|| param_err(OP, "evaluation mode needs running statistics"))?;
        let rm = r.mean.as_tensor().detach().to_dtype(DType::F32)?.reshape((1, c, 1))?;
        let rv = r.var.as_tensor().detach().to_dtype(DType::F32)?.reshape((1, c, 1))?;
        (rm, rv)
    };
    let scale = (var + eps)?.sqrt()?.recip()?.broadcast_mul(&w3)?;
    let shift = b3.broadcast_sub(&mean.broadcast_mul(&scale)?)?;
    let y = x3.broadcast_mul(&scale.to_dtype(dt)?)?.broadcast_add(&shift.to_dtype(dt)?)?.reshape(x.shape())?;
    residual_relu(y, residual, relu)
}

/// BatchNorm over channel dim 1 with PyTorch's semantics (`F.batch_norm`).
///
/// `x`: (N, C, *) -> (N, C, *); `weight`, `bias`: (C) or `None` (1 / 0); `running`: (C) buffers.
/// With `training`, normalises with the batch statistics (biased variance) and, when `running`
/// is given, updates it in place as PyTorch: `r = (1 - momentum) r + momentum batch`, with the
/// unbiased variance for `running.var`. Without `training`, normalises with `running` (required).
/// Differentiable w.r.t. `x`, `weight` and `bias` (fused backward on CPU f32/f64).
pub fn batch_norm(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, running: Option<RunningStats<'_>>, training: bool, momentum: f64, eps: f64) -> Result<Tensor> {
    bn_fused(x, weight, bias, running, BatchNormMode { training, momentum, eps }, None, false)
}

/// The composed-op path of [`batch_norm`] (same arguments, shapes and semantics), built from
/// candle ops that run on every device.
pub fn batch_norm_composed(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, running: Option<RunningStats<'_>>, training: bool, momentum: f64, eps: f64) -> Result<Tensor> {
    bn_composed(x, weight, bias, running, BatchNormMode { training, momentum, eps }, None, false)
}

/// `relu(batch_norm(x) [+ residual])` in one op (one pass forward, one op backward; keeps one
/// activation alive instead of three). Arguments as [`batch_norm`]; `residual`: the shape of
/// `x` or `None`. Differentiable w.r.t. `x`, `weight`, `bias` and `residual`.
pub fn batch_norm_relu(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, running: Option<RunningStats<'_>>, mode: BatchNormMode, residual: Option<&Tensor>) -> Result<Tensor> {
    bn_fused(x, weight, bias, running, mode, residual, true)
}

/// The composed-op path of [`batch_norm_relu`] (same arguments, shapes and semantics).
pub fn batch_norm_relu_composed(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, running: Option<RunningStats<'_>>, mode: BatchNormMode, residual: Option<&Tensor>) -> Result<Tensor> {
    bn_composed(x, weight, bias, running, mode, residual, true)
}

// ---------------------------------------------------------------------------------------------
// GroupNorm
// ---------------------------------------------------------------------------------------------

struct GroupNormOp {
    groups: usize,
    eps: f64,
}

struct GroupNormBackward {
    groups: usize,
    eps: f64,
}

/// `(mean, inv_std)` of one contiguous block.
fn block_stats<T: Real>(v: &[T], eps: f64) -> (f64, f64) {
    if v.is_empty() {
        return (0.0, inv_std(0.0, eps));
    }
    let k = v[0];
    let (s1, s2) = sum_shifted(v, k);
    let (m, var) = moments(k.to_f64(), s1, s2, v.len());
    (m, inv_std(var, eps))
}

fn gn_fwd_typed<T: Real>(op: &GroupNormOp, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, bs: &CpuStorage, bl: &Layout) -> Result<CpuStorage> {
    let (_, c, s) = ncs("group_norm", xl.dims())?;
    let x = contiguous::<T>(xs, xl)?;
    let w = contiguous::<T>(ws, wl)?;
    let b = contiguous::<T>(bs, bl)?;
    let cg = c / op.groups;
    let blk = cg * s;
    let mut y = vec![T::zero(); x.len()];
    if blk > 0 {
        y.par_chunks_mut(blk).zip(x.par_chunks(blk)).enumerate().for_each(|(bi, (yo, xi))| {
            let (m, inv) = block_stats(xi, op.eps);
            let g = bi % op.groups;
            for k in 0..cg {
                let ci = g * cg + k;
                let scale = w[ci].to_f64() * inv;
                let shift = b[ci].to_f64() - m * scale;
                affine_into(&mut yo[k * s..(k + 1) * s], &xi[k * s..(k + 1) * s], T::from_f64(scale), T::from_f64(shift));
            }
        });
    }
    Ok(T::to_cpu_storage_owned(y))
}

fn gn_bwd_typed<T: Real>(op: &GroupNormBackward, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<CpuStorage> {
    let (_, c, s) = ncs("group_norm_backward", xl.dims())?;
    if gl.dims() != xl.dims() {
        return Err(shape_err("group_norm_backward", "grad", format!("{:?}", xl.dims()), gl.dims()));
    }
    let x = contiguous::<T>(xs, xl)?;
    let w = contiguous::<T>(ws, wl)?;
    let dy = contiguous::<T>(gs, gl)?;
    let numel = x.len();
    let cg = c / op.groups;
    let blk = cg * s;
    let mut out = vec![T::zero(); numel + 2 * c];
    let (dx, tail) = out.split_at_mut(numel);
    let mut acc = vec![(0f64, 0f64); c];
    if blk > 0 {
        // Per block: per-channel (inv * sum dy (x - m), sum dy) for dgamma / dbeta.
        let parts: Vec<Vec<(f64, f64)>> = dx
            .par_chunks_mut(blk)
            .zip(x.par_chunks(blk).zip(dy.par_chunks(blk)))
            .enumerate()
            .map(|(bi, (o, (xi, di)))| {
                let (m, inv) = block_stats(xi, op.eps);
                let g = bi % op.groups;
                let mt = T::from_f64(m);
                let sums: Vec<(f64, f64)> = (0..cg).map(|k| sum_dy_dyxm(&di[k * s..(k + 1) * s], &xi[k * s..(k + 1) * s], mt)).collect();
                let cnt = blk as f64;
                let (mut a, mut b2) = (0f64, 0f64);
                for (k, (s1, s2)) in sums.iter().enumerate() {
                    let wc = w[g * cg + k].to_f64();
                    a += wc * s1;
                    b2 += wc * s2;
                }
                let a = a / cnt;
                let b2 = inv * b2 / cnt;
                let bcoef = T::from_f64(-inv * inv * b2);
                let cc = T::from_f64(inv * (inv * b2 * m - a));
                for k in 0..cg {
                    let ak = T::from_f64(inv * w[g * cg + k].to_f64());
                    affine2_into(&mut o[k * s..(k + 1) * s], &di[k * s..(k + 1) * s], &xi[k * s..(k + 1) * s], ak, bcoef, cc);
                }
                sums.iter().map(|(s1, s2)| (inv * s2, *s1)).collect()
            })
            .collect();
        for (bi, p) in parts.iter().enumerate() {
            let g = bi % op.groups;
            for (k, (dg, db)) in p.iter().enumerate() {
                acc[g * cg + k].0 += dg;
                acc[g * cg + k].1 += db;
            }
        }
    }
    for ci in 0..c {
        tail[ci] = T::from_f64(acc[ci].0);
        tail[c + ci] = T::from_f64(acc[ci].1);
    }
    Ok(T::to_cpu_storage_owned(out))
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "bevcon-group-norm"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, bs: &CpuStorage, bl: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let out = dispatch_real!(self.name(), xs, gn_fwd_typed(self, xs, xl, ws, wl, bs, bl))?;
        Ok((out, xl.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(w, grad, &GroupNormBackward { groups: self.groups, eps: self.eps })?;
        let (dx, dw, db) = unpack(&packed, x, w.elem_count())?;
        Ok((some_if(x.track_op(), dx), some_if(w.track_op(), dw), some_if(b.track_op(), db)))
    }
}

impl CustomOp3 for GroupNormBackward {
    fn name(&self) -> &'static str {
        "bevcon-group-norm-backward"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, gs: &CpuStorage, gl: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let out = dispatch_real!(self.name(), xs, gn_bwd_typed(self, xs, xl, ws, wl, gs, gl))?;
        let len = xl.shape().elem_count() + 2 * wl.shape().elem_count();
        Ok((out, Shape::from(len)))
    }
}

fn check_gn(x: &Tensor, groups: usize) -> Result<usize> {
    const OP: &str = "group_norm";
    let (_, c, _) = ncs(OP, x.dims())?;
    if groups == 0 || c % groups != 0 {
        return Err(param_err(OP, format!("groups {groups} must divide C {c}")));
    }
    Ok(c)
}

/// GroupNorm with PyTorch's semantics (`F.group_norm`).
///
/// `x`: (N, C, *) -> (N, C, *); statistics over each of `groups` groups of C / groups channels
/// (and all trailing dims) per sample, biased variance; `weight`, `bias`: (C) or `None`.
/// Differentiable w.r.t. `x`, `weight` and `bias` (fused backward on CPU f32/f64).
pub fn group_norm(x: &Tensor, groups: usize, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    let c = check_gn(x, groups)?;
    if !fused_path(x) {
        return group_norm_composed(x, groups, weight, bias, eps);
    }
    let (w, b) = affine_or_identity("group_norm", x, weight, bias, c)?;
    Ok(x.apply_op3(&w, &b, GroupNormOp { groups, eps })?)
}

/// The composed-op path of [`group_norm`] (same arguments, shapes and semantics).
pub fn group_norm_composed(x: &Tensor, groups: usize, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    let c = check_gn(x, groups)?;
    if let Some(y) = half_in_f32(x, weight, bias, |x, w, b| group_norm_composed(x, groups, w, b, eps))? {
        return Ok(y);
    }
    let (w, b) = affine_or_identity("group_norm_composed", x, weight, bias, c)?;
    let n = x.dim(0)?;
    let xg = x.reshape((n, groups, ()))?;
    let mean = xg.mean_keepdim(2)?;
    let xc = xg.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(2)?;
    let xh = xc.broadcast_div(&(var + eps)?.sqrt()?)?.reshape((n, c, ()))?;
    let y = xh.broadcast_mul(&w.reshape((1, c, 1))?)?.broadcast_add(&b.reshape((1, c, 1))?)?;
    Ok(y.reshape(x.shape())?)
}

// ---------------------------------------------------------------------------------------------
// LayerNorm
// ---------------------------------------------------------------------------------------------

struct LayerNormOp {
    eps: f64,
}

struct LayerNormBackward {
    eps: f64,
}

fn rows_per_task(d: usize) -> usize {
    MIN_TASK_ELEMS.div_ceil(d.max(1))
}

fn ln_fwd_typed<T: Real>(op: &LayerNormOp, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, bs: &CpuStorage, bl: &Layout) -> Result<CpuStorage> {
    let d = *xl.dims().last().ok_or_else(|| shape_err("layer_norm", "x", "(..., D)", xl.dims()))?;
    let x = contiguous::<T>(xs, xl)?;
    let w = contiguous::<T>(ws, wl)?;
    let b = contiguous::<T>(bs, bl)?;
    let mut y = vec![T::zero(); x.len()];
    if d > 0 {
        y.par_chunks_mut(d).zip(x.par_chunks(d)).with_min_len(rows_per_task(d)).for_each(|(yo, xi)| {
            let (m, inv) = block_stats(xi, op.eps);
            let (mt, it) = (T::from_f64(m), T::from_f64(inv));
            for ((o, v), (wv, bv)) in yo.iter_mut().zip(xi).zip(w.iter().zip(b.iter())) {
                *o = (*v - mt) * it * *wv + *bv;
            }
        });
    }
    Ok(T::to_cpu_storage_owned(y))
}

fn ln_bwd_typed<T: Real>(op: &LayerNormBackward, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<CpuStorage> {
    let d = *xl.dims().last().ok_or_else(|| shape_err("layer_norm_backward", "x", "(..., D)", xl.dims()))?;
    if gl.dims() != xl.dims() {
        return Err(shape_err("layer_norm_backward", "grad", format!("{:?}", xl.dims()), gl.dims()));
    }
    let x = contiguous::<T>(xs, xl)?;
    let w = contiguous::<T>(ws, wl)?;
    let dy = contiguous::<T>(gs, gl)?;
    let numel = x.len();
    let mut out = vec![T::zero(); numel + 2 * d];
    let (dx, tail) = out.split_at_mut(numel);
    let mut dg = vec![0f64; d];
    let mut db = vec![0f64; d];
    if let Some(rows) = numel.checked_div(d) {
        let chunk_rows = rows.div_ceil(4 * crate::util::threads()).max(rows_per_task(d)).max(1);
        let parts: Vec<(Vec<f64>, Vec<f64>)> = dx
            .par_chunks_mut(chunk_rows * d)
            .zip(x.par_chunks(chunk_rows * d).zip(dy.par_chunks(chunk_rows * d)))
            .map(|(o, (xi, di))| {
                let mut pg = vec![0f64; d];
                let mut pb = vec![0f64; d];
                let mut gh = vec![T::zero(); d];
                for ((orow, xr), dr) in o.chunks_mut(d).zip(xi.chunks(d)).zip(di.chunks(d)) {
                    let (m, inv) = block_stats(xr, op.eps);
                    let (mt, it) = (T::from_f64(m), T::from_f64(inv));
                    let (mut a, mut b2) = (0f64, 0f64);
                    for k in 0..d {
                        let xh = (xr[k] - mt) * it;
                        let g = dr[k] * w[k];
                        gh[k] = g;
                        a += g.to_f64();
                        b2 += (g * xh).to_f64();
                        pg[k] += (dr[k] * xh).to_f64();
                        pb[k] += dr[k].to_f64();
                    }
                    let (a, b2) = (T::from_f64(a / d as f64), T::from_f64(b2 / d as f64));
                    for k in 0..d {
                        let xh = (xr[k] - mt) * it;
                        orow[k] = it * (gh[k] - a - xh * b2);
                    }
                }
                (pg, pb)
            })
            .collect();
        for (pg, pb) in parts {
            for k in 0..d {
                dg[k] += pg[k];
                db[k] += pb[k];
            }
        }
    }
    for k in 0..d {
        tail[k] = T::from_f64(dg[k]);
        tail[d + k] = T::from_f64(db[k]);
    }
    Ok(T::to_cpu_storage_owned(out))
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "bevcon-layer-norm"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, bs: &CpuStorage, bl: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let out = dispatch_real!(self.name(), xs, ln_fwd_typed(self, xs, xl, ws, wl, bs, bl))?;
        Ok((out, xl.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(w, grad, &LayerNormBackward { eps: self.eps })?;
        let (dx, dw, db) = unpack(&packed, x, w.elem_count())?;
        Ok((some_if(x.track_op(), dx), some_if(w.track_op(), dw), some_if(b.track_op(), db)))
    }
}

impl CustomOp3 for LayerNormBackward {
    fn name(&self) -> &'static str {
        "bevcon-layer-norm-backward"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, gs: &CpuStorage, gl: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let out = dispatch_real!(self.name(), xs, ln_bwd_typed(self, xs, xl, ws, wl, gs, gl))?;
        let len = xl.shape().elem_count() + 2 * wl.shape().elem_count();
        Ok((out, Shape::from(len)))
    }
}

fn check_ln(x: &Tensor) -> Result<usize> {
    x.dims().last().copied().filter(|d| *d > 0).ok_or_else(|| shape_err("layer_norm", "x", "(..., D) with D > 0", x.dims()))
}

/// LayerNorm over the last dimension with PyTorch's semantics (`F.layer_norm(x, (D,), ...)`).
///
/// `x`: (..., D) -> (..., D); biased variance; `weight`, `bias`: (D) or `None`.
/// Differentiable w.r.t. `x`, `weight` and `bias` (fused backward on CPU f32/f64).
pub fn layer_norm(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    let d = check_ln(x)?;
    if !fused_path(x) {
        return layer_norm_composed(x, weight, bias, eps);
    }
    let (w, b) = affine_or_identity("layer_norm", x, weight, bias, d)?;
    Ok(x.apply_op3(&w, &b, LayerNormOp { eps })?)
}

/// The composed-op path of [`layer_norm`] (same arguments, shapes and semantics), with real
/// gradients (unlike `candle_nn::ops::layer_norm`).
pub fn layer_norm_composed(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    let d = check_ln(x)?;
    if let Some(y) = half_in_f32(x, weight, bias, |x, w, b| layer_norm_composed(x, w, b, eps))? {
        return Ok(y);
    }
    let (w, b) = affine_or_identity("layer_norm_composed", x, weight, bias, d)?;
    let last = x.rank() - 1;
    let mean = x.mean_keepdim(last)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(last)?;
    let xh = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    Ok(xh.broadcast_mul(&w)?.broadcast_add(&b)?)
}
