//! 2-D convolution: im2col (tiled, cache-sized) + `gemm` forward, GEMM + col2im input gradient,
//! GEMM weight gradient, as candle `CustomOp2`s on CPU; a composed candle-op path elsewhere.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::error::{param_err, shape_err, KernelError, Result};
use crate::util::{check_like, contiguous, dispatch_real, inner_par, fused_path, matmul, threads, Real};

/// Bytes of im2col buffer per tile (sized to stay in a core's L2 next to gemm's packing);
/// `BEVCON_CONV_TILE_KB` overrides it (tuning knob, read once).
fn tile_bytes() -> usize {
    static B: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *B.get_or_init(|| std::env::var("BEVCON_CONV_TILE_KB").ok().and_then(|v| v.parse::<usize>().ok()).map_or(1 << 20, |kb| kb.max(16) * 1024))
}
/// Minimum number of output columns per tile (keeps the GEMMs wide enough to be efficient).
const MIN_TILE_COLS: usize = 512;

/// Stride, padding, dilation (the same on both axes, as candle's `conv2d`) and groups.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct ConvParams {
    stride: usize,
    padding: usize,
    dilation: usize,
    groups: usize,
}

/// All sizes of one convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Geom {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    oh: usize,
    ow: usize,
    s: usize,
    p: usize,
    d: usize,
    g: usize,
}

impl Geom {
    /// `xd`: (N, C, H, W); `wd`: (O, C / groups, kh, kw). Checks every constraint.
    fn new(op: &'static str, xd: &[usize], wd: &[usize], p: ConvParams) -> Result<Self> {
        if xd.len() != 4 {
            return Err(shape_err(op, "x", "(N, Cin, H, W)", xd));
        }
        if wd.len() != 4 {
            return Err(shape_err(op, "weight", "(Cout, Cin / groups, kh, kw)", wd));
        }
        let ConvParams { stride: s, padding: pad, dilation: d, groups: g } = p;
        if s == 0 || d == 0 || g == 0 {
            return Err(param_err(op, format!("stride {s}, dilation {d} and groups {g} must be positive")));
        }
        let (n, c, h, w) = (xd[0], xd[1], xd[2], xd[3]);
        let (o, cg, kh, kw) = (wd[0], wd[1], wd[2], wd[3]);
        if kh == 0 || kw == 0 || cg == 0 || o == 0 {
            return Err(shape_err(op, "weight", "(Cout, Cin / groups, kh, kw), all positive", wd));
        }
        if c != cg * g {
            return Err(shape_err(op, "x", format!("(N, {} = weight dim 1 x groups {g}, H, W)", cg * g), xd));
        }
        if o % g != 0 {
            return Err(param_err(op, format!("groups {g} does not divide Cout {o}")));
        }
        let (eh, ew) = (d * (kh - 1) + 1, d * (kw - 1) + 1);
        if h + 2 * pad < eh || w + 2 * pad < ew {
            return Err(shape_err(op, "x", format!("(N, C, H, W) with H + 2p >= {eh} and W + 2p >= {ew}"), xd));
        }
        let oh = (h + 2 * pad - eh) / s + 1;
        let ow = (w + 2 * pad - ew) / s + 1;
        Ok(Self { n, c, h, w, o, kh, kw, oh, ow, s, p: pad, d, g })
    }
    fn cg(&self) -> usize {
        self.c / self.g
    }
    fn og(&self) -> usize {
        self.o / self.g
    }
    /// GEMM depth of one group: Cin / groups * kh * kw.
    fn kg(&self) -> usize {
        self.cg() * self.kh * self.kw
    }
    fn hw(&self) -> usize {
        self.h * self.w
    }
    fn ohw(&self) -> usize {
        self.oh * self.ow
    }
    /// A 1x1, stride-1, unpadded conv: the image itself is the im2col matrix.
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.s == 1 && self.p == 0
    }
    /// Output rows per im2col tile.
    fn tile_rows(&self, elem: usize) -> usize {
        let k_total = self.c * self.kh * self.kw;
        let cols = (tile_bytes() / (k_total * elem).max(1)).max(MIN_TILE_COLS);
        (cols / self.ow.max(1)).clamp(1, self.oh.max(1))
    }
    /// Length of the im2col buffer (0 for pointwise convs).
    fn cols_len(&self, elem: usize) -> usize {
        if self.pointwise() {
            0
        } else {
            self.c * self.kh * self.kw * self.tile_rows(elem) * self.ow
        }
    }
    /// Valid output-column range `[lo, hi)` for kernel column `kj` and the input offset.
    fn ow_range(&self, kj: usize) -> (usize, usize, isize) {
        let off = (kj * self.d) as isize - self.p as isize;
        let s = self.s as isize;
        let lo = if off >= 0 { 0 } else { ((-off + s - 1) / s) as usize };
        let last = self.w as isize - 1 - off;
        let hi = if last < 0 { 0 } else { (last / s + 1) as usize };
        let lo = lo.min(self.ow);
        (lo, hi.min(self.ow).max(lo), off)
    }
}

