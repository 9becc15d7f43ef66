# A BEVFormer small enough for the CLI's end-to-end tests on a 2-core machine (seconds per run):
# the tiny structure (R50 bottlenecks, C5 only, one FPN level, TSA -> LN -> SCA -> LN -> FFN ->
# LN encoder layers, DETR decoder) with every size cut, on a synthetic dataset of 2 scenes x 6
# samples at 128x64 that is synthesised on first use. BEVCon on. Not a training recipe.
model:
  family: bevformer
  bevformer:
    img_backbone:
      depth: 50
      base_channels: 8         # C5 = 256 channels
      out_indices: [3]
      frozen_stages: -1
      norm: {norm_eval: false, requires_grad: true}
      style: pytorch
    img_neck:
      in_channels: [256]
      out_channels: 32
      num_outs: 1
      start_level: 0
      add_extra_convs: on_output
      relu_before_extra_convs: true
    embed_dims: 32
    num_cams: 6
    bev_h: 8
    bev_w: 8
    pc_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
    queue_length: 1
    input_hw: [64, 128]
    encoder: {num_layers: 2, num_heads: 4, ffn_dims: 64, dropout: 0.0}
    decoder: {num_layers: 2, num_heads: 4, ffn_dims: 64, dropout: 0.0}
    num_query: 24
    decode: {max_num: 24}
data:
  dataroot: data/synth_e2e
  version: v1.0-synth
  train_split: synth_train
  val_split: synth_val
  pad_divisor: 32
  synth: {scenes: 2, samples_per_scene: 6, width: 128, height: 64, seed: 3, val_fraction: 0.5, jpeg_quality: 85}
  pipeline:
    image: {final_size: [128, 64]}
  loader: {batch_size: 1, shuffle: true, seed: 0, threads: 2, prefetch: 2}
  test_batch_size: 2
train:
  epochs: 5
  optimizer:
    lr: 1.0e-3
    weight_decay: 0.01
    groups:
      backbone_prefixes: [img_backbone.]
      backbone_lr_mult: 0.1
  schedule:
    policy: {type: cosine, min_lr_ratio: 1.0e-3}
    warmup: {iters: 5, ratio: 0.3333333333333333}
  grad_clip: {max_norm: 35.0}
  checkpoint: {every_n_steps: 10, keep_last: 2, at_end: true}
  validation: {every_n_steps: 15, every_epoch: false}
bevcon:
  enabled: true
  proj_dim: 16
  ins: {tau: 0.2}
  pers: {tau: 0.2}
eval:
  config: detection_cvpr_2019
  plots: false
