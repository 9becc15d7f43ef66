//! Gradient-safe replacements for candle ops whose backward is missing or wrong
//! (see `shared/spec/candle.md`): layer norm, softmax, nearest / bilinear upsampling,
//! k x k max pooling with any stride and padding, and convolutions whose stride-2 backward works
//! for every input size.
//!
//! Everything here is composed from candle ops with a correct backward (arithmetic, reductions,
//! `narrow`, `reshape`, `index_select`, `where_cond`, `conv2d` at exact sizes), so it runs on any
//! device and in any float dtype.

use candle_core::{DType, Device, Tensor, D};

use crate::error::{check_rank, config_err, shape_err, Result};

/// Layer normalisation over the last dimension, composed so that gradients reach the input, the
/// weight and the bias (candle's fused `layer_norm` has no backward).
///
/// `x`: (..., C); `weight`, `bias`: (C). Output: same shape as `x`.
/// `y = (x - mean) / sqrt(var + eps) * weight + bias` with the biased variance, as PyTorch.
pub fn layer_norm(x: &Tensor, weight: Option<&Tensor>, bias: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    let c = x.dim(D::Minus1)?;
    for (name, t) in [("weight", weight), ("bias", bias)] {
        if let Some(t) = t {
            if t.dims() != [c] {
                return Err(shape_err("layer_norm", name, format!("({c})"), t.dims()));
            }
        }
    }
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let mut y = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    if let Some(w) = weight {
        y = y.broadcast_mul(w)?;
    }
    if let Some(b) = bias {
        y = y.broadcast_add(b)?;
    }
    Ok(y)
}

/// Numerically stable softmax over dimension `dim`, with a real backward (candle's
/// `softmax_last_dim` has none). Any shape; output has the shape of `x`.
pub fn softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    if dim >= x.rank() {
        return Err(shape_err("softmax", "x", format!("rank > {dim}"), x.dims()));
    }
    // The max is a constant shift: detaching it does not change the value or the gradient.
    let m = x.max_keepdim(dim)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    let s = e.sum_keepdim(dim)?;
    Ok(e.broadcast_div(&s)?)
}

/// Numerically stable log-softmax over `dim` (any shape; output has the shape of `x`).
pub fn log_softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    if dim >= x.rank() {
        return Err(shape_err("log_softmax", "x", format!("rank > {dim}"), x.dims()));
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

/// Pads the last two dims of an NCHW tensor with a constant (left/right, top/bottom).
fn pad_hw_const(x: &Tensor, top: usize, bottom: usize, left: usize, right: usize, value: f64) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let dev = x.device();
    let dt = x.dtype();
    let mut y = x.clone();
    if left + right > 0 {
        let mut parts = Vec::new();
        if left > 0 {
            parts.push(Tensor::full(value, (n, c, h, left), dev)?.to_dtype(dt)?);
        }
        parts.push(y.clone());
        if right > 0 {
            parts.push(Tensor::full(value, (n, c, h, right), dev)?.to_dtype(dt)?);
        }
        y = Tensor::cat(&parts, 3)?;
    }
    let w2 = w + left + right;
    if top + bottom > 0 {
        let mut parts = Vec::new();
        if top > 0 {
            parts.push(Tensor::full(value, (n, c, top, w2), dev)?.to_dtype(dt)?);
        }
        parts.push(y.clone());
        if bottom > 0 {
            parts.push(Tensor::full(value, (n, c, bottom, w2), dev)?.to_dtype(dt)?);
        }
        y = Tensor::cat(&parts, 2)?;
    }
    Ok(y)
}

