"""Parity fixture for bevcon-bevformer: one BEVFormer encoder layer (TSA -> LN -> SCA -> LN ->
FFN -> LN, with point_sampling and a previous BEV) and one DETR decoder layer (torch
nn.MultiheadAttention -> LN -> CustomMSDeformableAttention -> LN -> FFN -> LN), transcribed from
the BEVFormer reference (projects/mmdet3d_plugin/bevformer/modules/*.py, mmcv 1.x
multi_scale_deformable_attn_pytorch), eval mode, batch 1, random weights.

    /work/venvs/torch/bin/python crates/bevcon-bevformer/scripts/reference_layers.py

writes crates/bevcon-bevformer/tests/fixtures/reference_layers.safetensors.
"""
import math
import os

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

torch.manual_seed(0)
C, NH, D = 32, 4, 4
H, W = 6, 7
NQ = H * W
N = 2
SHAPES = torch.tensor([[4, 6], [2, 3]])
NL = len(SHAPES)
P_TSA, P_SCA, P_DEC = 4, 8, 4
PC = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
IMG_H, IMG_W = 32, 48
Q = 10
P = {}


def param(name, *shape, scale=0.2, center=0.0):
    P[name] = (torch.randn(*shape) * scale + center).float()
    return P[name]


def lin_params(name, i, o):
    param(name + ".weight", o, i, scale=1.0 / math.sqrt(i))
    param(name + ".bias", o, scale=0.1)


def lin(name, x):
    return F.linear(x, P[name + ".weight"], P[name + ".bias"])


def ln(name, x):
    return F.layer_norm(x, (C,), P[name + ".weight"], P[name + ".bias"], 1e-5)


def msda(value, shapes, loc, aw):
    bs, _, nh, hd = value.shape
    _, nq, nh, nl, np_, _ = loc.shape
    value_list = value.split([int(h) * int(w) for h, w in shapes], dim=1)
    grids = 2 * loc - 1
    outs = []
    for l, (h, w) in enumerate(shapes):
        v = value_list[l].flatten(2).transpose(1, 2).reshape(bs * nh, hd, int(h), int(w))
        g = grids[:, :, :, l].transpose(1, 2).flatten(0, 1)
        outs.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
    aw = aw.transpose(1, 2).reshape(bs * nh, 1, nq, nl * np_)
    out = (torch.stack(outs, dim=-2).flatten(-2) * aw).sum(-1).view(bs, nh * hd, nq)
    return out.transpose(1, 2).contiguous()


def tsa(pfx, query, query_pos, value, ref, shapes):
    bs, nq, c = query.shape
    if value is None:
        value = torch.stack([query, query], 1).reshape(bs * 2, nq, c)
    identity = query
    query = query + query_pos
    query = torch.cat([value[:bs], query], -1)
    value = lin(pfx + "value_proj", value).reshape(bs * 2, nq, NH, -1)
    so = lin(pfx + "sampling_offsets", query).view(bs, nq, NH, 2, 1, P_TSA, 2)
    aw = lin(pfx + "attention_weights", query).view(bs, nq, NH, 2, P_TSA).softmax(-1).view(bs, nq, NH, 2, 1, P_TSA)
    aw = aw.permute(0, 3, 1, 2, 4, 5).reshape(bs * 2, nq, NH, 1, P_TSA)
    so = so.permute(0, 3, 1, 2, 4, 5, 6).reshape(bs * 2, nq, NH, 1, P_TSA, 2)
    norm = torch.stack([shapes[..., 1], shapes[..., 0]], -1).float()
    loc = ref[:, :, None, :, None, :] + so / norm[None, None, None, :, None, :]
    out = msda(value, shapes, loc, aw)
    out = out.permute(1, 2, 0).reshape(nq, c, bs, 2).mean(-1).permute(2, 0, 1)
    return lin(pfx + "output_proj", out) + identity


