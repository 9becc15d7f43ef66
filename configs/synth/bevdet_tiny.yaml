# BEVDet-R50 + BEVCon on the synthetic nuScenes world, sized for a 2-core CPU machine (the
# BEVDet counterpart of the main job, configs/synth/bevformer_tiny.yaml, on the same dataset):
#
#   bevcon train --config configs/synth/bevdet_tiny.yaml --out runs/synth_bevdet_tiny
#
# The dataset (80 scenes x 6 samples, 400x225; synth_train 64 scenes / 384 samples, synth_val
# 16 held-out scenes / 96 samples) is synthesised into data/synth80 on first use (~45 s), the
# main job's. BEVDet's structure (ResNet-50 C4 + C5, CustomFPN at stride 16, LSS with 59 depth
# bins and voxel pooling, CustomResNet [2, 2, 2] + FPN-LSS BEV encoder, CenterPoint head with
# six task groups, rotated scale-NMS) with sizes shrunk for the CPU; every reduction and change
# is stated next to its key. Time and score: docs/results.md. MEASURED (eighteenth session, this
# project's 2-core machine, quiet): 15.0 min for training and the synth_val evaluation without
# BEVCon (0.89 s per step), 18.1 min with it (1.06 s). At this budget the detector does not learn to detect
# held-out scenes (mAP 0.0003 without BEVCon over three seeds, the image-blind detector's 0.0041);
# the probes of configs/ablations/bevdet_learn.yaml and bevdet_features.yaml look for what makes
# it learn. Even with the lidar depth as its depth distribution (the diagnostic `depth_oracle`,
# sixteenth session) it scores mAP 0.0032: what stops it is not the depth alone. BEVCon is off by
# measurement (the bevcon block below says why).
model:
  family: bevdet
  bevdet:
    img_backbone:
      depth: 50
      base_channels: 16      # REDUCTION: ResNet-50 widths / 4 (C4 256 ch, C5 512 ch)
      out_indices: [2, 3]
      # CHANGE (not a size): trained from scratch on synthetic data (no ImageNet weights), as
      # the reference's (BN trainable, nothing frozen)
      frozen_stages: -1
      norm: {norm_eval: false, requires_grad: true}
      style: pytorch
    img_neck:
      in_channels: [256, 512]
      out_channels: 128      # REDUCTION: 512 -> 128
      num_outs: 1
      start_level: 0
      out_ids: [0]           # stride 16: 20x11 cells per camera
    num_cams: 6
    input_hw: [176, 320]     # REDUCTION: 400x225 resized 0.8 (+U(-0.06, 0.11)), bottom crop 320x176
                             #   (reference 1600x900 -> 704x256, 0.44)
    grid:
      x: [-51.2, 51.2, 1.6]  # REDUCTION: 64x64 cells of 1.6 m (reference 128x128 of 0.8 m) over the same range
      y: [-51.2, 51.2, 1.6]
      z: [-5.0, 3.0, 8.0]
      depth: [1.0, 60.0, 1.0]   # as the reference: 59 bins, 1..59 m
    img_view_transformer: {out_channels: 32, downsample: 16, frustum: linspace}   # REDUCTION: 64 -> 32 context channels
    num_adj: 0
    img_bev_encoder_backbone: {in_channels: 32, num_layers: [2, 2, 2], num_channels: [64, 128, 256], strides: [2, 2, 2], out_indices: [0, 1, 2]}   # REDUCTION: channels / 2
    img_bev_encoder_neck: {in_channels: 320, out_channels: 64, scale_factor: 4, input_feature_index: [0, 2], extra_upsample: 2}   # REDUCTION: 256 -> 64
    center_head:
      share_conv_channels: 32   # REDUCTION: 64 -> 32
      head_conv: 32             # REDUCTION: 64 -> 32 (6 groups x 6 branches on 64x64 cells)
      num_convs: 2
      min_radius: 1          # REDUCTION (follows the cell): 2 cells of 0.8 m = 1 cell of 1.6 m
      min_overlap: 0.1
      hm_weight: 1.0
      bbox_weight: 0.25
      nms_kernel: 1
      task_groups: [[car], [truck, construction_vehicle], [bus, trailer], [barrier], [motorcycle, bicycle], [pedestrian, traffic_cone]]
      circle_nms_radius: [0, 0, 0, 0, 0, 0, 0, 0, 0, 1.0]
      rotated_nms: {iou_threshold: 0.2, pre_max: 1000, post_max: 83, scale_per_class: [1.0, 0.7, 0.4, 0.55, 0.7, 4.5, 1.0, 1.0, 9.0, 1.1]}
    num_classes: 10
    code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2]
    decode: {max_num: 500, score_threshold: 0.1, post_center_range: [-61.2, -61.2, -10.0, 61.2, 61.2, 10.0]}
