//! The LSS view transform (`img_view_transformer.*`): a 1x1 depth net on the image features
//! predicts D depth logits and C context channels per feature cell; the softmax over D is the
//! depth distribution; every frustum point (u, v, d) is placed in the BEV frame from the rig
//! (undo the image augmentation, unproject with the inverse intrinsics, camera -> BEV frame with
//! the BEV augmentation folded in) and depth x context is summed into its BEV cell by voxel
//! pooling (`bevcon_layers::voxel_pool`; points outside the grid dropped).

use bevcon_core::rig::{BevGrid, RigTensors};
use bevcon_core::view::{ViewInput, ViewOutput, ViewTransform};
use bevcon_kernels::profile::timed;
use bevcon_layers::conv::{Conv2d, Conv2dConfig, ConvBnRelu};
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::ResBlock;
use bevcon_layers::ops::softmax;
use bevcon_layers::voxel_pool::{voxel_pool, VoxelGrid, VoxelPoolPlan};
use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;

use crate::bev_encoder::BevEncoder;
use crate::config::{BevDetConfig, DepthNetInput, DepthSupervisionConfig, FrustumPixels, VoxelPoolMode};
use bevcon_core::detector::{DetectorInput, LossTerms};
use bevcon_core::targets::BoxTargets;
use crate::error::{check_dims, config_err, Result};

/// Name of the depth distribution `[B, N, D, fH, fW]` in [`ViewOutput::aux`].
pub const AUX_DEPTH: &str = "bevdet.depth";
/// Name of the adjacent frames' aligned maps `[B, num_adj * C, H, W]` in [`ViewOutput::aux`]
/// (BEVDet4D; most recent first).
pub const AUX_ADJACENT: &str = "bevdet.adjacent";

/// The LSS view transform; see the module docs.
#[derive(Debug, Clone)]
pub struct LssView {
    depth_net: Conv2d,
    /// `depth_tower` (blocks > 0): logits added to the depth net's.
    depth_tower: Option<DepthTower>,
    depths: Vec<f64>,
    voxel: VoxelGrid,
    grid: BevGrid,
    channels: usize,
    in_channels: usize,
    num_adj: usize,
    frustum: FrustumPixels,
    pool: VoxelPoolMode,
    depth_input: DepthNetInput,
    ground_z: f64,
    depth_oracle: bool,
    stride: usize,
    input_hw: Option<[usize; 2]>,
    depth_bins: [f64; 3],
    depth_sup: DepthSupervisionConfig,
    /// With `contrast_layers: lss_and_bev_encoder`: the BEV encoder, run here.
    bev_encoder: Option<BevEncoder>,
}

impl LssView {
    /// Builds the view transform from `vb` = the `img_view_transformer` node (`depth_net.weight`,
    /// `depth_net.bias`: a 1x1 conv `in -> D + C`, depth logits first; `in` = the neck's channels,
    /// plus D + 1 with `depth_input: features_and_ground_depth`).
    pub fn new(cfg: &BevDetConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let depths = cfg.depths();
        let vt = &cfg.img_view_transformer;
        let voxel = cfg.voxel_grid().ok_or_else(|| config_err("grid", "invalid voxel grid"))?;
        let in_channels = cfg.img_neck.out_channels;
        let geo = match vt.depth_input {
            DepthNetInput::Features => 0,
            DepthNetInput::FeaturesAndGroundDepth => depths.len() + 1,
        };
        let depth_net = Conv2d::new(Conv2dConfig::new(in_channels + geo, depths.len() + vt.out_channels, 1, 1, 0), vb.pp("depth_net"))?;
        let depth_tower = if vt.depth_tower.is_off() {
            None
        } else {
            let width = if vt.depth_tower.channels == 0 { in_channels } else { vt.depth_tower.channels };
            Some(DepthTower::new(in_channels + geo, width, vt.depth_tower.blocks, depths.len(), vb.pp("depth_tower"))?)
        };
        Ok(Self {
            depth_net,
            depth_tower,
            depths,
            voxel,
            grid: cfg.bev_grid(),
            channels: vt.out_channels,
            in_channels,
            num_adj: cfg.num_adj,
            frustum: vt.frustum,
            pool: vt.pool,
            depth_input: vt.depth_input,
            ground_z: vt.ground_z,
            depth_oracle: vt.depth_oracle,
            stride: vt.downsample,
            input_hw: cfg.input_hw,
            depth_bins: cfg.grid.depth,
            depth_sup: cfg.depth_supervision.clone(),
            bev_encoder: None,
        })
    }

