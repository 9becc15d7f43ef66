//! The shared CenterPoint head on its own config (no family): task groups (names, losses per
//! group, decoding across groups), rotated BEV IoU and NMS with BEVDet's scale factors.

use bevcon_core::rig::BevGrid;
use bevcon_core::targets::BoxTargets;
use bevcon_heads::center::{CenterHead, CenterHeadConfig, CenterHeadSpec, CenterOutputs, TaskOutputs, NUSCENES_TASK_GROUPS};
use bevcon_heads::decode::{bev_iou, nms_bev, BevRect, DecodeConfig, RotatedNmsConfig};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

/// 8 x 8 cells of 4 m over [-16, 16).
fn grid8() -> BevGrid {
    BevGrid { x_min: -16.0, x_max: 16.0, y_min: -16.0, y_max: 16.0, h: 8, w: 8 }
}

fn spec(cfg: CenterHeadConfig, num_classes: usize) -> CenterHeadSpec {
    CenterHeadSpec {
        cfg,
        in_channels: 4,
        grid: grid8(),
        num_classes,
        code_weights: vec![1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2],
        decode: DecodeConfig { max_num: 50, ..DecodeConfig::default() },
    }
}

fn small() -> CenterHeadConfig {
    CenterHeadConfig { share_conv_channels: 8, head_conv: 8, min_radius: 1, ..CenterHeadConfig::default() }
}

fn groups(g: &[&[&str]]) -> Option<Vec<Vec<String>>> {
    Some(g.iter().map(|x| x.iter().map(|s| s.to_string()).collect()).collect())
}

fn targets(rows: &[[f32; 9]], labels: &[u32]) -> BoxTargets {
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    BoxTargets {
        boxes: Tensor::from_vec(flat, (rows.len(), 9), &Device::Cpu).unwrap(),
        labels: labels.to_vec(),
        velocity_valid: vec![true; rows.len()],
        instance_ids: (0..rows.len() as u64).collect(),
    }
}

fn build(s: &CenterHeadSpec, vm: &VarMap) -> CenterHead {
    CenterHead::new(s, VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu).pp("pts_bbox_head")).unwrap()
}

#[test]
fn bevdet_task_groups_build_one_branch_set_per_group_under_the_reference_names() {
    let cfg = CenterHeadConfig { task_groups: groups(&NUSCENES_TASK_GROUPS), ..small() };
    let vm = VarMap::new();
    let h = build(&spec(cfg, 10), &vm);
    assert_eq!(h.task_classes(), vec![vec![0], vec![1, 4], vec![2, 3], vec![9], vec![6, 7], vec![5, 8]]);
    let data = vm.data().lock().unwrap();
    for (t, n) in [(0usize, 1usize), (1, 2), (2, 2), (3, 1), (4, 2), (5, 2)] {
        assert_eq!(data[&format!("pts_bbox_head.task_heads.{t}.heatmap.1.weight")].as_tensor().dims(), &[n, 8, 3, 3], "task {t}");
        assert_eq!(data[&format!("pts_bbox_head.task_heads.{t}.reg.1.weight")].as_tensor().dims(), &[2, 8, 3, 3], "task {t}");
    }
    assert!(data.contains_key("pts_bbox_head.shared_conv.conv.weight"));
    assert!(!data.contains_key("pts_bbox_head.task_heads.6.reg.1.weight"));
}

