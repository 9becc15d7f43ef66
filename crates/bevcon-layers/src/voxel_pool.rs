//! LSS voxel pooling ("BEVPool v2", the splat of BEVDet's view transform): every frustum point
//! carries a depth weight `depth[b, n, d, h, w]` and the context row `context[b, n, h, w, :]` of
//! its pixel; the op sums `depth * context` of all points that fall in a BEV cell, without
//! materialising the (points x C) product on the CPU.
//!
//! The geometry is handled once per batch by [`VoxelPoolPlan::new`] (no gradient): each frustum
//! point gets its cell `floor((p - lower) / size)` per axis and is dropped when it is outside
//! `[0, n)` on any axis or not finite. **Floor, not truncation**: BEVDet's
//! `voxel_pooling_prepare_v2` converts with `.long()`, which truncates towards zero, so a point
//! up to one cell below the lower bound (e.g. `x = x_min - 0.1 dx`) lands in cell 0 there; here
//! it is dropped, as the spec's `floor` says. The cell index is computed in f64 whatever the
//! dtype of the points.
//!
//! The plan then holds, as BEVPool v2 does, the kept points sorted by cell (`ranks_bev`) with
//! their depth index (`ranks_depth`, into the flattened `[B, N, D, H, W]`) and context row
//! (`ranks_feat`, into the flattened `[B, N, H, W]`) and the intervals of equal cell, plus a
//! second grouping of the same points by context row (for the context gradient).
//!
//! [`voxel_pool`] runs a fused CPU kernel (f32 / f64; a candle `CustomOp2` whose forward and
//! backward are rayon kernels, no atomics: each output element is written by one task) and
//! [`voxel_pool_composed`] everywhere else (index_select + multiply + `index_add`, whose
//! backward candle gets right; never `scatter_add`, see `shared/spec/candle.md`). The tests
//! check the two agree, values and both gradients.
//!
//! Output layout: `[B, nz * C, ny, nx]`, channel `z * C + c` (z-major, as BEVDet's
//! `torch.cat(bev_feat.unbind(dim=2), 1)`; with `nz = 1`, as BEVDet's configs, simply
//! `[B, C, ny, nx]`).

use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Shape, Tensor, WithDType};
use num_traits::Float;
use rayon::prelude::*;

use crate::cpu_kernels::{slice, with_data};
use crate::error::{check_rank, config_err, shape_err, LayerError, Result};

/// The BEV voxel grid of the pooling: `nx` columns (x), `ny` rows (y), `nz` z-bins, lower bounds
/// (the lower edge of cell 0: BEVDet's `grid_config` lower bound, LSS's `bx - dx / 2`) and cell
/// sizes, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelGrid {
    /// Lower edge of column 0 along x.
    pub x_min: f64,
    /// Lower edge of row 0 along y.
    pub y_min: f64,
    /// Lower edge of z-bin 0.
    pub z_min: f64,
    /// Cell size along x.
    pub dx: f64,
    /// Cell size along y.
    pub dy: f64,
    /// Cell size along z.
    pub dz: f64,
    /// Number of columns (x).
    pub nx: usize,
    /// Number of rows (y).
    pub ny: usize,
    /// Number of z-bins.
    pub nz: usize,
}

impl VoxelGrid {
    /// The grid of BEVDet's `grid_config`: `[lower, upper, step]` per axis, `n = round((upper -
    /// lower) / step)` (e.g. x, y `[-51.2, 51.2, 0.8]` -> 128, z `[-5, 3, 8]` -> 1).
    pub fn from_bounds(x: [f64; 3], y: [f64; 3], z: [f64; 3]) -> Result<Self> {
        let n = |a: [f64; 3], what: &str| -> Result<usize> {
            let v = ((a[1] - a[0]) / a[2]).round();
            if !(v.is_finite() && v >= 1.0 && a[2] > 0.0) {
                return Err(config_err("VoxelGrid", format!("{what} bounds {a:?}: need lower < upper and step > 0")));
            }
            Ok(v as usize)
        };
        let g = VoxelGrid { x_min: x[0], y_min: y[0], z_min: z[0], dx: x[2], dy: y[2], dz: z[2], nx: n(x, "x")?, ny: n(y, "y")?, nz: n(z, "z")? };
        g.validate()?;
        Ok(g)
    }