def msda3d(pfx, query, value, ref, shapes):
    bs, nq, c = query.shape
    nv = value.shape[1]
    value = lin(pfx + "value_proj", value).view(bs, nv, NH, -1)
    so = lin(pfx + "sampling_offsets", query).view(bs, nq, NH, NL, P_SCA, 2)
    aw = lin(pfx + "attention_weights", query).view(bs, nq, NH, NL * P_SCA).softmax(-1).view(bs, nq, NH, NL, P_SCA)
    norm = torch.stack([shapes[..., 1], shapes[..., 0]], -1).float()
    d = ref.shape[2]
    ref = ref[:, :, None, None, None, :, :]
    so = so / norm[None, None, None, :, None, :]
    b_, q_, nh_, nl_, nap, xy = so.shape
    so = so.view(b_, q_, nh_, nl_, nap // d, d, xy)
    loc = (ref + so).view(b_, q_, nh_, nl_, nap, xy)
    return msda(value, shapes, loc, aw)


def sca(pfx, query, value, refs_cam, bev_mask, shapes):
    # value (N, l, bs, C); refs_cam (N, bs, nq, D, 2); bev_mask (N, bs, nq, D)
    inp_res = query
    slots = torch.zeros_like(query)
    bs, nq, c = query.shape
    d = refs_cam.shape[3]
    indexes = [m[0].sum(-1).nonzero().squeeze(-1) for m in bev_mask]
    max_len = max(len(i) for i in indexes)
    q_re = query.new_zeros([bs, N, max_len, c])
    r_re = refs_cam.new_zeros([bs, N, max_len, d, 2])
    for j in range(bs):
        for i, rp in enumerate(refs_cam):
            idx = indexes[i]
            q_re[j, i, : len(idx)] = query[j, idx]
            r_re[j, i, : len(idx)] = rp[j, idx]
    l = value.shape[1]
    value = value.permute(2, 0, 1, 3).reshape(bs * N, l, c)
    out = msda3d(pfx + "deformable_attention.", q_re.view(bs * N, max_len, c), value, r_re.view(bs * N, max_len, d, 2), shapes).view(bs, N, max_len, c)
    for j in range(bs):
        for i, idx in enumerate(indexes):
            slots[j, idx] += out[j, i, : len(idx)]
    count = bev_mask.sum(-1) > 0
    count = count.permute(1, 2, 0).sum(-1).clamp(min=1.0)
    slots = slots / count[..., None]
    return lin(pfx + "output_proj", slots) + inp_res


def ref_3d():
    z = PC[5] - PC[2]
    zs = torch.linspace(0.5, z - 0.5, D).view(-1, 1, 1).expand(D, H, W) / z
    xs = torch.linspace(0.5, W - 0.5, W).view(1, 1, W).expand(D, H, W) / W
    ys = torch.linspace(0.5, H - 0.5, H).view(1, H, 1).expand(D, H, W) / H
    r = torch.stack((xs, ys, zs), -1).permute(0, 3, 1, 2).flatten(2).permute(0, 2, 1)
    return r[None]


def point_sampling(ref, lidar2img):
    rp = ref.clone()
    rp[..., 0:1] = rp[..., 0:1] * (PC[3] - PC[0]) + PC[0]
    rp[..., 1:2] = rp[..., 1:2] * (PC[4] - PC[1]) + PC[1]
    rp[..., 2:3] = rp[..., 2:3] * (PC[5] - PC[2]) + PC[2]
    rp = torch.cat((rp, torch.ones_like(rp[..., :1])), -1).permute(1, 0, 2, 3)
    d, b, nq = rp.shape[:3]
    n = lidar2img.size(1)
    rp = rp.view(d, b, 1, nq, 4).repeat(1, 1, n, 1, 1).unsqueeze(-1)
    l2i = lidar2img.view(1, b, n, 1, 4, 4).repeat(d, 1, 1, nq, 1, 1)
    cam = torch.matmul(l2i.float(), rp.float()).squeeze(-1)
    eps = 1e-5
    mask = cam[..., 2:3] > eps
    cam = cam[..., 0:2] / torch.maximum(cam[..., 2:3], torch.ones_like(cam[..., 2:3]) * eps)
    cam[..., 0] /= IMG_W
    cam[..., 1] /= IMG_H
    mask = mask & (cam[..., 1:2] > 0.0) & (cam[..., 1:2] < 1.0) & (cam[..., 0:1] < 1.0) & (cam[..., 0:1] > 0.0)
    return cam.permute(2, 1, 3, 0, 4), mask.permute(2, 1, 3, 0, 4).squeeze(-1)


def camera(yaw):
    f = IMG_W / 2 / math.tan(math.radians(35))
    fw = [math.cos(yaw), math.sin(yaw), 0.0]
    rt = [math.sin(yaw), -math.cos(yaw), 0.0]
    return [
        [f * rt[0] + IMG_W / 2 * fw[0], f * rt[1] + IMG_W / 2 * fw[1], 0.0, 0.0],
        [IMG_H / 2 * fw[0], IMG_H / 2 * fw[1], -f, 1.5 * f],
        [fw[0], fw[1], 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]


def ffn(pfx, x):
    h = F.relu(lin(pfx + "layers.0.0", x))
    return x + lin(pfx + "layers.1", h)


# ---- encoder layer ----
E = "enc."
for a, i in [("attentions.0.", 2 * C)]:
    lin_params(E + a + "sampling_offsets", i, 2 * NH * P_TSA * 2)
    lin_params(E + a + "attention_weights", i, 2 * NH * P_TSA)
    lin_params(E + a + "value_proj", C, C)
    lin_params(E + a + "output_proj", C, C)
a = E + "attentions.1.deformable_attention."
lin_params(a + "sampling_offsets", C, NH * NL * P_SCA * 2)
lin_params(a + "attention_weights", C, NH * NL * P_SCA)
lin_params(a + "value_proj", C, C)
lin_params(E + "attentions.1.output_proj", C, C)
for k in range(3):
    param(E + f"norms.{k}.weight", C, scale=0.1, center=1.0)
    param(E + f"norms.{k}.bias", C, scale=0.1)
lin_params(E + "ffns.0.layers.0.0", C, 64)
lin_params(E + "ffns.0.layers.1", 64, C)

query = torch.randn(1, NQ, C)
pos = torch.randn(1, NQ, C)
prev = torch.randn(1, NQ, C)
bev_query = torch.randn(1, NQ, C)
L = int(sum(h * w for h, w in SHAPES))
value = torch.randn(N, L, 1, C)
lidar2img = torch.tensor([[camera(0.0), camera(math.pi * 0.8)]], dtype=torch.float64)
ref_y, ref_x = torch.meshgrid(torch.linspace(0.5, H - 0.5, H), torch.linspace(0.5, W - 0.5, W), indexing="ij")
ref_2d = torch.stack((ref_x.reshape(-1) / W, ref_y.reshape(-1) / H), -1)[None, :, None]  # 1, nq, 1, 2
shift = torch.tensor([0.05, -0.03])
hybrid = torch.stack([ref_2d + shift, ref_2d], 1).reshape(2, NQ, 1, 2)
with torch.no_grad():
    refs_cam, bev_mask = point_sampling(ref_3d(), lidar2img)
    prev_val = torch.stack([prev, bev_query], 1).reshape(2, NQ, C)
    x = tsa(E + "attentions.0.", query, pos, prev_val, hybrid, SHAPES.new_tensor([[H, W]]))
    x = ln(E + "norms.0", x)
    x = sca(E + "attentions.1.", x, value, refs_cam, bev_mask, SHAPES)
    x = ln(E + "norms.1", x)
    x = ffn(E + "ffns.0.", x)
    enc_out = ln(E + "norms.2", x)
    # the same layer without history
    x = tsa(E + "attentions.0.", query, pos, None, torch.stack([ref_2d, ref_2d], 1).reshape(2, NQ, 1, 2), SHAPES.new_tensor([[H, W]]))
    x = ln(E + "norms.0", x)
    x = sca(E + "attentions.1.", x, value, refs_cam, bev_mask, SHAPES)
    x = ln(E + "norms.1", x)
    x = ffn(E + "ffns.0.", x)
    enc_out_nohist = ln(E + "norms.2", x)

# ---- decoder layer ----
Dp = "dec."
mha = torch.nn.MultiheadAttention(C, NH, dropout=0.0)
with torch.no_grad():
    mha.in_proj_weight.copy_(torch.randn(3 * C, C) / math.sqrt(C))
    mha.in_proj_bias.copy_(torch.randn(3 * C) * 0.1)
    mha.out_proj.weight.copy_(torch.randn(C, C) / math.sqrt(C))
    mha.out_proj.bias.copy_(torch.randn(C) * 0.1)
P[Dp + "attentions.0.attn.in_proj_weight"] = mha.in_proj_weight.detach().clone()
P[Dp + "attentions.0.attn.in_proj_bias"] = mha.in_proj_bias.detach().clone()
P[Dp + "attentions.0.attn.out_proj.weight"] = mha.out_proj.weight.detach().clone()
P[Dp + "attentions.0.attn.out_proj.bias"] = mha.out_proj.bias.detach().clone()
a = Dp + "attentions.1."
lin_params(a + "sampling_offsets", C, NH * P_DEC * 2)
lin_params(a + "attention_weights", C, NH * P_DEC)
lin_params(a + "value_proj", C, C)
lin_params(a + "output_proj", C, C)
for k in range(3):
    param(Dp + f"norms.{k}.weight", C, scale=0.1, center=1.0)
    param(Dp + f"norms.{k}.bias", C, scale=0.1)
lin_params(Dp + "ffns.0.layers.0.0", C, 64)
lin_params(Dp + "ffns.0.layers.1", 64, C)

dq = torch.randn(1, Q, C)
dpos = torch.randn(1, Q, C)
dref = torch.rand(1, Q, 2)
dbev = torch.randn(1, NQ, C)
with torch.no_grad():
    qp = (dq + dpos).transpose(0, 1)
    x = mha(qp, qp, dq.transpose(0, 1))[0].transpose(0, 1) + dq
    x = ln(Dp + "norms.0", x)
    identity = x
    q2 = x + dpos
    v = lin(a + "value_proj", dbev).view(1, NQ, NH, -1)
    so = lin(a + "sampling_offsets", q2).view(1, Q, NH, 1, P_DEC, 2)
    aw = lin(a + "attention_weights", q2).view(1, Q, NH, P_DEC).softmax(-1).view(1, Q, NH, 1, P_DEC)
    norm = torch.tensor([[W, H]]).float()
    loc = dref[:, :, None, None, None, :] + so / norm[None, None, None, :, None, :]
    o = msda(v, torch.tensor([[H, W]]), loc, aw)
    x = lin(a + "output_proj", o) + identity
    x = ln(Dp + "norms.1", x)
    x = ffn(Dp + "ffns.0.", x)
    dec_out = ln(Dp + "norms.2", x)


# ---- head: 2 decoder layers with iterative box refinement, cls / reg branches ----
HP = "pts_bbox_head."
NCLS = 10
param(HP + "query_embedding.weight", Q, 2 * C, scale=1.0)
lin_params(HP + "transformer.reference_points", C, 3)


def dec_layer_params(pfx):
    global P
    P[pfx + "attentions.0.attn.in_proj_weight"] = torch.randn(3 * C, C) / math.sqrt(C)
    P[pfx + "attentions.0.attn.in_proj_bias"] = torch.randn(3 * C) * 0.1
    lin_params(pfx + "attentions.0.attn.out_proj", C, C)
    a = pfx + "attentions.1."
    lin_params(a + "sampling_offsets", C, NH * P_DEC * 2)
    lin_params(a + "attention_weights", C, NH * P_DEC)
    lin_params(a + "value_proj", C, C)
    lin_params(a + "output_proj", C, C)
    for k in range(3):
        param(pfx + f"norms.{k}.weight", C, scale=0.1, center=1.0)
        param(pfx + f"norms.{k}.bias", C, scale=0.1)
    lin_params(pfx + "ffns.0.layers.0.0", C, 64)
    lin_params(pfx + "ffns.0.layers.1", 64, C)


def dec_layer(pfx, q, qpos, bev, ref_xy):
    m = torch.nn.MultiheadAttention(C, NH, dropout=0.0)
    with torch.no_grad():
        m.in_proj_weight.copy_(P[pfx + "attentions.0.attn.in_proj_weight"])
        m.in_proj_bias.copy_(P[pfx + "attentions.0.attn.in_proj_bias"])
        m.out_proj.weight.copy_(P[pfx + "attentions.0.attn.out_proj.weight"])
        m.out_proj.bias.copy_(P[pfx + "attentions.0.attn.out_proj.bias"])
    qp = (q + qpos).transpose(0, 1)
    x = m(qp, qp, q.transpose(0, 1))[0].transpose(0, 1) + q
    x = ln(pfx + "norms.0", x)
    a = pfx + "attentions.1."
    identity = x
    q2 = x + qpos
    bs, nq, _ = q2.shape
    v = lin(a + "value_proj", bev).view(bs, bev.shape[1], NH, -1)
    so = lin(a + "sampling_offsets", q2).view(bs, nq, NH, 1, P_DEC, 2)
    aw = lin(a + "attention_weights", q2).view(bs, nq, NH, P_DEC).softmax(-1).view(bs, nq, NH, 1, P_DEC)
    norm = torch.tensor([[W, H]]).float()
    loc = ref_xy[:, :, None, :, None, :] + so / norm[None, None, None, :, None, :]
    o = msda(v, torch.tensor([[H, W]]), loc, aw)
    x = lin(a + "output_proj", o) + identity
    x = ln(pfx + "norms.1", x)
    x = ffn(pfx + "ffns.0.", x)
    return ln(pfx + "norms.2", x)


def inverse_sigmoid(x, eps=1e-5):
    x = x.clamp(min=0, max=1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


for i in range(2):
    dec_layer_params(HP + f"transformer.decoder.layers.{i}.")
    for k in (0, 3):
        lin_params(HP + f"cls_branches.{i}.{k}", C, C)
    for k in (1, 4):
        param(HP + f"cls_branches.{i}.{k}.weight", C, scale=0.1, center=1.0)
        param(HP + f"cls_branches.{i}.{k}.bias", C, scale=0.1)
    lin_params(HP + f"cls_branches.{i}.6", C, NCLS)
    for k in (0, 2):
        lin_params(HP + f"reg_branches.{i}.{k}", C, C)
    lin_params(HP + f"reg_branches.{i}.4", C, 10)


def cls_branch(i, x):
    x = F.relu(F.layer_norm(lin(HP + f"cls_branches.{i}.0", x), (C,), P[HP + f"cls_branches.{i}.1.weight"], P[HP + f"cls_branches.{i}.1.bias"]))
    x = F.relu(F.layer_norm(lin(HP + f"cls_branches.{i}.3", x), (C,), P[HP + f"cls_branches.{i}.4.weight"], P[HP + f"cls_branches.{i}.4.bias"]))
    return lin(HP + f"cls_branches.{i}.6", x)


def reg_branch(i, x):
    x = F.relu(lin(HP + f"reg_branches.{i}.0", x))
    x = F.relu(lin(HP + f"reg_branches.{i}.2", x))
    return lin(HP + f"reg_branches.{i}.4", x)


hbev = torch.randn(1, NQ, C)
with torch.no_grad():
    # PerceptionTransformer.forward (decoder part)
    query_pos, query_h = torch.split(P[HP + "query_embedding.weight"], C, dim=1)
    query_pos = query_pos.unsqueeze(0)
    query_h = query_h.unsqueeze(0)
    reference_points = lin(HP + "transformer.reference_points", query_pos).sigmoid()
    init_reference = reference_points
    output = query_h
    inter_states, inter_refs = [], []
    for lid in range(2):
        output = dec_layer(HP + f"transformer.decoder.layers.{lid}.", output, query_pos, hbev, reference_points[..., :2].unsqueeze(2))
        tmp = reg_branch(lid, output)
        new_ref = torch.zeros_like(reference_points)
        new_ref[..., :2] = tmp[..., :2] + inverse_sigmoid(reference_points[..., :2])
        new_ref[..., 2:3] = tmp[..., 4:5] + inverse_sigmoid(reference_points[..., 2:3])
        reference_points = new_ref.sigmoid().detach()
        inter_states.append(output)
        inter_refs.append(reference_points)
    # BEVFormerHead.forward
    head_out = {}
    for lvl in range(2):
        reference = inverse_sigmoid(init_reference if lvl == 0 else inter_refs[lvl - 1])
        cls = cls_branch(lvl, inter_states[lvl])
        tmp = reg_branch(lvl, inter_states[lvl])
        tmp[..., 0:2] += reference[..., 0:2]
        tmp[..., 0:2] = tmp[..., 0:2].sigmoid()
        tmp[..., 4:5] += reference[..., 2:3]
        tmp[..., 4:5] = tmp[..., 4:5].sigmoid()
        tmp[..., 0:1] = tmp[..., 0:1] * (PC[3] - PC[0]) + PC[0]
        tmp[..., 1:2] = tmp[..., 1:2] * (PC[4] - PC[1]) + PC[1]
        tmp[..., 4:5] = tmp[..., 4:5] * (PC[5] - PC[2]) + PC[2]
        head_out[f"out.head_cls.{lvl}"] = cls
        head_out[f"out.head_box.{lvl}"] = tmp


# ---- losses of the two head layers against 3 boxes (HungarianAssigner3D + loss_single) ----
import itertools

gt = torch.tensor([
    [10.0, -5.0, -0.8, 1.9, 4.6, 1.6, 0.4, 2.0, -1.0],
    [-20.0, 14.0, 0.2, 0.7, 0.8, 1.8, -2.5, 0.0, 0.3],
    [3.0, 30.0, -1.2, 2.5, 9.0, 3.2, 1.2, -4.0, 0.5],
])
gt_labels = torch.tensor([0, 5, 1])
code_weights = torch.tensor([1.0] * 8 + [0.2, 0.2])


def normalize_bbox(b):
    return torch.cat([b[:, 0:1], b[:, 1:2], b[:, 3:4].log(), b[:, 4:5].log(), b[:, 2:3], b[:, 5:6].log(), b[:, 6:7].sin(), b[:, 6:7].cos(), b[:, 7:8], b[:, 8:9]], -1)


def focal_cost(cls_pred, labels, alpha=0.25, gamma=2.0, eps=1e-12):
    p = cls_pred.sigmoid()
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    return (pos[:, labels] - neg[:, labels]) * 2.0


def focal_loss(pred, target, alpha=0.25, gamma=2.0):
    ps = pred.sigmoid()
    pt = (1 - ps) * target + ps * (1 - target)
    fw = (alpha * target + (1 - alpha) * (1 - target)) * pt.pow(gamma)
    return F.binary_cross_entropy_with_logits(pred, target, reduction="none") * fw


ngt = normalize_bbox(gt)
losses = {}
with torch.no_grad():
    for lvl in range(2):
        cls = head_out[f"out.head_cls.{lvl}"][0].double()
        box = head_out[f"out.head_box.{lvl}"][0].double()
        cost = focal_cost(cls, gt_labels) + 0.25 * torch.cdist(box[:, :8], ngt[:, :8].double(), p=1)
        best, best_rows = None, None
        for rows in itertools.permutations(range(Q), len(gt)):
            c = sum(float(cost[r, j]) for j, r in enumerate(rows))
            if best is None or c < best:
                best, best_rows = c, rows
        labels = torch.full((Q,), 10, dtype=torch.long)
        tgt = torch.zeros(Q, 10, dtype=torch.float64)
        w = torch.zeros(Q, 10, dtype=torch.float64)
        for j, r in enumerate(best_rows):
            labels[r] = gt_labels[j]
            tgt[r] = ngt[j].double()
            w[r] = code_weights.double()
        onehot = F.one_hot(labels, 11)[:, :10].double()
        avg = max(len(gt), 1)
        losses[f"out.loss.d{lvl}.cls"] = (focal_loss(cls, onehot).sum() / avg * 2.0).reshape(1).float()
        losses[f"out.loss.d{lvl}.bbox"] = ((box - tgt).abs() * w).sum().div(avg).mul(0.25).reshape(1).float()
        losses[f"out.match.d{lvl}"] = torch.tensor(best_rows).float()

T = {k: v.contiguous() for k, v in P.items()}
T.update({
    "in.query": query, "in.pos": pos, "in.prev": prev, "in.bev_query": bev_query,
    "in.value": value[:, :, 0].contiguous(), "in.lidar2img": lidar2img.float(), "in.hybrid_ref": hybrid[:, :, 0].contiguous(),
    "in.bev_mask_any": (bev_mask.sum(-1) > 0).float().contiguous(),
    "out.enc": enc_out, "out.enc_nohist": enc_out_nohist,
    "in.dq": dq, "in.dpos": dpos, "in.dref": dref, "in.dbev": dbev, "out.dec": dec_out,
    "in.hbev": hbev.reshape(1, H, W, C).permute(0, 3, 1, 2).contiguous(),
})
T.update(head_out)
T.update(losses)
T.update({"in.gt_boxes": gt, "in.gt_labels": gt_labels.float()})
out = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "reference_layers.safetensors")
save_file({k: v.float().contiguous() for k, v in T.items()}, out)
print("wrote", out, "hits per camera", [int(m.sum()) for m in (bev_mask.sum(-1) > 0)])
