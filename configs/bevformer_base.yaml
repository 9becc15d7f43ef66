# BEVFormer-base (R101-DCN, 200x200 BEV, 6 encoder layers) + BEVCon on nuScenes, as the reference
# (shared/spec/families.md, "BEVFormer") and the paper's training. Reported by the BEVCon paper:
# NDS 0.517, mAP 0.415; + BEVCon 0.528 / 0.424. A complete run config:
#
#   bevcon train --config configs/bevformer_base.yaml --set data.dataroot=/data/nuscenes --set train.device=cuda:0
#
# (crates/bevcon-cli/tests/reference_configs.rs trains it one step on a nuScenes-format dataset.)
# The reference: 1600x900 images, no scaling, padded (size divisor 32) to 1600x928; a queue of 4
# frames; as tiny otherwise (AdamW 2e-4, backbone x0.1, cosine, 24 epochs, 8 GPUs x 1); BEVCon's
# tau 0.05 for ResNet-101.
# Levels: families.md says 3 FPN levels (C3-C5, strides 8/16/32); the public
# bevformer_base.py may use `num_outs: 4` (one extra stride-64 conv on the output) with
# `_num_levels_ = 4`: set img_neck.num_outs to 4 to get that, nothing else changes.
model:
  family: bevformer
  bevformer:
    img_backbone:            # ResNet-101, caffe style, DCNv2 in stages 3-4, stage 1 frozen, BN frozen
      depth: 101
      out_indices: [1, 2, 3]
      frozen_stages: 1
      norm: {norm_eval: true, requires_grad: false}
      style: caffe
      stage_with_dcn: [false, false, true, true]
      deform_groups: 1
    img_neck:                # FPN on C3-C5 -> 256, 3 levels
      in_channels: [512, 1024, 2048]
      out_channels: 256
      num_outs: 3
      start_level: 0
      add_extra_convs: on_output
      relu_before_extra_convs: true
    embed_dims: 256
    num_cams: 6
    num_feature_levels: 4
    bev_h: 200
    bev_w: 200
    pc_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]   # 0.512 m cells
    num_points_in_pillar: 4
    queue_length: 4
    use_can_bus: true        # the reference's can_bus_mlp on 18 ego-motion values (docs/bevformer.md)
    can_bus_norm: true
    input_hw: [928, 1600]
    encoder:
      num_layers: 6
      num_heads: 8
      tsa_points: 4
      sca_points: 8
      ffn_dims: 512
      dropout: 0.1
    decoder:
      num_layers: 6
      num_heads: 8
      num_points: 4
      ffn_dims: 512
      dropout: 0.1
    num_query: 900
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
  dataroot: data/nuscenes
  version: v1.0-trainval
  train_split: train
  val_split: val
  pad_divisor: 32            # 1600x900 -> 1600x928 = model.bevformer.input_hw
  pipeline:
    train: true
    image:
      final_size: [1600, 900] # no scaling
      # BEVCon's pair needs per-view image augmentation (paper §IV-B); BEVDet's ranges. The
      # BEVFormer baseline alone: resize_range [0, 0], flip_prob 0, rotate_deg [0, 0].
      resize_range: [-0.06, 0.11]
      flip_prob: 0.5
      rotate_deg: [-5.4, 5.4]
      photometric: {enabled: true}
    bev: {enabled: true, rotate_deg: [-22.5, 22.5], scale: [0.95, 1.05], flip_x_prob: 0.5, flip_y_prob: 0.5, shared: true}
  loader: {batch_size: 1, shuffle: true, seed: 0, threads: 8, prefetch: 4}
  temporal_sampling: reference
  test_batch_size: 1
train:
  epochs: 24
  optimizer:
    lr: 2.0e-4               # the reference's total batch is 8 (1 per GPU x 8); scale with the batch
    weight_decay: 0.01
    groups:                  # mmcv's paramwise_cfg: img_backbone lr x0.1; weight decay on every parameter
      backbone_prefixes: [img_backbone.]
      backbone_lr_mult: 0.1
      no_decay_patterns: []
  schedule:
    policy: {type: cosine, min_lr_ratio: 1.0e-3, by_epoch: false}
    warmup: {iters: 500, ratio: 0.3333333333333333}
  grad_clip: {max_norm: 35.0}
  checkpoint: {every_n_steps: 5000, keep_last: 3, at_end: true}
  validation: {every_n_steps: 0, every_epoch: true}
  final_eval: true
  device: cpu
  # The reference starts from FCOS3D's R101-DCN checkpoint (caffe style): pretrained:
  # [{path: weights/r101_dcn_fcos3d_pretrain.pth, model_prefix: img_backbone., ...}]
bevcon:
  enabled: true
  ins: {tau: 0.05}           # ResNet-101
  pers: {tau: 0.05}
eval:
  split: val
  config: detection_cvpr_2019
  plots: true
  temporal: video
