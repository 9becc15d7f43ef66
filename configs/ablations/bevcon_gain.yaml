# BEVCon's gain at a shipped config and its full schedule (issue 22): the baseline detector
# against the same config with BEVCon, paired by seed (the seed sets the initialisation of every
# shared parameter and the data order; view a of BEVCon's pair is the baseline's view).
#
#   bevcon ablate --config configs/synth/bevformer_tiny.yaml --variants configs/ablations/bevcon_gain.yaml \
#       --seed-list 0,1,2 --out runs/gain_bevformer \
#       --fresh-set data.dataroot=data/w2 --fresh-set data.synth.scenes=64 \
#       --fresh-set data.synth.seed=2 --fresh-set data.synth.val_fraction=0.5
#
# (data/w2 is the fresh world of docs/results.md: `bevcon data synth --out data/w2 --scenes 64
# --samples-per-scene 6 --seed 2 --val-fraction 0.5`, generated once and only evaluated.)
# results.md then has, per seed, BEVCon minus baseline in mAP and NDS on both held-out sets and
# the mean difference with its 95 % paired-t interval.
title: "BEVCon's gain at the shipped config (paired seeds)"
variants:
  - name: baseline
    label: "no contrast"
    set: {bevcon.enabled: false}
  # The base config's own BEVCon block, as shipped.
  - name: bevcon
    label: "BEVCon (the config's settings)"
    set: {bevcon.enabled: true}
  # Hypothesis probe (issue 22): the paper's Eq. 1 read literally (the positive not in the
  # denominator) is unbounded below, so late in training its gradient does not vanish and
  # outweighs detection (the weighted instance terms end near -5 against +4 of detection).
  # InfoNCE (NT-Xent, bounded below by 0) for both contrasts, everything else as shipped.
  - name: infonce
    label: "BEVCon, InfoNCE loss form"
    set: {bevcon.enabled: true, bevcon.ins.loss: infonce, bevcon.pers.loss: infonce}
  # Hypothesis probe (fourteenth session): Table I at the shipped schedule puts the whole loss of
  # mAP on the instance contrast (instance only: synth_val mAP 0.0372 against 0.0589 without
  # contrast; both 0.0391, seed 0). InfoNCE alone halved the harm; the rest would come from the
  # contrast on the encoder's early layers (the paper's layer weights 4 / 2 / 1 put the most
  # weight on layer 0, the features every later layer builds on). Bounded, and on the last
  # encoder layer only (Table II's `Ins + Align` rule), BEVCon should not cost mAP.
  # Measured (seed 0): not confirmed, ΔmAP -0.0129 / -0.0089 (synth_val / W2), docs/results.md.
  - name: infonce_last
    label: "BEVCon, InfoNCE, instance contrast on the last layer only"
    set: {bevcon.enabled: true, bevcon.ins.loss: infonce, bevcon.pers.loss: infonce, bevcon.ins.multi_layer: false}
  # Hypothesis probe (fifteenth session): with InfoNCE the contrast's term is bounded, yet at
  # lambda_in 1 its gradient still competes with detection on the shared view transform (the
  # training heatmap loss rises with the instance contrast: 1.193 -> 1.275, Table I at seed 0).
  # At a quarter of the weight the instance contrast still shapes the BEV features but no longer
  # outweighs the detection terms: BEVCon should not cost mAP.
  - name: infonce_quarter
    label: "BEVCon, InfoNCE, lambda_in 0.25"
    set: {bevcon.enabled: true, bevcon.ins.loss: infonce, bevcon.pers.loss: infonce, bevcon.lambda_in: 0.25}
  # Hypothesis probes (twentieth session; not yet measured): the contrast helps early and harms
  # late. Table II at the one-epoch schedule (192 steps) gives every contrast row a positive mean
  # ΔmAP (the full framework +0.0012 [+0.0001, +0.0023] on synth_val, +0.0008 [+0.0003, +0.0012]
  # on W2, three paired seeds), while at the shipped 960 steps BEVCon costs a third of mAP
  # (-0.0181 [-0.0281, -0.0082]). Weighted out after the first epoch (a step to 0 at a fifth of
  # the schedule: the one-epoch runs' contrast, then four epochs of detection alone), BEVCon
  # should keep its early effect and lose the late harm: ΔmAP >= 0. The cosine decay to 0 over the
  # whole schedule is the smooth form of the same hypothesis. The contrast is still computed after
  # the step (its time is paid; `bevcon.weight` in train.jsonl's `extra` logs the factor).
  - name: early_only
    label: "BEVCon, weighted out after the first fifth of training"
    set: {bevcon.enabled: true, bevcon.weight_schedule: {kind: step, until: 0.2, end_factor: 0.0}}
  - name: cosine
    label: "BEVCon, weights decayed to 0 along a cosine"
    set: {bevcon.enabled: true, bevcon.weight_schedule: {kind: cosine, end_factor: 0.0}}
