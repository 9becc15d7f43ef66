//! LSS voxel pooling: the plan (floor semantics, ranks, intervals), values by hand, fused CPU
//! kernel vs composed path, finite differences.

use bevcon_layers::voxel_pool::{voxel_pool, voxel_pool_composed, VoxelGrid, VoxelPoolPlan};
use candle_core::{DType, Device, Tensor};

use crate::common::*;

fn pool(composed: bool, d: &Tensor, c: &Tensor, p: &VoxelPoolPlan) -> Tensor {
    if composed {
        voxel_pool_composed(d, c, p).unwrap()
    } else {
        voxel_pool(d, c, p).unwrap()
    }
}

/// Expected pooling by explicit loops over every frustum point: (output [B, C * nz, ny, nx]
/// flattened, grad depth, grad context) of `sum(out * g)`.
#[allow(clippy::type_complexity)]
fn by_hand(pts: &[f64], dims: [usize; 5], grid: &VoxelGrid, depth: &[f64], ctx: &[f64], c: usize, g: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let [b, n, d, h, w] = dims;
    let (nx, ny, nz) = (grid.nx, grid.ny, grid.nz);
    let mut out = vec![0.0; b * c * nz * ny * nx];
    let mut gd = vec![0.0; depth.len()];
    let mut gc = vec![0.0; ctx.len()];
    for bi in 0..b {
        for ni in 0..n {
            for di in 0..d {
                for hi in 0..h {
                    for wi in 0..w {
                        let i = (((bi * n + ni) * d + di) * h + hi) * w + wi;
                        let r = ((bi * n + ni) * h + hi) * w + wi;
                        let p = &pts[3 * i..3 * i + 3];
                        let fl = |v: f64, lo: f64, s: f64| ((v - lo) / s).floor();
                        let (x, y, z) = (fl(p[0], grid.x_min, grid.dx), fl(p[1], grid.y_min, grid.dy), fl(p[2], grid.z_min, grid.dz));
                        let inside = |v: f64, m: usize| v >= 0.0 && v < m as f64; // false for NaN
                        if !(inside(x, nx) && inside(y, ny) && inside(z, nz)) {
                            continue;
                        }
                        let (x, y, z) = (x as usize, y as usize, z as usize);
                        for ci in 0..c {
                            let o = (((bi * nz + z) * c + ci) * ny + y) * nx + x;
                            out[o] += depth[i] * ctx[r * c + ci];
                            gd[i] += g[o] * ctx[r * c + ci];
                            gc[r * c + ci] += g[o] * depth[i];
                        }
                    }
                }
            }
        }
    }
    (out, gd, gc)
}

fn vec_of(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

fn assert_vec_close(a: &[f64], b: &[f64], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{what}[{i}]: {x} vs {y}");
    }
}

/// B = 1, N = 2, D = 2, H = 1, W = 2 (8 frustum points) on a 3 x 2 x 1 grid of unit cells
/// (z in [0, 2)). Point order (n, d, w).
fn tiny_points() -> Vec<f64> {
    vec![
        0.5, 0.5, 0.5, // n0 d0 w0 -> cell (0, 0)
        0.9, 0.2, 1.0, // n0 d0 w1 -> cell (0, 0)
        3.2, 0.5, 0.5, // n0 d1 w0 -> x out of range (>= nx)
        1.5, 1.5, -0.1, // n0 d1 w1 -> below z_min
        f64::NAN, 0.5, 0.5, // n1 d0 w0 -> NaN, dropped
        0.1, 0.7, 1.9, // n1 d0 w1 -> cell (0, 0)
        2.5, 1.2, 0.0, // n1 d1 w0 -> cell (2, 1)
        -0.05, 0.5, 0.5, // n1 d1 w1 -> x = -0.05: floor -1, dropped (truncation would keep it)
    ]
}

fn tiny_grid(nz: usize) -> VoxelGrid {
    VoxelGrid { x_min: 0.0, y_min: 0.0, z_min: 0.0, dx: 1.0, dy: 1.0, dz: 2.0 / nz as f64, nx: 3, ny: 2, nz }
}

