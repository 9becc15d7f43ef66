//! Host-side geometry (no gradient flows through calibration): BEV reference points, pillar
//! points projected into every camera (which BEV queries each camera sees), and the ego-motion
//! alignment of the previous BEV.

use bevcon_core::rig::BevGrid;

/// Depth below which a projected point is behind the camera (the reference's `eps`).
pub const DEPTH_EPS: f64 = 1e-5;

/// Normalised 2D reference points of the BEV queries, `[H * W]` of `(x, y)` in (0, 1):
/// query `row * W + col` sits at `((col + 0.5) / W, (row + 0.5) / H)` (row = y, col = x, as
/// [`BevGrid`]).
pub fn ref_2d(h: usize, w: usize) -> Vec<[f32; 2]> {
    let mut v = Vec::with_capacity(h * w);
    for r in 0..h {
        for c in 0..w {
            v.push([((c as f64 + 0.5) / w as f64) as f32, ((r as f64 + 0.5) / h as f64) as f32]);
        }
    }
    v
}

/// Pillar points of every BEV query, metres in the BEV frame, `[H * W][D]`: cell centre
/// `(x, y)` and heights `z_min + (z_max - z_min) * linspace(0.5, Z - 0.5, D) / Z` with
/// `Z = z_max - z_min` (for the default range: `linspace(0.5, 7.5, 4) / 8` of the range).
pub fn pillar_points(grid: &BevGrid, z_range: (f64, f64), d: usize) -> Vec<Vec<[f64; 3]>> {
    let (z0, z1) = z_range;
    let zr = z1 - z0;
    let zs: Vec<f64> = (0..d)
        .map(|i| {
            let t = if d > 1 { 0.5 + (zr - 1.0) * i as f64 / (d - 1) as f64 } else { 0.5 };
            z0 + zr * (t / zr)
        })
        .collect();
    let mut v = Vec::with_capacity(grid.h * grid.w);
    for r in 0..grid.h {
        let y = grid.y_min + (r as f64 + 0.5) * grid.dy();
        for c in 0..grid.w {
            let x = grid.x_min + (c as f64 + 0.5) * grid.dx();
            v.push(zs.iter().map(|&z| [x, y, z]).collect());
        }
    }
    v
}

/// Which BEV queries each camera sees, rebatched as the reference's spatial cross-attention
/// does: for every (sample, camera) the queries with at least one valid pillar point, padded
/// to the largest count.
#[derive(Debug, Clone)]
pub struct CameraHits {
    /// Samples.
    pub batch: usize,
    /// Cameras.
    pub cams: usize,
    /// Queries per sample (`H * W`).
    pub queries: usize,
    /// Pillar points per query.
    pub depth: usize,
    /// The padded number of queries per (sample, camera) (at least 1).
    pub max_len: usize,
    /// `[B * N * max_len]` row of the flattened `[B * H * W, C]` queries for each slot
    /// (padding slots point at row 0 of their sample).
    pub gather: Vec<u32>,
    /// `[B * N * max_len]` destination row of each slot in a `[B * H * W + 1, C]` table
    /// (padding slots go to the last, dump row).
    pub scatter: Vec<u32>,
    /// `[B * N * max_len * D * 2]` normalised image coordinates `(u, v)` of each slot's pillar
    /// points (clamped to [-1e4, 1e4]; padding slots far outside).
    pub refs: Vec<f32>,
    /// `[B * H * W]` number of cameras that see each query, at least 1 (the divisor).
    pub count: Vec<f32>,
    /// `[B][N]` number of queries each camera sees.
    pub hits: Vec<Vec<usize>>,
}

