//! Fused CPU kernels (candle `CustomOp`s) for the hot sampling ops. Each has a composed
//! equivalent that runs on every device (`*_composed`); the tests check they agree, values and
//! gradients. The backward of each op is itself a fused CPU kernel, called from `bwd`.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, WithDType};
use num_traits::Float;
use rayon::prelude::*;

use crate::error::Result;

/// Bilinear corner geometry of one sampling point (zero padding): for each of the 4 corners
/// (x0,y0), (x0+1,y0), (x0,y0+1), (x0+1,y0+1): pixel index (or None when outside), weight, and
/// d weight / d x, d weight / d y. A point with no corner inside (or a NaN coordinate) gets four
/// Nones without further work; the bounds are integer compares on the floored coordinates.
#[inline(always)]
fn corners<T: Float + WithDType>(x: T, y: T, h: usize, w: usize) -> [(Option<usize>, T, T, T); 4] {
    let z = T::zero();
    // some corner is inside iff -1 <= x < w and -1 <= y < h (false for NaN)
    if !(x >= -T::one() && y >= -T::one() && x < T::from_f64(w as f64) && y < T::from_f64(h as f64)) {
        return [(None, z, z, z); 4];
    }
    let one = T::one();
    // floor by truncation (exact: |x|, |y| are below the map size here; no libm call)
    let floor_i = |v: T| {
        let t = v.to_f64() as i64;
        if T::from_f64(t as f64) > v {
            t - 1
        } else {
            t
        }
    };
    let (ix, iy) = (floor_i(x), floor_i(y));
    let x0 = T::from_f64(ix as f64);
    let y0 = T::from_f64(iy as f64);
    let fx = x - x0;
    let fy = y - y0;
    let gx = one - fx;
    let gy = one - fy;
    let (w_i, h_i) = (w as i64, h as i64);
    let (x0in, x1in, y0in, y1in) = (ix >= 0, ix + 1 < w_i, iy >= 0, iy + 1 < h_i);
    let at = |inside: bool, cx: i64, cy: i64| if inside { Some(cy as usize * w + cx as usize) } else { None };
    [
        (at(x0in && y0in, ix, iy), gx * gy, -gy, -gx),
        (at(x1in && y0in, ix + 1, iy), fx * gy, gy, -fx),
        (at(x0in && y1in, ix, iy + 1), gx * fy, -fy, gx),
        (at(x1in && y1in, ix + 1, iy + 1), fx * fy, fy, fx),
    ]
}

/// Dot product with 8 independent accumulators (lets the compiler vectorise the reduction,
/// which a single running sum serialises).
#[inline(always)]
fn dot<T: WithDType + Float>(a: &[T], b: &[T]) -> T {
    let mut acc = [T::zero(); 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s += *x * *y;
    }
    s
}

/// Shapes of one deformable-attention call.
#[derive(Debug, Clone)]
struct MsdaDims {
    bs: usize,
    nk: usize,
    nh: usize,
    hd: usize,
    nq: usize,
    np: usize,
    shapes: Vec<(usize, usize)>,
    starts: Vec<usize>,
}

impl MsdaDims {
    fn nl(&self) -> usize {
        self.shapes.len()
    }

    /// Per level, (width, height) as `T`: the factors from normalised locations to pixels.
    fn scales<T: WithDType>(&self) -> Vec<(T, T)> {
        self.shapes.iter().map(|&(hl, wl)| (T::from_f64(wl as f64), T::from_f64(hl as f64))).collect()
    }
}

/// Calls `$f::<$t, HD>($args)` with the head width `$hd` as a compile-time constant for the
/// common widths (8, 16, 32, 64) and `HD = 0` (the width read at run time) for any other.
macro_rules! by_head_width {
    ($hd:expr, $f:ident, $t:ty, ($($a:expr),*)) => {
        match $hd {
            8 => $f::<$t, 8>($($a),*),
            16 => $f::<$t, 16>($($a),*),
            32 => $f::<$t, 32>($($a),*),
            64 => $f::<$t, 64>($($a),*),
            _ => $f::<$t, 0>($($a),*),
        }
    };
}

/// Index of row `k` of (batch `b`, head `h`) in a (bs, n, nh, width) layout, in elements.
fn head_row(b: usize, k: usize, h: usize, n: usize, nh: usize, width: usize) -> usize {
    ((b * n + k) * nh + h) * width
}

/// Writes a (batch, head)'s contiguous (n, width) block back into a (bs, n, nh, width) tensor
/// (the inverse of [`head_block`]).
fn put_head_block<T: Copy>(dst: &mut [T], block: &[T], b: usize, h: usize, n: usize, nh: usize, width: usize) {
    for (k, row) in block.chunks_exact(width).enumerate().take(n) {
        let at = head_row(b, k, h, n, nh, width);
        dst[at..at + width].copy_from_slice(row);
    }
}

/// Forward: out[b, q, h, :] = sum_{l, p} a * bilinear(value[b, start_l + ., h, :], loc).
/// Dispatches on the head width so the common ones (8, 16, 32, 64) run with a constant inner
/// length (unrolled, vectorised); every width computes the same sums in the same order.
fn msda_fwd<T: WithDType + Float>(d: &MsdaDims, value: &[T], loc: &[T], attn: &[T]) -> Vec<T> {
    by_head_width!(d.hd, msda_fwd_hd, T, (d, value, loc, attn))
}

/// The rows of one (batch, head) of `value` (bs, nk, nh, hd), gathered into a contiguous
/// (nk, hd) block: the sampling then reads a few kilobytes instead of striding over all heads.
fn head_block<T: WithDType>(d: &MsdaDims, value: &[T], b: usize, h: usize, hd: usize) -> Vec<T> {
    let mut v = Vec::with_capacity(d.nk * hd);
    for k in 0..d.nk {
        let row = head_row(b, k, h, d.nk, d.nh, hd);
        v.extend_from_slice(&value[row..row + hd]);
    }
    v
}

