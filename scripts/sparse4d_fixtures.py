#!/usr/bin/env python3
"""Writes crates/bevcon-sparse4d/tests/fixtures/sparse4d.safetensors: the pieces of Sparse4D v1
(anchor encoder, keypoints, projection into the cameras, one deformable feature aggregation with
the depth re-weighting, the refinement, the classification branch, the depth loss), written from
shared/spec/families.md ("Sparse4D v1") and the conventions bevcon-sparse4d documents, with the
parameter names of bevcon's `head.` node (the public Sparse4D v1 checkpoints' keys without the
`head.` prefix), and their outputs and gradients.

Run:  /work/venvs/torch/bin/python scripts/sparse4d_fixtures.py
(written with torch 2.15.0, CPU; deterministic.) Computed in float64 from values that are exactly
representable in float32 (weights, inputs and matrices are rounded to f32 first); every tensor is
stored as float32.

bevcon's conventions (crates/bevcon-sparse4d/src/anchor.rs), followed here:
  anchor = [x, y, z, log w, log l, log h, sin yaw, cos yaw, vx, vy, vz]; a keypoint scale
  [s_x, s_y, s_z] is a fraction of [l, w, h] (value 4, 3, 5 of the anchor) in the box frame,
  rotated by (sin, cos) = (value 6, value 7), moved to the centre; the projection divides by the
  depth clamped at 1e-5 and normalises by the network input's (W, H); aggregation weights are
  laid out (camera, level, point, group) in weights_fc's output.

Sizes: B = 2 samples, N = 2 cameras, C = 16 channels, G = 4 groups, A = 5 anchors per sample,
3 fixed keypoints (asymmetric, so l / w / h and the rotation are pinned) + 2 learned, L = 3 levels
of 8 x 12, 4 x 6, 2 x 3 on a 64 x 96 network input, depth module with 1 FFN and 12 bins
(1, 6, ..., 56), 10 classes, time interval 0.5 s.

Keys (besides the weights, under bevcon's names below `head.`):
  input.fix_scale [3, 3], input.image_hw [2] (H, W), input.bev_to_img [B, N, 4, 4]
  input.level{l} [B, N, C, H_l, W_l]   feature maps
  input.anchor [B, A, 11], input.feature [B, A, C] (instance features), input.embed [B, A, C]
  input.scale [B, A, P, 3]             the keypoint scales (fixed, then learned) of input.anchor
  output.kp [B, A, P, 3]               keypoints (FeatureAggregation::keypoints)
  output.uv [B, A P, N, 2], output.cam_depth [B, A P, N] (unclamped depth per camera)
  g.kp, g.uv                           L = sum(kp g.kp) + sum(uv g.uv) (g.uv zero behind a camera)
  grad.kp.{anchor, feature, <param>}
  output.enc [B, A, C]; g.enc; grad.enc.{anchor, <param>}
  input.conf_features [B, A, P, C]; output.conf [B, A, P, 1] (confidence at input.anchor's range)
  output.agg [B, A, C] (with depth re-weighting), output.agg_nodepth [B, A, C]
  g.agg; grad.agg.{level{l}, anchor, feature, embed, <param>}
  output.refine [B, A, 11]; g.refine; grad.refine.{anchor, feature, embed, <param>}
  output.cls [B, A, 10]; g.cls; grad.cls.{feature, <param>}
  input.gt{s} [1, n_s, 11] ground-truth anchors (n = 3, 2); output.depth_loss []
  grad.depth.{level{l}, gt{s}, <param>}
"""
import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "crates", "bevcon-sparse4d", "tests", "fixtures")
DT = torch.float64
torch.manual_seed(0)
GEN = torch.Generator().manual_seed(20250107)

B, N, C, G, A = 2, 2, 16, 4, 5
H_IN, W_IN = 64, 96
LEVELS = [(8, 12), (4, 6), (2, 3)]
L = len(LEVELS)
FIX = [[0.0, 0.0, 0.0], [0.45, 0.0, 0.0], [0.0, -0.45, 0.3]]
NUM_LEARN = 2
P = len(FIX) + NUM_LEARN
MIN_D, MAX_D, INTERVAL = 1.0, 56.0, 5.0
FFN_LAYERS = 1
TIME_INTERVAL = 0.5
NUM_CLASSES = 10
GT_COUNTS = [3, 2]


def f32r(t):
    """Rounded to float32, back in float64."""
    return t.to(torch.float32).to(DT)


def randn(*shape, std=1.0):
    return f32r(torch.randn(*shape, generator=GEN, dtype=DT) * std)


