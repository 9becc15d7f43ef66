//! The contrastive pair: a box projected with either view's matrices lands on the same object
//! in that view's augmented image (shared and independent BEV augmentation), the composed
//! matrix equals the image augmentation applied to the un-augmented projection, and 2D boxes.

use bevcon_data::geometry::project;
use bevcon_data::pipeline::augment::apply_pixel;
use bevcon_data::pipeline::image::warp_rgb8;
use bevcon_data::pipeline::*;
use bevcon_data::testkit::{TinyObject, TinyWorld};
use bevcon_data::NuScenes;
use glam::{DMat3, DMat4, DVec2, DVec3, DVec4};

/// A world with cars all around the ego, so every camera sees some.
fn ring_world() -> TinyWorld {
    let mut objects = Vec::new();
    for i in 0..16 {
        let a = i as f64 / 16.0 * std::f64::consts::TAU + 0.1;
        let r = 9.0 + (i % 4) as f64 * 3.0;
        objects.push(TinyObject {
            category: if i % 3 == 0 { "human.pedestrian.adult" } else { "vehicle.car" },
            attribute: "",
            start: [r * a.cos(), r * a.sin(), 0.9],
            velocity: [(i % 5) as f64 - 2.0, 0.5],
            size: [1.9, 4.4, 1.7],
            yaw: a,
            num_lidar_pts: 10,
        });
    }
    TinyWorld { image_size: (400, 225), objects, ..Default::default() }
}

fn open(dir: &std::path::Path) -> NuScenes {
    ring_world().write(dir, "v1.0-mini").unwrap();
    NuScenes::open(dir, "v1.0-mini").unwrap()
}

fn id_colour(i: usize) -> [u8; 3] {
    // Well-separated colours, none black.
    [40 + (i as u8 % 4) * 60, 40 + ((i as u8 / 4) % 4) * 60, 255 - (i as u8) * 12]
}

/// Per camera: an image with a disc of each object's colour around its projected centre
/// (farther objects painted first), and the objects whose centre pixel kept their own colour.
fn id_images(nusc: &NuScenes, index: usize) -> (Vec<RgbImage8>, Vec<Vec<usize>>) {
    let s = &nusc.samples[index];
    let boxes = pair::gt_boxes(nusc, index).unwrap();
    let mut images = Vec::new();
    let mut visible = Vec::new();
    for cam in &s.cameras {
        let m = cam.bev_to_image(&s.bev_to_global());
        let mut proj: Vec<(usize, DVec2, f64)> = boxes
            .iter()
            .enumerate()
            .filter_map(|(i, b)| {
                let q = m * b.bev.center.extend(1.0);
                (q.z > 1.0).then(|| (i, DVec2::new(q.x / q.z, q.y / q.z), q.z))
            })
            .collect();
        proj.sort_by(|a, b| b.2.total_cmp(&a.2));
        let mut img = RgbImage8::new(cam.width, cam.height);
        for &(i, p, _) in &proj {
            for y in 0..cam.height {
                for x in 0..cam.width {
                    if (DVec2::new(x as f64 + 0.5, y as f64 + 0.5) - p).length() < 12.0 {
                        img.put(x, y, id_colour(i));
                    }
                }
            }
        }
        let vis = proj
            .iter()
            .filter(|(i, p, _)| {
                p.x > 0.0 && p.y > 0.0 && p.x < cam.width as f64 && p.y < cam.height as f64
                    && img.get(p.x as u32, p.y as u32) == id_colour(*i)
            })
            .map(|(i, _, _)| *i)
            .collect();
        images.push(img);
        visible.push(vis);
    }
    (images, visible)
}

fn pair_config(shared: bool) -> PipelineConfig {
    let mut c = PipelineConfig { pair: true, ..Default::default() };
    c.image.final_size = [352, 128];
    c.image.rotate_deg = [-15.0, 15.0]; // wider than BEVDet's to stress the folding
    c.bev.shared = shared;
    c
}

