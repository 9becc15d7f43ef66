//! grid_sample and multi-scale deformable attention: parity with PyTorch and finite differences.

use bevcon_layers::deform_attn::{ms_deform_attn, ms_deform_attn_composed};
use bevcon_layers::sampling::{grid_sample, grid_sample_composed};
use candle_core::{Device, Tensor};

use crate::common::*;

#[test]
fn grid_sample_matches_torch_values_and_gradients_both_align_modes() {
    let fx = Fx::load("sampling.safetensors");
    for t in ["t", "f"] {
        let ac = t == "t";
        let ins = [fx.t(&format!("gs{t}_x")), fx.t(&format!("gs{t}_grid"))];
        for composed in [false, true] {
            let (out, g) = grads_of(&ins, &fx.t(&format!("gs{t}_gout")), |v| if composed { grid_sample_composed(&v[0], &v[1], ac).unwrap() } else { grid_sample(&v[0], &v[1], ac).unwrap() });
            assert_close(&out, &fx.t(&format!("gs{t}_y")), 1e-5, 1e-5, &format!("grid_sample y composed={composed}"));
            assert_close(g[0].as_ref().unwrap(), &fx.t(&format!("gs{t}_gx")), 1e-5, 1e-5, &format!("grid_sample d input composed={composed}"));
            assert_close(g[1].as_ref().unwrap(), &fx.t(&format!("gs{t}_ggrid")), 1e-4, 1e-5, &format!("grid_sample d grid composed={composed}"));
        }
    }
}

#[test]
fn grid_sample_fused_cpu_kernel_agrees_with_composed_path() {
    // N = 1 takes the per-channel backward, N = 64 (>= the rayon threads) the per-image one.
    for (n, ac) in [(1usize, true), (2, false), (64, true), (64, false)] {
        let x = prand(&[n, 3, 6, 9], 23, -1.0, 1.0).to_dtype(candle_core::DType::F32).unwrap();
        let grid = prand(&[n, 5, 7, 2], 24, -1.2, 1.2).to_dtype(candle_core::DType::F32).unwrap();
        let go = prand(&[n, 3, 5, 7], 25, -1.0, 1.0).to_dtype(candle_core::DType::F32).unwrap();
        let (a, ga) = grads_of(&[x.clone(), grid.clone()], &go, |v| grid_sample(&v[0], &v[1], ac).unwrap());
        let (b, gb) = grads_of(&[x.clone(), grid.clone()], &go, |v| grid_sample_composed(&v[0], &v[1], ac).unwrap());
        assert_close(&a, &b, 1e-6, 1e-6, "fused vs composed");
        assert_close(ga[0].as_ref().unwrap(), gb[0].as_ref().unwrap(), 1e-5, 1e-5, "d input");
        assert_close(ga[1].as_ref().unwrap(), gb[1].as_ref().unwrap(), 1e-4, 1e-5, "d grid");
    }
}

/// Sampling points at / near cell borders, near the map border and far outside.
fn border_grid() -> Tensor {
    // pixel coords for a 4x5 map (align_corners=true: x_pix = (g+1)/2 * (W-1))
    let px: [(f64, f64); 12] = [
        (0.3, 0.2), (1.001, 2.5), (0.999, 1.2), (3.7, 2.999), (3.999, 0.5), (4.2, 1.5),
        (-0.3, 1.0001), (-0.9, -0.4), (-1.5, 2.0), (2.5, 3.3), (9.0, -9.0), (2.0001, 1.9999),
    ];
    let mut v = Vec::new();
    for (x, y) in px {
        v.push(x / 4.0 * 2.0 - 1.0);
        v.push(y / 3.0 * 2.0 - 1.0);
    }
    Tensor::from_vec(v, (1, 3, 4, 2), &Device::Cpu).unwrap()
}

#[test]
fn grid_sample_gradients_equal_finite_differences_near_borders_and_outside() {
    let x = prand(&[1, 2, 4, 5], 21, -1.0, 1.0);
    let grid = border_grid();
    for ac in [true, false] {
        let go = prand(&[1, 2, 3, 4], 22, -1.0, 1.0);
        fd_check(&[x.clone(), grid.clone()], &[true, true], |t| grid_sample(&t[0], &t[1], ac).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 100);
        fd_check(&[x.clone(), grid.clone()], &[true, true], |t| grid_sample_composed(&t[0], &t[1], ac).unwrap().mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 100);
    }
}

fn msda_fused(v: &[Tensor], shapes: &[(usize, usize)]) -> Tensor {
    ms_deform_attn(&v[0], shapes, &v[1], &v[2]).unwrap()
}
fn msda_composed(v: &[Tensor], shapes: &[(usize, usize)], chunk: usize) -> Tensor {
    ms_deform_attn_composed(&v[0], shapes, &v[1], &v[2], chunk).unwrap()
}