    /// Checks sizes are positive and finite, bounds finite and counts non-zero.
    pub fn validate(&self) -> Result<()> {
        for (what, lo, d, n) in [("x", self.x_min, self.dx, self.nx), ("y", self.y_min, self.dy, self.ny), ("z", self.z_min, self.dz, self.nz)] {
            if !(lo.is_finite() && d.is_finite() && d > 0.0 && n > 0) {
                return Err(config_err("VoxelGrid", format!("axis {what}: lower {lo}, size {d}, count {n} (need finite bounds, size > 0, count > 0)")));
            }
        }
        Ok(())
    }

    /// Cells of one sample: `nx * ny * nz`.
    pub fn num_cells(&self) -> usize {
        self.nx * self.ny * self.nz
    }

    /// The cell `[x, y, z]` of point `p` (x, y, z in metres): `floor((p - lower) / size)` per
    /// axis; `None` when outside `[0, n)` on any axis or not finite.
    pub fn cell_of(&self, p: [f64; 3]) -> Option<[usize; 3]> {
        #[inline(always)]
        fn axis(v: f64, lo: f64, d: f64, n: usize) -> Option<usize> {
            let f = ((v - lo) / d).floor();
            // false for NaN; the upper test in f64 avoids any overflow of the cast
            if f >= 0.0 && f < n as f64 {
                Some(f as usize)
            } else {
                None
            }
        }
        Some([axis(p[0], self.x_min, self.dx, self.nx)?, axis(p[1], self.y_min, self.dy, self.ny)?, axis(p[2], self.z_min, self.dz, self.nz)?])
    }
}

/// Frustum dims `(B, N, D, H, W)`.
type Dims5 = (usize, usize, usize, usize, usize);

#[derive(Debug)]
struct PlanData {
    dims: Dims5,
    grid: VoxelGrid,
    // kept points sorted by cell (stable: ascending depth index inside a cell)
    ranks_depth: Vec<u32>,
    ranks_feat: Vec<u32>,
    ranks_bev: Vec<u32>,
    /// Dense CSR of the cell grouping: the points of cell `k` are `cell_offsets[k]..cell_offsets[k + 1]`.
    cell_offsets: Vec<u32>,
    interval_starts: Vec<u32>,
    interval_lengths: Vec<u32>,
    // the same points grouped by context row (ascending depth bin inside a row)
    /// Dense CSR: the points of context row `r` are `feat_offsets[r]..feat_offsets[r + 1]`.
    feat_offsets: Vec<u32>,
    /// Position of each point of the row grouping in the cell-sorted order.
    feat_perm: Vec<u32>,
    /// Depth bin `d` of each point of the row grouping.
    feat_bin: Vec<u32>,
    /// Output cell of each point of the row grouping.
    feat_cell: Vec<u32>,
}

impl PlanData {
    fn total_cells(&self) -> usize {
        self.dims.0 * self.grid.num_cells()
    }
    fn rows(&self) -> usize {
        let (b, n, _, h, w) = self.dims;
        b * n * h * w
    }
}

/// Ranks precomputed from the geometry once per batch (no gradient): for every kept frustum
/// point its index into the flattened depth `[B, N, D, H, W]`, into the flattened context rows
/// `[B, N, H, W]`, and its output cell `b * nz * ny * nx + z * ny * nx + y * nx + x`; sorted by
/// cell with interval starts / lengths (forward and depth backward), plus the permutation and
/// intervals grouped by context row (context backward), as BEVPool v2 does. Cheap to clone
/// (shared).
#[derive(Debug, Clone)]
pub struct VoxelPoolPlan(Arc<PlanData>);