    /// The view transform that also runs the BEV encoder on concat(lifted map, adjacent maps):
    /// its layers are the lifted map, the encoder's stages and its output
    /// (`contrast_layers: lss_and_bev_encoder`).
    pub fn with_bev_encoder(mut self, encoder: BevEncoder) -> Self {
        self.bev_encoder = Some(encoder);
        self
    }

    /// The depth bins (metres).
    pub fn depths(&self) -> &[f64] {
        &self.depths
    }

    /// The grid of the lifted map.
    pub fn grid(&self) -> BevGrid {
        self.grid
    }

    /// Channels of one frame's lifted map (C x z bins).
    pub fn lifted_channels(&self) -> usize {
        self.channels * self.voxel.nz
    }

    /// The frustum's pixel coordinates along one axis of `n` feature cells on an input of
    /// `size` pixels.
    fn pixels(&self, n: usize, size: usize) -> Vec<f64> {
        match self.frustum {
            FrustumPixels::Linspace => {
                if n <= 1 {
                    vec![0.0; n]
                } else {
                    (0..n).map(|i| i as f64 * (size as f64 - 1.0) / (n as f64 - 1.0)).collect()
                }
            }
            FrustumPixels::Centres => (0..n).map(|i| (i as f64 + 0.5) * self.stride as f64 - 0.5).collect(),
        }
    }

    /// The frustum points in the BEV frame: `[B, N, D, fH, fW, 3]` (f32, on the rig's device)
    /// for features of `fh x fw` cells. Per camera, a network-input pixel (u, v) at depth d goes
    /// to `cam_to_bev * (d * K^-1 * A^-1 * (u, v, 1))` (A = `img_aug`), then through `to_cur`
    /// (`[B, 4, 4]`, an adjacent frame's BEV frame -> the current one) when given.
    pub fn geometry(&self, rig: &RigTensors, fh: usize, fw: usize, to_cur: Option<&Tensor>) -> Result<Tensor> {
        let (b, n) = rig.check()?;
        let cur = match to_cur {
            Some(t) => {
                check_dims(t, "LssView::geometry to_cur", &[b, 4, 4])?;
                Some(host_f64(t)?)
            }
            None => None,
        };
        let rays = camera_rays(rig)?;
        let (hp, wp) = rig.image_hw;
        let us = self.pixels(fw, wp);
        let vs = self.pixels(fh, hp);
        let nd = self.depths.len();
        let mut out = Vec::with_capacity(b * n * nd * fh * fw * 3);
        for bi in 0..b {
            for ci in 0..n {
                let CameraRay { m, cam_to_bev } = rays[bi * n + ci];
                let t = match &cur {
                    Some(c) => bevcon_core::rig::mat4_mul(&c[bi * 16..bi * 16 + 16], &cam_to_bev),
                    None => cam_to_bev,
                };
                for &d in &self.depths {
                    for &v in &vs {
                        for &u in &us {
                            // camera-frame point d * M (u, v, 1)
                            let p = [d * (m[0] * u + m[1] * v + m[2]), d * (m[3] * u + m[4] * v + m[5]), d * (m[6] * u + m[7] * v + m[8])];
                            for r in 0..3 {
                                out.push((t[r * 4] * p[0] + t[r * 4 + 1] * p[1] + t[r * 4 + 2] * p[2] + t[r * 4 + 3]) as f32);
                            }
                        }
                    }
                }
            }
        }
        Ok(Tensor::from_vec(out, (b, n, nd, fh, fw, 3), rig.intrinsics.device())?)
    }

