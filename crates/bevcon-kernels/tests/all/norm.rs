//! BatchNorm / GroupNorm / LayerNorm: finite differences, composed-path agreement, PyTorch's
//! running-statistics update.

use bevcon_kernels::{batch_norm, batch_norm_composed, batch_norm_relu, batch_norm_relu_composed, BatchNormMode, group_norm, group_norm_composed, layer_norm, layer_norm_composed, with_composed_ops, without_running_updates, KernelError, RunningStats};
use candle_core::{DType, Device, Tensor, Var};

use crate::common::*;

fn stats_vars(c: usize, seed: u64) -> R<(Var, Var)> {
    let mut r = rng(seed);
    let m = rand_t(&mut r, &[c], DType::F32)?;
    let v = (rand_t(&mut r, &[c], DType::F32)?.abs()? + 0.5)?;
    Ok((Var::from_tensor(&m)?, Var::from_tensor(&v)?))
}

/// (N, C, H, W) shapes, odd sizes included, plus rank 2 and 3 inputs.
const BN_SHAPES: &[&[usize]] = &[&[2, 3, 5, 7], &[3, 4, 1, 3], &[4, 5], &[2, 3, 9], &[1, 2, 3, 3]];

#[test]
fn batch_norm_train_gradients_match_finite_differences_f64() -> R<()> {
    for (i, sh) in BN_SHAPES.iter().enumerate() {
        let mut r = rng(i as u64);
        let c = sh[1];
        let x = (rand_t(&mut r, sh, DType::F64)? * 3.0)?;
        let w = rand_t(&mut r, &[c], DType::F64)?;
        let b = rand_t(&mut r, &[c], DType::F64)?;
        let f = |t: &[Tensor]| -> R<Tensor> { weighted_sum(&batch_norm(&t[0], Some(&t[1]), Some(&t[2]), None, true, 0.1, 1e-5)?, 4) };
        fd_check(&f, &[x, w, b], 30, 1e-6, i as u64).map_err(|e| format!("shape {sh:?}: {e}"))?;
    }
    Ok(())
}

#[test]
fn batch_norm_eval_gradients_match_finite_differences_f64() -> R<()> {
    let mut r = rng(3);
    let x = rand_t(&mut r, &[2, 3, 4, 5], DType::F64)?;
    let w = rand_t(&mut r, &[3], DType::F64)?;
    let b = rand_t(&mut r, &[3], DType::F64)?;
    let (rm, rv) = stats_vars(3, 3)?;
    let f = |t: &[Tensor]| -> R<Tensor> {
        let run = RunningStats { mean: &rm, var: &rv };
        weighted_sum(&batch_norm(&t[0], Some(&t[1]), Some(&t[2]), Some(run), false, 0.1, 1e-5)?, 4)
    };
    fd_check(&f, &[x, w, b], 30, 1e-6, 3)
}

/// Fused and composed paths agree (forward, all three gradients, running statistics), in
/// training and evaluation mode, with and without affine parameters.
#[test]
fn batch_norm_custom_op_agrees_with_composed_path() -> R<()> {
    for (i, sh) in BN_SHAPES.iter().enumerate() {
        for training in [true, false] {
            for affine in [true, false] {
                let mut r = rng(40 + i as u64);
                let c = sh[1];
                let xv = Var::from_tensor(&(rand_t(&mut r, sh, DType::F32)? * 2.0)?.affine(1.0, 0.7)?)?;
                let wv = Var::from_tensor(&rand_t(&mut r, &[c], DType::F32)?)?;
                let bv = Var::from_tensor(&rand_t(&mut r, &[c], DType::F32)?)?;
                let (m1, v1) = stats_vars(c, 5)?;
                let (m2, v2) = stats_vars(c, 5)?;
                let (w, b) = if affine { (Some(wv.as_tensor()), Some(bv.as_tensor())) } else { (None, None) };
                let y1 = batch_norm(xv.as_tensor(), w, b, Some(RunningStats { mean: &m1, var: &v1 }), training, 0.1, 1e-5)?;
                let y2 = batch_norm_composed(xv.as_tensor(), w, b, Some(RunningStats { mean: &m2, var: &v2 }), training, 0.1, 1e-5)?;
                let what = format!("{sh:?} training {training} affine {affine}");
                assert_close(&y1, &y2, 1e-5, &format!("forward {what}"))?;
                assert_close(m1.as_tensor(), m2.as_tensor(), 1e-6, &format!("running mean {what}"))?;
                assert_close(v1.as_tensor(), v2.as_tensor(), 1e-6, &format!("running var {what}"))?;
                let g1 = weighted_sum(&y1, 9)?.backward()?;
                let g2 = weighted_sum(&y2, 9)?.backward()?;
                let vars: Vec<&Var> = if affine { vec![&xv, &wv, &bv] } else { vec![&xv] };
                for v in vars {
                    let a = g1.get(v.as_tensor()).ok_or("no grad (fused)")?;
                    let bb = g2.get(v.as_tensor()).ok_or("no grad (composed)")?;
                    assert_close(a, bb, 1e-4, &format!("grad {what}"))?;
                }
            }
        }
    }
    Ok(())
}

