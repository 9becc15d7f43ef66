//! Instance Feature Contrast (paper §III-C, Eq. 1 and the multi-layer contrast).
//!
//! For every ground-truth object present in both views of a contrastive pair (matched by
//! [`BoxTargets::instance_ids`], each view's boxes in that view's own augmented BEV frame), a
//! feature is pooled from every contrasted layer of the online view's representation and of the
//! EMA view's representation (dense families: pooled from the [`DenseBev`] maps with
//! [`pool_bev`]; sparse families: the [`ViewOutput::probe_features`] the family answers), sent
//! through a projection head, L2-normalised, and contrasted with
//! [`bevcon_layers::contrastive::contrastive_loss`] (frame ids = the sample index).
//! `L_in = sum_l w_l L_in^l` with [`layer_weights`].
//!
//! Which objects take part (dense maps): those whose pooled region lies in both views' grids
//! (`ins.in_grid`); two objects of one frame closer than one BEV cell (`ins.near_distance`) are
//! not pushed apart (`ins.near`: masked as negatives, or merged into one).

use bevcon_layers::contrastive::{contrastive_loss_masked, l2_normalize, NotNegatives};
use bevcon_layers::roi_align::{roi_align, roi_align_rotated, RoiAlignConfig};
use bevcon_layers::sampling::{coord_dtype, gather_bilinear, index_dtype, MapGeom, OutOfBounds, DEFAULT_CHUNK};
use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;

use crate::bevcon::config::{InGridRule, InstanceConfig, LayerWeighting, NearRule, PoolKind};
use crate::bevcon::projection::{graph_zero, ProjectionConfig, ProjectionHead};
use crate::error::{expect_dims, CoreError, Result};
use crate::rig::BevGrid;
use crate::targets::BoxTargets;
use crate::view::{SceneRepr, ViewOutput};

/// The BEV footprint of one box: the part of a [`BoxTargets`] row that pooling reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BevFootprint {
    /// Sample index in the batch (the RoI batch index).
    pub sample: usize,
    /// Centre x, metres (BEV frame).
    pub cx: f64,
    /// Centre y, metres.
    pub cy: f64,
    /// Length (along the heading, the box's local x), metres: `l` of `[w, l, h]`.
    pub length: f64,
    /// Width (the box's local y), metres: `w` of `[w, l, h]`.
    pub width: f64,
    /// Yaw about +z, radians, counter-clockwise from +x.
    pub yaw: f64,
}

impl BevFootprint {
    /// From a `[cx, cy, cz, w, l, h, yaw, vx, vy]` row of [`BoxTargets::boxes`].
    pub fn from_row(sample: usize, row: &[f32]) -> Result<Self> {
        if row.len() < 7 {
            return Err(CoreError::Shape { what: "box row".into(), expected: "[cx, cy, cz, w, l, h, yaw, ...]".into(), got: format!("{} values", row.len()) });
        }
        Ok(Self { sample, cx: row[0] as f64, cy: row[1] as f64, width: row[3] as f64, length: row[4] as f64, yaw: row[6] as f64 })
    }

    /// The footprint of every box of every sample, `out[s][i]` for box i of sample s.
    pub fn of_targets(targets: &[BoxTargets]) -> Result<Vec<Vec<BevFootprint>>> {
        let mut out = Vec::with_capacity(targets.len());
        for (s, t) in targets.iter().enumerate() {
            t.check()?;
            let rows: Vec<Vec<f32>> = if t.is_empty() { Vec::new() } else { t.boxes.detach().to_dtype(DType::F32)?.to_vec2()? };
            out.push(rows.iter().map(|r| BevFootprint::from_row(s, r)).collect::<Result<Vec<_>>>()?);
        }
        Ok(out)
    }