#[test]
fn voxel_pool_tiny_case_by_hand_both_paths_values_and_gradients() {
    let dims = [1usize, 2, 2, 1, 2];
    let pts = tiny_points();
    let grid = tiny_grid(1);
    let c = 3;
    let depth: Vec<f64> = (0..8).map(|i| 0.1 * (i + 1) as f64).collect(); // [1, 2, 2, 1, 2]
    let ctx: Vec<f64> = (0..2 * 2 * c).map(|i| 1.0 + i as f64).collect(); // [1, 2, 1, 2, 3]
    let g: Vec<f64> = (0..c * 2 * 3).map(|i| 0.5 - 0.1 * i as f64).collect(); // [1, 3, 2, 3]
    let (want, want_gd, want_gc) = by_hand(&pts, dims, &grid, &depth, &ctx, c, &g);
    // real values: cell (x 0, y 0) = 0.1 * ctx[n0 w0] + 0.2 * ctx[n0 w1] + 0.6 * ctx[n1 w1];
    // cell (x 2, y 1) = 0.7 * ctx[n1 w0]; everything else 0
    let c00 = [0.1 * 1.0 + 0.2 * 4.0 + 0.6 * 10.0, 0.1 * 2.0 + 0.2 * 5.0 + 0.6 * 11.0, 0.1 * 3.0 + 0.2 * 6.0 + 0.6 * 12.0];
    let c21 = [0.7 * 7.0, 0.7 * 8.0, 0.7 * 9.0];
    for ci in 0..c {
        for cell in 0..6 {
            let v = want[ci * 6 + cell];
            let e = if cell == 0 { c00[ci] } else if cell == 5 { c21[ci] } else { 0.0 };
            assert!((v - e).abs() < 1e-12, "hand loop c{ci} cell{cell}: {v} vs {e}");
        }
    }
    // depth gradient of the dropped points is zero
    for i in [2usize, 3, 4, 7] {
        assert_eq!(want_gd[i], 0.0);
    }
    let pts_t = Tensor::from_vec(pts.clone(), (1, 2, 2, 1, 2, 3), &Device::Cpu).unwrap();
    let plan = VoxelPoolPlan::new(&pts_t, &grid).unwrap();
    assert_eq!(plan.num_kept(), 4);
    assert_eq!(plan.num_points(), 8);
    assert_eq!(plan.out_shape(c), (1, 3, 2, 3));
    let dt = Tensor::from_vec(depth.clone(), (1, 2, 2, 1, 2), &Device::Cpu).unwrap();
    let ct = Tensor::from_vec(ctx.clone(), (1, 2, 1, 2, c), &Device::Cpu).unwrap();
    let gt = Tensor::from_vec(g.clone(), (1, c, 2, 3), &Device::Cpu).unwrap();
    for dtype in [DType::F64, DType::F32] {
        let tol = if dtype == DType::F64 { 1e-12 } else { 1e-6 };
        for composed in [false, true] {
            let ins = [dt.to_dtype(dtype).unwrap(), ct.to_dtype(dtype).unwrap()];
            let (out, gr) = grads_of(&ins, &gt.to_dtype(dtype).unwrap(), |v| pool(composed, &v[0], &v[1], &plan));
            assert_eq!(out.dims(), [1, 3, 2, 3]);
            let what = format!("composed={composed} {dtype:?}");
            assert_vec_close(&vec_of(&out), &want, tol, &format!("out {what}"));
            assert_vec_close(&vec_of(gr[0].as_ref().unwrap()), &want_gd, tol, &format!("grad depth {what}"));
            assert_vec_close(&vec_of(gr[1].as_ref().unwrap()), &want_gc, tol, &format!("grad context {what}"));
        }
    }
}

#[test]
fn voxel_pool_stacks_z_bins_z_major_as_bevdet() {
    // nz = 2 (z bins [0, 1) and [1, 2)): channel z * C + c (BEVDet's cat(unbind(z)))
    let dims = [1usize, 2, 2, 1, 2];
    let pts = tiny_points();
    let grid = tiny_grid(2);
    let c = 3;
    let depth: Vec<f64> = (0..8).map(|i| 0.1 * (i + 1) as f64).collect();
    let ctx: Vec<f64> = (0..2 * 2 * c).map(|i| 1.0 + i as f64).collect();
    let g = vec![0.0; c * 2 * 2 * 3];
    let (want, _, _) = by_hand(&pts, dims, &grid, &depth, &ctx, c, &g);
    // cell (0, 0): z 0 gets n0 w0 (z 0.5); z 1 gets n0 w1 (z 1.0) and n1 w1 (z 1.9)
    for ci in 0..c {
        let z0 = want[ci * 6];
        let z1 = want[(c + ci) * 6];
        assert!((z0 - 0.1 * (1.0 + ci as f64)).abs() < 1e-12, "c{ci} z0 {z0}");
        assert!((z1 - (0.2 * (4.0 + ci as f64) + 0.6 * (10.0 + ci as f64))).abs() < 1e-12, "c{ci} z1 {z1}");
    }
    let plan = VoxelPoolPlan::new(&Tensor::from_vec(pts, (1, 2, 2, 1, 2, 3), &Device::Cpu).unwrap(), &grid).unwrap();
    let dt = Tensor::from_vec(depth, (1, 2, 2, 1, 2), &Device::Cpu).unwrap();
    let ct = Tensor::from_vec(ctx, (1, 2, 1, 2, c), &Device::Cpu).unwrap();
    for composed in [false, true] {
        let out = pool(composed, &dt, &ct, &plan);
        assert_eq!(out.dims(), [1, 6, 2, 3]);
        assert_vec_close(&vec_of(&out), &want, 1e-12, &format!("nz=2 composed={composed}"));
    }
}