/// Fills `cols` ((C kh kw) x ((oh1 - oh0) OW), row-major) with the patches of output rows
/// `oh0..oh1` of one image `x` (C, H, W).
fn im2col_tile<T: Real>(g: &Geom, x: &[T], oh0: usize, oh1: usize, cols: &mut [T]) {
    let tw = (oh1 - oh0) * g.ow;
    let (hw, ow) = (g.hw(), g.ow);
    for c in 0..g.c {
        let xc = &x[c * hw..(c + 1) * hw];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let r = (c * g.kh + ki) * g.kw + kj;
                let row = &mut cols[r * tw..(r + 1) * tw];
                let (lo, hi, off) = g.ow_range(kj);
                for (t, oh) in (oh0..oh1).enumerate() {
                    let dst = &mut row[t * ow..(t + 1) * ow];
                    let ih = (oh * g.s + ki * g.d) as isize - g.p as isize;
                    if ih < 0 || ih >= g.h as isize {
                        dst.fill(T::zero());
                        continue;
                    }
                    let src = &xc[ih as usize * g.w..(ih as usize + 1) * g.w];
                    dst[..lo].fill(T::zero());
                    dst[hi..].fill(T::zero());
                    if g.s == 1 {
                        let a = (lo as isize + off) as usize;
                        dst[lo..hi].copy_from_slice(&src[a..a + hi - lo]);
                    } else {
                        for (o, v) in dst[lo..hi].iter_mut().enumerate() {
                            *v = src[(((lo + o) * g.s) as isize + off) as usize];
                        }
                    }
                }
            }
        }
    }
}

/// Adds the columns `cols` ((C kh kw) x ((oh1 - oh0) OW)) of output rows `oh0..oh1` back into
/// the image gradient `dx` (C, H, W): the adjoint of [`im2col_tile`].
fn col2im_tile<T: Real>(g: &Geom, cols: &[T], oh0: usize, oh1: usize, dx: &mut [T]) {
    let tw = (oh1 - oh0) * g.ow;
    let (hw, ow) = (g.hw(), g.ow);
    for c in 0..g.c {
        let xc = &mut dx[c * hw..(c + 1) * hw];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let r = (c * g.kh + ki) * g.kw + kj;
                let row = &cols[r * tw..(r + 1) * tw];
                let (lo, hi, off) = g.ow_range(kj);
                for (t, oh) in (oh0..oh1).enumerate() {
                    let ih = (oh * g.s + ki * g.d) as isize - g.p as isize;
                    if ih < 0 || ih >= g.h as isize {
                        continue;
                    }
                    let src = &row[t * ow + lo..t * ow + hi];
                    let dst = &mut xc[ih as usize * g.w..(ih as usize + 1) * g.w];
                    if g.s == 1 {
                        let a = (lo as isize + off) as usize;
                        for (d, v) in dst[a..a + hi - lo].iter_mut().zip(src) {
                            *d += *v;
                        }
                    } else {
                        for (o, v) in src.iter().enumerate() {
                            dst[(((lo + o) * g.s) as isize + off) as usize] += *v;
                        }
                    }
                }
            }
        }
    }
}

/// Iterates over the im2col tiles of one image: `(oh0, oh1)`.
fn tiles(g: &Geom, elem: usize) -> impl Iterator<Item = (usize, usize)> {
    let tr = g.tile_rows(elem);
    let oh = g.oh;
    (0..oh.div_ceil(tr)).map(move |i| (i * tr, ((i + 1) * tr).min(oh)))
}

