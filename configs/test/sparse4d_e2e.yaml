# A Sparse4D small enough for the CLI's end-to-end tests on a 2-core machine (seconds per run):
# the r101 structure (ResNet bottlenecks, FPN of 4 levels from C3 with an extra level, anchors,
# anchor encoder, decoder of self-attention + deformable aggregation + FFN + refinement, depth
# re-weighting, Hungarian-matched focal + L1, top-k decoding) with every size cut, on the
# synthetic dataset of the other e2e configs. BEVCon on. Not a training recipe.
model:
  family: sparse4d
  sparse4d:
    img_backbone:
      depth: 50
      base_channels: 8
      out_indices: [0, 1, 2, 3]
      frozen_stages: -1
      norm: {norm_eval: false, requires_grad: true}
      style: pytorch
    img_neck: {in_channels: [32, 64, 128, 256], out_channels: 32, num_outs: 4, start_level: 1, add_extra_convs: on_output, relu_before_extra_convs: true}
    num_cams: 6
    input_hw: [64, 128]
    embed_dims: 32
    num_anchor: 60
    num_decoder: 2
    num_groups: 4
    ffn_channels: 64
    decode: {max_num: 50}
data:
  dataroot: data/synth_e2e
  version: v1.0-synth
  train_split: synth_train
  val_split: synth_val
  pad_divisor: 64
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
