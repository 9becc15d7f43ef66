#!/usr/bin/env python3
"""Writes the parity fixtures of crates/bevcon-layers/tests/fixtures/ (torch + torchvision).

Run:  /work/venvs/torch/bin/python scripts/layers_fixtures.py
(written with torch 2.15.0 and torchvision 0.29.2, CPU; the output is deterministic.)
Every fixture holds inputs, the reference outputs and the gradients of sum(out * gout) w.r.t. the
inputs (gout is stored too). All tensors are float32 unless named *_f64.
ResNet weights are NOT stored: both sides generate them from a counter-based hash (see
`det_uniform`, mirrored by `det_uniform` in crates/bevcon-layers/tests/layers/common.rs), so the ResNet-18/50 fixtures hold
only the input and the features.
"""
import math
import os

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from safetensors.torch import save_file

OUT = os.path.join(os.path.dirname(__file__), "..", "crates", "bevcon-layers", "tests", "fixtures")
os.makedirs(OUT, exist_ok=True)
torch.manual_seed(0)
g = torch.Generator().manual_seed(1234)


def rnd(*shape, lo=-1.0, hi=1.0, dtype=torch.float32):
    return (torch.rand(*shape, generator=g, dtype=torch.float64) * (hi - lo) + lo).to(dtype)


def save(name, d):
    d = {k: v.detach().contiguous() for k, v in d.items()}
    save_file(d, os.path.join(OUT, name))
    print(name, sum(v.numel() for v in d.values()), "values")


# ---------------------------------------------------------------- deterministic weights
M64 = (1 << 64) - 1


def fnv1a(s: str) -> int:
    h = 0xCBF29CE484222325
    for b in s.encode():
        h ^= b
        h = (h * 0x100000001B3) & M64
    return h


def det_uniform(key: str, n: int) -> np.ndarray:
    """splitmix64(fnv1a(key) + (i + 1) * golden) -> uniform [0, 1) with 53 bits, i = 0..n-1."""
    with np.errstate(over="ignore"):
        i = np.arange(1, n + 1, dtype=np.uint64)
        x = np.uint64(fnv1a(key)) + i * np.uint64(0x9E3779B97F4A7C15)
        z = x
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
        return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def det_tensor(key: str, shape) -> torch.Tensor:
    """The deterministic value of a torchvision ResNet state_dict entry (mirrors Rust)."""
    n = int(np.prod(shape)) if len(shape) else 1
    u = det_uniform(key, n)
    if key.endswith("num_batches_tracked"):
        return torch.zeros(shape, dtype=torch.long)
    if key.endswith("running_mean"):
        v = 0.2 * (u - 0.5)
    elif key.endswith("running_var"):
        v = 0.5 + u
    elif key.endswith("bias"):
        v = 0.2 * (u - 0.5)
    elif len(shape) == 1:  # BN weight
        v = 0.8 + 0.4 * u
    else:  # conv / linear weight: He-uniform
        fan_in = int(np.prod(shape[1:]))
        a = math.sqrt(6.0 / fan_in)
        v = (2.0 * u - 1.0) * a
    return torch.from_numpy(v.astype(np.float32)).reshape(shape)


def det_state_dict(model):
    return {k: det_tensor(k, tuple(v.shape)) for k, v in model.state_dict().items()}


def grads(out, inputs, gout=None):
    if gout is None:
        gout = rnd(*out.shape, dtype=out.dtype)
    gs = torch.autograd.grad((out * gout).sum(), inputs, allow_unused=True)
    return gout, gs


