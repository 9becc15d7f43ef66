//! conv2d: finite differences, agreement with candle's own ops and with the composed path.

use bevcon_kernels::{conv2d, conv2d_composed, KernelError};
use candle_core::{DType, Tensor, Var};

use crate::common::*;

/// (N, C, H, W, O, kh, kw, stride, padding, dilation, groups)
type Case = (usize, usize, usize, usize, usize, usize, usize, usize, usize, usize, usize);

/// Shapes the ResNets use plus odd ones: 1x1, 3x3, 7x7 stem, stride 1/2, dilation, groups,
/// non-square kernels, H/W of different parity, a single image (GEMM-parallel path), padding
/// larger / smaller than the "same" padding (col2im vs flipped-kernel input gradient).
const CASES: &[Case] = &[
    (2, 3, 5, 6, 4, 1, 1, 1, 0, 1, 1),
    (2, 3, 7, 9, 4, 3, 3, 1, 1, 1, 1),
    (3, 4, 9, 8, 5, 3, 3, 2, 1, 1, 1),
    (2, 3, 11, 12, 4, 7, 7, 2, 3, 1, 1),
    (2, 4, 7, 6, 6, 1, 1, 2, 0, 1, 1),
    (2, 4, 9, 9, 4, 3, 3, 1, 2, 2, 1),
    (2, 4, 8, 7, 6, 3, 3, 1, 1, 1, 2),
    (2, 4, 6, 7, 4, 3, 3, 2, 1, 1, 4),
    (1, 3, 6, 7, 5, 3, 2, 1, 1, 1, 1),
    (1, 5, 10, 13, 3, 3, 3, 2, 0, 1, 1),
    (4, 2, 5, 5, 3, 5, 5, 3, 2, 1, 1),
    (2, 3, 5, 6, 4, 1, 1, 1, 1, 1, 1),
    (3, 3, 7, 8, 5, 3, 3, 1, 0, 1, 1),
];

fn inputs(c: &Case, dtype: DType, seed: u64) -> R<(Tensor, Tensor, Tensor)> {
    let (n, ci, h, w, o, kh, kw, _, _, _, g) = *c;
    let mut r = rng(seed);
    let x = rand_t(&mut r, &[n, ci, h, w], dtype)?;
    let wt = rand_t(&mut r, &[o, ci / g, kh, kw], dtype)?;
    let b = rand_t(&mut r, &[o], dtype)?;
    Ok((x, wt, b))
}

#[test]
fn conv2d_gradients_match_finite_differences_f64() -> R<()> {
    for (i, c) in CASES.iter().enumerate() {
        let (x, w, b) = inputs(c, DType::F64, i as u64)?;
        let (s, p, d, g) = (c.7, c.8, c.9, c.10);
        let f = move |t: &[Tensor]| -> R<Tensor> { weighted_sum(&conv2d(&t[0], &t[1], Some(&t[2]), s, p, d, g)?, 99) };
        fd_check(&f, &[x, w, b], 25, 1e-7, i as u64).map_err(|e| format!("case {c:?}: {e}"))?;
    }
    Ok(())
}