    /// The 4 footprint corners `(x, y)` in metres, counter-clockwise from front-left (as
    /// `bevcon_data::boxes::BevBox::footprint`).
    pub fn corners(&self) -> [(f64, f64); 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)].map(|(x, y)| (self.cx + c * x - s * y, self.cy + s * x + c * y))
    }

    /// The axis-aligned rectangle enclosing the footprint, in continuous grid coordinates
    /// `[col1, row1, col2, row2]` (cell centres at `k + 0.5`, [`BevGrid::to_cell`]).
    pub fn enclosing_cells(&self, grid: &BevGrid) -> [f64; 4] {
        let mut r = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for (x, y) in self.corners() {
            let (c, w) = grid.to_cell(x, y);
            r[0] = r[0].min(c);
            r[1] = r[1].min(w);
            r[2] = r[2].max(c);
            r[3] = r[3].max(w);
        }
        r
    }

    /// Whether the box passes `rule` on `grid` when pooled with `pool`: `region` asks for the
    /// whole pooled region (the enclosing rectangle for `roi_align`, the footprint for
    /// `rotated_roi_align`, whose corners then lie in the grid too, the centre for `center`)
    /// inside the grid's `[0, w] x [0, h]` cells; `center` for the centre only; `any` passes
    /// everything.
    pub fn in_grid(&self, grid: &BevGrid, pool: PoolKind, rule: InGridRule) -> bool {
        let inside = |c: f64, r: f64| (0.0..=grid.w as f64).contains(&c) && (0.0..=grid.h as f64).contains(&r);
        let (col, row) = grid.to_cell(self.cx, self.cy);
        match (rule, pool) {
            (InGridRule::Any, _) => true,
            (InGridRule::Center, _) | (InGridRule::Region, PoolKind::Center) => inside(col, row),
            (InGridRule::Region, PoolKind::RoiAlign | PoolKind::RotatedRoiAlign) => {
                let r = self.enclosing_cells(grid);
                inside(r[0], r[1]) && inside(r[2], r[3])
            }
        }
    }
}

/// Pools one C-vector per box from a BEV map.
///
/// - `map`: `[B, C, grid.h, grid.w]` (row = y, column = x, as [`BevGrid`]).
/// - `boxes`: footprints with `sample < B`, in metres of the map's BEV frame.
/// - `cfg`: reads `pool`, `roi_size`, `sampling_ratio`.
///
/// Returns `[M, C]`, M = `boxes.len()`. Metres map to grid cells with [`BevGrid::to_cell`]
/// exactly; RoI Align runs with `aligned = true` and spatial scale 1 on those continuous cell
/// coordinates (so cell k's centre is pixel k). `center` samples bilinearly at the box centre
/// (zero outside the map). Differentiable in `map`.
pub fn pool_bev(map: &Tensor, grid: &BevGrid, boxes: &[BevFootprint], cfg: &InstanceConfig) -> Result<Tensor> {
    expect_dims(map, "pool_bev map", &[usize::MAX, usize::MAX, grid.h, grid.w])?;
    let (b, c) = (map.dim(0)?, map.dim(1)?);
    if let Some(bad) = boxes.iter().find(|x| x.sample >= b) {
        return Err(CoreError::Contract(format!("pool_bev: box of sample {} but the map has batch {b}", bad.sample)));
    }
    let m = boxes.len();
    let (dev, dt) = (map.device(), map.dtype());
    if m == 0 {
        return Ok(Tensor::zeros((0, c), dt, dev)?);
    }
    let roi_cfg = RoiAlignConfig { output_size: (cfg.roi_size, cfg.roi_size), spatial_scale: 1.0, sampling_ratio: cfg.sampling_ratio, aligned: true, clockwise: false };
    match cfg.pool {
        PoolKind::RoiAlign => {
            let mut rois = Vec::with_capacity(m * 5);
            for bx in boxes {
                let r = bx.enclosing_cells(grid);
                rois.extend_from_slice(&[bx.sample as f64, r[0], r[1], r[2], r[3]]);
            }
            // Box geometry in f32 (f64) whatever the map's dtype.
            let rois = Tensor::from_vec(rois, (m, 5), dev)?.to_dtype(coord_dtype(dt))?;
            let pooled = roi_align(map, &rois, &roi_cfg)?; // (M, C, s, s)
            Ok(pooled.mean(3)?.mean(2)?)
        }
        PoolKind::RotatedRoiAlign => {
            let (dx, dy) = (grid.dx(), grid.dy());
            if (dx - dy).abs() > 1e-9 * dx.abs().max(dy.abs()) {
                return Err(CoreError::Config {
                    key: "ins.pool".into(),
                    message: format!("rotated_roi_align needs square BEV cells, the grid has dx = {dx}, dy = {dy}"),
                });
            }
            let mut rois = Vec::with_capacity(m * 6);
            for bx in boxes {
                let (col, row) = grid.to_cell(bx.cx, bx.cy);
                // Box-frame x (the length, along the heading) is the RoI's w.
                rois.extend_from_slice(&[bx.sample as f64, col, row, bx.length / dx, bx.width / dy, bx.yaw]);
            }
            let rois = Tensor::from_vec(rois, (m, 6), dev)?.to_dtype(coord_dtype(dt))?;
            let pooled = roi_align_rotated(map, &rois, &roi_cfg)?;
            Ok(pooled.mean(3)?.mean(2)?)
        }
        PoolKind::Center => {
            let (h, w) = (grid.h, grid.w);
            let mut xs = Vec::with_capacity(m);
            let mut ys = Vec::with_capacity(m);
            let mut base = Vec::with_capacity(m);
            for bx in boxes {
                let (col, row) = grid.to_cell(bx.cx, bx.cy);
                xs.push(col - 0.5);
                ys.push(row - 0.5);
                base.push((bx.sample * h * w) as f64);
            }
            let cd = coord_dtype(dt);
            let x = Tensor::from_vec(xs, m, dev)?.to_dtype(cd)?;
            let y = Tensor::from_vec(ys, m, dev)?.to_dtype(cd)?;
            let base = Tensor::from_vec(base, m, dev)?.to_dtype(index_dtype(b * h * w, cd))?;
            let table = map.permute((0, 2, 3, 1))?.contiguous()?.reshape((b * h * w, c))?;
            Ok(gather_bilinear(&table, &x, &y, &base, MapGeom { h, w, row_stride: 1 }, OutOfBounds::Zeros, None, DEFAULT_CHUNK)?)
        }
    }
}

