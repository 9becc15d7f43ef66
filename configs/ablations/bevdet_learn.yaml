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
  # Hypothesis probe (fifteenth session): the budget binds. BEVDet-tiny's step (0.78 s) is 60 % of
  # the BEVFormer job's, so twice the schedule (10 epochs, 1920 steps) still trains within the
  # 30 minutes of issue 23's done-when; the BEVFormer job's own search found the schedule binding.
  - name: long
    label: "10 epochs (1920 steps), no contrast"
    set: {bevcon.enabled: false, train.epochs: 10}
  # Hypothesis probe (fifteenth session): each single change helped a part without moving the BEV
  # heatmap (depth supervision lowered the depth loss, the perspective head the image heatmap,
  # stride 4 gives 16x the cells); together the lifted map gets features that localise objects
  # AND a depth that puts them in the right cell.
  - name: together
    label: "stride 4 + lidar depth supervision + perspective head, no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_backbone.out_indices: [0, 1], model.bevdet.img_neck.in_channels: [64, 128], model.bevdet.img_view_transformer.downsample: 4, model.bevdet.depth_supervision.enabled: true, model.bevdet.aux_perspective.enabled: true}
  # Hypothesis probe (fifteenth session): BEVDet's sum pooling gives a cell a magnitude that
  # follows its frustum-point count (with the untrained uniform depth, a cell at 5 m holds tens of
  # times the mass of one at 40 m), so the BEV encoder's BatchNorm statistics are the near cells'
  # and far objects (most of them: area grows with range) reach the head as faint signals;
  # BEVFormer's spatial cross-attention, which learns here, averages over its hits. Dividing each
  # cell by its point count (`img_view_transformer.pool: mean`, not in the reference) removes the
  # range dependence while the depth still decides what each cell receives.
  - name: mean_pool
    label: "voxel pooling by the mean over a cell's frustum points, no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_view_transformer.pool: mean}
  # Hypothesis probe (fifteenth session): the z range [-5, 3] is the reference's in the LiDAR
  # frame (1.84 m above the road); in this BEV frame (the ego frame, z = 0 on the road) it keeps
  # frustum points down to 5 m under the road, so a road pixel's context lands along its ray far
  # beyond where the ray meets the ground, on every far cell behind it. [-1, 3] (the BEVFormer
  # job's pillar range) drops what lies more than 1 m under the road: a geometric prior that a
  # pixel's features belong near the ground it sees, for free.
  - name: z_ego
    label: "voxel z range [-1, 3] m (the ego frame's road at 0), no contrast"
    set: {bevcon.enabled: false, model.bevdet.grid.z: [-1.0, 3.0, 4.0]}
  # Hypothesis probe (sixteenth session): the depth net is a 1x1 conv on translation-equivariant
  # features, so it cannot know which ray a feature cell sits on, and with it not the depth the
  # geometry gives every road pixel (on this world's flat road a pixel's row fixes it); its
  # depth BCE under lidar supervision only fell from 13.5 to 10.7 (uniform 15.2), and BEVFormer,
  # which learns here, gets the geometry for free from its pillar sampling. Feeding the depth net
  # the depth where each cell's ray meets the road (`depth_input: features_and_ground_depth`, a
  # Gaussian bump over the bins, computed from the rig) lets a linear layer place the road and
  # object bottoms at their depth, so the lifted map can localise.
  - name: ground_depth
    label: "depth net reads the ray's ground depth, no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_view_transformer.depth_input: features_and_ground_depth}
  # The same with lidar depth supervision (BEVDepth's BCE): the geometry input gives the depth
  # net what it needs to fit the lidar depth, which alone it could not.
  - name: ground_depth_sup
    label: "ground-depth input + lidar depth supervision, no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_view_transformer.depth_input: features_and_ground_depth, model.bevdet.depth_supervision.enabled: true}
  # Diagnostic (sixteenth session), not a candidate model: BEVDepth's ablation with ground-truth
  # depth. Every feature cell with a lidar target lifts with the one-hot of its lidar depth bin,
  # in training and at evaluation. If BEVDet-tiny then learns to detect across scenes, the
  # depth distribution is what it lacks and the rest of the pipeline (pooling, BEV encoder,
  # head, decoding) carries objects; if it still does not, the fault lies downstream of depth.
  - name: depth_oracle
    label: "DIAGNOSTIC: lidar depth as the depth distribution (train and eval), no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_view_transformer.depth_oracle: true, data.pipeline.lidar_depth: true}
  # Diagnostic (sixteenth session): the oracle at stride 4 (C2 + C3 into the CustomFPN, 80 x 44
  # cells per camera, the `together` probe's features; BEVFormer-tiny, which learns here, reads
  # stride-4 C2 features, and its own stride search found stride 16 did not learn). With the
  # oracle at stride 16 not learning either, this separates the image features' stride / depth of
  # the encoder from the rest of the pipeline.
  - name: depth_oracle_stride4
    label: "DIAGNOSTIC: lidar depth as the depth distribution, stride-4 features, no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_view_transformer.depth_oracle: true, data.pipeline.lidar_depth: true, model.bevdet.img_backbone.out_indices: [0, 1], model.bevdet.img_neck.in_channels: [64, 128], model.bevdet.img_view_transformer.downsample: 4}
  # Hypothesis probe (sixteenth session): with the oracle, stride-4 features learn where stride 16
  # did not (the oracle at stride 4 is the first BEVDet run whose car heatmap loss fell well
  # below 1.8), so what the predicted-depth stride-4 run (`bevdet_features.yaml`'s
  # `stride4_depth`, mAP 0.0001) lacked is the depth; the ground-depth input lowered the depth
  # BCE by a fifth at stride 16. One change against `stride4_depth`: + the ground-depth input.
  - name: stride4_depth_ground
    label: "stride 4 + lidar depth supervision + ground-depth input, no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_backbone.out_indices: [0, 1], model.bevdet.img_neck.in_channels: [64, 128], model.bevdet.img_view_transformer.downsample: 4, model.bevdet.depth_supervision.enabled: true, model.bevdet.img_view_transformer.depth_input: features_and_ground_depth}
  # Hypothesis probe (seventeenth session): the predicted depth at stride 4 stays far from the
  # lidar's (depth BCE 9.8 with supervision and the ground-depth input, the oracle's car heatmap
  # loss 1.60 against 1.80) because a 1x1 conv sees one feature cell: an object's depth is
  # written in its extent, its bottom edge's row and its surroundings, not in one cell of C2 / C3
  # features. BEVDepth's depth net has residual 3x3 blocks before its output (new key
  # `img_view_transformer.depth_tower`: reduce 3x3 + 3 basic blocks + 1x1, 32 channels, its
  # logits added to the 1x1 net's; receptive field +14 cells = 56 px). One change against
  # `stride4_depth_ground`: + the tower. Expected: depth BCE well below 9.8 and mAP above the
  # noise floor (towards the stride-4 oracle's 0.0044).
  - name: stride4_depth_tower
    label: "stride 4 + lidar depth supervision + ground-depth input + depth tower, no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_backbone.out_indices: [0, 1], model.bevdet.img_neck.in_channels: [64, 128], model.bevdet.img_view_transformer.downsample: 4, model.bevdet.depth_supervision.enabled: true, model.bevdet.img_view_transformer.depth_input: features_and_ground_depth, model.bevdet.img_view_transformer.depth_tower: {blocks: 3, channels: 32}}
  # Diagnostic probe (seventeenth session): even with the oracle's depth at stride 4 BEVDet-tiny
  # scores a tenth of the BEVFormer job (mAP 0.0044 against 0.0498). One structural difference
  # downstream of the lifting: the BEV encoder's first stage has stride 2, so on this config's
  # 1.6 m grid (the reference's is 0.8 m) the finest BEV features the head sees are 3.2 m cells
  # upsampled (a car is 1.9 m wide), where BEVFormer-tiny's head reads its 2.048 m grid as it is
  # and the reference's stage 0 lies at 1.6 m. Stage strides [1, 2, 2] with no extra upsample
  # keep the encoder's finest stage at 1.6 m (the reference's 1.6 m). One change against
  # `depth_oracle_stride4`.
  - name: depth_oracle_stride4_bev_full_res
    label: "DIAGNOSTIC: stride-4 oracle, BEV encoder stage 0 at the grid's resolution, no contrast"
    set: {bevcon.enabled: false, model.bevdet.img_view_transformer.depth_oracle: true, data.pipeline.lidar_depth: true, model.bevdet.img_backbone.out_indices: [0, 1], model.bevdet.img_neck.in_channels: [64, 128], model.bevdet.img_view_transformer.downsample: 4, model.bevdet.img_bev_encoder_backbone.strides: [1, 2, 2], model.bevdet.img_bev_encoder_neck.extra_upsample: 1}