/// Checks every visible object in every camera of every view; returns (checked, views with a
/// flipped camera, views with a mirrored BEV).
fn check_pair_property(shared: bool) -> (usize, usize, usize) {
    let dir = tempfile::tempdir().unwrap();
    let nusc = open(dir.path());
    let cfg = pair_config(shared);
    let (mut checked, mut flipped, mut mirrored, mut cross_mismatch, mut bev_differs) = (0, 0, 0, 0, 0);
    for epoch in 0..3u64 {
        for index in 0..nusc.samples.len() {
            let plan = plan_sample(&nusc, index, &cfg, AugKey { seed: 42, epoch, sample: index as u64 }).unwrap();
            assert_eq!(plan.views.len(), 2);
            let (images, visible) = id_images(&nusc, index);
            let (v0, v1) = (&plan.views[0], &plan.views[1]);
            if shared {
                assert_eq!(v0.rig.bev_aug, v1.rig.bev_aug);
                assert_eq!(v0.boxes, v1.boxes, "shared BEV augmentation: same boxes in both views");
            } else if v0.rig.bev_aug != v1.rig.bev_aug {
                bev_differs += 1;
            }
            let mut augmented: Vec<Vec<RgbImage8>> = Vec::new();
            for view in &plan.views {
                mirrored += (view.rig.bev_aug.flip_x ^ view.rig.bev_aug.flip_y) as usize;
                flipped += view.rig.cameras.iter().any(|c| c.img_aug_params.flip) as usize;
                augmented.push(
                    view.rig.cameras.iter().zip(&images).map(|(c, img)| warp_rgb8(img, &c.img_aug, c.image_size).unwrap()).collect(),
                );
            }
            for (v, view) in plan.views.iter().enumerate() {
                for (c, cam) in view.rig.cameras.iter().enumerate() {
                    let out = &augmented[v][c];
                    for &i in &visible[c] {
                        let (p, d) = cam.project(view.boxes[i].bev.center);
                        assert!(d > 1.0);
                        let inside = p.x > 2.0 && p.y > 2.0 && p.x < out.width as f64 - 2.0 && p.y < out.height as f64 - 2.0;
                        if !inside {
                            continue;
                        }
                        assert_eq!(
                            out.get(p.x as u32, p.y as u32),
                            id_colour(i),
                            "epoch {epoch} sample {index} view {v} {}: object {i} at {p}",
                            cam.channel()
                        );
                        checked += 1;
                        // The other view's matrices on this view's image: usually another place.
                        let other = &plan.views[1 - v];
                        let (q, _) = other.rig.cameras[c].project(other.boxes[i].bev.center);
                        if (q - p).length() > 3.0 {
                            cross_mismatch += 1;
                        }
                    }
                }
            }
        }
    }
    assert!(cross_mismatch > checked / 2, "the two views must differ: {cross_mismatch} of {checked}");
    if !shared {
        assert!(bev_differs > 0, "independent BEV augmentation never differed");
    }
    (checked, flipped, mirrored)
}

#[test]
fn pair_boxes_land_on_their_objects_in_both_views_shared_bev() {
    let (checked, flipped, mirrored) = check_pair_property(true);
    assert!(checked > 100, "only {checked} checks");
    assert!(flipped > 5 && mirrored > 5, "coverage: {flipped} flipped, {mirrored} mirrored views");
}

#[test]
fn pair_boxes_land_on_their_objects_in_both_views_independent_bev() {
    let (checked, flipped, mirrored) = check_pair_property(false);
    assert!(checked > 100, "only {checked} checks");
    assert!(flipped > 5 && mirrored > 5, "coverage: {flipped} flipped, {mirrored} mirrored views");
}

