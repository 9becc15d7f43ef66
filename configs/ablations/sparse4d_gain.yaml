# Sparse4D-tiny: BEVCon's effect, paired by seed (issue 24's done-when: 3 seeds, with and without
# BEVCon, on synth_val and on a freshly generated world). Same seed = same initialisation of every
# shared parameter and the same data order; the BEVCon run adds the twin, the probes and the heads.
#
#   bevcon ablate --config configs/synth/sparse4d_tiny.yaml --variants configs/ablations/sparse4d_gain.yaml \
#       --seed-list 0,1,2 --out runs/gain_sparse4d \
#       --fresh-set data.dataroot=data/w2 --fresh-set data.synth.scenes=64 \
#       --fresh-set data.synth.seed=2 --fresh-set data.synth.val_fraction=0.5
title: "Sparse4D-tiny: BEVCon's gain (paired seeds)"
variants:
  - name: baseline
    label: "no contrast"
    set: {bevcon.enabled: false}
  # The base config's own BEVCon block, as shipped (instance contrast on the six decoder layers'
  # probe features, perspective contrast on the four FPN levels).
  - name: bevcon
    label: "BEVCon (the config's settings)"
    set: {bevcon.enabled: true}
