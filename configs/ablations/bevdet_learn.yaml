# What makes the synthetic BEVDet job learn (issue 23). At the shipped configs/synth/bevdet_tiny.yaml
# (the reference structure, stride 16) the baseline did not learn to detect in its budget
# (held-out mAP 0.0014, seed 0: its heatmap scores never rose above 0.19); a stride-4 probe had
# the same training loss after 350 steps (stopped). Two single changes against that baseline
# (runs/gain_bevdet/runs/baseline/seed0), each a hypothesis:
#   depth      the depth distribution needs a signal of its own (BEVDepth): lidar depth supervision
#   aux_persp  the image features need direct supervision, as the BEVFormer job did (its perspective
#              head raised held-out mAP in all six seed x val-set pairs, docs/results.md)
#   hm_all     (fourteenth session) the six task groups' heatmap losses each divided by the group's
#              own objects (CenterPoint's rule) give the rare groups' negatives, at one sample per
#              micro-batch with 0-1 buses or trucks, as much weight as all the cars: the first
#              steps' heatmap terms are 120-146 for trucks and barriers against 4 for cars, and the
#              scores never rise above 0.19. Dividing every group by the objects of all groups
#              (the single-group head of the BEVFormer job, which learns) lets the head detect.
#              Measured (seed 0): refuted, synth_val mAP 0.0016 / W2 0.0007 (docs/results.md).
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
  - name: hm_all
    label: "heatmap losses over all groups' objects, no contrast"
    set: {bevcon.enabled: false, model.bevdet.center_head.hm_normalizer: all_tasks}
