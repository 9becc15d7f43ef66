# BEVDet-R50 (LSS depth unprojection, 128x128 BEV of 0.8 m cells, CenterPoint head with six task
# groups), as the reference (shared/spec/families.md, "BEVDet"; where the spec is silent the
# public BEVDet implementation's bevdet-r50 config, docs/bevdet.md). Reported by the paper:
# NDS 0.350, mAP 0.283; + BEVCon 0.360 / 0.286 (the paper's 800x1300 input).
#
#   bevcon train --config configs/bevdet_r50.yaml --set data.dataroot=/data/nuscenes --set train.device=cuda:0
#
# Not run here (no nuScenes on this machine, and its full size needs a GPU: docs/bevdet.md gives
# the memory); it parses and validates, and its forward + backward run at test size in
# crates/bevcon-bevdet/tests/bevdet.rs.
model:
  family: bevdet
  bevdet:
    img_backbone:            # ResNet-50, C4 + C5 (1024 ch / stride 16, 2048 ch / stride 32), BN trainable
      depth: 50
      out_indices: [2, 3]
      frozen_stages: -1
      norm: {norm_eval: false, requires_grad: true}
      style: pytorch
    img_neck:                # CustomFPN: 1x1 laterals to 512, C5 nearest-upsampled onto C4, one 3x3 conv
      in_channels: [1024, 2048]
      out_channels: 512
      num_outs: 1
      start_level: 0
      out_ids: [0]           # 512 ch at stride 16: 16x44 per camera
    num_cams: 6
    input_hw: [256, 704]     # 1600x900 resized 0.44 (+U(-0.06, 0.11)), bottom crop 704x256
    grid:                    # BEVDet's grid_config
      x: [-51.2, 51.2, 0.8]
      y: [-51.2, 51.2, 0.8]
      z: [-5.0, 3.0, 8.0]
      depth: [1.0, 60.0, 1.0]   # 59 bins, 1..59 m
    img_view_transformer: {out_channels: 64, downsample: 16, frustum: linspace}
    num_adj: 0               # BEVDet (configs/bevdet4d_r50.yaml: 1)
    img_bev_encoder_backbone: {in_channels: 64, num_layers: [2, 2, 2], num_channels: [128, 256, 512], strides: [2, 2, 2], out_indices: [0, 1, 2]}
    img_bev_encoder_neck: {in_channels: 640, out_channels: 256, scale_factor: 4, input_feature_index: [0, 2], extra_upsample: 2}
    center_head:
      share_conv_channels: 64
      head_conv: 64
      num_convs: 2
      min_radius: 2
      min_overlap: 0.1
      hm_weight: 1.0
      bbox_weight: 0.25
      nms_kernel: 1          # no max-pool NMS (max_pool_nms False)
      task_groups: [[car], [truck, construction_vehicle], [bus, trailer], [barrier], [motorcycle, bicycle], [pedestrian, traffic_cone]]
      # label order: car, truck, bus, trailer, construction_vehicle, pedestrian, motorcycle, bicycle, traffic_cone, barrier
      circle_nms_radius: [0, 0, 0, 0, 0, 0, 0, 0, 0, 1.0]   # barrier: circle NMS of 1 m
      rotated_nms: {iou_threshold: 0.2, pre_max: 1000, post_max: 83, scale_per_class: [1.0, 0.7, 0.4, 0.55, 0.7, 4.5, 1.0, 1.0, 9.0, 1.1]}
    num_classes: 10
    code_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2]
    decode: {max_num: 500, score_threshold: 0.1, post_center_range: [-61.2, -61.2, -10.0, 61.2, 61.2, 10.0]}
    depth_supervision: {enabled: false, weight: 3.0}   # BEVDepth's lidar depth loss (not in the reference)
data:
  dataroot: data/nuscenes
  version: v1.0-trainval
  train_split: train
  val_split: val
  pad_divisor: 32            # 704x256 needs none
  pipeline:
    train: true
    image:                   # BEVDet's image augmentation
      final_size: [704, 256]
      resize_range: [-0.06, 0.11]
      resize_test: 0.0
      crop_y_range: [0.0, 0.0]
      flip_prob: 0.5
      rotate_deg: [-5.4, 5.4]
      photometric: {enabled: true}   # BEVCon's views (paper §IV-B: distortion); the BEVDet baseline has none
    bev: {enabled: true, rotate_deg: [-22.5, 22.5], scale: [0.95, 1.05], flip_x_prob: 0.5, flip_y_prob: 0.5, shared: true}   # BDA
  loader: {batch_size: 8, shuffle: true, seed: 0, threads: 8, prefetch: 4}
  test_batch_size: 1
train:
  epochs: 24
  optimizer:
    lr: 2.0e-4               # the reference's total batch is 64 (8 GPUs x 8)
    weight_decay: 0.01
    # one group: mmcv's AdamW without a paramwise_cfg (the same rate for the backbone, weight
    # decay on every parameter, norms and biases included)
    groups: {backbone_prefixes: [], backbone_lr_mult: 1.0, no_decay_patterns: []}
  schedule:
    policy: {type: step, epochs: [16, 22], gamma: 0.1}
    warmup: {iters: 500, ratio: 0.001}
  grad_clip: {max_norm: 5.0}
  checkpoint: {every_n_steps: 5000, keep_last: 3, at_end: true}
  validation: {every_n_steps: 0, every_epoch: true}
  final_eval: true
  device: cpu
  # The reference starts from an ImageNet ResNet-50 (torchvision names = bevcon-layers' names):
  # pretrained: [{path: weights/resnet50-0676ba61.pth, model_prefix: img_backbone., ignore: [fc.]}]
bevcon:
  enabled: true
  ins: {tau: 0.2}            # ResNet-50
  pers: {tau: 0.2}
eval:
  split: val
  config: detection_cvpr_2019
  plots: true