impl VoxelPoolPlan {
    /// `points`: `[B, N, D, H, W, 3]` f32 / f64 (x, y, z) of each frustum point in the BEV frame
    /// (any device; read to the host, detached). Cell index = `floor((p - lower) / size)` per axis
    /// (computed in f64); a point outside `[0, n)` on any axis (or non-finite) is dropped.
    pub fn new(points: &Tensor, grid: &VoxelGrid) -> Result<Self> {
        const OP: &str = "VoxelPoolPlan::new";
        let pd = check_rank(OP, "points", points, 6, "(B, N, D, H, W, 3)")?;
        if pd[5] != 3 {
            return Err(shape_err(OP, "points", "(B, N, D, H, W, 3) = (x, y, z)", pd));
        }
        grid.validate()?;
        let dims = (pd[0], pd[1], pd[2], pd[3], pd[4]);
        let (b, n, d, h, w) = dims;
        let np = b * n * d * h * w;
        let total_cells = b.checked_mul(grid.num_cells()).filter(|&c| c < u32::MAX as usize);
        let Some(total_cells) = total_cells else {
            return Err(config_err("VoxelGrid", format!("{b} x {} cells do not fit 32-bit ranks", grid.num_cells())));
        };
        if np >= u32::MAX as usize {
            return Err(shape_err(OP, "points", "fewer than 2^32 - 1 frustum points", pd));
        }
        let p = points.detach();
        let cells: Vec<u32> = match p.dtype() {
            DType::F32 => point_cells(&p.flatten_all()?.to_vec1::<f32>()?, grid, b),
            DType::F64 => point_cells(&p.flatten_all()?.to_vec1::<f64>()?, grid, b),
            _ => point_cells(&p.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?, grid, b),
        };
        Ok(VoxelPoolPlan(Arc::new(build_plan(dims, *grid, total_cells, &cells))))
    }

    /// Number of kept frustum points.
    pub fn num_kept(&self) -> usize {
        self.0.ranks_depth.len()
    }

    /// Number of frustum points `B * N * D * H * W` (kept or not).
    pub fn num_points(&self) -> usize {
        let (b, n, d, h, w) = self.0.dims;
        b * n * d * h * w
    }

    /// Frustum dims `(B, N, D, H, W)` the plan was built for.
    pub fn dims(&self) -> (usize, usize, usize, usize, usize) {
        self.0.dims
    }

    /// The grid.
    pub fn grid(&self) -> &VoxelGrid {
        &self.0.grid
    }

    /// Output cells of the batch: `B * nz * ny * nx`.
    pub fn num_cells(&self) -> usize {
        self.0.total_cells()
    }

    /// Output shape of a pooling with `c` context channels: `[B, nz * c, ny, nx]`.
    pub fn out_shape(&self, c: usize) -> (usize, usize, usize, usize) {
        let g = &self.0.grid;
        (self.0.dims.0, c * g.nz, g.ny, g.nx)
    }

    /// The number of kept frustum points in each output cell, `[B, nz, ny, nx]` f32 on `dev`
    /// (0 for an empty cell): the geometry's own density, independent of the depth distribution.
    pub fn point_counts(&self, dev: &Device) -> Result<Tensor> {
        let p = &self.0;
        let mut counts = vec![0f32; p.total_cells()];
        for (&start, &len) in p.interval_starts.iter().zip(&p.interval_lengths) {
            counts[p.ranks_bev[start as usize] as usize] = len as f32;
        }
        let g = &p.grid;
        Ok(Tensor::from_vec(counts, (p.dims.0, g.nz, g.ny, g.nx), dev)?)
    }

    /// Depth index (into the flattened `[B, N, D, H, W]`) of each kept point, in cell order.
    pub fn ranks_depth(&self) -> &[u32] {
        &self.0.ranks_depth
    }

    /// Context row (into the flattened `[B, N, H, W]`) of each kept point, in cell order.
    pub fn ranks_feat(&self) -> &[u32] {
        &self.0.ranks_feat
    }

    /// Output cell `b * nz * ny * nx + z * ny * nx + y * nx + x` of each kept point, ascending.
    pub fn ranks_bev(&self) -> &[u32] {
        &self.0.ranks_bev
    }

    /// Start (into the cell-sorted ranks) of each run of equal cell, one per non-empty cell.
    pub fn interval_starts(&self) -> &[u32] {
        &self.0.interval_starts
    }

    /// Length of each run of equal cell (same order as [`Self::interval_starts`]).
    pub fn interval_lengths(&self) -> &[u32] {
        &self.0.interval_lengths
    }

    /// Grouping by context row: the kept points of row `r` are `feat_perm()[feat_offsets()[r]..
    /// feat_offsets()[r + 1]]` (positions in the cell-sorted ranks), ascending depth bin. Length
    /// `B * N * H * W + 1`.
    pub fn feat_offsets(&self) -> &[u32] {
        &self.0.feat_offsets
    }