def rand(*shape, lo=0.0, hi=1.0):
    return f32r(torch.rand(*shape, generator=GEN, dtype=DT) * (hi - lo) + lo)


def fix_t():
    """The fixed scales as bevcon holds them (f32)."""
    return f32r(torch.tensor(FIX, dtype=DT))


def depth_bins():
    v, d = [], MIN_D
    while d <= MAX_D + 1e-5:
        v.append(d)
        d += INTERVAL
    return torch.tensor(v, dtype=DT)


# ---------------------------------------------------------------- modules (bevcon's names)
def linear_relu_ln2(cin, c):
    """(Linear, ReLU, LN) x 2: indices 0 .. 5 (parameters at 0, 2, 3, 5)."""
    return nn.Sequential(nn.Linear(cin, c), nn.ReLU(), nn.LayerNorm(c), nn.Linear(c, c), nn.ReLU(), nn.LayerNorm(c))


class AnchorEncoder(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.pos_fc = linear_relu_ln2(3, c)
        self.size_fc = linear_relu_ln2(3, c)
        self.yaw_fc = linear_relu_ln2(2, c)
        self.vel_fc = linear_relu_ln2(3, c)
        self.output_fc = linear_relu_ln2(c, c)

    def forward(self, a):
        x = self.pos_fc(a[..., 0:3]) + self.size_fc(a[..., 3:6]) + self.yaw_fc(a[..., 6:8]) + self.vel_fc(a[..., 8:11])
        return self.output_fc(x)


class KpsGenerator(nn.Module):
    def __init__(self, c, n_learn):
        super().__init__()
        self.learnable_fc = nn.Linear(c, n_learn * 3)


class FeatureAggregation(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.kps_generator = KpsGenerator(c, NUM_LEARN)
        self.weights_fc = nn.Linear(c, G * N * L * P)
        self.output_proj = nn.Linear(c, c)


class Scale(nn.Module):
    def __init__(self, n):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(n, dtype=DT))

    def forward(self, x):
        return x * self.scale


class Refinement(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Linear(c, c), nn.ReLU(), nn.Linear(c, c), nn.ReLU(), nn.LayerNorm(c),
            nn.Linear(c, c), nn.ReLU(), nn.Linear(c, c), nn.ReLU(), nn.LayerNorm(c),
            nn.Linear(c, 11), Scale(11),
        )
        self.cls_layers = nn.Sequential(nn.Linear(c, c), nn.ReLU(), nn.LayerNorm(c), nn.Linear(c, c), nn.ReLU(), nn.LayerNorm(c), nn.Linear(c, NUM_CLASSES))


class ResFfn(nn.Module):
    """x + Linear(ReLU(Linear(x))): names layers.0.0, layers.1."""

    def __init__(self, c):
        super().__init__()
        self.layers = nn.Sequential(nn.Sequential(nn.Linear(c, c), nn.ReLU()), nn.Linear(c, c))

    def forward(self, x):
        return x + self.layers(x)


class DepthModule(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.depth_fc = nn.Sequential(*[ResFfn(c) for _ in range(FFN_LAYERS)], nn.Linear(c, len(depth_bins())))


class Head(nn.Module):
    def __init__(self):
        super().__init__()
        self.anchor_encoder = AnchorEncoder(C)
        self.layers = nn.ModuleDict({"2": FeatureAggregation(C), "6": Refinement(C)})
        self.depth_module = DepthModule(C)


def randomise(model):
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("scale"):
                p.copy_(rand(*p.shape, lo=0.5, hi=1.5))
            elif p.dim() == 2:
                std = 1.0 / math.sqrt(p.shape[1])
                if "weights_fc" in name:
                    std = 0.8  # logits of a few units: a far from uniform softmax
                elif "learnable_fc" in name:
                    std = 0.6
                p.copy_(randn(*p.shape, std=std))
            elif p.dim() == 1 and name.endswith("weight"):  # LayerNorm
                p.copy_(rand(*p.shape, lo=0.6, hi=1.4))
            else:
                p.copy_(randn(*p.shape, std=0.3))


# ---------------------------------------------------------------- rig
def bev_to_img(yaw, pos, fx, fy, cx, cy):
    """A pinhole camera at `pos` looking along `yaw` (horizontal), x right, y down."""
    fwd = [math.cos(yaw), math.sin(yaw), 0.0]
    right = [math.sin(yaw), -math.cos(yaw), 0.0]
    down = [0.0, 0.0, -1.0]
    def row(a):
        return a + [-(a[0] * pos[0] + a[1] * pos[1] + a[2] * pos[2])]
    r, d, z = row(right), row(down), row(fwd)
    m = torch.zeros(4, 4, dtype=DT)
    for k in range(4):
        m[0, k] = fx * r[k] + cx * z[k]
        m[1, k] = fy * d[k] + cy * z[k]
        m[2, k] = z[k]
    m[3, 3] = 1.0
    return f32r(m)


CAM_YAWS = [[0.0, 0.8], [0.5, 1.4]]
HALF_FOV = math.radians(35.0)


def make_rig():
    f = W_IN / 2.0 / math.tan(HALF_FOV)
    ms = []
    for s in range(B):
        row = []
        for n in range(N):
            pos = [0.4 * n - 0.2 + 0.1 * s, 0.3 * s - 0.1, 1.5 + 0.05 * n]
            row.append(bev_to_img(CAM_YAWS[s][n], pos, f * (1.0 + 0.03 * n), f * (1.02 - 0.02 * s), W_IN / 2.0 + 1.3 - n, H_IN / 2.0 - 0.7 + s))
        ms.append(torch.stack(row))
    return torch.stack(ms)


# ---------------------------------------------------------------- the pieces
def keypoints(anchor, scale):
    """anchor [B, A, 11], scale [B, A, P, 3] fractions of (l, w, h) -> [B, A, P, 3]."""
    w, l, h = anchor[..., 3].exp(), anchor[..., 4].exp(), anchor[..., 5].exp()
    local = scale * torch.stack([l, w, h], -1)[:, :, None, :]
    sin, cos = anchor[..., 6], anchor[..., 7]
    zero, one = torch.zeros_like(sin), torch.ones_like(sin)
    rot = torch.stack([torch.stack([cos, -sin, zero], -1), torch.stack([sin, cos, zero], -1), torch.stack([zero, zero, one], -1)], -2)  # [B, A, 3, 3]
    return (rot[:, :, None] @ local[..., None]).squeeze(-1) + anchor[:, :, None, 0:3]


def learned_scale(agg, feature):
    b, a = feature.shape[:2]
    return torch.sigmoid(agg.kps_generator.learnable_fc(feature)).reshape(b, a, NUM_LEARN, 3) - 0.5


def all_scale(agg, feature):
    b, a = feature.shape[:2]
    fixed = fix_t()[None, None].expand(b, a, len(FIX), 3)
    return torch.cat([fixed, learned_scale(agg, feature)], 2)


def project(points, m):
    """points [B, K, 3], m [B, N, 4, 4] -> uv [B, K, N, 2], depth [B, K, N]."""
    hom = torch.cat([points, torch.ones_like(points[..., :1])], -1)
    cam = torch.einsum("bnij,bkj->bkni", m, hom)
    d = cam[..., 2:3]
    uv = cam[..., 0:2] / d.clamp(min=1e-5)
    return uv / torch.tensor([W_IN, H_IN], dtype=DT), d[..., 0]


def sample(levels, uv, a, p):
    """Bilinear samples of every level at uv [B, A P, N, 2]: [B, A, N, L, P, C]
    (grid_sample, zero padding, align_corners False, on 2 uv - 1)."""
    b = uv.shape[0]
    grid = (uv.reshape(b, a, p, N, 2).permute(0, 3, 1, 2, 4) * 2.0 - 1.0).flatten(0, 1)  # [B N, A, P, 2]
    out = []
    for fm in levels:
        s = F.grid_sample(fm.flatten(0, 1), grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # [B N, C, A, P]
        out.append(s.reshape(b, N, C, a, p))
    f = torch.stack(out, 2)  # [B, N, L, C, A, P]
    return f.permute(0, 4, 1, 2, 5, 3)  # [B, A, N, L, P, C]


def confidence(dm, features, centre_xy):
    """features [B, A, P, C], centre_xy [B, A, 2] -> [B, A, P, 1]: the bin softmax at the range,
    the two nearest bins' linear weights over the sum of their squares."""
    x = features
    for m in list(dm.depth_fc)[:-1]:
        x = m(x)
    prob = dm.depth_fc[-1](x).softmax(-1)
    bins = depth_bins()
    r = centre_xy.norm(dim=-1, keepdim=True).clamp(min=MIN_D + 1e-5, max=bins[-1].item() - 1e-5)  # [B, A, 1]
    w = 1.0 - (r - bins).abs() / INTERVAL
    top2 = w.topk(2, dim=-1).values
    w = torch.where(w >= top2[..., 1:2], w, torch.zeros_like(w))
    norm = top2[..., 0:1] ** 2 + top2[..., 1:2] ** 2
    return ((prob * w[:, :, None]).sum(-1, keepdim=True)) / norm[:, :, None]


def aggregate(head, levels, m, feature, anchor, embed, depth=True):
    agg = head.layers["2"]
    b, a = feature.shape[:2]
    kp = keypoints(anchor, all_scale(agg, feature))
    w = agg.weights_fc(feature + embed).reshape(b, a, N * L * P, G).softmax(2).reshape(b, a, N, L, P, G)
    uv, _ = project(kp.reshape(b, a * P, 3), m)
    s = sample(levels, uv, a, P)  # [B, A, N, L, P, C]
    s = (s.reshape(b, a, N, L, P, G, C // G) * w[..., None]).sum(2).sum(2).reshape(b, a, P, C)
    if depth:
        s = s * confidence(head.depth_module, s, anchor[..., 0:2])
    return agg.output_proj(s.sum(2)) + feature


def refine(head, feature, anchor, embed):
    out = head.layers["6"].layers(feature + embed)
    pos_size = out[..., 0:6] + anchor[..., 0:6]
    yaw = out[..., 6:8]
    vel = out[..., 8:11] / TIME_INTERVAL + anchor[..., 8:11]
    return torch.cat([pos_size, yaw, vel], -1)


def depth_loss(head, levels, m, gts):
    total = sum(g.shape[1] for g in gts)
    fixed = fix_t()
    loss = torch.zeros((), dtype=DT)
    for s, gt in enumerate(gts):
        n_b = gt.shape[1]
        kp = keypoints(gt, fixed[None, None].expand(1, n_b, len(FIX), 3))
        uv, _ = project(kp.reshape(1, n_b * len(FIX), 3), m[s : s + 1])
        f = sample([lv[s : s + 1] for lv in levels], uv, n_b, len(FIX)).mean(2).mean(2)  # [1, n, P_f, C]
        conf = confidence(head.depth_module, f, gt[..., 0:2]).clamp(min=1e-12)
        loss = loss - conf.log().sum()
    return loss / total / len(FIX)


# ---------------------------------------------------------------- inputs
def random_anchors(b, a, kinds, far=None):
    """Anchors by kind: "both" between the two cameras' axes (seen by both), "cam0" / "cam1"
    near that camera's axis, "side" in front of camera 0 but outside its field of view (behind
    camera 1), "back" behind both cameras."""
    rows = []
    for s in range(b):
        y0, y1 = CAM_YAWS[s]
        for i in range(a):
            kind = kinds[i % len(kinds)]
            jit = float(rand(1, lo=-0.4, hi=0.4))
            ang = {"both": (y0 + y1) / 2.0 + 0.3 * jit, "cam0": y0 + jit, "cam1": y1 + jit, "side": y0 - 0.95 + 0.2 * jit, "back": (y0 + y1) / 2.0 + math.pi + jit}[kind]
            rng = float(rand(1, lo=5.0, hi=32.0))
            if far is not None and (s, i) == far:
                rng = 59.0  # beyond the last bin: the range is clamped
            yaw = float(rand(1, lo=-math.pi, hi=math.pi))
            k = float(rand(1, lo=0.9, hi=1.1))  # (sin, cos) slightly off the unit circle: used as they are
            rows.append([rng * math.cos(ang), rng * math.sin(ang), float(rand(1, lo=-1.0, hi=1.0)),
                         math.log(float(rand(1, lo=0.6, hi=2.5))), math.log(float(rand(1, lo=1.5, hi=5.0))), math.log(float(rand(1, lo=0.8, hi=2.2))),
                         k * math.sin(yaw), k * math.cos(yaw),
                         float(rand(1, lo=-4.0, hi=4.0)), float(rand(1, lo=-4.0, hi=4.0)), float(rand(1, lo=-0.5, hi=0.5))])
    return f32r(torch.tensor(rows, dtype=DT).reshape(b, a, 11))


def sampling_margin(uv, depth):
    """Smallest distance (pixels of any level) of a sampled point to a pixel centre line, over
    the points in front of a camera and near the image; and the counts inside / outside / behind."""
    margin = float("inf")
    inside = ((depth > 1e-5) & (uv >= 0).all(-1) & (uv <= 1).all(-1))
    front = depth > 1e-5
    assert float(depth.abs().min()) > 1e-2, "a point lies in a camera's plane"
    for h, w in LEVELS:
        x = uv[..., 0] * w - 0.5
        y = uv[..., 1] * h - 0.5
        near = front & (x > -1.5) & (x < w + 0.5) & (y > -1.5) & (y < h + 0.5)
        for c in (x, y):
            dist = (c - c.round()).abs()
            if near.any():
                margin = min(margin, float(dist[near].min()))
    return margin, int(inside.sum()), int((front & ~inside).sum()), int((~front).sum())


def main():
    os.makedirs(OUT, exist_ok=True)
    head = Head().to(DT)
    randomise(head)
    weights = {k: v.detach().clone() for k, v in head.state_dict().items()}
    params = dict(head.named_parameters())
    rig = make_rig()
    levels = [randn(B, N, C, h, w) for h, w in LEVELS]

    # anchors whose sampled points keep away from the bilinear kinks (a f32 / f64 disagreement
    # on the cell would change the gradient), drawn until they do
    feature, embed = randn(B, A, C), randn(B, A, C)
    for attempt in range(200):
        anchor = random_anchors(B, A, ["both", "cam0", "cam1", "side", "back"], far=(0, 2))
        with torch.no_grad():
            kp = keypoints(anchor, all_scale(head.layers["2"], feature))
            uv, dep = project(kp.reshape(B, A * P, 3), rig)
        margin, n_in, n_out, n_behind = sampling_margin(uv, dep)
        if margin > 2e-3:
            break
    else:
        raise SystemExit("no anchors with a sampling margin")
    print(f"anchors: attempt {attempt}, sampling margin {margin:.2e} px; (keypoint, camera) pairs inside {n_in}, outside {n_out}, behind {n_behind}")
    for attempt in range(200):
        gts = [random_anchors(1, n, ["cam1", "both", "side"]) for n in GT_COUNTS]
        ok = True
        for s, gt in enumerate(gts):
            kp = keypoints(gt, fix_t()[None, None].expand(1, gt.shape[1], len(FIX), 3))
            uv_g, dep_g = project(kp.reshape(1, -1, 3), rig[s : s + 1])
            mg, gi, go, gb = sampling_margin(uv_g, dep_g)
            ok &= mg > 2e-3
        if ok:
            break
    else:
        raise SystemExit("no ground-truth anchors with a sampling margin")
    print(f"gt anchors: attempt {attempt}")

    out = dict(weights)
    out.update({"input.fix_scale": fix_t(), "input.image_hw": torch.tensor([H_IN, W_IN], dtype=DT), "input.bev_to_img": rig,
                "input.anchor": anchor, "input.feature": feature, "input.embed": embed})
    for i, lv in enumerate(levels):
        out[f"input.level{i}"] = lv

    def grads(loss, named):
        names = list(named.keys())
        gs = torch.autograd.grad(loss, [named[k] for k in names])
        return dict(zip(names, gs))

    # --- keypoints and projection
    an, fe = anchor.clone().requires_grad_(True), feature.clone().requires_grad_(True)
    sc = all_scale(head.layers["2"], fe)
    kp = keypoints(an, sc)
    uv, dep = project(kp.reshape(B, A * P, 3), rig)
    g_kp = randn(*kp.shape)
    g_uv = randn(*uv.shape) * (dep > 1e-5)[..., None].to(DT)
    kp_params = ["layers.2.kps_generator.learnable_fc.weight", "layers.2.kps_generator.learnable_fc.bias"]
    gd = grads((kp * g_kp).sum() + (uv * g_uv).sum(), {"anchor": an, "feature": fe, **{p: params[p] for p in kp_params}})
    out.update({"input.scale": sc, "output.kp": kp, "output.uv": uv, "output.cam_depth": dep, "g.kp": g_kp, "g.uv": g_uv})
    out.update({f"grad.kp.{k}": v for k, v in gd.items()})
    print(f"uv in front: max |uv| {float(uv.detach()[dep > 1e-5].abs().max()):.3f}; behind: max |uv| {float(uv.detach()[dep <= 1e-5].abs().max()):.3e}")

    # --- anchor encoder
    an = anchor.clone().requires_grad_(True)
    enc = head.anchor_encoder(an)
    g_enc = randn(*enc.shape)
    enc_params = ["anchor_encoder.pos_fc.0.weight", "anchor_encoder.size_fc.2.weight", "anchor_encoder.yaw_fc.5.bias", "anchor_encoder.vel_fc.3.weight", "anchor_encoder.output_fc.0.weight", "anchor_encoder.output_fc.5.weight"]
    gd = grads((enc * g_enc).sum(), {"anchor": an, **{p: params[p] for p in enc_params}})
    out.update({"output.enc": enc, "g.enc": g_enc})
    out.update({f"grad.enc.{k}": v for k, v in gd.items()})

    # --- depth confidence on given features
    cf = randn(B, A, P, C)
    out["input.conf_features"] = cf
    out["output.conf"] = confidence(head.depth_module, cf, anchor[..., 0:2])

    # --- one aggregation
    lv = [x.clone().requires_grad_(True) for x in levels]
    an, fe, em = anchor.clone().requires_grad_(True), feature.clone().requires_grad_(True), embed.clone().requires_grad_(True)
    agg = aggregate(head, lv, rig, fe, an, em, depth=True)
    g_agg = randn(*agg.shape)
    agg_params = ["layers.2.weights_fc.weight", "layers.2.weights_fc.bias", "layers.2.kps_generator.learnable_fc.weight", "layers.2.output_proj.weight",
                  "depth_module.depth_fc.0.layers.0.0.weight", "depth_module.depth_fc.1.bias"]
    named = {f"level{i}": x for i, x in enumerate(lv)}
    named.update({"anchor": an, "feature": fe, "embed": em})
    named.update({p: params[p] for p in agg_params})
    gd = grads((agg * g_agg).sum(), named)
    out.update({"output.agg": agg, "g.agg": g_agg})
    out.update({f"grad.agg.{k}": v for k, v in gd.items()})
    with torch.no_grad():
        out["output.agg_nodepth"] = aggregate(head, levels, rig, feature, anchor, embed, depth=False)
        diff = (out["output.agg_nodepth"] - agg).abs().max()
        print(f"aggregation: max |agg - feature| {float((agg - feature).abs().max()):.3f}; depth re-weighting changes it by {float(diff):.3f}")

    # --- refinement and classification
    an, fe, em = anchor.clone().requires_grad_(True), feature.clone().requires_grad_(True), embed.clone().requires_grad_(True)
    ref = refine(head, fe, an, em)
    g_ref = randn(*ref.shape)
    ref_params = ["layers.6.layers.0.weight", "layers.6.layers.4.weight", "layers.6.layers.7.bias", "layers.6.layers.10.weight", "layers.6.layers.10.bias", "layers.6.layers.11.scale"]
    gd = grads((ref * g_ref).sum(), {"anchor": an, "feature": fe, "embed": em, **{p: params[p] for p in ref_params}})
    out.update({"output.refine": ref, "g.refine": g_ref})
    out.update({f"grad.refine.{k}": v for k, v in gd.items()})

    fe = feature.clone().requires_grad_(True)
    cls = head.layers["6"].cls_layers(fe)
    g_cls = randn(*cls.shape)
    cls_params = ["layers.6.cls_layers.0.weight", "layers.6.cls_layers.2.bias", "layers.6.cls_layers.6.weight", "layers.6.cls_layers.6.bias"]
    gd = grads((cls * g_cls).sum(), {"feature": fe, **{p: params[p] for p in cls_params}})
    out.update({"output.cls": cls, "g.cls": g_cls})
    out.update({f"grad.cls.{k}": v for k, v in gd.items()})

    # --- depth loss
    lv = [x.clone().requires_grad_(True) for x in levels]
    gv = [g.clone().requires_grad_(True) for g in gts]
    dl = depth_loss(head, lv, rig, gv)
    dl_params = ["depth_module.depth_fc.0.layers.0.0.bias", "depth_module.depth_fc.0.layers.1.weight", "depth_module.depth_fc.1.weight"]
    named = {f"level{i}": x for i, x in enumerate(lv)}
    named.update({f"gt{s}": g for s, g in enumerate(gv)})
    named.update({p: params[p] for p in dl_params})
    gd = grads(dl, named)
    for s, g in enumerate(gts):
        out[f"input.gt{s}"] = g
    out["output.depth_loss"] = dl
    out.update({f"grad.depth.{k}": v for k, v in gd.items()})
    print(f"depth loss {float(dl.detach()):.6f}")

    out = {k: v.detach().to(torch.float32).contiguous() for k, v in out.items()}
    path = os.path.join(OUT, "sparse4d.safetensors")
    save_file(out, path)
    print(f"{path}: {len(out)} tensors, {sum(v.numel() for v in out.values())} values, {os.path.getsize(path)} bytes")


if __name__ == "__main__":
    torch.set_num_threads(2)
    main()