/// [`msda_fwd`] with the head width `HD` known at compile time (`HD = 0`: `d.hd` at run time).
/// One task per (batch, head) on that head's gathered value block; each output row sums its
/// taps in (level, point, corner) order.
fn msda_fwd_hd<T: WithDType + Float, const HD: usize>(d: &MsdaDims, value: &[T], loc: &[T], attn: &[T]) -> Vec<T> {
    let hd = if HD == 0 { d.hd } else { HD };
    let (nh, nl, np, nq) = (d.nh, d.nl(), d.np, d.nq);
    let half = T::from_f64(0.5);
    let scales = d.scales::<T>();
    // per (b, h): out rows (nq x hd)
    let parts: Vec<Vec<T>> = (0..d.bs * nh)
        .into_par_iter()
        .map(|bh| {
            let (b, h) = (bh / nh, bh % nh);
            let v = head_block(d, value, b, h, hd);
            let mut o = vec![T::zero(); nq * hd];
            for (q, oh) in o.chunks_exact_mut(hd).enumerate() {
                for l in 0..nl {
                    let (hl, wl) = d.shapes[l];
                    let (wf, hf) = scales[l];
                    for p in 0..np {
                        let i = (((b * nq + q) * nh + h) * nl + l) * np + p;
                        let a = attn[i];
                        let x = loc[2 * i] * wf - half;
                        let y = loc[2 * i + 1] * hf - half;
                        for (pix, wt, _, _) in corners(x, y, hl, wl) {
                            if let Some(pix) = pix {
                                let row = (d.starts[l] + pix) * hd;
                                let c = a * wt;
                                for (oo, vv) in oh.iter_mut().zip(&v[row..row + hd]) {
                                    *oo += c * *vv;
                                }
                            }
                        }
                    }
                }
            }
            o
        })
        .collect();
    let mut out = vec![T::zero(); d.bs * nq * nh * hd];
    for (bh, o) in parts.iter().enumerate() {
        put_head_block(&mut out, o, bh / nh, bh % nh, nq, nh, hd);
    }
    out
}

/// Backward: gradients w.r.t. value, locations and weights, one task per (batch, head) (their
/// value rows are disjoint, so no atomics). Head-width dispatch as [`msda_fwd`].
fn msda_bwd<T: WithDType + Float>(d: &MsdaDims, value: &[T], loc: &[T], attn: &[T], gout: &[T]) -> (Vec<T>, Vec<T>, Vec<T>) {
    by_head_width!(d.hd, msda_bwd_hd, T, (d, value, loc, attn, gout))
}

/// [`msda_bwd`] with the head width `HD` known at compile time (`HD = 0`: `d.hd` at run time).
fn msda_bwd_hd<T: WithDType + Float, const HD: usize>(d: &MsdaDims, value: &[T], loc: &[T], attn: &[T], gout: &[T]) -> (Vec<T>, Vec<T>, Vec<T>) {
    let hd = if HD == 0 { d.hd } else { HD };
    let (nh, nl, np, nq, nk) = (d.nh, d.nl(), d.np, d.nq, d.nk);
    let half = T::from_f64(0.5);
    let scales = d.scales::<T>();
    // per (b, h): (grad value (nk x hd), grad loc (nq x nl x np x 2), grad attn (nq x nl x np))
    let parts: Vec<(Vec<T>, Vec<T>, Vec<T>)> = (0..d.bs * nh)
        .into_par_iter()
        .map(|bh| {
            let (b, h) = (bh / nh, bh % nh);
            let v = head_block(d, value, b, h, hd);
            let mut gv = vec![T::zero(); nk * hd];
            let mut gl = vec![T::zero(); nq * nl * np * 2];
            let mut ga = vec![T::zero(); nq * nl * np];
            for q in 0..nq {
                let go = &gout[((b * nq + q) * nh + h) * hd..][..hd];
                for l in 0..nl {
                    let (hl, wl) = d.shapes[l];
                    let (wf, hf) = scales[l];
                    for p in 0..np {
                        let i = (((b * nq + q) * nh + h) * nl + l) * np + p;
                        let j = (q * nl + l) * np + p;
                        let a = attn[i];
                        let x = loc[2 * i] * wf - half;
                        let y = loc[2 * i + 1] * hf - half;
                        let (mut s_dot, mut dx, mut dy) = (T::zero(), T::zero(), T::zero());
                        for (pix, wt, dwx, dwy) in corners(x, y, hl, wl) {
                            if let Some(pix) = pix {
                                let key = d.starts[l] + pix;
                                let dot = dot(&v[key * hd..(key + 1) * hd], go);
                                s_dot += wt * dot;
                                dx += dwx * dot;
                                dy += dwy * dot;
                                let c = a * wt;
                                for (gvv, gg) in gv[key * hd..(key + 1) * hd].iter_mut().zip(go) {
                                    *gvv += c * *gg;
                                }
                            }
                        }
                        ga[j] = s_dot;
                        gl[2 * j] = a * dx * wf;
                        gl[2 * j + 1] = a * dy * hf;
                    }
                }
            }
            (gv, gl, ga)
        })
        .collect();
    let mut gvalue = vec![T::zero(); d.bs * nk * nh * hd];
    let mut gloc = vec![T::zero(); d.bs * nq * nh * nl * np * 2];
    let mut gattn = vec![T::zero(); d.bs * nq * nh * nl * np];
    let lp = nl * np;
    for (bh, (gv, gl, ga)) in parts.iter().enumerate() {
        let (b, h) = (bh / nh, bh % nh);
        put_head_block(&mut gvalue, gv, b, h, nk, nh, hd);
        put_head_block(&mut gattn, ga, b, h, nq, nh, lp);
        put_head_block(&mut gloc, gl, b, h, nq, nh, 2 * lp);
    }
    (gvalue, gloc, gattn)
}