/// PyTorch: running_mean = 0.9 rm + 0.1 mean; running_var = 0.9 rv + 0.1 var_unbiased, where
/// the normalisation itself uses the biased variance. Checked by hand over two steps.
#[test]
fn batch_norm_updates_running_stats_exactly_as_pytorch() -> R<()> {
    let (n, c, s) = (3usize, 2usize, 4usize);
    let rm = Var::from_tensor(&Tensor::zeros(c, DType::F64, &Device::Cpu)?)?;
    let rv = Var::from_tensor(&Tensor::ones(c, DType::F64, &Device::Cpu)?)?;
    let mut exp_m = vec![0.0f64; c];
    let mut exp_v = vec![1.0f64; c];
    for step in 0..2 {
        let x = rand_t(&mut rng(step), &[n, c, s], DType::F64)?;
        let xv = vals(&x)?;
        let y = batch_norm(&x, None, None, Some(RunningStats { mean: &rm, var: &rv }), true, 0.1, 1e-5)?;
        let yv = vals(&y)?;
        for ci in 0..c {
            let xs: Vec<f64> = (0..n).flat_map(|ni| (0..s).map(move |k| (ni, k))).map(|(ni, k)| xv[(ni * c + ci) * s + k]).collect();
            let m = xs.iter().sum::<f64>() / xs.len() as f64;
            let var_b = xs.iter().map(|v| (v - m).powi(2)).sum::<f64>() / xs.len() as f64;
            let var_u = var_b * xs.len() as f64 / (xs.len() as f64 - 1.0);
            exp_m[ci] = 0.9 * exp_m[ci] + 0.1 * m;
            exp_v[ci] = 0.9 * exp_v[ci] + 0.1 * var_u;
            let first = xv[ci * s];
            let y_exp = (first - m) / (var_b + 1e-5).sqrt();
            assert!((yv[ci * s] - y_exp).abs() < 1e-12, "normalised with the biased variance");
        }
        let (gm, gv) = (vals(rm.as_tensor())?, vals(rv.as_tensor())?);
        for ci in 0..c {
            assert!((gm[ci] - exp_m[ci]).abs() < 1e-12, "step {step} running mean {} vs {}", gm[ci], exp_m[ci]);
            assert!((gv[ci] - exp_v[ci]).abs() < 1e-12, "step {step} running var {} vs {}", gv[ci], exp_v[ci]);
        }
    }
    Ok(())
}

/// Inside `without_running_updates` (a data-parallel step's later micro-batches) a training
/// batch norm, fused or composed, with or without the ReLU, leaves the running statistics as
/// they are and gives the same output and gradient; outside, it updates them again.
#[test]
fn batch_norm_without_running_updates_keeps_the_statistics_and_the_result() -> R<()> {
    let x = Var::from_tensor(&rand_t(&mut rng(3), &[2, 3, 4, 5], DType::F32)?)?;
    for composed in [false, true] {
        for relu in [false, true] {
            let run = |frozen: bool| -> R<(Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>)> {
                let (rm, rv) = stats_vars(3, 4)?;
                let stats = RunningStats { mean: &rm, var: &rv };
                let mode = BatchNormMode { training: true, momentum: 0.1, eps: 1e-5 };
                let fwd = || if relu { batch_norm_relu(&x, None, None, Some(stats), mode, None) } else { batch_norm(&x, None, None, Some(stats), true, 0.1, 1e-5) };
                let fwd = || if composed { with_composed_ops(fwd) } else { fwd() };
                let y = if frozen { without_running_updates(fwd) } else { fwd() }?;
                let g = y.sqr()?.sum_all()?.backward()?;
                let gx = g.get(x.as_tensor()).ok_or("no gradient")?;
                Ok((vals(&y)?, vals(gx)?, vals(rm.as_tensor())?, vals(rv.as_tensor())?))
            };
            let (rm0, rv0) = stats_vars(3, 4)?;
            let (before_m, before_v) = (vals(rm0.as_tensor())?, vals(rv0.as_tensor())?);
            let (y_f, g_f, m_f, v_f) = run(true)?;
            let (y_u, g_u, m_u, v_u) = run(false)?;
            let what = format!("composed {composed}, relu {relu}");
            assert_eq!((&m_f, &v_f), (&before_m, &before_v), "{what}: frozen statistics changed");
            assert!(m_u != before_m && v_u != before_v, "{what}: the update outside the scope is gone");
            assert_eq!((y_f, g_f), (y_u, g_u), "{what}: output or gradient changed");
        }
    }
    Ok(())
}

