# BEVFormer-tiny (R50, 50x50 BEV, 3 encoder layers), as the reference
# (shared/spec/families.md, "BEVFormer"). Reported: NDS 0.354, mAP 0.252; + BEVCon 0.375 / 0.276.
#
# Only the `model:` section is written here. The `data:`, `train:` and `bevcon:` sections are
# added by the engine's config (another engineer's work). For them, the reference uses:
#   data:  1600x900 images scaled 0.5 to 800x450, padded (size divisor 32) to 800x480; GridMask,
#          photometric distortion; queue of 3 frames (2 random previous frames of the last 3).
#   train: AdamW lr 2e-4 (backbone lr x0.1), weight decay 0.01, grad clip 35 (L2), cosine with
#          500 linear warm-up iterations (ratio 1/3), min lr ratio 1e-3, 24 epochs,
#          batch 1 per GPU x 8 GPUs.
#   bevcon: tau 0.2 (ResNet-50).
model:
  family: bevformer
  bevformer:
    img_backbone:            # ResNet-50, only C5 (2048 ch, stride 32), stage 1 frozen, BN frozen
      depth: 50
      out_indices: [3]
      frozen_stages: 1
      norm: {norm_eval: true, requires_grad: false}
      style: pytorch
    img_neck:                # FPN 2048 -> 256, one level (feature 15x25 per camera)
      in_channels: [2048]
      out_channels: 256
      num_outs: 1
      start_level: 0
      add_extra_convs: on_output
      relu_before_extra_convs: true
    embed_dims: 256
    num_cams: 6
    num_feature_levels: 4    # rows of level_embeds (the reference allocates 4)
    bev_h: 50
    bev_w: 50
    pc_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]   # 2.048 m cells
    num_points_in_pillar: 4  # linspace(0.5, 7.5, 4) / 8 of the z range
    queue_length: 3          # 1 switches temporal training off
    input_hw: [480, 800]     # padded network input (height, width)
    encoder:
      num_layers: 3
      num_heads: 8
      tsa_points: 4
      sca_points: 8          # 2 offsets x 4 pillar heights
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