/// One object present in both views of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InstancePair {
    /// Sample index.
    pub sample: usize,
    /// Row of the object in the online view's [`BoxTargets`] of that sample.
    pub online: usize,
    /// Row of the object in the target view's [`BoxTargets`].
    pub target: usize,
    /// The shared instance id.
    pub instance_id: u64,
}

/// Matches the boxes of the two views by instance id, per sample (boxes may be in any order or
/// missing in one view). Pairs are ordered by sample, then by the online view's row. Errors when
/// the batch sizes differ or an id repeats within one sample of one view.
pub fn match_instances(online: &[BoxTargets], target: &[BoxTargets]) -> Result<Vec<InstancePair>> {
    if online.len() != target.len() {
        return Err(CoreError::Contract(format!("match_instances: {} online samples but {} target samples", online.len(), target.len())));
    }
    let mut pairs = Vec::new();
    for (s, (a, b)) in online.iter().zip(target).enumerate() {
        a.check()?;
        b.check()?;
        let mut by_id = std::collections::HashMap::with_capacity(b.len());
        for (j, id) in b.instance_ids.iter().enumerate() {
            if by_id.insert(*id, j).is_some() {
                return Err(CoreError::Contract(format!("match_instances: instance id {id} repeats in sample {s} of the target view")));
            }
        }
        let mut seen = std::collections::HashSet::with_capacity(a.len());
        for (i, id) in a.instance_ids.iter().enumerate() {
            if !seen.insert(*id) {
                return Err(CoreError::Contract(format!("match_instances: instance id {id} repeats in sample {s} of the online view")));
            }
            if let Some(&j) = by_id.get(id) {
                pairs.push(InstancePair { sample: s, online: i, target: j, instance_id: *id });
            }
        }
    }
    Ok(pairs)
}

/// The per-layer weights `w_l`, l = 1..`n_layers` (returned in layer order):
/// `paper`: `1 / epsilon^(N - l)`; `inverse`: `1 / epsilon^(l - 1)`; `uniform`: 1.
/// With N = 3, epsilon = 0.5: (4, 2, 1) / (1, 2, 4) / (1, 1, 1).
pub fn layer_weights(weighting: LayerWeighting, epsilon: f64, n_layers: usize) -> Vec<f64> {
    (1..=n_layers)
        .map(|l| match weighting {
            LayerWeighting::Paper => 1.0 / epsilon.powi((n_layers - l) as i32),
            LayerWeighting::Inverse => 1.0 / epsilon.powi((l - 1) as i32),
            LayerWeighting::Uniform => 1.0,
        })
        .collect()
}

