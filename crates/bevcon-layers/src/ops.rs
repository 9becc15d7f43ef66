//! Gradient-safe replacements for candle ops whose backward is missing or wrong
//! (see `shared/spec/candle.md`): layer norm, softmax, nearest / bilinear upsampling,
//! k x k max pooling with any stride and padding, and convolutions whose stride-2 backward works
//! for every input size.
//!
//! Everything here is composed from candle ops with a correct backward (arithmetic, reductions,
//! `narrow`, `reshape`, `index_select`, `where_cond`, `conv2d` at exact sizes), so it runs on any
//! device and in any float dtype. Convolution, max pooling, layer norm and ReLU dispatch to
//! `bevcon_kernels`: fused CPU kernels on the CPU (f32/f64), those kernels' composed-op twins
//! elsewhere.

use candle_core::{DType, Device, Tensor, D};

use crate::error::{check_rank, config_err, shape_err, Result};

/// Layer normalisation over the last dimension with gradients to the input, the weight and the
/// bias (candle's fused `layer_norm` has no backward): `bevcon_kernels::layer_norm`, a fused
/// per-row kernel on the CPU, composed candle ops elsewhere.
///
/// `x`: (..., C); `weight`, `bias`: (C). Output: same shape as `x`.
/// `y = (x - mean) / sqrt(var + eps) * weight + bias` with the biased variance, as PyTorch.
pub fn layer_norm(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    if x.rank() == 0 {
        return Err(shape_err("layer_norm", "x", "(..., C)", x.dims()));
    }
    let c = x.dim(D::Minus1)?;
    for (name, t) in [("weight", weight), ("bias", bias)] {
        if let Some(t) = t {
            if t.dims() != [c] {
                return Err(shape_err("layer_norm", name, format!("({c})"), t.dims()));
            }
        }
    }
    Ok(bevcon_kernels::layer_norm(x, weight, bias, eps)?)
}

/// `dt` widened to at least f32: f16 / bf16 -> f32, anything else unchanged. The dtype of what
/// mixed precision keeps out of half precision: sampling coordinates, losses, normalisation
/// statistics.
pub fn at_least_f32(dt: DType) -> DType {
    if matches!(dt, DType::F16 | DType::BF16) {
        DType::F32
    } else {
        dt
    }
}

/// `t` in [`at_least_f32`] of its dtype (a differentiable cast of a half-precision tensor; any
/// other tensor unchanged).
pub fn widen(t: &Tensor) -> Result<Tensor> {
    let dt = at_least_f32(t.dtype());
    Ok(if dt == t.dtype() { t.clone() } else { t.to_dtype(dt)? })
}

/// A half-precision (f16 / bf16) `x`: `f` of `x` in f32, cast back to `x`'s dtype (`Some`);
/// `None` for other dtypes. For the exponentials and sums of softmaxes, which PyTorch's autocast
/// runs in f32 too.
fn half_in_f32(x: &Tensor, f: impl FnOnce(&Tensor) -> Result<Tensor>) -> Result<Option<Tensor>> {
    let dt = x.dtype();
    if at_least_f32(dt) == dt {
        return Ok(None);
    }
    Ok(Some(f(&widen(x)?)?.to_dtype(dt)?))
}

/// Numerically stable softmax over dimension `dim`, with a real backward (candle's
/// `softmax_last_dim` has none). Any shape; output has the shape and dtype of `x` (a half
/// precision `x` is exponentiated and summed in f32).
pub fn softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    if dim >= x.rank() {
        return Err(shape_err("softmax", "x", format!("rank > {dim}"), x.dims()));
    }
    if let Some(y) = half_in_f32(x, |x| softmax(x, dim))? {
        return Ok(y);
    }
    // The max is a constant shift: detaching it does not change the value or the gradient.
    let m = x.max_keepdim(dim)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    let s = e.sum_keepdim(dim)?;
    Ok(e.broadcast_div(&s)?)
}

/// Numerically stable log-softmax over `dim` (any shape; output has the shape and dtype of
/// `x`, computed in f32 for a half-precision `x`).
pub fn log_softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    if dim >= x.rank() {
        return Err(shape_err("log_softmax", "x", format!("rank > {dim}"), x.dims()));
    }
    if let Some(y) = half_in_f32(x, |x| log_softmax(x, dim))? {
        return Ok(y);
    }
    let m = x.max_keepdim(dim)?.detach();
    let xs = x.broadcast_sub(&m)?;
    let lse = xs.exp()?.sum_keepdim(dim)?.log()?;
    Ok(xs.broadcast_sub(&lse)?)
}

