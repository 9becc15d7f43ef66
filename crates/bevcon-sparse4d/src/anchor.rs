//! Anchors: the anchor encoder (`SparseBox3DEncoder`), the keypoints of an anchor
//! (`SparseBox3DKeyPointsGenerator`), their projection into the cameras, anchors of ground-truth
//! boxes, and the anchors' order against the heads' box code.
//!
//! An anchor is `[x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, vz]` in the BEV frame
//! (gravity centre). bevcon's boxes follow the devkit: the yaw is the heading of the box's x
//! axis, along which the box has its length `l`, `w` across it. A keypoint's fixed scale
//! `[s_x, s_y, s_z]` is therefore a fraction of `[l, w, h]` (the reference's mmdet3d-0.17 boxes
//! put `w` on their rotated x axis, whose yaw differs from the devkit's by the same quarter turn).

use bevcon_core::rig::RigTensors;
use bevcon_core::targets::BoxTargets;
use bevcon_layers::nn::{Linear, LinearInit};
use bevcon_layers::norm::LayerNorm;
use bevcon_layers::ops::relu;
use candle_core::{DType, Tensor, D};
use candle_nn::VarBuilder;

use crate::config::{ANCHOR_SIZE, CODE_FROM_ANCHOR};
use crate::error::{check_dims, Result};

/// `(Linear, ReLU, LN) x 2` (the reference's `linear_relu_ln(C, 1, 2, in)`): names `0`, `2`, `3`,
/// `5`.
#[derive(Debug, Clone)]
pub struct LinearReluLn2 {
    fc0: Linear,
    ln2: LayerNorm,
    fc3: Linear,
    ln5: LayerNorm,
}

impl LinearReluLn2 {
    /// `in_dim` -> `dims` -> `dims`, PyTorch-default linears.
    pub fn new(in_dim: usize, dims: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc0: Linear::new(in_dim, dims, LinearInit::Torch, vb.pp("0"))?,
            ln2: LayerNorm::new(dims, 1e-5, vb.pp("2"))?,
            fc3: Linear::new(dims, dims, LinearInit::Torch, vb.pp("3"))?,
            ln5: LayerNorm::new(dims, 1e-5, vb.pp("5"))?,
        })
    }
    /// `[..., in]` -> `[..., dims]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.ln2.forward(&relu(&self.fc0.forward(x)?)?)?;
        Ok(self.ln5.forward(&relu(&self.fc3.forward(&x)?)?)?)
    }
}

/// The anchor encoder: position (3), size (3), yaw (2) and velocity (3) embedded by separate
/// `(Linear, ReLU, LN) x 2` MLPs, summed, then an output MLP. Names `pos_fc`, `size_fc`,
/// `yaw_fc`, `vel_fc`, `output_fc`.
#[derive(Debug, Clone)]
pub struct AnchorEncoder {
    pos_fc: LinearReluLn2,
    size_fc: LinearReluLn2,
    yaw_fc: LinearReluLn2,
    vel_fc: LinearReluLn2,
    output_fc: LinearReluLn2,
    dims: usize,
}

impl AnchorEncoder {
    /// Builds it from `vb` = `head.anchor_encoder`.
    pub fn new(dims: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            pos_fc: LinearReluLn2::new(3, dims, vb.pp("pos_fc"))?,
            size_fc: LinearReluLn2::new(3, dims, vb.pp("size_fc"))?,
            yaw_fc: LinearReluLn2::new(2, dims, vb.pp("yaw_fc"))?,
            vel_fc: LinearReluLn2::new(3, dims, vb.pp("vel_fc"))?,
            output_fc: LinearReluLn2::new(dims, dims, vb.pp("output_fc"))?,
            dims,
        })
    }

    /// `anchor`: `[B, A, 11]` (any float dtype: f32 geometry in a bf16 / f16 model) -> `[B, A, C]`
    /// in the encoder's dtype (the anchor is cast to it here, where it enters the network).
    pub fn forward(&self, anchor: &Tensor) -> Result<Tensor> {
        let (b, a, _) = anchor.dims3()?;
        check_dims(anchor, "AnchorEncoder anchor", &[b, a, ANCHOR_SIZE])?;
        let anchor = &anchor.to_dtype(self.pos_fc.fc0.weight().dtype())?;
        let part = |s: usize, n: usize| anchor.narrow(D::Minus1, s, n);
        let x = (self.pos_fc.forward(&part(0, 3)?)? + self.size_fc.forward(&part(3, 3)?)?)?;
        let x = (x + self.yaw_fc.forward(&part(6, 2)?)?)?;
        let x = (x + self.vel_fc.forward(&part(8, 3)?)?)?;
        let out = self.output_fc.forward(&x)?;
        check_dims(&out, "AnchorEncoder output", &[b, a, self.dims])?;
        Ok(out)
    }
}