/// Runs `f` on the contiguous CPU data of `t` (copying only when `t` is strided).
pub(crate) fn with_data<T: WithDType, R>(t: &Tensor, f: impl FnOnce(&[T]) -> candle_core::Result<R>) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    match &*st {
        candle_core::Storage::Cpu(cpu) => f(slice::<T>(cpu, l, "tensor")?),
        _ => candle_core::bail!("cpu kernel called on a non-cpu tensor"),
    }
}

pub(crate) fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [T]> {
    let v = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("cpu kernel: {what} must be contiguous"),
    }
}

struct MsdaOp(MsdaDims);

impl CustomOp3 for MsdaOp {
    fn name(&self) -> &'static str {
        "bevcon-msda"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = &self.0;
        let shape = Shape::from((d.bs, d.nq, d.nh * d.hd));
        match s1.dtype() {
            DType::F32 => Ok((CpuStorage::F32(msda_fwd::<f32>(d, slice(s1, l1, "value")?, slice(s2, l2, "loc")?, slice(s3, l3, "attn")?)), shape)),
            DType::F64 => Ok((CpuStorage::F64(msda_fwd::<f64>(d, slice(s1, l1, "value")?, slice(s2, l2, "loc")?, slice(s3, l3, "attn")?)), shape)),
            dt => candle_core::bail!("msda cpu kernel: unsupported dtype {dt:?}"),
        }
    }

    fn bwd(&self, value: &Tensor, loc: &Tensor, attn: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = &self.0;
        fn run<T: WithDType + Float>(d: &MsdaDims, v: &Tensor, l: &Tensor, a: &Tensor, g: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
            let (a1, a2, a3) = with_data::<T, _>(v, |vv| with_data::<T, _>(l, |lv| with_data::<T, _>(a, |av| with_data::<T, _>(g, |gv| Ok(msda_bwd(d, vv, lv, av, gv))))))?;
            let dev = v.device();
            Ok((Some(Tensor::from_vec(a1, v.shape(), dev)?), Some(Tensor::from_vec(a2, l.shape(), dev)?), Some(Tensor::from_vec(a3, a.shape(), dev)?)))
        }
        match value.dtype() {
            DType::F32 => run::<f32>(d, value, loc, attn, grad),
            DType::F64 => run::<f64>(d, value, loc, attn, grad),
            dt => candle_core::bail!("msda cpu kernel: unsupported dtype {dt:?}"),
        }
    }
}

/// Fused CPU deformable attention (same contract as [`crate::deform_attn::ms_deform_attn`];
/// shapes must already be checked). f32 / f64 on the CPU device only.
pub(crate) fn msda_cpu(value: &Tensor, spatial_shapes: &[(usize, usize)], loc: &Tensor, attn: &Tensor) -> Result<Tensor> {
    let (bs, nk, nh, hd) = value.dims4()?;
    let ld = loc.dims();
    let mut starts = Vec::with_capacity(spatial_shapes.len());
    let mut s = 0;
    for &(h, w) in spatial_shapes {
        starts.push(s);
        s += h * w;
    }
    let d = MsdaDims { bs, nk, nh, hd, nq: ld[1], np: ld[4], shapes: spatial_shapes.to_vec(), starts };
    let dt = value.dtype();
    Ok(value.contiguous()?.apply_op3(&loc.to_dtype(dt)?.contiguous()?, &attn.to_dtype(dt)?.contiguous()?, MsdaOp(d))?)
}

/// Host geometry of one RoI for the fused RoI Align kernel: sample (bin i, j; sample iy, ix) sits
/// at `yy = sy + bin_h (i + (iy + 0.5) / gh)`, `xx = sx + bin_w (j + (ix + 0.5) / gw)` in the box
/// frame; axis-aligned boxes use (xx, yy) directly, rotated ones
/// `x = xx cos - yy sin + cx`, `y = yy cos + xx sin + cy`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RoiGeom {
    pub batch: usize,
    pub sx: f64,
    pub sy: f64,
    pub bin_w: f64,
    pub bin_h: f64,
    pub gh: usize,
    pub gw: usize,
    pub rot: Option<(f64, f64, f64, f64)>,
}

/// One bilinear tap list of a RoI: (bin, 4 pixel indices, 4 weights / count).
type Taps = Vec<(usize, [usize; 4], [f64; 4])>;

fn roi_taps(g: &RoiGeom, ph: usize, pw: usize, h: usize, w: usize) -> Taps {
    let mut taps = Vec::with_capacity(ph * pw * g.gh * g.gw);
    let count = (g.gh * g.gw).max(1) as f64;
    let (hf, wf) = (h as f64, w as f64);
    for i in 0..ph {
        for j in 0..pw {
            for iy in 0..g.gh {
                let yy = g.sy + g.bin_h * (i as f64 + (iy as f64 + 0.5) / g.gh as f64);
                for ix in 0..g.gw {
                    let xx = g.sx + g.bin_w * (j as f64 + (ix as f64 + 0.5) / g.gw as f64);
                    let (mut x, mut y) = match g.rot {
                        None => (xx, yy),
                        Some((cx, cy, c, s)) => (xx * c - yy * s + cx, yy * c + xx * s + cy),
                    };
                    if y < -1.0 || y > hf || x < -1.0 || x > wf {
                        continue;
                    }
                    y = y.max(0.0);
                    x = x.max(0.0);
                    let (mut yl, mut xl) = (y.floor() as usize, x.floor() as usize);
                    let (yh, xh);
                    if yl >= h - 1 {
                        yl = h - 1;
                        yh = h - 1;
                        y = yl as f64;
                    } else {
                        yh = yl + 1;
                    }
                    if xl >= w - 1 {
                        xl = w - 1;
                        xh = w - 1;
                        x = xl as f64;
                    } else {
                        xh = xl + 1;
                    }
                    let (ly, lx) = (y - yl as f64, x - xl as f64);
                    let (hy, hx) = (1.0 - ly, 1.0 - lx);
                    taps.push((i * pw + j, [yl * w + xl, yl * w + xh, yh * w + xl, yh * w + xh], [hy * hx / count, hy * lx / count, ly * hx / count, ly * lx / count]));
                }
            }
        }
    }
    taps
}