#[test]
fn composed_matrix_equals_image_augmentation_of_the_raw_projection() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = open(dir.path());
    let cfg = pair_config(false);
    for index in 0..nusc.samples.len() {
        let s = &nusc.samples[index];
        let plan = plan_sample(&nusc, index, &cfg, AugKey { seed: 1, epoch: 0, sample: index as u64 }).unwrap();
        let raw = pair::gt_boxes(&nusc, index).unwrap();
        for view in &plan.views {
            let inv_bev = view.rig.bev_aug_matrix.inverse();
            assert!(view.rig.bev_aug_matrix.abs_diff_eq(view.rig.bev_aug.matrix(), 0.0));
            for (c, cam) in view.rig.cameras.iter().enumerate() {
                let frame = &s.cameras[c];
                let raw_m: DMat4 = frame.bev_to_image(&s.bev_to_global());
                // camera_to_bev is bev_aug * the raw rigid transform.
                assert!(cam.camera_to_bev.abs_diff_eq(view.rig.bev_aug_matrix * cam.camera_to_bev_raw.matrix(), 1e-9));
                for (b, r) in view.boxes.iter().zip(&raw) {
                    assert!((b.bev.center - view.rig.bev_aug.apply_point(r.bev.center)).length() < 1e-9);
                    for p_raw in r.bev.to_nubox().corners() {
                        // The same physical point, expressed in the augmented BEV frame.
                        let p_aug = view.rig.bev_aug.apply_point(p_raw);
                        assert!((inv_bev.transform_point3(p_aug) - p_raw).length() < 1e-9);
                        let q = raw_m * DVec4::new(p_raw.x, p_raw.y, p_raw.z, 1.0);
                        if q.z <= 0.1 {
                            continue;
                        }
                        let want = apply_pixel(&cam.img_aug, DVec2::new(q.x / q.z, q.y / q.z));
                        let bevdet = cam.post_rot() * DVec2::new(q.x / q.z, q.y / q.z) + cam.post_tran();
                        assert!((bevdet - want).length() < 1e-9);
                        let (got, d) = cam.project(p_aug);
                        assert!((got - want).length() < 1e-6, "{got} vs {want}");
                        assert!((d - q.z).abs() < 1e-9, "depth is unchanged by augmentation");
                        // Also through the intrinsics directly.
                        let pc = cam.camera_to_bev_raw.inverse().transform_point(p_raw);
                        let k = apply_pixel(&cam.img_aug, project(&cam.intrinsic, pc));
                        assert!((k - want).length() < 1e-6);
                    }
                }
            }
        }
    }
}

#[test]
fn box_2d_clips_to_the_image_and_drops_tiny_or_hidden_boxes() {
    let k = DMat3::from_cols(DVec3::new(100.0, 0.0, 0.0), DVec3::new(0.0, 100.0, 0.0), DVec3::new(50.0, 50.0, 1.0));
    // Camera frame = "BEV" frame here: bev_to_image = K4.
    let m = DMat4::from_mat3(k);
    let cfg = Box2dConfig::default();
    let cube = |c: DVec3, s: f64| -> [DVec3; 8] {
        std::array::from_fn(|i| c + DVec3::new(if i & 1 == 0 { -s } else { s }, if i & 2 == 0 { -s } else { s }, if i & 4 == 0 { -s } else { s }))
    };
    // Centred cube 10 m ahead, 2 m wide: corners at depth 9 and 11.
    let r = box_2d(&cube(DVec3::new(0.0, 0.0, 10.0), 1.0), &m, [100, 100], &cfg).unwrap();
    assert!((r[0] - (50.0 - 100.0 / 9.0)).abs() < 1e-9 && (r[2] - (50.0 + 100.0 / 9.0)).abs() < 1e-9);
    // Straddling the left border: clipped at 0.
    let r = box_2d(&cube(DVec3::new(-5.0, 0.0, 10.0), 1.0), &m, [100, 100], &cfg).unwrap();
    assert_eq!(r[0], 0.0);
    assert!(r[2] > 0.0 && r[2] < 50.0);
    // Behind the camera, entirely outside, or tiny: dropped.
    assert_eq!(box_2d(&cube(DVec3::new(0.0, 0.0, -10.0), 1.0), &m, [100, 100], &cfg), None);
    assert_eq!(box_2d(&cube(DVec3::new(50.0, 0.0, 10.0), 1.0), &m, [100, 100], &cfg), None);
    assert_eq!(box_2d(&cube(DVec3::new(0.0, 0.0, 100.0), 0.05), &m, [100, 100], &cfg), None);
    // Only the corners in front count: a box reaching behind the camera.
    let r = box_2d(&cube(DVec3::new(0.0, 0.0, 0.5), 1.0), &m, [100, 100], &cfg).unwrap();
    assert_eq!(r, [0.0, 0.0, 100.0, 100.0]);
    // Issue 22: the rectangle before clipping comes with the clipped one, so a truncated box can
    // be shrunk about its projected centre. Straddling the left border, the cube spans
    // x in [-6, -4] at depths 9..11: u from 50 - 600 / 9 to 50 - 400 / 11.
    let (clipped, full) = box_2d_full(&cube(DVec3::new(-5.0, 0.0, 10.0), 1.0), &m, [100, 100], &cfg).unwrap();
    assert_eq!(clipped[0], 0.0);
    assert!((full[0] - (50.0 - 600.0 / 9.0)).abs() < 1e-9, "{full:?}");
    assert!((full[2] - (50.0 - 400.0 / 11.0)).abs() < 1e-9 && full[2] == clipped[2], "{full:?}");
    assert_eq!(&full[1..], &clipped[1..]);
    // Wholly in view: the two are equal.
    let (c, f) = box_2d_full(&cube(DVec3::new(0.0, 0.0, 10.0), 1.0), &m, [100, 100], &cfg).unwrap();
    assert_eq!(c, f);
}