    /// Positions in the cell-sorted ranks of the points grouped by context row (see
    /// [`Self::feat_offsets`]).
    pub fn feat_perm(&self) -> &[u32] {
        &self.0.feat_perm
    }
}

/// The output cell of every frustum point (`u32::MAX` when dropped); `pts` is `[B, ..., 3]`
/// flattened, `b` batches of equal size.
fn point_cells<T: WithDType>(pts: &[T], grid: &VoxelGrid, b: usize) -> Vec<u32> {
    let per_batch = pts.len() / 3 / b.max(1);
    let (nx, ny, cells) = (grid.nx, grid.ny, grid.num_cells());
    let mut out = vec![u32::MAX; pts.len() / 3];
    out.par_chunks_mut(4096).enumerate().for_each(|(k, o)| {
        let i0 = k * 4096;
        for (j, c) in o.iter_mut().enumerate() {
            let i = i0 + j;
            let p = &pts[3 * i..3 * i + 3];
            if let Some([x, y, z]) = grid.cell_of([p[0].to_f64(), p[1].to_f64(), p[2].to_f64()]) {
                *c = ((i / per_batch) * cells + z * ny * nx + y * nx + x) as u32;
            }
        }
    });
    out
}

/// Both groupings from the per-point cells (counting sorts, stable).
fn build_plan(dims: Dims5, grid: VoxelGrid, total_cells: usize, cells: &[u32]) -> PlanData {
    let (b, n, d, h, w) = dims;
    let hw = h * w;
    let mut cell_offsets = vec![0u32; total_cells + 1];
    for &c in cells {
        if c != u32::MAX {
            cell_offsets[c as usize + 1] += 1;
        }
    }
    let mut interval_starts = Vec::new();
    let mut interval_lengths = Vec::new();
    for k in 0..total_cells {
        let len = cell_offsets[k + 1];
        if len > 0 {
            interval_starts.push(cell_offsets[k]);
            interval_lengths.push(len);
        }
        cell_offsets[k + 1] += cell_offsets[k];
    }
    let kept = cell_offsets[total_cells] as usize;
    let mut next: Vec<u32> = cell_offsets[..total_cells].to_vec();
    let mut ranks_depth = vec![0u32; kept];
    let mut ranks_feat = vec![0u32; kept];
    let mut ranks_bev = vec![0u32; kept];
    // position of each point in the cell order (only read for kept points)
    let mut pos = vec![0u32; cells.len()];
    let dhw = d * hw;
    for (i, &c) in cells.iter().enumerate() {
        if c == u32::MAX {
            continue;
        }
        let at = next[c as usize];
        next[c as usize] += 1;
        ranks_depth[at as usize] = i as u32;
        ranks_feat[at as usize] = ((i / dhw) * hw + i % hw) as u32;
        ranks_bev[at as usize] = c;
        pos[i] = at;
    }
    let rows = b * n * hw;
    let mut feat_offsets = Vec::with_capacity(rows + 1);
    let mut feat_perm = Vec::with_capacity(kept);
    let mut feat_bin = Vec::with_capacity(kept);
    let mut feat_cell = Vec::with_capacity(kept);
    feat_offsets.push(0u32);
    for r in 0..rows {
        let base = (r / hw) * dhw + r % hw;
        for k in 0..d {
            let i = base + k * hw;
            let c = cells[i];
            if c != u32::MAX {
                feat_perm.push(pos[i]);
                feat_bin.push(k as u32);
                feat_cell.push(c);
            }
        }
        feat_offsets.push(feat_perm.len() as u32);
    }
    PlanData { dims, grid, ranks_depth, ranks_feat, ranks_bev, cell_offsets, interval_starts, interval_lengths, feat_offsets, feat_perm, feat_bin, feat_cell }
}

