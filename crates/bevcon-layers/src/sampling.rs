//! Bilinear sampling from a flattened feature table, and `grid_sample`.
//!
//! The corner indices and in-bounds masks are computed from detached coordinates (no gradient,
//! as they must be); the fractional weights are differentiable in the sampling coordinates; the
//! values are gathered with `index_select` from a flattened `(rows, C)` table, whose backward
//! (`index_add`) is correct in candle. Work is chunked over points to bound memory.
//!
//! **Coordinates in f32 for half-precision tables.** The pixel coordinates, their floors, the
//! corner indices and the interpolation weights are computed in [`coord_dtype`] (f32, or f64
//! for f64 coordinates) whatever the table's dtype: bf16 has 8 mantissa bits, so a bf16
//! coordinate above 256 has no sub-pixel part left (f16: above 1024 only halves). The weights
//! are cast to the table's dtype for the weighted sum, so the gathered corners (what autograd
//! keeps for the backward) stay in the table's dtype, and so does the output. Callers compute
//! the coordinates themselves in f32 ([`to_coords`] before any scaling: a bf16 location in
//! [0, 1] times a width of 200 is already off by up to 0.4 pixel).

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

/// The dtype sampling coordinates are computed in for coordinates (or a model) of float dtype
/// `dt`: f16 / bf16 -> f32, f32 and f64 unchanged ([`crate::ops::at_least_f32`]).
pub fn coord_dtype(dt: DType) -> DType {
    crate::ops::at_least_f32(dt)
}

/// `t` in [`coord_dtype`] (a half-precision tensor cast to f32, differentiably; f32 and f64
/// unchanged).
pub fn to_coords(t: &Tensor) -> Result<Tensor> {
    crate::ops::widen(t)
}

/// The float dtype that holds every row index of a table of `rows` rows exactly, for
/// coordinates of dtype `coords` ([`coord_dtype`]): f32 below 2^24 rows, else f64.
pub fn index_dtype(rows: usize, coords: DType) -> DType {
    if rows < (1 << 24) && coord_dtype(coords) == DType::F32 {
        DType::F32
    } else {
        DType::F64
    }
}

/// Bilinearly samples rows of `table` at pixel coordinates (`x`, `y`) (pixel centres at
/// integers), optionally multiplied by a per-point weight.
///
/// - `table`: (T, C), any float dtype.
/// - `x`, `y`: (P) float, differentiable; a half-precision `x` / `y` is cast to f32 first (but
///   its rounding has happened: compute coordinates in f32, see the module doc).
/// - `base`: (P) float (integral values, no gradient): the row of pixel (0, 0) for each point;
///   f32 below 2^24 rows, else f64 ([`index_dtype`]), never half (it must be exact).
/// - `point_weight`: optional (P), multiplied into the corner weights (differentiable; any
///   float dtype, multiplied in the coordinates' dtype).
///
/// Output: (P, C) in the table's dtype. The corner weights are computed in [`coord_dtype`] and
/// cast to the table's dtype for the weighted sum. Gradients flow to `table`, `x`, `y` and
/// `point_weight`.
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
    // Coordinates, floors and weights in f32 (f64) whatever the table's dtype.
    let cd = coord_dtype(x.dtype());
    let (x, y) = (&x.to_dtype(cd)?, &y.to_dtype(cd)?);
    // Index arithmetic in a float type that holds every row index exactly.
    let idx_dt = index_dtype(rows, cd);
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
        let pw = pw.to_dtype(cd)?;
        w = w.broadcast_mul(&Tensor::cat(&[&pw, &pw, &pw, &pw], 0)?)?;
    }
    // The weighted sum in the table's dtype (no f32 copy of the gathered corners).
    let w = w.to_dtype(table.dtype())?;
    let vals = table.index_select(&idx, 0)?; // (4P, C)
    let vals = vals.broadcast_mul(&w.unsqueeze(1)?)?;
    Ok(vals.reshape((4, p, c))?.sum(0)?)
}