# ---------------------------------------------------------------- safe ops
def fx_ops():
    d = {}
    # layer norm
    x = rnd(3, 5, 8).requires_grad_()
    w = rnd(8).requires_grad_()
    b = rnd(8).requires_grad_()
    y = F.layer_norm(x, (8,), w, b, 1e-5)
    go, (gx, gw, gb) = grads(y, (x, w, b))
    d.update(ln_x=x, ln_w=w, ln_b=b, ln_y=y, ln_gout=go, ln_gx=gx, ln_gw=gw, ln_gb=gb)
    # softmax over dim 1
    x = rnd(4, 6, 3, lo=-3, hi=3).requires_grad_()
    y = torch.softmax(x, 1)
    go, (gx,) = grads(y, (x,))
    d.update(sm_x=x, sm_y=y, sm_gout=go, sm_gx=gx)
    # upsampling
    for ac in (True, False):
        x = rnd(2, 3, 5, 7).requires_grad_()
        y = F.interpolate(x, size=(11, 16), mode="bilinear", align_corners=ac)
        go, (gx,) = grads(y, (x,))
        t = "t" if ac else "f"
        d.update({f"bil{t}_x": x, f"bil{t}_y": y, f"bil{t}_gout": go, f"bil{t}_gx": gx})
        y = F.interpolate(x, scale_factor=4, mode="bilinear", align_corners=ac)
        go, (gx,) = grads(y, (x,))
        d.update({f"bil4{t}_y": y, f"bil4{t}_gout": go, f"bil4{t}_gx": gx})
    x = rnd(2, 3, 5, 7).requires_grad_()
    y = F.interpolate(x, size=(9, 15), mode="nearest")
    go, (gx,) = grads(y, (x,))
    d.update(nn_x=x, nn_y=y, nn_gout=go, nn_gx=gx)
    # max pool 3x3 s2 p1 (odd and even sizes)
    for nm, (h, w) in (("a", (9, 12)), ("b", (8, 11))):
        x = rnd(2, 3, h, w).requires_grad_()
        y = F.max_pool2d(x, 3, 2, 1)
        go, (gx,) = grads(y, (x,))
        d.update({f"mp{nm}_x": x, f"mp{nm}_y": y, f"mp{nm}_gout": go, f"mp{nm}_gx": gx})
    # ties: relu'd input with many zeros (PyTorch routes to the first max)
    x = rnd(1, 2, 7, 8).relu().requires_grad_()
    y = F.max_pool2d(x, 3, 2, 1)
    go, (gx,) = grads(y, (x,))
    d.update(mpt_x=x, mpt_y=y, mpt_gout=go, mpt_gx=gx)
    # stride-2 conv, H and W of different parity
    for nm, (h, w, k, p) in (("a", (9, 12, 3, 1)), ("b", (10, 7, 3, 1)), ("c", (11, 14, 7, 3)), ("d", (8, 9, 1, 0))):
        x = rnd(2, 3, h, w).requires_grad_()
        wt = rnd(4, 3, k, k).requires_grad_()
        bs = rnd(4).requires_grad_()
        y = F.conv2d(x, wt, bs, stride=2, padding=p)
        go, (gx, gw, gb) = grads(y, (x, wt, bs))
        d.update({f"cv{nm}_x": x, f"cv{nm}_w": wt, f"cv{nm}_b": bs, f"cv{nm}_y": y, f"cv{nm}_gout": go,
                  f"cv{nm}_gx": gx, f"cv{nm}_gw": gw, f"cv{nm}_gb": gb})
    save("ops.safetensors", d)


# ---------------------------------------------------------------- sampling
def msda_reference(value, shapes, loc, attn):
    """Written from the formula: per level, grid_sample(value_l, 2 loc - 1, zeros, ac=False),
    times the attention weights, summed over levels and points."""
    bs, nk, nh, hd = value.shape
    nq, nl, npnt = loc.shape[1], loc.shape[3], loc.shape[4]
    out = 0
    start = 0
    for lvl, (h, w) in enumerate(shapes):
        v = value[:, start:start + h * w].permute(0, 2, 3, 1).reshape(bs * nh, hd, h, w)
        grid = (2 * loc[:, :, :, lvl] - 1).permute(0, 2, 1, 3, 4).reshape(bs * nh, nq, npnt, 2)
        s = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        a = attn[:, :, :, lvl].permute(0, 2, 1, 3).reshape(bs * nh, 1, nq, npnt)
        out = out + (s * a).sum(-1)
        start += h * w
    return out.reshape(bs, nh * hd, nq).transpose(1, 2)


