//! ReLU as a CustomOp with a single-pass backward (candle's own ReLU backward takes four
//! passes: zeros, compare, cast, multiply), and 2-D max pooling with stored arg-max indices.

use std::sync::{Arc, OnceLock};

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::error::{internal_err, param_err, shape_err, Result};
use crate::util::{contiguous, dispatch_real, fused_path, Real};

const CHUNK: usize = 32 * 1024;

/// NaN test for any partially ordered value.
#[inline]
fn is_nan<T: PartialOrd>(v: T) -> bool {
    v.partial_cmp(&v).is_none()
}

struct ReluOp;
struct ReluBackward;

fn relu_typed<T: Real>(s: &CpuStorage, l: &Layout) -> Result<CpuStorage> {
    let x = contiguous::<T>(s, l)?;
    let mut y = vec![T::zero(); x.len()];
    y.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(o, i)| {
        for (a, b) in o.iter_mut().zip(i) {
            *a = if *b > T::zero() { *b } else { T::zero() };
        }
    });
    Ok(T::to_cpu_storage_owned(y))
}

fn relu_bwd_typed<T: Real>(rs: &CpuStorage, rl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<CpuStorage> {
    if rl.dims() != gl.dims() {
        return Err(shape_err("relu_backward", "grad", format!("{:?}", rl.dims()), gl.dims()));
    }
    let y = contiguous::<T>(rs, rl)?;
    let g = contiguous::<T>(gs, gl)?;
    let mut dx = vec![T::zero(); y.len()];
    dx.par_chunks_mut(CHUNK).zip(y.par_chunks(CHUNK).zip(g.par_chunks(CHUNK))).for_each(|(o, (yi, gi))| {
        for ((a, b), c) in o.iter_mut().zip(yi).zip(gi) {
            *a = if *b > T::zero() { *c } else { T::zero() };
        }
    });
    Ok(T::to_cpu_storage_owned(dx))
}

impl CustomOp1 for ReluOp {
    fn name(&self) -> &'static str {
        "bevcon-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let out = dispatch_real!(self.name(), s, relu_typed(s, l))?;
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(grad, &ReluBackward)?))
    }
}

impl CustomOp2 for ReluBackward {
    fn name(&self) -> &'static str {
        "bevcon-relu-backward"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let out = dispatch_real!(self.name(), s1, relu_bwd_typed(s1, l1, s2, l2))?;
        Ok((out, l1.shape().clone()))
    }
}

/// ReLU, `max(x, 0)`, any shape. The gradient is PyTorch's: 1 where x > 0, else 0.
///
/// On CPU f32/f64 a CustomOp with a single-pass backward; elsewhere [`relu_composed`].
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if !fused_path(x) {
        return relu_composed(x);
    }
    Ok(x.apply_op1(ReluOp)?)
}

/// The composed path of [`relu`]: `x * (x > 0)`, so the gradient is PyTorch's (candle's own
/// `relu` passes the gradient at exactly 0).
pub fn relu_composed(x: &Tensor) -> Result<Tensor> {
    let mask = x.gt(&x.zeros_like()?)?.to_dtype(x.dtype())?;
    Ok(x.mul(&mask)?)
}

// ---------------------------------------------------------------------------------------------
// Max pooling
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy)]
struct PoolGeom {
    planes: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    k: usize,
    s: usize,
    p: usize,
}

fn pool_geom(op: &'static str, dims: &[usize], k: usize, s: usize, p: usize) -> Result<PoolGeom> {
    if dims.len() != 4 {
        return Err(shape_err(op, "x", "(N, C, H, W)", dims));
    }
    if k == 0 || s == 0 || 2 * p > k {
        return Err(param_err(op, format!("kernel {k}, stride {s} must be positive and padding {p} at most half the kernel")));
    }
    let (h, w) = (dims[2], dims[3]);
    if h + 2 * p < k || w + 2 * p < k {
        return Err(shape_err(op, "x", format!("(N, C, H, W) with H + 2p >= {k} and W + 2p >= {k}"), dims));
    }
    Ok(PoolGeom { planes: dims[0] * dims[1], h, w, oh: (h + 2 * p - k) / s + 1, ow: (w + 2 * p - k) / s + 1, k, s, p })
}

struct MaxPoolOp {
    k: usize,
    s: usize,
    p: usize,
    argmax: Arc<OnceLock<Vec<u32>>>,
}

struct MaxPoolBackward {
    g: PoolGeom,
    argmax: Vec<u32>,
}

fn maxpool_typed<T: Real>(op: &MaxPoolOp, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
    let g = pool_geom("max_pool2d", l.dims(), op.k, op.s, op.p)?;
    let x = contiguous::<T>(s, l)?;
    let (hw, ohw) = (g.h * g.w, g.oh * g.ow);
    let mut y = vec![T::zero(); g.planes * ohw];
    let mut idx = vec![0u32; g.planes * ohw];
    if ohw > 0 {
        y.par_chunks_mut(ohw).zip(idx.par_chunks_mut(ohw)).zip(x.par_chunks(hw)).for_each(|((yo, io), xi)| {
            for oh in 0..g.oh {
                let h0 = (oh * g.s) as isize - g.p as isize;
                let (hs, he) = (h0.max(0) as usize, ((h0 + g.k as isize).min(g.h as isize)) as usize);
                for ow in 0..g.ow {
                    let w0 = (ow * g.s) as isize - g.p as isize;
                    let (ws, we) = (w0.max(0) as usize, ((w0 + g.k as isize).min(g.w as isize)) as usize);
                    // Padding <= kernel / 2 guarantees a non-empty window.
                    let mut bi = hs * g.w + ws;
                    let mut best = xi[bi];
                    for ih in hs..he {
                        let row = &xi[ih * g.w..ih * g.w + we];
                        for (iw, v) in row.iter().enumerate().skip(ws) {
                            // Larger, or NaN (a NaN is taken and then kept, as PyTorch).
                            if (*v > best || is_nan(*v)) && !is_nan(best) {
                                best = *v;
                                bi = ih * g.w + iw;
                            }
                        }
                    }
                    yo[oh * g.ow + ow] = best;
                    io[oh * g.ow + ow] = bi as u32;
                }
            }
        });
    }
    let _ = op.argmax.set(idx);
    let shape = Shape::from((l.dims()[0], l.dims()[1], g.oh, g.ow));
    Ok((T::to_cpu_storage_owned(y), shape))
}

