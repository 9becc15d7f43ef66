//! RoI Align: axis-aligned (equal to `torchvision.ops.roi_align`) and rotated (mmcv
//! `RoIAlignRotated` semantics), over any NCHW map (image features or BEV maps: the map's
//! metric-to-cell transform goes into `spatial_scale` and the box coordinates).
//!
//! Differentiable in the features and in the box coordinates (the adaptive sampling grid size is
//! a detached, per-box integer, as in the references).

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{check_rank, config_err, shape_err, Result};
use crate::sampling::{coord_dtype, gather_bilinear, index_dtype, to_coords, MapGeom, OutOfBounds, DEFAULT_CHUNK};

/// RoI Align parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoiAlignConfig {
    /// Output (height, width). Default (7, 7).
    #[serde(default = "default_output")]
    pub output_size: (usize, usize),
    /// Multiplier from box coordinates to feature cells. Default 1.0.
    #[serde(default = "default_scale")]
    pub spatial_scale: f64,
    /// Samples per bin along each axis; <= 0 means adaptive `ceil(roi_size / output_size)`.
    /// Default 2 (the BEVCon instance pooling default; torchvision's own default is -1).
    #[serde(default = "default_sr")]
    pub sampling_ratio: i32,
    /// Pixel-centre alignment (shift by -0.5). Default true.
    #[serde(default = "default_true")]
    pub aligned: bool,
    /// Rotated only: angles are clockwise (mmcv `clockwise`). Default false.
    #[serde(default)]
    pub clockwise: bool,
}

fn default_output() -> (usize, usize) {
    (7, 7)
}
fn default_scale() -> f64 {
    1.0
}
fn default_sr() -> i32 {
    2
}
fn default_true() -> bool {
    true
}

impl Default for RoiAlignConfig {
    fn default() -> Self {
        Self { output_size: default_output(), spatial_scale: 1.0, sampling_ratio: 2, aligned: true, clockwise: false }
    }
}

/// Axis-aligned RoI Align, equal to `torchvision.ops.roi_align(input, rois, output_size,
/// spatial_scale, sampling_ratio, aligned)`.
///
/// `input`: (N, C, H, W); `rois`: (R, 5) rows `[batch_index, x1, y1, x2, y2]`.
/// Output: (R, C, ph, pw). On the CPU with boxes that need no gradient this runs the fused
/// kernel of [`crate::cpu_kernels`] (gradient to `input` only); otherwise
/// [`roi_align_composed`].
pub fn roi_align(input: &Tensor, rois: &Tensor, cfg: &RoiAlignConfig) -> Result<Tensor> {
    roi_align_impl(input, rois, cfg, use_fused(input, rois))
}

/// [`roi_align`] always through the composed candle ops (any device; also differentiable in the
/// box coordinates).
pub fn roi_align_composed(input: &Tensor, rois: &Tensor, cfg: &RoiAlignConfig) -> Result<Tensor> {
    roi_align_impl(input, rois, cfg, false)
}

fn roi_align_impl(input: &Tensor, rois: &Tensor, cfg: &RoiAlignConfig, fused: bool) -> Result<Tensor> {
    const OP: &str = "roi_align";
    let d = check_rank(OP, "input", input, 4, "(N, C, H, W)")?;
    let rd = check_rank(OP, "rois", rois, 2, "(R, 5)")?;
    if rd[1] != 5 {
        return Err(shape_err(OP, "rois", "(R, 5) = [batch, x1, y1, x2, y2]", rd));
    }
    let off = if cfg.aligned { 0.5 } else { 0.0 };
    let s = cfg.spatial_scale;
    let x1 = rois.narrow(1, 1, 1)?.affine(s, -off)?;
    let y1 = rois.narrow(1, 2, 1)?.affine(s, -off)?;
    let x2 = rois.narrow(1, 3, 1)?.affine(s, -off)?;
    let y2 = rois.narrow(1, 4, 1)?.affine(s, -off)?;
    let mut rw = x2.sub(&x1)?;
    let mut rh = y2.sub(&y1)?;
    if !cfg.aligned {
        rw = rw.maximum(1.0)?;
        rh = rh.maximum(1.0)?;
    }
    let geo = BoxGeom { batch: rois.narrow(1, 0, 1)?, start_x: x1, start_y: y1, rw, rh, rot: None };
    pool(OP, input, d, &geo, cfg, fused)
}

