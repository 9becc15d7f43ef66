//! Bilinear sampling from a flattened feature table, and `grid_sample`.
//!
//! The corner indices and in-bounds masks are computed from detached coordinates (no gradient,
//! as they must be); the fractional weights are differentiable in the sampling coordinates; the
//! values are gathered with `index_select` from a flattened `(rows, C)` table, whose backward
//! (`index_add`) is correct in candle. Work is chunked over points to bound memory.

use candle_core::{DType, Tensor};

use crate::error::{check_rank, shape_err, Result};

/// How points outside the feature map are treated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutOfBounds {
    /// Every corner outside the map reads 0 (`grid_sample(padding_mode="zeros")`, mmcv
    /// deformable attention and DCN).
    Zeros,
    /// torchvision/mmcv RoI Align: a point with y < -1, y > H, x < -1 or x > W reads 0; otherwise
    /// the point is clamped into [0, H-1] x [0, W-1] (no gradient through the clamp).
    RoiClamp,
}

/// Default number of points per chunk of [`gather_bilinear`] (bounds the temporaries to about
/// `4 * chunk * C` values).
pub const DEFAULT_CHUNK: usize = 1 << 16;

/// A feature map inside a flattened table: pixel (y, x) of this map is table row
/// `base + (y * w + x) * row_stride`, where `base` is given per point.
#[derive(Debug, Clone, Copy)]
pub struct MapGeom {
    /// Height of the map.
    pub h: usize,
    /// Width of the map.
    pub w: usize,
    /// Row distance between horizontally adjacent pixels (1 for a plain NHWC table; the number
    /// of heads for an attention value laid out (N, keys, heads, dim)).
    pub row_stride: usize,
}

/// Bilinearly samples rows of `table` at pixel coordinates (`x`, `y`) (pixel centres at
/// integers), optionally multiplied by a per-point weight.
///
/// - `table`: (T, C).
/// - `x`, `y`: (P) float, differentiable.
/// - `base`: (P) float (integral values, no gradient): the row of pixel (0, 0) for each point.
/// - `point_weight`: optional (P), multiplied into the corner weights (differentiable).
///
/// Output: (P, C). Gradients flow to `table`, `x`, `y` and `point_weight`.
#[allow(clippy::too_many_arguments)]
pub fn gather_bilinear(table: &Tensor, x: &Tensor, y: &Tensor, base: &Tensor, geom: MapGeom, mode: OutOfBounds, point_weight: Option<&Tensor>, chunk: usize) -> Result<Tensor> {
    let td = check_rank("gather_bilinear", "table", table, 2, "(T, C)")?;
    let p = x.dim(0)?;
    for (name, t) in [("x", Some(x)), ("y", Some(y)), ("base", Some(base)), ("point_weight", point_weight)] {
        if let Some(t) = t {
            if t.dims() != [p] {
                return Err(shape_err("gather_bilinear", name, format!("({p})"), t.dims()));
            }
        }
    }
    let table = &table.contiguous()?;
    let chunk = chunk.max(1);
    if p <= chunk {
        return gather_chunk(table, td[0], x, y, base, geom, mode, point_weight);
    }
    let mut outs = Vec::with_capacity(p.div_ceil(chunk));
    let mut s = 0;
    while s < p {
        let l = chunk.min(p - s);
        let pw = match point_weight {
            Some(t) => Some(t.narrow(0, s, l)?),
            None => None,
        };
        outs.push(gather_chunk(table, td[0], &x.narrow(0, s, l)?, &y.narrow(0, s, l)?, &base.narrow(0, s, l)?, geom, mode, pw.as_ref())?);
        s += l;
    }
    Ok(Tensor::cat(&outs, 0)?)
}

