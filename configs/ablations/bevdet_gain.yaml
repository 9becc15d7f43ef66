# BEVCon's gain on the BEVDet synthetic job (issues 22, 23), paired by seed, and what lidar depth
# supervision buys (beyond the paper; off in the reference configs):
#
#   bevcon ablate --config configs/synth/bevdet_tiny.yaml --variants configs/ablations/bevdet_gain.yaml \
#       --seed-list 0,1,2 --out runs/gain_bevdet \
#       --fresh-set data.dataroot=data/w2 --fresh-set data.synth.scenes=64 \
#       --fresh-set data.synth.seed=2 --fresh-set data.synth.val_fraction=0.5
#
# (data/w2: the fresh world of docs/results.md, generated once and only evaluated.)
title: "BEVDet: BEVCon's gain and depth supervision (paired seeds)"
variants:
  - name: baseline
    label: "no contrast"
    set: {bevcon.enabled: false}
  # The base config's own BEVCon block, as shipped.
  - name: bevcon
    label: "BEVCon (the config's settings)"
    set: {bevcon.enabled: true}
  # BEVDepth's lidar depth loss on the baseline detector (weight 3, BEVDet's depth configs).
  - name: depth
    label: "no contrast, lidar depth supervision"
    set: {bevcon.enabled: false, model.bevdet.depth_supervision.enabled: true}