#[test]
fn deformable_attention_matches_formula_transcription_fused_and_composed() {
    let fx = Fx::load("sampling.safetensors");
    let shapes = [(3usize, 4usize), (2, 3)];
    let ins = [fx.t("msda_value"), fx.t("msda_loc"), fx.t("msda_attn")];
    for (name, chunk) in [("fused", 0usize), ("composed", 1 << 16), ("composed chunk 7", 7)] {
        let (out, g) = grads_of(&ins, &fx.t("msda_gout"), |v| if chunk == 0 { msda_fused(v, &shapes) } else { msda_composed(v, &shapes, chunk) });
        assert_close(&out, &fx.t("msda_y"), 1e-5, 1e-5, &format!("{name} msda y"));
        assert_close(g[0].as_ref().unwrap(), &fx.t("msda_gvalue"), 1e-5, 1e-5, &format!("{name} msda d value"));
        assert_close(g[1].as_ref().unwrap(), &fx.t("msda_gloc"), 1e-4, 1e-5, &format!("{name} msda d loc"));
        assert_close(g[2].as_ref().unwrap(), &fx.t("msda_gattn"), 1e-5, 1e-5, &format!("{name} msda d attn"));
    }
}

#[test]
fn deformable_attention_fused_cpu_kernel_agrees_with_composed_path_at_every_head_width() {
    // 5: the run-time width; 8, 16, 32, 64: the compile-time widths the kernel dispatches to
    let shapes = [(5usize, 7usize), (3, 4), (1, 2)];
    let nk = 35 + 12 + 2;
    for hd in [5usize, 8, 16, 32, 64] {
        let ins = [
            prand(&[2, nk, 3, hd], 35, -1.0, 1.0).to_dtype(candle_core::DType::F32).unwrap(),
            prand(&[2, 11, 3, 3, 4, 2], 36, -0.3, 1.3).to_dtype(candle_core::DType::F32).unwrap(),
            prand(&[2, 11, 3, 3, 4], 37, 0.0, 1.0).to_dtype(candle_core::DType::F32).unwrap(),
        ];
        let go = prand(&[2, 11, 3 * hd], 38, -1.0, 1.0).to_dtype(candle_core::DType::F32).unwrap();
        let (a, ga) = grads_of(&ins, &go, |v| msda_fused(v, &shapes));
        let (b, gb) = grads_of(&ins, &go, |v| msda_composed(v, &shapes, 100));
        assert_close(&a, &b, 1e-6, 1e-6, &format!("hd {hd}: fused vs composed y"));
        for i in 0..3 {
            assert_close(ga[i].as_ref().unwrap(), gb[i].as_ref().unwrap(), 1e-5, 1e-5, &format!("hd {hd}: fused vs composed grad {i}"));
        }
    }
}