/// Forward of one image: `x` (C, H, W), `wt` (O, Kg) -> `y` (O, OH OW).
fn fwd_image<T: Real>(g: &Geom, x: &[T], wt: &[T], y: &mut [T], cols: &mut [T], par: Parallelism) -> Result<()> {
    let (og, kg, cg, ohw, hw) = (g.og(), g.kg(), g.cg(), g.ohw(), g.hw());
    if g.pointwise() {
        for grp in 0..g.g {
            matmul(og, ohw, kg, &mut y[grp * og * ohw..], ohw, 1, false, (&wt[grp * og * kg..], kg, 1), (&x[grp * cg * hw..], ohw, 1), par)?;
        }
        return Ok(());
    }
    for (oh0, oh1) in tiles(g, std::mem::size_of::<T>()) {
        im2col_tile(g, x, oh0, oh1, cols);
        let tw = (oh1 - oh0) * g.ow;
        for grp in 0..g.g {
            matmul(og, tw, kg, &mut y[grp * og * ohw + oh0 * g.ow..], ohw, 1, false, (&wt[grp * og * kg..], kg, 1), (&cols[grp * kg * tw..], tw, 1), par)?;
        }
    }
    Ok(())
}

/// Input gradient of one image: `dy` (O, OH OW), `wt` (O, Kg) -> `dx` (C, H, W).
fn grad_input_image<T: Real>(g: &Geom, dy: &[T], wt: &[T], dx: &mut [T], cols: &mut [T], par: Parallelism) -> Result<()> {
    let (og, kg, cg, ohw, hw) = (g.og(), g.kg(), g.cg(), g.ohw(), g.hw());
    if g.pointwise() {
        for grp in 0..g.g {
            matmul(cg, ohw, og, &mut dx[grp * cg * hw..], hw, 1, false, (&wt[grp * og * kg..], 1, kg), (&dy[grp * og * ohw..], ohw, 1), par)?;
        }
        return Ok(());
    }
    dx.fill(T::zero());
    for (oh0, oh1) in tiles(g, std::mem::size_of::<T>()) {
        let tw = (oh1 - oh0) * g.ow;
        for grp in 0..g.g {
            matmul(kg, tw, og, &mut cols[grp * kg * tw..], tw, 1, false, (&wt[grp * og * kg..], 1, kg), (&dy[grp * og * ohw + oh0 * g.ow..], ohw, 1), par)?;
        }
        col2im_tile(g, cols, oh0, oh1, dx);
    }
    Ok(())
}

/// Weight gradient of one image, accumulated: `x` (C, H, W), `dy` (O, OH OW) -> `dw` (O, Kg) +=.
fn grad_weight_image<T: Real>(g: &Geom, x: &[T], dy: &[T], dw: &mut [T], cols: &mut [T], par: Parallelism) -> Result<()> {
    let (og, kg, cg, ohw, hw) = (g.og(), g.kg(), g.cg(), g.ohw(), g.hw());
    if g.pointwise() {
        for grp in 0..g.g {
            matmul(og, kg, ohw, &mut dw[grp * og * kg..], kg, 1, true, (&dy[grp * og * ohw..], ohw, 1), (&x[grp * cg * hw..], 1, hw), par)?;
        }
        return Ok(());
    }
    for (oh0, oh1) in tiles(g, std::mem::size_of::<T>()) {
        im2col_tile(g, x, oh0, oh1, cols);
        let tw = (oh1 - oh0) * g.ow;
        for grp in 0..g.g {
            matmul(og, kg, tw, &mut dw[grp * og * kg..], kg, 1, true, (&dy[grp * og * ohw + oh0 * g.ow..], ohw, 1), (&cols[grp * kg * tw..], 1, tw), par)?;
        }
    }
    Ok(())
}

/// Whether images are processed in parallel (each with a single-threaded GEMM) rather than
/// one after another with a multi-threaded GEMM.
fn outer_parallel(n: usize) -> bool {
    let t = threads();
    t > 1 && n >= t
}

/// Runs `f(image, out_chunk, cols)` for every image, where `out` holds `per_image` elements per
/// image; parallel over image groups when [`outer_parallel`], each group with its own buffer.
fn per_image<T: Real, F>(n: usize, per_image: usize, cols_len: usize, out: &mut [T], f: F) -> Result<()>
where
    F: Fn(usize, &mut [T], &mut [T], Parallelism) -> Result<()> + Sync,
{
    if per_image == 0 || n == 0 {
        return Ok(());
    }
    if outer_parallel(n) {
        let ipc = n.div_ceil(threads());
        out.par_chunks_mut(per_image * ipc).enumerate().try_for_each(|(ci, chunk)| {
            let mut cols = vec![T::zero(); cols_len];
            for (k, o) in chunk.chunks_mut(per_image).enumerate() {
                f(ci * ipc + k, o, &mut cols, Parallelism::None)?;
            }
            Ok(())
        })
    } else {
        let mut cols = vec![T::zero(); cols_len];
        let par = inner_par(false);
        for (i, o) in out.chunks_mut(per_image).enumerate() {
            f(i, o, &mut cols, par)?;
        }
        Ok(())
    }
}

