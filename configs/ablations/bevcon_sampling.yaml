# BEVCon's sampling fixes (issue 22) one by one against the BEVCon of the shipped config, paired
# by seed. `unmended` restores every rule as it was before the fixes (boxes outside the BEV
# grid contrasted, near objects pushed apart, the same object in two cameras its own negative,
# truncated regions shrunk about the clipped centre, no visibility-gap filter); each other
# variant restores one rule.
#
#   bevcon ablate --config configs/synth/bevformer_tiny.yaml --variants configs/ablations/bevcon_sampling.yaml \
#       --baseline mended --seed-list 0 --out runs/sampling_bevformer \
#       --fresh-set data.dataroot=data/w2 --fresh-set data.synth.scenes=64 \
#       --fresh-set data.synth.seed=2 --fresh-set data.synth.val_fraction=0.5
title: "BEVCon's sampling rules (issue 22), paired against the mended BEVCon"
variants:
  - name: mended
    label: "every fix (the shipped BEVCon)"
    set: {bevcon.enabled: true}
  - name: unmended
    label: "no fix (the rules before issue 22)"
    set:
      bevcon.enabled: true
      bevcon.ins.in_grid: any
      bevcon.ins.near: keep
      bevcon.pers.shrink_about: clipped
      bevcon.pers.max_visibility_gap: 1.0
      bevcon.pers.mask_same_object: false
  - name: in_grid_any
    label: "boxes outside the grid contrasted"
    set: {bevcon.enabled: true, bevcon.ins.in_grid: any}
  - name: near_keep
    label: "near objects negatives"
    set: {bevcon.enabled: true, bevcon.ins.near: keep}
  - name: near_merge
    label: "near objects merged"
    set: {bevcon.enabled: true, bevcon.ins.near: merge}
  - name: pers_unmasked
    label: "same object in two cameras a negative"
    set: {bevcon.enabled: true, bevcon.pers.mask_same_object: false}
  - name: pers_clipped
    label: "regions shrunk about the clipped centre, no gap filter"
    set: {bevcon.enabled: true, bevcon.pers.shrink_about: clipped, bevcon.pers.max_visibility_gap: 1.0}