fn maxpool_bwd_typed<T: Real>(op: &MaxPoolBackward, s: &CpuStorage, l: &Layout) -> Result<CpuStorage> {
    let g = op.g;
    let (hw, ohw) = (g.h * g.w, g.oh * g.ow);
    if l.shape().elem_count() != g.planes * ohw {
        return Err(shape_err("max_pool2d_backward", "grad", format!("{} elements", g.planes * ohw), l.dims()));
    }
    let dy = contiguous::<T>(s, l)?;
    let mut dx = vec![T::zero(); g.planes * hw];
    if ohw > 0 {
        dx.par_chunks_mut(hw).zip(dy.par_chunks(ohw).zip(op.argmax.par_chunks(ohw))).for_each(|(o, (d, ix))| {
            for (v, i) in d.iter().zip(ix) {
                o[*i as usize] += *v;
            }
        });
    }
    Ok(T::to_cpu_storage_owned(dx))
}

impl CustomOp1 for MaxPoolOp {
    fn name(&self) -> &'static str {
        "bevcon-max-pool2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        Ok(dispatch_real!(self.name(), s, maxpool_typed(self, s, l))?)
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let g = pool_geom("max_pool2d", arg.dims(), self.k, self.s, self.p)?;
        let argmax = self.argmax.get().cloned().ok_or_else(|| internal_err("max_pool2d", "backward before forward"))?;
        let dx = grad.apply_op1_no_bwd(&MaxPoolBackward { g, argmax })?;
        Ok(Some(dx.reshape(arg.shape())?))
    }
}

impl CustomOp1 for MaxPoolBackward {
    fn name(&self) -> &'static str {
        "bevcon-max-pool2d-backward"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let out = dispatch_real!(self.name(), s, maxpool_bwd_typed(self, s, l))?;
        Ok((out, Shape::from((self.g.planes, self.g.h, self.g.w))))
    }
}

/// 2-D max pooling with PyTorch's semantics (`F.max_pool2d(x, k, s, p)`, floor mode,
/// dilation 1, padding never wins).
///
/// `x`: (N, C, H, W) -> (N, C, Ho, Wo), `Ho = (H + 2 padding - kernel) / stride + 1`. Any
/// kernel/stride (ResNet's 3x3 / 2 / 1 included); the gradient goes to the first maximal input
/// of each window. On CPU f32/f64 a CustomOp; elsewhere [`max_pool2d_composed`].
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    pool_geom("max_pool2d", x.dims(), kernel, stride, padding)?;
    if !fused_path(x) {
        return max_pool2d_composed(x, kernel, stride, padding);
    }
    if x.dims().iter().product::<usize>() > u32::MAX as usize {
        return Err(param_err("max_pool2d", "input too large for u32 indices"));
    }
    Ok(x.apply_op1(MaxPoolOp { k: kernel, s: stride, p: padding, argmax: Arc::new(OnceLock::new()) })?)
}

/// The composed path of [`max_pool2d`]: the maximum over the kernel's shifted, strided views of
/// the input padded with its minimum minus one. Gradients at ties may be shared between the
/// tied inputs (candle's `maximum` backward), unlike the CustomOp.
pub fn max_pool2d_composed(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let g = pool_geom("max_pool2d_composed", x.dims(), kernel, stride, padding)?;
    let (n, c) = (x.dim(0)?, x.dim(1)?);
    let xp = if padding > 0 {
        let low = (x.min_all()?.detach() - 1.0)?.to_dtype(x.dtype())?;
        let (hp, wp) = (g.h + 2 * padding, g.w + 2 * padding);
        let base = low.broadcast_as((n, c, hp, wp))?.contiguous()?;
        base.slice_assign(&[0..n, 0..c, padding..padding + g.h, padding..padding + g.w], x)?
    } else {
        x.clone()
    };
    let mut out: Option<Tensor> = None;
    for ki in 0..kernel {
        for kj in 0..kernel {
            let v = xp.narrow(2, ki, (g.oh - 1) * stride + 1)?.narrow(3, kj, (g.ow - 1) * stride + 1)?;
            let v = if stride > 1 {
                let v = v.pad_with_zeros(2, 0, stride - 1)?.pad_with_zeros(3, 0, stride - 1)?;
                v.reshape((n, c, g.oh, stride, g.ow, stride))?.narrow(3, 0, 1)?.narrow(5, 0, 1)?.reshape((n, c, g.oh, g.ow))?
            } else {
                v
            };
            out = Some(match out {
                None => v,
                Some(o) => o.maximum(&v)?,
            });
        }
    }
    out.ok_or_else(|| param_err("max_pool2d_composed", "empty kernel"))
}