def fx_sampling():
    d = {}
    for ac in (True, False):
        t = "t" if ac else "f"
        x = rnd(2, 3, 5, 7).requires_grad_()
        grid = rnd(2, 4, 6, 2, lo=-1.3, hi=1.3)
        # exact borders and corners
        grid[0, 0, 0] = torch.tensor([-1.0, -1.0])
        grid[0, 0, 1] = torch.tensor([1.0, 1.0])
        grid[0, 0, 2] = torch.tensor([1.0, -1.0])
        grid[1, 3, 5] = torch.tensor([0.0, 0.0])
        grid[1, 3, 4] = torch.tensor([5.0, -7.0])
        grid = grid.requires_grad_()
        y = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=ac)
        go, (gx, gg) = grads(y, (x, grid))
        d.update({f"gs{t}_x": x, f"gs{t}_grid": grid, f"gs{t}_y": y, f"gs{t}_gout": go, f"gs{t}_gx": gx, f"gs{t}_ggrid": gg})
    # deformable attention: 2 levels, 2 heads
    shapes = [(3, 4), (2, 3)]
    nk = sum(h * w for h, w in shapes)
    value = rnd(2, nk, 2, 4).requires_grad_()
    loc = rnd(2, 5, 2, 2, 3, 2, lo=-0.15, hi=1.15).requires_grad_()
    attn = rnd(2, 5, 2, 2, 3, lo=0, hi=1).requires_grad_()
    y = msda_reference(value, shapes, loc, attn)
    go, (gv, gl, ga) = grads(y, (value, loc, attn))
    d.update(msda_value=value, msda_loc=loc, msda_attn=attn, msda_y=y, msda_gout=go, msda_gvalue=gv, msda_gloc=gl,
             msda_gattn=ga, msda_shapes=torch.tensor(shapes, dtype=torch.int64))
    save("sampling.safetensors", d)


# ---------------------------------------------------------------- roi align
def bilinear_roi(img, y, x):
    """Scalar torchvision/mmcv RoI Align bilinear (independent python reference). img (H, W)."""
    h, w = img.shape
    if y < -1.0 or y > h or x < -1.0 or x > w:
        return 0.0
    y = max(y, 0.0)
    x = max(x, 0.0)
    yl, xl = int(y), int(x)
    if yl >= h - 1:
        yh = yl = h - 1
        y = float(yl)
    else:
        yh = yl + 1
    if xl >= w - 1:
        xh = xl = w - 1
        x = float(xl)
    else:
        xh = xl + 1
    ly, lx = y - yl, x - xl
    hy, hx = 1 - ly, 1 - lx
    return hy * hx * img[yl, xl] + hy * lx * img[yl, xh] + ly * hx * img[yh, xl] + ly * lx * img[yh, xh]


def roi_align_rotated_naive(feat, rois, out_hw, scale, sr, aligned, clockwise):
    """mmcv RoIAlignRotated semantics, written as plain loops (float64)."""
    feat = feat.double().numpy()
    n, c, h, w = feat.shape
    ph, pw = out_hw
    out = np.zeros((len(rois), c, ph, pw))
    for r, roi in enumerate(rois.double().numpy()):
        b = int(roi[0])
        off = 0.5 if aligned else 0.0
        cx, cy = roi[1] * scale - off, roi[2] * scale - off
        rw, rh = roi[3] * scale, roi[4] * scale
        th = -roi[5] if clockwise else roi[5]
        if not aligned:
            rw, rh = max(rw, 1.0), max(rh, 1.0)
        bh, bw = rh / ph, rw / pw
        gh = sr if sr > 0 else int(math.ceil(rh / ph))
        gw = sr if sr > 0 else int(math.ceil(rw / pw))
        cnt = max(gh * gw, 1)
        ct, st = math.cos(th), math.sin(th)
        for i in range(ph):
            for j in range(pw):
                for ch in range(c):
                    acc = 0.0
                    for iy in range(gh):
                        yy = -rh / 2 + i * bh + (iy + 0.5) * bh / gh
                        for ix in range(gw):
                            xx = -rw / 2 + j * bw + (ix + 0.5) * bw / gw
                            y = yy * ct + xx * st + cy
                            x = xx * ct - yy * st + cx
                            acc += bilinear_roi(feat[b, ch], y, x)
                    out[r, ch, i, j] = acc / cnt
    return torch.from_numpy(out)


