//! Multi-scale deformable attention, equal to mmcv's PyTorch reference
//! `multi_scale_deformable_attn_pytorch`: per level, `grid_sample(value_l, 2 * loc - 1,
//! mode="bilinear", padding_mode="zeros", align_corners=False)`, weighted by the attention
//! weights and summed over levels and points.

use candle_core::{DType, Tensor};

use crate::error::{check_rank, shape_err, Result};
use crate::sampling::{gather_bilinear, index_dtype, to_coords, MapGeom, OutOfBounds, DEFAULT_CHUNK};

/// Multi-scale deformable attention core (no projections).
///
/// - `value`: (bs, num_keys, num_heads, head_dim), num_keys = sum of h * w over `spatial_shapes`
///   (levels stacked in order, row-major inside a level).
/// - `spatial_shapes`: (h, w) per level.
/// - `sampling_locations`: (bs, num_queries, num_heads, num_levels, num_points, 2), (x, y)
///   normalised to [0, 1] (outside reads zeros).
/// - `attention_weights`: (bs, num_queries, num_heads, num_levels, num_points).
///
/// Output: (bs, num_queries, num_heads * head_dim), in `value`'s dtype. Differentiable in
/// `value`, the locations and the weights. On the CPU (f32 / f64) this runs the fused kernel of
/// [`crate::cpu_kernels`]; on other devices, and for half precision on the CPU, the composed
/// [`ms_deform_attn_composed`] (the tests check both agree), which takes the locations in f32
/// whatever their dtype and the value's (pass f32 locations: see `crate::sampling`).
pub fn ms_deform_attn(value: &Tensor, spatial_shapes: &[(usize, usize)], sampling_locations: &Tensor, attention_weights: &Tensor) -> Result<Tensor> {
    check(value, spatial_shapes, sampling_locations, attention_weights)?;
    if value.device().is_cpu() && matches!(value.dtype(), DType::F32 | DType::F64) {
        return crate::cpu_kernels::msda_cpu(value, spatial_shapes, sampling_locations, attention_weights);
    }
    ms_deform_attn_composed(value, spatial_shapes, sampling_locations, attention_weights, DEFAULT_CHUNK)
}

/// Checks the shapes of a deformable-attention call; returns (bs, nk, nh, hd, nq, np).
fn check(value: &Tensor, spatial_shapes: &[(usize, usize)], sampling_locations: &Tensor, attention_weights: &Tensor) -> Result<(usize, usize, usize, usize, usize, usize)> {
    const OP: &str = "ms_deform_attn";
    let vd = check_rank(OP, "value", value, 4, "(bs, num_keys, num_heads, head_dim)")?;
    let (bs, nk, nh, hd) = (vd[0], vd[1], vd[2], vd[3]);
    if spatial_shapes.is_empty() {
        return Err(shape_err(OP, "spatial_shapes", "at least one level", &[]));
    }
    let keys: usize = spatial_shapes.iter().map(|(h, w)| h * w).sum();
    if keys != nk {
        return Err(shape_err(OP, "value", format!("({bs}, {keys} = sum h*w of spatial_shapes, heads, dim)"), vd));
    }
    let nl = spatial_shapes.len();
    let ld = check_rank(OP, "sampling_locations", sampling_locations, 6, "(bs, num_queries, num_heads, num_levels, num_points, 2)")?;
    if ld[0] != bs || ld[2] != nh || ld[3] != nl || ld[5] != 2 {
        return Err(shape_err(OP, "sampling_locations", format!("({bs}, num_queries, {nh}, {nl}, num_points, 2)"), ld));
    }
    let (nq, np) = (ld[1], ld[4]);
    let ad = attention_weights.dims();
    if ad != [bs, nq, nh, nl, np] {
        return Err(shape_err(OP, "attention_weights", format!("({bs}, {nq}, {nh}, {nl}, {np})"), ad));
    }
    Ok((bs, nk, nh, hd, nq, np))
}

/// [`ms_deform_attn`] composed from candle ops (any device), gathering `chunk` points per step.
pub fn ms_deform_attn_composed(value: &Tensor, spatial_shapes: &[(usize, usize)], sampling_locations: &Tensor, attention_weights: &Tensor, chunk: usize) -> Result<Tensor> {
    const OP: &str = "ms_deform_attn";
    let (bs, nk, nh, hd, nq, np) = check(value, spatial_shapes, sampling_locations, attention_weights)?;
    let dev = value.device();
    let table = value.reshape((bs * nk * nh, hd))?;
    let rows = bs * nk * nh;
    // Pixel coordinates in f32 (f64) whatever the value's dtype (crate::sampling's module doc).
    let locations = to_coords(sampling_locations)?;
    let idx_dt = index_dtype(rows, locations.dtype());
    let mut out: Option<Tensor> = None;
    let mut start = 0usize;
    for (l, &(h, w)) in spatial_shapes.iter().enumerate() {
        let loc = locations.narrow(3, l, 1)?; // (bs, nq, nh, 1, np, 2)
        let x = loc.narrow(5, 0, 1)?.flatten_all()?.affine(w as f64, -0.5)?;
        let y = loc.narrow(5, 1, 1)?.flatten_all()?.affine(h as f64, -0.5)?;
        let aw = attention_weights.narrow(3, l, 1)?.flatten_all()?;
        // base row of point (b, q, head, p): (b * nk + start) * nh + head
        let bb: Vec<f64> = (0..bs).map(|b| ((b * nk + start) * nh) as f64).collect();
        let hh: Vec<f64> = (0..nh).map(|i| i as f64).collect();
        let bb = Tensor::from_vec(bb, (bs, 1, 1, 1), dev)?.to_dtype(idx_dt)?;
        let hh = Tensor::from_vec(hh, (1, 1, nh, 1), dev)?.to_dtype(idx_dt)?;
        let base = bb.broadcast_add(&hh)?.broadcast_as((bs, nq, nh, np))?.flatten_all()?;
        let s = gather_bilinear(&table, &x, &y, &base, MapGeom { h, w, row_stride: nh }, OutOfBounds::Zeros, Some(&aw), chunk)?;
        let s = s.reshape((bs, nq, nh, np, hd))?.sum(3)?;
        out = Some(match out {
            None => s,
            Some(o) => (o + s)?,
        });
        start += h * w;
    }
    match out {
        Some(o) => Ok(o.reshape((bs, nq, nh * hd))?),
        None => Err(shape_err(OP, "spatial_shapes", "at least one level", &[])),
    }
}