fn conv_fwd<T: Real>(g: &Geom, x: &[T], wt: &[T]) -> Result<Vec<T>> {
    let mut y = vec![T::zero(); g.n * g.o * g.ohw()];
    let (xi, cl) = (g.c * g.hw(), g.cols_len(std::mem::size_of::<T>()));
    per_image(g.n, g.o * g.ohw(), cl, &mut y, |i, yo, cols, par| fwd_image(g, &x[i * xi..(i + 1) * xi], wt, yo, cols, par))?;
    Ok(y)
}

/// For a stride-1 conv whose padding is at most `dilation (k - 1)`, the input gradient is a
/// forward conv of `dy` with the flipped, in/out-transposed kernel and padding
/// `dilation (k - 1) - padding`: one im2col + GEMM of depth Cout kh kw (instead of a GEMM of
/// depth Cout and a col2im). Returns that conv's geometry and weight, or `None`.
fn grad_input_as_forward<T: Real>(g: &Geom, wt: &[T]) -> Option<(Geom, Vec<T>)> {
    let (ph, pw) = (g.d * (g.kh - 1), g.d * (g.kw - 1));
    if g.s != 1 || g.pointwise() || g.p > ph || g.p > pw || ph != pw {
        return None;
    }
    let (og, cg, kk) = (g.og(), g.cg(), g.kh * g.kw);
    // wf[grp][c][o][ki][kj] = wt[grp][o][c][kh-1-ki][kw-1-kj]
    let mut wf = vec![T::zero(); wt.len()];
    for grp in 0..g.g {
        for o in 0..og {
            for c in 0..cg {
                for ki in 0..g.kh {
                    for kj in 0..g.kw {
                        let src = ((grp * og + o) * cg + c) * kk + ki * g.kw + kj;
                        let dst = ((grp * cg + c) * og + o) * kk + (g.kh - 1 - ki) * g.kw + (g.kw - 1 - kj);
                        wf[dst] = wt[src];
                    }
                }
            }
        }
    }
    let gf = Geom { n: g.n, c: g.o, h: g.oh, w: g.ow, o: g.c, kh: g.kh, kw: g.kw, oh: g.h, ow: g.w, s: 1, p: ph - g.p, d: g.d, g: g.g };
    Some((gf, wf))
}

fn conv_grad_input<T: Real>(g: &Geom, dy: &[T], wt: &[T]) -> Result<Vec<T>> {
    if let Some((gf, wf)) = grad_input_as_forward(g, wt) {
        return conv_fwd(&gf, dy, &wf);
    }
    let mut dx = vec![T::zero(); g.n * g.c * g.hw()];
    let (yi, cl) = (g.o * g.ohw(), g.cols_len(std::mem::size_of::<T>()));
    per_image(g.n, g.c * g.hw(), cl, &mut dx, |i, xo, cols, par| grad_input_image(g, &dy[i * yi..(i + 1) * yi], wt, xo, cols, par))?;
    Ok(dx)
}

fn conv_grad_weight<T: Real>(g: &Geom, x: &[T], dy: &[T]) -> Result<Vec<T>> {
    let wl = g.o * g.kg();
    let (xi, yi, cl) = (g.c * g.hw(), g.o * g.ohw(), g.cols_len(std::mem::size_of::<T>()));
    let run = |range: std::ops::Range<usize>, par: Parallelism| -> Result<Vec<T>> {
        let mut dw = vec![T::zero(); wl];
        let mut cols = vec![T::zero(); cl];
        for i in range {
            grad_weight_image(g, &x[i * xi..(i + 1) * xi], &dy[i * yi..(i + 1) * yi], &mut dw, &mut cols, par)?;
        }
        Ok(dw)
    };
    if outer_parallel(g.n) {
        let parts = crate::util::split_ranges(g.n, threads());
        let partial: Vec<Vec<T>> = parts.into_par_iter().map(|r| run(r, Parallelism::None)).collect::<Result<_>>()?;
        let mut it = partial.into_iter();
        let mut dw = it.next().unwrap_or_else(|| vec![T::zero(); wl]);
        for p in it {
            for (a, b) in dw.iter_mut().zip(&p) {
                *a += *b;
            }
        }
        Ok(dw)
    } else {
        run(0..g.n, inner_par(false))
    }
}

