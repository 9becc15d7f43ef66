model:
  family: bevformer
  bevformer:
    img_backbone:
      depth: 50
      in_channels: 3
      base_channels: 8
      out_indices:
      - 3
      frozen_stages: -1
      norm:
        eps: 0.00001
        momentum: 0.1
        norm_eval: false
        requires_grad: true
      style: pytorch
      stage_with_dcn:
      - false
      - false
      - false
      - false
      deform_groups: 1
    img_neck:
      in_channels:
      - 256
      out_channels: 32
      num_outs: 1
      start_level: 0
      end_level: -1
      add_extra_convs: on_output
      relu_before_extra_convs: true
      out_ids: null
    embed_dims: 32
    num_cams: 6
    num_feature_levels: 4
    bev_h: 8
    bev_w: 8
    pc_range:
    - -51.2
    - -51.2
    - -5.0
    - 51.2
    - 51.2
    - 3.0
    num_points_in_pillar: 4
    queue_length: 1
    input_hw:
    - 64
    - 128
    encoder:
      num_layers: 2
      num_heads: 4
      tsa_points: 4
      sca_points: 8
      ffn_dims: 64
      dropout: 0.0
    decoder:
      num_layers: 2
      num_heads: 4
      num_points: 4
      ffn_dims: 64
      dropout: 0.0
    num_query: 24
    num_classes: 10
    loss:
      cls_weight: 2.0
      bbox_weight: 0.25
      focal_alpha: 0.25
      focal_gamma: 2.0
      code_weights:
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 1.0
      - 0.2
      - 0.2
      match_cls_weight: 2.0
      match_reg_weight: 0.25
    decode:
      max_num: 24
      post_center_range:
      - -61.2
      - -61.2
      - -10.0
      - 61.2
      - 61.2
      - 10.0
      score_threshold: null
    aux_heatmap:
      enabled: false
      weight: 1.0
      min_radius: 1
      min_overlap: 0.1
      propose: false
data:
  dataroot: /work/main/target/tmp/bevcon-cli-train-e2e-synth-2x6-128x64-seed3
  version: v1.0-synth
  train_split: synth_train
  val_split: synth_val
  pad_divisor: 32
  pipeline:
    train: true
    pair: false
    image:
      final_size:
      - 128
      - 64
      resize_range:
      - -0.06
      - 0.11
      resize_test: 0.0
      crop_y_range:
      - 0.0
      - 0.0
      flip_prob: 0.5
      rotate_deg:
      - -5.4
      - 5.4
      photometric:
        enabled: true
        prob: 0.5
        brightness_delta: 32.0
        contrast_range:
        - 0.5
        - 1.5
        saturation_range:
        - 0.5
        - 1.5
        hue_delta: 18.0
        channel_swap_prob: 0.5
    bev:
      enabled: true
      rotate_deg:
      - -22.5
      - 22.5
      scale:
      - 0.95
      - 1.05
      flip_x_prob: 0.5
      flip_y_prob: 0.5
      shared: true
    normalize:
      mean:
      - 123.675
      - 116.28
      - 103.53
      std:
      - 58.395
      - 57.12
      - 57.375
    boxes_2d:
      min_depth: 0.1
      min_area: 4.0
    gt:
      drop_empty: true
  loader:
    batch_size: 1
    shuffle: true
    drop_last: false
    seed: 0
    threads: 2
    prefetch: 2
  temporal_sampling: reference
  test_batch_size: 2
  synth:
    scenes: 3
    samples_per_scene: 6
    width: 128
    height: 64
    seed: 3
    val_fraction: 0.5
    jpeg_quality: 85
train:
  epochs: 5
  max_steps: 1
  log_every: 1
  optimizer:
    lr: 0.001
    beta1: 0.9
    beta2: 0.999
    eps: 1e-8
    weight_decay: 0.01
    groups:
      backbone_prefixes:
      - img_backbone.
      backbone_lr_mult: 0.1
      no_decay_patterns:
      - .bias
      - bn
      - norm
      - ln
      frozen_prefixes: []
      frozen_globs:
      - '*running_mean'
      - '*running_var'
      - '*num_batches_tracked'
  schedule:
    policy:
      type: cosine
      min_lr_ratio: 0.001
      by_epoch: false
    warmup:
      iters: 5
      ratio: 0.3333333333333333
  grad_clip:
    max_norm: 35.0
  checkpoint:
    every_n_steps: 10
    keep_last: 2
    at_end: true
  validation:
    every_n_steps: 15
    every_epoch: false
  final_eval: true
  seed: null
  device: cpu
  init_weights: null
  save_initial_weights: false
  pretrained: []
bevcon:
  enabled: true
  lambda_in: 1.0
  lambda_pers: 1.0
  ema_momentum: 0.999
  ema_train_mode: true
  proj_dim: 16
  ins:
    pool: roi_align
    roi_size: 2
    sampling_ratio: 2
    proj_hidden: null
    share_proj: true
    loss: paper
    negatives: frame
    tau: 0.2
    layer_weighting: paper
    epsilon: 0.5
    multi_layer: true
    target_grad: true
  pers:
    gamma: 0.6
    scale_aware: true
    levels: null
    roi_size: 2
    sampling_ratio: 2
    proj_hidden: null
    share_proj: false
    loss: paper
    negatives: frame
    tau: 0.2
eval:
  split: null
  config: detection_cvpr_2019
  plots: false
  temporal: video