#[test]
fn voxel_pool_plan_floors_negative_coordinates_and_excludes_upper_bounds() {
    let grid = VoxelGrid { x_min: -2.0, y_min: -1.0, z_min: -5.0, dx: 0.5, dy: 0.25, dz: 8.0, nx: 8, ny: 8, nz: 1 };
    let (dx, dy) = (grid.dx, grid.dy);
    #[rustfmt::skip]
    let cases: [([f64; 3], Option<[usize; 3]>); 10] = [
        ([-2.0 - 0.1 * dx, 0.0, 0.0], None),              // just below x_min: floor -1 (`.long()` would give 0)
        ([-2.0, -1.0, -5.0], Some([0, 0, 0])),            // the lower corner is inside
        ([-2.0 + 0.9 * dx, -1.0 + 0.1 * dy, 0.0], Some([0, 0, 0])),
        ([0.0, -1.0 - 0.1 * dy, 0.0], None),              // just below y_min
        ([0.0, 0.0, -5.0 - 0.1], None),                   // just below z_min
        ([2.0, 0.0, 0.0], None),                          // x = x_min + nx dx: upper bound excluded
        ([2.0 - 1e-9, 1.0 - 1e-9, 3.0 - 1e-9], Some([7, 7, 0])),
        ([-1.1, 0.3, 2.0], Some([1, 5, 0])),              // floor(1.8) = 1, floor(5.2) = 5
        ([f64::INFINITY, 0.0, 0.0], None),
        ([0.0, f64::NAN, 0.0], None),
    ];
    for (p, want) in cases {
        assert_eq!(grid.cell_of(p), want, "cell_of {p:?}");
    }
    // the same points through a plan: B = 2 copies (the second batch's cells offset by 64)
    let mut pts = Vec::new();
    for _ in 0..2 {
        for (p, _) in cases {
            pts.extend_from_slice(&p);
        }
    }
    // [B=2, N=1, D=2, H=1, W=5]
    let plan = VoxelPoolPlan::new(&Tensor::from_vec(pts, (2, 1, 2, 1, 5, 3), &Device::Cpu).unwrap(), &grid).unwrap();
    let kept: Vec<(usize, usize)> = cases.iter().enumerate().filter_map(|(i, (_, w))| w.map(|c| (i, c[1] * 8 + c[0]))).collect();
    assert_eq!(plan.num_kept(), 2 * kept.len());
    let mut want: Vec<(u32, u32, u32)> = Vec::new(); // (cell, depth rank, feat rank)
    for b in 0..2 {
        for &(i, cell) in &kept {
            let rd = b * 10 + i;
            // i = d * 5 + w: the context row is (b, w)
            let rf = b * 5 + i % 5;
            want.push(((b * 64 + cell) as u32, rd as u32, rf as u32));
        }
    }
    want.sort();
    let got: Vec<(u32, u32, u32)> = (0..plan.num_kept()).map(|j| (plan.ranks_bev()[j], plan.ranks_depth()[j], plan.ranks_feat()[j])).collect();
    assert_eq!(got, want);
    // intervals: one per distinct cell, covering the sorted ranks
    let mut cells: Vec<u32> = want.iter().map(|w| w.0).collect();
    cells.dedup();
    assert_eq!(plan.interval_starts().len(), cells.len());
    let mut at = 0u32;
    for (k, (&s, &l)) in plan.interval_starts().iter().zip(plan.interval_lengths()).enumerate() {
        assert_eq!(s, at);
        assert!(plan.ranks_bev()[s as usize..(s + l) as usize].iter().all(|&c| c == cells[k]));
        at += l;
    }
    assert_eq!(at as usize, plan.num_kept());
    // point counts per output cell [B, nz, ny, nx]: the kept points of each cell, by hand
    let counts = plan.point_counts(&Device::Cpu).unwrap();
    assert_eq!(counts.dims(), &[2, 1, 8, 8]);
    let mut want_counts = vec![0f32; 128];
    for w in &want {
        want_counts[w.0 as usize] += 1.0;
    }
    assert!(want_counts.iter().any(|&c| c >= 2.0), "a cell holding two points: {want_counts:?}");
    assert_eq!(counts.flatten_all().unwrap().to_vec1::<f32>().unwrap(), want_counts);
    // row grouping: a permutation of the kept points, each under its context row
    let offs = plan.feat_offsets();
    assert_eq!(offs.len(), 2 * 5 + 1);
    let mut seen = vec![false; plan.num_kept()];
    for r in 0..10 {
        for &j in &plan.feat_perm()[offs[r] as usize..offs[r + 1] as usize] {
            assert_eq!(plan.ranks_feat()[j as usize] as usize, r);
            seen[j as usize] = true;
        }
    }
    assert!(seen.iter().all(|&s| s));
    // f32 points give the same plan (the cell is computed in f64)
    let p32 = Tensor::from_vec(cases.iter().flat_map(|(p, _)| p.iter().map(|&v| v as f32)).collect::<Vec<f32>>(), (1, 1, 2, 1, 5, 3), &Device::Cpu).unwrap();
    let kept32 = cases.iter().filter(|(p, _)| grid.cell_of(p.map(|v| v as f32 as f64)).is_some()).count();
    assert_eq!(kept32, kept.len() - 1); // 2 - 1e-9 rounds to 2.0 in f32: dropped
    assert_eq!(VoxelPoolPlan::new(&p32, &grid).unwrap().num_kept(), kept32);
}