/// Candle's stock conv2d (forward and its backward) on cases where candle's backward is right
/// (square kernels, sizes exact for the stride).
#[test]
fn conv2d_forward_and_gradients_agree_with_candle_stock_ops() -> R<()> {
    let cases: &[Case] = &[
        (2, 3, 8, 10, 4, 1, 1, 1, 0, 1, 1),
        (2, 5, 9, 7, 6, 3, 3, 1, 1, 1, 1),
        (3, 4, 8, 12, 8, 3, 3, 2, 1, 1, 1),
        (2, 3, 16, 10, 4, 7, 7, 2, 3, 1, 1),
        (2, 4, 9, 9, 4, 3, 3, 1, 2, 2, 1),
        (2, 4, 8, 6, 6, 3, 3, 1, 1, 1, 2),
    ];
    for dtype in [DType::F32, DType::F64] {
        let tol = if dtype == DType::F32 { 1e-5 } else { 1e-12 };
        for (i, c) in cases.iter().enumerate() {
            let (x, w, _) = inputs(c, dtype, 10 + i as u64)?;
            let (s, p, d, g) = (c.7, c.8, c.9, c.10);
            let (xv, wv) = (Var::from_tensor(&x)?, Var::from_tensor(&w)?);
            let ours = conv2d(xv.as_tensor(), wv.as_tensor(), None, s, p, d, g)?;
            let stock = xv.as_tensor().conv2d(wv.as_tensor(), p, s, d, g)?;
            assert_close(&ours, &stock, tol, &format!("forward {c:?} {dtype:?}"))?;
            let go = weighted_sum(&ours, 7)?.backward()?;
            let gs = weighted_sum(&stock, 7)?.backward()?;
            for (name, v) in [("x", &xv), ("weight", &wv)] {
                let a = go.get(v.as_tensor()).ok_or("missing grad (ours)")?;
                let b = gs.get(v.as_tensor()).ok_or("missing grad (stock)")?;
                assert_close(a, b, tol, &format!("grad {name} {c:?} {dtype:?}"))?;
            }
        }
    }
    Ok(())
}

/// The composed path (used on non-CPU devices) run on CPU agrees with the CustomOp path,
/// forward and all gradients, on every case including those where candle's own backward fails.
#[test]
fn conv2d_composed_path_agrees_with_custom_op() -> R<()> {
    for (i, c) in CASES.iter().enumerate() {
        let (x, w, b) = inputs(c, DType::F32, 20 + i as u64)?;
        let (s, p, d, g) = (c.7, c.8, c.9, c.10);
        let vars = [Var::from_tensor(&x)?, Var::from_tensor(&w)?, Var::from_tensor(&b)?];
        let t: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let ours = conv2d(&t[0], &t[1], Some(&t[2]), s, p, d, g)?;
        let comp = conv2d_composed(&t[0], &t[1], Some(&t[2]), s, p, d, g)?;
        assert_close(&ours, &comp, 1e-5, &format!("forward {c:?}"))?;
        let go = weighted_sum(&ours, 3)?.backward()?;
        let gc = weighted_sum(&comp, 3)?.backward()?;
        for (k, v) in vars.iter().enumerate() {
            let a = go.get(v.as_tensor()).ok_or("missing grad (ours)")?;
            let bb = gc.get(v.as_tensor()).ok_or("missing grad (composed)")?;
            assert_close(a, bb, 1e-5, &format!("grad {k} {c:?}"))?;
        }
    }
    Ok(())
}

/// Stride 2 with H odd and W even: candle's stock backward errors; ours is checked by finite
/// differences (forward against candle's forward, which is right).
#[test]
fn conv2d_stride2_backward_works_where_candle_stock_fails_for_mixed_parity() -> R<()> {
    let (x, w, _) = inputs(&(2, 3, 9, 8, 4, 3, 3, 2, 1, 1, 1), DType::F64, 5)?;
    let xv = Var::from_tensor(&x)?;
    let stock = xv.as_tensor().conv2d(&w, 1, 2, 1, 1)?;
    assert!(weighted_sum(&stock, 1)?.backward().is_err(), "candle's stock backward now works here: this test's premise changed");
    let ours = conv2d(xv.as_tensor(), &w, None, 2, 1, 1, 1)?;
    assert_close(&ours, &stock, 1e-12, "forward")?;
    let f = |t: &[Tensor]| -> R<Tensor> { weighted_sum(&conv2d(&t[0], &t[1], None, 2, 1, 1, 1)?, 1) };
    fd_check(&f, &[x, w], 40, 1e-7, 5)
}

#[test]
fn conv2d_honours_non_contiguous_and_offset_inputs() -> R<()> {
    let mut r = rng(8);
    // x as a transposed view (N, C, W, H) -> (N, C, H, W); weight as a narrowed slice.
    let xt = rand_t(&mut r, &[2, 3, 9, 7], DType::F32)?;
    let x = xt.transpose(2, 3)?;
    let wbig = rand_t(&mut r, &[6, 3, 3, 3], DType::F32)?;
    let w = wbig.narrow(0, 2, 4)?;
    assert!(!x.is_contiguous());
    let ours = conv2d(&x, &w, None, 1, 1, 1, 1)?;
    let refr = conv2d(&x.contiguous()?, &w.contiguous()?, None, 1, 1, 1, 1)?;
    assert_close(&ours, &refr, 0.0, "non-contiguous forward")?;
    let stock = x.conv2d(&w, 1, 1, 1, 1)?;
    assert_close(&ours, &stock, 1e-5, "vs candle")?;
    Ok(())
}

