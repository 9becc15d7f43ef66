#!/usr/bin/env python3
"""PyTorch CPU timings of the composed reference ops on the shapes of
crates/bevcon-layers/benches/layers.rs (2 threads). Run:
    /work/venvs/torch/bin/python scripts/bench_layers_torch.py
Deformable attention = the formula of mmcv's multi_scale_deformable_attn_pytorch (grid_sample
per level); RoI Align = torchvision.ops.roi_align; grid sampling = F.grid_sample; Sparse4D's
deformable aggregation = the transcription of its feature_sampling + multi_view_level_fusion in
scripts/sparse4d_agg_fixtures.py (grid_sample per level, weights, sums over cameras and levels)."""
import os
import sys
import time

import torch
import torch.nn.functional as F
from torchvision.ops import roi_align

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from layers_fixtures import msda_reference  # noqa: E402
from sparse4d_agg_fixtures import deformable_aggregation_reference  # noqa: E402

torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "2")))  # as RAYON_NUM_THREADS on the Rust side
ITERS = int(os.environ.get("BENCH_ITERS", "10"))
# optional argument: a filter substring on the case name (as the Rust harness)
FILTER = next((a for a in sys.argv[1:] if not a.startswith("--")), "")


def timeit(f):
    """Minimum over ITERS runs after one warm-up, in ms (as the Rust harness)."""
    f()
    best = float("inf")
    for _ in range(ITERS):
        t = time.perf_counter()
        f()
        best = min(best, (time.perf_counter() - t) * 1e3)
    return best


def bench_msda(name, bs, hw, nq, npnt, hd=32):
    if FILTER not in name:
        return
    nh = 8
    nk = hw[0] * hw[1]
    value = torch.rand(bs, nk, nh, hd).mul(2).sub(1).requires_grad_()
    loc = torch.rand(bs, nq, nh, 1, npnt, 2).mul(1.1).sub(0.05).requires_grad_()
    attn = torch.rand(bs, nq, nh, 1, npnt).requires_grad_()
    g = torch.rand(bs, nq, nh * hd)

    def fwd():
        with torch.no_grad():
            msda_reference(value, [hw], loc, attn)

    def both():
        y = msda_reference(value, [hw], loc, attn)
        (y * g).sum().backward()

    print(f"msda {name:<28} fwd {timeit(fwd):9.2f} ms   fwd+bwd {timeit(both):9.2f} ms")


def bench_roi(name, feat, nrois, out):
    if FILTER not in name:
        return
    n, c, h, w = feat
    x = torch.rand(*feat).mul(2).sub(1).requires_grad_()
    gen = torch.Generator().manual_seed(0)
    r = []
    for i in range(nrois):
        bw = 1 + torch.rand(1, generator=gen).item() * w / 3
        bh = 1 + torch.rand(1, generator=gen).item() * h / 3
        x0 = torch.rand(1, generator=gen).item() * (w - bw)
        y0 = torch.rand(1, generator=gen).item() * (h - bh)
        r.append([i % n, x0, y0, x0 + bw, y0 + bh])
    rois = torch.tensor(r)
    g = torch.rand(nrois, c, out, out)

    def fwd():
        with torch.no_grad():
            roi_align(x, rois, (out, out), 1.0, 2, True)

    def both():
        y = roi_align(x, rois, (out, out), 1.0, 2, True)
        (y * g).sum().backward()

    print(f"roi  {name:<28} fwd {timeit(fwd):9.2f} ms   fwd+bwd {timeit(both):9.2f} ms")


def bench_grid_sample(name, feat, nq, npnt):
    if FILTER not in name:
        return
    x = torch.rand(*feat).mul(2).sub(1).requires_grad_()
    grid = torch.rand(feat[0], nq, npnt, 2).mul(2.2).sub(1.1).requires_grad_()
    g = torch.rand(feat[0], feat[1], nq, npnt)

    def fwd():
        with torch.no_grad():
            F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)

    def both():
        y = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        (y * g).sum().backward()

    print(f"gs   {name:<28} fwd {timeit(fwd):9.2f} ms   fwd+bwd {timeit(both):9.2f} ms")


def bench_deform_agg(name, bs, num_cams, embed_dims, groups, anchors, pts, shapes):
    """The Rust bench_deform_agg: levels [B, N, C, H, W], points [B, K, N, 2] in [-0.05, 1.05],
    weights [B, K, N, L, G]; fwd = the reference's forward; fwd+bwd adds sum(y * g).backward() to
    the levels, points and weights."""
    if FILTER not in name:
        return
    k = anchors * pts
    levels = [torch.rand(bs, num_cams, embed_dims, h, w).mul(2).sub(1).requires_grad_() for h, w in shapes]
    points = torch.rand(bs, k, num_cams, 2).mul(1.1).sub(0.05).requires_grad_()
    weights = torch.rand(bs, k, num_cams, len(shapes), groups).requires_grad_()
    g = torch.rand(bs, k, embed_dims).mul(2).sub(1)

    def fwd():
        with torch.no_grad():
            deformable_aggregation_reference(levels, points, weights, anchors)

    def both():
        y = deformable_aggregation_reference(levels, points, weights, anchors)
        (y * g).sum().backward()
        for t in levels + [points, weights]:
            t.grad = None

    print(f"agg  {name:<28} fwd {timeit(fwd):9.2f} ms   fwd+bwd {timeit(both):9.2f} ms")


if __name__ == "__main__":
    bench_msda("tsa_50x50_q2500_p4_bs2", 2, (50, 50), 2500, 4)
    bench_msda("sca_15x25_q1000_p8_cam6", 6, (15, 25), 1000, 8)
    bench_msda("dec_50x50_q900_p4", 1, (50, 50), 900, 4)
    bench_msda("synth_20x20_q400_p4", 1, (20, 20), 400, 4)
    # the main job's shapes (configs/synth/bevformer_tiny.yaml: 64 channels, 8 heads, C2 of 224x128)
    bench_msda("main_tsa_50x50_q2500_p4_hd8", 2, (50, 50), 2500, 4, hd=8)
    bench_msda("main_sca_32x56_q800_p8_hd8", 6, (32, 56), 800, 8, hd=8)
    bench_roi("bev_2x256x50x50_r60_2x2", (2, 256, 50, 50), 60, 2)
    bench_roi("img_6x256x15x25_r200_7x7", (6, 256, 15, 25), 200, 7)
    bench_roi("synth_1x64x32x32_r20_2x2", (1, 64, 32, 32), 20, 2)
    bench_grid_sample("s4d_6x256x40x100_a900_k13", (6, 256, 40, 100), 900, 13)
    bench_grid_sample("synth_6x64x16x44_a100_k13", (6, 64, 16, 44), 100, 13)
    # Sparse4D: 900 anchors x 13 keypoints, 6 cameras, 256 channels at strides 8..64 of 640x1600, 8 groups
    bench_deform_agg("deform_agg_s4d_6cam_4lvl_a900_k13", 1, 6, 256, 8, 900, 13, [(80, 200), (40, 100), (20, 50), (10, 25)])
