//! Modulated deformable convolution v2 (mmcv `ModulatedDeformConv2dPack` semantics): offsets and
//! mask from a regular conv (`conv_offset`), mask through a sigmoid, bilinear sampling with zero
//! padding, then an im2col matmul. Equals `torchvision.ops.deform_conv2d(x, offset, weight, bias,
//! stride, padding, dilation, mask)` given the same offsets and mask.

use candle_core::{DType, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::conv::{Conv2d, Conv2dConfig};
use crate::error::{check_rank, config_err, shape_err, Result};
use crate::sampling::{coord_dtype, gather_bilinear, index_dtype, to_coords, MapGeom, OutOfBounds, DEFAULT_CHUNK};

/// DCNv2 configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeformConvConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Kernel size k. Default 3.
    #[serde(default = "three")]
    pub kernel: usize,
    /// Stride. Default 1.
    #[serde(default = "one")]
    pub stride: usize,
    /// Padding. Default 1.
    #[serde(default = "one")]
    pub padding: usize,
    /// Dilation. Default 1.
    #[serde(default = "one")]
    pub dilation: usize,
    /// Deformable groups (channels split into groups with their own offsets). Default 1.
    #[serde(default = "one")]
    pub deform_groups: usize,
    /// Bias on the main conv. Default false (as in ResNet).
    #[serde(default)]
    pub bias: bool,
}

fn one() -> usize {
    1
}
fn three() -> usize {
    3
}

/// `deform_conv2d` given explicit offsets and mask.
///
/// - `x`: (N, C, H, W); `weight`: (Cout, C, k, k); `bias`: (Cout).
/// - `offset`: (N, 2 * dg * k * k, Ho, Wo), pairs (dy, dx) per deformable group and kernel tap
///   (tap index i * k + j), group-major.
/// - `mask`: (N, dg * k * k, Ho, Wo) (already sigmoid-ed).
///
/// Output: (N, Cout, Ho, Wo). Differentiable in all inputs.
/// On the CPU (f32 / f64, H and W > 1) the sampling runs through the fused `grid_sample` kernel;
/// otherwise through the composed [`gather_bilinear`] ([`deform_conv2d_composed`]).
#[allow(clippy::too_many_arguments)]
pub fn deform_conv2d(x: &Tensor, offset: &Tensor, mask: &Tensor, weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize, dilation: usize) -> Result<Tensor> {
    let fused = x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) && x.rank() == 4 && x.dims()[2] > 1 && x.dims()[3] > 1;
    deform_conv2d_impl(x, offset, mask, weight, bias, (stride, padding, dilation), fused)
}

/// [`deform_conv2d`] with the sampling composed from candle ops (any device).
#[allow(clippy::too_many_arguments)]
pub fn deform_conv2d_composed(x: &Tensor, offset: &Tensor, mask: &Tensor, weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize, dilation: usize) -> Result<Tensor> {
    deform_conv2d_impl(x, offset, mask, weight, bias, (stride, padding, dilation), false)
}