#[test]
fn view_2d_boxes_contain_the_projected_centre_in_augmented_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = open(dir.path());
    let cfg = pair_config(false);
    let mut n = 0;
    for index in 0..nusc.samples.len() {
        let plan = plan_sample(&nusc, index, &cfg, AugKey { seed: 7, epoch: 2, sample: index as u64 }).unwrap();
        for view in &plan.views {
            assert_eq!(view.boxes_2d.len(), 6);
            for (c, cam) in view.rig.cameras.iter().enumerate() {
                let [w, h] = cam.image_size;
                for t in &view.boxes_2d[c] {
                    let r = t.rect;
                    assert!(r[0] >= 0.0 && r[1] >= 0.0 && r[2] <= w as f64 && r[3] <= h as f64, "{r:?}");
                    assert!((r[2] - r[0]) * (r[3] - r[1]) >= 4.0);
                    let (p, d) = cam.project(view.boxes[t.object].bev.center);
                    if d > 0.1 && p.x > 0.0 && p.y > 0.0 && p.x < w as f64 && p.y < h as f64 {
                        assert!(p.x >= r[0] - 1e-9 && p.x <= r[2] + 1e-9 && p.y >= r[1] - 1e-9 && p.y <= r[3] + 1e-9);
                        n += 1;
                    }
                }
                // The same list as the public function computes from the view's boxes.
                let bev: Vec<_> = view.boxes.iter().map(|b| b.bev).collect();
                assert_eq!(boxes_2d(&view.rig, &bev, &cfg.boxes_2d)[c], view.boxes_2d[c]);
            }
        }
    }
    assert!(n > 50, "only {n} boxes checked");
}

#[test]
fn pair_views_draw_image_augmentation_independently_per_view_and_camera() {
    let dir = tempfile::tempdir().unwrap();
    let nusc = open(dir.path());
    let cfg = pair_config(true);
    let plan = plan_sample(&nusc, 0, &cfg, AugKey { seed: 3, epoch: 0, sample: 0 }).unwrap();
    let params = |v: usize| -> Vec<ImageAugParams> { plan.views[v].rig.cameras.iter().map(|c| c.img_aug_params).collect() };
    let (p0, p1) = (params(0), params(1));
    for c in 0..6 {
        assert_ne!(p0[c], p1[c], "camera {c}: both views drew the same image augmentation");
        for d in 0..c {
            assert_ne!(p0[c].resize, p0[d].resize, "cameras {c} and {d} share a draw");
        }
    }
    assert_ne!(plan.views[0].colors, plan.views[1].colors);
    // The same key gives the same plan; another sample index gives another one.
    assert_eq!(plan, plan_sample(&nusc, 0, &cfg, AugKey { seed: 3, epoch: 0, sample: 0 }).unwrap());
    let other = plan_sample(&nusc, 0, &cfg, AugKey { seed: 3, epoch: 1, sample: 0 }).unwrap();
    assert_ne!(plan.views[0].rig, other.views[0].rig);
    // A single view (no pair) is the pair's first view.
    let single = plan_sample(&nusc, 0, &PipelineConfig { pair: false, ..cfg.clone() }, AugKey { seed: 3, epoch: 0, sample: 0 }).unwrap();
    assert_eq!(single.views.len(), 1);
    assert_eq!(single.views[0], plan.views[0]);
}