/// Source indices of PyTorch's `nearest` interpolation along one axis (legacy `nearest`, the
/// mode mmdet's FPN uses): `min(floor(dst * in / out), in - 1)`, computed in f32 like ATen.
pub fn nearest_indices(input: usize, output: usize) -> Vec<u32> {
    let scale = input as f32 / output as f32;
    (0..output).map(|d| ((d as f32 * scale).floor() as usize).min(input - 1) as u32).collect()
}

fn index_tensor(idx: &[u32], dev: &Device) -> Result<Tensor> {
    Ok(Tensor::from_slice(idx, idx.len(), dev)?)
}

/// Nearest-neighbour resize of an NCHW tensor to (out_h, out_w), equal to
/// `F.interpolate(x, size=(out_h, out_w), mode="nearest")`.
///
/// `x`: (N, C, H, W). Output: (N, C, out_h, out_w). The backward accumulates correctly into an
/// input that also feeds other branches (candle's `upsample_nearest2d` overwrites it).
pub fn upsample_nearest(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let d = check_rank("upsample_nearest", "x", x, 4, "(N, C, H, W)")?;
    let (n, c, h, w) = (d[0], d[1], d[2], d[3]);
    if out_h == 0 || out_w == 0 || h == 0 || w == 0 {
        return Err(config_err("upsample_nearest", "sizes must be positive"));
    }
    let ih = nearest_indices(h, out_h);
    let iw = nearest_indices(w, out_w);
    let repeats = |idx: &[u32], n: usize, out: usize| out % n == 0 && idx.iter().enumerate().all(|(d, &i)| i as usize == d / (out / n));
    if repeats(&ih, h, out_h) && repeats(&iw, w, out_w) {
        // Integer factors (and ATen's f32 index arithmetic agrees): broadcast, cheaper than a gather.
        let (sh, sw) = (out_h / h, out_w / w);
        return Ok(x
            .reshape((n, c, h, 1, w, 1))?
            .broadcast_as((n, c, h, sh, w, sw))?
            .reshape((n, c, out_h, out_w))?);
    }
    let dev = x.device();
    let y = x.contiguous()?.index_select(&index_tensor(&ih, dev)?, 2)?;
    Ok(y.index_select(&index_tensor(&iw, dev)?, 3)?)
}

/// Linear interpolation taps of PyTorch's `bilinear` mode along one axis:
/// (low index, high index, weight of the high index), for `align_corners` true or false
/// (ATen's `area_pixel_compute_source_index` with the source clamped at 0).
pub fn linear_taps(input: usize, output: usize, align_corners: bool) -> (Vec<u32>, Vec<u32>, Vec<f64>) {
    let mut lo = Vec::with_capacity(output);
    let mut hi = Vec::with_capacity(output);
    let mut wt = Vec::with_capacity(output);
    for d in 0..output {
        let src = if align_corners {
            if output > 1 {
                d as f32 * ((input as f32 - 1.0) / (output as f32 - 1.0))
            } else {
                0.0
            }
        } else {
            let scale = input as f32 / output as f32;
            ((d as f32 + 0.5) * scale - 0.5).max(0.0)
        };
        let i0 = (src.floor() as usize).min(input - 1);
        let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
        lo.push(i0 as u32);
        hi.push(i1 as u32);
        wt.push((src - i0 as f32) as f64);
    }
    (lo, hi, wt)
}

fn lerp_axis(x: &Tensor, axis: usize, out: usize, align_corners: bool) -> Result<Tensor> {
    let input = x.dim(axis)?;
    let (lo, hi, wt) = linear_taps(input, out, align_corners);
    let dev = x.device();
    let x = &x.contiguous()?;
    let a = x.index_select(&index_tensor(&lo, dev)?, axis)?;
    let b = x.index_select(&index_tensor(&hi, dev)?, axis)?;
    let mut shape = vec![1usize; x.rank()];
    shape[axis] = out;
    let w1 = Tensor::from_vec(wt, shape, dev)?.to_dtype(x.dtype())?;
    // a + (b - a) * w1 == a * (1 - w1) + b * w1
    Ok((&a + b.sub(&a)?.broadcast_mul(&w1)?)?)
}

