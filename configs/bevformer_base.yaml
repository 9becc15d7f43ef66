# BEVFormer-base (R101-DCN, 200x200 BEV, 6 encoder layers), as the reference
# (shared/spec/families.md, "BEVFormer"). Reported by the BEVCon paper: NDS 0.517, mAP 0.415;
# + BEVCon 0.528 / 0.424.
#
# Only the `model:` section is written here. The `data:`, `train:` and `bevcon:` sections are
# added by the engine's config (another engineer's work). For them, the reference uses:
#   data:  1600x900 images, no scaling, padded (size divisor 32) to 1600x928; GridMask,
#          photometric distortion; queue of 4 frames (3 random previous frames of the last 4).
#   train: as tiny: AdamW lr 2e-4 (backbone lr x0.1), weight decay 0.01, grad clip 35,
#          cosine with 500 warm-up iterations (ratio 1/3), min lr ratio 1e-3, 24 epochs,
#          batch 1 per GPU x 8 GPUs.
#   bevcon: tau 0.05 (ResNet-101).
# Levels: families.md says 3 FPN levels (C3-C5, strides 8/16/32); the public
# bevformer_base.py may use `num_outs: 4` (one extra stride-64 conv on the output) with
# `_num_levels_ = 4`: set img_neck.num_outs to 4 to get that, nothing else changes.
model:
  family: bevformer
  bevformer:
    img_backbone:            # ResNet-101, caffe style, DCNv2 in stages 3-4, stage 1 frozen, BN frozen
      depth: 101
      out_indices: [1, 2, 3]
      frozen_stages: 1
      norm: {norm_eval: true, requires_grad: false}
      style: caffe
      stage_with_dcn: [false, false, true, true]
      deform_groups: 1
    img_neck:                # FPN on C3-C5 -> 256, 3 levels
      in_channels: [512, 1024, 2048]
      out_channels: 256
      num_outs: 3
      start_level: 0
      add_extra_convs: on_output
      relu_before_extra_convs: true
    embed_dims: 256
    num_cams: 6
    num_feature_levels: 4
    bev_h: 200
    bev_w: 200
    pc_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]   # 0.512 m cells
    num_points_in_pillar: 4
    queue_length: 4
    input_hw: [928, 1600]
    encoder:
      num_layers: 6
      num_heads: 8
      tsa_points: 4
      sca_points: 8
      ffn_dims: 512
      dropout: 0.1
    decoder:
      num_layers: 6
      num_heads: 8
      num_points: 4
      ffn_dims: 512
      dropout: 0.1
    num_query: 900
    num_classes: 10
    loss:
      cls_weight: 2.0
      bbox_weight: 0.25
      focal_alpha: 0.25
      focal_gamma: 2.0
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2]
      match_cls_weight: 2.0
      match_reg_weight: 0.25
    decode:
      max_num: 300
      post_center_range: [-61.2, -61.2, -10.0, 61.2, 61.2, 10.0]