/// Checks depth / context against the plan; returns C.
fn check(op: &'static str, depth: &Tensor, context: &Tensor, plan: &VoxelPoolPlan) -> Result<usize> {
    let (b, n, d, h, w) = plan.dims();
    let dd = depth.dims();
    if dd != [b, n, d, h, w] {
        return Err(shape_err(op, "depth", format!("(B, N, D, H, W) = ({b}, {n}, {d}, {h}, {w}) as the plan"), dd));
    }
    let cd = check_rank(op, "context", context, 5, "(B, N, H, W, C)")?;
    if cd[..4] != [b, n, h, w] {
        return Err(shape_err(op, "context", format!("(B, N, H, W, C) = ({b}, {n}, {h}, {w}, C) as the plan"), cd));
    }
    if depth.dtype() != context.dtype() {
        return Err(LayerError::Candle(candle_core::Error::DTypeMismatchBinaryOp { lhs: depth.dtype(), rhs: context.dtype(), op }));
    }
    Ok(cd[4])
}

/// LSS voxel pooling.
///
/// `depth`: `[B, N, D, H, W]` (e.g. the softmax depth distribution); `context`: `[B, N, H, W,
/// C]` (channel-last, as `bev_pool_v2`), same dtype; `plan` from the frustum of the same
/// `(B, N, D, H, W)`. Returns `[B, nz * C, ny, nx]`, channel `z * C + c` (z-major, BEVDet's; with
/// `nz = 1`, `[B, C, ny, nx]`): per cell, the sum over its points of `depth * context`.
/// Differentiable in both inputs (dropped points get zero gradient). On the CPU (f32 / f64)
/// this runs the fused kernel; elsewhere [`voxel_pool_composed`]. Like the crate's other fused
/// sampling kernels it does not look at `bevcon_kernels::with_composed_ops` (whose flag that
/// crate keeps private): call [`voxel_pool_composed`] for the composed path on the CPU. The
/// fused results do not depend on the number of threads (every sum runs in a fixed order).
pub fn voxel_pool(depth: &Tensor, context: &Tensor, plan: &VoxelPoolPlan) -> Result<Tensor> {
    let c = check("voxel_pool", depth, context, plan)?;
    if depth.device().is_cpu() && matches!(depth.dtype(), DType::F32 | DType::F64) {
        let op = VoxelPoolOp { plan: plan.0.clone(), c };
        let out = depth.contiguous()?.apply_op2(&context.contiguous()?, op)?;
        // the kernel writes channel-major `[B, C, nz, ny, nx]`; BEVDet stacks z-major
        let g = plan.0.grid;
        if g.nz == 1 {
            return Ok(out);
        }
        let b = plan.0.dims.0;
        return Ok(out.reshape((b, c, g.nz, g.ny, g.nx))?.permute((0, 2, 1, 3, 4))?.reshape((b, g.nz * c, g.ny, g.nx))?);
    }
    voxel_pool_composed(depth, context, plan)
}

/// Points per step of the composed path (bounds the (points x C) intermediate).
const COMPOSED_CHUNK_ELEMS: usize = 1 << 22;

/// [`voxel_pool`] composed from candle ops (any device, any float dtype): depth values and
/// context rows gathered with `index_select`, multiplied, `index_add`ed into a
/// `[B * nz * ny * nx, C]` table (in chunks of points), then reshaped / permuted to
/// `[B, nz * C, ny, nx]` (channel `z * C + c`). Same shapes as [`voxel_pool`]. With no kept
/// point the result is zeros that carry no gradient. Half-precision (f16 / bf16) inputs are
/// summed in an f32 table and the result cast back to their dtype.
pub fn voxel_pool_composed(depth: &Tensor, context: &Tensor, plan: &VoxelPoolPlan) -> Result<Tensor> {
    let c = check("voxel_pool_composed", depth, context, plan)?;
    let p = &plan.0;
    let dev = depth.device();
    let g = p.grid;
    let b = p.dims.0;
    let dflat = depth.flatten_all()?;
    let ctable = context.reshape((p.rows(), c))?;
    // A cell sums up to thousands of points: half-precision inputs accumulate in f32 (the
    // products are formed in the inputs' dtype, the output is cast back to it).
    let dt = depth.dtype();
    let acc = if matches!(dt, DType::F16 | DType::BF16) { DType::F32 } else { dt };
    let mut table = Tensor::zeros((p.total_cells(), c), acc, dev)?;
    let k = plan.num_kept();
    let step = (COMPOSED_CHUNK_ELEMS / c.max(1)).max(1);
    let mut s = 0;
    while s < k {
        let e = (s + step).min(k);
        let rd = Tensor::from_slice(&p.ranks_depth[s..e], e - s, dev)?;
        let rf = Tensor::from_slice(&p.ranks_feat[s..e], e - s, dev)?;
        let rb = Tensor::from_slice(&p.ranks_bev[s..e], e - s, dev)?;
        let dv = dflat.index_select(&rd, 0)?.unsqueeze(1)?;
        let src = ctable.index_select(&rf, 0)?.broadcast_mul(&dv)?.to_dtype(acc)?;
        table = table.index_add(&rb, &src, 0)?;
        s = e;
    }
    Ok(table.to_dtype(dt)?.reshape((b, g.nz, g.ny, g.nx, c))?.permute((0, 1, 4, 2, 3))?.reshape((b, g.nz * c, g.ny, g.nx))?)
}