def fx_roi():
    from torchvision.ops import roi_align
    d = {}
    x = rnd(2, 3, 9, 11).requires_grad_()
    rois = torch.tensor([
        [0, 1.0, 1.5, 6.0, 7.0],
        [1, 0.2, 0.3, 3.1, 2.2],
        [0, -2.0, -1.5, 4.0, 3.0],     # partly outside
        [1, 8.0, 6.0, 12.5, 10.5],      # over the far border
        [0, 3.0, 3.0, 3.2, 3.1],        # tiny
        [1, 0.0, 0.0, 11.0, 9.0],       # whole map
        [0, 20.0, 20.0, 25.0, 24.0],    # fully outside
    ])
    d["ra_x"] = x
    d["ra_rois"] = rois
    k = 0
    for aligned in (True, False):
        for sr in (2, -1):
            for scale in (1.0, 0.5):
                r = rois.clone()
                r[:, 1:] = r[:, 1:] / scale  # keep the boxes on the map at each scale
                y = roi_align(x, r, (3, 2), spatial_scale=scale, sampling_ratio=sr, aligned=aligned)
                go, (gx,) = grads(y, (x,))
                d.update({f"ra{k}_rois": r, f"ra{k}_y": y, f"ra{k}_gout": go, f"ra{k}_gx": gx,
                          f"ra{k}_cfg": torch.tensor([float(aligned), float(sr), scale])})
                k += 1
    # rotated, independent naive reference
    xr = rnd(2, 2, 10, 12)
    rr = torch.tensor([
        [0, 5.0, 4.0, 6.0, 3.0, 0.0],
        [1, 6.0, 5.0, 4.0, 7.0, 0.5],
        [0, 2.0, 8.0, 5.0, 2.5, -1.2],
        [1, 11.0, 1.0, 3.0, 3.0, 2.0],
        [0, 5.5, 5.5, 8.0, 4.0, math.pi / 2],
    ], dtype=torch.float64)
    k = 0
    for aligned, sr, scale, cw in ((True, 2, 1.0, False), (False, -1, 1.0, False), (True, -1, 0.5, True), (True, 3, 1.0, True)):
        r = rr.clone()
        r[:, 1:5] = r[:, 1:5] / scale
        y = roi_align_rotated_naive(xr, r, (3, 3), scale, sr, aligned, cw)
        d.update({f"rr{k}_rois": r.float(), f"rr{k}_y": y.float(), f"rr{k}_cfg": torch.tensor([float(aligned), float(sr), scale, float(cw)])})
        k += 1
    d["rr_x"] = xr
    save("roi.safetensors", d)