    /// The ground-depth channels of `depth_input: features_and_ground_depth`: `[B * N, D + 1, fH, fW]`
    /// (f32, on the rig's device). Per feature cell (the frustum's pixel (u, v)), the ray
    /// `cam_to_bev * (d * K^-1 * A^-1 (u, v, 1))` meets the plane `z = ground_z` at
    /// `d_g = (ground_z - z_cam) / s` (`s` the ray's z per metre of depth); where `d_g > 0`,
    /// channel k is `exp(-((depth_k - d_g) / step)^2 / 2)` and channel D is 1 when `d_g` lies
    /// within the last bin plus one step; everywhere else (the ray above the horizon or parallel
    /// to the road) all D + 1 are 0.
    pub fn ground_depth_channels(&self, rig: &RigTensors, fh: usize, fw: usize) -> Result<Tensor> {
        let (b, n) = rig.check()?;
        let rays = camera_rays(rig)?;
        let (hp, wp) = rig.image_hw;
        let us = self.pixels(fw, wp);
        let vs = self.pixels(fh, hp);
        let nd = self.depths.len();
        let step = self.depth_bins[2];
        let last = self.depths.last().copied().unwrap_or(0.0);
        let plane = fh * fw;
        let mut out = vec![0f32; b * n * (nd + 1) * plane];
        for (bn, ray) in rays.iter().enumerate() {
            let (m, t) = (&ray.m, &ray.cam_to_bev);
            let block = &mut out[bn * (nd + 1) * plane..(bn + 1) * (nd + 1) * plane];
            for (i, &v) in vs.iter().enumerate() {
                for (j, &u) in us.iter().enumerate() {
                    let ray = [m[0] * u + m[1] * v + m[2], m[3] * u + m[4] * v + m[5], m[6] * u + m[7] * v + m[8]];
                    let s = t[8] * ray[0] + t[9] * ray[1] + t[10] * ray[2];
                    let dg = (self.ground_z - t[11]) / s;
                    if !(dg.is_finite() && dg > 0.0) {
                        continue;
                    }
                    let cell = i * fw + j;
                    for (kk, &dk) in self.depths.iter().enumerate() {
                        let z = (dk - dg) / step;
                        block[kk * plane + cell] = (-0.5 * z * z).exp() as f32;
                    }
                    if dg <= last + step {
                        block[nd * plane + cell] = 1.0;
                    }
                }
            }
        }
        Ok(Tensor::from_vec(out, (b * n, nd + 1, fh, fw), rig.intrinsics.device())?)
    }

    /// Lifts one frame: `feats` `[B, N, C_in, fH, fW]` (the neck's one level) and its rig ->
    /// the BEV map `[B, C * nz, H, W]` (each cell the sum of its frustum points' depth-weighted
    /// context, or with `pool: mean` that sum over the cell's point count) and the depth
    /// distribution `[B, N, D, fH, fW]`.
    /// `to_cur`: see [`Self::geometry`]. `train` selects the depth tower's BatchNorm batch
    /// statistics (no effect without a tower).
    pub fn lift(&self, feats: &Tensor, rig: &RigTensors, to_cur: Option<&Tensor>, train: bool) -> Result<(Tensor, Tensor)> {
        self.lift_with_depth(feats, rig, to_cur, None, train)
    }