#[test]
fn conv2d_weight_gradient_is_right_when_input_needs_no_gradient() -> R<()> {
    let (x, w, _) = inputs(&(2, 3, 8, 8, 4, 3, 3, 2, 1, 1, 1), DType::F64, 6)?;
    let wv = Var::from_tensor(&w)?;
    let y = conv2d(&x, wv.as_tensor(), None, 2, 1, 1, 1)?;
    let g = weighted_sum(&y, 2)?.backward()?;
    assert!(g.get(&x).is_none(), "a plain input gets no gradient");
    let stock = x.conv2d(wv.as_tensor(), 1, 2, 1, 1)?;
    let gs = weighted_sum(&stock, 2)?.backward()?;
    assert_close(g.get(wv.as_tensor()).ok_or("no grad")?, gs.get(wv.as_tensor()).ok_or("no grad")?, 1e-12, "grad weight")
}

#[test]
fn conv2d_rejects_bad_shapes_and_parameters() -> R<()> {
    let (x, w, _) = inputs(&(2, 4, 8, 8, 4, 3, 3, 1, 1, 1, 1), DType::F32, 1)?;
    let is_shape = |e: KernelError| matches!(e, KernelError::Shape { .. });
    let is_param = |e: KernelError| matches!(e, KernelError::Param { .. });
    assert!(is_shape(conv2d(&x.flatten_from(2)?, &w, None, 1, 1, 1, 1).err().ok_or("rank 3 accepted")?));
    assert!(is_shape(conv2d(&x.narrow(1, 0, 3)?, &w, None, 1, 1, 1, 1).err().ok_or("channel mismatch accepted")?));
    assert!(is_param(conv2d(&x, &w, None, 0, 1, 1, 1).err().ok_or("stride 0 accepted")?));
    assert!(is_param(conv2d(&x, &w.narrow(1, 0, 2)?.narrow(0, 0, 3)?, None, 1, 1, 1, 2).err().ok_or("groups not dividing Cout accepted")?));
    assert!(is_shape(conv2d(&x.narrow(2, 0, 2)?, &w, None, 1, 0, 1, 1).err().ok_or("input smaller than kernel accepted")?));
    let b = Tensor::zeros(5, DType::F32, x.device())?;
    assert!(is_shape(conv2d(&x, &w, Some(&b), 1, 1, 1, 1).err().ok_or("bad bias accepted")?));
    let w64 = w.to_dtype(DType::F64)?;
    assert!(matches!(conv2d(&x, &w64, None, 1, 1, 1, 1), Err(KernelError::DType { .. })));
    Ok(())
}

/// A size large enough to take several im2col tiles per image and the image-parallel path.
#[test]
fn conv2d_multi_tile_images_agree_with_candle() -> R<()> {
    let (x, w, _) = inputs(&(4, 16, 40, 70, 8, 3, 3, 1, 1, 1, 1), DType::F32, 9)?;
    let xv = Var::from_tensor(&x)?;
    let wv = Var::from_tensor(&w)?;
    let ours = conv2d(xv.as_tensor(), wv.as_tensor(), None, 1, 1, 1, 1)?;
    let stock = xv.as_tensor().conv2d(wv.as_tensor(), 1, 1, 1, 1)?;
    assert_close(&ours, &stock, 1e-5, "forward")?;
    let go = weighted_sum(&ours, 4)?.backward()?;
    let gs = weighted_sum(&stock, 4)?.backward()?;
    for v in [&xv, &wv] {
        assert_close(go.get(v.as_tensor()).ok_or("no grad")?, gs.get(v.as_tensor()).ok_or("no grad")?, 1e-4, "grad")?;
    }
    Ok(())
}
