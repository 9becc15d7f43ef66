# Sparse4D v1 R101-DCN, single frame (T = 1), with BEVCon: the reference config
# (`sparse4d_r101_H1` of the public Sparse4D v1 implementation; shared/spec/families.md,
# "Sparse4D v1"), a complete run config for real nuScenes:
#
#   bevcon data anchors --dataroot /data/nuscenes --version v1.0-trainval --split train \
#       --num 900 --out /data/nuscenes/kmeans900.npy
#   bevcon train --config configs/sparse4d_r101.yaml --set data.dataroot=/data/nuscenes \
#       --set model.sparse4d.anchors=/data/nuscenes/kmeans900.npy
#
# The reference initialises the anchors from a k-means of the training split's boxes (its
# `nuscenes_kmeans900.npy`); `bevcon data anchors` writes that file (bevcon's column order:
# log w before log l). It starts from an FCOS3D checkpoint (`load_from='fcos3d.pth'`): give it as
# `train.pretrained` with its mmdet layout. What bevcon does not do as the reference: GridMask on
# the images (not built), fp16 training (f32 here). Memory at full size: docs/sparse4d.md.
model:
  family: sparse4d
  sparse4d:
    img_backbone:
      depth: 101
      out_indices: [0, 1, 2, 3]
      frozen_stages: 1
      norm: {norm_eval: true, requires_grad: false}
      style: caffe
      stage_with_dcn: [false, false, true, true]
      deform_groups: 1
    img_neck:
      in_channels: [256, 512, 1024, 2048]
      out_channels: 256
      num_outs: 4
      start_level: 1
      add_extra_convs: on_output
      relu_before_extra_convs: true
    num_cams: 6
    input_hw: [640, 1600]    # rows 260..900 of the 1600x900 images (CustomCropMultiViewImage)
    embed_dims: 256
    num_anchor: 900
    anchors: null            # set to the file `bevcon data anchors` wrote (see above)
    num_decoder: 6
    num_groups: 8
    attn_dropout: 0.1
    ffn_channels: 512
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
  dataroot: data/nuscenes
  version: v1.0-trainval
  train_split: train
  val_split: val
  pad_divisor: 32
  pipeline:
    train: true
    image:
      final_size: [1600, 640]   # no resize, the bottom 640 rows (the reference's crop)
      resize_range: [0.0, 0.0]
      resize_test: 0.0
      crop_y_range: [0.0, 0.0]
      # BEVCon's pair needs per-view image augmentation (paper §IV-B): flips and small
      # rotations; the Sparse4D baseline alone has none (flip_prob 0, rotate_deg [0, 0]).
      flip_prob: 0.5
      rotate_deg: [-5.4, 5.4]
      photometric: {enabled: true}   # PhotoMetricDistortionMultiViewImage
    bev: {enabled: false, rotate_deg: [-22.5, 22.5], scale: [0.95, 1.05], flip_x_prob: 0.5, flip_y_prob: 0.5, shared: true}
  loader: {batch_size: 1, shuffle: true, seed: 0, threads: 8, prefetch: 4}
  test_batch_size: 1
train:
  epochs: 24
  optimizer:
    lr: 2.0e-4               # the reference's total batch is 8 (1 per GPU x 8); scale with the batch
    weight_decay: 0.01
    groups:                  # paramwise_cfg: img_backbone lr x0.1
      backbone_prefixes: [img_backbone.]
      backbone_lr_mult: 0.1
      no_decay_patterns: []
  schedule:
    policy: {type: cosine, min_lr_ratio: 1.0e-3, by_epoch: false}
    warmup: {iters: 500, ratio: 0.3333333333333333}
  grad_clip: {max_norm: 35.0}
  checkpoint: {every_n_steps: 5000, keep_last: 3, at_end: true}
  validation: {every_n_steps: 0, every_epoch: false}
  final_eval: true
  device: cpu
bevcon:
  enabled: true
  ins: {tau: 0.05}           # ResNet-101 (method.md)
  pers: {tau: 0.05}
eval:
  split: val
  config: detection_cvpr_2019
  plots: true