    /// [`Self::lift`], with `lidar` (`[B, N, P, 3]` rows `[u, v, d]`, as
    /// [`Self::depth_targets`] reads them) replacing the depth distribution of every feature cell
    /// that has a lidar target by the one-hot of its bin (`img_view_transformer.depth_oracle`); the
    /// returned distribution is the one lifted.
    pub fn lift_with_depth(&self, feats: &Tensor, rig: &RigTensors, to_cur: Option<&Tensor>, lidar: Option<&Tensor>, train: bool) -> Result<(Tensor, Tensor)> {
        let (b, n) = rig.check()?;
        check_dims(feats, "LssView features", &[b, n, self.in_channels, usize::MAX, usize::MAX])?;
        if let Some([h, w]) = self.input_hw {
            if rig.image_hw != (h, w) {
                return Err(config_err("input_hw", format!("[{h}, {w}] but the batch's network input is {:?}", rig.image_hw)));
            }
        }
        let (fh, fw) = (feats.dim(3)?, feats.dim(4)?);
        let nd = self.depths.len();
        let x = timed("lss.depth_net", || -> Result<Tensor> {
            let f = feats.reshape((b * n, self.in_channels, fh, fw))?;
            let f = match self.depth_input {
                DepthNetInput::Features => f,
                DepthNetInput::FeaturesAndGroundDepth => {
                    let g = self.ground_depth_channels(rig, fh, fw)?.to_dtype(f.dtype())?;
                    Tensor::cat(&[&f, &g], 1)?
                }
            };
            let x = self.depth_net.forward(&f)?;
            match &self.depth_tower {
                None => Ok(x),
                Some(t) => {
                    let d = (x.narrow(1, 0, nd)? + t.forward(&f, train)?)?;
                    Ok(Tensor::cat(&[&d, &x.narrow(1, nd, self.channels)?], 1)?)
                }
            }
        })?;
        let depth = softmax(&x.narrow(1, 0, nd)?, 1)?.reshape((b, n, nd, fh, fw))?;
        let depth = match lidar {
            Some(pts) => self.oracle_depth(&depth, pts, rig.image_hw)?,
            None => depth,
        };
        let context = x.narrow(1, nd, self.channels)?.reshape((b, n, self.channels, fh, fw))?.permute((0, 1, 3, 4, 2))?.contiguous()?;
        let plan = timed("lss.plan", || -> Result<VoxelPoolPlan> {
            let pts = self.geometry(rig, fh, fw, to_cur)?;
            Ok(VoxelPoolPlan::new(&pts, &self.voxel)?)
        })?;
        let bev = timed("lss.voxel_pool", || voxel_pool(&depth.contiguous()?, &context, &plan))?;
        let bev = match self.pool {
            VoxelPoolMode::Sum => bev,
            VoxelPoolMode::Mean => {
                // channel z * C + c; the count of a cell is shared by its C channels
                let g = plan.grid();
                let counts = plan.point_counts(bev.device())?.to_dtype(bev.dtype())?.maximum(1.0)?.unsqueeze(2)?;
                bev.reshape((b, g.nz, self.channels, g.ny, g.nx))?.broadcast_div(&counts)?.reshape((b, g.nz * self.channels, g.ny, g.nx))?
            }
        };
        Ok((bev, depth))
    }
}

impl LssView {
    /// The depth-supervision targets of lidar points `pts` (`[B, N, P, 3]` rows `[u, v, d]`,
    /// rows with `d <= 0` ignored) for features of `fh x fw` cells of `stride_hw` pixels: the
    /// flat cell indices `(b * N + n) * fh * fw + i * fw + j` that have a target and their bins
    /// (see `DepthSupervisionConfig`).
    pub fn depth_targets(&self, pts: &Tensor, fh: usize, fw: usize, stride_hw: (f64, f64)) -> Result<(Vec<u32>, Vec<usize>)> {
        let d = pts.dims();
        if d.len() != 4 || d[3] != 3 {
            return Err(config_err("depth_supervision", format!("lidar depth points of shape {d:?}, want [B, N, P, 3]")));
        }
        let (b, n, p) = (d[0], d[1], d[2]);
        let v: Vec<f32> = pts.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let mut best = vec![f32::INFINITY; b * n * fh * fw];
        for bn in 0..b * n {
            for k in 0..p {
                let q = &v[(bn * p + k) * 3..(bn * p + k) * 3 + 3];
                if !(q[2] > 0.0 && q[0] >= 0.0 && q[1] >= 0.0) {
                    continue;
                }
                let (i, j) = ((q[1] as f64 / stride_hw.0).floor() as usize, (q[0] as f64 / stride_hw.1).floor() as usize);
                if i < fh && j < fw {
                    let c = &mut best[(bn * fh + i) * fw + j];
                    *c = c.min(q[2]);
                }
            }
        }
        let [first, _, step] = self.depth_bins;
        let nd = self.depths.len();
        let (mut cells, mut bins) = (Vec::new(), Vec::new());
        for (c, &dd) in best.iter().enumerate() {
            if dd.is_finite() {
                let bin = ((dd as f64 - first) / step).floor();
                if bin >= 0.0 && (bin as usize) < nd {
                    cells.push(c as u32);
                    bins.push(bin as usize);
                }
            }
        }
        Ok((cells, bins))
    }