#[test]
fn batch_norm_rejects_missing_stats_in_eval_and_single_values_in_training() -> R<()> {
    let x = rand_t(&mut rng(1), &[2, 3, 2, 2], DType::F32)?;
    assert!(matches!(batch_norm(&x, None, None, None, false, 0.1, 1e-5), Err(KernelError::Param { .. })));
    let one = rand_t(&mut rng(1), &[1, 3, 1, 1], DType::F32)?;
    assert!(matches!(batch_norm(&one, None, None, None, true, 0.1, 1e-5), Err(KernelError::Param { .. })));
    let w = Tensor::ones(4, DType::F32, &Device::Cpu)?;
    assert!(matches!(batch_norm(&x, Some(&w), None, None, true, 0.1, 1e-5), Err(KernelError::Shape { .. })));
    assert!(matches!(batch_norm(&x.flatten_all()?, None, None, None, true, 0.1, 1e-5), Err(KernelError::Shape { .. })));
    Ok(())
}

#[test]
fn batch_norm_honours_non_contiguous_input() -> R<()> {
    let xt = (rand_t(&mut rng(2), &[2, 3, 6, 5], DType::F32)? * 2.0)?;
    let x = xt.transpose(2, 3)?;
    let y1 = batch_norm(&x, None, None, None, true, 0.1, 1e-5)?;
    let y2 = batch_norm(&x.contiguous()?, None, None, None, true, 0.1, 1e-5)?;
    assert_close(&y1, &y2, 1e-6, "non-contiguous")
}

const GN_CASES: &[(&[usize], usize)] = &[(&[2, 6, 3, 5], 3), (&[3, 4, 7], 2), (&[2, 8, 2, 3], 8), (&[1, 4, 5, 5], 1), (&[2, 6], 2)];

#[test]
fn group_norm_gradients_match_finite_differences_f64() -> R<()> {
    for (i, (sh, g)) in GN_CASES.iter().enumerate() {
        let mut r = rng(60 + i as u64);
        let c = sh[1];
        let x = (rand_t(&mut r, sh, DType::F64)? * 2.0)?;
        let w = rand_t(&mut r, &[c], DType::F64)?;
        let b = rand_t(&mut r, &[c], DType::F64)?;
        let g = *g;
        let f = move |t: &[Tensor]| -> R<Tensor> { weighted_sum(&group_norm(&t[0], g, Some(&t[1]), Some(&t[2]), 1e-5)?, 2) };
        fd_check(&f, &[x, w, b], 30, 1e-6, i as u64).map_err(|e| format!("{sh:?} groups {g}: {e}"))?;
    }
    Ok(())
}

#[test]
fn group_norm_custom_op_agrees_with_composed_path() -> R<()> {
    for (i, (sh, g)) in GN_CASES.iter().enumerate() {
        let mut r = rng(70 + i as u64);
        let c = sh[1];
        let xv = Var::from_tensor(&(rand_t(&mut r, sh, DType::F32)? + 0.3)?)?;
        let wv = Var::from_tensor(&rand_t(&mut r, &[c], DType::F32)?)?;
        let bv = Var::from_tensor(&rand_t(&mut r, &[c], DType::F32)?)?;
        let y1 = group_norm(xv.as_tensor(), *g, Some(wv.as_tensor()), Some(bv.as_tensor()), 1e-5)?;
        let y2 = group_norm_composed(xv.as_tensor(), *g, Some(wv.as_tensor()), Some(bv.as_tensor()), 1e-5)?;
        assert_close(&y1, &y2, 1e-5, &format!("forward {sh:?}"))?;
        let g1 = weighted_sum(&y1, 1)?.backward()?;
        let g2 = weighted_sum(&y2, 1)?.backward()?;
        for v in [&xv, &wv, &bv] {
            assert_close(g1.get(v.as_tensor()).ok_or("no grad")?, g2.get(v.as_tensor()).ok_or("no grad")?, 1e-4, &format!("grad {sh:?}"))?;
        }
    }
    let x = rand_t(&mut rng(1), &[2, 6, 2], DType::F32)?;
    assert!(matches!(group_norm(&x, 4, None, None, 1e-5), Err(KernelError::Param { .. })));
    Ok(())
}