// ---------------------------------------------------------------------------------------------
// Fused CPU kernels

/// Calls `$f::<$t, CC>($args)` with the channel count as a compile-time constant for the common
/// widths and `CC = 0` (read at run time) for any other; the sums are the same either way.
macro_rules! by_channels {
    ($c:expr, $f:ident, $t:ty, ($($a:expr),*)) => {
        match $c {
            16 => $f::<$t, 16>($($a),*),
            32 => $f::<$t, 32>($($a),*),
            64 => $f::<$t, 64>($($a),*),
            80 => $f::<$t, 80>($($a),*),
            128 => $f::<$t, 128>($($a),*),
            _ => $f::<$t, 0>($($a),*),
        }
    };
}

/// Channels per forward task: one 64-byte cache line of context per point.
const fn block_of<T>() -> usize {
    64 / std::mem::size_of::<T>()
}

/// Forward: `out[b, c, s] = sum over the points j of cell (b, s) of depth[rd_j] * ctx[rf_j, c]`,
/// `out` laid out `[B, C, S]` (S = nz * ny * nx). One task per (batch, block of channels): its
/// output planes are contiguous, its accumulators stay in registers, and each cell is one
/// interval of the cell-sorted ranks.
fn fwd<T: WithDType + Float>(p: &PlanData, depth: &[T], ctx: &[T], c: usize) -> Vec<T> {
    let s = p.grid.num_cells();
    let nb = p.dims.0;
    let mut out = vec![T::zero(); nb * c * s];
    if out.is_empty() {
        return out;
    }
    let cb = match std::mem::size_of::<T>() {
        4 => block_of::<f32>(),
        _ => block_of::<f64>(),
    };
    let blocks = c.div_ceil(cb);
    // chunks of one block of planes of one batch (the last block of a batch may be narrower)
    let mut tasks: Vec<(usize, usize, &mut [T])> = Vec::with_capacity(nb * blocks);
    for (bi, ob) in out.chunks_mut(c * s).enumerate() {
        let mut rest = ob;
        for k in 0..blocks {
            let c0 = k * cb;
            let wdt = cb.min(c - c0);
            let (head, tail) = rest.split_at_mut(wdt * s);
            tasks.push((bi, c0, head));
            rest = tail;
        }
    }
    tasks.into_par_iter().for_each(|(bi, c0, o)| {
        let wdt = o.len() / s;
        if wdt == 16 {
            fwd_block::<T, 16>(p, depth, ctx, c, bi, c0, o);
        } else if wdt == 8 {
            fwd_block::<T, 8>(p, depth, ctx, c, bi, c0, o);
        } else {
            fwd_block_any(p, depth, ctx, c, bi, c0, wdt, o);
        }
    });
    out
}

/// One forward task with `W` channels known at compile time.
fn fwd_block<T: WithDType + Float, const W: usize>(p: &PlanData, depth: &[T], ctx: &[T], c: usize, bi: usize, c0: usize, o: &mut [T]) {
    let s = p.grid.num_cells();
    let off = &p.cell_offsets[bi * s..=(bi + 1) * s];
    for cell in 0..s {
        let (j0, j1) = (off[cell] as usize, off[cell + 1] as usize);
        if j0 == j1 {
            continue;
        }
        let mut acc = [T::zero(); W];
        for j in j0..j1 {
            let wt = depth[p.ranks_depth[j] as usize];
            let row: &[T; W] = match ctx[p.ranks_feat[j] as usize * c + c0..][..W].try_into() {
                Ok(r) => r,
                Err(_) => continue, // unreachable: the slice has length W
            };
            for (a, v) in acc.iter_mut().zip(row) {
                *a = *a + wt * *v;
            }
        }
        for (k, a) in acc.iter().enumerate() {
            o[k * s + cell] = *a;
        }
    }
}

