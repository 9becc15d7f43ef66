//! Safe ops: parity with PyTorch, finite differences, and one regression test per candle trap.

use bevcon_layers::ops;
use candle_core::{DType, Device, Tensor, Var};

use crate::common::*;

#[test]
fn layer_norm_matches_torch_with_nonzero_gradients() {
    let fx = Fx::load("ops.safetensors");
    let (out, g) = grads_of(&[fx.t("ln_x"), fx.t("ln_w"), fx.t("ln_b")], &fx.t("ln_gout"), |t| ops::layer_norm(&t[0], Some(&t[1]), Some(&t[2]), 1e-5).unwrap());
    assert_close(&out, &fx.t("ln_y"), 1e-5, 1e-5, "ln y");
    for (i, k) in ["ln_gx", "ln_gw", "ln_gb"].iter().enumerate() {
        let gi = g[i].as_ref().expect("layer norm lost a gradient (candle trap)");
        assert!(scalar(&gi.abs().unwrap()) > 0.0);
        assert_close(gi, &fx.t(k), 1e-5, 1e-4, k);
    }
}

#[test]
fn layer_norm_gradients_equal_finite_differences() {
    let x = prand(&[2, 3, 6], 1, -1.0, 1.0);
    let w = prand(&[6], 2, 0.5, 1.5);
    let b = prand(&[6], 3, -0.5, 0.5);
    let go = prand(&[2, 3, 6], 4, -1.0, 1.0);
    fd_check(&[x, w, b], &[true, true, true], |t| ops::layer_norm(&t[0], Some(&t[1]), Some(&t[2]), 1e-5).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-6, 100);
}

#[test]
fn softmax_matches_torch_and_finite_differences() {
    let fx = Fx::load("ops.safetensors");
    let (out, g) = grads_of(&[fx.t("sm_x")], &fx.t("sm_gout"), |t| ops::softmax(&t[0], 1).unwrap());
    assert_close(&out, &fx.t("sm_y"), 1e-6, 1e-5, "softmax y");
    assert_close(g[0].as_ref().expect("softmax lost its gradient"), &fx.t("sm_gx"), 1e-6, 1e-4, "softmax gx");
    let x = prand(&[3, 5], 5, -3.0, 3.0);
    let go = prand(&[3, 5], 6, -1.0, 1.0);
    fd_check(&[x.clone()], &[true], |t| ops::softmax(&t[0], 1).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-6, 100);
    fd_check(&[x], &[true], |t| ops::log_softmax(&t[0], 0).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-6, 100);
}

#[test]
fn bilinear_upsample_matches_torch_interpolate_both_align_modes() {
    let fx = Fx::load("ops.safetensors");
    for t in ["t", "f"] {
        let ac = t == "t";
        let x = fx.t(&format!("bil{t}_x"));
        let (out, g) = grads_of(&[x.clone()], &fx.t(&format!("bil{t}_gout")), |v| ops::upsample_bilinear(&v[0], 11, 16, ac).unwrap());
        assert_close(&out, &fx.t(&format!("bil{t}_y")), 1e-5, 1e-5, "bilinear size");
        assert_close(g[0].as_ref().unwrap(), &fx.t(&format!("bil{t}_gx")), 1e-5, 1e-4, "bilinear size grad");
        let (out, g) = grads_of(&[x], &fx.t(&format!("bil4{t}_gout")), |v| ops::upsample_bilinear(&v[0], 20, 28, ac).unwrap());
        assert_close(&out, &fx.t(&format!("bil4{t}_y")), 1e-5, 1e-5, "bilinear x4");
        assert_close(g[0].as_ref().unwrap(), &fx.t(&format!("bil4{t}_gx")), 1e-5, 1e-4, "bilinear x4 grad");
    }
}

#[test]
fn nearest_upsample_matches_torch_for_non_integer_sizes() {
    let fx = Fx::load("ops.safetensors");
    let (out, g) = grads_of(&[fx.t("nn_x")], &fx.t("nn_gout"), |v| ops::upsample_nearest(&v[0], 9, 15).unwrap());
    assert_close(&out, &fx.t("nn_y"), 0.0, 0.0, "nearest");
    assert_close(g[0].as_ref().unwrap(), &fx.t("nn_gx"), 1e-5, 1e-5, "nearest grad");
}

/// candle.md: upsample_nearest2d backward overwrites the accumulated gradient (4 instead of 7).
#[test]
fn upsample_feeding_two_branches_accumulates_gradient_seven_not_four() {
    let x = Var::from_tensor(&Tensor::ones((1, 1, 3, 5), DType::F32, &Device::Cpu).unwrap()).unwrap();
    for mode in ["nearest", "nearest_gather", "bilinear"] {
        let up = match mode {
            "nearest" => ops::upsample_nearest(x.as_tensor(), 6, 10).unwrap(),
            "nearest_gather" => ops::upsample_nearest(x.as_tensor(), 7, 9).unwrap(),
            _ => ops::upsample_bilinear(x.as_tensor(), 6, 10, true).unwrap(),
        };
        let loss = (up.sum_all().unwrap() + (x.as_tensor() * 3.0).unwrap().sum_all().unwrap()).unwrap();
        let g = loss.backward().unwrap();
        let g = g.get(x.as_tensor()).unwrap();
        // each input cell receives its upsampled count plus 3
        let total = scalar(g);
        let expect = match mode {
            "nearest" | "bilinear" => 60.0 + 45.0,
            _ => 63.0 + 45.0,
        };
        assert!((total - expect).abs() < 1e-3, "{mode}: total grad {total} != {expect}");
        if mode == "nearest" {
            let v: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|&e| (e - 7.0).abs() < 1e-6), "{v:?}");
        }
    }
}