impl CameraHits {
    /// Projects every pillar point through `bev_to_img` (`[B * N * 16]` row-major 4x4 matrices,
    /// BEV frame -> `(u d, v d, d, 1)` network-input pixels), divides by `max(d, eps)` and by
    /// the padded image size `(h, w)`; a point is valid when `d > eps` and `0 < u, v < 1`.
    pub fn compute(bev_to_img: &[f32], batch: usize, cams: usize, image_hw: (usize, usize), points: &[Vec<[f64; 3]>]) -> Self {
        let q = points.len();
        let d = points.first().map(|p| p.len()).unwrap_or(0);
        let (ih, iw) = (image_hw.0 as f64, image_hw.1 as f64);
        // uv[b][n][query][z] and any-valid flags
        let mut uv = vec![0f32; batch * cams * q * d * 2];
        let mut any = vec![false; batch * cams * q];
        let mut hits = vec![vec![0usize; cams]; batch];
        let mut count = vec![0f32; batch * q];
        for b in 0..batch {
            for n in 0..cams {
                let m = &bev_to_img[(b * cams + n) * 16..(b * cams + n + 1) * 16];
                let m: Vec<f64> = m.iter().map(|&x| x as f64).collect();
                for (qi, pts) in points.iter().enumerate() {
                    let mut seen = false;
                    for (zi, p) in pts.iter().enumerate() {
                        let x = m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3];
                        let y = m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7];
                        let z = m[8] * p[0] + m[9] * p[1] + m[10] * p[2] + m[11];
                        let dd = z.max(DEPTH_EPS);
                        let u = x / dd / iw;
                        let v = y / dd / ih;
                        let ok = z > DEPTH_EPS && u > 0.0 && u < 1.0 && v > 0.0 && v < 1.0;
                        seen |= ok;
                        let o = ((((b * cams + n) * q + qi) * d) + zi) * 2;
                        let cl = |t: f64| if t.is_finite() { t.clamp(-1e4, 1e4) as f32 } else { -1e4 };
                        uv[o] = cl(u);
                        uv[o + 1] = cl(v);
                    }
                    if seen {
                        any[(b * cams + n) * q + qi] = true;
                        hits[b][n] += 1;
                        count[b * q + qi] += 1.0;
                    }
                }
            }
        }
        let max_len = hits.iter().flatten().copied().max().unwrap_or(0).max(1);
        let slots = batch * cams * max_len;
        let dump = (batch * q) as u32;
        let mut gather = vec![0u32; slots];
        let mut scatter = vec![dump; slots];
        let mut refs = vec![-1e4f32; slots * d * 2];
        for b in 0..batch {
            for n in 0..cams {
                let base = (b * cams + n) * max_len;
                for s in 0..max_len {
                    gather[base + s] = (b * q) as u32;
                }
                let mut s = 0;
                for qi in 0..q {
                    if any[(b * cams + n) * q + qi] {
                        gather[base + s] = (b * q + qi) as u32;
                        scatter[base + s] = (b * q + qi) as u32;
                        let src = ((b * cams + n) * q + qi) * d * 2;
                        let dst = (base + s) * d * 2;
                        refs[dst..dst + d * 2].copy_from_slice(&uv[src..src + d * 2]);
                        s += 1;
                    }
                }
            }
        }
        for c in count.iter_mut() {
            *c = c.max(1.0);
        }
        Self { batch, cams, queries: q, depth: d, max_len, gather, scatter, refs, count, hits }
    }
}

/// The alignment of the previous BEV to the current frame, as the reference does it: the
/// previous map is rotated (nearest neighbour, zero fill, about the ego origin) by the linear
/// part `A` of `prev_to_cur`, and TSA's reference points into it are shifted by the
/// translation `t` (so the current cell at `p` reads the previous map at `A^-1 (p - t)`).
#[derive(Debug, Clone)]
pub struct TemporalAlign {
    /// `[B * H * W]` row of a `[B * H * W + 1, C]` table (previous BEV, flattened, plus a zero
    /// row) for every cell of the rotated map.
    pub gather: Vec<u32>,
    /// `[B]` shift `(dx, dy)` of the normalised reference points into the rotated map.
    pub shift: Vec<[f32; 2]>,
}

impl TemporalAlign {
    /// From `prev_to_cur` (`[B * 16]`, row-major 4x4 per sample) on `grid`.
    pub fn compute(prev_to_cur: &[f32], batch: usize, grid: &BevGrid) -> Self {
        let (h, w) = (grid.h, grid.w);
        let hw = h * w;
        let zero_row = (batch * hw) as u32;
        let mut gather = vec![zero_row; batch * hw];
        let mut shift = vec![[0f32; 2]; batch];
        for b in 0..batch {
            let m: Vec<f64> = prev_to_cur[b * 16..(b + 1) * 16].iter().map(|&x| x as f64).collect();
            let (a, bb, c, d) = (m[0], m[1], m[4], m[5]);
            let det = a * d - bb * c;
            let inv = if det.abs() > 1e-12 { [d / det, -bb / det, -c / det, a / det] } else { [1.0, 0.0, 0.0, 1.0] };
            let (tx, ty) = (m[3], m[7]);
            shift[b] = [(-tx / (grid.x_max - grid.x_min)) as f32, (-ty / (grid.y_max - grid.y_min)) as f32];
            for r in 0..h {
                let y = grid.y_min + (r as f64 + 0.5) * grid.dy();
                for col in 0..w {
                    let x = grid.x_min + (col as f64 + 0.5) * grid.dx();
                    let sx = inv[0] * x + inv[1] * y;
                    let sy = inv[2] * x + inv[3] * y;
                    let (fc, fr) = grid.to_cell(sx, sy);
                    // nearest pixel centre (grid_sample nearest, align_corners=False)
                    let ci = (fc - 0.5).round();
                    let ri = (fr - 0.5).round();
                    if ci >= 0.0 && ri >= 0.0 && (ci as usize) < w && (ri as usize) < h {
                        gather[b * hw + r * w + col] = (b * hw + ri as usize * w + ci as usize) as u32;
                    }
                }
            }
        }
        Self { gather, shift }
    }
}
