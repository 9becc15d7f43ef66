//! Image-augmentation matrices against hand-computed pixel maps, BEV augmentation of boxes,
//! photometric distortion, and config parsing.

use bevcon_data::boxes::BevBox;
use bevcon_data::pipeline::augment::{
    apply_pixel, draw_image_aug, hflip_matrix, rotation_matrix, scale_matrix, translation_matrix,
};
use bevcon_data::pipeline::image::{warp_normalized, warp_rgb8};
use bevcon_data::pipeline::photometric::draw_photometric;
use bevcon_data::pipeline::*;
use glam::{DMat3, DVec2, DVec3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn test_image(w: u32, h: u32) -> RgbImage8 {
    let mut img = RgbImage8::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let v = (x * 37 + y * 101) % 251;
            img.put(x, y, [v as u8, (v * 3 % 256) as u8, (x * 7 + y) as u8]);
        }
    }
    img
}

/// Warps with the identity colour map and normalisation; values on the 0..255 scale,
/// `[3, H, W]`.
fn warp_f32(src: &RgbImage8, m: &DMat3, size: [u32; 2]) -> Vec<f32> {
    let mut out = vec![0f32; 3 * size[0] as usize * size[1] as usize];
    warp_normalized(src, m, size, &ColorAffine::IDENTITY, &NormalizeConfig::identity(), &mut out).unwrap();
    out
}

fn at(out: &[f32], size: [u32; 2], x: u32, y: u32) -> [f32; 3] {
    let plane = (size[0] * size[1]) as usize;
    let i = (y * size[0] + x) as usize;
    [out[i], out[plane + i], out[2 * plane + i]]
}

fn params(src: [u32; 2], resize: f64, crop: [i64; 2], fin: [u32; 2], flip: bool, rot: f64) -> ImageAugParams {
    ImageAugParams { src_size: src, resize, crop, final_size: fin, flip, rotate_deg: rot }
}

#[test]
fn resize_by_half_averages_two_by_two_blocks() {
    let src = test_image(8, 6);
    let p = params([8, 6], 0.5, [0, 0], [4, 3], false, 0.0);
    assert_eq!(p.matrix(), scale_matrix(0.5));
    let out = warp_f32(&src, &p.matrix(), [4, 3]);
    for y in 0..3 {
        for x in 0..4 {
            let got = at(&out, [4, 3], x, y);
            for c in 0..3 {
                let want: f32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                    .iter()
                    .map(|(dx, dy)| src.get(2 * x + dx, 2 * y + dy)[c] as f32)
                    .sum::<f32>()
                    / 4.0;
                assert!((got[c] - want).abs() < 1e-3, "({x},{y}) c{c}: {} vs {want}", got[c]);
            }
        }
    }
}

#[test]
fn crop_shifts_pixels_by_the_offset_and_pads_black() {
    let src = test_image(10, 8);
    let p = params([10, 8], 1.0, [3, 2], [5, 4], false, 0.0);
    assert_eq!(p.matrix(), translation_matrix(-3.0, -2.0));
    let out = warp_rgb8(&src, &p.matrix(), [5, 4]).unwrap();
    for y in 0..4 {
        for x in 0..5 {
            assert_eq!(out.get(x, y), src.get(x + 3, y + 2));
        }
    }
    // A crop reaching past the left/top edge pads with black.
    let p = params([10, 8], 1.0, [-2, -1], [4, 4], false, 0.0);
    let out = warp_rgb8(&src, &p.matrix(), [4, 4]).unwrap();
    assert_eq!(out.get(0, 0), [0, 0, 0]);
    assert_eq!(out.get(1, 3), [0, 0, 0]);
    assert_eq!(out.get(2, 1), src.get(0, 0));
    assert_eq!(out.get(3, 3), src.get(1, 2));
}

#[test]
fn flip_mirrors_columns() {
    let src = test_image(7, 3);
    let p = params([7, 3], 1.0, [0, 0], [7, 3], true, 0.0);
    assert_eq!(p.matrix(), hflip_matrix(7.0));
    let out = warp_rgb8(&src, &p.matrix(), [7, 3]).unwrap();
    for y in 0..3 {
        for x in 0..7 {
            assert_eq!(out.get(x, y), src.get(6 - x, y));
        }
    }
    // Continuous coordinates: the left edge goes to the right edge.
    assert_eq!(apply_pixel(&p.matrix(), DVec2::new(0.0, 1.0)), DVec2::new(7.0, 1.0));
}

#[test]
fn rotation_by_90_degrees_turns_the_image_counter_clockwise() {
    let src = test_image(6, 6);
    let p = params([6, 6], 1.0, [0, 0], [6, 6], false, 90.0);
    let out = warp_rgb8(&src, &p.matrix(), [6, 6]).unwrap();
    // Counter-clockwise on screen: the right column becomes the top row.
    for y in 0..6 {
        for x in 0..6 {
            assert_eq!(out.get(x, y), src.get(5 - y, x), "({x},{y})");
        }
    }
    let m = rotation_matrix(90.0, DVec2::new(3.0, 3.0));
    let q = apply_pixel(&m, DVec2::new(6.0, 3.0));
    assert!((q - DVec2::new(3.0, 0.0)).length() < 1e-12);
}