/// Forward op: (x, weight) -> y.
struct Conv2dOp(ConvParams);
/// Input-gradient op: (dy, weight) -> dx, for an input of spatial size `hw`.
struct Conv2dGradInput {
    p: ConvParams,
    n: usize,
    hw: (usize, usize),
}
/// Weight-gradient op: (x, dy) -> dw, for a kernel of `o` x `kh` x `kw`.
struct Conv2dGradWeight {
    p: ConvParams,
    okk: (usize, usize, usize),
}

fn storage_of<T: Real>(v: Vec<T>) -> CpuStorage {
    T::to_cpu_storage_owned(v)
}

fn fwd_typed<T: Real>(g: &Geom, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<CpuStorage> {
    let x = contiguous::<T>(s1, l1)?;
    let w = contiguous::<T>(s2, l2)?;
    Ok(storage_of(conv_fwd(g, &x, &w)?))
}

fn grad_input_typed<T: Real>(g: &Geom, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<CpuStorage> {
    let dy = contiguous::<T>(s1, l1)?;
    let w = contiguous::<T>(s2, l2)?;
    Ok(storage_of(conv_grad_input(g, &dy, &w)?))
}

fn grad_weight_typed<T: Real>(g: &Geom, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<CpuStorage> {
    let x = contiguous::<T>(s1, l1)?;
    let dy = contiguous::<T>(s2, l2)?;
    Ok(storage_of(conv_grad_weight(g, &x, &dy)?))
}

fn check_dy(op: &'static str, g: &Geom, dy: &[usize]) -> Result<()> {
    if dy != [g.n, g.o, g.oh, g.ow] {
        return Err(shape_err(op, "grad", format!("({}, {}, {}, {})", g.n, g.o, g.oh, g.ow), dy));
    }
    Ok(())
}

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "bevcon-conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let g = Geom::new(self.name(), l1.dims(), l2.dims(), self.0)?;
        let out = dispatch_real!(self.name(), s1, fwd_typed(&g, s1, l1, s2, l2))?;
        Ok((out, Shape::from((g.n, g.o, g.oh, g.ow))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, _, h, wd) = x.dims4()?;
        let (o, _, kh, kw) = w.dims4()?;
        let gx = if x.track_op() { Some(grad.apply_op2_no_bwd(w, &Conv2dGradInput { p: self.0, n, hw: (h, wd) })?) } else { None };
        let gw = if w.track_op() { Some(x.apply_op2_no_bwd(grad, &Conv2dGradWeight { p: self.0, okk: (o, kh, kw) })?) } else { None };
        Ok((gx, gw))
    }
}

impl CustomOp2 for Conv2dGradInput {
    fn name(&self) -> &'static str {
        "bevcon-conv2d-grad-input"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let wd = l2.dims();
        if wd.len() != 4 {
            return Err(shape_err(self.name(), "weight", "(Cout, Cin / groups, kh, kw)", wd).into());
        }
        let xd = [self.n, wd[1] * self.p.groups, self.hw.0, self.hw.1];
        let g = Geom::new(self.name(), &xd, wd, self.p)?;
        check_dy(self.name(), &g, l1.dims())?;
        let out = dispatch_real!(self.name(), s1, grad_input_typed(&g, s1, l1, s2, l2))?;
        Ok((out, Shape::from(xd.to_vec())))
    }
}

impl CustomOp2 for Conv2dGradWeight {
    fn name(&self) -> &'static str {
        "bevcon-conv2d-grad-weight"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let _t = crate::profile::timer(self.name());
        let xd = l1.dims();
        if xd.len() != 4 || !xd[1].is_multiple_of(self.p.groups.max(1)) {
            return Err(shape_err(self.name(), "x", "(N, Cin, H, W) with groups dividing Cin", xd).into());
        }
        let (o, kh, kw) = self.okk;
        let wd = [o, xd[1] / self.p.groups, kh, kw];
        let g = Geom::new(self.name(), xd, &wd, self.p)?;
        check_dy(self.name(), &g, l2.dims())?;
        let out = dispatch_real!(self.name(), s1, grad_weight_typed(&g, s1, l1, s2, l2))?;
        Ok((out, Shape::from(wd.to_vec())))
    }
}