#[test]
fn task_groups_must_cover_every_class_once_and_name_known_classes() {
    let bad = |g: &[&[&str]], want: &str| {
        let cfg = CenterHeadConfig { task_groups: groups(g), ..small() };
        let e = cfg.validate(3).unwrap_err().to_string();
        assert!(e.contains("center_head.task_groups") && e.contains(want), "{e}");
    };
    bad(&[&["car"], &["truck"]], "`bus` is in no group");
    bad(&[&["car", "truck"], &["truck", "bus"]], "`truck` is in group 0 and group 1");
    bad(&[&["car", "truck", "bus"], &[]], "group 1 is empty");
    bad(&[&["car", "truck", "bus", "barrier"]], "`barrier` is not one of the 3 classes");
    bad(&[], "at least one group");
    let ok = CenterHeadConfig { task_groups: groups(&[&["bus"], &["car", "truck"]]), ..small() };
    assert_eq!(ok.groups(3).unwrap(), vec![vec![2], vec![0, 1]]);
    assert_eq!(small().groups(3).unwrap(), vec![vec![0, 1, 2]]);
    // one group of all classes is expressible by name too
    let all = CenterHeadConfig { task_groups: groups(&[&["car", "truck", "bus"]]), ..small() };
    assert_eq!(all.groups(3).unwrap(), small().groups(3).unwrap());
    let yaml: CenterHeadConfig = serde_norway::from_str("{task_groups: [[car], [truck, bus]], rotated_nms: {iou_threshold: 0.3}}").unwrap();
    assert_eq!(yaml.groups(3).unwrap(), vec![vec![0], vec![1, 2]]);
    assert_eq!(yaml.rotated_nms.unwrap(), RotatedNmsConfig { iou_threshold: 0.3, ..RotatedNmsConfig::default() });
}

#[test]
fn each_task_group_has_its_own_loss_normalised_by_its_own_objects() {
    // Groups [car] and [truck, bus]; logits 0 everywhere (p = 1/2), codes 0.
    let cfg = CenterHeadConfig { task_groups: groups(&[&["car"], &["truck", "bus"]]), ..small() };
    let s2 = spec(cfg, 3);
    let h = build(&s2, &VarMap::new());
    let dev = Device::Cpu;
    let zeros = |c: usize| Tensor::zeros((1, c, 8, 8), DType::F32, &dev).unwrap();
    let out = CenterOutputs { tasks: vec![TaskOutputs { heatmap: zeros(1), boxes: zeros(10) }, TaskOutputs { heatmap: zeros(2), boxes: zeros(10) }] };
    // one car, two buses (label 2), all inside
    let rows = [[1.0f32, -3.0, 0.5, 1.9, 4.6, 1.7, 0.0, 0.0, 0.0], [-11.0, 9.0, 0.5, 2.5, 10.0, 3.0, 0.0, 0.0, 0.0], [9.0, 9.0, 0.5, 2.5, 10.0, 3.0, 0.0, 0.0, 0.0]];
    let t = targets(&rows, &[0, 2, 2]);
    let l = h.losses_of(&out, &[t.clone()]).unwrap();
    let names: Vec<&str> = l.terms.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["center.hm.t0", "center.bbox.t0", "center.hm.t1", "center.bbox.t1"]);
    // Each term equals the single-group head's term on that group's objects alone (its own
    // classes' heatmap, its own normaliser).
    let get = |l: &bevcon_core::detector::LossTerms, n: &str| l.terms.iter().find(|(k, _)| k == n).unwrap().1.to_scalar::<f32>().unwrap();
    let car_only = build(&spec(small(), 1), &VarMap::new());
    let lc = car_only.losses_of(&CenterOutputs { tasks: vec![TaskOutputs { heatmap: zeros(1), boxes: zeros(10) }] }, &[targets(&rows[..1], &[0])]).unwrap();
    assert!((get(&l, "center.hm.t0") - get(&lc, "center.hm")).abs() < 1e-6);
    assert!((get(&l, "center.bbox.t0") - get(&lc, "center.bbox")).abs() < 1e-6);
    let two = build(&spec(small(), 2), &VarMap::new());
    let lb = two.losses_of(&CenterOutputs { tasks: vec![TaskOutputs { heatmap: zeros(2), boxes: zeros(10) }] }, &[targets(&rows[1..], &[1, 1])]).unwrap();
    assert!((get(&l, "center.hm.t1") - get(&lb, "center.hm")).abs() < 1e-6);
    assert!((get(&l, "center.bbox.t1") - get(&lb, "center.bbox")).abs() < 1e-6);
    // outputs of the wrong number of tasks are refused
    assert!(h.losses_of(&CenterOutputs { tasks: vec![TaskOutputs { heatmap: zeros(1), boxes: zeros(10) }] }, &[t]).is_err());
}