/// Keypoints of anchors: `scale` `[B, A, P, 3]` fractions of `[l, w, h]` in the box frame,
/// rotated by the yaw (sin, cos of the anchor) and moved to the centre. `anchor`: `[B, A, 11]`.
/// Returns `[B, A, P, 3]` BEV-frame points. Differentiable in both.
pub fn keypoints(anchor: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let (b, a, _) = anchor.dims3()?;
    check_dims(anchor, "keypoints anchor", &[b, a, ANCHOR_SIZE])?;
    let p = scale.dim(2)?;
    check_dims(scale, "keypoints scale", &[b, a, p, 3])?;
    let size = anchor.narrow(D::Minus1, 3, 3)?.exp()?; // [B, A, 3] = w, l, h
    let (w, l, h) = (size.narrow(2, 0, 1)?, size.narrow(2, 1, 1)?, size.narrow(2, 2, 1)?);
    let lwh = Tensor::cat(&[&l, &w, &h], D::Minus1)?.unsqueeze(2)?; // [B, A, 1, 3]
    let local = scale.broadcast_mul(&lwh)?;
    let (lx, ly, lz) = (local.narrow(3, 0, 1)?, local.narrow(3, 1, 1)?, local.narrow(3, 2, 1)?);
    let sin = anchor.narrow(D::Minus1, 6, 1)?.unsqueeze(2)?; // [B, A, 1, 1]
    let cos = anchor.narrow(D::Minus1, 7, 1)?.unsqueeze(2)?;
    let x = (lx.broadcast_mul(&cos)? - ly.broadcast_mul(&sin)?)?;
    let y = (lx.broadcast_mul(&sin)? + ly.broadcast_mul(&cos)?)?;
    let centre = anchor.narrow(D::Minus1, 0, 3)?.unsqueeze(2)?; // [B, A, 1, 3]
    Ok(Tensor::cat(&[&x, &y, &lz], D::Minus1)?.broadcast_add(&centre)?)
}

/// The fixed keypoint scales `[P_f, 3]` as a `[B, A, P_f, 3]` tensor.
pub fn fixed_scale(fix: &[[f64; 3]], b: usize, a: usize, dtype: DType, dev: &candle_core::Device) -> Result<Tensor> {
    let v: Vec<f32> = fix.iter().flat_map(|r| r.iter().map(|&x| x as f32)).collect();
    Ok(Tensor::from_vec(v, (1, 1, fix.len(), 3), dev)?.to_dtype(dtype)?.broadcast_as((b, a, fix.len(), 3))?.contiguous()?)
}

/// Projects BEV-frame points `[B, K, 3]` into every camera of the rig: `[B, K, N, 2]`
/// normalised image coordinates `(u / W, v / H)` of the network input, the depth clamped to at
/// least 1e-5 before the division (points behind a camera land far outside the image, as the
/// reference). Differentiable in the points.
pub fn project_points(points: &Tensor, rig: &RigTensors) -> Result<Tensor> {
    let (b, k, _) = points.dims3()?;
    check_dims(points, "project_points points", &[b, k, 3])?;
    let (rb, n) = rig.check()?;
    check_dims(points, "project_points points (batch of the rig)", &[rb, k, 3])?;
    let ones = Tensor::ones((b, k, 1), points.dtype(), points.device())?;
    let hom = Tensor::cat(&[points, &ones], D::Minus1)?; // [B, K, 4]
    let m = rig.bev_to_img.to_dtype(points.dtype())?; // [B, N, 4, 4]
    // [B, N, K, 4] = hom [B, 1, K, 4] x m^T [B, N, 4, 4]
    let hom = hom.unsqueeze(1)?.broadcast_as((b, n, k, 4))?.contiguous()?;
    let cam = hom.matmul(&m.transpose(2, 3)?.contiguous()?)?;
    let d = cam.narrow(3, 2, 1)?.clamp(1e-5, f64::INFINITY)?;
    let uv = cam.narrow(3, 0, 2)?.broadcast_div(&d)?; // [B, N, K, 2] pixels
    let (h, w) = rig.image_hw;
    let wh = Tensor::from_vec(vec![1.0 / w as f32, 1.0 / h as f32], (1, 1, 1, 2), points.device())?.to_dtype(points.dtype())?;
    Ok(uv.broadcast_mul(&wh)?.transpose(1, 2)?.contiguous()?) // [B, K, N, 2]
}

