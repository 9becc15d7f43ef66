#!/usr/bin/env python3
"""Writes crates/bevcon-cli/tests/fixtures/bevformer_e2e_mmdet.pth: a checkpoint in mmcv /
mmdet3d's layout ({"meta": ..., "state_dict": OrderedDict}) with the public BEVFormer's key
names (the module structure enumerated by scripts/bevformer_reference_keys.py) at the width of
configs/test/bevformer_e2e.yaml with `use_can_bus: true` (R50 bottlenecks of 8 base channels,
FPN 256 -> 32, 6 cameras, 8x8 BEV, 2 + 2 layers of 4 heads, FFN 64, 24 queries), including
BatchNorm's int64 `num_batches_tracked` counters and the head's `code_weights` buffer, for the
CLI test of `bevcon eval --checkpoint X.pth` (issue 25). Values: seeded N(0, 0.02), BatchNorm
weight 1, running_var 1. Run: /work/venvs/torch/bin/python scripts/bevformer_mmdet_fixture.py
"""
import collections
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(__file__))
from bevformer_reference_keys import build  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "..", "crates", "bevcon-cli", "tests", "fixtures", "bevformer_e2e_mmdet.pth")
keys = build(50, False, [256], 1, 8, 2, 1, base=8, c=32, cams=6, heads=4, ffn=64, queries=24, dec_layers=2)
g = torch.Generator().manual_seed(0)
sd = collections.OrderedDict()
for name, dims in keys:
    if name.endswith("num_batches_tracked"):
        sd[name] = torch.tensor(100, dtype=torch.int64)
    elif name.endswith("code_weights"):
        sd[name] = torch.tensor([1.0] * 8 + [0.2, 0.2])
    elif name.endswith("running_var") or (".bn" in name or "downsample.1" in name) and name.endswith(".weight"):
        sd[name] = torch.ones(dims)
    elif name.endswith("running_mean"):
        sd[name] = torch.zeros(dims)
    else:
        sd[name] = torch.randn(dims, generator=g) * 0.02
torch.save({"meta": {"epoch": 24, "iter": 1, "mmdet_version": "2.14.0", "CLASSES": []}, "state_dict": sd}, OUT)
print(OUT, len(sd))
