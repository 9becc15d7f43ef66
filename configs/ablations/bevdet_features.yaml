# BEVDet-tiny's image-feature stride (issue 23). At the reference's stride 16 (C4 + C5 into the
# CustomFPN: 20 x 11 cells per 320 x 176 camera) the synthetic BEVDet job did not learn to detect
# in its budget (held-out mAP 0.0014, seed 0), as BEVFormer did not at stride 16 (0.0004 against
# 0.0028 at stride 4, docs/results.md, third session). Hypothesis: the feature cells are too coarse
# to place objects; stride 4 (C2 + C3 into the same CustomFPN, 80 x 44 cells, 1.2 M frustum
# points per sample) learns. Paired with the baseline of configs/ablations/bevdet_gain.yaml.
#
#   bevcon ablate --config configs/synth/bevdet_tiny.yaml --variants configs/ablations/bevdet_features.yaml \
#       --seed-list 0 --out runs/features_bevdet --fresh-set ... (the four W2 keys)
title: "BEVDet-tiny: image-feature stride (paired seeds)"
variants:
  - name: stride4
    label: "stride 4 (C2 + C3), no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_backbone.out_indices: [0, 1], model.bevdet.img_neck.in_channels: [64, 128], model.bevdet.img_view_transformer.downsample: 4}
  - name: stride4_depth
    label: "stride 4, lidar depth supervision, no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_backbone.out_indices: [0, 1], model.bevdet.img_neck.in_channels: [64, 128], model.bevdet.img_view_transformer.downsample: 4, model.bevdet.depth_supervision.enabled: true}
