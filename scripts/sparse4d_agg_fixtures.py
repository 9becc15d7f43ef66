#!/usr/bin/env python3
"""Writes crates/bevcon-layers/tests/fixtures/deform_agg.safetensors: Sparse4D's deformable
feature aggregation (`feature_sampling` + `multi_view_level_fusion` of its
DeformableFeatureAggregation, the formula its CUDA DeformableAggregationFunction computes),
transcribed with F.grid_sample per level, on small random inputs with points inside, on the
border and outside the images. Inputs, output, a fixed random cotangent `gout` and the gradients
of sum(out * gout) w.r.t. every level, the points and the weights. float32.

Run:  /work/venvs/torch/bin/python scripts/sparse4d_agg_fixtures.py
(written with torch 2.15.0, CPU; the output is deterministic.)
"""
import os

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(__file__), "..", "crates", "bevcon-layers", "tests", "fixtures")


def deformable_aggregation_reference(levels, points, weights, num_anchor):
    """The reference, literally, with K = num_anchor * num_pts keypoints flattened anchor-major.

    levels: list of [B, N, C, H_l, W_l]; points: [B, K, N, 2] normalised (x / W_img, y / H_img);
    weights: [B, K, N, L, G]. Returns [B, K, C]."""
    bs, k, num_cams = points.shape[:3]
    num_pts = k // num_anchor
    num_levels = len(levels)
    num_groups = weights.shape[-1]
    embed_dims = levels[0].shape[2]
    group_dims = embed_dims // num_groups
    # feature_sampling: points_2d [bs, num_cams, num_anchor, num_pts, 2], * 2 - 1, flatten(end_dim=1)
    points_2d = points.reshape(bs, num_anchor, num_pts, num_cams, 2).permute(0, 3, 1, 2, 4)
    points_2d = (points_2d * 2 - 1).flatten(end_dim=1)
    features = []
    for fm in levels:
        features.append(F.grid_sample(fm.flatten(end_dim=1), points_2d, mode="bilinear", padding_mode="zeros",
                                      align_corners=False))
    features = torch.stack(features, dim=1)
    # [bs, num_anchor, num_cams, num_levels, num_pts, embed_dims]
    features = features.reshape(bs, num_cams, num_levels, -1, num_anchor, num_pts).permute(0, 4, 1, 2, 5, 3)
    # the weights as the reference lays them out: [bs, num_anchor, num_cams, num_levels, num_pts, G]
    w = weights.reshape(bs, num_anchor, num_pts, num_cams, num_levels, num_groups).permute(0, 1, 3, 4, 2, 5)
    # multi_view_level_fusion
    features = w[..., None] * features.reshape(features.shape[:-1] + (num_groups, group_dims))
    features = features.sum(dim=2).sum(dim=2)
    features = features.reshape(bs, num_anchor, num_pts, embed_dims)
    return features.reshape(bs, num_anchor * num_pts, embed_dims)


def main():
    g = torch.Generator().manual_seed(4242)

    def rnd(*shape, lo=-1.0, hi=1.0):
        return (torch.rand(*shape, generator=g, dtype=torch.float64) * (hi - lo) + lo).float()

    b, n, c, groups, anchors, pts = 2, 3, 8, 4, 4, 3
    k = anchors * pts
    shapes = [(4, 8), (3, 5), (2, 2)]
    levels = [rnd(b, n, c, h, w).requires_grad_() for h, w in shapes]
    points = rnd(b, k, n, 2, lo=-0.25, hi=1.25)
    # exact borders (dyadic values, so torch's unnormalisation and ours agree to the bit): on the
    # 8-wide level pixel x = -1 (px = -1/16), x = 0, x = W - 1 (px = 15/16), x = W (px = 17/16:
    # nothing inside), the image corners, and points far outside
    border = [(-0.0625, 0.5), (0.0625, 0.375), (0.9375, 0.625), (1.0625, 0.5), (0.0, 0.0), (1.0, 1.0),
              (0.5, -0.125), (0.25, 1.125), (-3.0, 0.5), (0.5, 7.0), (0.5, 0.5), (0.9375, 0.875)]
    for i, (x, y) in enumerate(border):
        points[i % b, i, i % n] = torch.tensor([x, y])
    points = points.requires_grad_()
    weights = torch.softmax(rnd(b, k, n, len(shapes), groups, lo=-2, hi=2).reshape(b, k, -1), -1)
    weights = weights.reshape(b, k, n, len(shapes), groups).detach().requires_grad_()
    y = deformable_aggregation_reference(levels, points, weights, anchors)
    gout = rnd(*y.shape)
    grads = torch.autograd.grad((y * gout).sum(), levels + [points, weights])
    d = {"points": points, "weights": weights, "y": y, "gout": gout, "g_points": grads[-2], "g_weights": grads[-1]}
    for i, lv in enumerate(levels):
        d[f"level{i}"] = lv
        d[f"g_level{i}"] = grads[i]
    d = {kk: v.detach().contiguous() for kk, v in d.items()}
    os.makedirs(OUT, exist_ok=True)
    save_file(d, os.path.join(OUT, "deform_agg.safetensors"))
    print("deform_agg.safetensors", sum(v.numel() for v in d.values()), "values")


if __name__ == "__main__":
    torch.set_num_threads(2)
    main()