# ---------------------------------------------------------------- losses
def fx_losses():
    d = {}
    pred = rnd(6, 4, lo=-3, hi=3).requires_grad_()
    lab = torch.tensor([0, 3, 4, 1, 2, 4])  # 4 = background
    tgt = F.one_hot(lab, 5)[:, :4].float()
    w = rnd(6, 1, lo=0, hi=1)
    p = pred.sigmoid()
    pt = (1 - p) * tgt + p * (1 - tgt)
    fw = (0.25 * tgt + 0.75 * (1 - tgt)) * pt.pow(2)
    el = F.binary_cross_entropy_with_logits(pred, tgt, reduction="none") * fw
    l_mean = el.mean()
    l_avg = (el * w).sum() / (3.0 + torch.finfo(torch.float32).eps)
    l_sum = el.sum()
    (gm,) = torch.autograd.grad(l_mean, pred, retain_graph=True)
    (ga,) = torch.autograd.grad(l_avg, pred, retain_graph=True)
    d.update(fo_pred=pred, fo_tgt=tgt, fo_w=w, fo_mean=l_mean, fo_avg=l_avg, fo_sum=l_sum, fo_gmean=gm, fo_gavg=ga)
    # gaussian focal
    logits = rnd(2, 3, 5, 6, lo=-4, hi=4).requires_grad_()
    hm = rnd(2, 3, 5, 6, lo=0, hi=0.95)
    hm[0, 1, 2, 3] = 1.0
    hm[1, 0, 4, 5] = 1.0
    hm[1, 2, 0, 0] = 1.0
    pr = torch.clamp(logits.sigmoid(), 1e-4, 1 - 1e-4)
    eps = 1e-12
    pos = -(pr + eps).log() * (1 - pr).pow(2) * hm.eq(1)
    neg = -(1 - pr + eps).log() * pr.pow(2) * (1 - hm).pow(4)
    gl = (pos + neg).sum() / (3.0 + torch.finfo(torch.float32).eps)
    (gg,) = torch.autograd.grad(gl, logits)
    d.update(gf_logits=logits, gf_tgt=hm, gf_loss=gl, gf_glogits=gg)
    # L1 / smooth L1
    a = rnd(5, 10, lo=-2, hi=2).requires_grad_()
    b = rnd(5, 10, lo=-2, hi=2)
    cw = torch.tensor([1.0] * 8 + [0.2, 0.2]).expand(5, 10)
    l1 = ((a - b).abs() * cw).sum() / (4.0 + torch.finfo(torch.float32).eps)
    (g1,) = torch.autograd.grad(l1, a)
    dd = (a - b).abs()
    sl = torch.where(dd < 0.5, 0.5 * dd * dd / 0.5, dd - 0.25)
    sl = (sl * cw).mean()
    (gs,) = torch.autograd.grad(sl, a)
    d.update(l1_a=a, l1_b=b, l1_w=cw.contiguous(), l1_loss=l1, l1_ga=g1, sl1_loss=sl, sl1_ga=gs)
    # contrastive (paper form and InfoNCE), frame negatives
    n, dim = 7, 5
    f = F.normalize(rnd(n, dim), dim=1).requires_grad_()
    ft = F.normalize(rnd(n, dim), dim=1).requires_grad_()
    frames = torch.tensor([0, 0, 0, 1, 1, 2, 0])  # frame 2 has one instance
    tau = 0.2
    s = f @ ft.t() / tau
    same = frames[:, None] == frames[None, :]
    eye = torch.eye(n, dtype=torch.bool)
    valid = (same & ~eye).any(1)
    negs = s.masked_fill(~(same & ~eye), float("-inf"))
    lp = (torch.logsumexp(negs, 1) - s.diag())[valid].mean()
    gpf, gpt = torch.autograd.grad(lp, (f, ft), retain_graph=True)
    den = s.masked_fill(~same, float("-inf"))
    den_t = s.t().masked_fill(~same, float("-inf"))
    li = 0.5 * ((torch.logsumexp(den, 1) - s.diag())[valid].mean() + (torch.logsumexp(den_t, 1) - s.diag())[valid].mean())
    gif, git = torch.autograd.grad(li, (f, ft), retain_graph=True)
    # batch negatives, paper form
    negb = s.masked_fill(eye, float("-inf"))
    lb = (torch.logsumexp(negb, 1) - s.diag()).mean()
    d.update(co_f=f, co_ft=ft, co_frames=frames.to(torch.int64), co_paper=lp, co_paper_gf=gpf, co_paper_gft=gpt,
             co_infonce=li, co_infonce_gf=gif, co_infonce_gft=git, co_batch=lb)
    save("losses.safetensors", d)




# ---------------------------------------------------------------- backbones and necks
def resnet_features(m, x):
    y = m.maxpool(m.relu(m.bn1(m.conv1(x))))
    outs = []
    for layer in (m.layer1, m.layer2, m.layer3, m.layer4):
        y = layer(y)
        outs.append(y)
    return outs