#[test]
fn composed_matrix_equals_resize_then_crop_then_flip_then_rotate() {
    let p = params([400, 225], 0.83, [17, 29], [300, 160], true, -4.2);
    let (w, h) = (300.0, 160.0);
    let step_by_step = |u: DVec2| {
        let u = u * 0.83; // resize
        let u = u - DVec2::new(17.0, 29.0); // crop
        let u = DVec2::new(w - u.x, u.y); // flip
        let (s, c) = (-4.2f64).to_radians().sin_cos();
        let d = u - DVec2::new(w / 2.0, h / 2.0);
        DVec2::new(c * d.x + s * d.y, -s * d.x + c * d.y) + DVec2::new(w / 2.0, h / 2.0)
    };
    for u in [DVec2::new(0.0, 0.0), DVec2::new(123.4, 56.7), DVec2::new(400.0, 225.0), DVec2::new(-3.0, 300.0)] {
        let a = apply_pixel(&p.matrix(), u);
        let b = step_by_step(u);
        assert!((a - b).length() < 1e-9, "{u}: {a} vs {b}");
    }
    let hand = rotation_matrix(-4.2, DVec2::new(w / 2.0, h / 2.0))
        * hflip_matrix(w)
        * translation_matrix(-17.0, -29.0)
        * scale_matrix(0.83);
    assert!(p.matrix().abs_diff_eq(hand, 1e-12));
}

#[test]
fn train_draws_stay_in_bevdet_ranges_and_test_mode_is_fixed() {
    let cfg = ImageAugConfig { final_size: [352, 128], ..Default::default() };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut flips = 0;
    for _ in 0..200 {
        let p = draw_image_aug(&cfg, [400, 225], true, &mut rng);
        let base = 352.0 / 400.0;
        assert!(p.resize >= base - 0.06 && p.resize <= base + 0.11);
        let new_w = (400.0 * p.resize).floor() as i64;
        let new_h = (225.0 * p.resize).floor() as i64;
        assert_eq!(p.crop[1], new_h - 128, "bottom crop");
        assert!(p.crop[0] >= 0 && p.crop[0] <= (new_w - 352).max(0));
        assert!(p.rotate_deg.abs() <= 5.4);
        flips += p.flip as usize;
    }
    assert!(flips > 50 && flips < 150, "flip probability 0.5: {flips}/200");
    let t1 = draw_image_aug(&cfg, [400, 225], false, &mut rng);
    let t2 = draw_image_aug(&cfg, [400, 225], false, &mut ChaCha8Rng::seed_from_u64(99));
    assert_eq!(t1, t2);
    assert!(!t1.flip && t1.rotate_deg == 0.0 && t1.resize == 352.0 / 400.0);
    assert_eq!(t1.crop, [0, (225.0f64 * 0.88).floor() as i64 - 128]);
}

fn bbox() -> BevBox {
    BevBox {
        center: DVec3::new(10.0, 4.0, 0.8),
        wlh: DVec3::new(2.0, 4.5, 1.6),
        yaw: 0.6,
        velocity: DVec2::new(3.0, -1.0),
    }
}

#[test]
fn bev_flip_x_negates_y_yaw_and_vy() {
    let a = BevAug { flip_x: true, ..BevAug::IDENTITY };
    let b = a.apply_box(&bbox());
    assert_eq!(b.center, DVec3::new(10.0, -4.0, 0.8));
    assert!((b.yaw + 0.6).abs() < 1e-12);
    assert_eq!(b.velocity, DVec2::new(3.0, 1.0));
    assert_eq!(b.wlh, bbox().wlh);
}

#[test]
fn bev_flip_y_negates_x_and_mirrors_yaw() {
    let a = BevAug { flip_y: true, ..BevAug::IDENTITY };
    let b = a.apply_box(&bbox());
    assert_eq!(b.center, DVec3::new(-10.0, 4.0, 0.8));
    assert!((b.yaw - (std::f64::consts::PI - 0.6)).abs() < 1e-12);
    assert_eq!(b.velocity, DVec2::new(-3.0, -1.0));
}

#[test]
fn bev_rotation_and_scale_move_centre_yaw_velocity_and_size() {
    let a = BevAug { rotation: std::f64::consts::FRAC_PI_2, scale: 1.05, ..BevAug::IDENTITY };
    let b = a.apply_box(&bbox());
    assert!((b.center - DVec3::new(-4.0 * 1.05, 10.0 * 1.05, 0.8 * 1.05)).length() < 1e-12);
    assert!((b.yaw - (0.6 + std::f64::consts::FRAC_PI_2)).abs() < 1e-12);
    assert!((b.velocity - DVec2::new(1.05, 3.0 * 1.05)).length() < 1e-12);
    assert!((b.wlh - bbox().wlh * 1.05).length() < 1e-12);
    // NaN velocity stays NaN.
    let nan = BevBox { velocity: DVec2::NAN, ..bbox() };
    assert!(a.apply_box(&nan).velocity.x.is_nan());
}

