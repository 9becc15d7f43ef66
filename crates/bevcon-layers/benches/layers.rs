//! Timing of the sampling ops at BEVFormer-tiny shapes (and a small synthetic shape), forward and
//! forward + backward, of BEVDet's LSS voxel pooling and of Sparse4D's deformable aggregation.
//! Run: `RAYON_NUM_THREADS=2 cargo bench --workspace --bench layers`.
//! The PyTorch side is `scripts/bench_layers_torch.py` (same shapes, `deform_agg` included; the
//! values are uniform random, the timings do not depend on them) and
//! `scripts/bench_voxel_pool_torch.py` (the same frustum and inputs as `bench_voxel`). Each number
//! is the minimum of `BENCH_ITERS` (default 10) runs after a warm-up.
//! Optional argument: a filter substring on the case name.

use std::time::Instant;

use bevcon_layers::deform_agg::{deformable_aggregation, deformable_aggregation_composed, AggregationMaps};
use bevcon_layers::deform_attn::ms_deform_attn;
use bevcon_layers::roi_align::{roi_align, RoiAlignConfig};
use bevcon_layers::sampling::grid_sample;
use bevcon_layers::voxel_pool::{voxel_pool, voxel_pool_composed, VoxelGrid, VoxelPoolPlan};
use candle_core::{DType, Device, Tensor, Var};

fn uniform(shape: &[usize], lo: f64, hi: f64) -> Tensor {
    Tensor::rand(lo as f32, hi as f32, shape, &Device::Cpu).and_then(|t| t.to_dtype(DType::F32)).unwrap_or_else(|e| panic!("rand: {e}"))
}

/// Minimum over `iters` runs after one warm-up, in ms (the machine is shared: the minimum is
/// the least disturbed run).
fn time<F: FnMut()>(mut f: F, iters: usize) -> f64 {
    f(); // warm-up
    let mut best = f64::INFINITY;
    for _ in 0..iters {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64() * 1e3);
    }
    best
}

struct Msda {
    name: &'static str,
    bs: usize,
    hw: (usize, usize),
    nq: usize,
    np: usize,
    /// Channels per head (BEVFormer-tiny: 256 / 8 = 32; the synthetic main job: 64 / 8 = 8).
    hd: usize,
}

fn bench_msda(c: &Msda, iters: usize) {
    let (nh, hd) = (8, c.hd);
    let nk = c.hw.0 * c.hw.1;
    let value = Var::from_tensor(&uniform(&[c.bs, nk, nh, hd], -1.0, 1.0)).unwrap_or_else(|e| panic!("{e}"));
    let loc = Var::from_tensor(&uniform(&[c.bs, c.nq, nh, 1, c.np, 2], -0.05, 1.05)).unwrap_or_else(|e| panic!("{e}"));
    let attn = Var::from_tensor(&uniform(&[c.bs, c.nq, nh, 1, c.np], 0.0, 1.0)).unwrap_or_else(|e| panic!("{e}"));
    let shapes = [c.hw];
    let g = uniform(&[c.bs, c.nq, nh * hd], -1.0, 1.0);
    let fwd = time(|| {
        let _ = ms_deform_attn(value.as_tensor(), &shapes, loc.as_tensor(), attn.as_tensor()).unwrap_or_else(|e| panic!("{e}"));
    }, iters);
    let both = time(|| {
        let y = ms_deform_attn(value.as_tensor(), &shapes, loc.as_tensor(), attn.as_tensor()).unwrap_or_else(|e| panic!("{e}"));
        let _ = y.mul(&g).and_then(|t| t.sum_all()).and_then(|l| l.backward()).unwrap_or_else(|e| panic!("{e}"));
    }, iters);
    println!("msda {:<28} fwd {fwd:9.2} ms   fwd+bwd {both:9.2} ms", c.name);
}

struct Roi {
    name: &'static str,
    feat: [usize; 4],
    rois: usize,
    out: usize,
}