/// Rotated RoI Align (mmcv `RoIAlignRotated` semantics).
///
/// `input`: (N, C, H, W); `rois`: (R, 6) rows `[batch_index, cx, cy, w, h, angle]` (radians,
/// counter-clockwise in the (x, y) frame of the map unless `cfg.clockwise`).
/// Output: (R, C, ph, pw); bin (i, j) covers the box frame's row i (along h) and column j (along
/// w). At angle 0 it equals [`roi_align`] of the enclosing axis-aligned box (same `aligned`).
pub fn roi_align_rotated(input: &Tensor, rois: &Tensor, cfg: &RoiAlignConfig) -> Result<Tensor> {
    roi_align_rotated_impl(input, rois, cfg, use_fused(input, rois))
}

/// [`roi_align_rotated`] always through the composed candle ops (any device; also
/// differentiable in the box parameters).
pub fn roi_align_rotated_composed(input: &Tensor, rois: &Tensor, cfg: &RoiAlignConfig) -> Result<Tensor> {
    roi_align_rotated_impl(input, rois, cfg, false)
}

fn roi_align_rotated_impl(input: &Tensor, rois: &Tensor, cfg: &RoiAlignConfig, fused: bool) -> Result<Tensor> {
    const OP: &str = "roi_align_rotated";
    let d = check_rank(OP, "input", input, 4, "(N, C, H, W)")?;
    let rd = check_rank(OP, "rois", rois, 2, "(R, 6)")?;
    if rd[1] != 6 {
        return Err(shape_err(OP, "rois", "(R, 6) = [batch, cx, cy, w, h, angle]", rd));
    }
    let off = if cfg.aligned { 0.5 } else { 0.0 };
    let s = cfg.spatial_scale;
    let cx = rois.narrow(1, 1, 1)?.affine(s, -off)?;
    let cy = rois.narrow(1, 2, 1)?.affine(s, -off)?;
    let mut rw = rois.narrow(1, 3, 1)?.affine(s, 0.0)?;
    let mut rh = rois.narrow(1, 4, 1)?.affine(s, 0.0)?;
    let mut th = rois.narrow(1, 5, 1)?;
    if cfg.clockwise {
        th = th.neg()?;
    }
    if !cfg.aligned {
        rw = rw.maximum(1.0)?;
        rh = rh.maximum(1.0)?;
    }
    let start_x = rw.affine(-0.5, 0.0)?;
    let start_y = rh.affine(-0.5, 0.0)?;
    let geo = BoxGeom { batch: rois.narrow(1, 0, 1)?, start_x, start_y, rw, rh, rot: Some((cx, cy, th.cos()?, th.sin()?)) };
    pool(OP, input, d, &geo, cfg, fused)
}

/// Per-box sampling geometry, all (R, 1).
struct BoxGeom {
    batch: Tensor,
    start_x: Tensor,
    start_y: Tensor,
    rw: Tensor,
    rh: Tensor,
    /// (cx, cy, cos, sin) for rotated boxes: the sample (xx, yy) of the box frame maps to
    /// `x = xx cos - yy sin + cx`, `y = yy cos + xx sin + cy`.
    rot: Option<(Tensor, Tensor, Tensor, Tensor)>,
}

/// The fused CPU kernel runs when the input is an f32/f64 CPU tensor and the boxes need no
/// gradient (it differentiates the features only, as torchvision); otherwise the composed path.
fn use_fused(input: &Tensor, rois: &Tensor) -> bool {
    input.device().is_cpu() && matches!(input.dtype(), DType::F32 | DType::F64) && !rois.track_op()
}

