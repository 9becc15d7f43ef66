# BEVFormer-tiny on the synthetic nuScenes world, sized for a 2-core CPU machine: the main job of
# README.md (BEVCon off by measurement, see `bevcon:`; `--set bevcon.enabled=true` trains with it).
#
#   bevcon train --config configs/synth/bevformer_tiny.yaml --out runs/synth_bevformer_tiny
#
# The dataset (80 scenes x 6 samples, 400x225; synth_train 64 scenes / 384 samples, synth_val
# 16 held-out scenes / 96 samples) is synthesised into data/synth80 on first use (~45 s).
# Schedule: 5 epochs of 192 steps, each step two samples on two worker threads (data parallel,
# the mean gradient), measured at 1.385 s per step (median) on 2 quiet cores with BEVCon:
# 23.5 min in all with the final evaluation on synth_val, the dataset already synthesised (ninth session;
# docs/results.md, which also has the score).
#
# BEVFormer-tiny's view transform (learned 50x50 BEV queries over +-51.2 m, 3 encoder layers
# TSA -> LN -> SCA -> LN -> FFN -> LN, R50 bottleneck backbone + FPN) with sizes shrunk for the
# CPU, and CHANGES against the reference, each measured in docs/results.md (issue 8): a dense
# CenterPoint head instead of the DETR decoder, stride-4 (C2) image features, no temporal
# queue, pillar heights for the ego frame, a perspective head on the image features; and for
# BEVCon a stop-gradient on the EMA view's BEV features. Every reduction and change is stated next to its key.
model:
  family: bevformer
  bevformer:
    img_backbone:
      depth: 50
      base_channels: 16      # REDUCTION: ResNet-50 widths / 4
      out_indices: [0]       # CHANGE: C2 (stride 4, 64 ch; 80x48 per camera) instead of C5 (stride 32):
                             #   on 200x112 images C5 is 7x4 cells and every object beyond ~10 m falls in
                             #   the one or two rows at the horizon (C4 mAP 0.0004, C3 0.0016, C2 0.0028,
                             #   docs/results.md); stages 2-4 are then not built
      # CHANGE (not a size): trained from scratch on synthetic data (no ImageNet weights), so no
      # stage is frozen and BN is trainable (reference: frozen_stages 1, frozen BN).
      frozen_stages: -1
      norm: {norm_eval: false, requires_grad: true}
      style: pytorch
    img_neck:
      in_channels: [64]      # follows the backbone (C2 of the R50/4)
      out_channels: 64       # REDUCTION: 256 -> 64 channels everywhere (embed_dims)
      num_outs: 1
      start_level: 0
      add_extra_convs: on_output
      relu_before_extra_convs: true
    embed_dims: 64           # REDUCTION: 256 -> 64 (8 heads of 8 channels)
    num_cams: 6
    num_feature_levels: 4
    bev_h: 50                # as the reference: 50x50 BEV queries, 2.048 m cells (25x25 scored 5x lower)
    bev_w: 50
    pc_range: [-51.2, -51.2, -1.0, 51.2, 51.2, 3.0]   # CHANGE (z only): the pillar heights. The reference's
                             #   [-5, 3] is in the LiDAR frame (1.84 m above the ground); this BEV frame is the
                             #   ego frame (z = 0 on the road), where [-5, 3] put two of the four pillar points
                             #   2-4.5 m under the road. [-1, 3] puts them at -0.5, 0.5, 1.5, 2.5 m
    num_points_in_pillar: 4
    queue_length: 1          # CHANGE: no temporal queue (reference 3; the queue costs ~40 % step time)
    input_hw: [192, 320]     # REDUCTION: 400x225 images scaled 0.75 to 300x169, padded (divisor 32) to
                             #   320x192 (reference 800x480). CHANGE from 0.5 (as tiny scales 1600x900;
                             #   224x128): the BEV cell's sub-cell depth is what the detector did not
                             #   resolve; held-out mAP, mean of seeds 0 / 1 / 2, 0.0284 -> 0.0363 (synth_val),
                             #   0.0291 -> 0.0321 (W1) at 5 instead of 6 epochs (docs/results.md, ninth and
                             #   tenth sessions)
    encoder:
      num_layers: 3
      num_heads: 8
      tsa_points: 4
      sca_points: 8
      ffn_dims: 128          # REDUCTION: 512 -> 128 (2 x embed_dims, as the reference's ratio)
      dropout: 0.1
    # CHANGE: the dense CenterPoint head (BEVDet's) instead of the DETR decoder: every BEV cell
    # is supervised and nothing is matched; from scratch within this budget the DETR head did not
    # learn (best held-out mAP 0.0067 in 1920 steps, docs/results.md). The decoder keys are unused.
    head: center
    center_head:
      share_conv_channels: 64
      head_conv: 64
      num_convs: 2
      min_radius: 1          # 2.048 m cells (CenterPoint's 2 is for 0.8 m cells)
      min_overlap: 0.1
      hm_weight: 1.0
      bbox_weight: 0.25
      nms_kernel: 3
      # CHANGE (decoding only): no max-pool NMS for traffic cones and barriers (window 1; the others 3).
      #   A 3x3 window of 2 m cells suppressed the neighbours in a row of barriers (2-3 m apart):
      #   barrier AP 0.025 -> 0.130, cone 0.015 -> 0.020 on the shipped checkpoint; mAP higher with
      #   all three seeds on both held-out sets (docs/results.md, eighth session). Order: car, truck,
      #   bus, trailer, construction_vehicle, pedestrian, motorcycle, bicycle, traffic_cone, barrier
      nms_kernel_per_class: [3, 3, 3, 3, 3, 3, 3, 3, 1, 1]
    num_classes: 10
    # CHANGE: perspective supervision of the image features (not in the reference; BEVFormer v2's in CenterNet
    #   form): per camera, heatmaps of the boxes' projected centres and their log depth on the C2 features, from
    #   the rig; training only. Held-out mAP higher in all six seed x val-set pairs (synth_val, seeds 0 / 1 / 2:
    #   0.0121 -> 0.0159, 0.0077 -> 0.0115, 0.0110 -> 0.0153; docs/results.md); 5-14 % of the step
    aux_perspective: {enabled: true}
    loss:
      code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2]   # CenterPoint's
    decode:
      max_num: 500           # CHANGE: 300 -> 500 (the devkit's limit per sample), with at most 50 boxes of a
      max_per_class: 50      #   class, so that the many cone and barrier candidates do not take the rare
                             #   classes' slots (whose low-score boxes carry NDS's error terms)
      post_center_range: [-61.2, -61.2, -10.0, 61.2, 61.2, 10.0]
