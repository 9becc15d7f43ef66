# BEVFormer-tiny (R50, 50x50 BEV, 3 encoder layers) + BEVCon on nuScenes, as the reference
# (shared/spec/families.md, "BEVFormer") and the paper's training. Reported: NDS 0.354, mAP 0.252;
# + BEVCon 0.375 / 0.276. A complete run config:
#
#   bevcon train --config configs/bevformer_tiny.yaml --set data.dataroot=/data/nuscenes --set train.device=cuda:0
#
# (crates/bevcon-cli/tests/reference_configs.rs trains it one step on a nuScenes-format dataset.)
# `--set bevcon.enabled=false` is the BEVFormer baseline; its reference has no geometric image
# augmentation (image.resize_range [0, 0], flip_prob 0, rotate_deg [0, 0]) and no BEV
# augmentation (bev.enabled false); BEVCon's pair needs both (paper §IV-B).
model:
  family: bevformer
  bevformer:
    img_backbone:            # ResNet-50, only C5 (2048 ch, stride 32), stage 1 frozen, BN frozen
      depth: 50
      out_indices: [3]
      frozen_stages: 1
      norm: {norm_eval: true, requires_grad: false}
      style: pytorch
    img_neck:                # FPN 2048 -> 256, one level (feature 15x25 per camera)
      in_channels: [2048]
      out_channels: 256
      num_outs: 1
      start_level: 0
      add_extra_convs: on_output
      relu_before_extra_convs: true
    embed_dims: 256
    num_cams: 6
    num_feature_levels: 4    # rows of level_embeds (the reference allocates 4)
    bev_h: 50
    bev_w: 50
    pc_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]   # 2.048 m cells
    num_points_in_pillar: 4  # linspace(0.5, 7.5, 4) / 8 of the z range
    queue_length: 3          # 1 switches temporal training off
    use_can_bus: true        # the reference's can_bus_mlp on 18 ego-motion values (docs/bevformer.md)
    can_bus_norm: true
    input_hw: [480, 800]     # padded network input (height, width)
    encoder:
      num_layers: 3
      num_heads: 8
      tsa_points: 4
      sca_points: 8          # 2 offsets x 4 pillar heights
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
  pad_divisor: 32            # 800x450 -> 800x480 = model.bevformer.input_hw
  pipeline:
    train: true
    image:
      final_size: [800, 450] # 1600x900 scaled 0.5 (RandomScaleImageMultiViewImage 0.5)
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
  temporal: video
