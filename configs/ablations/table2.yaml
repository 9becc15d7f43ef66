# Table II of the paper (../shared/paper/000_e1c9ec8fe2ec8fe8.txt, "Ablation study on different
# components of BEVCon", (a) BEVFormer-tiny + BEVCon): the sub-components of the two modules.
# The paper's columns: "Ins" instance contrast, "Align" RoI Align pooling (instead of the box
# centre), "MLC" multi-layer contrast (every BEV encoder layer instead of the last), "Pers"
# perspective regional contrast, "Scale" scale-aware pooling (2D boxes shrunk by gamma = 0.6).
#
#   bevcon ablate --config configs/synth/bevformer_tiny.yaml --variants configs/ablations/table2.yaml \
#       --seeds 3 --out runs/ablate_table2
#
# Each variant is a set of overrides applied to the base config exactly like `--set KEY=VALUE`;
# every row pins all the keys the table is about, so the rows do not depend on the base config's
# choices for them (tau, epsilon, layer weighting, gamma, ... stay the base config's). The keys
# (../shared/spec/method.md): bevcon.ins.pool (roi_align | center | rotated_roi_align),
# bevcon.ins.multi_layer, bevcon.pers.scale_aware; a branch is off with its lambda at 0 (no
# module, no compute). The paper's numbers (NDS / mAP, the mean over its runs): ins 0.3724/0.2695,
# ins+align 0.3709/0.2654, ins+align+mlc 0.3748/0.2700, pers+scale 0.3728/0.2709,
# all but scale 0.3704/0.2649, all 0.3709/0.2735; baseline 0.354/0.252.
title: "Table II: sub-components of BEVCon (RoI Align, multi-layer contrast, scale-aware pooling)"
variants:
  # The baseline (the table's grey row): BEVCon off.
  - name: baseline
    label: "no contrast"
    set: {bevcon.enabled: false}
  # Ins: instance contrast without RoI Align (the BEV map sampled at the box centre) and on the
  # last encoder layer only.
  - name: ins
    label: "Ins"
    set: {bevcon.enabled: true, bevcon.lambda_in: 1.0, bevcon.lambda_pers: 0.0, bevcon.ins.pool: center, bevcon.ins.multi_layer: false}
  # Ins + Align: RoI Align over the box footprint's enclosing rectangle, last layer only.
  - name: ins_align
    label: "Ins + Align"
    set: {bevcon.enabled: true, bevcon.lambda_in: 1.0, bevcon.lambda_pers: 0.0, bevcon.ins.pool: roi_align, bevcon.ins.multi_layer: false}
  # Ins + Align + MLC: every encoder layer contrasted, weighted 1 / epsilon^(N_layer - l) (the
  # paper's instance module in full; Table I's "Instance Contrast").
  - name: ins_align_mlc
    label: "Ins + Align + MLC"
    set: {bevcon.enabled: true, bevcon.lambda_in: 1.0, bevcon.lambda_pers: 0.0, bevcon.ins.pool: roi_align, bevcon.ins.multi_layer: true}
  # Pers without Scale: perspective contrast only, pooling the unshrunk 2D boxes. Not a row of
  # the paper's table (its unshrunk row is with the instance module, below); the paper says
  # that without scale-aware pooling training becomes unstable.
  - name: pers
    label: "Pers"
    set: {bevcon.enabled: true, bevcon.lambda_in: 0.0, bevcon.lambda_pers: 1.0, bevcon.pers.scale_aware: false}
  # Pers + Scale: perspective contrast only, 2D boxes shrunk by gamma about their centre (Table
  # I's "Perspective Contrast").
  - name: pers_scale
    label: "Pers + Scale"
    set: {bevcon.enabled: true, bevcon.lambda_in: 0.0, bevcon.lambda_pers: 1.0, bevcon.pers.scale_aware: true}
  # Ins + Align + MLC + Pers, without Scale.
  - name: all_but_scale
    label: "Ins + Align + MLC + Pers"
    set: {bevcon.enabled: true, bevcon.lambda_in: 1.0, bevcon.lambda_pers: 1.0, bevcon.ins.pool: roi_align, bevcon.ins.multi_layer: true, bevcon.pers.scale_aware: false}
  # All: the full BEVCon (Table I's "Contrast Framework").
  - name: all
    label: "Ins + Align + MLC + Pers + Scale"
    set: {bevcon.enabled: true, bevcon.lambda_in: 1.0, bevcon.lambda_pers: 1.0, bevcon.ins.pool: roi_align, bevcon.ins.multi_layer: true, bevcon.pers.scale_aware: true}