#[test]
fn all_tasks_normaliser_divides_every_groups_heatmap_loss_by_all_objects() {
    // Groups [car] and [truck, bus]: one car, two buses. Under `per_task` the car group's
    // heatmap loss is over 1 object and the bus group's over 2; under `all_tasks` both are over
    // 3, so each term is the per-task one times (its objects / 3); the box terms do not change.
    // A saved config leaves the key out at its default and reads both spellings.
    use bevcon_heads::HmNormalizer;
    let dev = Device::Cpu;
    let zeros = |c: usize| Tensor::zeros((1, c, 8, 8), DType::F32, &dev).unwrap();
    let out = || CenterOutputs { tasks: vec![TaskOutputs { heatmap: zeros(1), boxes: zeros(10) }, TaskOutputs { heatmap: zeros(2), boxes: zeros(10) }] };
    let rows = [[1.0f32, -3.0, 0.5, 1.9, 4.6, 1.7, 0.0, 0.0, 0.0], [-11.0, 9.0, 0.5, 2.5, 10.0, 3.0, 0.0, 0.0, 0.0], [9.0, 9.0, 0.5, 2.5, 10.0, 3.0, 0.0, 0.0, 0.0]];
    let t = targets(&rows, &[0, 2, 2]);
    let losses = |norm: HmNormalizer| {
        let cfg = CenterHeadConfig { task_groups: groups(&[&["car"], &["truck", "bus"]]), hm_normalizer: norm, ..small() };
        let l = build(&spec(cfg, 3), &VarMap::new()).losses_of(&out(), &[t.clone()]).unwrap();
        l.terms.iter().map(|(n, v)| (n.clone(), v.to_scalar::<f32>().unwrap())).collect::<Vec<_>>()
    };
    let per = losses(HmNormalizer::PerTask);
    let all = losses(HmNormalizer::AllTasks);
    let get = |l: &[(String, f32)], n: &str| l.iter().find(|(k, _)| k == n).unwrap().1;
    assert!(get(&per, "center.hm.t0") > 1.0, "{per:?}");
    assert!((get(&all, "center.hm.t0") - get(&per, "center.hm.t0") / 3.0).abs() < 1e-5, "{per:?} {all:?}");
    assert!((get(&all, "center.hm.t1") - get(&per, "center.hm.t1") * 2.0 / 3.0).abs() < 1e-5, "{per:?} {all:?}");
    assert_eq!(get(&all, "center.bbox.t1"), get(&per, "center.bbox.t1"));
    let yaml = serde_norway::to_string(&small()).unwrap();
    assert!(!yaml.contains("hm_normalizer"), "{yaml}");
    let read: CenterHeadConfig = serde_norway::from_str("{hm_normalizer: all_tasks}").unwrap();
    assert_eq!(read.hm_normalizer, HmNormalizer::AllTasks);
    assert!(serde_norway::from_str::<CenterHeadConfig>("{hm_normalizer: per_group}").is_err());
}