struct RoiOp {
    taps: Vec<Taps>,
    batch: Vec<usize>,
    dims: (usize, usize, usize, usize),
    out: (usize, usize),
}

impl RoiOp {
    /// Output laid out (C, R, ph * pw).
    fn fwd<T: WithDType + Float>(&self, x: &[T]) -> Vec<T> {
        let (_, c, h, w) = self.dims;
        let bins = self.out.0 * self.out.1;
        let r = self.taps.len();
        let mut out = vec![T::zero(); c * r * bins];
        out.par_chunks_mut(r * bins).enumerate().for_each(|(ch, o)| {
            for (ri, taps) in self.taps.iter().enumerate() {
                let plane = &x[(self.batch[ri] * c + ch) * h * w..][..h * w];
                let ob = &mut o[ri * bins..(ri + 1) * bins];
                for (bin, idx, wt) in taps {
                    let mut acc = T::zero();
                    for k in 0..4 {
                        acc += T::from_f64(wt[k]) * plane[idx[k]];
                    }
                    ob[*bin] += acc;
                }
            }
        });
        out
    }

    /// Input gradient laid out (C, N, H, W) from the output gradient (R, C, ph, pw).
    fn bwd<T: WithDType + Float>(&self, g: &[T]) -> Vec<T> {
        let (n, c, h, w) = self.dims;
        let bins = self.out.0 * self.out.1;
        let mut gx = vec![T::zero(); c * n * h * w];
        gx.par_chunks_mut(n * h * w).enumerate().for_each(|(ch, gc)| {
            for (ri, taps) in self.taps.iter().enumerate() {
                let plane = &mut gc[self.batch[ri] * h * w..][..h * w];
                let gb = &g[(ri * c + ch) * bins..][..bins];
                for (bin, idx, wt) in taps {
                    let gv = gb[*bin];
                    for k in 0..4 {
                        plane[idx[k]] += T::from_f64(wt[k]) * gv;
                    }
                }
            }
        });
        gx
    }
}

impl candle_core::CustomOp1 for RoiOp {
    fn name(&self) -> &'static str {
        "bevcon-roi-align"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (_, c, _, _) = self.dims;
        let shape = Shape::from((c, self.taps.len(), self.out.0, self.out.1));
        match s.dtype() {
            DType::F32 => Ok((CpuStorage::F32(self.fwd::<f32>(slice(s, l, "input")?)), shape)),
            DType::F64 => Ok((CpuStorage::F64(self.fwd::<f64>(slice(s, l, "input")?)), shape)),
            dt => candle_core::bail!("roi align cpu kernel: unsupported dtype {dt:?}"),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (n, c, h, w) = self.dims;
        // grad is (C, R, ph, pw) like the op output; the kernel reads (R, C, ph, pw).
        let g = grad.transpose(0, 1)?.flatten_all()?;
        let gx = match arg.dtype() {
            DType::F32 => Tensor::from_vec(self.bwd::<f32>(&g.to_vec1::<f32>()?), (c, n, h, w), arg.device())?,
            DType::F64 => Tensor::from_vec(self.bwd::<f64>(&g.to_vec1::<f64>()?), (c, n, h, w), arg.device())?,
            dt => candle_core::bail!("roi align cpu kernel: unsupported dtype {dt:?}"),
        };
        Ok(Some(gx.transpose(0, 1)?.contiguous()?))
    }
}

/// Fused CPU RoI Align (axis-aligned or rotated, by `geoms`): `input` (N, C, H, W) ->
/// (R, C, ph, pw), gradient to `input` only (as torchvision / mmcv).
pub(crate) fn roi_align_cpu(input: &Tensor, geoms: &[RoiGeom], out: (usize, usize)) -> Result<Tensor> {
    let dims = input.dims4()?;
    let taps: Vec<Taps> = geoms.par_iter().map(|g| roi_taps(g, out.0, out.1, dims.2, dims.3)).collect();
    let batch = geoms.iter().map(|g| g.batch).collect();
    let op = RoiOp { taps, batch, dims, out };
    Ok(input.contiguous()?.apply_op1(op)?.transpose(0, 1)?)
}

/// Bilinear taps of one `grid_sample` point, branch-free: 4 pixel indices (0 for corners outside
/// the map, whose weights are 0), weights, and their derivatives w.r.t. the pixel x and y.
#[derive(Clone, Copy)]
struct GsTap<T> {
    idx: [usize; 4],
    w: [T; 4],
    dwx: [T; 4],
    dwy: [T; 4],
}

struct GridSampleOp {
    dims: (usize, usize, usize, usize),
    points: usize,
    align_corners: bool,
}