#[test]
fn voxel_pool_rejects_bad_shapes_and_grids() {
    let grid = tiny_grid(1);
    let pts = Tensor::zeros((1, 2, 2, 1, 2, 3), DType::F32, &Device::Cpu).unwrap();
    assert!(VoxelPoolPlan::new(&Tensor::zeros((1, 2, 2, 1, 2, 2), DType::F32, &Device::Cpu).unwrap(), &grid).is_err());
    assert!(VoxelPoolPlan::new(&Tensor::zeros((2, 2, 1, 2, 3), DType::F32, &Device::Cpu).unwrap(), &grid).is_err());
    assert!(VoxelPoolPlan::new(&pts, &VoxelGrid { dx: 0.0, ..grid }).is_err());
    assert!(VoxelPoolPlan::new(&pts, &VoxelGrid { nz: 0, ..grid }).is_err());
    let plan = VoxelPoolPlan::new(&pts, &grid).unwrap();
    assert_eq!(plan.num_kept(), 8);
    let d = Tensor::ones((1, 2, 2, 1, 2), DType::F32, &Device::Cpu).unwrap();
    let c = Tensor::ones((1, 2, 1, 2, 4), DType::F32, &Device::Cpu).unwrap();
    assert!(voxel_pool(&d, &c, &plan).is_ok());
    assert!(voxel_pool(&d.reshape((1, 2, 2, 2, 1)).unwrap(), &c, &plan).is_err());
    assert!(voxel_pool(&d, &c.reshape((1, 2, 2, 1, 4)).unwrap(), &plan).is_err());
    assert!(voxel_pool(&d, &c.to_dtype(DType::F64).unwrap(), &plan).is_err());
    assert!(voxel_pool_composed(&d, &c.reshape((2, 2, 1, 4)).unwrap(), &plan).is_err());
    // BEVDet's grid_config
    let g = VoxelGrid::from_bounds([-51.2, 51.2, 0.8], [-51.2, 51.2, 0.8], [-5.0, 3.0, 8.0]).unwrap();
    assert_eq!((g.nx, g.ny, g.nz), (128, 128, 1));
    assert!(VoxelGrid::from_bounds([1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 1.0, 1.0]).is_err());
    // every point dropped: zeros on both paths
    let far = Tensor::full(100f32, (1, 2, 2, 1, 2, 3), &Device::Cpu).unwrap();
    let none = VoxelPoolPlan::new(&far, &grid).unwrap();
    assert_eq!(none.num_kept(), 0);
    for composed in [false, true] {
        let out = pool(composed, &d, &c, &none);
        assert_eq!(out.dims(), [1, 4, 2, 3]);
        assert_eq!(scalar(&out.abs().unwrap()), 0.0);
    }
}