#[test]
fn deformable_attention_sampling_points_on_and_beyond_the_map_border_match_the_composed_path() {
    // locations exactly on the corner-validity borders (x = -1, x = w - 1, x = w in pixels), far
    // outside, and NaN-free; hd 8 takes the compile-time width
    let (h, w) = (3usize, 4usize);
    let px: [(f64, f64); 8] = [(-1.0, 0.5), (-1.0001, 1.0), (3.0, 2.0), (3.9999, -0.9999), (4.0, 1.0), (1.5, 3.0), (-7.0, 9.0), (0.0, 0.0)];
    let mut loc = Vec::new();
    for (x, y) in px {
        // pixel = loc * size - 0.5
        loc.push((x + 0.5) / w as f64);
        loc.push((y + 0.5) / h as f64);
    }
    let hd = 8;
    let ins = [
        prand(&[1, h * w, 1, hd], 41, -1.0, 1.0).to_dtype(candle_core::DType::F32).unwrap(),
        Tensor::from_vec(loc, (1, 2, 1, 1, 4, 2), &Device::Cpu).unwrap().to_dtype(candle_core::DType::F32).unwrap(),
        prand(&[1, 2, 1, 1, 4], 42, 0.0, 1.0).to_dtype(candle_core::DType::F32).unwrap(),
    ];
    let go = prand(&[1, 2, hd], 43, -1.0, 1.0).to_dtype(candle_core::DType::F32).unwrap();
    let (a, ga) = grads_of(&ins, &go, |v| msda_fused(v, &[(h, w)]));
    let (b, gb) = grads_of(&ins, &go, |v| msda_composed(v, &[(h, w)], 100));
    assert_close(&a, &b, 1e-6, 1e-6, "border y");
    for i in 0..3 {
        assert_close(ga[i].as_ref().unwrap(), gb[i].as_ref().unwrap(), 1e-5, 1e-5, &format!("border grad {i}"));
    }
    // a point with no corner inside contributes nothing: all-outside queries give zero
    let far = Tensor::from_vec(vec![-3.0f32, 0.5, 2.0, 0.5, 0.5, -2.0, 0.5, 5.0, -3.0, 0.5, 2.0, 0.5, 0.5, -2.0, 0.5, 5.0], (1, 2, 1, 1, 4, 2), &Device::Cpu)
        .unwrap();
    let y = ms_deform_attn(&ins[0], &[(h, w)], &far, &ins[2]).unwrap();
    assert_eq!(y.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
}

#[test]
fn deformable_attention_gradients_equal_finite_differences() {
    let shapes = [(2usize, 3usize), (3, 2)];
    let value = prand(&[1, 12, 2, 3], 31, -1.0, 1.0);
    let loc = prand(&[1, 3, 2, 2, 2, 2], 32, -0.2, 1.2);
    let attn = prand(&[1, 3, 2, 2, 2], 33, 0.0, 1.0);
    let go = prand(&[1, 3, 6], 34, -1.0, 1.0);
    let ins = [value, loc, attn];
    fd_check(&ins, &[true, true, true], |t| msda_fused(t, &shapes).mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 100);
    fd_check(&ins, &[true, true, true], |t| msda_composed(t, &shapes, 5).mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 100);
    // f64 at a compile-time head width (8)
    let ins = [prand(&[1, 12, 2, 8], 44, -1.0, 1.0), prand(&[1, 3, 2, 2, 2, 2], 45, -0.2, 1.2), prand(&[1, 3, 2, 2, 2], 46, 0.0, 1.0)];
    let go = prand(&[1, 3, 16], 47, -1.0, 1.0);
    fd_check(&ins, &[true, true, true], |t| msda_fused(t, &shapes).mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 100);
}

#[test]
fn deformable_attention_rejects_wrong_shapes_with_expected_shape() {
    let value = Tensor::zeros((1, 12, 2, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
    let loc = Tensor::zeros((1, 3, 2, 1, 2, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
    let attn = Tensor::zeros((1, 3, 2, 1, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
    let e = ms_deform_attn(&value, &[(3, 3)], &loc, &attn).unwrap_err().to_string();
    assert!(e.contains("sum h*w"), "{e}");
    let e = ms_deform_attn(&value, &[(2, 3), (3, 2)], &loc, &attn).unwrap_err().to_string();
    assert!(e.contains("sampling_locations"), "{e}");
}

/// candle's CPU index_select rejects non-contiguous sources: every op must accept strided views.
#[test]
fn ops_accept_non_contiguous_inputs_and_match_contiguous_results() {
    use bevcon_layers::ops::{upsample_bilinear, upsample_nearest};
    use bevcon_layers::roi_align::{roi_align, roi_align_composed, RoiAlignConfig};
    let base = prand(&[1, 2, 7, 5], 91, -1.0, 1.0).to_dtype(candle_core::DType::F32).unwrap();
    let x = base.transpose(2, 3).unwrap(); // (1, 2, 5, 7), strided
    let xc = x.contiguous().unwrap();
    assert!(!x.is_contiguous());
    assert_close(&upsample_nearest(&x, 9, 11).unwrap(), &upsample_nearest(&xc, 9, 11).unwrap(), 0.0, 0.0, "nearest");
    assert_close(&upsample_bilinear(&x, 9, 11, false).unwrap(), &upsample_bilinear(&xc, 9, 11, false).unwrap(), 0.0, 0.0, "bilinear");
    let grid = prand(&[1, 3, 4, 2], 92, -1.0, 1.0).to_dtype(candle_core::DType::F32).unwrap();
    assert_close(&grid_sample(&x, &grid, false).unwrap(), &grid_sample(&xc, &grid, false).unwrap(), 0.0, 0.0, "grid_sample");
    assert_close(&grid_sample_composed(&x, &grid, false).unwrap(), &grid_sample(&xc, &grid, false).unwrap(), 1e-6, 0.0, "grid_sample composed");
    let rois = Tensor::from_vec(vec![0f32, 0.5, 0.5, 4.0, 3.0], (1, 5), &Device::Cpu).unwrap();
    let cfg = RoiAlignConfig { output_size: (2, 2), ..Default::default() };
    assert_close(&roi_align(&x, &rois, &cfg).unwrap(), &roi_align(&xc, &rois, &cfg).unwrap(), 0.0, 0.0, "roi_align");
    assert_close(&roi_align_composed(&x, &rois, &cfg).unwrap(), &roi_align(&xc, &rois, &cfg).unwrap(), 1e-6, 0.0, "roi_align composed");
    let v = prand(&[1, 2, 12, 3], 93, -1.0, 1.0).to_dtype(candle_core::DType::F32).unwrap().transpose(1, 2).unwrap(); // (1, 12, 2, 3)
    let loc = prand(&[1, 4, 2, 1, 2, 2], 94, 0.0, 1.0).to_dtype(candle_core::DType::F32).unwrap();
    let aw = prand(&[1, 4, 2, 1, 2], 95, 0.0, 1.0).to_dtype(candle_core::DType::F32).unwrap();
    let a = ms_deform_attn(&v, &[(3, 4)], &loc, &aw).unwrap();
    let b = ms_deform_attn_composed(&v, &[(3, 4)], &loc, &aw, 3).unwrap();
    assert_close(&a, &b, 1e-6, 0.0, "msda strided value");
}