/// Max pooling over k x k windows with stride `stride` and `padding` (padded with -inf, as
/// PyTorch), floor mode, equal to `F.max_pool2d(x, k, stride, padding)`, forward and
/// backward: the gradient of each output goes to the first maximum of its window in row-major
/// order (PyTorch's tie rule). candle's `max_pool2d` has a backward only for kernel == stride.
///
/// `x`: (N, C, H, W). Output: (N, C, Ho, Wo), `Ho = (H + 2p - k) / s + 1`.
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let d = check_rank("max_pool2d", "x", x, 4, "(N, C, H, W)")?;
    let (n, c, h, w) = (d[0], d[1], d[2], d[3]);
    if kernel == 0 || stride == 0 || 2 * padding > kernel {
        return Err(config_err("max_pool2d", format!("kernel {kernel}, stride {stride}, padding {padding}")));
    }
    if h + 2 * padding < kernel || w + 2 * padding < kernel {
        return Err(shape_err("max_pool2d", "x", format!("H, W >= {}", kernel - 2 * padding), d));
    }
    let ho = (h + 2 * padding - kernel) / stride + 1;
    let wo = (w + 2 * padding - kernel) / stride + 1;
    let extra = kernel.div_ceil(stride);
    // Padded size s * (Ho + extra) covers every window; rows past the input are -inf.
    let hp = stride * (ho + extra);
    let wp = stride * (wo + extra);
    let xp = pad_hw_const(x, padding, hp.saturating_sub(h + padding), padding, wp.saturating_sub(w + padding), f64::NEG_INFINITY)?;
    let xp = xp.narrow(2, 0, hp)?.narrow(3, 0, wp)?;
    let xr = xp.reshape((n, c, ho + extra, stride, wo + extra, stride))?;
    let mut wins = Vec::with_capacity(kernel * kernel);
    for di in 0..kernel {
        for dj in 0..kernel {
            let v = xr
                .narrow(2, di / stride, ho)?
                .narrow(3, di % stride, 1)?
                .narrow(4, dj / stride, wo)?
                .narrow(5, dj % stride, 1)?
                .reshape((n, c, ho, wo))?;
            wins.push(v);
        }
    }
    // Forward value: the max (no graph); then route through the first window equal to it.
    let mut m = wins[0].detach();
    for v in &wins[1..] {
        m = m.maximum(&v.detach())?;
    }
    let zeros = m.zeros_like()?;
    let mut taken = m.zeros_like()?.to_dtype(DType::U8)?;
    let mut out: Option<Tensor> = None;
    for v in &wins {
        let eq = v.detach().eq(&m)?;
        // hit = eq & !taken
        let hit = eq.gt(&taken)?;
        taken = taken.maximum(&hit)?;
        let term = hit.where_cond(v, &zeros)?;
        out = Some(match out {
            None => term,
            Some(o) => (o + term)?,
        });
    }
    out.ok_or_else(|| config_err("max_pool2d", "empty kernel"))
}

/// 2-D convolution whose backward works for every input size and stride: the input is padded
/// explicitly and cropped to the rows/columns the kernel actually reaches, so candle's
/// transposed-conv backward never needs an output padding (it gets it wrong when H and W have
/// different parity).
///
/// `x`: (N, Cin, H, W); `weight`: (Cout, Cin / groups, kh, kw); `bias`: (Cout).
/// Output: (N, Cout, Ho, Wo) with `Ho = (H + 2p - d (kh - 1) - 1) / s + 1`, as `F.conv2d`.
/// kh must equal kw (candle's conv2d takes one padding/stride/dilation for both axes).
pub fn conv2d(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize, dilation: usize, groups: usize) -> Result<Tensor> {
    let d = check_rank("conv2d", "x", x, 4, "(N, Cin, H, W)")?;
    let wd = check_rank("conv2d", "weight", weight, 4, "(Cout, Cin/groups, kh, kw)")?;
    let (h, w) = (d[2], d[3]);
    let (cout, cin_g, kh, kw) = (wd[0], wd[1], wd[2], wd[3]);
    if groups == 0 || d[1] != cin_g * groups || cout % groups != 0 {
        return Err(shape_err("conv2d", "x", format!("(N, {}, H, W) for groups {groups}", cin_g * groups), d));
    }
    let ext_h = dilation * (kh - 1) + 1;
    let ext_w = dilation * (kw - 1) + 1;
    if h + 2 * padding < ext_h || w + 2 * padding < ext_w {
        return Err(shape_err("conv2d", "x", format!("H + 2p >= {ext_h}, W + 2p >= {ext_w}"), d));
    }
    if kh != kw {
        return Err(config_err("conv2d", format!("non-square kernel {kh}x{kw} is not supported")));
    }
    let ho = (h + 2 * padding - ext_h) / stride + 1;
    let wo = (w + 2 * padding - ext_w) / stride + 1;
    let y = if kh == kw && (stride == 1 || ((h + 2 * padding - ext_h) % stride == 0 && (w + 2 * padding - ext_w) % stride == 0)) {
        // Exact sizes: candle's conv2d and its backward are right.
        x.conv2d(weight, padding, stride, dilation, groups)?
    } else {
        // Pad explicitly, then crop to what the kernel reaches: (Ho - 1) s + ext.
        let hu = (ho - 1) * stride + ext_h;
        let wu = (wo - 1) * stride + ext_w;
        let xp = pad_hw_const(x, padding, padding, padding, padding, 0.0)?;
        let xp = xp.narrow(2, 0, hu)?.narrow(3, 0, wu)?;
        if kh == kw {
            xp.conv2d(weight, 0, stride, dilation, groups)?
        } else {
            return Err(config_err("conv2d", format!("non-square kernel {kh}x{kw} is not supported")));
        }
    };
    match bias {
        None => Ok(y),
        Some(b) => {
            if b.dims() != [cout] {
                return Err(shape_err("conv2d", "bias", format!("({cout})"), b.dims()));
            }
            Ok(y.broadcast_add(&b.reshape((1, cout, 1, 1))?)?)
        }
    }
}