#[test]
fn decoding_across_task_groups_maps_each_channel_back_to_its_class() {
    let cfg = CenterHeadConfig { task_groups: groups(&[&["bus"], &["car", "truck"]]), nms_kernel: 1, ..small() };
    let mut s = spec(cfg, 3);
    s.decode.score_threshold = Some(0.5);
    let h = build(&s, &VarMap::new());
    let dev = Device::Cpu;
    let mut t0 = vec![-10f32; 64];
    t0[10] = 2.0; // bus at cell 10
    let mut t1 = vec![-10f32; 2 * 64];
    t1[64 + 20] = 1.0; // truck (channel 1 of task 1) at cell 20
    t1[30] = 3.0; // car (channel 0) at cell 30
    let z = Tensor::zeros((1, 10, 8, 8), DType::F32, &dev).unwrap();
    let out = CenterOutputs {
        tasks: vec![
            TaskOutputs { heatmap: Tensor::from_vec(t0, (1, 1, 8, 8), &dev).unwrap(), boxes: z.clone() },
            TaskOutputs { heatmap: Tensor::from_vec(t1, (1, 2, 8, 8), &dev).unwrap(), boxes: z },
        ],
    };
    let d = &h.decode_of(&out).unwrap()[0];
    let got: Vec<(u32, usize)> = d.iter().map(|x| (x.label, ((x.bev_box[1] + 16.0) / 4.0) as usize * 8 + ((x.bev_box[0] + 16.0) / 4.0) as usize)).collect();
    assert_eq!(got, vec![(0, 30), (2, 10), (1, 20)]);
}

#[test]
fn rotated_bev_iou_matches_hand_computed_overlaps() {
    let r = |cx: f64, cy: f64, l: f64, w: f64, yaw: f64| BevRect { cx, cy, length: l, width: w, yaw };
    // identical: 1; disjoint: 0
    assert!((bev_iou(&r(0.0, 0.0, 4.0, 2.0, 0.3), &r(0.0, 0.0, 4.0, 2.0, 0.3)) - 1.0).abs() < 1e-12);
    assert_eq!(bev_iou(&r(0.0, 0.0, 4.0, 2.0, 0.0), &r(10.0, 0.0, 4.0, 2.0, 0.0)), 0.0);
    // axis-aligned, shifted by 1 along the length: intersection 3 x 2 = 6, union 8 + 8 - 6
    assert!((bev_iou(&r(0.0, 0.0, 4.0, 2.0, 0.0), &r(1.0, 0.0, 4.0, 2.0, 0.0)) - 6.0 / 10.0).abs() < 1e-12);
    // a quarter turn is the same rectangle with length and width swapped
    assert!((bev_iou(&r(0.0, 0.0, 4.0, 2.0, 0.0), &r(0.0, 0.0, 2.0, 4.0, std::f64::consts::FRAC_PI_2)) - 1.0).abs() < 1e-9);
    // the unit square and the same square turned 45 degrees: the square less four corner
    // triangles of legs 1 - sqrt(2) / 2, a regular octagon of area 2 (sqrt 2 - 1)
    let oct = 2.0 * (2f64.sqrt() - 1.0);
    let iou = oct / (2.0 - oct);
    assert!((bev_iou(&r(0.0, 0.0, 1.0, 1.0, 0.0), &r(0.0, 0.0, 1.0, 1.0, std::f64::consts::FRAC_PI_4)) - iou).abs() < 1e-9);
    // a cross: 4 x 1 and 1 x 4 at the same centre: intersection 1, union 7
    assert!((bev_iou(&r(0.0, 0.0, 4.0, 1.0, 0.0), &r(0.0, 0.0, 4.0, 1.0, std::f64::consts::FRAC_PI_2)) - 1.0 / 7.0).abs() < 1e-9);
    // greedy NMS keeps the best, drops what overlaps it above the threshold, keeps the rest
    let rects = [r(0.0, 0.0, 4.0, 2.0, 0.0), r(0.5, 0.0, 4.0, 2.0, 0.0), r(3.0, 0.0, 4.0, 2.0, 0.0), r(20.0, 0.0, 4.0, 2.0, 0.0)];
    // IoU(0, 1) = 7 / 9, IoU(0, 2) = 2 / 14, IoU(2, 3) = 0
    assert_eq!(nms_bev(&rects, 0.2, 10), vec![0, 2, 3]);
    assert_eq!(nms_bev(&rects, 0.1, 10), vec![0, 3]);
    assert_eq!(nms_bev(&rects, 0.2, 2), vec![0, 2]);
}