/// Bilinear resize of an NCHW tensor, equal to
/// `F.interpolate(x, size=(out_h, out_w), mode="bilinear", align_corners=align_corners)`,
/// with a backward (candle's `upsample_bilinear2d` has none).
///
/// `x`: (N, C, H, W). Output: (N, C, out_h, out_w).
pub fn upsample_bilinear(x: &Tensor, out_h: usize, out_w: usize, align_corners: bool) -> Result<Tensor> {
    let d = check_rank("upsample_bilinear", "x", x, 4, "(N, C, H, W)")?;
    if out_h == 0 || out_w == 0 || d[2] == 0 || d[3] == 0 {
        return Err(config_err("upsample_bilinear", "sizes must be positive"));
    }
    let y = lerp_axis(x, 2, out_h, align_corners)?;
    lerp_axis(&y, 3, out_w, align_corners)
}

/// Max pooling over k x k windows with stride `stride` and `padding` (padding never wins, as
/// PyTorch), floor mode, equal to `F.max_pool2d(x, k, stride, padding)`, forward and
/// backward: the gradient of each output goes to the first maximum of its window in row-major
/// order (PyTorch's tie rule). candle's `max_pool2d` has a backward only for kernel == stride.
/// On the CPU (f32/f64) this is `bevcon_kernels`' fused arg-max kernel; on other devices its
/// composed-op path.
///
/// `x`: (N, C, H, W). Output: (N, C, Ho, Wo), `Ho = (H + 2p - k) / s + 1`.
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let d = check_rank("max_pool2d", "x", x, 4, "(N, C, H, W)")?;
    let (h, w) = (d[2], d[3]);
    if kernel == 0 || stride == 0 || 2 * padding > kernel {
        return Err(config_err("max_pool2d", format!("kernel {kernel}, stride {stride}, padding {padding}")));
    }
    if h + 2 * padding < kernel || w + 2 * padding < kernel {
        return Err(shape_err("max_pool2d", "x", format!("H, W >= {}", kernel - 2 * padding), d));
    }
    Ok(bevcon_kernels::max_pool2d(x, kernel, stride, padding)?)
}

/// ReLU with PyTorch's gradient (1 where x > 0, else 0; candle's own `relu` passes the gradient
/// at exactly 0). Any shape. On the CPU (f32/f64) a fused single-pass kernel
/// (`bevcon_kernels::relu`), elsewhere composed.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    Ok(bevcon_kernels::relu(x)?)
}

/// 2-D convolution (cross-correlation, zero padding) with a backward that works for every
/// input size and stride (candle's own stride-2 backward is wrong when H and W differ in parity).
/// On the CPU (f32/f64) it runs `bevcon_kernels::conv2d`: im2col + GEMM forward, GEMM weight
/// gradient, GEMM + col2im input gradient; on other devices its composed-op path (explicit
/// padding, cropped to what the kernel reaches, then candle's `conv2d`).
///
/// `x`: (N, Cin, H, W); `weight`: (Cout, Cin / groups, kh, kw); `bias`: (Cout).
/// Output: (N, Cout, Ho, Wo) with `Ho = (H + 2p - d (kh - 1) - 1) / s + 1`, as `F.conv2d`.
pub fn conv2d(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize, dilation: usize, groups: usize) -> Result<Tensor> {
    let d = check_rank("conv2d", "x", x, 4, "(N, Cin, H, W)")?;
    let wd = check_rank("conv2d", "weight", weight, 4, "(Cout, Cin/groups, kh, kw)")?;
    let (h, w) = (d[2], d[3]);
    let (cout, cin_g, kh, kw) = (wd[0], wd[1], wd[2], wd[3]);
    if groups == 0 || d[1] != cin_g * groups || cout % groups != 0 {
        return Err(shape_err("conv2d", "x", format!("(N, {}, H, W) for groups {groups}", cin_g * groups), d));
    }
    if stride == 0 || dilation == 0 || kh == 0 || kw == 0 {
        return Err(config_err("conv2d", format!("kernel {kh}x{kw}, stride {stride}, dilation {dilation}")));
    }
    let ext_h = dilation * (kh - 1) + 1;
    let ext_w = dilation * (kw - 1) + 1;
    if h + 2 * padding < ext_h || w + 2 * padding < ext_w {
        return Err(shape_err("conv2d", "x", format!("H + 2p >= {ext_h}, W + 2p >= {ext_w}"), d));
    }
    if let Some(b) = bias {
        if b.dims() != [cout] {
            return Err(shape_err("conv2d", "bias", format!("({cout})"), b.dims()));
        }
    }
    Ok(bevcon_kernels::conv2d(x, weight, bias, stride, padding, dilation, groups)?)
}