/// The loss of one contrasted layer.
#[derive(Debug, Clone)]
pub struct LayerLoss {
    /// Layer index in the representation (0 = first encoder layer).
    pub layer: usize,
    /// Its weight `w_l`.
    pub weight: f64,
    /// `L_in^l` (unweighted scalar).
    pub loss: Tensor,
}

/// What [`InstanceContrast::forward`] returns.
#[derive(Debug, Clone)]
pub struct InstanceLoss {
    /// `L_in = sum_l w_l L_in^l` (scalar; without lambda_in).
    pub total: Tensor,
    /// The contrasted layers, in layer order.
    pub layers: Vec<LayerLoss>,
    /// Number of objects contrasted (present in both views, in the grid, after merging).
    pub pairs: usize,
    /// Objects present in both views but left out because their pooled region is not in the
    /// grid of a view (`ins.in_grid`).
    pub out_of_grid: usize,
    /// Near objects (`ins.near`): with `mask`, the ordered pairs that are not each other's
    /// negatives; with `merge`, the objects merged into a near neighbour; with `keep`, 0.
    pub near: usize,
}

/// The Instance Feature Contrast module: projection head(s) and the loss.
///
/// Variables under its `VarBuilder`: `proj.{fc1,fc2}.{weight,bias}` when the head is shared
/// (`ins.share_proj`), else `proj.l{layer}.{fc1,fc2}.*` for each contrasted layer.
#[derive(Debug, Clone)]
pub struct InstanceContrast {
    cfg: InstanceConfig,
    /// Channels of each layer.
    channels: Vec<usize>,
    n_layers: usize,
    used: Vec<usize>,
    weights: Vec<f64>,
    heads: Vec<ProjectionHead>,
}

impl InstanceContrast {
    /// Builds the module for a representation whose layer l has `channels[l]` channels
    /// (`ViewTransform::layer_channels`), projecting to `proj_dim`. A shared projection head
    /// (`ins.share_proj`) needs the contrasted layers to have the same channels.
    pub fn new(cfg: &InstanceConfig, proj_dim: usize, channels: &[usize], vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let n_layers = channels.len();
        if n_layers == 0 || channels.contains(&0) {
            return Err(CoreError::Contract(format!("InstanceContrast: the representation has {n_layers} layers of {channels:?} channels")));
        }
        let (used, weights) = if cfg.multi_layer {
            ((0..n_layers).collect::<Vec<_>>(), layer_weights(cfg.layer_weighting, cfg.epsilon, n_layers))
        } else {
            (vec![n_layers - 1], vec![1.0])
        };
        let pc = |l: usize| ProjectionConfig { in_dim: channels[l], hidden: cfg.proj_hidden.unwrap_or(channels[l]), out_dim: proj_dim };
        let heads = if cfg.share_proj {
            if used.iter().any(|&l| channels[l] != channels[used[0]]) {
                return Err(CoreError::Config {
                    key: "ins.share_proj".into(),
                    message: format!("one projection head for layers of {:?} channels: the contrasted layers' channels must agree", used.iter().map(|&l| channels[l]).collect::<Vec<_>>()),
                });
            }
            vec![ProjectionHead::new(pc(used[0]), vb.pp("proj"))?]
        } else {
            used.iter().map(|&l| ProjectionHead::new(pc(l), vb.pp(format!("proj.l{l}")))).collect::<Result<Vec<_>>>()?
        };
        Ok(Self { cfg: cfg.clone(), channels: channels.to_vec(), n_layers, used, weights, heads })
    }

    /// The configuration.
    pub fn config(&self) -> &InstanceConfig {
        &self.cfg
    }
    /// The contrasted layers (indices into the representation's layers).
    pub fn used_layers(&self) -> &[usize] {
        &self.used
    }
    /// The weights of the contrasted layers (same order as [`Self::used_layers`]).
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
    /// The projection head applied to the k-th contrasted layer.
    pub fn head(&self, k: usize) -> Result<&ProjectionHead> {
        let i = if self.cfg.share_proj { 0 } else { k };
        self.heads.get(i).ok_or_else(|| CoreError::Contract(format!("InstanceContrast: no head {k}")))
    }