/// One forward task of any width (the narrow last block).
#[allow(clippy::too_many_arguments)]
fn fwd_block_any<T: WithDType + Float>(p: &PlanData, depth: &[T], ctx: &[T], c: usize, bi: usize, c0: usize, wdt: usize, o: &mut [T]) {
    let s = p.grid.num_cells();
    let off = &p.cell_offsets[bi * s..=(bi + 1) * s];
    let mut acc = vec![T::zero(); wdt];
    for cell in 0..s {
        let (j0, j1) = (off[cell] as usize, off[cell + 1] as usize);
        if j0 == j1 {
            continue;
        }
        acc.iter_mut().for_each(|a| *a = T::zero());
        for j in j0..j1 {
            let wt = depth[p.ranks_depth[j] as usize];
            let row = &ctx[p.ranks_feat[j] as usize * c + c0..][..wdt];
            for (a, v) in acc.iter_mut().zip(row) {
                *a = *a + wt * *v;
            }
        }
        for (k, a) in acc.iter().enumerate() {
            o[k * s + cell] = *a;
        }
    }
}

/// `src` `[nb, r, c]` -> `[nb, c, r]`, parallel over blocks of output rows, tiled for the cache.
fn transpose<T: WithDType + Float>(src: &[T], nb: usize, r: usize, c: usize) -> Vec<T> {
    let mut out = vec![T::zero(); nb * r * c];
    if out.is_empty() {
        return out;
    }
    // output rows (= source columns) per task: at least 16 (a cache line of f32 source), about
    // 16 K elements per task
    let cb = (16384 / r).clamp(16, 1 << 20).min(c);
    // tiles of 64 source rows x 16 source columns: each source row is read 16 contiguous
    // elements at a time (one cache line of f32), the 16 output rows being written stay in L1
    // (reading one column at a time would touch rows a power-of-two stride apart: L1 set
    // conflicts)
    const TI: usize = 64;
    const TJ: usize = 16;
    out.par_chunks_mut(r * c).enumerate().for_each(|(b, ob)| {
        let sb = &src[b * r * c..(b + 1) * r * c];
        ob.par_chunks_mut(cb * r).enumerate().for_each(|(t, oc)| {
            let j0 = t * cb;
            let nj = oc.len() / r;
            for i0 in (0..r).step_by(TI) {
                let i1 = (i0 + TI).min(r);
                for jt in (0..nj).step_by(TJ) {
                    let jn = TJ.min(nj - jt);
                    for i in i0..i1 {
                        let srow = &sb[i * c + j0 + jt..i * c + j0 + jt + jn];
                        for (jj, v) in srow.iter().enumerate() {
                            oc[(jt + jj) * r + i] = *v;
                        }
                    }
                }
            }
        });
    });
    out
}

/// Dot product with 8 independent accumulators (vectorises the reduction).
#[inline(always)]
fn dot<T: WithDType + Float>(a: &[T], b: &[T]) -> T {
    let mut acc = [T::zero(); 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for ((a, xv), yv) in acc.iter_mut().zip(x).zip(y) {
            *a = *a + *xv * *yv;
        }
    }
    let mut s = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s = s + *x * *y;
    }
    s
}

/// Backward from the output gradient `g` (`[B, C, S]`): (grad depth `[B, N, D, H, W]`, grad
/// context `[B * N * H * W, C]`).
fn bwd<T: WithDType + Float>(p: &PlanData, depth: &[T], ctx: &[T], g: &[T], c: usize) -> (Vec<T>, Vec<T>) {
    by_channels!(c, bwd_c, T, (p, depth, ctx, g, c))
}