#[test]
fn augmented_box_corners_are_the_augmented_corners() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..50 {
        let a = bevcon_data::pipeline::augment::draw_bev_aug(&BevAugConfig::default(), true, &mut rng);
        let b = bbox();
        let mut want: Vec<DVec3> = b.to_nubox().corners().iter().map(|c| a.apply_point(*c)).collect();
        let mut got: Vec<DVec3> = a.apply_box(&b).to_nubox().corners().to_vec();
        let key = |p: &DVec3| (p.x * 1e6).round() as i64 * 1_000_000_000 + (p.y * 1e3).round() as i64;
        want.sort_by_key(key);
        got.sort_by_key(key);
        for (g, w) in got.iter().zip(&want) {
            assert!((*g - *w).length() < 1e-9, "{a:?}: {g} vs {w}");
        }
        assert!(a.apply_box(&b).yaw > -std::f64::consts::PI && a.apply_box(&b).yaw <= std::f64::consts::PI);
    }
}

#[test]
fn photometric_at_zero_strength_is_identity() {
    let zero = PhotometricConfig {
        enabled: true,
        prob: 1.0,
        brightness_delta: 0.0,
        contrast_range: [1.0, 1.0],
        saturation_range: [1.0, 1.0],
        hue_delta: 0.0,
        channel_swap_prob: 0.0,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..20 {
        let c = draw_photometric(&zero, true, &mut rng);
        for px in [[0.0, 0.0, 0.0], [255.0, 128.0, 3.0], [17.0, 200.0, 99.0]] {
            let out = c.apply(px);
            for k in 0..3 {
                assert!((out[k] - px[k]).abs() < 1e-3, "{c:?} {px:?} -> {out:?}");
            }
        }
    }
    // Not training: exactly the identity even with the default strengths.
    assert!(draw_photometric(&PhotometricConfig::default(), false, &mut rng).is_identity());
}

#[test]
fn photometric_keeps_values_in_range_and_changes_colours() {
    let strong = PhotometricConfig { prob: 1.0, brightness_delta: 100.0, contrast_range: [0.2, 2.5], ..Default::default() };
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut changed = 0;
    for _ in 0..100 {
        let c = draw_photometric(&strong, true, &mut rng);
        for px in [[0.0, 0.0, 0.0], [255.0, 255.0, 255.0], [250.0, 10.0, 128.0]] {
            let out = c.apply(px);
            assert!(out.iter().all(|v| (0.0..=255.0).contains(v)), "{out:?}");
            if (out[0] - px[0]).abs() > 1.0 {
                changed += 1;
            }
        }
    }
    assert!(changed > 100);
    // Hue rotation and saturation keep grey grey.
    let g = ColorAffine::hue(33.0).then_after(&ColorAffine::saturation(1.4)).apply([90.0, 90.0, 90.0]);
    assert!(g.iter().all(|v| (v - 90.0).abs() < 1e-3), "{g:?}");
    // A +120 degree hue turn sends red to green.
    let r = ColorAffine::hue(120.0).apply([200.0, 0.0, 0.0]);
    assert!((r[1] - 200.0).abs() < 1e-2 && r[0].abs() < 1e-2 && r[2].abs() < 1e-2, "{r:?}");
}

#[test]
fn unknown_config_key_is_an_error_naming_it() {
    let e = PipelineConfig::from_json(r#"{"image": {"final_size": [352, 128], "fliip_prob": 0.5}}"#).unwrap_err();
    assert!(e.to_string().contains("fliip_prob"), "{e}");
    let e = LoaderConfig::from_json(r#"{"batch": 4}"#).unwrap_err();
    assert!(e.to_string().contains("batch"), "{e}");
    let e = PipelineConfig::from_json(r#"{"bev": {"flip_x_prob": 1.5}}"#).unwrap_err();
    assert!(e.to_string().contains("bev.flip_x_prob"), "{e}");
    let ok = PipelineConfig::from_json(r#"{"pair": true, "bev": {"shared": false}}"#).unwrap();
    assert!(ok.pair && !ok.bev.shared && ok.image == ImageAugConfig::default());
}

#[test]
fn defaults_are_bevdet_ranges() {
    let c = PipelineConfig::default();
    assert_eq!(c.image.final_size, [704, 256]);
    assert_eq!(c.image.resize_range, [-0.06, 0.11]);
    assert_eq!(c.image.rotate_deg, [-5.4, 5.4]);
    assert_eq!(c.image.flip_prob, 0.5);
    assert_eq!(c.bev.rotate_deg, [-22.5, 22.5]);
    assert_eq!(c.bev.scale, [0.95, 1.05]);
    assert!(c.bev.shared && c.train && !c.pair);
    assert_eq!(c.boxes_2d, Box2dConfig { min_depth: 0.1, min_area: 4.0 });
}