    /// [`Self::depth_targets`] for features of `fh x fw` cells on a network input of `image_hw`.
    fn depth_targets_on(&self, pts: &Tensor, fh: usize, fw: usize, image_hw: (usize, usize)) -> Result<(Vec<u32>, Vec<usize>)> {
        self.depth_targets(pts, fh, fw, (image_hw.0 as f64 / fh as f64, image_hw.1 as f64 / fw as f64))
    }

    /// The depth distribution `[B, N, D, fH, fW]` with every cell that has a lidar target (see
    /// [`Self::depth_targets`]) replaced by the one-hot of its bin; the other cells unchanged
    /// (and their gradient kept).
    pub fn oracle_depth(&self, depth: &Tensor, pts: &Tensor, image_hw: (usize, usize)) -> Result<Tensor> {
        let (b, n, nd, fh, fw) = depth.dims5()?;
        check_dims(pts, "LssView::oracle_depth lidar points", &[b, n, usize::MAX, 3])?;
        let (cells, bins) = self.depth_targets_on(pts, fh, fw, image_hw)?;
        let total = b * n * fh * fw;
        let mut keep = vec![1f32; total];
        let mut onehot = vec![0f32; total * nd];
        for (&c, &k) in cells.iter().zip(&bins) {
            keep[c as usize] = 0.0;
            onehot[c as usize * nd + k] = 1.0;
        }
        let dev = depth.device();
        let keep = Tensor::from_vec(keep, (total, 1), dev)?.to_dtype(depth.dtype())?;
        let onehot = Tensor::from_vec(onehot, (total, nd), dev)?.to_dtype(depth.dtype())?;
        let flat = depth.permute((0, 1, 3, 4, 2))?.reshape((total, nd))?;
        let out = (flat.broadcast_mul(&keep)? + onehot)?;
        Ok(out.reshape((b, n, fh, fw, nd))?.permute((0, 1, 4, 2, 3))?.contiguous()?)
    }

    /// Runs the view transform with the frame's lidar depth points for
    /// `img_view_transformer.depth_oracle` (ignored when it is off; an error naming the key when it
    /// is on and the batch has none).
    pub fn forward_with_depth(&self, input: &ViewInput<'_>, lidar: Option<&Tensor>) -> bevcon_core::Result<ViewOutput> {
        let lidar = if self.depth_oracle {
            Some(lidar.ok_or_else(|| bevcon_core::CoreError::Config {
                key: "model.bevdet.img_view_transformer.depth_oracle".into(),
                message: "needs the batch's lidar depth at training and inference (data.pipeline.lidar_depth: true)".into(),
            })?)
        } else {
            None
        };
        self.forward_impl(input, lidar)
    }

    /// The depth-supervision loss (see `DepthSupervisionConfig`) of a depth distribution
    /// `[B, N, D, fH, fW]` against lidar points `[B, N, P, 3]` on a network input of `image_hw`.
    /// In f32 whatever the distribution's dtype (a half-precision one is cast first: bf16 rounds
    /// `1 - 1e-7` to 1).
    pub fn depth_loss(&self, depth: &Tensor, pts: &Tensor, image_hw: (usize, usize)) -> Result<Tensor> {
        let depth = &bevcon_layers::ops::widen(depth)?;
        let (b, n, nd, fh, fw) = depth.dims5()?;
        check_dims(depth, "LssView::depth_loss depth", &[b, n, self.depths.len(), fh, fw])?;
        check_dims(pts, "LssView::depth_loss lidar points", &[b, n, usize::MAX, 3])?;
        let (cells, bins) = self.depth_targets_on(pts, fh, fw, image_hw)?;
        if cells.is_empty() {
            return Ok((depth.sum_all()? * 0.0)?);
        }
        let dev = depth.device();
        let f = cells.len();
        let p = depth.permute((0, 1, 3, 4, 2))?.reshape((b * n * fh * fw, nd))?.index_select(&Tensor::from_vec(cells, f, dev)?, 0)?;
        let mut onehot = vec![0f32; f * nd];
        for (r, &k) in bins.iter().enumerate() {
            onehot[r * nd + k] = 1.0;
        }
        let y = Tensor::from_vec(onehot, (f, nd), dev)?.to_dtype(p.dtype())?;
        // torch's binary_cross_entropy clamps each log at -100; a clamp of p does the same job
        let eps = 1e-7;
        let p = p.clamp(eps, 1.0 - eps)?;
        let pos = (&y * p.log()?)?;
        let neg = ((1.0 - &y)? * (1.0 - &p)?.log()?)?;
        let bce = (pos + neg)?.sum_all()?.neg()?;
        Ok(((bce / f as f64)? * self.depth_sup.weight)?)
    }
}