impl GridSampleOp {
    fn scale(&self) -> (f64, f64) {
        let (_, _, h, w) = self.dims;
        if self.align_corners {
            ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0)
        } else {
            (w as f64 / 2.0, h as f64 / 2.0)
        }
    }

    fn taps<T: WithDType + Float>(&self, grid: &[T]) -> Vec<GsTap<T>> {
        let (_, _, h, w) = self.dims;
        let (sx, sy) = self.scale();
        let (ox, oy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
        let (sx, sy, ox, oy) = (T::from_f64(sx), T::from_f64(sy), T::from_f64(ox), T::from_f64(oy));
        grid.par_chunks(2)
            .map(|g| {
                let c = corners(g[0] * sx + ox, g[1] * sy + oy, h, w);
                let mut t = GsTap { idx: [0; 4], w: [T::zero(); 4], dwx: [T::zero(); 4], dwy: [T::zero(); 4] };
                for (k, (pix, wt, dx, dy)) in c.into_iter().enumerate() {
                    if let Some(pix) = pix {
                        t.idx[k] = pix;
                        t.w[k] = wt;
                        t.dwx[k] = dx;
                        t.dwy[k] = dy;
                    }
                }
                t
            })
            .collect()
    }

    /// Output (N, C, P) from input (N, C, H, W) and grid (N, P, 2).
    fn fwd<T: WithDType + Float>(&self, x: &[T], grid: &[T]) -> Vec<T> {
        let (n, c, h, w) = self.dims;
        let p = self.points;
        let taps = self.taps(grid);
        let mut out = vec![T::zero(); n * c * p];
        out.par_chunks_mut(p).enumerate().for_each(|(nc, o)| {
            let b = nc / c;
            let plane = &x[nc * h * w..(nc + 1) * h * w];
            for (oo, t) in o.iter_mut().zip(&taps[b * p..(b + 1) * p]) {
                *oo = t.w[0] * plane[t.idx[0]] + t.w[1] * plane[t.idx[1]] + t.w[2] * plane[t.idx[2]] + t.w[3] * plane[t.idx[3]];
            }
        });
        out
    }

    /// (grad input (N, C, H, W), grad grid (N, P, 2)) from grad out (N, C, P).
    fn bwd<T: WithDType + Float>(&self, x: &[T], grid: &[T], g: &[T]) -> (Vec<T>, Vec<T>) {
        let (n, c, h, w) = self.dims;
        let p = self.points;
        let hw = h * w;
        let taps = self.taps(grid);
        let (sx, sy) = self.scale();
        let (sx, sy) = (T::from_f64(sx), T::from_f64(sy));
        let mut gx = vec![T::zero(); n * c * hw];
        let mut gg = vec![T::zero(); n * p * 2];
        // One image per task: channel-outer, point-inner (contiguous in the output gradient);
        // the input gradient and the grid gradient of an image belong to that task alone.
        // With fewer images than threads, tasks are (image, channel block) pairs whose grid
        // gradients are summed afterwards.
        let threads = rayon::current_num_threads().max(1);
        let blocks = if n >= threads { 1 } else { threads.div_ceil(n).min(c) };
        let cb = c.div_ceil(blocks);
        let parts: Vec<(usize, Vec<T>)> = gx
            .par_chunks_mut(cb * hw)
            .enumerate()
            .map(|(task, gxc)| {
                // A chunk holds planes first .. first + planes of the (N * C) planes; it may
                // straddle images, so its grid-gradient accumulator covers images b0 ..= b1.
                let first = task * cb;
                let planes = gxc.len() / hw;
                let (b0, b1) = (first / c, (first + planes - 1) / c);
                let mut acc = vec![T::zero(); (b1 - b0 + 1) * p * 2];
                for k in 0..planes {
                    let nc = first + k;
                    let b = nc / c;
                    let plane = &x[nc * hw..(nc + 1) * hw];
                    let gp = &mut gxc[k * hw..(k + 1) * hw];
                    let go = &g[nc * p..(nc + 1) * p];
                    let ta = &taps[b * p..(b + 1) * p];
                    let ac = &mut acc[(b - b0) * p * 2..(b - b0 + 1) * p * 2];
                    for pi in 0..p {
                        let t = &ta[pi];
                        let gv = go[pi];
                        let v = [plane[t.idx[0]], plane[t.idx[1]], plane[t.idx[2]], plane[t.idx[3]]];
                        ac[2 * pi] += gv * (t.dwx[0] * v[0] + t.dwx[1] * v[1] + t.dwx[2] * v[2] + t.dwx[3] * v[3]);
                        ac[2 * pi + 1] += gv * (t.dwy[0] * v[0] + t.dwy[1] * v[1] + t.dwy[2] * v[2] + t.dwy[3] * v[3]);
                        for kk in 0..4 {
                            gp[t.idx[kk]] += t.w[kk] * gv;
                        }
                    }
                }
                (b0, acc)
            })
            .collect();
        for (b0, part) in parts {
            for (o, a) in gg[b0 * p * 2..].iter_mut().zip(part) {
                *o += a;
            }
        }
        for pair in gg.chunks_mut(2) {
            pair[0] *= sx;
            pair[1] *= sy;
        }
        (gx, gg)
    }
}

impl candle_core::CustomOp2 for GridSampleOp {
    fn name(&self) -> &'static str {
        "bevcon-grid-sample"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, c, _, _) = self.dims;
        let shape = Shape::from((n, c, self.points));
        match s1.dtype() {
            DType::F32 => Ok((CpuStorage::F32(self.fwd::<f32>(slice(s1, l1, "input")?, slice(s2, l2, "grid")?)), shape)),
            DType::F64 => Ok((CpuStorage::F64(self.fwd::<f64>(slice(s1, l1, "input")?, slice(s2, l2, "grid")?)), shape)),
            dt => candle_core::bail!("grid_sample cpu kernel: unsupported dtype {dt:?}"),
        }
    }

    fn bwd(&self, x: &Tensor, grid: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        fn run<T: WithDType + Float>(op: &GridSampleOp, x: &Tensor, grid: &Tensor, g: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
            let (a, b) = op.bwd::<T>(&x.flatten_all()?.to_vec1()?, &grid.flatten_all()?.to_vec1()?, &g.flatten_all()?.to_vec1()?);
            Ok((Some(Tensor::from_vec(a, x.shape(), x.device())?), Some(Tensor::from_vec(b, grid.shape(), grid.device())?)))
        }
        match x.dtype() {
            DType::F32 => run::<f32>(self, x, grid, g),
            DType::F64 => run::<f64>(self, x, grid, g),
            dt => candle_core::bail!("grid_sample cpu kernel: unsupported dtype {dt:?}"),
        }
    }
}

/// Fused CPU `grid_sample` (bilinear, zero padding): `input` (N, C, H, W), `grid` (N, Ho, Wo, 2)
/// -> (N, C, Ho, Wo); shapes already checked by the caller.
pub(crate) fn grid_sample_cpu(input: &Tensor, grid: &Tensor, align_corners: bool) -> Result<Tensor> {
    let dims = input.dims4()?;
    let (n, ho, wo, _) = grid.dims4()?;
    let op = GridSampleOp { dims, points: ho * wo, align_corners };
    let g = grid.to_dtype(input.dtype())?.reshape((n, ho * wo, 2))?.contiguous()?;
    Ok(input.contiguous()?.apply_op2(&g, op)?.reshape((n, dims.1, ho, wo))?)
}