def fx_resnet():
    d = {}
    m = torchvision.models.resnet18(weights=None)
    m.load_state_dict(det_state_dict(m))
    m.eval()
    x = rnd(2, 3, 70, 90).requires_grad_()
    c = resnet_features(m, x)
    g2, g5 = rnd(*c[0].shape), rnd(*c[3].shape)
    (gx,) = torch.autograd.grad((c[0] * g2).sum() + (c[3] * g5).sum(), x)
    d.update(r18_x=x, r18_g2=g2, r18_g5=g5, r18_gx=gx, **{f"r18_c{i + 2}": t for i, t in enumerate(c)})
    # training mode: batch statistics, and the running statistics after one step
    m.train()
    with torch.no_grad():
        c = resnet_features(m, x)
    d.update(**{f"r18t_c{i + 2}": t for i, t in enumerate(c)})
    sd = m.state_dict()
    for k in ("bn1", "layer1.0.bn1", "layer2.0.downsample.1", "layer4.1.bn2"):
        d[f"r18t_{k}.running_mean"] = sd[k + ".running_mean"]
        d[f"r18t_{k}.running_var"] = sd[k + ".running_var"]
    save("resnet18.safetensors", d)
    d = {}
    m = torchvision.models.resnet50(weights=None)
    m.load_state_dict(det_state_dict(m))
    m.eval()
    x = rnd(1, 3, 70, 90)
    with torch.no_grad():
        c = resnet_features(m, x)
    d.update(r50_x=x, **{f"r50_c{i + 2}": t for i, t in enumerate(c)})
    save("resnet50.safetensors", d)


class ConvModule(nn.Module):
    def __init__(self, cin, cout, k, s=1, p=0):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, s, p)

    def forward(self, x):
        return self.conv(x)


class FPNRef(nn.Module):
    """mmdet FPN semantics, transcribed (lateral 1x1, top-down nearest by size, 3x3 outputs,
    extra levels); out_ids mimics BEVDet's CustomFPN."""

    def __init__(self, in_channels, out_channels, num_outs, start_level=0, add_extra_convs=False,
                 relu_before_extra_convs=False, out_ids=None):
        super().__init__()
        self.num_outs, self.start, self.extra, self.relu_extra = num_outs, start_level, add_extra_convs, relu_before_extra_convs
        self.end = len(in_channels)
        self.out_ids = out_ids
        self.lateral_convs = nn.ModuleList()
        self.fpn_convs = nn.ModuleList()
        for i in range(start_level, self.end):
            self.lateral_convs.append(ConvModule(in_channels[i], out_channels, 1))
            if out_ids is None or (i - start_level) in out_ids:
                self.fpn_convs.append(ConvModule(out_channels, out_channels, 3, 1, 1))
        used = self.end - start_level
        if add_extra_convs:
            for j in range(num_outs - used):
                cin = in_channels[self.end - 1] if (j == 0 and add_extra_convs == "on_input") else out_channels
                self.fpn_convs.append(ConvModule(cin, out_channels, 3, 2, 1))

    def forward(self, inputs):
        lat = [c(inputs[i + self.start]) for i, c in enumerate(self.lateral_convs)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[2:], mode="nearest")
        used = len(lat)
        if self.out_ids is not None:
            return [self.fpn_convs[k](lat[i]) for k, i in enumerate(self.out_ids)]
        outs = [self.fpn_convs[i](lat[i]) for i in range(used)]
        if self.num_outs > used:
            if not self.extra:
                for _ in range(self.num_outs - used):
                    outs.append(F.max_pool2d(outs[-1], 1, stride=2))
            else:
                src = {"on_input": inputs[self.end - 1], "on_lateral": lat[-1], "on_output": outs[-1]}[self.extra]
                outs.append(self.fpn_convs[used](src))
                for i in range(used + 1, self.num_outs):
                    outs.append(self.fpn_convs[i](F.relu(outs[-1]) if self.relu_extra else outs[-1]))
        return outs


class BasicBlockRef(nn.Module):
    def __init__(self, cin, cout, stride=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = downsample

    def forward(self, x):
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + (self.downsample(x) if self.downsample is not None else x))


