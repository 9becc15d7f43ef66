//! RoI Align (torchvision parity) and rotated RoI Align (independent naive reference, angle 0 /
//! 90 degree identities, finite differences).

use bevcon_layers::roi_align::{roi_align, roi_align_composed, roi_align_rotated, roi_align_rotated_composed, RoiAlignConfig};
use candle_core::{DType, Device, Tensor};

use crate::common::*;

fn cfg_of(t: &Tensor, out: (usize, usize)) -> RoiAlignConfig {
    let v: Vec<f32> = t.to_vec1().unwrap();
    RoiAlignConfig { output_size: out, aligned: v[0] > 0.5, sampling_ratio: v[1] as i32, spatial_scale: v[2] as f64, clockwise: v.get(3).is_some_and(|&c| c > 0.5) }
}

#[test]
fn roi_align_matches_torchvision_aligned_and_not_fixed_and_adaptive_grid() {
    let fx = Fx::load("roi.safetensors");
    for k in 0..8 {
        let cfg = cfg_of(&fx.t(&format!("ra{k}_cfg")), (3, 2));
        let rois = fx.t(&format!("ra{k}_rois"));
        for composed in [false, true] {
            let (out, g) = grads_of(&[fx.t("ra_x")], &fx.t(&format!("ra{k}_gout")), |v| if composed { roi_align_composed(&v[0], &rois, &cfg).unwrap() } else { roi_align(&v[0], &rois, &cfg).unwrap() });
            assert_close(&out, &fx.t(&format!("ra{k}_y")), 1e-5, 1e-5, &format!("roi_align {k} {cfg:?} composed={composed}"));
            assert_close(g[0].as_ref().unwrap(), &fx.t(&format!("ra{k}_gx")), 1e-5, 1e-5, &format!("roi_align grad {k} composed={composed}"));
        }
    }
}

#[test]
fn rotated_roi_align_matches_independent_naive_reference() {
    let fx = Fx::load("roi.safetensors");
    for k in 0..4 {
        let cfg = cfg_of(&fx.t(&format!("rr{k}_cfg")), (3, 3));
        let a = roi_align_rotated(&fx.f64("rr_x"), &fx.f64(&format!("rr{k}_rois")), &cfg).unwrap();
        let b = roi_align_rotated_composed(&fx.f64("rr_x"), &fx.f64(&format!("rr{k}_rois")), &cfg).unwrap();
        assert_close(&a, &fx.t(&format!("rr{k}_y")), 1e-5, 1e-5, &format!("rotated fused {k} {cfg:?}"));
        assert_close(&b, &fx.t(&format!("rr{k}_y")), 1e-5, 1e-5, &format!("rotated composed {k} {cfg:?}"));
    }
}

