#!/usr/bin/env python3
"""PyTorch CPU timings of LSS voxel pooling at BEVDet-r50's shapes, the counterpart of the
`voxel` case of crates/bevcon-layers/benches/layers.rs (same frustum, same inputs). Run:
    /work/venvs/torch/bin/python scripts/bench_voxel_pool_torch.py

BEVDet pools with its CUDA op bev_pool_v2; without CUDA the op is what LSS / BEVDet's
predecessors did, on ranks computed once from the geometry (voxel_pooling_prepare_v2, here with
floor instead of `.long()`, as bevcon):
  * index_add: gather depth[ranks_depth] * feat[ranks_feat] -> (points, C), `index_add_` into the
    (cells, C) table;
  * cumsum: the same product sorted by cell, LSS's cumsum trick (cumsum, keep the last of each
    interval, difference) written into the table.
Both then permute to (B, C * nz, ny, nx) (channel c * nz + z, as bevcon; nz = 1 here), backward by
autograd of sum(out * g). f32, 2 threads, each number the minimum over BENCH_ITERS (default 10)
runs after a warm-up; the plan (ranks, sort, intervals) timed separately, from the points.
The checksums (sums of the output and both gradients) compare with the Rust bench's.
"""
import math
import os
import time

import numpy as np
import torch

torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "2")))  # as RAYON_NUM_THREADS on the Rust side
ITERS = int(os.environ.get("BENCH_ITERS", "10"))

B, N, D, H, W, C = 1, 6, 59, 16, 44, 64
LOWER = (-51.2, -51.2, -5.0)
INTERVAL = (0.8, 0.8, 8.0)
NX, NY, NZ = 128, 128, 1


def timeit(f):
    """Minimum over ITERS runs after one warm-up, in ms (as the Rust harness)."""
    f()
    best = float("inf")
    for _ in range(ITERS):
        t = time.perf_counter()
        f()
        best = min(best, (time.perf_counter() - t) * 1e3)
    return best


