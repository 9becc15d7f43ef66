# What makes the synthetic BEVDet job learn (issue 23). At the shipped configs/synth/bevdet_tiny.yaml
# (the reference structure, stride 16) the baseline did not learn to detect in its budget
# (held-out mAP 0.0014, seed 0: its heatmap scores never rose above 0.19); a stride-4 probe had
# the same training loss after 350 steps (stopped). Two single changes against that baseline
# (runs/gain_bevdet/runs/baseline/seed0), each a hypothesis:
#   depth      the depth distribution needs a signal of its own (BEVDepth): lidar depth supervision
#   aux_persp  the image features need direct supervision, as the BEVFormer job did (its perspective
#              head raised held-out mAP in all six seed x val-set pairs, docs/results.md)
#
#   bevcon ablate --config configs/synth/bevdet_tiny.yaml --variants configs/ablations/bevdet_learn.yaml \
#       --seed-list 0 --out runs/learn_bevdet --fresh-set ... (the four W2 keys)
title: "BEVDet-tiny: what makes it learn (single changes, paired seeds)"
variants:
  - name: depth
    label: "lidar depth supervision, no contrast"
    set: {bevcon.enabled: false, model.bevdet.depth_supervision.enabled: true}
  - name: aux_persp
    label: "perspective head on the image features, no contrast"
    set: {bevcon.enabled: false, model.bevdet.aux_perspective.enabled: true}