// ------------------------------------------------------------------------------------------
// Sparse4D deformable feature aggregation (`crate::deform_agg`)

/// Shapes of one deformable-aggregation call. The table is `[T, C]`, level-major: pixel `pix` of
/// level `l`, camera `n`, batch `b` is row `offsets[l] + (b * n_cams + n) * h_l * w_l + pix`.
#[derive(Debug, Clone)]
pub(crate) struct AggDims {
    pub b: usize,
    pub n: usize,
    pub c: usize,
    pub k: usize,
    pub g: usize,
    pub shapes: Vec<(usize, usize)>,
    pub offsets: Vec<usize>,
}

impl AggDims {
    fn nl(&self) -> usize {
        self.shapes.len()
    }
}

/// Forward: `out[b, k, :] = sum_{n, l, corner} w_corner * weights[b, k, n, l, g] * row`, one task
/// per output row; every row sums its taps in (camera, level, corner) order.
fn deform_agg_fwd<T: WithDType + Float>(d: &AggDims, table: &[T], pts: &[T], wts: &[T]) -> Vec<T> {
    let (c, g, n, nl) = (d.c, d.g, d.n, d.nl());
    let cg = c / g;
    let half = T::from_f64(0.5);
    let scales: Vec<(T, T)> = d.shapes.iter().map(|&(h, w)| (T::from_f64(w as f64), T::from_f64(h as f64))).collect();
    let mut out = vec![T::zero(); d.b * d.k * c];
    out.par_chunks_mut(c).with_min_len(16).enumerate().for_each(|(bk, o)| {
        let b = bk / d.k;
        for ni in 0..n {
            let pi = bk * n + ni;
            let (px, py) = (pts[2 * pi], pts[2 * pi + 1]);
            for li in 0..nl {
                let (hl, wl) = d.shapes[li];
                let (wf, hf) = scales[li];
                let base = d.offsets[li] + (b * n + ni) * hl * wl;
                let a = &wts[(pi * nl + li) * g..][..g];
                for (pix, wt, _, _) in corners(px * wf - half, py * hf - half, hl, wl) {
                    if let Some(pix) = pix {
                        let row = &table[(base + pix) * c..][..c];
                        for ((og, rg), &ag) in o.chunks_exact_mut(cg).zip(row.chunks_exact(cg)).zip(a) {
                            let coef = wt * ag;
                            for (oo, vv) in og.iter_mut().zip(rg) {
                                *oo += coef * *vv;
                            }
                        }
                    }
                }
            }
        }
    });
    out
}

/// Backward: (grad table, grad points, grad weights) of `sum(out * gout)`. One task per
/// (level, batch, camera): its table rows are disjoint from every other task's, so the table
/// gradient needs no atomics; it walks the keypoints in order, reading `gout` sequentially. The
/// points gradient of each level is kept apart and summed over the levels in order afterwards.
/// No `[B, K, N, L, C]` intermediate.
fn deform_agg_bwd<T: WithDType + Float>(d: &AggDims, table: &[T], pts: &[T], wts: &[T], gout: &[T]) -> (Vec<T>, Vec<T>, Vec<T>) {
    let (c, g, n, nl, k, bn) = (d.c, d.g, d.n, d.nl(), d.k, d.b * d.n);
    let cg = c / g;
    let half = T::from_f64(0.5);
    let mut gtab = vec![T::zero(); table.len()];
    // the table gradient cut into the tasks' regions, in memory order (level-major)
    let mut regions: Vec<(usize, usize, &mut [T])> = Vec::with_capacity(nl * bn);
    let mut rest: &mut [T] = &mut gtab;
    for (li, &(hl, wl)) in d.shapes.iter().enumerate() {
        for bni in 0..bn {
            let (head, tail) = rest.split_at_mut(hl * wl * c);
            regions.push((li, bni, head));
            rest = tail;
        }
    }
    // per task: grad weights (K x G) and this level's grad points (K x 2)
    let parts: Vec<(Vec<T>, Vec<T>)> = regions
        .into_par_iter()
        .map(|(li, bni, gr)| {
            let (b, ni) = (bni / n, bni % n);
            let (hl, wl) = d.shapes[li];
            let (wf, hf) = (T::from_f64(wl as f64), T::from_f64(hl as f64));
            let tab = &table[(d.offsets[li] + bni * hl * wl) * c..][..hl * wl * c];
            let mut gw = vec![T::zero(); k * g];
            let mut gp = vec![T::zero(); k * 2];
            for ki in 0..k {
                let pi = (b * k + ki) * n + ni;
                let cs = corners(pts[2 * pi] * wf - half, pts[2 * pi + 1] * hf - half, hl, wl);
                if cs.iter().all(|t| t.0.is_none()) {
                    continue;
                }
                let go = &gout[(b * k + ki) * c..][..c];
                let a = &wts[(pi * nl + li) * g..][..g];
                let gwk = &mut gw[ki * g..][..g];
                let (mut dx, mut dy) = (T::zero(), T::zero());
                for (pix, wt, dwx, dwy) in cs {
                    if let Some(pix) = pix {
                        let row = &tab[pix * c..][..c];
                        let grow = &mut gr[pix * c..][..c];
                        // sum_g a_g <row_g, gout_g>: the derivative of the output along this corner's value
                        let mut s = T::zero();
                        for (gi, ((rg, gg), og)) in row.chunks_exact(cg).zip(grow.chunks_exact_mut(cg)).zip(go.chunks_exact(cg)).enumerate() {
                            let dv = dot(rg, og);
                            gwk[gi] += wt * dv;
                            s += a[gi] * dv;
                            let coef = wt * a[gi];
                            for (gx, o) in gg.iter_mut().zip(og) {
                                *gx += coef * *o;
                            }
                        }
                        dx += dwx * s;
                        dy += dwy * s;
                    }
                }
                gp[2 * ki] = dx * wf;
                gp[2 * ki + 1] = dy * hf;
            }
            (gw, gp)
        })
        .collect();
    let mut gpts = vec![T::zero(); d.b * k * n * 2];
    let mut gwts = vec![T::zero(); d.b * k * n * nl * g];
    // parts are ordered (level, batch, camera); add the levels in order
    for (t, (gw, gp)) in parts.iter().enumerate() {
        let (li, bni) = (t / bn, t % bn);
        let (b, ni) = (bni / n, bni % n);
        for ki in 0..k {
            let pi = (b * k + ki) * n + ni;
            gwts[(pi * nl + li) * g..][..g].copy_from_slice(&gw[ki * g..][..g]);
            gpts[2 * pi] += gp[2 * ki];
            gpts[2 * pi + 1] += gp[2 * ki + 1];
        }
    }
    (gtab, gpts, gwts)
}