#[test]
fn fused_cpu_roi_align_agrees_with_composed_path_values_and_gradients() {
    let x = prand(&[2, 5, 11, 13], 45, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    let aa = Tensor::from_vec(vec![0f32, 1.2, 0.4, 7.9, 6.3, 1.0, -1.5, 2.2, 4.1, 12.7, 1.0, 9.0, 8.0, 14.0, 12.5, 0.0, 3.3, 3.3, 3.4, 3.35], (4, 5), &Device::Cpu).unwrap();
    let rr = Tensor::from_vec(vec![0f32, 5.0, 4.0, 6.0, 3.0, 0.3, 1.0, 2.0, 9.0, 7.5, 2.5, -2.0, 1.0, 12.0, 1.0, 4.0, 4.0, 3.1, 0.0, 6.0, 5.0, 0.2, 0.1, 1.0], (4, 6), &Device::Cpu).unwrap();
    let go = prand(&[4, 5, 3, 4], 46, -1.0, 1.0).to_dtype(DType::F32).unwrap();
    for (aligned, sr) in [(true, 2), (false, -1), (true, -1), (false, 3)] {
        let cfg = RoiAlignConfig { output_size: (3, 4), spatial_scale: 0.8, sampling_ratio: sr, aligned, clockwise: !aligned };
        let (a, ga) = grads_of(&[x.clone()], &go, |v| roi_align(&v[0], &aa, &cfg).unwrap());
        let (b, gb) = grads_of(&[x.clone()], &go, |v| roi_align_composed(&v[0], &aa, &cfg).unwrap());
        assert_close(&a, &b, 1e-5, 1e-5, "axis-aligned fused vs composed");
        assert_close(ga[0].as_ref().unwrap(), gb[0].as_ref().unwrap(), 1e-5, 1e-5, "axis-aligned grads");
        let (a, ga) = grads_of(&[x.clone()], &go, |v| roi_align_rotated(&v[0], &rr, &cfg).unwrap());
        let (b, gb) = grads_of(&[x.clone()], &go, |v| roi_align_rotated_composed(&v[0], &rr, &cfg).unwrap());
        assert_close(&a, &b, 1e-5, 1e-5, "rotated fused vs composed");
        assert_close(ga[0].as_ref().unwrap(), gb[0].as_ref().unwrap(), 1e-5, 1e-5, "rotated grads");
    }
}

#[test]
fn rotated_roi_align_at_angle_zero_equals_axis_aligned() {
    let x = prand(&[2, 3, 8, 9], 41, -1.0, 1.0);
    let rot = Tensor::from_vec(vec![0.0, 4.0, 3.5, 5.0, 3.0, 0.0, 1.0, 2.0, 6.0, 3.3, 4.1, 0.0], (2, 6), &Device::Cpu).unwrap();
    let aa = Tensor::from_vec(vec![0.0, 1.5, 2.0, 6.5, 5.0, 1.0, 0.35, 3.95, 3.65, 8.05], (2, 5), &Device::Cpu).unwrap();
    for (aligned, sr) in [(true, 2), (false, 2), (true, -1), (false, -1)] {
        let cfg = RoiAlignConfig { output_size: (3, 4), spatial_scale: 1.0, sampling_ratio: sr, aligned, clockwise: false };
        let a = roi_align_rotated(&x, &rot, &cfg).unwrap();
        let b = roi_align(&x, &aa, &cfg).unwrap();
        assert_close(&a, &b, 1e-12, 0.0, "angle 0 vs axis aligned");
    }
}

#[test]
fn rotated_roi_align_at_90_degrees_equals_transposed_axis_aligned_box() {
    let x = prand(&[1, 2, 10, 10], 42, -1.0, 1.0);
    let (cx, cy, w, h) = (4.5, 5.0, 6.0, 3.0);
    let rot = Tensor::from_vec(vec![0.0, cx, cy, w, h, std::f64::consts::FRAC_PI_2], (1, 6), &Device::Cpu).unwrap();
    // the rotated box covers x-extent h and y-extent w
    let aa = Tensor::from_vec(vec![0.0, cx - h / 2.0, cy - w / 2.0, cx + h / 2.0, cy + w / 2.0], (1, 5), &Device::Cpu).unwrap();
    let cfg = RoiAlignConfig { output_size: (4, 4), spatial_scale: 1.0, sampling_ratio: 2, aligned: true, clockwise: false };
    let a = roi_align_rotated(&x, &rot, &cfg).unwrap(); // (1, 2, 4, 4)
    let b = roi_align(&x, &aa, &cfg).unwrap();
    // out_rot[i, j] = out_aa[j, P - 1 - i]
    let b_t = b.contiguous().unwrap().flip(&[3]).unwrap().transpose(2, 3).unwrap();
    assert_close(&a, &b_t.contiguous().unwrap(), 1e-9, 0.0, "90 degrees");
}

#[test]
fn roi_align_gradients_equal_finite_differences_in_features_and_boxes() {
    let x = prand(&[1, 2, 6, 7], 43, -1.0, 1.0);
    let rois = Tensor::from_vec(vec![0.0, 1.31, 0.73, 4.64, 3.92, 0.0, -0.83, 3.21, 2.47, 6.61], (2, 5), &Device::Cpu).unwrap();
    let go = prand(&[2, 2, 2, 2], 44, -1.0, 1.0);
    for aligned in [true, false] {
        let cfg = RoiAlignConfig { output_size: (2, 2), spatial_scale: 1.0, sampling_ratio: 2, aligned, clockwise: false };
        fd_check(&[x.clone(), rois.clone()], &[true, true], |t| roi_align(&t[0], &t[1], &cfg).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 100);
    }
    // fused kernel (boxes constant): gradient w.r.t. the features
    let cfg = RoiAlignConfig { output_size: (2, 2), spatial_scale: 1.0, sampling_ratio: -1, aligned: true, clockwise: false };
    fd_check(&[x.clone()], &[true], |t| roi_align(&t[0], &rois, &cfg).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 100);
    let rr = Tensor::from_vec(vec![0.0, 3.1, 2.7, 3.6, 2.2, 0.4, 0.0, 5.2, 4.1, 2.4, 3.0, -2.1], (2, 6), &Device::Cpu).unwrap();
    fd_check(&[x.clone()], &[true], |t| roi_align_rotated(&t[0], &rr, &cfg).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 100);
    for cw in [false, true] {
        let cfg = RoiAlignConfig { output_size: (2, 2), spatial_scale: 0.9, sampling_ratio: 2, aligned: true, clockwise: cw };
        fd_check(&[x.clone(), rr.clone()], &[true, true], |t| roi_align_rotated(&t[0], &t[1], &cfg).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 100);
    }
}

#[test]
fn roi_align_with_no_boxes_returns_empty_and_bad_batch_index_errors() {
    let x = Tensor::zeros((1, 2, 4, 4), DType::F32, &Device::Cpu).unwrap();
    let r = Tensor::zeros((0, 5), DType::F32, &Device::Cpu).unwrap();
    assert_eq!(roi_align(&x, &r, &RoiAlignConfig::default()).unwrap().dims(), &[0, 2, 7, 7]);
    let r = Tensor::from_vec(vec![3f32, 0.0, 0.0, 1.0, 1.0], (1, 5), &Device::Cpu).unwrap();
    assert!(roi_align(&x, &r, &RoiAlignConfig::default()).is_err());
}
