#!/usr/bin/env python3
"""Writes crates/bevcon-bevformer/tests/fixtures/bevformer_{tiny,base}_reference_keys.txt: the
state-dict keys and shapes of the public BEVFormer (fundamentalvision/BEVFormer, configs
bevformer_tiny.py / bevformer_base.py) with the model sections of configs/bevformer_tiny.yaml and
configs/bevformer_base.yaml, one `name dims` line each (dims comma-separated, `-` for a scalar).

Enumerated by rule (no torch needed) from the reference's module structure:
- img_backbone: mmdet ResNet (torchvision names; per Bottleneck conv1/bn1, conv2/bn2, conv3/bn3,
  downsample.0/.1; every BatchNorm with weight, bias, running_mean, running_var and the int64
  scalar num_batches_tracked); with DCN (base, stages 3-4) conv2 is mmcv's
  ModulatedDeformConv2dPack: conv2.weight (no bias) + conv2.conv_offset.{weight,bias} (27 out).
- img_neck: mmdet FPN, lateral_convs.{i}.conv / fpn_convs.{i}.conv (ConvModule, bias, no norm).
- pts_bbox_head (BEVFormerHead): bev_embedding (Embedding(H*W, C)), positional_encoding
  (LearnedPositionalEncoding: row_embed (H, C/2), col_embed (W, C/2)), query_embedding
  (Embedding(900, 2C)), code_weights (10, a buffer), cls_branches.{l}.{0,1,3,4,6} (Linear, LN,
  ReLU, Linear, LN, ReLU, Linear(C, 10)), reg_branches.{l}.{0,2,4} (Linear, ReLU, Linear, ReLU,
  Linear(C, 10)).
- pts_bbox_head.transformer (PerceptionTransformer, modules/transformer.py): level_embeds (4, C),
  cams_embeds (6, C), reference_points Linear(C, 3), can_bus_mlp = Sequential(Linear(18, C/2),
  ReLU, Linear(C/2, C), ReLU) + `norm` LayerNorm(C) (can_bus_norm) -> can_bus_mlp.{0,2,norm}.
- encoder.layers.{i} (BEVFormerLayer): attentions.0 = TemporalSelfAttention (num_bev_queue 2,
  1 level, 4 points: sampling_offsets Linear(2C, 2*8*1*4*2), attention_weights Linear(2C,
  2*8*1*4), value_proj, output_proj), attentions.1 = SpatialCrossAttention (deformable_attention
  = MSDeformableAttention3D with 8 points over the neck's levels: sampling_offsets,
  attention_weights, value_proj; output_proj), norms.{0,1,2}, ffns.0.layers.{0.0,1}.
- decoder.layers.{i} (DetrTransformerDecoderLayer): attentions.0.attn (nn.MultiheadAttention:
  in_proj_weight, in_proj_bias, out_proj), attentions.1 = CustomMSDeformableAttention (1 level, 4
  points), norms.{0,1,2}, ffns.0.layers.{0.0,1}.

BEVFormer-tiny gives 643 keys, the count of the official bevformer_tiny_epoch_24.pth state dict.
Run: python3 scripts/bevformer_reference_keys.py
"""
import os

OUT = os.path.join(os.path.dirname(__file__), "..", "crates", "bevcon-bevformer", "tests", "fixtures")


