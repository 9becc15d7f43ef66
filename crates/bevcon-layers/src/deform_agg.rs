//! Sparse4D's deformable feature aggregation: every keypoint, projected into each camera, is
//! sampled bilinearly on every level of that camera's feature maps and the samples are summed
//! with per-(camera, level, group) weights. Equal to the reference's `feature_sampling` (one
//! `F.grid_sample(fm.flatten(0, 1), 2 * points - 1, mode="bilinear", padding_mode="zeros",
//! align_corners=False)` per level) followed by `multi_view_level_fusion` (weights times
//! features, summed over cameras and levels per channel group), i.e. its CUDA
//! `DeformableAggregationFunction`.
//!
//! The neck levels are flattened once per forward into an [`AggregationMaps`] table, channel-last
//! and level-major (`[sum_l B * N * H_l * W_l, C]`), which the six decoder layers all sample; the
//! table keeps the autograd link to the level tensors. [`deformable_aggregation`] runs, on the CPU
//! (f32 / f64), a fused kernel (a candle `CustomOp3`: forward in parallel over the `B * K`
//! output rows, backward in parallel over (level, batch, camera) table regions, so no atomics and
//! results that do not depend on the thread count; no `[B, K, N, L, C]` tensor is ever built),
//! and [`deformable_aggregation_composed`] everywhere else (per level, `gather_bilinear` on the
//! table: corner indices and masks without gradient, fractional weights differentiable, then the
//! group weights; chunked over keypoints). The tests check both paths agree, values and the three
//! gradients, and match a PyTorch transcription of the reference.

use candle_core::{DType, Tensor};

use crate::cpu_kernels::{agg_table_cpu, deform_agg_cpu, AggDims};
use crate::error::{check_rank, config_err, shape_err, Result};
use crate::sampling::{gather_bilinear, index_dtype, to_coords, MapGeom, OutOfBounds};

/// The image feature maps of a batch, flattened once per forward into one table so the six
/// decoder layers sample the same table: built from the neck levels, each `[B, N, C, H_l, W_l]`
/// (finest first). Differentiable: gradient reaches the level tensors.
///
/// Layout: one `[T, C]` table, level-major, channel-last: pixel `(y, x)` of level `l`, camera
/// `n`, sample `b` is row `offset_l + (b * N + n) * H_l * W_l + y * W_l + x`, with `offset_l` the
/// rows of the levels before `l`. Cheap to clone (the table is shared).
#[derive(Debug, Clone)]
pub struct AggregationMaps {
    table: Tensor,
    shapes: Vec<(usize, usize)>,
    offsets: Vec<usize>,
    b: usize,
    n: usize,
    c: usize,
}

impl AggregationMaps {
    /// Flattens `levels` (each `[B, N, C, H_l, W_l]`, same B, N, C, dtype and device; at least
    /// one) into the table. On the CPU (f32 / f64) with one fused transposing op (forward and
    /// backward; the graph keeps no per-level copies); elsewhere `permute` + `contiguous` + `cat`.
    pub fn new(levels: &[Tensor]) -> Result<Self> {
        const OP: &str = "AggregationMaps::new";
        let Some(first) = levels.first() else {
            return Err(shape_err(OP, "levels", "at least one level (B, N, C, H, W)", &[]));
        };
        let d0 = check_rank(OP, "levels", first, 5, "(B, N, C, H, W)")?;
        let (b, n, c) = (d0[0], d0[1], d0[2]);
        let (dtype, dev) = (first.dtype(), first.device().clone());
        let mut shapes = Vec::with_capacity(levels.len());
        let mut offsets = Vec::with_capacity(levels.len());
        let mut rows = 0usize;
        for (i, lv) in levels.iter().enumerate() {
            let d = check_rank(OP, "levels", lv, 5, "(B, N, C, H, W)")?;
            if d[..3] != [b, n, c] {
                return Err(shape_err(OP, "levels", format!("level {i}: ({b}, {n}, {c}, H, W) as level 0"), d));
            }
            if lv.dtype() != dtype || !lv.device().same_device(&dev) {
                return Err(config_err("AggregationMaps", format!("level {i} is {:?} on {:?}, level 0 {dtype:?} on {dev:?}", lv.dtype(), lv.device())));
            }
            shapes.push((d[3], d[4]));
            offsets.push(rows);
            rows += b * n * d[3] * d[4];
        }
        let table = if dev.is_cpu() && matches!(dtype, DType::F32 | DType::F64) {
            agg_table_cpu(levels)?
        } else {
            let mut tables = Vec::with_capacity(levels.len());
            for (lv, &(h, w)) in levels.iter().zip(&shapes) {
                tables.push(lv.permute((0, 1, 3, 4, 2))?.contiguous()?.reshape((b * n * h * w, c))?);
            }
            if tables.len() == 1 {
                tables.remove(0)
            } else {
                Tensor::cat(&tables, 0)?
            }
        };
        Ok(AggregationMaps { table, shapes, offsets, b, n, c })
    }