struct DeformAggOp(AggDims);

impl CustomOp3 for DeformAggOp {
    fn name(&self) -> &'static str {
        "bevcon-deform-agg"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = &self.0;
        let shape = Shape::from((d.b, d.k, d.c));
        match s1.dtype() {
            DType::F32 => Ok((CpuStorage::F32(deform_agg_fwd::<f32>(d, slice(s1, l1, "table")?, slice(s2, l2, "points")?, slice(s3, l3, "weights")?)), shape)),
            DType::F64 => Ok((CpuStorage::F64(deform_agg_fwd::<f64>(d, slice(s1, l1, "table")?, slice(s2, l2, "points")?, slice(s3, l3, "weights")?)), shape)),
            dt => candle_core::bail!("deformable aggregation cpu kernel: unsupported dtype {dt:?}"),
        }
    }

    fn bwd(&self, table: &Tensor, pts: &Tensor, wts: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        fn run<T: WithDType + Float>(d: &AggDims, t: &Tensor, p: &Tensor, w: &Tensor, g: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
            let (a1, a2, a3) = with_data::<T, _>(t, |tv| with_data::<T, _>(p, |pv| with_data::<T, _>(w, |wv| with_data::<T, _>(g, |gv| Ok(deform_agg_bwd(d, tv, pv, wv, gv))))))?;
            let dev = t.device();
            Ok((Some(Tensor::from_vec(a1, t.shape(), dev)?), Some(Tensor::from_vec(a2, p.shape(), dev)?), Some(Tensor::from_vec(a3, w.shape(), dev)?)))
        }
        match table.dtype() {
            DType::F32 => run::<f32>(&self.0, table, pts, wts, grad),
            DType::F64 => run::<f64>(&self.0, table, pts, wts, grad),
            dt => candle_core::bail!("deformable aggregation cpu kernel: unsupported dtype {dt:?}"),
        }
    }
}

/// Fused CPU deformable aggregation: `table` `[T, C]` (layout of [`AggDims`]), `points`
/// `[B, K, N, 2]`, `weights` `[B, K, N, L, G]`, all of the table's dtype (f32 / f64) ->
/// `[B, K, C]`. Shapes already checked by the caller.
pub(crate) fn deform_agg_cpu(table: &Tensor, dims: AggDims, points: &Tensor, weights: &Tensor) -> Result<Tensor> {
    Ok(table.contiguous()?.apply_op3(&points.contiguous()?, &weights.contiguous()?, DeformAggOp(dims))?)
}

/// Pixels (or channels) per task block of the layout transposes: 16 f32 values are one cache line.
const TRANSPOSE_BLOCK: usize = 16;

/// `src` `(planes, c, hw)` -> `dst` `(planes, hw, c)`, in blocks of [`TRANSPOSE_BLOCK`] pixels
/// (a block's writes stay in L1, its reads are whole cache lines).
fn channels_last_into<T: WithDType>(src: &[T], dst: &mut [T], c: usize, hw: usize) {
    if c == 0 || hw == 0 {
        return;
    }
    dst.par_chunks_mut(hw * c).zip(src.par_chunks(c * hw)).for_each(|(dp, sp)| {
        dp.par_chunks_mut(TRANSPOSE_BLOCK * c).enumerate().for_each(|(bi, d)| {
            let p0 = bi * TRANSPOSE_BLOCK;
            let np = d.len() / c;
            for ch in 0..c {
                for (j, v) in sp[ch * hw + p0..][..np].iter().enumerate() {
                    d[j * c + ch] = *v;
                }
            }
        });
    });
}

/// `src` `(planes, hw, c)` -> `dst` `(planes, c, hw)` (the inverse of [`channels_last_into`]),
/// in blocks of [`TRANSPOSE_BLOCK`] channels.
fn channels_first_into<T: WithDType>(src: &[T], dst: &mut [T], c: usize, hw: usize) {
    if c == 0 || hw == 0 {
        return;
    }
    dst.par_chunks_mut(c * hw).zip(src.par_chunks(hw * c)).for_each(|(dp, sp)| {
        dp.par_chunks_mut(TRANSPOSE_BLOCK * hw).enumerate().for_each(|(bi, d)| {
            let c0 = bi * TRANSPOSE_BLOCK;
            let nc = d.len() / hw;
            for pix in 0..hw {
                for (j, v) in sp[pix * c + c0..][..nc].iter().enumerate() {
                    d[j * hw + pix] = *v;
                }
            }
        });
    });
}

/// Builds the aggregation table `[T, C]` (layout of [`AggDims`]) from the levels in one op, so
/// the graph holds no per-level copies: up to three arguments, argument `j` holding the levels
/// `args[j]` (each flattened `[B, N, C, H, W]`, consecutive). Backward: the inverse transposes.
struct AggTableOp {
    b: usize,
    n: usize,
    c: usize,
    shapes: Vec<(usize, usize)>,
    args: Vec<std::ops::Range<usize>>,
}

