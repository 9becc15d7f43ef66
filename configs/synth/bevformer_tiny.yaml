# BEVFormer-tiny + BEVCon on the synthetic nuScenes world, sized for a 2-core CPU machine:
# the main job of README.md.
#
#   bevcon train --config configs/synth/bevformer_tiny.yaml --out runs/synth_bevformer_tiny
#
# The dataset (10 scenes x 40 samples, 400x225; synth_train 320 samples / synth_val 80) is
# synthesised into data/synth on first use (~1.3 min). Schedule: 1 epoch of 320 steps (batch 1),
# measured at ~1.5 s per step on 2 quiet cores with BEVCon and the 3-frame queue (2.5 s under
# load): 10.6 min in all with the final evaluation on synth_val (docs/results.md, which also has
# the score: this schedule is too short to detect yet). Raise train.epochs for longer runs.
#
# Same structure as configs/bevformer_tiny.yaml (R50 bottlenecks, C5 only, one FPN level,
# 3 encoder layers TSA -> LN -> SCA -> LN -> FFN -> LN, 6 decoder layers, temporal queue);
# only sizes shrink. Every reduction is stated next to its key.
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
data:
  dataroot: data/synth
  version: v1.0-synth
  train_split: synth_train
  val_split: synth_val
  pad_divisor: 32            # mmdet3d PadMultiViewImage(size_divisor=32): 200x112 -> 224x128 = model.bevformer.input_hw
  synth: {scenes: 10, samples_per_scene: 40, width: 400, height: 225, seed: 0, val_fraction: 0.2, jpeg_quality: 90}
  pipeline:
    train: true
    # pair: set automatically from bevcon (two views when BEVCon is active)
    image:
      final_size: [200, 112] # 400x225 scaled 0.5 (as tiny scales 1600x900); padded to 224x128
      # BEVCon's pair needs independent image augmentation per view (paper §IV-B: random
      # resize, crop, flip, small rotation, photometric); BEVDet's ranges. The BEVFormer
      # reference alone uses no geometric image augmentation (resize_range [0, 0],
      # flip_prob 0, rotate_deg [0, 0] reproduce that).
      resize_range: [-0.06, 0.11]
      resize_test: 0.0
      crop_y_range: [0.0, 0.0]
      flip_prob: 0.5
      rotate_deg: [-5.4, 5.4]
      photometric: {enabled: true}
    bev: {enabled: true, rotate_deg: [-22.5, 22.5], scale: [0.95, 1.05], flip_x_prob: 0.5, flip_y_prob: 0.5, shared: true}
  loader: {batch_size: 1, shuffle: true, drop_last: false, seed: 0, threads: 2, prefetch: 2}
  temporal_sampling: reference   # BEVFormer's queue: 2 of the last 3 previous samples (queue_length 3)
  test_batch_size: 1
train:
  epochs: 1                  # REDUCTION: 24 epochs x 28k samples -> 1 epoch x 320 samples (time budget)
  max_steps: null
  log_every: 1
  optimizer:                 # AdamW 2e-4, weight decay 0.01 (reference)
    lr: 2.0e-4
    weight_decay: 0.01
    groups:
      backbone_prefixes: [img_backbone.]
      backbone_lr_mult: 1.0  # CHANGE (not a size): the reference's 0.1 protects ImageNet weights; this
                             #   backbone starts from scratch, so it learns at the full rate
      no_decay_patterns: [".bias", "bn", "norm", "ln"]   # no weight decay on norms and biases
  schedule:                  # cosine, min lr ratio 1e-3, linear warm-up (ratio 1/3)
    policy: {type: cosine, min_lr_ratio: 1.0e-3, by_epoch: false}
    warmup: {iters: 50, ratio: 0.3333333333333333}   # REDUCTION: 500 -> 50 iterations (320-step run)
  grad_clip: {max_norm: 35.0}
  checkpoint: {every_n_steps: 100, keep_last: 3, at_end: true}
  validation: {every_n_steps: 0, every_epoch: false}  # the final evaluation only; every_n_steps: 160 adds one
                             #   mid-run (predict synth_val, 80 samples, ~1.5 min on 2 cores)
  final_eval: true
  seed: 0
  device: cpu
bevcon:
  enabled: true
  lambda_in: 1.0
  lambda_pers: 1.0
  ema_momentum: 0.999
  ema_train_mode: true
  proj_dim: 128
  ins: {pool: roi_align, tau: 0.2, layer_weighting: paper, epsilon: 0.5, multi_layer: true}   # tau 0.2 for ResNet-50
  pers: {gamma: 0.6, scale_aware: true, tau: 0.2}
eval:
  split: synth_val
  config: detection_cvpr_2019
  plots: true
  temporal: video            # the reference's video test mode (prev_bev carried through the scene)