data:
  dataroot: data/synth80
  version: v1.0-synth
  train_split: synth_train
  val_split: synth_val
  pad_divisor: 16            # 320x176 is the network input (model.bevdet.input_hw)
  synth: {scenes: 80, samples_per_scene: 6, width: 400, height: 225, seed: 0, val_fraction: 0.2, jpeg_quality: 90}
  pipeline:
    train: true
    image:                   # BEVDet's image augmentation ranges
      final_size: [320, 176]
      resize_range: [-0.06, 0.11]
      resize_test: 0.0
      crop_y_range: [0.0, 0.0]
      flip_prob: 0.5
      rotate_deg: [-5.4, 5.4]
      photometric: {enabled: true}   # BEVCon's views (paper §IV-B); the BEVDet reference has none
    # CHANGE: BDA off (the reference's rotation +-22.5 deg, scale 0.95-1.05, flips): on the BEVFormer
    # main job's budget it cost two thirds of the held-out mAP (docs/results.md); `bev.enabled=true` restores it
    bev: {enabled: false, rotate_deg: [-22.5, 22.5], scale: [0.95, 1.05], flip_x_prob: 0.5, flip_y_prob: 0.5, shared: true}
  loader: {batch_size: 1, shuffle: true, drop_last: false, seed: 0, threads: 2, prefetch: 2}
  test_batch_size: 1
train:
  epochs: 5                  # REDUCTION: 24 epochs x 28k samples -> 5 epochs x 384 samples (the main job's)
  max_steps: null
  log_every: 1
  micro_batches: 2           # REDUCTION: batch 64 -> 2 (two micro-batches of 1 on two worker threads, the main job's)
  workers: 2
  optimizer:
    lr: 2.0e-3               # CHANGE: reference 2e-4 (batch 64, pretrained); from scratch at batch 2, the main job's rate
    weight_decay: 0.01
    groups:
      backbone_prefixes: [img_backbone.]
      backbone_lr_mult: 1.0
      no_decay_patterns: [".bias", "bn", "norm", "ln"]
  schedule:                  # CHANGE: cosine (the main job's) instead of steps at epochs 16 / 22 of 24
    policy: {type: cosine, min_lr_ratio: 1.0e-3, by_epoch: false}
    warmup: {iters: 100, ratio: 0.3333333333333333}   # REDUCTION: 500 -> 100 iterations
  grad_clip: {max_norm: 35.0}   # CHANGE: the main job's 35 (reference 5, at batch 64)
  checkpoint: {every_n_steps: 200, keep_last: 3, at_end: true}
  validation: {every_n_steps: 0, every_epoch: false}
  final_eval: true
  seed: 0
  device: cpu
bevcon:
  # OFF by measurement (issue 22's rule: the default follows the paired seeds; docs/results.md,
  # nineteenth session): over three paired seeds BEVCon left held-out mAP where it was (synth_val
  # +0.0001 [-0.0002, +0.0004], W2 +0.0001 [-0.0001, +0.0003]) and lowered NDS at every seed
  # (-0.0071 [-0.0149, +0.0007], W2 -0.0306 [-0.0488, -0.0125]: the matched boxes' size and
  # orientation errors), on a detector at the noise floor, at 1.20x the step time.
  # `--set bevcon.enabled=true` trains with the settings below (the paper's).
  enabled: false
  lambda_in: 1.0
  lambda_pers: 1.0
  ema_momentum: 0.99         # the main job's (a ~100-step time constant for a ~1k-step schedule)
  ema_train_mode: true
  proj_dim: 128
  ins: {pool: roi_align, tau: 0.2, layer_weighting: paper, epsilon: 0.5, multi_layer: true, target_grad: false}   # one layer: the LSS map
  pers: {gamma: 0.6, scale_aware: true, tau: 0.2}
eval:
  split: synth_val
  config: detection_cvpr_2019
  plots: true