    /// Batch size B.
    pub fn batch(&self) -> usize {
        self.b
    }

    /// Cameras N.
    pub fn cams(&self) -> usize {
        self.n
    }

    /// Levels L.
    pub fn levels(&self) -> usize {
        self.shapes.len()
    }

    /// Channels C.
    pub fn channels(&self) -> usize {
        self.c
    }

    /// `(H_l, W_l)` of each level.
    pub fn spatial_shapes(&self) -> &[(usize, usize)] {
        &self.shapes
    }

    /// The flattened `[T, C]` table (layout in the type's documentation).
    pub fn table(&self) -> &Tensor {
        &self.table
    }

    fn dims(&self, k: usize, g: usize) -> AggDims {
        AggDims { b: self.b, n: self.n, c: self.c, k, g, shapes: self.shapes.clone(), offsets: self.offsets.clone() }
    }
}

/// Checks `points` / `weights` against the maps; returns (K, G).
fn check(op: &'static str, maps: &AggregationMaps, points: &Tensor, weights: &Tensor) -> Result<(usize, usize)> {
    let (b, n, c, l) = (maps.b, maps.n, maps.c, maps.levels());
    let pd = check_rank(op, "points", points, 4, "(B, K, N, 2)")?;
    if pd[0] != b || pd[2] != n || pd[3] != 2 {
        return Err(shape_err(op, "points", format!("(B, K, N, 2) = ({b}, K, {n}, 2) as the maps"), pd));
    }
    let k = pd[1];
    let wd = check_rank(op, "weights", weights, 5, "(B, K, N, L, G)")?;
    if wd[..4] != [b, k, n, l] || wd[4] == 0 || c % wd[4] != 0 {
        return Err(shape_err(op, "weights", format!("(B, K, N, L, G) = ({b}, {k}, {n}, {l}, G) with G dividing C = {c}"), wd));
    }
    Ok((k, wd[4]))
}

/// Sparse4D's sampling and weighting (the reference's `feature_sampling` +
/// `multi_view_level_fusion`, equal to its CUDA `DeformableAggregationFunction`):
/// - `points`: `[B, K, N, 2]` keypoint k projected into camera n, normalised image coordinates
///   (x / W_img, y / H_img; outside [0, 1] reads zeros);
/// - `weights`: `[B, K, N, L, G]` (already softmaxed by the caller), G groups of C / G channels.
///
/// Output `[B, K, C]`: out[b,k,c] = sum_{n,l} weights[b,k,n,l,g(c)] * bilinear(level_l[b,n,c], points[b,k,n]),
/// g(c) = c / (C / G), with `torch.nn.functional.grid_sample(..., mode="bilinear", padding_mode="zeros",
/// align_corners=False)` semantics on grid = 2 * points - 1 (pixel x = px * W_l - 0.5).
/// Differentiable in the maps, the points and the weights. CPU f32/f64: a fused kernel; other
/// devices (and half precision on the CPU): [`deformable_aggregation_composed`]. The fused
/// kernel converts `points` and `weights` to the maps' dtype (f32 / f64); the composed path
/// keeps the points in f32 (f64) for a half-precision table and converts the weights to the
/// table's dtype. The fused results do not depend on the number of threads.
pub fn deformable_aggregation(maps: &AggregationMaps, points: &Tensor, weights: &Tensor) -> Result<Tensor> {
    let (k, g) = check("deformable_aggregation", maps, points, weights)?;
    let dt = maps.table.dtype();
    if maps.table.device().is_cpu() && matches!(dt, DType::F32 | DType::F64) {
        return deform_agg_cpu(&maps.table, maps.dims(k, g), &points.to_dtype(dt)?, &weights.to_dtype(dt)?);
    }
    deformable_aggregation_composed(maps, points, weights)
}