impl AggTableOp {
    fn level_len(&self, l: usize) -> usize {
        let (h, w) = self.shapes[l];
        self.b * self.n * self.c * h * w
    }

    fn fwd<T: WithDType>(&self, srcs: &[&[T]]) -> Vec<T> {
        let total: usize = (0..self.shapes.len()).map(|l| self.level_len(l)).sum();
        let mut table = vec![T::zero(); total];
        let mut rest: &mut [T] = &mut table;
        for (src, range) in srcs.iter().zip(&self.args) {
            let mut at = 0;
            for l in range.clone() {
                let len = self.level_len(l);
                let (dst, tail) = rest.split_at_mut(len);
                let (h, w) = self.shapes[l];
                channels_last_into(&src[at..at + len], dst, self.c, h * w);
                rest = tail;
                at += len;
            }
        }
        table
    }

    fn bwd<T: WithDType>(&self, g: &[T]) -> Vec<Vec<T>> {
        let mut at = 0;
        self.args
            .iter()
            .map(|range| {
                let len: usize = range.clone().map(|l| self.level_len(l)).sum();
                let mut out = vec![T::zero(); len];
                let mut o = 0;
                for l in range.clone() {
                    let ll = self.level_len(l);
                    let (h, w) = self.shapes[l];
                    channels_first_into(&g[at..at + ll], &mut out[o..o + ll], self.c, h * w);
                    at += ll;
                    o += ll;
                }
                out
            })
            .collect()
    }

    fn shape(&self) -> Shape {
        let rows: usize = self.shapes.iter().map(|&(h, w)| self.b * self.n * h * w).sum();
        Shape::from((rows, self.c))
    }

    fn run_fwd(&self, ss: &[(&CpuStorage, &Layout)]) -> candle_core::Result<(CpuStorage, Shape)> {
        match ss[0].0.dtype() {
            DType::F32 => {
                let v = ss.iter().map(|(s, l)| slice::<f32>(s, l, "level")).collect::<candle_core::Result<Vec<_>>>()?;
                Ok((CpuStorage::F32(self.fwd(&v)), self.shape()))
            }
            DType::F64 => {
                let v = ss.iter().map(|(s, l)| slice::<f64>(s, l, "level")).collect::<candle_core::Result<Vec<_>>>()?;
                Ok((CpuStorage::F64(self.fwd(&v)), self.shape()))
            }
            dt => candle_core::bail!("aggregation table cpu kernel: unsupported dtype {dt:?}"),
        }
    }

    /// The gradient of each argument (shaped like `args`).
    fn run_bwd(&self, args: &[&Tensor], grad: &Tensor) -> candle_core::Result<Vec<Tensor>> {
        fn go<T: WithDType>(op: &AggTableOp, args: &[&Tensor], grad: &Tensor) -> candle_core::Result<Vec<Tensor>> {
            let parts = with_data::<T, _>(grad, |g| Ok(op.bwd(g)))?;
            parts.into_iter().zip(args).map(|(p, a)| Tensor::from_vec(p, a.shape(), a.device())).collect()
        }
        match grad.dtype() {
            DType::F32 => go::<f32>(self, args, grad),
            DType::F64 => go::<f64>(self, args, grad),
            dt => candle_core::bail!("aggregation table cpu kernel: unsupported dtype {dt:?}"),
        }
    }
}

impl candle_core::CustomOp1 for AggTableOp {
    fn name(&self) -> &'static str {
        "bevcon-agg-table"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        self.run_fwd(&[(s, l)])
    }

    fn bwd(&self, a: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(self.run_bwd(&[a], grad)?.pop())
    }
}

impl candle_core::CustomOp2 for AggTableOp {
    fn name(&self) -> &'static str {
        "bevcon-agg-table"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        self.run_fwd(&[(s1, l1), (s2, l2)])
    }

    fn bwd(&self, a1: &Tensor, a2: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let mut g = self.run_bwd(&[a1, a2], grad)?.into_iter();
        Ok((g.next(), g.next()))
    }
}

impl CustomOp3 for AggTableOp {
    fn name(&self) -> &'static str {
        "bevcon-agg-table"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        self.run_fwd(&[(s1, l1), (s2, l2), (s3, l3)])
    }

    fn bwd(&self, a1: &Tensor, a2: &Tensor, a3: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let mut g = self.run_bwd(&[a1, a2, a3], grad)?.into_iter();
        Ok((g.next(), g.next(), g.next()))
    }
}

/// Fused CPU aggregation table (f32 / f64, differentiable): `levels` each `[B, N, C, H_l, W_l]`
/// (checked by the caller) -> `[sum_l B * N * H_l * W_l, C]`, level-major, channel-last. One op
/// for all levels: the two finest are arguments of their own, the coarser ones (small) are
/// concatenated into the third.
pub(crate) fn agg_table_cpu(levels: &[Tensor]) -> Result<Tensor> {
    let (b, n, c, _, _) = levels[0].dims5()?;
    let shapes = levels.iter().map(|t| t.dims5().map(|d| (d.3, d.4))).collect::<candle_core::Result<Vec<_>>>()?;
    let nl = levels.len();
    // levels 0 and 1 alone, the rest together
    let args: Vec<std::ops::Range<usize>> = (0..nl.min(3)).map(|j| if j == 2 { 2..nl } else { j..j + 1 }).collect();
    let op = AggTableOp { b, n, c, shapes, args };
    let a0 = levels[0].contiguous()?;
    Ok(match nl {
        1 => a0.apply_op1(op)?,
        2 => a0.apply_op2(&levels[1].contiguous()?, op)?,
        3 => a0.apply_op3(&levels[1].contiguous()?, &levels[2].contiguous()?, op)?,
        _ => {
            let rest = levels[2..].iter().map(|t| t.flatten_all()).collect::<candle_core::Result<Vec<_>>>()?;
            a0.apply_op3(&levels[1].contiguous()?, &Tensor::cat(&rest, 0)?, op)?
        }
    })
}
