# BEVFormer-tiny sized for a 2-core CPU machine and the synthetic dataset (400x225 images).
# Same structure as configs/bevformer_tiny.yaml (R50 bottlenecks, C5 only, one FPN level,
# 3 encoder layers TSA -> LN -> SCA -> LN -> FFN -> LN, 6 decoder layers, temporal queue);
# only sizes shrink. Every reduction is stated next to its key.
#
# Only the `model:` section is written here. The `data:`, `train:` and `bevcon:` sections are
# added by the engine's config (another engineer's work); the reference schedule is in
# configs/bevformer_tiny.yaml.
model:
  family: bevformer
  bevformer:
    img_backbone:
      depth: 50
      base_channels: 16      # REDUCTION: ResNet-50 widths / 4 (C5 512 ch instead of 2048)
      out_indices: [3]
      # CHANGE (not a size): trained from scratch on synthetic data (no ImageNet weights), so no
      # stage is frozen and BN is trainable (reference: frozen_stages 1, frozen BN).
      frozen_stages: -1
      norm: {norm_eval: false, requires_grad: true}
      style: pytorch
    img_neck:
      in_channels: [512]     # REDUCTION: follows the backbone (2048 -> 512)
      out_channels: 64       # REDUCTION: 256 -> 64 channels everywhere (embed_dims)
      num_outs: 1
      start_level: 0
      add_extra_convs: on_output
      relu_before_extra_convs: true
    embed_dims: 64           # REDUCTION: 256 -> 64 (8 heads of 8 channels)
    num_cams: 6
    num_feature_levels: 4
    bev_h: 25                # REDUCTION: 50x50 -> 25x25 BEV queries
    bev_w: 25                #   (same range, 4.096 m cells instead of 2.048 m)
    pc_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
    num_points_in_pillar: 4
    queue_length: 3          # as the reference; 1 switches the temporal queue off (about -40 % step time)
    input_hw: [128, 224]     # REDUCTION: 400x225 images scaled 0.5 (as tiny scales 1600x900) to 200x113,
                             #   padded (divisor 32) to 224x128 (reference 800x480); feature 4x7 per
                             #   camera. Unscaled 416x256 costs 2.8x the step time (10.9 s vs 3.9 s).
    encoder:
      num_layers: 3
      num_heads: 8
      tsa_points: 4
      sca_points: 8
      ffn_dims: 128          # REDUCTION: 512 -> 128 (2 x embed_dims, as the reference's ratio)
      dropout: 0.1
    decoder:
      num_layers: 6
      num_heads: 8
      num_points: 4
      ffn_dims: 128          # REDUCTION: 512 -> 128
      dropout: 0.1
    num_query: 300           # REDUCTION: 900 -> 300 object queries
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