data:
  dataroot: data/synth80
  version: v1.0-synth
  train_split: synth_train
  val_split: synth_val
  pad_divisor: 32            # mmdet3d PadMultiViewImage(size_divisor=32): 300x169 -> 320x192 = model.bevformer.input_hw
  synth: {scenes: 80, samples_per_scene: 6, width: 400, height: 225, seed: 0, val_fraction: 0.2, jpeg_quality: 90}
  pipeline:
    train: true
    # pair: set automatically from bevcon (two views when BEVCon is active)
    image:
      final_size: [300, 169] # 400x225 scaled 0.75 (see model.bevformer.input_hw); padded to 320x192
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
    # BEV augmentation off, as the BEVFormer reference (BEVDet's BDA; the pair does not need it):
    # on this budget it cost two thirds of the held-out mAP (docs/results.md)
    bev: {enabled: false, rotate_deg: [-22.5, 22.5], scale: [0.95, 1.05], flip_x_prob: 0.5, flip_y_prob: 0.5, shared: true}
  loader: {batch_size: 1, shuffle: true, drop_last: false, seed: 0, threads: 2, prefetch: 2}
  temporal_sampling: reference   # BEVFormer's queue (unused with queue_length 1)
  test_batch_size: 1
train:
  epochs: 5                  # REDUCTION: 24 epochs x 28k samples -> 5 epochs x 384 samples (time budget: 6 at
                             #   the 0.75 image scale took 27.8 min)
  max_steps: null
  log_every: 1
  micro_batches: 2           # REDUCTION: batch 8 (8 GPUs x 1) -> 2 (two micro-batches of 1, mean gradient)
  workers: 2                 # CHANGE (not in the reference, a speed choice): the two micro-batches on two
                             #   threads, 1.5x the samples per second of one (1.26 s a step of 2 against
                             #   1.00 s a step of 1): 2304 samples in 24 min instead of 1536 in 26; held-out
                             #   mAP up with seeds 0 and 1 on both val sets (docs/results.md, seventh session)
  optimizer:                 # AdamW, weight decay 0.01 (reference)
    lr: 2.0e-3               # CHANGE: reference 2e-4 (batch 8, pretrained); from scratch at batch 1 with the dense
                             #   head 2e-3 beat 1e-3 (held-out mAP 0.0094 vs 0.0076, docs/results.md)
    weight_decay: 0.01
    groups:
      backbone_prefixes: [img_backbone.]
      backbone_lr_mult: 1.0  # CHANGE (not a size): the reference's 0.1 protects ImageNet weights; this
                             #   backbone starts from scratch, so it learns at the full rate
      no_decay_patterns: [".bias", "bn", "norm", "ln"]   # no weight decay on norms and biases
  schedule:                  # cosine, min lr ratio 1e-3, linear warm-up (ratio 1/3)
    policy: {type: cosine, min_lr_ratio: 1.0e-3, by_epoch: false}
    warmup: {iters: 100, ratio: 0.3333333333333333}   # REDUCTION: 500 -> 100 iterations
  grad_clip: {max_norm: 35.0}
  checkpoint: {every_n_steps: 200, keep_last: 3, at_end: true}
  validation: {every_n_steps: 0, every_epoch: false}  # the final evaluation only; every_epoch: true adds one
                             #   per epoch (predict synth_val, 96 samples, ~1 min on 2 cores)
  final_eval: true
  seed: 0
  device: cpu
