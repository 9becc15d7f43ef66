# A BEVDet small enough for the CLI's end-to-end tests on a 2-core machine (seconds per run): the
# r50 structure (R50 bottlenecks C4 + C5, CustomFPN, LSS with voxel pooling, CustomResNet +
# FPN-LSS, CenterPoint with six task groups and rotated NMS) with every size cut, on the
# synthetic dataset of the BEVFormer e2e config. BEVCon on. Not a training recipe.
model:
  family: bevdet
  bevdet:
    img_backbone:
      depth: 50
      base_channels: 8         # C4 128, C5 256 channels
      out_indices: [2, 3]
      frozen_stages: -1
      norm: {norm_eval: false, requires_grad: true}
      style: pytorch
    img_neck: {in_channels: [128, 256], out_channels: 32, num_outs: 1, start_level: 0, out_ids: [0]}
    num_cams: 6
    input_hw: [64, 128]
    grid: {x: [-51.2, 51.2, 6.4], y: [-51.2, 51.2, 6.4], z: [-5.0, 3.0, 8.0], depth: [1.0, 60.0, 4.0]}
    img_view_transformer: {out_channels: 8, downsample: 16}
    img_bev_encoder_backbone: {in_channels: 8, num_layers: [1, 1, 1], num_channels: [16, 16, 16]}
    img_bev_encoder_neck: {in_channels: 32, out_channels: 16}
    center_head:
      share_conv_channels: 8
      head_conv: 8
      min_radius: 1
      nms_kernel: 1
      task_groups: [[car], [truck, construction_vehicle], [bus, trailer], [barrier], [motorcycle, bicycle], [pedestrian, traffic_cone]]
      circle_nms_radius: [0, 0, 0, 0, 0, 0, 0, 0, 0, 1.0]
      rotated_nms: {iou_threshold: 0.2, pre_max: 100, post_max: 20, scale_per_class: [1.0, 0.7, 0.4, 0.55, 0.7, 4.5, 1.0, 1.0, 9.0, 1.1]}
    decode: {max_num: 50, score_threshold: 0.0}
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
