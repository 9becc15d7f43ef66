#!/usr/bin/env python3
"""Writes crates/bevcon-layers/tests/fixtures/mmdet_layout.pth: a tiny checkpoint in mmcv /
mmdet3d's layout ({"meta": ..., "state_dict": OrderedDict}) with a BatchNorm counter
(`num_batches_tracked`, int64) and a head's non-learned `code_weights` buffer, for the loader's
test (issue 25). Run: /work/venvs/torch/bin/python scripts/mmdet_checkpoint_fixture.py
"""
import collections
import os

import torch

OUT = os.path.join(os.path.dirname(__file__), "..", "crates", "bevcon-layers", "tests", "fixtures", "mmdet_layout.pth")
sd = collections.OrderedDict()
sd["img_backbone.conv1.weight"] = torch.arange(6, dtype=torch.float32).reshape(2, 3, 1, 1) * 0.5
sd["img_backbone.bn1.weight"] = torch.tensor([1.0, 2.0])
sd["img_backbone.bn1.bias"] = torch.tensor([0.1, -0.1])
sd["img_backbone.bn1.running_mean"] = torch.tensor([0.25, 0.5])
sd["img_backbone.bn1.running_var"] = torch.tensor([1.5, 2.5])
sd["img_backbone.bn1.num_batches_tracked"] = torch.tensor(1234, dtype=torch.int64)
sd["pts_bbox_head.code_weights"] = torch.tensor([1.0] * 8 + [0.2, 0.2])
torch.save({"meta": {"epoch": 24, "iter": 84408, "mmdet_version": "2.14.0"}, "state_dict": sd}, OUT)
print(OUT)