/// Elements of the `(B * K_chunk * N, C)` samples of one level per step of the composed path
/// (its gather temporaries are about 4x this).
const COMPOSED_CHUNK_ELEMS: usize = 1 << 22;

/// [`deformable_aggregation`] composed from candle ops (any device, any float dtype): per level,
/// [`gather_bilinear`] on the table, times the group weights, summed over cameras and levels;
/// chunked over keypoints so the per-level samples stay near `2^22` values.
pub fn deformable_aggregation_composed(maps: &AggregationMaps, points: &Tensor, weights: &Tensor) -> Result<Tensor> {
    let chunk = (COMPOSED_CHUNK_ELEMS / (maps.b * maps.n * maps.c).max(1)).max(1);
    deformable_aggregation_composed_chunked(maps, points, weights, chunk)
}

/// [`deformable_aggregation_composed`] with an explicit chunk of `chunk_k` keypoints per step
/// (results do not depend on it beyond rounding; the tests use it to exercise the chunking).
pub fn deformable_aggregation_composed_chunked(maps: &AggregationMaps, points: &Tensor, weights: &Tensor, chunk_k: usize) -> Result<Tensor> {
    let (k, g) = check("deformable_aggregation_composed", maps, points, weights)?;
    // The points stay in f32 (f64) whatever the maps' dtype (crate::sampling's module doc); the
    // group weights take the maps' dtype.
    let points = to_coords(points)?;
    let weights = weights.to_dtype(maps.table.dtype())?;
    let chunk_k = chunk_k.max(1);
    if k <= chunk_k {
        return composed_block(maps, &points, &weights, g);
    }
    let mut outs = Vec::with_capacity(k.div_ceil(chunk_k));
    let mut s = 0;
    while s < k {
        let len = chunk_k.min(k - s);
        outs.push(composed_block(maps, &points.narrow(1, s, len)?, &weights.narrow(1, s, len)?, g)?);
        s += len;
    }
    Ok(Tensor::cat(&outs, 1)?)
}

/// One chunk of keypoints: points `[B, k, N, 2]`, weights `[B, k, N, L, G]` -> `[B, k, C]`.
fn composed_block(maps: &AggregationMaps, points: &Tensor, weights: &Tensor, g: usize) -> Result<Tensor> {
    let (b, k, n, _) = points.dims4()?;
    let c = maps.c;
    let dev = maps.table.device();
    let rows = maps.table.dim(0)?;
    // row arithmetic in a float type that holds every row index exactly
    let idx_dt = index_dtype(rows, points.dtype());
    let px = points.narrow(3, 0, 1)?.flatten_all()?;
    let py = points.narrow(3, 1, 1)?.flatten_all()?;
    // camera block (b * N + n) of each point (b, k, n)
    let bn: Vec<f64> = (0..b * k * n).map(|i| ((i / (k * n)) * n + i % n) as f64).collect();
    let bn = Tensor::from_vec(bn, b * k * n, &candle_core::Device::Cpu)?.to_dtype(idx_dt)?.to_device(dev)?;
    let mut out: Option<Tensor> = None;
    for (l, &(h, w)) in maps.shapes.iter().enumerate() {
        let x = px.affine(w as f64, -0.5)?;
        let y = py.affine(h as f64, -0.5)?;
        let base = bn.affine((h * w) as f64, maps.offsets[l] as f64)?;
        let s = gather_bilinear(&maps.table, &x, &y, &base, MapGeom { h, w, row_stride: 1 }, OutOfBounds::Zeros, None, usize::MAX)?;
        let s = s.reshape((b, k, n, g, c / g))?;
        let wl = weights.narrow(3, l, 1)?.reshape((b, k, n, g, 1))?;
        let s = s.broadcast_mul(&wl)?.sum(2)?; // (b, k, g, c / g)
        out = Some(match out {
            None => s,
            Some(o) => (o + s)?,
        });
    }
    match out {
        Some(o) => Ok(o.reshape((b, k, c))?),
        None => Err(shape_err("deformable_aggregation_composed", "maps", "at least one level", &[])),
    }
}