def build(depth, caffe_dcn, in_channels, num_outs, bev, enc_layers, levels, base=64, c=256, cams=6, heads=8, ffn=512, queries=900, dec_layers=6):
    keys = []

    def add(name, *dims):
        keys.append((name, dims))

    def bn(p, c):
        for n in ("weight", "bias", "running_mean", "running_var"):
            add(f"{p}.{n}", c)
        add(f"{p}.num_batches_tracked")

    b = "img_backbone"
    add(f"{b}.conv1.weight", base, 3, 7, 7)
    bn(f"{b}.bn1", base)
    blocks = {50: [3, 4, 6, 3], 101: [3, 4, 23, 3]}[depth]
    inplanes = base
    for s, n in enumerate(blocks):
        planes = base * 2**s
        dcn = caffe_dcn and s >= 2
        for i in range(n):
            p = f"{b}.layer{s + 1}.{i}"
            add(f"{p}.conv1.weight", planes, inplanes, 1, 1)
            bn(f"{p}.bn1", planes)
            add(f"{p}.conv2.weight", planes, planes, 3, 3)
            if dcn:
                add(f"{p}.conv2.conv_offset.weight", 27, planes, 3, 3)
                add(f"{p}.conv2.conv_offset.bias", 27)
            bn(f"{p}.bn2", planes)
            add(f"{p}.conv3.weight", planes * 4, planes, 1, 1)
            bn(f"{p}.bn3", planes * 4)
            if i == 0:
                add(f"{p}.downsample.0.weight", planes * 4, inplanes, 1, 1)
                bn(f"{p}.downsample.1", planes * 4)
            inplanes = planes * 4
    for i, ci in enumerate(in_channels):
        add(f"img_neck.lateral_convs.{i}.conv.weight", c, ci, 1, 1)
        add(f"img_neck.lateral_convs.{i}.conv.bias", c)
    for i in range(num_outs):
        add(f"img_neck.fpn_convs.{i}.conv.weight", c, c, 3, 3)
        add(f"img_neck.fpn_convs.{i}.conv.bias", c)

    def lin(p, o, i):
        add(f"{p}.weight", o, i)
        add(f"{p}.bias", o)

    def ln(p, d):
        add(f"{p}.weight", d)
        add(f"{p}.bias", d)

    h = "pts_bbox_head"
    add(f"{h}.code_weights", 10)
    add(f"{h}.bev_embedding.weight", bev * bev, c)
    add(f"{h}.query_embedding.weight", queries, 2 * c)
    add(f"{h}.positional_encoding.row_embed.weight", bev, c // 2)
    add(f"{h}.positional_encoding.col_embed.weight", bev, c // 2)
    t = f"{h}.transformer"
    add(f"{t}.level_embeds", 4, c)
    add(f"{t}.cams_embeds", cams, c)
    lin(f"{t}.reference_points", 3, c)
    lin(f"{t}.can_bus_mlp.0", c // 2, 18)
    lin(f"{t}.can_bus_mlp.2", c, c // 2)
    ln(f"{t}.can_bus_mlp.norm", c)
    for l in range(enc_layers):
        p = f"{t}.encoder.layers.{l}"
        lin(f"{p}.attentions.0.sampling_offsets", 2 * heads * 1 * 4 * 2, 2 * c)
        lin(f"{p}.attentions.0.attention_weights", 2 * heads * 1 * 4, 2 * c)
        lin(f"{p}.attentions.0.value_proj", c, c)
        lin(f"{p}.attentions.0.output_proj", c, c)
        d = f"{p}.attentions.1.deformable_attention"
        lin(f"{d}.sampling_offsets", heads * levels * 8 * 2, c)
        lin(f"{d}.attention_weights", heads * levels * 8, c)
        lin(f"{d}.value_proj", c, c)
        lin(f"{p}.attentions.1.output_proj", c, c)
        for k in range(3):
            ln(f"{p}.norms.{k}", c)
        lin(f"{p}.ffns.0.layers.0.0", ffn, c)
        lin(f"{p}.ffns.0.layers.1", c, ffn)
    for l in range(dec_layers):
        p = f"{t}.decoder.layers.{l}"
        add(f"{p}.attentions.0.attn.in_proj_weight", 3 * c, c)
        add(f"{p}.attentions.0.attn.in_proj_bias", 3 * c)
        lin(f"{p}.attentions.0.attn.out_proj", c, c)
        lin(f"{p}.attentions.1.sampling_offsets", heads * 1 * 4 * 2, c)
        lin(f"{p}.attentions.1.attention_weights", heads * 1 * 4, c)
        lin(f"{p}.attentions.1.value_proj", c, c)
        lin(f"{p}.attentions.1.output_proj", c, c)
        for k in range(3):
            ln(f"{p}.norms.{k}", c)
        lin(f"{p}.ffns.0.layers.0.0", ffn, c)
        lin(f"{p}.ffns.0.layers.1", c, ffn)
    for l in range(dec_layers):
        p = f"{h}.cls_branches.{l}"
        lin(f"{p}.0", c, c)
        ln(f"{p}.1", c)
        lin(f"{p}.3", c, c)
        ln(f"{p}.4", c)
        lin(f"{p}.6", 10, c)
    for l in range(dec_layers):
        p = f"{h}.reg_branches.{l}"
        lin(f"{p}.0", c, c)
        lin(f"{p}.2", c, c)
        lin(f"{p}.4", 10, c)
    return keys


def write(name, keys):
    path = os.path.join(OUT, name)
    with open(path, "w") as f:
        f.write(f"# written by scripts/bevformer_reference_keys.py: {len(keys)} keys of the reference state dict (name dims)\n")
        for k, d in sorted(keys):
            f.write(f"{k} {','.join(map(str, d)) if d else '-'}\n")
    print(path, len(keys))


def main():
    tiny = build(50, False, [2048], 1, 50, 3, 1)
    assert len(tiny) == 643, len(tiny)
    write("bevformer_tiny_reference_keys.txt", tiny)
    # configs/bevformer_base.yaml: R101-DCN caffe, FPN on C3-C5 with 3 outputs (families.md; the public
    # bevformer_base.py's num_outs 4 adds img_neck.fpn_convs.3), 200x200 BEV, 6 encoder layers, SCA
    # over 3 levels.
    write("bevformer_base_reference_keys.txt", build(101, True, [512, 1024, 2048], 3, 200, 6, 3))


if __name__ == "__main__":
    main()