def frustum():
    """(B, N, D, H, W, 3) float64, the same operations in the same order as bevdet_frustum() in
    benches/layers.rs: pixel centres u = 0..703 in 44 steps, v = 0..255 in 16, depths 1..59,
    pinhole with focal 0.55 * 704 and the principal point at the centre, camera yaws 0, +-55,
    +-110, 180 degrees, 1.5 m above the ego origin; ego frame x forward, y left, z up."""
    iw, ih = 704.0, 256.0
    f = 0.55 * iw
    cx, cy = iw / 2.0, ih / 2.0
    d = np.arange(1, 60, dtype=np.float64)[:, None, None]
    v = (255.0 * np.arange(16, dtype=np.float64) / 15.0)[None, :, None]
    u = (703.0 * np.arange(44, dtype=np.float64) / 43.0)[None, None, :]
    xc = (u - cx) * d / f
    yc = (v - cy) * d / f
    fwd, left, up = np.broadcast_to(d, (D, H, W)), np.broadcast_to(-xc, (D, H, W)), np.broadcast_to(-yc, (D, H, W))
    cams = []
    for yaw_deg in (0.0, 55.0, -55.0, 110.0, -110.0, 180.0):
        yaw = math.radians(yaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        cams.append(np.stack([c * fwd - s * left, s * fwd + c * left, up + 1.5], -1))
    return torch.from_numpy(np.stack(cams)[None].copy())


def det_values(n, a, lo, hi):
    """frac(i * a) scaled to [lo, hi), f32 (as det_values() of the Rust bench)."""
    x = (np.arange(n, dtype=np.float64) * a) % 1.0
    return torch.from_numpy((x * (hi - lo) + lo).astype(np.float32))


def prepare(points, truncate=False):
    """voxel_pooling_prepare_v2 (BEVDet) with floor; returns ranks sorted by cell and the cumsum
    trick's keep mask / cells."""
    num = points.shape[0] * points.shape[1] * points.shape[2] * points.shape[3] * points.shape[4]
    lower = torch.tensor(LOWER, dtype=points.dtype)
    interval = torch.tensor(INTERVAL, dtype=points.dtype)
    coor = (points - lower) / interval
    coor = (coor.long() if truncate else coor.floor().long()).view(num, 3)
    ranks_depth = torch.arange(num, dtype=torch.long)
    ranks_feat = torch.arange(num // D, dtype=torch.long).reshape(B, N, 1, H, W).expand(B, N, D, H, W).flatten()
    batch = torch.arange(B).reshape(B, 1).expand(B, num // B).reshape(num)
    kept = (coor[:, 0] >= 0) & (coor[:, 0] < NX) & (coor[:, 1] >= 0) & (coor[:, 1] < NY) & (coor[:, 2] >= 0) & (coor[:, 2] < NZ)
    coor, ranks_depth, ranks_feat, batch = coor[kept], ranks_depth[kept], ranks_feat[kept], batch[kept]
    ranks_bev = batch * (NZ * NY * NX) + coor[:, 2] * (NY * NX) + coor[:, 1] * NX + coor[:, 0]
    order = ranks_bev.argsort()
    ranks_bev, ranks_depth, ranks_feat = ranks_bev[order], ranks_depth[order], ranks_feat[order]
    first = torch.ones(ranks_bev.shape[0], dtype=torch.bool)
    first[1:] = ranks_bev[1:] != ranks_bev[:-1]
    interval_starts = torch.where(first)[0]
    interval_lengths = torch.zeros_like(interval_starts)
    interval_lengths[:-1] = interval_starts[1:] - interval_starts[:-1]
    interval_lengths[-1] = ranks_bev.shape[0] - interval_starts[-1]
    last = torch.ones(ranks_bev.shape[0], dtype=torch.bool)
    last[:-1] = ranks_bev[1:] != ranks_bev[:-1]
    return ranks_depth, ranks_feat, ranks_bev, interval_starts, interval_lengths, last, ranks_bev[last]


def to_bev(table):
    return table.view(B, NZ, NY, NX, C).permute(0, 4, 1, 2, 3).reshape(B, C * NZ, NY, NX)


def pool_index_add(depth, feat, plan):
    rd, rf, rb = plan[0], plan[1], plan[2]
    x = depth.reshape(-1)[rd].unsqueeze(1) * feat.reshape(-1, C)[rf]
    table = torch.zeros(B * NZ * NY * NX, C, dtype=x.dtype).index_add_(0, rb, x)
    return to_bev(table)


def pool_cumsum(depth, feat, plan):
    rd, rf, last, cells = plan[0], plan[1], plan[5], plan[6]
    x = depth.reshape(-1)[rd].unsqueeze(1) * feat.reshape(-1, C)[rf]
    x = x.cumsum(0)[last]
    x = torch.cat((x[:1], x[1:] - x[:-1]))
    table = torch.zeros(B * NZ * NY * NX, C, dtype=x.dtype).index_copy(0, cells, x)
    return to_bev(table)


def main():
    pts = frustum()
    plan_ms = timeit(lambda: prepare(pts))
    plan = prepare(pts)
    kept = plan[0].shape[0]
    kept_trunc = prepare(pts.float(), truncate=True)[0].shape[0]
    npts = B * N * D * H * W
    depth = det_values(npts, 0.6180339887498949, 0.0, 1.0).reshape(B, N, D, H, W).requires_grad_()
    feat = det_values(B * N * H * W * C, 0.7548776662466927, -1.0, 1.0).reshape(B, N, H, W, C).requires_grad_()
    g = det_values(B * C * NZ * NY * NX, 0.5698402909980532, -1.0, 1.0).reshape(B, C * NZ, NY, NX)
    name = "voxel_bevdet_6x59x16x44_c64_128"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; kept {kept} of {npts} points "
          f"(BEVDet's .long() truncation on f32 would keep {kept_trunc})")
    leaf = (g * 0.5).requires_grad_()

    def loss_only():
        leaf.grad = None
        (leaf * g).sum().backward()

    print(f"voxel {name:<28} loss only (sum(y * g) + backward to y): {timeit(loss_only):9.2f} ms")
    for label, fn in (("index_add", pool_index_add), ("cumsum", pool_cumsum)):
        def fwd():
            with torch.no_grad():
                fn(depth, feat, plan)

        def both():
            depth.grad = None
            feat.grad = None
            (fn(depth, feat, plan) * g).sum().backward()

        tf, tb = timeit(fwd), timeit(both)
        both()
        with torch.no_grad():
            out = fn(depth, feat, plan)
        print(f"voxel {name:<28} {label:<9} plan {plan_ms:7.2f} ms   fwd {tf:9.2f} ms   fwd+bwd {tb:9.2f} ms   kept {kept} of {npts}")
        print(f"voxel {name:<28} {label:<9} checksums: out {out.double().sum().item():.6e}  grad depth "
              f"{depth.grad.double().sum().item():.6e}  grad context {feat.grad.double().sum().item():.6e}")


if __name__ == "__main__":
    main()
