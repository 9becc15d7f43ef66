# Sparse4D v1 (R101-DCN structure, single frame) on the synthetic nuScenes world, sized for a
# 2-core CPU machine (the Sparse4D counterpart of the main job, configs/synth/bevformer_tiny.yaml,
# on the same dataset):
#
#   bevcon data synth --config configs/synth/sparse4d_tiny.yaml          # once (or any synth80 job)
#   bevcon data anchors --dataroot data/synth80 --version v1.0-synth --split synth_train \
#       --num 300 --out data/synth80/kmeans300.npy
#   bevcon train --config configs/synth/sparse4d_tiny.yaml --out runs/synth_sparse4d_tiny
#
# The anchors are the k-means of synth_train's boxes (the reference's way, `bevcon data
# anchors`). Sparse4D's structure (ResNet bottleneck backbone with DCNv2 in stages 3-4, FPN on
# C3-C5 plus an extra level: 4 levels; anchors + anchor encoder; 6 decoder layers of self-
# attention -> LN -> deformable aggregation over 13 keypoints x 6 cameras x 4 levels with depth
# re-weighting -> LN -> FFN -> LN -> refinement; Hungarian-matched focal + L1 per layer; top-300
# decoding) with sizes shrunk for the CPU; every reduction and change is stated next to its key.
# Time and score: docs/results.md. MEASURED (eighteenth session, this project's 2-core machine):
# 1.36 s per step, 23.4 min for training and the synth_val evaluation (29.8 min with BEVCon,
# 1.84 s per step). At this budget the detector does not learn to detect held-out scenes (mAP
# 0.0007 without BEVCon over three seeds; it fits one scene: mAP 0.20 trained and scored on it).
# BEVCon is off by measurement (the bevcon block below says why).
model:
  family: sparse4d
  sparse4d:
    img_backbone:
      depth: 50              # REDUCTION: ResNet-101 -> ResNet-50 (23 -> 6 blocks in stage 3)
      base_channels: 16      # REDUCTION: widths / 4 (C3 128, C4 256, C5 512 channels)
      out_indices: [0, 1, 2, 3]
      # CHANGE (not a size): trained from scratch on synthetic data (no FCOS3D / ImageNet weights),
      # so nothing is frozen and BN is trainable (reference: stage 1 frozen, frozen BN)
      frozen_stages: -1
      norm: {norm_eval: false, requires_grad: true}
      style: caffe
      stage_with_dcn: [false, false, true, true]
      deform_groups: 1
    img_neck:
      in_channels: [64, 128, 256, 512]
      out_channels: 64       # REDUCTION: 256 -> 64 channels everywhere (embed_dims)
      num_outs: 4            # strides 8 / 16 / 32 / 64: 40x24, 20x12, 10x6, 5x3 per camera
      start_level: 1
      add_extra_convs: on_output
      relu_before_extra_convs: true
    num_cams: 6
    input_hw: [192, 320]     # REDUCTION: 400x225 images scaled 0.75 and padded to 320x192 (the main
                             #   job's input; reference 1600x640 crops)
    embed_dims: 64           # REDUCTION: 256 -> 64 (8 groups / heads of 8 channels)
    num_anchor: 300          # REDUCTION: 900 -> 300 anchors (~38 boxes per sample in synth_train)
    anchors: data/synth80/kmeans300.npy
    num_decoder: 6
    num_groups: 8
    attn_dropout: 0.1
    ffn_channels: 128        # REDUCTION: 512 -> 128 (2 x embed_dims, the reference's ratio)
    ffn_dropout: 0.1
    proj_drop: 0.1
    num_learnable_pts: 6
    depth_module: {enabled: true, min_depth: 1.0, max_depth: 56.0, interval: 5.0, ffn_layers: 2, loss_weight: 1.0}
    time_interval: 0.5
    target_range: 55.0       # CircleObjectRangeFilter: targets within 55 m
    num_classes: 10
    loss: {cls_weight: 2.0, reg_weight: 0.25, focal_alpha: 0.25, focal_gamma: 2.0, cls_threshold_to_reg: 0.05}
    decode: {max_num: 300}
data:
  dataroot: data/synth80
  version: v1.0-synth
  train_split: synth_train
  val_split: synth_val
  pad_divisor: 32
  synth: {scenes: 80, samples_per_scene: 6, width: 400, height: 225, seed: 0, val_fraction: 0.2, jpeg_quality: 90}
  pipeline:
    train: true
    image:
      final_size: [300, 169] # 400x225 scaled 0.75 (see model.sparse4d.input_hw); padded to 320x192
      # BEVCon's pair needs per-view image augmentation (paper §IV-B); the main job's ranges. The
      # Sparse4D reference alone has none but photometric distortion.
      resize_range: [-0.06, 0.11]
      resize_test: 0.0
      crop_y_range: [0.0, 0.0]
      flip_prob: 0.5
      rotate_deg: [-5.4, 5.4]
      photometric: {enabled: true}
    bev: {enabled: false, rotate_deg: [-22.5, 22.5], scale: [0.95, 1.05], flip_x_prob: 0.5, flip_y_prob: 0.5, shared: true}
  loader: {batch_size: 1, shuffle: true, drop_last: false, seed: 0, threads: 2, prefetch: 2}
  test_batch_size: 1
train:
  epochs: 5                  # REDUCTION: 24 epochs x 28k samples -> 5 epochs x 384 samples (the main job's)
  max_steps: null
  log_every: 1
  micro_batches: 2           # REDUCTION: batch 8 -> 2 (two micro-batches of 1 on two worker threads, the main job's)
  workers: 2
  optimizer:
    lr: 2.0e-3               # CHANGE: reference 2e-4 (batch 8, pretrained); from scratch at batch 2, the main job's rate
    weight_decay: 0.01
    groups:
      backbone_prefixes: [img_backbone.]
      backbone_lr_mult: 1.0  # CHANGE: the reference's 0.1 protects pretrained weights; this backbone starts from scratch
      no_decay_patterns: [".bias", "bn", "norm", "ln"]
  schedule:
    policy: {type: cosine, min_lr_ratio: 1.0e-3, by_epoch: false}
    warmup: {iters: 100, ratio: 0.3333333333333333}   # REDUCTION: 500 -> 100 iterations
  grad_clip: {max_norm: 35.0}
  checkpoint: {every_n_steps: 200, keep_last: 3, at_end: true}
  validation: {every_n_steps: 0, every_epoch: false}
  final_eval: true
  seed: 0
  device: cpu
bevcon:
  # OFF by measurement (issue 22's rule: the default follows the paired seeds; docs/results.md,
  # eighteenth session): over three paired seeds BEVCon left held-out mAP where it was (synth_val
  # -0.0001 [-0.0019, +0.0016], W2 -0.0001 [-0.0012, +0.0009]) and lowered NDS at every seed
  # (-0.0099 [-0.0129, -0.0069], -0.0132 [-0.0170, -0.0093]), on a detector at the noise floor,
  # at 1.35x the step time. `--set bevcon.enabled=true` trains with the settings below (the
  # paper's: six probe layers weighted 32 down to 1).
  enabled: false
  lambda_in: 1.0
  lambda_pers: 1.0
  ema_momentum: 0.99         # the main job's
  ema_train_mode: true
  proj_dim: 128
  ins: {tau: 0.2, layer_weighting: paper, epsilon: 0.5, multi_layer: true, target_grad: false}   # the six decoder layers' probe features
  pers: {gamma: 0.6, scale_aware: true, tau: 0.2}
eval:
  split: synth_val
  config: detection_cvpr_2019
  plots: true
