//! Fused AdamW against candle_nn's AdamW.

use bevcon_kernels::{AdamW, AdamWParams};
use candle_core::{DType, Tensor, Var};
use candle_nn::Optimizer;

use crate::common::*;

fn loss(vars: &[Var], x: &Tensor) -> R<Tensor> {
    // A small non-linear function of all vars (gives different, non-contiguous-free gradients).
    let a = vars[0].as_tensor().matmul(x)?.tanh()?;
    let b = a.broadcast_mul(&vars[1].as_tensor().unsqueeze(1)?)?;
    Ok((b.sqr()?.sum_all()? + vars[2].as_tensor().sqr()?.sum_all()?)?)
}

#[test]
fn adamw_matches_candle_nn_adamw_over_several_steps() -> R<()> {
    let mut r = rng(1);
    let init = [rand_t(&mut r, &[5, 7], DType::F32)?, rand_t(&mut r, &[5], DType::F32)?, rand_t(&mut r, &[3, 4], DType::F32)?];
    let x = rand_t(&mut r, &[7, 6], DType::F32)?;
    let ours_v: Vec<Var> = init.iter().map(Var::from_tensor).collect::<Result<_, _>>()?;
    let ref_v: Vec<Var> = init.iter().map(Var::from_tensor).collect::<Result<_, _>>()?;
    let p = AdamWParams { lr: 0.05, weight_decay: 0.1, ..Default::default() };
    let mut ours = AdamW::new(ours_v.clone(), p)?;
    let mut refo = candle_nn::AdamW::new(ref_v.clone(), candle_nn::ParamsAdamW { lr: 0.05, weight_decay: 0.1, ..Default::default() })?;
    for step in 0..4 {
        ours.step(&loss(&ours_v, &x)?.backward()?)?;
        refo.step(&loss(&ref_v, &x)?.backward()?)?;
        for (a, b) in ours_v.iter().zip(&ref_v) {
            assert_close(a.as_tensor(), b.as_tensor(), 1e-5, &format!("step {step}"))?;
        }
    }
    assert_eq!(ours.step_count(), 4);
    Ok(())
}

#[test]
fn adamw_restore_continues_exactly_like_the_uninterrupted_run() -> R<()> {
    let mut r = rng(2);
    let init = [rand_t(&mut r, &[5, 7], DType::F64)?, rand_t(&mut r, &[5], DType::F64)?, rand_t(&mut r, &[3, 4], DType::F64)?];
    let x = rand_t(&mut r, &[7, 6], DType::F64)?;
    let a: Vec<Var> = init.iter().map(Var::from_tensor).collect::<Result<_, _>>()?;
    let mut oa = AdamW::new(a.clone(), AdamWParams::default())?;
    for _ in 0..3 {
        oa.step(&loss(&a, &x)?.backward()?)?;
    }
    // Resume a second optimizer from a's state.
    let b: Vec<Var> = a.iter().map(|v| Var::from_tensor(&v.as_tensor().copy()?)).collect::<Result<_, _>>()?;
    let mut ob = AdamW::new(b.clone(), AdamWParams::default())?;
    let moments: Vec<(Tensor, Tensor)> = (0..3).map(|i| oa.moments(i)).collect::<Result<_, _>>()?;
    ob.restore(oa.step_count(), &moments)?;
    oa.step(&loss(&a, &x)?.backward()?)?;
    ob.step(&loss(&b, &x)?.backward()?)?;
    for (va, vb) in a.iter().zip(&b) {
        assert_close(va.as_tensor(), vb.as_tensor(), 0.0, "resumed step")?;
    }
    Ok(())
}