#[test]
fn bilinear_upsample_gradients_equal_finite_differences() {
    let x = prand(&[1, 2, 3, 4], 7, -1.0, 1.0);
    let go = prand(&[1, 2, 7, 5], 8, -1.0, 1.0);
    for ac in [true, false] {
        fd_check(&[x.clone()], &[true], |t| ops::upsample_bilinear(&t[0], 7, 5, ac).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-7, 100);
    }
}

/// candle.md: max_pool2d backward only when kernel == stride; ResNet needs 3x3/2 pad 1.
#[test]
fn max_pool_3x3_stride2_matches_torch_forward_and_backward() {
    let fx = Fx::load("ops.safetensors");
    for k in ["a", "b", "t"] {
        let (out, g) = grads_of(&[fx.t(&format!("mp{k}_x"))], &fx.t(&format!("mp{k}_gout")), |v| ops::max_pool2d(&v[0], 3, 2, 1).unwrap());
        assert_close(&out, &fx.t(&format!("mp{k}_y")), 0.0, 0.0, "maxpool");
        // "t": ReLU'd input with ties; PyTorch routes to the first maximum, as we do.
        assert_close(g[0].as_ref().unwrap(), &fx.t(&format!("mp{k}_gx")), 1e-6, 1e-6, "maxpool grad");
    }
}

#[test]
fn max_pool_gradients_equal_finite_differences() {
    let x = prand(&[1, 2, 7, 6], 9, -1.0, 1.0);
    let go = prand(&[1, 2, 4, 3], 10, -1.0, 1.0);
    fd_check(&[x], &[true], |t| ops::max_pool2d(&t[0], 3, 2, 1).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-7, 100);
}

/// candle.md: stride-2 conv2d backward fails when H and W have different parity.
#[test]
fn stride2_conv_backward_works_for_mixed_parity_sizes_and_matches_torch() {
    let fx = Fx::load("ops.safetensors");
    for (k, p) in [("a", 1), ("b", 1), ("c", 3), ("d", 0)] {
        let ins = [fx.t(&format!("cv{k}_x")), fx.t(&format!("cv{k}_w")), fx.t(&format!("cv{k}_b"))];
        let (out, g) = grads_of(&ins, &fx.t(&format!("cv{k}_gout")), |v| ops::conv2d(&v[0], &v[1], Some(&v[2]), 2, p, 1, 1).unwrap());
        assert_close(&out, &fx.t(&format!("cv{k}_y")), 1e-5, 1e-5, "conv y");
        assert_close(g[0].as_ref().unwrap(), &fx.t(&format!("cv{k}_gx")), 1e-5, 1e-5, "conv gx");
        assert_close(g[1].as_ref().unwrap(), &fx.t(&format!("cv{k}_gw")), 1e-4, 1e-5, "conv gw");
        assert_close(g[2].as_ref().unwrap(), &fx.t(&format!("cv{k}_gb")), 1e-4, 1e-5, "conv gb");
    }
}

#[test]
fn stride2_conv_gradients_equal_finite_differences() {
    let x = prand(&[1, 2, 7, 6], 11, -1.0, 1.0);
    let w = prand(&[3, 2, 3, 3], 12, -1.0, 1.0);
    let go = prand(&[1, 3, 4, 3], 13, -1.0, 1.0);
    fd_check(&[x, w], &[true, true], |t| ops::conv2d(&t[0], &t[1], None, 2, 1, 1, 1).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-7, 60);
}

#[test]
fn forward_shape_errors_name_the_expected_shape() {
    let x = Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
    let e = ops::max_pool2d(&x, 3, 2, 1).unwrap_err().to_string();
    assert!(e.contains("(N, C, H, W)"), "{e}");
    let w = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
    let e = ops::layer_norm(&Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap(), Some(&w), None, 1e-5).unwrap_err().to_string();
    assert!(e.contains("(3)"), "{e}");
}

/// Grouped convs (any parity) keep exact gradients.
#[test]
fn grouped_conv_gradients_equal_finite_differences() {
    let x = prand(&[1, 4, 6, 5], 14, -1.0, 1.0);
    let w = prand(&[6, 2, 3, 3], 15, -1.0, 1.0);
    let b = prand(&[6], 16, -1.0, 1.0);
    for stride in [1, 2] {
        let go = if stride == 1 { prand(&[1, 6, 6, 5], 17, -1.0, 1.0) } else { prand(&[1, 6, 3, 3], 17, -1.0, 1.0) };
        fd_check(&[x.clone(), w.clone(), b.clone()], &[true, true, true], |t| ops::conv2d(&t[0], &t[1], Some(&t[2]), stride, 1, 1, 2).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-7, 60);
    }
    // forward equals two separate convs
    let y = ops::conv2d(&x, &w, None, 1, 1, 1, 2).unwrap();
    let y0 = ops::conv2d(&x.narrow(1, 0, 2).unwrap(), &w.narrow(0, 0, 3).unwrap(), None, 1, 1, 1, 1).unwrap();
    assert_close(&y.narrow(1, 0, 3).unwrap(), &y0, 1e-12, 0.0, "group 0");
}

#[test]
fn nearest_upsample_gradients_equal_finite_differences() {
    let x = prand(&[1, 2, 3, 4], 18, -1.0, 1.0);
    for (oh, ow) in [(6, 8), (5, 7)] {
        let go = prand(&[1, 2, oh, ow], 19, -1.0, 1.0);
        fd_check(&[x.clone()], &[true], |t| ops::upsample_nearest(&t[0], oh, ow).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-6, 1e-7, 100);
    }
}