fn col(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.detach().to_dtype(DType::F64)?.flatten_all()?.to_vec1()?)
}

fn pool(op: &'static str, input: &Tensor, d: &[usize], geo: &BoxGeom, cfg: &RoiAlignConfig, fused: bool) -> Result<Tensor> {
    let (n, c, h, w) = (d[0], d[1], d[2], d[3]);
    let (ph, pw) = cfg.output_size;
    if ph == 0 || pw == 0 {
        return Err(config_err("RoiAlignConfig", "output_size must be positive"));
    }
    let r = geo.batch.dim(0)?;
    let dev = input.device();
    let dt = input.dtype();
    if r == 0 {
        return Ok(Tensor::zeros((0, c, ph, pw), dt, dev)?);
    }
    // Grid size per box (host, detached): fixed or adaptive ceil(roi / pooled) in the input dtype.
    let grids: Vec<(usize, usize)> = if cfg.sampling_ratio > 0 {
        vec![(cfg.sampling_ratio as usize, cfg.sampling_ratio as usize); r]
    } else {
        let rh: Vec<f64> = geo.rh.detach().to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
        let rw: Vec<f64> = geo.rw.detach().to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
        let f32 = dt != DType::F64;
        let cl = |v: f64, p: usize| -> usize {
            let q = if f32 { ((v as f32) / p as f32).ceil() as f64 } else { (v / p as f64).ceil() };
            if q > 0.0 {
                q as usize
            } else {
                0
            }
        };
        rh.iter().zip(rw.iter()).map(|(&a, &b)| (cl(a, ph), cl(b, pw))).collect()
    };
    let bidx: Vec<f64> = geo.batch.detach().to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    let mut bint = Vec::with_capacity(r);
    for &b in &bidx {
        let bi = b.round();
        if !(0.0..n as f64).contains(&bi) || (b - bi).abs() > 1e-3 {
            return Err(shape_err(op, "rois", format!("integral batch index in 0..{n} in column 0"), &[b.max(0.0) as usize]));
        }
        bint.push(bi as usize);
    }
    if fused {
        let (sx, sy, rw, rh) = (col(&geo.start_x)?, col(&geo.start_y)?, col(&geo.rw)?, col(&geo.rh)?);
        let rot = match &geo.rot {
            Some((cx, cy, cs, sn)) => Some((col(cx)?, col(cy)?, col(cs)?, col(sn)?)),
            None => None,
        };
        let geoms: Vec<crate::cpu_kernels::RoiGeom> = (0..r)
            .map(|i| crate::cpu_kernels::RoiGeom {
                batch: bint[i],
                sx: sx[i],
                sy: sy[i],
                bin_w: rw[i] / pw as f64,
                bin_h: rh[i] / ph as f64,
                gh: grids[i].0,
                gw: grids[i].1,
                rot: rot.as_ref().map(|(a, b, c, s)| (a[i], b[i], c[i], s[i])),
            })
            .collect();
        return crate::cpu_kernels::roi_align_cpu(input, &geoms, (ph, pw));
    }
    let table = input.permute((0, 2, 3, 1))?.contiguous()?.reshape((n * h * w, c))?;
    let mut groups: Vec<((usize, usize), Vec<u32>)> = Vec::new();
    for (i, g) in grids.iter().enumerate() {
        match groups.iter_mut().find(|(k, _)| k == g) {
            Some((_, v)) => v.push(i as u32),
            None => groups.push((*g, vec![i as u32])),
        }
    }
    let mut outs = Vec::new();
    let mut order = Vec::with_capacity(r);
    for ((gh, gw), ids) in &groups {
        let m = ids.len();
        order.extend_from_slice(ids);
        if *gh == 0 || *gw == 0 {
            outs.push(Tensor::zeros((m, ph, pw, c), dt, dev)?);
            continue;
        }
        let sel = Tensor::from_slice(ids, m, dev)?;
        // The sample positions in f32 (f64) whatever the features' dtype (crate::sampling's
        // module doc).
        let pick = |t: &Tensor| -> Result<Tensor> {
            let t = to_coords(t)?;
            Ok(if m == r { t } else { t.contiguous()?.index_select(&sel, 0)? })
        };
        let gdt = coord_dtype(geo.start_x.dtype());
        // Unit offsets of the samples inside the box, in bins: (p + (i + 0.5) / g).
        let ux: Vec<f64> = (0..pw).flat_map(|p| (0..*gw).map(move |i| p as f64 + (i as f64 + 0.5) / *gw as f64)).collect();
        let uy: Vec<f64> = (0..ph).flat_map(|p| (0..*gh).map(move |i| p as f64 + (i as f64 + 0.5) / *gh as f64)).collect();
        let (sx, sy) = (pw * gw, ph * gh);
        let ux = Tensor::from_vec(ux, (1, 1, sx), dev)?.to_dtype(gdt)?;
        let uy = Tensor::from_vec(uy, (1, sy, 1), dev)?.to_dtype(gdt)?;
        let bin_w = (pick(&geo.rw)? / pw as f64)?.unsqueeze(2)?; // (m,1,1)
        let bin_h = (pick(&geo.rh)? / ph as f64)?.unsqueeze(2)?;
        let xx = pick(&geo.start_x)?.unsqueeze(2)?.broadcast_add(&ux.broadcast_mul(&bin_w)?)?; // (m,1,sx)
        let yy = pick(&geo.start_y)?.unsqueeze(2)?.broadcast_add(&uy.broadcast_mul(&bin_h)?)?; // (m,sy,1)
        let shape = (m, sy, sx);
        let (x, y) = match &geo.rot {
            None => (xx.broadcast_as(shape)?.contiguous()?, yy.broadcast_as(shape)?.contiguous()?),
            Some((cx, cy, cs, sn)) => {
                let (cx, cy) = (pick(cx)?.unsqueeze(2)?, pick(cy)?.unsqueeze(2)?);
                let (cs, sn) = (pick(cs)?.unsqueeze(2)?, pick(sn)?.unsqueeze(2)?);
                let x = xx.broadcast_mul(&cs)?.broadcast_sub(&yy.broadcast_mul(&sn)?)?.broadcast_add(&cx)?;
                let y = yy.broadcast_mul(&cs)?.broadcast_add(&xx.broadcast_mul(&sn)?)?.broadcast_add(&cy)?;
                (x.broadcast_as(shape)?.contiguous()?, y.broadcast_as(shape)?.contiguous()?)
            }
        };
        let base: Vec<f64> = ids.iter().map(|&i| (bint[i as usize] * h * w) as f64).collect();
        let base = Tensor::from_vec(base, (m, 1, 1), dev)?.to_dtype(index_dtype(n * h * w, gdt))?.broadcast_as(shape)?.flatten_all()?;
        let v = gather_bilinear(&table, &x.flatten_all()?, &y.flatten_all()?, &base, MapGeom { h, w, row_stride: 1 }, OutOfBounds::RoiClamp, None, DEFAULT_CHUNK)?;
        // (m, ph, gh, pw, gw, C) -> mean over the samples of each bin.
        let v = v.reshape((m, ph, *gh, pw, *gw, c))?.sum(4)?.sum(2)?;
        outs.push((v / (gh * gw) as f64)?);
    }
    let cat = if outs.len() == 1 { outs.remove(0) } else { Tensor::cat(&outs, 0)? };
    let cat = if groups.len() == 1 {
        cat
    } else {
        let mut inv = vec![0u32; r];
        for (pos, &i) in order.iter().enumerate() {
            inv[i as usize] = pos as u32;
        }
        cat.index_select(&Tensor::from_slice(&inv, r, dev)?, 0)?
    };
    Ok(cat.permute((0, 3, 1, 2))?)
}