fn bench_roi(c: &Roi, iters: usize) {
    let [n, ch, h, w] = c.feat;
    let x = Var::from_tensor(&uniform(&c.feat, -1.0, 1.0)).unwrap_or_else(|e| panic!("{e}"));
    let mut r = Vec::with_capacity(c.rois * 5);
    let mut s = 12345u64;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    for i in 0..c.rois {
        let (bw, bh) = (1.0 + next() * w as f64 / 3.0, 1.0 + next() * h as f64 / 3.0);
        let (x0, y0) = (next() * (w as f64 - bw), next() * (h as f64 - bh));
        r.extend_from_slice(&[(i % n) as f32, x0 as f32, y0 as f32, (x0 + bw) as f32, (y0 + bh) as f32]);
    }
    let rois = Tensor::from_vec(r, (c.rois, 5), &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let cfg = RoiAlignConfig { output_size: (c.out, c.out), spatial_scale: 1.0, sampling_ratio: 2, aligned: true, clockwise: false };
    let g = uniform(&[c.rois, ch, c.out, c.out], -1.0, 1.0);
    let fwd = time(|| {
        let _ = roi_align(x.as_tensor(), &rois, &cfg).unwrap_or_else(|e| panic!("{e}"));
    }, iters);
    let both = time(|| {
        let y = roi_align(x.as_tensor(), &rois, &cfg).unwrap_or_else(|e| panic!("{e}"));
        let _ = y.mul(&g).and_then(|t| t.sum_all()).and_then(|l| l.backward()).unwrap_or_else(|e| panic!("{e}"));
    }, iters);
    println!("roi  {:<28} fwd {fwd:9.2} ms   fwd+bwd {both:9.2} ms", c.name);
}

fn bench_grid_sample(name: &str, feat: [usize; 4], nq: usize, npnt: usize, iters: usize) {
    let x = Var::from_tensor(&uniform(&feat, -1.0, 1.0)).unwrap_or_else(|e| panic!("{e}"));
    let grid = Var::from_tensor(&uniform(&[feat[0], nq, npnt, 2], -1.1, 1.1)).unwrap_or_else(|e| panic!("{e}"));
    let g = uniform(&[feat[0], feat[1], nq, npnt], -1.0, 1.0);
    let fwd = time(|| {
        let _ = grid_sample(x.as_tensor(), grid.as_tensor(), false).unwrap_or_else(|e| panic!("{e}"));
    }, iters);
    let both = time(|| {
        let y = grid_sample(x.as_tensor(), grid.as_tensor(), false).unwrap_or_else(|e| panic!("{e}"));
        let _ = y.mul(&g).and_then(|t| t.sum_all()).and_then(|l| l.backward()).unwrap_or_else(|e| panic!("{e}"));
    }, iters);
    println!("gs   {name:<28} fwd {fwd:9.2} ms   fwd+bwd {both:9.2} ms");
}

/// The frustum of BEVDet-r50 (input 256x704, stride 16: 44 x 16 feature cells, depths 1..59 m)
/// for six cameras at yaws 0, +-55, +-110, 180 degrees, 1.5 m above the ego origin, pinhole with
/// focal 0.55 * 704 and the principal point at the image centre: [1, 6, 59, 16, 44, 3] (x, y,
/// z) in the ego frame (x forward, y left, z up), f64. `scripts/bench_voxel_pool_torch.py`
/// computes the same points with the same operations in the same order.
fn bevdet_frustum() -> Vec<f64> {
    let (iw, ih) = (704.0f64, 256.0f64);
    let f = 0.55 * iw;
    let (cx, cy) = (iw / 2.0, ih / 2.0);
    let mut v = Vec::with_capacity(6 * 59 * 16 * 44 * 3);
    for yaw_deg in [0.0f64, 55.0, -55.0, 110.0, -110.0, 180.0] {
        let yaw = yaw_deg.to_radians();
        let (c, s) = (yaw.cos(), yaw.sin());
        for di in 1..60 {
            let d = di as f64;
            for vi in 0..16 {
                let pv = 255.0 * vi as f64 / 15.0;
                for ui in 0..44 {
                    let pu = 703.0 * ui as f64 / 43.0;
                    // camera frame (x right, y down, z forward) -> ego (forward, left, up)
                    let xc = (pu - cx) * d / f;
                    let yc = (pv - cy) * d / f;
                    let (fwd, left, up) = (d, -xc, -yc);
                    v.extend_from_slice(&[c * fwd - s * left, s * fwd + c * left, up + 1.5]);
                }
            }
        }
    }
    v
}

/// Deterministic inputs shared with the PyTorch script: `frac(i * a)` (scaled to [lo, hi)), f32.
fn det_values(n: usize, a: f64, lo: f64, hi: f64) -> Vec<f32> {
    (0..n).map(|i| (((i as f64 * a) % 1.0) * (hi - lo) + lo) as f32).collect()
}

/// BEVDet-r50's view-transform splat: 6 cameras x 59 depth bins x 16 x 44, 64 context channels,
/// 128 x 128 x 1 grid of 0.8 m over [-51.2, 51.2] (z [-5, 3]). Plan construction, forward,
/// forward + backward (sum(out * g)) on the fused kernel, then the composed path.
fn bench_voxel(iters: usize) {
    let name = "voxel_bevdet_6x59x16x44_c64_128";
    let (b, n, d, h, w, c) = (1usize, 6usize, 59usize, 16usize, 44usize, 64usize);
    let pts = Tensor::from_vec(bevdet_frustum(), (b, n, d, h, w, 3), &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let grid = VoxelGrid::from_bounds([-51.2, 51.2, 0.8], [-51.2, 51.2, 0.8], [-5.0, 3.0, 8.0]).unwrap_or_else(|e| panic!("{e}"));
    let plan_ms = time(|| {
        let _ = VoxelPoolPlan::new(&pts, &grid).unwrap_or_else(|e| panic!("{e}"));
    }, iters);
    let plan = VoxelPoolPlan::new(&pts, &grid).unwrap_or_else(|e| panic!("{e}"));
    let np = b * n * d * h * w;
    let t = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let depth = Var::from_tensor(&t(det_values(np, 0.6180339887498949, 0.0, 1.0), &[b, n, d, h, w])).unwrap_or_else(|e| panic!("{e}"));
    let ctx = Var::from_tensor(&t(det_values(b * n * h * w * c, 0.7548776662466927, -1.0, 1.0), &[b, n, h, w, c])).unwrap_or_else(|e| panic!("{e}"));
    let (_, co, ny, nx) = plan.out_shape(c);
    let g = t(det_values(b * co * ny * nx, 0.5698402909980532, -1.0, 1.0), &[b, co, ny, nx]);
    // what the graph costs without the op: sum(y * g) and its backward to a leaf of the output's
    // shape (candle's elementwise ops and gradient accumulation)
    let leaf = Var::from_tensor(&g.affine(0.5, 0.0).unwrap_or_else(|e| panic!("{e}"))).unwrap_or_else(|e| panic!("{e}"));
    let loss_only = time(|| {
        let _ = leaf.as_tensor().mul(&g).and_then(|t| t.sum_all()).and_then(|l| l.backward()).unwrap_or_else(|e| panic!("{e}"));
    }, iters);
    println!("voxel {name:<28} loss only (sum(y * g) + backward to y): {loss_only:9.2} ms");
    for composed in [false, true] {
        let run = || if composed { voxel_pool_composed(depth.as_tensor(), ctx.as_tensor(), &plan) } else { voxel_pool(depth.as_tensor(), ctx.as_tensor(), &plan) }.unwrap_or_else(|e| panic!("{e}"));
        let fwd = time(|| {
            let _ = run();
        }, iters);
        let both = time(|| {
            let _ = run().mul(&g).and_then(|t| t.sum_all()).and_then(|l| l.backward()).unwrap_or_else(|e| panic!("{e}"));
        }, iters);
        let y = run();
        let grads = y.mul(&g).and_then(|t| t.sum_all()).and_then(|l| l.backward()).unwrap_or_else(|e| panic!("{e}"));
        let sum = |t: Option<&Tensor>| t.and_then(|t| t.to_dtype(DType::F64).and_then(|t| t.sum_all()).and_then(|t| t.to_scalar::<f64>()).ok()).unwrap_or(f64::NAN);
        let path = if composed { "composed" } else { "fused" };
        println!("voxel {name:<28} {path:<8} plan {plan_ms:7.2} ms   fwd {fwd:9.2} ms   fwd+bwd {both:9.2} ms   kept {} of {np}", plan.num_kept());
        println!("voxel {name:<28} {path:<8} checksums: out {:.6e}  grad depth {:.6e}  grad context {:.6e}", sum(Some(&y)), sum(grads.get(depth.as_tensor())), sum(grads.get(ctx.as_tensor())));
    }
}

/// Sparse4D's deformable aggregation at the reference shapes: B = 1, 900 anchors x 13 keypoints,
/// 6 cameras, 4 levels of 256 channels at strides 8..64 of a 640x1600 input (80x200 .. 10x25),
/// 8 groups; points uniform in [-0.05, 1.05] in every camera (more in-image samples than real
/// projections give, as the PyTorch side). Times: the table build (`AggregationMaps::new`), the
/// aggregation on a built table, both, and both + backward of `sum(y * g)` to the levels, points
/// and weights; then the composed path (fewer runs: it is the path of other devices).
fn bench_deform_agg(iters: usize) {
    let name = "deform_agg_s4d_6cam_4lvl_a900_k13";
    let (b, n, c, g, k) = (1usize, 6usize, 256usize, 8usize, 900 * 13);
    let shapes = [(80usize, 200usize), (40, 100), (20, 50), (10, 25)];
    let var = |t: Tensor| Var::from_tensor(&t).unwrap_or_else(|e| panic!("{e}"));
    let levels: Vec<Var> = shapes.iter().map(|&(h, w)| var(uniform(&[b, n, c, h, w], -1.0, 1.0))).collect();
    let lt: Vec<Tensor> = levels.iter().map(|v| v.as_tensor().clone()).collect();
    let points = var(uniform(&[b, k, n, 2], -0.05, 1.05));
    let weights = var(uniform(&[b, k, n, shapes.len(), g], 0.0, 1.0));
    let gy = uniform(&[b, k, c], -1.0, 1.0);
    let maps_of = || AggregationMaps::new(&lt).unwrap_or_else(|e| panic!("{e}"));
    let maps_ms = time(|| {
        let _ = maps_of();
    }, iters);
    let maps = maps_of();
    for composed in [false, true] {
        let it = if composed { iters.min(2) } else { iters };
        let run = |m: &AggregationMaps| if composed { deformable_aggregation_composed(m, points.as_tensor(), weights.as_tensor()) } else { deformable_aggregation(m, points.as_tensor(), weights.as_tensor()) }.unwrap_or_else(|e| panic!("{e}"));
        let op = time(|| {
            let _ = run(&maps);
        }, it);
        let fwd = time(|| {
            let _ = run(&maps_of());
        }, it);
        let both = time(|| {
            let _ = run(&maps_of()).mul(&gy).and_then(|t| t.sum_all()).and_then(|l| l.backward()).unwrap_or_else(|e| panic!("{e}"));
        }, it);
        let path = if composed { "composed" } else { "fused" };
        println!("agg  {name:<28} {path:<8} maps {maps_ms:7.2} ms   op {op:9.2} ms   fwd (maps + op) {fwd:9.2} ms   fwd+bwd {both:9.2} ms");
    }
}

fn main() {
    let filter = std::env::args().skip(1).find(|a| !a.starts_with("--")).unwrap_or_default();
    let iters: usize = std::env::var("BENCH_ITERS").ok().and_then(|v| v.parse().ok()).unwrap_or(10);
    let msda = [
        Msda { name: "tsa_50x50_q2500_p4_bs2", bs: 2, hw: (50, 50), nq: 2500, np: 4, hd: 32 },
        Msda { name: "sca_15x25_q1000_p8_cam6", bs: 6, hw: (15, 25), nq: 1000, np: 8, hd: 32 },
        Msda { name: "dec_50x50_q900_p4", bs: 1, hw: (50, 50), nq: 900, np: 4, hd: 32 },
        Msda { name: "synth_20x20_q400_p4", bs: 1, hw: (20, 20), nq: 400, np: 4, hd: 32 },
        // the main job's shapes (configs/synth/bevformer_tiny.yaml: 64 channels, 8 heads, C2 of 224x128)
        Msda { name: "main_tsa_50x50_q2500_p4_hd8", bs: 2, hw: (50, 50), nq: 2500, np: 4, hd: 8 },
        Msda { name: "main_sca_32x56_q800_p8_hd8", bs: 6, hw: (32, 56), nq: 800, np: 8, hd: 8 },
    ];
    for c in msda.iter().filter(|c| c.name.contains(&filter)) {
        bench_msda(c, iters);
    }
    let rois = [
        Roi { name: "bev_2x256x50x50_r60_2x2", feat: [2, 256, 50, 50], rois: 60, out: 2 },
        Roi { name: "img_6x256x15x25_r200_7x7", feat: [6, 256, 15, 25], rois: 200, out: 7 },
        Roi { name: "synth_1x64x32x32_r20_2x2", feat: [1, 64, 32, 32], rois: 20, out: 2 },
    ];
    for c in rois.iter().filter(|c| c.name.contains(&filter)) {
        bench_roi(c, iters);
    }
    let gs: [(&str, [usize; 4], usize, usize); 2] = [("s4d_6x256x40x100_a900_k13", [6, 256, 40, 100], 900, 13), ("synth_6x64x16x44_a100_k13", [6, 64, 16, 44], 100, 13)];
    for (name, feat, nq, np) in gs.iter().filter(|c| c.0.contains(&filter)) {
        bench_grid_sample(name, *feat, *nq, *np, iters);
    }
    if "voxel_bevdet_6x59x16x44_c64_128".contains(&filter) {
        bench_voxel(iters);
    }
    if "deform_agg_s4d_6cam_4lvl_a900_k13".contains(&filter) {
        bench_deform_agg(iters);
    }
}