/// [`bwd`] with `CC` channels known at compile time (`CC = 0`: `c` at run time). The output
/// gradient is first transposed cell-major (`[B * S, C]`); then one pass over the context rows
/// (tasks of consecutive rows, grouped by the plan's row intervals): for each point j of row r,
/// `grad_depth[rd_j] = dot(gT[cell_j], ctx[r])` and `grad_ctx[r] += depth[rd_j] * gT[cell_j]`.
/// The depth gradient is written row-major `[B * N * H * W, D]` by the same tasks and transposed
/// to `[B, N, D, H, W]` at the end. Dropped points keep zero.
fn bwd_c<T: WithDType + Float, const CC: usize>(p: &PlanData, depth: &[T], ctx: &[T], g: &[T], c_rt: usize) -> (Vec<T>, Vec<T>) {
    let c = if CC == 0 { c_rt } else { CC };
    let (nb, n, d, h, w) = p.dims;
    let hw = h * w;
    let s = p.grid.num_cells();
    let rows = p.rows();
    let gt = transpose(g, nb, c, s);
    let mut gctx = vec![T::zero(); rows * c];
    let mut gd_rows = vec![T::zero(); rows * d];
    if rows > 0 && c > 0 && d > 0 {
        let per = (rows / (rayon::current_num_threads().max(1) * 16)).clamp(8, 4096);
        gctx.par_chunks_mut(per * c).zip(gd_rows.par_chunks_mut(per * d)).enumerate().for_each(|(t, (gc, gdr))| {
            let r0 = t * per;
            for (k, (gc_row, gd_row)) in gc.chunks_exact_mut(c).zip(gdr.chunks_exact_mut(d)).enumerate() {
                let r = r0 + k;
                let (j0, j1) = (p.feat_offsets[r] as usize, p.feat_offsets[r + 1] as usize);
                if j0 == j1 {
                    continue;
                }
                let base = (r / hw) * d * hw + r % hw;
                let crow = &ctx[r * c..r * c + c];
                for j in j0..j1 {
                    let bin = p.feat_bin[j] as usize;
                    let grow = &gt[p.feat_cell[j] as usize * c..][..c];
                    gd_row[bin] = dot(grow, crow);
                    let wt = depth[base + bin * hw];
                    for (o, v) in gc_row.iter_mut().zip(grow) {
                        *o = *o + wt * *v;
                    }
                }
            }
        });
    }
    (transpose(&gd_rows, nb * n, hw, d), gctx)
}


/// The fused op: arg 1 = depth `[B, N, D, H, W]`, arg 2 = context `[B, N, H, W, C]`, both
/// contiguous; output `[B, C * nz, ny, nx]`.
struct VoxelPoolOp {
    plan: Arc<PlanData>,
    c: usize,
}

impl CustomOp2 for VoxelPoolOp {
    fn name(&self) -> &'static str {
        "bevcon-voxel-pool"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let p = &*self.plan;
        let g = p.grid;
        let shape = Shape::from((p.dims.0, self.c * g.nz, g.ny, g.nx));
        match s1.dtype() {
            DType::F32 => Ok((CpuStorage::F32(fwd::<f32>(p, slice(s1, l1, "depth")?, slice(s2, l2, "context")?, self.c)), shape)),
            DType::F64 => Ok((CpuStorage::F64(fwd::<f64>(p, slice(s1, l1, "depth")?, slice(s2, l2, "context")?, self.c)), shape)),
            dt => candle_core::bail!("voxel_pool cpu kernel: unsupported dtype {dt:?}"),
        }
    }

    fn bwd(&self, depth: &Tensor, ctx: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        fn run<T: WithDType + Float>(op: &VoxelPoolOp, depth: &Tensor, ctx: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
            let (gd, gc) = with_data::<T, _>(depth, |dv| with_data::<T, _>(ctx, |cv| with_data::<T, _>(grad, |gv| Ok(bwd(&op.plan, dv, cv, gv, op.c)))))?;
            let dev = depth.device();
            Ok((Some(Tensor::from_vec(gd, depth.shape(), dev)?), Some(Tensor::from_vec(gc, ctx.shape(), dev)?)))
        }
        match depth.dtype() {
            DType::F32 => run::<f32>(self, depth, ctx, grad),
            DType::F64 => run::<f64>(self, depth, ctx, grad),
            dt => candle_core::bail!("voxel_pool cpu kernel: unsupported dtype {dt:?}"),
        }
    }
}