/// A random frustum of B = 2, N = 3 cameras, D = 5, H x W on a 6 x 5 x 2 grid, points partly
/// out of range (about half, in x and y), often sharing cells.
fn random_case(seed: u64, h: usize, w: usize) -> (Tensor, VoxelGrid) {
    let grid = VoxelGrid { x_min: -3.0, y_min: -2.5, z_min: -4.0, dx: 1.0, dy: 1.0, dz: 3.75, nx: 6, ny: 5, nz: 2 };
    let pts = prand(&[2, 3, 5, h, w, 3], seed, -4.0, 3.5);
    (pts, grid)
}

#[test]
fn voxel_pool_fused_kernel_agrees_with_composed_path_f32_f64() {
    // C = 7 (runtime width, narrow last block), 20 (a full f32 block + remainder), 64 (const
    // path), 130 with H x W = 90 (several tiles in both transposes of the backward)
    for (k, (c, h, w)) in [(7usize, 3usize, 4usize), (20, 3, 4), (64, 3, 4), (130, 9, 10)].into_iter().enumerate() {
        let (pts, grid) = random_case(31 + k as u64, h, w);
        let plan = VoxelPoolPlan::new(&pts, &grid).unwrap();
        let np = plan.num_points();
        assert!(plan.num_kept() > np / 4 && plan.num_kept() < np, "kept {} of {np}", plan.num_kept());
        let depth = prand(&[2, 3, 5, h, w], 41 + k as u64, 0.0, 1.0);
        let ctx = prand(&[2, 3, h, w, c], 51 + k as u64, -1.0, 1.0);
        let go = prand(&[2, c * 2, 5, 6], 61 + k as u64, -1.0, 1.0);
        for (dtype, tol) in [(DType::F32, 1e-5), (DType::F64, 1e-12)] {
            let ins = [depth.to_dtype(dtype).unwrap(), ctx.to_dtype(dtype).unwrap()];
            let g = go.to_dtype(dtype).unwrap();
            let (a, ga) = grads_of(&ins, &g, |v| voxel_pool(&v[0], &v[1], &plan).unwrap());
            let (b, gb) = grads_of(&ins, &g, |v| voxel_pool_composed(&v[0], &v[1], &plan).unwrap());
            assert_eq!(a.dtype(), dtype);
            let what = format!("C={c} {dtype:?}");
            assert_close(&a, &b, tol, tol, &format!("out {what}"));
            assert_close(ga[0].as_ref().unwrap(), gb[0].as_ref().unwrap(), tol, tol, &format!("grad depth {what}"));
            assert_close(ga[1].as_ref().unwrap(), gb[1].as_ref().unwrap(), tol, tol, &format!("grad context {what}"));
            if dtype == DType::F64 {
                // and both equal the explicit loops
                let (want, want_gd, want_gc) = by_hand(&vec_of(&pts), [2, 3, 5, h, w], &grid, &vec_of(&depth), &vec_of(&ctx), c, &vec_of(&go));
                assert_vec_close(&vec_of(&a), &want, 1e-12, &format!("fused vs loops {what}"));
                assert_vec_close(&vec_of(ga[0].as_ref().unwrap()), &want_gd, 1e-12, &format!("fused grad depth vs loops {what}"));
                assert_vec_close(&vec_of(ga[1].as_ref().unwrap()), &want_gc, 1e-12, &format!("fused grad context vs loops {what}"));
            }
        }
        // strided (non-contiguous) inputs take the same values
        let ctx_t = ctx.permute((0, 1, 4, 2, 3)).unwrap().contiguous().unwrap().permute((0, 1, 3, 4, 2)).unwrap();
        assert!(!ctx_t.is_contiguous());
        assert_close(&voxel_pool(&depth, &ctx_t, &plan).unwrap(), &voxel_pool(&depth, &ctx, &plan).unwrap(), 0.0, 0.0, "strided context");
    }
}

#[test]
fn voxel_pool_gradients_equal_finite_differences_both_paths() {
    let (pts, grid) = random_case(71, 3, 4);
    let plan = VoxelPoolPlan::new(&pts, &grid).unwrap();
    let c = 5;
    let depth = prand(&[2, 3, 5, 3, 4], 72, 0.0, 1.0);
    let ctx = prand(&[2, 3, 3, 4, c], 73, -1.0, 1.0);
    let go = prand(&[2, c * 2, 5, 6], 74, -1.0, 1.0);
    for composed in [false, true] {
        fd_check(&[depth.clone(), ctx.clone()], &[true, true], |t| pool(composed, &t[0], &t[1], &plan).mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-7, 400);
    }
}