/// `torch.nn.functional.grid_sample(input, grid, mode="bilinear", padding_mode="zeros",
/// align_corners=align_corners)`, differentiable in `input` and `grid`.
///
/// `input`: (N, C, H, W); `grid`: (N, Ho, Wo, 2) with (x, y) in [-1, 1]. Output: (N, C, Ho, Wo)
/// in `input`'s dtype. On the CPU (f32 / f64) this runs the fused kernel of
/// [`crate::cpu_kernels`]; elsewhere (other devices, half precision on the CPU)
/// [`grid_sample_composed`], whose pixel coordinates are f32 (f64 for an f64 grid).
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
    let gx = to_coords(&grid.narrow(3, 0, 1)?.flatten_all()?)?;
    let gy = to_coords(&grid.narrow(3, 1, 1)?.flatten_all()?)?;
    let (x, y) = unnormalize(&gx, &gy, h, w, align_corners)?;
    let base: Vec<f64> = (0..n).map(|i| (i * h * w) as f64).collect();
    let base = Tensor::from_vec(base, (n, 1), input.device())?
        .to_dtype(index_dtype(n * h * w, gx.dtype()))?
        .broadcast_as((n, ho * wo))?
        .flatten_all()?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// A `(h * w, 1)` table whose pixel (y, x) holds `x % 2 + (y % 2) / 2` (exact in bf16): along
    /// either axis the value alternates, so a bilinear sample reads the sub-pixel fractions
    /// directly (at (x0 + fx, y0 + fy) with even x0, y0: `fx + fy / 2`).
    fn checkerboard(h: usize, w: usize) -> Tensor {
        let v: Vec<f32> = (0..h * w).map(|i| ((i % w) % 2) as f32 + 0.5 * ((i / w) % 2) as f32).collect();
        Tensor::from_vec(v, (h * w, 1), &Device::Cpu).unwrap()
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1().unwrap()
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    /// Issue 27: a bf16 feature table sampled at pixel coordinates above 256 (where bf16 has no
    /// sub-pixel part left: its spacing is 2 in [256, 512)) reads the f32 result to bf16
    /// precision of the values, because the coordinates, floors and weights stay f32; the same
    /// points with their coordinates rounded to bf16 (what computing them in the table's dtype
    /// did) read values off by the lost fractions.
    #[test]
    fn a_bf16_table_is_sampled_at_f32_coordinates_above_256_pixels_issue_27() {
        let dev = Device::Cpu;
        let (h, w) = (300, 600);
        let table = checkerboard(h, w);
        let xs = [300.375f32, 511.25, 257.8125, 400.5, 598.7, 262.0625];
        let ys = [260.625f32, 270.25, 298.125, 257.5, 263.875, 280.375];
        let x = Tensor::new(&xs[..], &dev).unwrap();
        let y = Tensor::new(&ys[..], &dev).unwrap();
        let base = Tensor::zeros(xs.len(), DType::F32, &dev).unwrap();
        let geom = MapGeom { h, w, row_stride: 1 };
        let sample = |t: &Tensor, x: &Tensor, y: &Tensor| gather_bilinear(t, x, y, &base, geom, OutOfBounds::Zeros, None, DEFAULT_CHUNK).unwrap();
        let want = values(&sample(&table, &x, &y));
        // the f32 reference reads the fractions (every x0, y0 above is even)
        for ((v, &px), &py) in want.iter().zip(&xs).zip(&ys) {
            let (fx, fy) = (px - px.floor(), py - py.floor());
            let (fx, fy) = if px.floor() as usize % 2 == 0 { (fx, fy) } else { (1.0 - fx, fy) };
            let fy = if py.floor() as usize % 2 == 0 { fy } else { 1.0 - fy };
            assert!((v - (fx + fy / 2.0)).abs() < 1e-5, "f32 reference at ({px}, {py}): {v}");
        }
        let bf = table.to_dtype(DType::BF16).unwrap();
        let got = sample(&bf, &x, &y);
        assert_eq!(got.dtype(), DType::BF16, "the output keeps the table's dtype");
        // bf16 values (8 mantissa bits) of at most 1.5, weights cast to bf16: within 1e-2
        let d = max_diff(&values(&got), &want);
        assert!(d < 1e-2, "bf16 table at f32 coordinates: off by {d}");
        // coordinates rounded to bf16 lose the fractions (0.375 px, 0.25 px, ...)
        let (xb, yb) = (x.to_dtype(DType::BF16).unwrap(), y.to_dtype(DType::BF16).unwrap());
        let d = max_diff(&values(&sample(&bf, &xb, &yb)), &want);
        assert!(d > 0.2, "bf16 coordinates should lose the sub-pixel part, off by only {d}");
        // grid_sample of a bf16 input (the composed path on the CPU) at the same points, the grid
        // in f32 normalised coordinates (align_corners = false: x = ((gx + 1) w - 1) / 2)
        let input = table.reshape((1, h, w, 1)).unwrap().permute((0, 3, 1, 2)).unwrap().contiguous().unwrap();
        let grid: Vec<f32> = xs.iter().zip(&ys).flat_map(|(&px, &py)| [(2.0 * px + 1.0) / w as f32 - 1.0, (2.0 * py + 1.0) / h as f32 - 1.0]).collect();
        let grid = Tensor::from_vec(grid, (1, 1, xs.len(), 2), &dev).unwrap();
        let g32 = values(&grid_sample(&input, &grid, false).unwrap());
        let gbf = grid_sample(&input.to_dtype(DType::BF16).unwrap(), &grid, false).unwrap();
        assert_eq!(gbf.dtype(), DType::BF16);
        assert!(max_diff(&g32, &want) < 1e-3, "{g32:?} vs {want:?}");
        let d = max_diff(&values(&gbf), &g32);
        assert!(d < 1e-2, "grid_sample of a bf16 input: off by {d}");
    }
}