#[test]
fn rotated_nms_per_task_drops_overlapping_boxes_and_the_scale_factor_reaches_small_ones() {
    // Two groups: [car, truck] and [bus]; nms_kernel 1 so every cell is a candidate.
    let base = CenterHeadConfig { task_groups: groups(&[&["car", "truck"], &["bus"]]), nms_kernel: 1, ..small() };
    let dev = Device::Cpu;
    // car at cell 27 (centre (-2, -2)), truck at cell 28 (2, -2), bus at cell 36 (2, 2); codes:
    // zero offsets, sizes w 1, l 4.5 (log), cos 1.
    let mut code = vec![0f32; 10 * 64];
    for cell in 0..64 {
        code[4 * 64 + cell] = 4.5f32.ln();
        code[7 * 64 + cell] = 1.0;
    }
    let boxes = Tensor::from_vec(code, (1, 10, 8, 8), &dev).unwrap();
    let mut t0 = vec![-10f32; 2 * 64];
    t0[27] = 2.0;
    t0[64 + 28] = 1.0;
    let mut t1 = vec![-10f32; 64];
    t1[36] = 0.5;
    let out = CenterOutputs {
        tasks: vec![
            TaskOutputs { heatmap: Tensor::from_vec(t0, (1, 2, 8, 8), &dev).unwrap(), boxes: boxes.clone() },
            TaskOutputs { heatmap: Tensor::from_vec(t1, (1, 1, 8, 8), &dev).unwrap(), boxes },
        ],
    };
    let decode = |cfg: CenterHeadConfig| {
        let mut s = spec(cfg, 3);
        s.decode.score_threshold = Some(0.3);
        build(&s, &VarMap::new()).decode_of(&out).unwrap()[0].iter().map(|d| d.label).collect::<Vec<_>>()
    };
    assert_eq!(decode(base.clone()), vec![0, 1, 2]);
    // 4.5 m long boxes 4 m apart along x overlap: IoU 0.5 / 8.5 < 0.2: both stay
    let nms = RotatedNmsConfig { iou_threshold: 0.05, ..RotatedNmsConfig::default() };
    assert_eq!(decode(CenterHeadConfig { rotated_nms: Some(nms.clone()), ..base.clone() }), vec![0, 2], "the truck overlaps the better car of its task");
    let loose = RotatedNmsConfig { iou_threshold: 0.2, ..RotatedNmsConfig::default() };
    assert_eq!(decode(CenterHeadConfig { rotated_nms: Some(loose.clone()), ..base.clone() }), vec![0, 1, 2]);
    // the scale factor enlarges the truck and the car for the IoU: scale 2 -> sides 9 x 2, centres
    // 4 m apart: intersection 5 x 2 = 10, union 36 - 10 = 26, IoU 0.38 > 0.2
    let scaled = RotatedNmsConfig { scale_per_class: Some(vec![2.0, 2.0, 1.0]), ..loose };
    assert_eq!(decode(CenterHeadConfig { rotated_nms: Some(scaled.clone()), ..base.clone() }), vec![0, 2]);
    // the bus is in another task: never suppressed by the car, whatever the overlap
    // a class with a circle radius is left to the circle NMS
    let circle_truck = CenterHeadConfig { rotated_nms: Some(scaled), circle_nms_radius: Some(vec![0.0, 1.0, 0.0]), ..base };
    assert_eq!(decode(circle_truck), vec![0, 1, 2]);
    // bad values name the key
    let bad = CenterHeadConfig { rotated_nms: Some(RotatedNmsConfig { scale_per_class: Some(vec![1.0]), ..RotatedNmsConfig::default() }), ..small() };
    assert!(bad.validate(3).unwrap_err().to_string().contains("center_head.rotated_nms.scale_per_class"));
}