/// Checks the arguments shared by both paths; returns the geometry.
#[allow(clippy::too_many_arguments)]
fn check_args(op: &'static str, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, p: ConvParams) -> Result<Geom> {
    if x.rank() != 4 {
        return Err(shape_err(op, "x", "(N, Cin, H, W)", x.dims()));
    }
    check_like(op, "weight", weight, x)?;
    let g = Geom::new(op, x.dims(), weight.dims(), p)?;
    if let Some(b) = bias {
        check_like(op, "bias", b, x)?;
        if b.dims() != [g.o] {
            return Err(shape_err(op, "bias", format!("({})", g.o), b.dims()));
        }
    }
    Ok(g)
}

fn add_bias(y: Tensor, bias: Option<&Tensor>, o: usize) -> Result<Tensor> {
    match bias {
        None => Ok(y),
        Some(b) => Ok(y.broadcast_add(&b.reshape((1, o, 1, 1))?)?),
    }
}

/// 2-D convolution with PyTorch's / candle's semantics (cross-correlation, zero padding).
///
/// `x`: (N, Cin, H, W); `weight`: (Cout, Cin / groups, kh, kw); `bias`: (Cout) or `None`.
/// Output: (N, Cout, Ho, Wo) with `Ho = (H + 2 padding - dilation (kh - 1) - 1) / stride + 1`
/// (likewise `Wo`). Any input size, stride, padding, dilation and groups; kh may differ from kw.
///
/// On CPU with f32/f64 this runs the GEMM kernels (forward and both gradients); elsewhere (or
/// for other dtypes) [`conv2d_composed`]. Differentiable w.r.t. `x`, `weight` and `bias`.
pub fn conv2d(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize, dilation: usize, groups: usize) -> Result<Tensor> {
    const OP: &str = "conv2d";
    let p = ConvParams { stride, padding, dilation, groups };
    let g = check_args(OP, x, weight, bias, p)?;
    if !fused_path(x) {
        return conv2d_composed(x, weight, bias, stride, padding, dilation, groups);
    }
    let y = x.apply_op2(weight, Conv2dOp(p))?;
    add_bias(y, bias, g.o)
}

/// The composed-op path of [`conv2d`] (same shapes and semantics), built from candle ops that
/// run on every device: the input is zero-padded explicitly and cropped to the rows/columns
/// the kernel reaches, then candle's `conv2d` runs unpadded, so its backward never needs an
/// output padding (candle gets that wrong when H and W differ in parity).
///
/// bf16 on the CPU is widened to f32 (through [`conv2d`]) and the result narrowed back:
/// candle 0.11.1's CPU `conv2d` (im2col + gemm) has no bf16 kernel, as its CPU matmul has none
/// and widens too. CUDA runs bf16 natively.
pub fn conv2d_composed(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize, dilation: usize, groups: usize) -> Result<Tensor> {
    const OP: &str = "conv2d_composed";
    let p = ConvParams { stride, padding, dilation, groups };
    let g = check_args(OP, x, weight, bias, p)?;
    if x.device().is_cpu() && x.dtype() == DType::BF16 {
        let up = |t: &Tensor| t.to_dtype(DType::F32);
        let b = bias.map(up).transpose()?;
        return Ok(conv2d(&up(x)?, &up(weight)?, b.as_ref(), stride, padding, dilation, groups)?.to_dtype(DType::BF16)?);
    }
    let hu = (g.oh - 1) * g.s + g.d * (g.kh - 1) + 1;
    let wu = (g.ow - 1) * g.s + g.d * (g.kw - 1) + 1;
    let xp = if g.p > 0 { x.pad_with_zeros(2, g.p, g.p)?.pad_with_zeros(3, g.p, g.p)? } else { x.clone() };
    let xp = if xp.dim(2)? != hu || xp.dim(3)? != wu { xp.narrow(2, 0, hu)?.narrow(3, 0, wu)? } else { xp };
    let y = xp.conv2d(weight, 0, g.s, g.d, g.g)?;
    if y.dims() != [g.n, g.o, g.oh, g.ow] {
        return Err(KernelError::Internal { op: OP, reason: format!("candle conv2d returned {:?}", y.dims()) });
    }
    add_bias(y, bias, g.o)
}