fn deform_conv2d_impl(x: &Tensor, offset: &Tensor, mask: &Tensor, weight: &Tensor, bias: Option<&Tensor>, spd: (usize, usize, usize), fused: bool) -> Result<Tensor> {
    const OP: &str = "deform_conv2d";
    let (stride, padding, dilation) = spd;
    let d = check_rank(OP, "x", x, 4, "(N, C, H, W)")?;
    let (n, c, h, w) = (d[0], d[1], d[2], d[3]);
    let wd = check_rank(OP, "weight", weight, 4, "(Cout, C, k, k)")?;
    let (cout, k) = (wd[0], wd[2]);
    if wd[1] != c || wd[3] != k {
        return Err(shape_err(OP, "weight", format!("(Cout, {c}, k, k)"), wd));
    }
    let kk = k * k;
    let ext = dilation * (k - 1) + 1;
    if h + 2 * padding < ext || w + 2 * padding < ext {
        return Err(shape_err(OP, "x", format!("H + 2p >= {ext}"), d));
    }
    let ho = (h + 2 * padding - ext) / stride + 1;
    let wo = (w + 2 * padding - ext) / stride + 1;
    let od = check_rank(OP, "offset", offset, 4, "(N, 2 dg k k, Ho, Wo)")?;
    if od[0] != n || od[1] % (2 * kk) != 0 || od[2] != ho || od[3] != wo {
        return Err(shape_err(OP, "offset", format!("({n}, 2 * dg * {kk}, {ho}, {wo})"), od));
    }
    let dg = od[1] / (2 * kk);
    if dg == 0 || c % dg != 0 || mask.dims() != [n, dg * kk, ho, wo] {
        return Err(shape_err(OP, "mask", format!("({n}, {}, {ho}, {wo}) and C divisible by dg", dg * kk), mask.dims()));
    }
    let dev = x.device();
    let dt = x.dtype();
    // Base sampling positions per (tap, ho, wo).
    let mut by = Vec::with_capacity(kk * ho * wo);
    let mut bx = Vec::with_capacity(kk * ho * wo);
    for i in 0..k {
        for j in 0..k {
            for oy in 0..ho {
                for ox in 0..wo {
                    by.push((oy * stride + i * dilation) as f64 - padding as f64);
                    bx.push((ox * stride + j * dilation) as f64 - padding as f64);
                }
            }
        }
    }
    // Sampling positions in f32 (f64) whatever x's dtype (crate::sampling's module doc).
    let cdt = coord_dtype(dt);
    let by = Tensor::from_vec(by, (1, kk, ho, wo), dev)?.to_dtype(cdt)?;
    let bx = Tensor::from_vec(bx, (1, kk, ho, wo), dev)?.to_dtype(cdt)?;
    let off = to_coords(offset)?.reshape((n, dg, kk, 2, ho, wo))?;
    let cg = c / dg;
    let rows = n * h * w;
    let idx_dt = index_dtype(rows, cdt);
    let base: Vec<f64> = (0..n).map(|b| (b * h * w) as f64).collect();
    let base = Tensor::from_vec(base, (n, 1, 1, 1), dev)?.to_dtype(idx_dt)?.broadcast_as((n, kk, ho, wo))?.flatten_all()?;
    if fused {
        // grid_sample(align_corners=true) reads pixel p at normalised 2 p / (size - 1) - 1.
        let (sx, sy) = (2.0 / (w as f64 - 1.0), 2.0 / (h as f64 - 1.0));
        let mut cols = Vec::with_capacity(dg);
        for g in 0..dg {
            let dy = off.narrow(1, g, 1)?.narrow(3, 0, 1)?.reshape((n, kk, ho, wo))?;
            let dx = off.narrow(1, g, 1)?.narrow(3, 1, 1)?.reshape((n, kk, ho, wo))?;
            let gy = by.broadcast_add(&dy)?.affine(sy, -1.0)?;
            let gx = bx.broadcast_add(&dx)?.affine(sx, -1.0)?;
            let grid = Tensor::stack(&[gx, gy], 4)?.reshape((n, kk * ho, wo, 2))?;
            let s = crate::sampling::grid_sample(&x.narrow(1, g * cg, cg)?, &grid, true)?; // (N, cg, kk Ho, Wo)
            let m = mask.narrow(1, g * kk, kk)?.unsqueeze(1)?; // (N, 1, kk, Ho, Wo)
            cols.push(s.reshape((n, cg, kk, ho, wo))?.broadcast_mul(&m)?);
        }
        let cols = if dg == 1 { cols.remove(0) } else { Tensor::cat(&cols, 1)? }; // (N, C, kk, Ho, Wo)
        let cols = cols.permute((0, 3, 4, 1, 2))?.reshape((n * ho * wo, c * kk))?;
        return finish(&cols, weight, bias, (n, ho, wo, cout, c * kk));
    }
    let xt = x.permute((0, 2, 3, 1))?; // (N, H, W, C)
    let mut cols = Vec::with_capacity(dg);
    for g in 0..dg {
        let dy = off.narrow(1, g, 1)?.narrow(3, 0, 1)?.reshape((n, kk, ho, wo))?;
        let dx = off.narrow(1, g, 1)?.narrow(3, 1, 1)?.reshape((n, kk, ho, wo))?;
        let y = by.broadcast_add(&dy)?.flatten_all()?;
        let xx = bx.broadcast_add(&dx)?.flatten_all()?;
        let m = mask.narrow(1, g * kk, kk)?.flatten_all()?;
        let table = xt.narrow(3, g * cg, cg)?.contiguous()?.reshape((rows, cg))?;
        let s = gather_bilinear(&table, &xx, &y, &base, MapGeom { h, w, row_stride: 1 }, OutOfBounds::Zeros, Some(&m), DEFAULT_CHUNK)?;
        cols.push(s.reshape((n, kk, ho, wo, cg))?);
    }
    let cols = if dg == 1 { cols.remove(0) } else { Tensor::cat(&cols, 4)? }; // (N, kk, Ho, Wo, C)
    let cols = cols.permute((0, 2, 3, 4, 1))?.reshape((n * ho * wo, c * kk))?;
    finish(&cols, weight, bias, (n, ho, wo, cout, c * kk))
}

