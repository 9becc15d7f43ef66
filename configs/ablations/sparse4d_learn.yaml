# What makes the synthetic Sparse4D job learn. At the shipped configs/synth/sparse4d_tiny.yaml the
# detector does not learn to detect held-out scenes in its 960 steps (mAP 0.0010 without BEVCon,
# seed 0), although it fits one scene (mAP 0.20 trained and scored on it): the classification
# terms stay at the focal loss of the 0.01 background prior. Single changes against that baseline
# (BEVCon off), each a hypothesis:
#   dn   the matched set loss gives the classifier too weak a signal early: at the 0.01 prior the
#        few Hungarian-matched queries change from step to step and no matched score passes
#        cls_threshold_to_reg (0.05), so the box regression is off too. Denoising queries
#        (model.sparse4d.denoising; Sparse4D v3's instance denoising, not v1) give every box 5
#        noisy positive copies with fixed targets (focal + L1 on every decoder layer) and 5
#        background negatives, a dense matching-free signal: held-out mAP should rise above the
#        noise floor within the same budget (DN-DETR / Sparse4D v3 report faster convergence).
#   image_queries  the learned queries start at fixed anchors ~6 m apart and mostly sample image
#        features where no object is, so the one-to-one matching gives them a weak signal; yet
#        the image features carry the objects (the `dn` run's denoising queries, placed at noisy
#        boxes, learn to classify: cls 0.77 -> 0.29) and the perspective head learns on this
#        world. Image-guided queries (model.sparse4d.image_queries; Far3D / MV2D's idea, not
#        Sparse4D v1) put the last 100 of the 300 queries at the perspective head's 100 best
#        heatmap peaks lifted by its predicted depth, in every forward: queries that start on
#        objects should be matched to them and learn to classify as the denoising queries do,
#        so held-out mAP should rise above the noise floor within the same budget (Far3D and
#        MV2D report that 2D-guided queries find objects that fixed anchors miss). Needs the
#        perspective head (on here; its own effect alone was measured in the thirteenth
#        session: mAP 0.0012, docs/results.md).
#
#   bevcon ablate --config configs/synth/sparse4d_tiny.yaml --variants configs/ablations/sparse4d_learn.yaml \
#       --seed-list 0 --out runs/learn_sparse4d ...
title: "Sparse4D-tiny: what makes it learn (single changes, paired seeds)"
variants:
  - name: dn
    label: "denoising queries (5 groups, negatives), no contrast"
    set: {bevcon.enabled: false, model.sparse4d.denoising.enabled: true}
  - name: image_queries
    label: "image-guided queries (perspective head on, 100 of 300 queries at its peaks), no contrast"
    set: {bevcon.enabled: false, model.sparse4d.aux_perspective.enabled: true, model.sparse4d.image_queries.enabled: true, model.sparse4d.image_queries.num: 100}
