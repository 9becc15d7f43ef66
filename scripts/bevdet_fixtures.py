#!/usr/bin/env python3
"""Writes crates/bevcon-bevdet/tests/fixtures/lss.safetensors: a small BEVDet (LSS view transform,
BEV encoder, CenterPoint head) written from shared/spec/families.md ("BEVDet"), with the module
paths of the public BEVDet checkpoints, and its outputs and gradients.

Run:  /work/venvs/torch/bin/python scripts/bevdet_fixtures.py
(written with torch 2.15.0, CPU; deterministic.) Computed in float64 from values that are exactly
representable in float32 (weights, inputs and matrices are rounded to f32 first); every tensor is
stored as float32 (num_batches_tracked int64).

Sizes: B = 2 samples, N = 2 cameras, neck features C_in = 16 at fH x fW = 4 x 6 on a network
input of 64 x 96 (original images 128 x 192), D = 8 depth bins (grid depth [1, 41, 5]), C = 8
context channels, BEV grid 16 x 16 cells of 6.4 m over +-51.2 m, z [-5, 3, 8] (one bin), BEV
encoder CustomResNet [1, 1, 1] x [16, 16, 16] (stride 2 each) + FPN_LSS 32 -> 16 (scale 4, extra
upsample 2), CenterPoint head share 8 / head_conv 8, the six nuScenes task groups.

Keys:
  <checkpoint name>                every parameter and BN buffer (eval-mode BN, random stats)
  input.feats                      [B, N, C_in, fH, fW] neck features
  input.intrinsics                 [B, N, 3, 3] K of the original image
  input.post_rot / input.post_tran [B, N, 3, 3] / [B, N, 3]: network pixel = post_rot[:2, :2] @
                                   original pixel + post_tran[:2] (post_rot[2, 2] = 1, tran z 0)
  input.sensor2ego                 [B, N, 4, 4] camera -> ego
  input.bda                        [B, 3, 3] BEV augmentation (rotation, scale, flip)
  output.geometry                  [B, N, D, fH, fW, 3] frustum points in the augmented BEV frame
  output.depth                     [B, N, D, fH, fW] depth distribution
  output.bev                       [B, C, 16, 16] lifted BEV map (row = y cell, col = x cell)
  output.bev_features              [B, 16, 16, 16] BEV encoder output (input: output.bev)
  output.task{t}.heatmap / .boxes  [B, n_t, 16, 16] / [B, 10, 16, 16] (reg, height, dim, rot, vel)
  g.bev                            [B, C, 16, 16]: L1 = sum(output.bev * g.bev)
  grad.lift.feats / grad.lift.<p>  dL1 / d input.feats, d depth_net.{weight,bias}
  g.task{t}.heatmap / g.task{t}.boxes: L2 = sum_t sum(heatmap_t * gh_t) + sum(boxes_t * gb_t),
                                   the encoder fed output.bev
  grad.head.bev / grad.head.<p>    dL2 / d output.bev (through encoder + head), d a few params
"""
import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "crates", "bevcon-bevdet", "tests", "fixtures")
DT = torch.float64
torch.manual_seed(0)
GEN = torch.Generator().manual_seed(20240611)