class BevResNetRef(nn.Module):
    """BEVDet CustomResNet semantics, transcribed."""

    def __init__(self, cin, num_layer=(2, 2, 2), stride=(2, 2, 2)):
        super().__init__()
        chans = [cin * 2 ** (i + 1) for i in range(len(num_layer))]
        layers = []
        cur = cin
        for i, n in enumerate(num_layer):
            blocks = [BasicBlockRef(cur, chans[i], stride[i], nn.Conv2d(cur, chans[i], 3, stride[i], 1))]
            cur = chans[i]
            blocks += [BasicBlockRef(cur, cur) for _ in range(n - 1)]
            layers.append(nn.Sequential(*blocks))
        self.layers = nn.Sequential(*layers)

    def forward(self, x):
        feats = []
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        return feats


class FPNLSSRef(nn.Module):
    """BEVDet FPN_LSS semantics, transcribed."""

    def __init__(self, cin, cout, scale_factor=4, extra_upsample=2):
        super().__init__()
        self.up = nn.Upsample(scale_factor=scale_factor, mode="bilinear", align_corners=True)
        f = 2
        self.conv = nn.Sequential(nn.Conv2d(cin, cout * f, 3, padding=1, bias=False), nn.BatchNorm2d(cout * f), nn.ReLU(),
                                  nn.Conv2d(cout * f, cout * f, 3, padding=1, bias=False), nn.BatchNorm2d(cout * f), nn.ReLU())
        self.up2 = nn.Sequential(nn.Upsample(scale_factor=extra_upsample, mode="bilinear", align_corners=True),
                                 nn.Conv2d(cout * f, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(),
                                 nn.Conv2d(cout, cout, 1, padding=0))

    def forward(self, feats):
        x2, x1 = feats[0], feats[2]
        x = torch.cat([x2, self.up(x1)], 1)
        return self.up2(self.conv(x))


def randomize_bn(m):
    for mod in m.modules():
        if isinstance(mod, nn.BatchNorm2d):
            with torch.no_grad():
                mod.weight.copy_(rnd(*mod.weight.shape, lo=0.5, hi=1.5))
                mod.bias.copy_(rnd(*mod.bias.shape, lo=-0.2, hi=0.2))
                mod.running_mean.copy_(rnd(*mod.running_mean.shape, lo=-0.2, hi=0.2))
                mod.running_var.copy_(rnd(*mod.running_var.shape, lo=0.5, hi=1.5))


def fx_necks():
    d = {}
    weights = {}
    ins = [rnd(2, 8, 15, 21).requires_grad_(), rnd(2, 16, 8, 11).requires_grad_(), rnd(2, 32, 4, 6).requires_grad_()]
    cases = {
        "a": dict(in_channels=[8, 16, 32], out_channels=8, num_outs=5, add_extra_convs="on_input", relu_before_extra_convs=True),
        "b": dict(in_channels=[8, 16, 32], out_channels=8, num_outs=4, start_level=1, add_extra_convs="on_output"),
        "c": dict(in_channels=[8, 16, 32], out_channels=8, num_outs=4),
        "d": dict(in_channels=[8, 16, 32], out_channels=8, num_outs=4, add_extra_convs="on_lateral", relu_before_extra_convs=True),
    }
    for k, kw in cases.items():
        m = FPNRef(**kw)
        outs = m(ins)
        gos = [rnd(*o.shape) for o in outs]
        gs = torch.autograd.grad(sum((o * g).sum() for o, g in zip(outs, gos)), ins, allow_unused=True)
        for i, (o, g) in enumerate(zip(outs, gos)):
            d[f"fpn{k}_out{i}"] = o
            d[f"fpn{k}_gout{i}"] = g
        for i, gi in enumerate(gs):
            d[f"fpn{k}_gin{i}"] = gi if gi is not None else torch.zeros_like(ins[i])
        if k == "a":
            torch.save(m.state_dict(), os.path.join(OUT, "fpn_a.pth"))
        else:
            weights.update({f"fpn{k}.{n}": v for n, v in m.state_dict().items()})
    for i, t in enumerate(ins):
        d[f"fpn_in{i}"] = t
    # BEVDet image neck (CustomFPN, out_ids [0])
    cin = [rnd(2, 16, 8, 11), rnd(2, 32, 4, 6)]
    m = FPNRef([16, 32], 12, 1, out_ids=[0])
    d.update(cfpn_in0=cin[0], cfpn_in1=cin[1], cfpn_out0=m(cin)[0])
    weights.update({f"cfpn.{n}": v for n, v in m.state_dict().items()})
    # BEV encoder + FPN_LSS (eval mode, random BN statistics)
    enc = BevResNetRef(4)
    neck = FPNLSSRef(8 + 32, 6)
    randomize_bn(enc)
    randomize_bn(neck)
    enc.eval()
    neck.eval()
    xb = rnd(2, 4, 16, 24).requires_grad_()
    feats = enc(xb)
    y = neck(feats)
    go = rnd(*y.shape)
    (gxb,) = torch.autograd.grad((y * go).sum(), xb)
    d.update(bev_x=xb, bev_f0=feats[0], bev_f1=feats[1], bev_f2=feats[2], lss_y=y, lss_gout=go, lss_gx=gxb)
    weights.update({f"enc.{n}": v for n, v in enc.state_dict().items()})
    weights.update({f"lss.{n}": v for n, v in neck.state_dict().items()})
    save("necks.safetensors", d)
    save("necks_weights.safetensors", {k: v for k, v in weights.items() if not k.endswith("num_batches_tracked")})


def fx_dcn():
    from torchvision.ops import deform_conv2d
    d = {}
    for k, (stride, dg) in enumerate(((1, 1), (2, 2))):
        x = rnd(2, 4, 9, 11).requires_grad_()
        w = rnd(6, 4, 3, 3, lo=-0.3, hi=0.3).requires_grad_()
        ow = rnd(dg * 27, 4, 3, 3, lo=-0.3, hi=0.3).requires_grad_()
        ob = rnd(dg * 27, lo=-0.5, hi=0.5).requires_grad_()
        out = F.conv2d(x, ow, ob, stride=stride, padding=1)
        o1, o2, mask = torch.chunk(out, 3, dim=1)
        offset = torch.cat((o1, o2), dim=1) * 2.0  # larger offsets reach outside the map
        # (the factor 2 is folded into the stored conv_offset weights below)
        mask = mask.sigmoid()
        y = deform_conv2d(x, offset, w, None, stride=stride, padding=1, mask=mask)
        go, (gx, gw, gow) = grads(y, (x, w, ow))
        scale = torch.ones(dg * 27, 1, 1, 1)
        scale[: dg * 18] = 2.0
        d.update({f"dcn{k}_x": x, f"dcn{k}_weight": w, f"dcn{k}_conv_offset.weight": ow * scale,
                  f"dcn{k}_conv_offset.bias": ob * scale[:, 0, 0, 0], f"dcn{k}_y": y, f"dcn{k}_gout": go, f"dcn{k}_gx": gx,
                  f"dcn{k}_gw": gw, f"dcn{k}_gow": gow / scale, f"dcn{k}_cfg": torch.tensor([stride, dg])})
    save("dcn.safetensors", d)


def fx_resnet_pth():
    """A real torchvision state_dict saved with torch.save (fp16 floats, int64 counters, the fc
    head): the stem and layer1 of ResNet-18, enough for a C2-only backbone."""
    m = torchvision.models.resnet18(weights=None)
    m.load_state_dict(det_state_dict(m))
    keep = {k: v for k, v in m.state_dict().items() if k.split(".")[0] in ("conv1", "bn1", "layer1", "fc")}
    half = {k: (v.half() if v.is_floating_point() else v) for k, v in keep.items()}
    torch.save(half, os.path.join(OUT, "resnet18_c2_fp16.pth"))
    m.load_state_dict({k: (half[k].float() if k in half and half[k].is_floating_point() else v) for k, v in m.state_dict().items()})
    m.eval()
    x = rnd(1, 3, 40, 52)
    with torch.no_grad():
        c2 = resnet_features(m, x)[0]
    save("resnet18_pth.safetensors", {"x": x, "c2": c2})


if __name__ == "__main__":
    torch.set_num_threads(2)
    fx_ops()
    fx_sampling()
    fx_roi()
    fx_losses()
    fx_resnet()
    fx_necks()
    fx_dcn()
    fx_resnet_pth()