/// The depth tower (`img_view_transformer.depth_tower`): `reduce` -> `layers.{i}` -> `out`.
#[derive(Debug, Clone)]
struct DepthTower {
    reduce: ConvBnRelu,
    layers: Vec<ResBlock>,
    out: Conv2d,
}

impl DepthTower {
    fn new(cin: usize, width: usize, blocks: usize, nd: usize, vb: VarBuilder) -> Result<Self> {
        let layers = (0..blocks).map(|i| ResBlock::basic(width, BatchNormConfig::default(), vb.pp(format!("layers.{i}")))).collect::<std::result::Result<Vec<_>, _>>()?;
        Ok(Self { reduce: ConvBnRelu::new(cin, width, vb.pp("reduce"))?, layers, out: Conv2d::new(Conv2dConfig::new(width, nd, 1, 1, 0), vb.pp("out"))? })
    }

    /// `x`: `[B * N, cin, fH, fW]` (the depth net's input) -> depth logits `[B * N, D, fH, fW]`.
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut y = self.reduce.forward(x, train)?;
        for l in &self.layers {
            y = l.forward_t(&y, train)?;
        }
        Ok(self.out.forward(&y)?)
    }
}

/// One camera of a rig on the host: `m = K^-1 * A^-1` (network-input pixel -> camera ray at
/// depth 1) and its camera -> BEV-frame matrix, both row-major.
#[derive(Debug, Clone, Copy)]
struct CameraRay {
    m: [f64; 9],
    cam_to_bev: [f64; 16],
}

/// A tensor's values as f64 on the host.
fn host_f64(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
}

/// The [`CameraRay`] of every (sample, camera) of `rig`, sample-major; an error naming the rig
/// field when an intrinsics or image-augmentation matrix is singular.
fn camera_rays(rig: &RigTensors) -> Result<Vec<CameraRay>> {
    let (_, n) = rig.check()?;
    let k = host_f64(&rig.intrinsics)?;
    let a = host_f64(&rig.img_aug)?;
    let c2b = host_f64(&rig.cam_to_bev)?;
    (0..k.len() / 9)
        .map(|bn| {
            let (o3, o4) = (bn * 9, bn * 16);
            let kinv = inv3(&k[o3..o3 + 9]).ok_or_else(|| config_err("rig.intrinsics", format!("singular intrinsics of sample {}, camera {}", bn / n, bn % n)))?;
            let ainv = inv3(&a[o3..o3 + 9]).ok_or_else(|| config_err("rig.img_aug", format!("singular image augmentation of sample {}, camera {}", bn / n, bn % n)))?;
            let mut cam_to_bev = [0f64; 16];
            cam_to_bev.copy_from_slice(&c2b[o4..o4 + 16]);
            Ok(CameraRay { m: mul3(&kinv, &ainv), cam_to_bev })
        })
        .collect()
}

/// Row-major 3x3 inverse; `None` when singular.
fn inv3(m: &[f64]) -> Option<[f64; 9]> {
    let det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) + m[2] * (m[3] * m[7] - m[4] * m[6]);
    if !det.is_finite() || det.abs() < 1e-12 {
        return None;
    }
    let i = 1.0 / det;
    Some([
        (m[4] * m[8] - m[5] * m[7]) * i,
        (m[2] * m[7] - m[1] * m[8]) * i,
        (m[1] * m[5] - m[2] * m[4]) * i,
        (m[5] * m[6] - m[3] * m[8]) * i,
        (m[0] * m[8] - m[2] * m[6]) * i,
        (m[2] * m[3] - m[0] * m[5]) * i,
        (m[3] * m[7] - m[4] * m[6]) * i,
        (m[1] * m[6] - m[0] * m[7]) * i,
        (m[0] * m[4] - m[1] * m[3]) * i,
    ])
}