    /// `L_in` of a batch.
    ///
    /// - `online`, `target`: the view transform's outputs for the online and the EMA view, each
    ///   with `n_layers` layers: dense maps `[B, C, H, W]` on their grid, or (sparse families)
    ///   `probe_features[layer][sample]` = `[n_s, C]` for the boxes of that view's targets.
    /// - `targets_online`, `targets_target`: B samples each, boxes in each view's BEV frame.
    ///
    /// Returns `L_in = sum_l w_l L_in^l` and the per-layer terms. With no object in both views
    /// (or no frame with 2), every term is a zero that still has a graph.
    pub fn forward(&self, online: &ViewOutput, target: &ViewOutput, targets_online: &[BoxTargets], targets_target: &[BoxTargets]) -> Result<InstanceLoss> {
        for (what, v) in [("online", online), ("target", target)] {
            if v.num_layers() != self.n_layers {
                return Err(CoreError::Contract(format!("InstanceContrast: the {what} representation has {} layers, expected {}", v.num_layers(), self.n_layers)));
            }
        }
        let matched = match_instances(targets_online, targets_target)?;
        let fp_a = BevFootprint::of_targets(targets_online)?;
        let fp_b = BevFootprint::of_targets(targets_target)?;
        // Boxes whose pooled region is outside a view's grid are not seen by that view.
        let (grid_a, grid_b) = (dense_grid(online), dense_grid(target));
        let pool = self.cfg.pool;
        let rule = self.cfg.in_grid;
        let seen = |fp: &BevFootprint, g: Option<BevGrid>| g.is_none_or(|g| fp.in_grid(&g, pool, rule));
        let mut pairs: Vec<InstancePair> =
            matched.iter().copied().filter(|p| seen(&fp_a[p.sample][p.online], grid_a) && seen(&fp_b[p.sample][p.target], grid_b)).collect();
        let out_of_grid = matched.len() - pairs.len();
        // Near objects of one frame (centres in the online view closer than the distance).
        let near_d = self.cfg.near_distance.or(grid_a.map(|g| g.dx().max(g.dy())));
        let near_of = |pairs: &[InstancePair]| -> Vec<(usize, usize)> {
            let Some(d) = near_d else { return Vec::new() };
            let mut out = Vec::new();
            for i in 0..pairs.len() {
                for j in i + 1..pairs.len() {
                    let (p, q) = (&pairs[i], &pairs[j]);
                    if p.sample != q.sample {
                        continue;
                    }
                    let (a, b) = (&fp_a[p.sample][p.online], &fp_a[q.sample][q.online]);
                    if (a.cx - b.cx).hypot(a.cy - b.cy) < d {
                        out.push((i, j));
                    }
                }
            }
            out
        };
        let mut not_negatives = None;
        let near = match self.cfg.near {
            NearRule::Keep => 0,
            NearRule::Mask => {
                let close = near_of(&pairs);
                let mut m = NotNegatives::none(pairs.len());
                for &(i, j) in &close {
                    m.exclude(i, j);
                }
                let n = m.count();
                not_negatives = Some(m);
                n
            }
            NearRule::Merge => {
                let close = near_of(&pairs);
                // Union-find over near links; each component keeps its first pair.
                let mut parent: Vec<usize> = (0..pairs.len()).collect();
                fn root(parent: &mut [usize], mut i: usize) -> usize {
                    while parent[i] != i {
                        parent[i] = parent[parent[i]];
                        i = parent[i];
                    }
                    i
                }
                for &(i, j) in &close {
                    let (ri, rj) = (root(&mut parent, i), root(&mut parent, j));
                    if ri != rj {
                        parent[ri.max(rj)] = ri.min(rj);
                    }
                }
                let before = pairs.len();
                let keep: Vec<bool> = (0..before).map(|i| root(&mut parent, i) == i).collect();
                pairs = pairs.iter().zip(&keep).filter(|(_, &k)| k).map(|(p, _)| *p).collect();
                before - pairs.len()
            }
        };
        let frame_ids: Vec<u32> = pairs.iter().map(|p| p.sample as u32).collect();
        let sel_a: Vec<(usize, usize)> = pairs.iter().map(|p| (p.sample, p.online)).collect();
        let sel_b: Vec<(usize, usize)> = pairs.iter().map(|p| (p.sample, p.target)).collect();
        let ccfg = self.cfg.contrastive();
        let mut layers = Vec::with_capacity(self.used.len());
        let mut total: Option<Tensor> = None;
        for (k, (&l, &w)) in self.used.iter().zip(&self.weights).enumerate() {
            let anchor_a = layer_tensor(online, l)?;
            let anchor_b = layer_tensor(target, l)?;
            let loss = if pairs.is_empty() {
                graph_zero(&[&anchor_a, &anchor_b])?
            } else {
                let fa = self.features(online, l, targets_online, &fp_a, &sel_a)?;
                let fb = self.features(target, l, targets_target, &fp_b, &sel_b)?;
                let fb = if self.cfg.target_grad { fb } else { fb.detach() };
                let head = self.head(k)?;
                let za = l2_normalize(&head.forward(&fa)?, 1e-12)?;
                let zb = l2_normalize(&head.forward(&fb)?, 1e-12)?;
                contrastive_loss_masked(&za, &zb, &frame_ids, not_negatives.as_ref(), &ccfg)?
            };
            let weighted = (&loss * w)?;
            total = Some(match total {
                None => weighted,
                Some(t) => (t + weighted)?,
            });
            layers.push(LayerLoss { layer: l, weight: w, loss });
        }
        let total = total.ok_or_else(|| CoreError::Contract("InstanceContrast: no contrasted layer".into()))?;
        Ok(InstanceLoss { total, layers, pairs: pairs.len(), out_of_grid, near })
    }