/// cols (N Ho Wo, C kk) x weight (Cout, C kk)^T + bias -> (N, Cout, Ho, Wo).
fn finish(cols: &Tensor, weight: &Tensor, bias: Option<&Tensor>, d: (usize, usize, usize, usize, usize)) -> Result<Tensor> {
    let (n, ho, wo, cout, ck) = d;
    let wm = weight.reshape((cout, ck))?;
    let y = cols.matmul(&wm.t()?)?; // (N Ho Wo, Cout)
    let y = match bias {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    Ok(y.reshape((n, ho, wo, cout))?.permute((0, 3, 1, 2))?.contiguous()?)
}

/// DCNv2 layer with mmcv's parameter names: `weight`, optional `bias`, and `conv_offset.weight`,
/// `conv_offset.bias` (zero-initialised, so a fresh layer is a plain conv).
#[derive(Debug, Clone)]
pub struct ModulatedDeformConv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    conv_offset: Conv2d,
    cfg: DeformConvConfig,
    frozen: bool,
}

impl ModulatedDeformConv2d {
    /// Builds the layer from `vb`.
    pub fn new(cfg: DeformConvConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.deform_groups == 0 || cfg.in_channels % cfg.deform_groups != 0 || cfg.kernel == 0 {
            return Err(config_err("DeformConvConfig", format!("{cfg:?}")));
        }
        let k = cfg.kernel;
        let weight = vb.get_with_hints((cfg.out_channels, cfg.in_channels, k, k), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
        let bias = if cfg.bias { Some(vb.get_with_hints(cfg.out_channels, "bias", Init::Const(0.0))?) } else { None };
        let oc = Conv2dConfig { in_channels: cfg.in_channels, out_channels: cfg.deform_groups * 3 * k * k, kernel: k, stride: cfg.stride, padding: cfg.padding, dilation: cfg.dilation, groups: 1, bias: true };
        let ovb = vb.pp("conv_offset");
        // Register the offset conv zero-initialised (mmcv `init_offset`) before `Conv2d::new`
        // asks for the same names with its default initialiser (a VarMap returns the existing
        // vars; a weight file supplies them either way).
        ovb.get_with_hints((oc.out_channels, oc.in_channels, k, k), "weight", Init::Const(0.0))?;
        ovb.get_with_hints(oc.out_channels, "bias", Init::Const(0.0))?;
        let conv_offset = Conv2d::new(oc, ovb)?;
        Ok(Self { weight, bias, conv_offset, cfg, frozen: false })
    }
    /// The configuration.
    pub fn config(&self) -> &DeformConvConfig {
        &self.cfg
    }
    /// Stops gradients to all parameters.
    pub fn set_frozen(&mut self, frozen: bool) {
        self.frozen = frozen;
        self.conv_offset.set_frozen(frozen);
    }
    /// `x`: (N, in_channels, H, W) -> (N, out_channels, Ho, Wo).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let d = x.dims();
        if d.len() != 4 || d[1] != self.cfg.in_channels {
            return Err(shape_err("ModulatedDeformConv2d", "x", format!("(N, {}, H, W)", self.cfg.in_channels), d));
        }
        let out = self.conv_offset.forward(x)?;
        let kk = self.cfg.kernel * self.cfg.kernel * self.cfg.deform_groups;
        // chunk(3): o1, o2, mask; offset = cat(o1, o2)
        let offset = out.narrow(1, 0, 2 * kk)?;
        let mask = candle_nn::ops::sigmoid(&out.narrow(1, 2 * kk, kk)?)?;
        let (w, b) = if self.frozen { (self.weight.detach(), self.bias.as_ref().map(|b| b.detach())) } else { (self.weight.clone(), self.bias.clone()) };
        deform_conv2d(x, &offset.contiguous()?, &mask.contiguous()?, &w, b.as_ref(), self.cfg.stride, self.cfg.padding, self.cfg.dilation)
    }
}