/// Row-major 3x3 product.
fn mul3(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    let mut o = [0f64; 9];
    for r in 0..3 {
        for c in 0..3 {
            o[r * 3 + c] = (0..3).map(|k| a[r * 3 + k] * b[k * 3 + c]).sum();
        }
    }
    o
}

impl LssView {
    fn forward_impl(&self, input: &ViewInput<'_>, lidar: Option<&Tensor>) -> bevcon_core::Result<ViewOutput> {
        input.features.check()?;
        let feats = input.features.levels.first().ok_or_else(|| bevcon_core::CoreError::Contract("LssView: no feature level".into()))?;
        let (bev, depth) = self.lift_with_depth(feats, input.rig, None, lidar, input.train)?;
        let adj = if self.num_adj > 0 {
            Some(match input.history {
                Some(h) => {
                    check_dims(&h.prev, "BEVDet4D history", &[bev.dim(0)?, self.num_adj * self.lifted_channels(), self.grid.h, self.grid.w])?;
                    h.prev.clone()
                }
                None => {
                    let d = bev.detach();
                    Tensor::cat(&vec![&d; self.num_adj], 1)?
                }
            })
        } else {
            None
        };
        let mut layers = vec![bev.clone()];
        if let Some(enc) = &self.bev_encoder {
            let x = match &adj {
                Some(a) => Tensor::cat(&[&bev, a], 1)?,
                None => bev.clone(),
            };
            let (stages, out) = enc.forward_stages(&x, input.train)?;
            layers.extend(stages);
            layers.push(out);
        }
        let mut out = ViewOutput::dense(layers, self.grid);
        out.aux.push((AUX_DEPTH.to_string(), depth));
        if let Some(a) = adj {
            out.aux.push((AUX_ADJACENT.to_string(), a));
        }
        Ok(out)
    }
}

impl ViewTransform for LssView {
    /// The current frame's lifted map `[B, C * nz, H, W]` as the one layer (with
    /// `contrast_layers: lss_and_bev_encoder` followed by the BEV encoder's stages and its
    /// output); `aux` holds the depth distribution ([`AUX_DEPTH`]) and, with `num_adj > 0`, the
    /// adjacent frames' maps ([`AUX_ADJACENT`]: the history's, or the current map detached where
    /// there is none).
    fn forward(&self, input: &ViewInput<'_>) -> bevcon_core::Result<ViewOutput> {
        self.forward_with_depth(input, None)
    }
    fn channels(&self) -> usize {
        match &self.bev_encoder {
            Some(e) => e.out_channels(),
            None => self.lifted_channels(),
        }
    }

    fn num_layers(&self) -> usize {
        self.layer_channels().len()
    }

    fn layer_channels(&self) -> Vec<usize> {
        let mut c = vec![self.lifted_channels()];
        if let Some(e) = &self.bev_encoder {
            c.extend_from_slice(e.stage_channels());
            c.push(e.out_channels());
        }
        c
    }

    /// With `depth_supervision.enabled`: the term `depth` on the online view's depth
    /// distribution against the current frame's lidar points.
    fn losses(&self, output: &ViewOutput, input: &DetectorInput, _targets: &[BoxTargets]) -> bevcon_core::Result<LossTerms> {
        let mut terms = LossTerms::default();
        if !self.depth_sup.enabled {
            return Ok(terms);
        }
        let depth = output.aux(AUX_DEPTH).ok_or_else(|| bevcon_core::CoreError::Contract("LssView::losses: the view output has no depth distribution".into()))?;
        let pts = input.current.depth_points.as_ref().ok_or_else(|| {
            bevcon_core::CoreError::Config { key: "model.bevdet.depth_supervision.enabled".into(), message: "needs the batch's lidar depth (data.pipeline.lidar_depth: true)".into() }
        })?;
        terms.push("depth", self.depth_loss(depth, pts, input.current.rig.image_hw)?);
        Ok(terms)
    }
}