const LN_SHAPES: &[&[usize]] = &[&[3, 7], &[2, 3, 5], &[1, 1], &[4, 2, 2, 9]];

#[test]
fn layer_norm_gradients_match_finite_differences_f64() -> R<()> {
    for (i, sh) in LN_SHAPES.iter().enumerate() {
        if sh.last() == Some(&1) {
            continue; // a single feature normalises to 0: the gradient w.r.t. x is 0 (checked below)
        }
        let mut r = rng(80 + i as u64);
        let d = *sh.last().ok_or("empty")?;
        let x = (rand_t(&mut r, sh, DType::F64)? * 2.0)?;
        let w = rand_t(&mut r, &[d], DType::F64)?;
        let b = rand_t(&mut r, &[d], DType::F64)?;
        let f = |t: &[Tensor]| -> R<Tensor> { weighted_sum(&layer_norm(&t[0], Some(&t[1]), Some(&t[2]), 1e-5)?, 3) };
        fd_check(&f, &[x, w, b], 30, 1e-6, i as u64).map_err(|e| format!("{sh:?}: {e}"))?;
    }
    Ok(())
}

#[test]
fn layer_norm_custom_op_agrees_with_composed_path() -> R<()> {
    for (i, sh) in LN_SHAPES.iter().enumerate() {
        let mut r = rng(90 + i as u64);
        let d = *sh.last().ok_or("empty")?;
        let xv = Var::from_tensor(&(rand_t(&mut r, sh, DType::F32)? - 0.4)?)?;
        let wv = Var::from_tensor(&rand_t(&mut r, &[d], DType::F32)?)?;
        let bv = Var::from_tensor(&rand_t(&mut r, &[d], DType::F32)?)?;
        let y1 = layer_norm(xv.as_tensor(), Some(wv.as_tensor()), Some(bv.as_tensor()), 1e-5)?;
        let y2 = layer_norm_composed(xv.as_tensor(), Some(wv.as_tensor()), Some(bv.as_tensor()), 1e-5)?;
        assert_close(&y1, &y2, 1e-5, &format!("forward {sh:?}"))?;
        let g1 = weighted_sum(&y1, 1)?.backward()?;
        let g2 = weighted_sum(&y2, 1)?.backward()?;
        for v in [&xv, &wv, &bv] {
            assert_close(g1.get(v.as_tensor()).ok_or("no grad")?, g2.get(v.as_tensor()).ok_or("no grad")?, 1e-4, &format!("grad {sh:?}"))?;
        }
    }
    Ok(())
}

/// Large enough for several rayon tasks per op (exercises the partial-sum reductions).
#[test]
fn norms_on_large_inputs_agree_with_composed_paths() -> R<()> {
    let mut r = rng(11);
    let xv = Var::from_tensor(&(rand_t(&mut r, &[4, 16, 33, 40], DType::F32)? * 3.0)?.affine(1.0, 1.0)?)?;
    let wv = Var::from_tensor(&rand_t(&mut r, &[16], DType::F32)?)?;
    let bv = Var::from_tensor(&rand_t(&mut r, &[16], DType::F32)?)?;
    let (x, w, b) = (xv.as_tensor(), Some(wv.as_tensor()), Some(bv.as_tensor()));
    let pairs = [
        (batch_norm(x, w, b, None, true, 0.1, 1e-5)?, batch_norm_composed(x, w, b, None, true, 0.1, 1e-5)?),
        (group_norm(x, 4, w, b, 1e-5)?, group_norm_composed(x, 4, w, b, 1e-5)?),
        (layer_norm(&x.reshape((4 * 16 * 33, 40))?, None, None, 1e-5)?, layer_norm_composed(&x.reshape((4 * 16 * 33, 40))?, None, None, 1e-5)?),
    ];
    for (k, (a, c)) in pairs.iter().enumerate() {
        assert_close(a, c, 1e-5, &format!("forward {k}"))?;
        let ga = weighted_sum(a, 2)?.backward()?;
        let gc = weighted_sum(c, 2)?.backward()?;
        let vars: Vec<&Var> = if k < 2 { vec![&xv, &wv, &bv] } else { vec![&xv] };
        for v in vars {
            assert_close(ga.get(v.as_tensor()).ok_or("no grad")?, gc.get(v.as_tensor()).ok_or("no grad")?, 2e-4, &format!("grad {k}"))?;
        }
    }
    Ok(())
}

