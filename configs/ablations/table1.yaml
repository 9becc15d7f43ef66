# Table I of the paper (../shared/paper/000_e1c9ec8fe2ec8fe8.txt, "3D detection results of
# different designed modules applied to BEVFormer on the nuScenes val set"): no contrast,
# instance contrast only, perspective contrast only, and both ("Contrast Framework"); the paper
# reports NDS / mAP as mean ± std over 5 runs (ResNet-50) and the five TP errors.
#
#   bevcon ablate --config configs/synth/bevformer_tiny.yaml --variants configs/ablations/table1.yaml \
#       --seeds 3 --out runs/ablate_table1
#
# Each variant is a set of overrides applied to the base config exactly like `--set KEY=VALUE`.
# The modules' own settings (pooling, multi-layer contrast, scale-aware pooling, tau, ...) are
# those of the base config: the paper's Table I rows are its full modules (RoI Align,
# multi-layer contrast, scale-aware pooling; ../shared/spec/method.md's defaults). Switching a
# branch off is a zero lambda: `bevcon.lambda_in: 0` / `bevcon.lambda_pers: 0` builds no module,
# no projection head and computes nothing for that branch (BevconConfig::builds_ins /
# builds_pers); the EMA twin and the second augmented view stay, as either branch needs them.
title: "Table I: instance and perspective contrast (BEVFormer + BEVCon)"
variants:
  # "No Contrast": the baseline detector. BEVCon off builds nothing (no EMA twin, no second view,
  # no extra parameters): exactly the detector's own losses.
  - name: baseline
    label: "no contrast"
    set: {bevcon.enabled: false}
  # "Instance Contrast": Instance Feature Contrast (paper §III-C) on the BEV features only.
  - name: instance
    label: "instance contrast"
    set: {bevcon.enabled: true, bevcon.lambda_in: 1.0, bevcon.lambda_pers: 0.0}
  # "Perspective Contrast": Perspective Regional Contrast (paper §III-D) on the image features only.
  - name: perspective
    label: "perspective contrast"
    set: {bevcon.enabled: true, bevcon.lambda_in: 0.0, bevcon.lambda_pers: 1.0}
  # "Contrast Framework": both, L = L_det + L_in + L_pers (paper §III-E, lambda_in = lambda_pers = 1).
  - name: both
    label: "contrast framework (both)"
    set: {bevcon.enabled: true, bevcon.lambda_in: 1.0, bevcon.lambda_pers: 1.0}