/// The anchors of one sample's ground-truth boxes: `[1, n, 11]` (velocity z 0; unknown
/// velocities 0), on the device and dtype of `like`.
pub fn anchors_of_targets(t: &BoxTargets, like: &Tensor) -> Result<Tensor> {
    t.check()?;
    let n = t.len();
    let rows: Vec<Vec<f32>> = if n == 0 { Vec::new() } else { t.boxes.to_dtype(DType::F32)?.to_vec2()? };
    let mut v = Vec::with_capacity(n * ANCHOR_SIZE);
    for r in &rows {
        let lg = |x: f32| x.max(1e-3).ln();
        v.extend_from_slice(&[r[0], r[1], r[2], lg(r[3]), lg(r[4]), lg(r[5]), r[6].sin(), r[6].cos(), r[7], r[8], 0.0]);
    }
    Ok(Tensor::from_vec(v, (1, n, ANCHOR_SIZE), like.device())?.to_dtype(like.dtype())?)
}

/// Anchors `[B, A, 11]` -> the heads' box code `[B, A, 10]` (`[x, y, log w, log l, z, log h,
/// sin, cos, vx, vy]`; vz dropped).
pub fn anchor_to_code(anchor: &Tensor) -> Result<Tensor> {
    let (b, a, _) = anchor.dims3()?;
    check_dims(anchor, "anchor_to_code anchor", &[b, a, ANCHOR_SIZE])?;
    let idx: Vec<u32> = CODE_FROM_ANCHOR.iter().map(|&i| i as u32).collect();
    let idx = Tensor::from_vec(idx, CODE_FROM_ANCHOR.len(), anchor.device())?;
    Ok(anchor.index_select(&idx, 2)?)
}

/// The fallback initial anchors: `n` centres on a regular grid over `[x_min, y_min, x_max,
/// y_max]` (`ceil(sqrt(n))` columns, row-major, cell centres), z 0, sizes 1 m, yaw 0, no velocity.
pub fn grid_anchors(n: usize, range: [f64; 4]) -> Vec<[f32; ANCHOR_SIZE]> {
    let cols = (n as f64).sqrt().ceil().max(1.0) as usize;
    let rows = n.div_ceil(cols).max(1);
    let (dx, dy) = ((range[2] - range[0]) / cols as f64, (range[3] - range[1]) / rows as f64);
    (0..n)
        .map(|i| {
            let (r, c) = (i / cols, i % cols);
            let x = range[0] + (c as f64 + 0.5) * dx;
            let y = range[1] + (r as f64 + 0.5) * dy;
            [x as f32, y as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
        })
        .collect()
}

/// The boxes of `t` whose centre lies within `range` metres of the ego in xy (all of them when
/// `range` is `None`), in their order.
pub fn within_range(t: &BoxTargets, range: Option<f64>) -> Result<BoxTargets> {
    t.check()?;
    let Some(r) = range else { return Ok(t.clone()) };
    if t.is_empty() {
        return Ok(t.clone());
    }
    let rows: Vec<Vec<f32>> = t.boxes.to_dtype(DType::F32)?.to_vec2()?;
    let keep: Vec<usize> = rows.iter().enumerate().filter(|(_, b)| (b[0] as f64).hypot(b[1] as f64) <= r).map(|(i, _)| i).collect();
    if keep.len() == t.len() {
        return Ok(t.clone());
    }
    let idx = Tensor::from_vec(keep.iter().map(|&i| i as u32).collect::<Vec<_>>(), keep.len(), t.boxes.device())?;
    Ok(BoxTargets {
        boxes: if keep.is_empty() { Tensor::zeros((0, 9), t.boxes.dtype(), t.boxes.device())? } else { t.boxes.index_select(&idx, 0)? },
        labels: keep.iter().map(|&i| t.labels[i]).collect(),
        velocity_valid: keep.iter().map(|&i| t.velocity_valid[i]).collect(),
        instance_ids: keep.iter().map(|&i| t.instance_ids[i]).collect(),
    })
}

/// `anchor` `[1, m, 11]` padded to `[1, m_max, 11]` with neutral rows (centre 0, unit size,
/// yaw 0, no velocity): the filler of batches whose samples have different box counts (its rows
/// are dropped or weighted zero by the caller).
pub fn pad_anchors(anchor: &Tensor, m_max: usize) -> Result<Tensor> {
    let m = anchor.dim(1)?;
    check_dims(anchor, "pad_anchors anchor", &[1, m, ANCHOR_SIZE])?;
    if m >= m_max {
        return Ok(anchor.clone());
    }
    let mut row = [0f32; ANCHOR_SIZE];
    row[7] = 1.0;
    let v: Vec<f32> = (0..m_max - m).flat_map(|_| row).collect();
    let pad = Tensor::from_vec(v, (1, m_max - m, ANCHOR_SIZE), anchor.device())?.to_dtype(anchor.dtype())?;
    Ok(Tensor::cat(&[anchor, &pad], 1)?)
}