B, N = 2, 2
C_IN, C = 16, 8
DEPTH = [1.0, 41.0, 5.0]
H_IN, W_IN = 64, 96
H_ORIG, W_ORIG = 128, 192
FH, FW = H_IN // 16, W_IN // 16
GX = [-51.2, 51.2, 6.4]
GY = [-51.2, 51.2, 6.4]
GZ = [-5.0, 3.0, 8.0]
TASKS = [["car"], ["truck", "construction_vehicle"], ["bus", "trailer"], ["barrier"], ["motorcycle", "bicycle"], ["pedestrian", "traffic_cone"]]
BRANCHES = [("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)]


def f32r(t):
    """Rounded to float32, back in float64."""
    return t.to(torch.float32).to(DT)


def randn(*shape, std=1.0):
    return f32r(torch.randn(*shape, generator=GEN, dtype=DT) * std)


def rand(*shape, lo=0.0, hi=1.0):
    return f32r(torch.rand(*shape, generator=GEN, dtype=DT) * (hi - lo) + lo)


# ---------------------------------------------------------------- modules (checkpoint paths)
class DepthNetView(nn.Module):
    """img_view_transformer: depth_net 1x1 conv C_in -> D + C (bias)."""

    def __init__(self, c_in, d, c):
        super().__init__()
        self.depth_net = nn.Conv2d(c_in, d + c, 1)


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = nn.Conv2d(cin, cout, 3, stride, 1) if (stride != 1 or cin != cout) else None

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        idt = self.downsample(x) if self.downsample is not None else x
        return F.relu(y + idt)


class CustomResNet(nn.Module):
    """BEV encoder backbone: stages of basic blocks, no stem; the first block of each stage has
    the stage's stride and a plain 3x3 conv (bias) as downsample."""

    def __init__(self, cin, layers, chans, strides):
        super().__init__()
        stages = []
        cur = cin
        for n, c, s in zip(layers, chans, strides):
            blocks = []
            for j in range(n):
                blk = BasicBlock(cur, c, s if j == 0 else 1)
                if j == 0 and blk.downsample is None:
                    blk.downsample = nn.Conv2d(cur, c, 3, s, 1)
                blocks.append(blk)
                cur = c
            stages.append(nn.Sequential(*blocks))
        self.layers = nn.Sequential(*stages)

    def forward(self, x):
        outs = []
        for st in self.layers:
            x = st(x)
            outs.append(x)
        return outs


class FPNLSS(nn.Module):
    def __init__(self, cin, cout, scale=4, extra=2):
        super().__init__()
        mid = cout * 2
        self.scale = scale
        self.conv = nn.Sequential(
            nn.Conv2d(cin, mid, 3, padding=1, bias=False),
            nn.BatchNorm2d(mid),
            nn.ReLU(),
            nn.Conv2d(mid, mid, 3, padding=1, bias=False),
            nn.BatchNorm2d(mid),
            nn.ReLU(),
        )
        self.up2 = nn.Sequential(
            nn.Upsample(scale_factor=extra, mode="bilinear", align_corners=True),
            nn.Conv2d(mid, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(),
            nn.Conv2d(cout, cout, 1, padding=0),
        )

    def forward(self, feats):
        low, high = feats[0], feats[2]
        high = F.interpolate(high, scale_factor=self.scale, mode="bilinear", align_corners=True)
        return self.up2(self.conv(torch.cat([low, high], 1)))


class ConvBnRelu(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


class CenterHead(nn.Module):
    def __init__(self, cin, share, head_conv, tasks):
        super().__init__()
        self.shared_conv = ConvBnRelu(cin, share)
        th = []
        for classes in tasks:
            heads = nn.ModuleDict()
            for name, n in BRANCHES + [("heatmap", len(classes))]:
                heads[name] = nn.Sequential(ConvBnRelu(share, head_conv), nn.Conv2d(head_conv, n, 3, padding=1))
            th.append(heads)
        self.task_heads = nn.ModuleList(th)

    def forward(self, x):
        x = self.shared_conv(x)
        outs = []
        for heads in self.task_heads:
            boxes = torch.cat([heads[name](x) for name, _ in BRANCHES], 1)
            outs.append((heads["heatmap"](x), boxes))
        return outs


class Model(nn.Module):
    def __init__(self):
        super().__init__()
        d = len(depths())
        self.img_view_transformer = DepthNetView(C_IN, d, C)
        self.img_bev_encoder_backbone = CustomResNet(C, [1, 1, 1], [16, 16, 16], [2, 2, 2])
        self.img_bev_encoder_neck = FPNLSS(32, 16, 4, 2)
        self.pts_bbox_head = CenterHead(16, 8, 8, TASKS)


def depths():
    a, b, s = DEPTH
    return torch.arange(a, b, s, dtype=DT)


def randomise(model):
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() == 4:
                fan_in = p.shape[1] * p.shape[2] * p.shape[3]
                std = 0.5 if name.startswith("img_view_transformer") else math.sqrt(2.0 / fan_in)
                p.copy_(randn(*p.shape, std=std))
            elif name.endswith("weight"):  # BN weight (the only 1-d weights)
                p.copy_(rand(*p.shape, lo=0.6, hi=1.4))
            else:
                p.copy_(randn(*p.shape, std=0.2))
        for name, buf in model.named_buffers():
            if name.endswith("running_mean"):
                buf.copy_(randn(*buf.shape, std=0.3))
            elif name.endswith("running_var"):
                buf.copy_(rand(*buf.shape, lo=0.4, hi=1.6))
            elif name.endswith("num_batches_tracked"):
                buf.fill_(7)


# ---------------------------------------------------------------- rig
def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=DT)


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=DT)


def sensor2ego(yaw, pitch, pos):
    # camera x right, y down, z forward; at yaw 0 forward = ego +x, right = ego -y, down = -z
    base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=DT)
    r = rot_z(yaw) @ base @ rot_x(-pitch)  # pitch > 0 tilts the optical axis down
    m = torch.eye(4, dtype=DT)
    m[:3, :3] = r
    m[:3, 3] = torch.tensor(pos, dtype=DT)
    return f32r(m)


def intrinsics(f, cx, cy):
    return f32r(torch.tensor([[f, 0.0, cx], [0.0, f * 1.02, cy], [0.0, 0.0, 1.0]], dtype=DT))


def img_aug(scale, rot, flip, shift):
    """post_rot (3x3) and post_tran (3) with network pixel = R @ orig + t."""
    c, s = math.cos(rot), math.sin(rot)
    r = torch.tensor([[c, -s], [s, c]], dtype=DT) @ torch.diag(torch.tensor([-1.0 if flip else 1.0, 1.0], dtype=DT)) * scale
    c_orig = torch.tensor([W_ORIG / 2.0, H_ORIG / 2.0], dtype=DT)
    c_net = torch.tensor([W_IN / 2.0, H_IN / 2.0], dtype=DT)
    t = c_net - r @ c_orig + torch.tensor(shift, dtype=DT)
    pr = torch.eye(3, dtype=DT)
    pr[:2, :2] = r
    pt = torch.zeros(3, dtype=DT)
    pt[:2] = t
    return f32r(pr), f32r(pt)


def bda_mat(rot, scale, flip_x, flip_y):
    fl = torch.diag(torch.tensor([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0, 1.0], dtype=DT))
    return f32r(fl @ (scale * rot_z(rot)))


def make_rig():
    K = torch.stack([torch.stack([intrinsics(110.0, 96.0, 64.0), intrinsics(104.0, 94.5, 66.0)]), torch.stack([intrinsics(112.0, 97.0, 63.0), intrinsics(108.0, 95.0, 65.5)])])
    augs = [
        [img_aug(0.5, 0.06, False, (2.0, -3.0)), img_aug(0.52, -0.04, True, (-1.5, 2.5))],
        [img_aug(0.47, -0.07, True, (3.0, 1.0)), img_aug(0.55, 0.05, False, (-2.0, -4.0))],
    ]
    post_rot = torch.stack([torch.stack([a[0] for a in row]) for row in augs])
    post_tran = torch.stack([torch.stack([a[1] for a in row]) for row in augs])
    s2e = torch.stack(
        [
            torch.stack([sensor2ego(0.1, 0.12, (1.2, 0.1, 1.5)), sensor2ego(2.2, 0.08, (0.3, 0.8, 1.6))]),
            torch.stack([sensor2ego(-1.3, 0.1, (0.5, -0.7, 1.55)), sensor2ego(3.0, 0.14, (-1.0, 0.05, 1.45))]),
        ]
    )
    bda = torch.stack([bda_mat(0.3, 1.03, True, False), bda_mat(-0.22, 0.97, False, True)])
    return K, post_rot, post_tran, s2e, bda


# ---------------------------------------------------------------- LSS
def frustum():
    d = depths()
    xs = torch.linspace(0, W_IN - 1, FW, dtype=DT)
    ys = torch.linspace(0, H_IN - 1, FH, dtype=DT)
    D = d.numel()
    dd = d.view(D, 1, 1).expand(D, FH, FW)
    xx = xs.view(1, 1, FW).expand(D, FH, FW)
    yy = ys.view(1, FH, 1).expand(D, FH, FW)
    return torch.stack([xx, yy, dd], -1)  # [D, fH, fW, 3]


def geometry(K, post_rot, post_tran, s2e, bda):
    fr = frustum()
    p = fr.view(1, 1, *fr.shape) - post_tran.view(B, N, 1, 1, 1, 3)
    p = torch.inverse(post_rot).view(B, N, 1, 1, 1, 3, 3).matmul(p.unsqueeze(-1))
    p = torch.cat([p[..., :2, :] * p[..., 2:3, :], p[..., 2:3, :]], -2)
    combine = s2e[:, :, :3, :3].matmul(torch.inverse(K))
    p = combine.view(B, N, 1, 1, 1, 3, 3).matmul(p).squeeze(-1) + s2e[:, :, :3, 3].view(B, N, 1, 1, 1, 3)
    p = bda.view(B, 1, 1, 1, 1, 3, 3).matmul(p.unsqueeze(-1)).squeeze(-1)
    return p  # [B, N, D, fH, fW, 3]


def lower_step_n():
    lower = torch.tensor([GX[0], GY[0], GZ[0]], dtype=DT)
    step = torch.tensor([GX[2], GY[2], GZ[2]], dtype=DT)
    n = torch.tensor([round((g[1] - g[0]) / g[2]) for g in (GX, GY, GZ)])
    return lower, step, n


def voxel_pool(geom, depth, context):
    """sum of depth * context per BEV cell; depth [B, N, D, fH, fW], context [B, N, C, fH, fW]."""
    lower, step, n = lower_step_n()
    f = (geom - lower) / step
    idx = torch.floor(f).long()
    keep = ((idx >= 0) & (idx < n)).all(-1)
    nx, ny = int(n[0]), int(n[1])
    bi = torch.arange(B).view(B, 1, 1, 1, 1).expand(keep.shape)
    cell = bi * ny * nx + idx[..., 1] * nx + idx[..., 0]
    prod = depth.unsqueeze(-1) * context.permute(0, 1, 3, 4, 2).unsqueeze(2)  # [B, N, D, fH, fW, C]
    table = torch.zeros(B * ny * nx, C, dtype=DT).index_add(0, cell[keep], prod[keep])
    return table.view(B, ny, nx, C).permute(0, 3, 1, 2).contiguous(), f, keep


def main():
    os.makedirs(OUT, exist_ok=True)
    model = Model().to(DT)
    randomise(model)
    model.eval()
    D = len(depths())
    st = {}
    for k, v in model.state_dict().items():
        st[k] = v.detach().clone()

    feats = randn(B, N, C_IN, FH, FW)
    K, post_rot, post_tran, s2e, bda = make_rig()
    geom = geometry(K, post_rot, post_tran, s2e, bda)

    # --- lift
    feats_v = feats.clone().requires_grad_(True)
    x = model.img_view_transformer.depth_net(feats_v.view(B * N, C_IN, FH, FW))
    depth = x[:, :D].softmax(1).view(B, N, D, FH, FW)
    context = x[:, D : D + C].reshape(B, N, C, FH, FW)
    bev, frac, keep = voxel_pool(geom, depth, context)
    g_bev = randn(*bev.shape)
    dn = model.img_view_transformer.depth_net
    gl = torch.autograd.grad((bev * g_bev).sum(), [feats_v, dn.weight, dn.bias])

    # how robust the cell assignment is (distance of any point to a cell edge, in cells), and
    # how many points BEVDet's truncating .long() would keep that floor drops (-1 < f < 0)
    edge = (frac - frac.round()).abs()
    near = ((frac > -1.5) & (frac < (lower_step_n()[2].to(DT) + 0.5))).all(-1)
    print(f"kept {int(keep.sum())} of {keep.numel()} frustum points; min distance to a cell edge {float(edge[near].min()):.3e} cells")
    trunc_keep = ((frac > -1.0) & (frac < lower_step_n()[2].to(DT))).all(-1) & ~keep
    per_axis = [int(((frac[..., a] > -1.0) & (frac[..., a] < 0.0)).sum()) for a in range(3)]
    print(f"points BEVDet's .long() (truncation) would keep and floor drops: {int(trunc_keep.sum())} (in (-1, 0) per axis x, y, z: {per_axis})")
    # f32 rounding moves a point by ~1e-5 m (< 2e-6 cells): 5e-5 cells is a wide margin
    assert float(edge[near].min()) > 5e-5, "a frustum point lies too close to a cell edge for an f32 comparison"
    nz_cells = int((bev.abs().sum(1) > 0).sum())
    print(f"non-empty BEV cells {nz_cells} of {B * 256}")

    # --- BEV encoder + head, fed the lifted map (rounded to f32, the stored value)
    bev_in = f32r(bev.detach()).requires_grad_(True)
    stages = model.img_bev_encoder_backbone(bev_in)
    bev_feat = model.img_bev_encoder_neck(stages)
    outs = model.pts_bbox_head(bev_feat)
    loss = torch.zeros((), dtype=DT)
    gts = {}
    for t, (hm, bx) in enumerate(outs):
        gh, gb = randn(*hm.shape), randn(*bx.shape)
        gts[f"g.task{t}.heatmap"], gts[f"g.task{t}.boxes"] = gh, gb
        loss = loss + (hm * gh).sum() + (bx * gb).sum()
    pnames = [
        "img_bev_encoder_backbone.layers.0.0.conv1.weight",
        "img_bev_encoder_backbone.layers.0.0.bn1.weight",
        "img_bev_encoder_backbone.layers.2.0.downsample.bias",
        "img_bev_encoder_neck.conv.0.weight",
        "img_bev_encoder_neck.conv.4.bias",
        "img_bev_encoder_neck.up2.4.weight",
        "pts_bbox_head.shared_conv.conv.weight",
        "pts_bbox_head.task_heads.1.vel.0.bn.weight",
        "pts_bbox_head.task_heads.5.heatmap.1.bias",
    ]
    params = dict(model.named_parameters())
    gh_all = torch.autograd.grad(loss, [bev_in] + [params[p] for p in pnames])

    out = dict(st)
    out.update(
        {
            "input.feats": feats,
            "input.intrinsics": K,
            "input.post_rot": post_rot,
            "input.post_tran": post_tran,
            "input.sensor2ego": s2e,
            "input.bda": bda,
            "output.geometry": geom,
            "output.depth": depth,
            "output.bev": bev,
            "output.bev_features": bev_feat,
            "g.bev": g_bev,
            "grad.lift.feats": gl[0],
            "grad.lift.img_view_transformer.depth_net.weight": gl[1],
            "grad.lift.img_view_transformer.depth_net.bias": gl[2],
            "grad.head.bev": gh_all[0],
        }
    )
    for t, (hm, bx) in enumerate(outs):
        out[f"output.task{t}.heatmap"] = hm
        out[f"output.task{t}.boxes"] = bx
    out.update(gts)
    for p, g in zip(pnames, gh_all[1:]):
        out[f"grad.head.{p}"] = g
    out = {k: (v.detach().to(torch.float32) if v.is_floating_point() else v.detach()).contiguous() for k, v in out.items()}
    path = os.path.join(OUT, "lss.safetensors")
    save_file(out, path)
    print(f"{path}: {len(out)} tensors, {sum(v.numel() for v in out.values())} values, {os.path.getsize(path)} bytes")
    for k in ["output.depth", "output.bev", "output.bev_features", "grad.lift.feats", "grad.head.bev"]:
        print(f"  max |{k}| = {float(out[k].abs().max()):.4g}")


if __name__ == "__main__":
    main()