bevcon:
  # OFF, by measurement (issue 22's rule: the default follows three paired seeds): with BEVCon
  # (`--set bevcon.enabled=true`, the settings below) held-out mAP is lower at every seed, BEVCon -
  # baseline over seeds 0 / 1 / 2 -0.018 [-0.028, -0.008] on synth_val and -0.023 [-0.036, -0.010]
  # on the fresh world W2 (95 % paired-t; NDS -0.011 / -0.015, intervals spanning 0), and a step
  # costs more (docs/results.md, twelfth session). The settings below are BEVCon's as measured.
  # MENDED FORM (fifteenth session, three paired seeds): InfoNCE for both contrasts and lambda_in 0.25
  # (`--set bevcon.ins.loss=infonce --set bevcon.pers.loss=infonce --set bevcon.lambda_in=0.25` with
  # enabled) no longer costs mAP: +0.0006 [-0.0076, +0.0088] synth_val, +0.0002 W2, +0.0011
  # [+0.0001, +0.0021] on the fresh W3, NDS unchanged; neutral, so the job stays off. The values
  # below stay those of the earlier paired runs (their run folders compare against this file).
  enabled: false
  lambda_in: 1.0
  lambda_pers: 1.0
  ema_momentum: 0.99         # CHANGE from bevcon's default 0.999 (not in the paper): a ~100-step time constant for
                             #   a ~1k-step schedule (0.999 keeps 0.999^1152 = 32 % of the random initial twin)
  ema_train_mode: true
  proj_dim: 128
  # CHANGE: target_grad false, the stop-gradient on the EMA view's BEV features B' (method.md lets the
  # instance contrast's gradient reach the shared view transform through both B and B'). Through B' it
  # braked detection (held-out mAP 0.0043 with, 0.0076 without, same seed; docs/results.md) and cost
  # 0.3 s a step (the second view transform's backward)
  ins: {pool: roi_align, tau: 0.2, layer_weighting: paper, epsilon: 0.5, multi_layer: true, target_grad: false}   # tau 0.2 for ResNet-50
  pers: {gamma: 0.6, scale_aware: true, tau: 0.2}
eval:
  split: synth_val
  config: detection_cvpr_2019
  plots: true
  temporal: video            # the reference's video test mode (prev_bev carried through the scene)