#[test]
fn batch_norm_relu_with_residual_gradients_match_finite_differences_f64() -> R<()> {
    for (i, sh) in [&[2usize, 3, 5, 7][..], &[3, 4, 6]].iter().enumerate() {
        for training in [true, false] {
            let mut r = rng(100 + i as u64);
            let c = sh[1];
            let x = (rand_t(&mut r, sh, DType::F64)? * 3.0)?;
            let res = rand_t(&mut r, sh, DType::F64)?;
            let w = rand_t(&mut r, &[c], DType::F64)?;
            let b = rand_t(&mut r, &[c], DType::F64)?;
            let (rm, rv) = stats_vars(c, 3)?;
            let (rm, rv) = (Var::from_tensor(&rm.as_tensor().to_dtype(DType::F64)?)?, Var::from_tensor(&rv.as_tensor().to_dtype(DType::F64)?)?);
            let mode = BatchNormMode { training, momentum: 0.0, eps: 1e-5 };
            let f = |t: &[Tensor]| -> R<Tensor> {
                let run = Some(RunningStats { mean: &rm, var: &rv });
                weighted_sum(&batch_norm_relu(&t[0], Some(&t[1]), Some(&t[2]), run, mode, Some(&t[3]))?, 4)
            };
            fd_check(&f, &[x, w, b, res], 30, 1e-6, i as u64).map_err(|e| format!("{sh:?} training {training}: {e}"))?;
        }
    }
    Ok(())
}

#[test]
fn batch_norm_relu_agrees_with_composed_path() -> R<()> {
    for (i, sh) in BN_SHAPES.iter().enumerate() {
        for training in [true, false] {
            for with_res in [true, false] {
                let mut r = rng(120 + i as u64);
                let c = sh[1];
                let xv = Var::from_tensor(&rand_t(&mut r, sh, DType::F32)?)?;
                let rsv = Var::from_tensor(&rand_t(&mut r, sh, DType::F32)?)?;
                let wv = Var::from_tensor(&rand_t(&mut r, &[c], DType::F32)?)?;
                let bv = Var::from_tensor(&rand_t(&mut r, &[c], DType::F32)?)?;
                let (m1, v1) = stats_vars(c, 5)?;
                let (m2, v2) = stats_vars(c, 5)?;
                let mode = BatchNormMode { training, ..BatchNormMode::TRAIN };
                let res = if with_res { Some(rsv.as_tensor()) } else { None };
                let y1 = batch_norm_relu(xv.as_tensor(), Some(wv.as_tensor()), Some(bv.as_tensor()), Some(RunningStats { mean: &m1, var: &v1 }), mode, res)?;
                let y2 = batch_norm_relu_composed(xv.as_tensor(), Some(wv.as_tensor()), Some(bv.as_tensor()), Some(RunningStats { mean: &m2, var: &v2 }), mode, res)?;
                let what = format!("{sh:?} training {training} residual {with_res}");
                assert_close(&y1, &y2, 1e-5, &format!("forward {what}"))?;
                assert_close(m1.as_tensor(), m2.as_tensor(), 1e-6, &format!("running mean {what}"))?;
                assert_close(v1.as_tensor(), v2.as_tensor(), 1e-6, &format!("running var {what}"))?;
                let g1 = weighted_sum(&y1, 9)?.backward()?;
                let g2 = weighted_sum(&y2, 9)?.backward()?;
                let mut vars = vec![&xv, &wv, &bv];
                if with_res {
                    vars.push(&rsv);
                }
                for v in vars {
                    let a = g1.get(v.as_tensor()).ok_or("no grad (fused)")?;
                    let bb = g2.get(v.as_tensor()).ok_or("no grad (composed)")?;
                    assert_close(a, bb, 1e-4, &format!("grad {what}"))?;
                }
            }
        }
    }
    Ok(())
}