    /// `[M, C]` features of the selected boxes (`(sample, row)` in pair order) at layer `l`.
    fn features(&self, out: &ViewOutput, l: usize, targets: &[BoxTargets], fps: &[Vec<BevFootprint>], sel: &[(usize, usize)]) -> Result<Tensor> {
        let f = match &out.repr {
            SceneRepr::Dense(d) => {
                let map = &d.layers[l];
                let grid = d.layer_grid(l)?;
                expect_dims(map, &format!("DenseBev layer {l}"), &[targets.len(), self.channels[l], usize::MAX, usize::MAX])?;
                if l + 1 == d.layers.len() && (grid.h, grid.w) != (d.grid.h, d.grid.w) {
                    return Err(CoreError::Contract(format!("DenseBev: the last layer is {}x{}, its grid {}x{}", grid.h, grid.w, d.grid.h, d.grid.w)));
                }
                let boxes: Vec<BevFootprint> = sel.iter().map(|&(s, i)| fps[s][i]).collect();
                pool_bev(map, &grid, &boxes, &self.cfg)?
            }
            SceneRepr::Sparse(_) => {
                let pf = out.probe_features.as_ref().ok_or_else(|| {
                    CoreError::Contract("InstanceContrast: a sparse representation without probe_features (the family must answer the probes)".into())
                })?;
                let per_sample = pf.get(l).ok_or_else(|| CoreError::Contract(format!("probe_features has no layer {l}")))?;
                if per_sample.len() != targets.len() {
                    return Err(CoreError::Contract(format!("probe_features layer {l}: {} samples, expected {}", per_sample.len(), targets.len())));
                }
                let mut parts = Vec::new();
                let mut start = 0;
                while start < sel.len() {
                    let s = sel[start].0;
                    let mut end = start;
                    while end < sel.len() && sel[end].0 == s {
                        end += 1;
                    }
                    let t = &per_sample[s];
                    expect_dims(t, &format!("probe_features[{l}][{s}]"), &[targets[s].len(), self.channels[l]])?;
                    let rows: Vec<u32> = sel[start..end].iter().map(|&(_, i)| i as u32).collect();
                    let idx = Tensor::from_vec(rows, end - start, t.device())?;
                    parts.push(t.index_select(&idx, 0)?);
                    start = end;
                }
                Tensor::cat(&parts, 0)?
            }
        };
        Ok(f)
    }
}

/// The grid of a dense representation (`None` for a sparse one).
fn dense_grid(v: &ViewOutput) -> Option<BevGrid> {
    match &v.repr {
        SceneRepr::Dense(d) => Some(d.grid),
        SceneRepr::Sparse(_) => None,
    }
}

/// A tensor of layer `l` of a representation (anchors the graph of zero losses).
fn layer_tensor(v: &ViewOutput, l: usize) -> Result<Tensor> {
    let t = match &v.repr {
        SceneRepr::Dense(d) => d.layers.get(l),
        SceneRepr::Sparse(s) => s.features.get(l),
    };
    t.cloned().ok_or_else(|| CoreError::Contract(format!("representation has no layer {l}")))
}