#[allow(clippy::too_many_arguments)]
fn gather_chunk(table: &Tensor, rows: usize, x: &Tensor, y: &Tensor, base: &Tensor, geom: MapGeom, mode: OutOfBounds, point_weight: Option<&Tensor>) -> Result<Tensor> {
    let p = x.dim(0)?;
    let c = table.dim(1)?;
    let (hf, wf) = (geom.h as f64, geom.w as f64);
    // Index arithmetic in a float type that holds every row index exactly.
    let idx_dt = if rows < (1 << 24) && x.dtype() == DType::F32 { DType::F32 } else { DType::F64 };
    let (x, y, pt_valid) = match mode {
        OutOfBounds::Zeros => (x.clone(), y.clone(), None),
        OutOfBounds::RoiClamp => {
            let xd = x.detach();
            let yd = y.detach();
            let valid = xd.ge(-1.0)?.mul(&xd.le(wf)?)?.mul(&yd.ge(-1.0)?)?.mul(&yd.le(hf)?)?;
            // Clamping gives zero gradient where it is active, as in torchvision.
            (x.clamp(0.0, wf - 1.0)?, y.clamp(0.0, hf - 1.0)?, Some(valid))
        }
    };
    let x0 = x.detach().floor()?;
    let y0 = y.detach().floor()?;
    let fx = x.sub(&x0)?;
    let fy = y.sub(&y0)?;
    let gx = fx.affine(-1.0, 1.0)?;
    let gy = fy.affine(-1.0, 1.0)?;
    let x1 = (&x0 + 1.0)?;
    let y1 = (&y0 + 1.0)?;
    let corners = [(&x0, &y0, gx.mul(&gy)?), (&x1, &y0, fx.mul(&gy)?), (&x0, &y1, gx.mul(&fy)?), (&x1, &y1, fx.mul(&fy)?)];
    let mut idxs = Vec::with_capacity(4);
    let mut wts = Vec::with_capacity(4);
    let base_i = base.detach().to_dtype(idx_dt)?;
    for (cx, cy, wgt) in corners {
        let inb = cx.ge(0.0)?.mul(&cx.le(wf - 1.0)?)?.mul(&cy.ge(0.0)?)?.mul(&cy.le(hf - 1.0)?)?;
        let inb = match &pt_valid {
            Some(v) => inb.mul(v)?,
            None => inb,
        };
        let cxc = cx.clamp(0.0, wf - 1.0)?.to_dtype(idx_dt)?;
        let cyc = cy.clamp(0.0, hf - 1.0)?.to_dtype(idx_dt)?;
        let off = ((cyc * wf)? + cxc)?.affine(geom.row_stride as f64, 0.0)?;
        let idx = (off + &base_i)?.clamp(0.0, (rows.max(1) - 1) as f64)?;
        idxs.push(idx);
        wts.push(wgt.mul(&inb.to_dtype(x.dtype())?)?);
    }
    let idx_ty = if rows <= u32::MAX as usize { DType::U32 } else { DType::I64 };
    let idx = Tensor::cat(&idxs, 0)?.to_dtype(idx_ty)?;
    let mut w = Tensor::cat(&wts, 0)?;
    if let Some(pw) = point_weight {
        w = w.broadcast_mul(&Tensor::cat(&[pw, pw, pw, pw], 0)?)?;
    }
    let vals = table.index_select(&idx, 0)?; // (4P, C)
    let vals = vals.broadcast_mul(&w.unsqueeze(1)?)?;
    Ok(vals.reshape((4, p, c))?.sum(0)?)
}

/// `torch.nn.functional.grid_sample(input, grid, mode="bilinear", padding_mode="zeros",
/// align_corners=align_corners)`, differentiable in `input` and `grid`.
///
/// `input`: (N, C, H, W); `grid`: (N, Ho, Wo, 2) with (x, y) in [-1, 1]. Output: (N, C, Ho, Wo).
/// On the CPU (f32 / f64) this runs the fused kernel of [`crate::cpu_kernels`]; elsewhere
/// [`grid_sample_composed`].
pub fn grid_sample(input: &Tensor, grid: &Tensor, align_corners: bool) -> Result<Tensor> {
    check_grid_sample(input, grid)?;
    if input.device().is_cpu() && matches!(input.dtype(), DType::F32 | DType::F64) {
        return crate::cpu_kernels::grid_sample_cpu(input, grid, align_corners);
    }
    grid_sample_composed(input, grid, align_corners)
}

fn check_grid_sample(input: &Tensor, grid: &Tensor) -> Result<()> {
    let d = check_rank("grid_sample", "input", input, 4, "(N, C, H, W)")?;
    let g = check_rank("grid_sample", "grid", grid, 4, "(N, Ho, Wo, 2)")?;
    if g[0] != d[0] || g[3] != 2 {
        return Err(shape_err("grid_sample", "grid", format!("({}, Ho, Wo, 2)", d[0]), g));
    }
    Ok(())
}

/// [`grid_sample`] composed from candle ops (any device), chunked over output points.
pub fn grid_sample_composed(input: &Tensor, grid: &Tensor, align_corners: bool) -> Result<Tensor> {
    check_grid_sample(input, grid)?;
    let (n, c, h, w) = input.dims4()?;
    let (_, ho, wo, _) = grid.dims4()?;
    let table = input.permute((0, 2, 3, 1))?.contiguous()?.reshape((n * h * w, c))?;
    let gx = grid.narrow(3, 0, 1)?.flatten_all()?;
    let gy = grid.narrow(3, 1, 1)?.flatten_all()?;
    let (x, y) = unnormalize(&gx, &gy, h, w, align_corners)?;
    let base: Vec<f64> = (0..n).map(|i| (i * h * w) as f64).collect();
    let base = Tensor::from_vec(base, (n, 1), input.device())?
        .to_dtype(input.dtype())?
        .broadcast_as((n, ho * wo))?
        .flatten_all()?;
    let base = if n * h * w >= (1 << 24) { base.to_dtype(DType::F64)? } else { base };
    let out = gather_bilinear(&table, &x, &y, &base, MapGeom { h, w, row_stride: 1 }, OutOfBounds::Zeros, None, DEFAULT_CHUNK)?;
    Ok(out.reshape((n, ho, wo, c))?.permute((0, 3, 1, 2))?)
}

/// Normalised [-1, 1] grid coordinates to pixel coordinates, as `grid_sample`.
pub(crate) fn unnormalize(gx: &Tensor, gy: &Tensor, h: usize, w: usize, align_corners: bool) -> Result<(Tensor, Tensor)> {
    let (hf, wf) = (h as f64, w as f64);
    if align_corners {
        Ok((gx.affine((wf - 1.0) / 2.0, (wf - 1.0) / 2.0)?, gy.affine((hf - 1.0) / 2.0, (hf - 1.0) / 2.0)?))
    } else {
        Ok((gx.affine(wf / 2.0, (wf - 1.0) / 2.0)?, gy.affine(hf / 2.0, (hf - 1.0) / 2.0)?))
    }
}
