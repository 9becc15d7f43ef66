//! ReLU and max pooling: finite differences, composed-path and candle agreement.

use bevcon_kernels::{max_pool2d, max_pool2d_composed, relu, relu_composed, KernelError};
use candle_core::{DType, Tensor, Var};

use crate::common::*;

#[test]
fn relu_gradient_matches_finite_differences_and_composed_path() -> R<()> {
    let x = rand_t(&mut rng(1), &[3, 4, 5, 7], DType::F64)?;
    let f = |t: &[Tensor]| -> R<Tensor> { weighted_sum(&relu(&t[0])?, 2) };
    fd_check(&f, std::slice::from_ref(&x), 40, 1e-7, 1)?;
    let xv = Var::from_tensor(&x.to_dtype(DType::F32)?)?;
    let a = relu(xv.as_tensor())?;
    let b = relu_composed(xv.as_tensor())?;
    assert_close(&a, &b, 0.0, "forward")?;
    assert_close(&a, &xv.as_tensor().relu()?, 0.0, "vs candle relu")?;
    let ga = weighted_sum(&a, 3)?.backward()?;
    let gb = weighted_sum(&b, 3)?.backward()?;
    assert_close(ga.get(xv.as_tensor()).ok_or("no grad")?, gb.get(xv.as_tensor()).ok_or("no grad")?, 0.0, "grad")
}

#[test]
fn relu_gradient_is_zero_at_zero_as_pytorch() -> R<()> {
    let xv = Var::from_tensor(&Tensor::new(&[-1.0f32, 0.0, 2.0], &candle_core::Device::Cpu)?)?;
    let g = relu(xv.as_tensor())?.sum_all()?.backward()?;
    assert_eq!(g.get(xv.as_tensor()).ok_or("no grad")?.to_vec1::<f32>()?, vec![0.0, 0.0, 1.0]);
    Ok(())
}

/// (N, C, H, W, kernel, stride, padding): ResNet's 3x3/2/1 on odd and even sizes, 2x2/2, 3x3/1.
const POOL: &[(usize, usize, usize, usize, usize, usize, usize)] = &[(2, 3, 9, 8, 3, 2, 1), (1, 2, 7, 7, 2, 2, 0), (2, 2, 6, 5, 3, 1, 1), (2, 3, 10, 13, 3, 2, 1)];

#[test]
fn max_pool2d_gradient_matches_finite_differences_and_composed_path() -> R<()> {
    for (i, &(n, c, h, w, k, s, p)) in POOL.iter().enumerate() {
        // Distinct values (a random permutation) so no window has ties.
        let len = n * c * h * w;
        let x = rand_t(&mut rng(i as u64), &[len], DType::F64)?;
        let order = x.arg_sort_last_dim(true)?.to_dtype(DType::F64)?;
        let x = (order / len as f64)?.reshape((n, c, h, w))?;
        let f = move |t: &[Tensor]| -> R<Tensor> { weighted_sum(&max_pool2d(&t[0], k, s, p)?, 5) };
        fd_check(&f, std::slice::from_ref(&x), 40, 1e-7, i as u64)?;
        let xv = Var::from_tensor(&x)?;
        let a = max_pool2d(xv.as_tensor(), k, s, p)?;
        let b = max_pool2d_composed(xv.as_tensor(), k, s, p)?;
        assert_close(&a, &b, 0.0, &format!("forward {i}"))?;
        if p == 0 {
            assert_close(&a, &xv.as_tensor().max_pool2d_with_stride(k, s)?, 0.0, "vs candle")?;
        }
        let ga = weighted_sum(&a, 6)?.backward()?;
        let gb = weighted_sum(&b, 6)?.backward()?;
        assert_close(ga.get(xv.as_tensor()).ok_or("no grad")?, gb.get(xv.as_tensor()).ok_or("no grad")?, 1e-12, &format!("grad {i}"))?;
    }
    let x = rand_t(&mut rng(1), &[1, 1, 4, 4], DType::F32)?;
    assert!(matches!(max_pool2d(&x, 3, 2, 2), Err(KernelError::Param { .. })));
    assert!(matches!(max_pool2d(&x.flatten_all()?, 3, 2, 1), Err(KernelError::Shape { .. })));
    Ok(())
}

#[test]
fn with_composed_ops_makes_the_dispatching_op_take_the_composed_path_on_this_thread_only() -> R<()> {
    // A window of equal values tells the paths apart: the fused kernel sends the gradient to the
    // first maximum (PyTorch), the composed path's `maximum` backward shares it among the ties.
    let x = Var::from_tensor(&Tensor::ones((1, 1, 2, 2), DType::F32, &candle_core::Device::Cpu)?)?;
    let grad = |composed: bool| -> R<Vec<f32>> {
        let f = || max_pool2d(x.as_tensor(), 2, 2, 0);
        let y = if composed { bevcon_kernels::with_composed_ops(f)? } else { f()? };
        let g = y.sum_all()?.backward()?;
        Ok(g.get(x.as_tensor()).ok_or("no grad")?.flatten_all()?.to_vec1::<f32>()?)
    };
    assert_eq!(grad(false)?, vec![1.0, 0.0, 0.0, 0.0]);
    let composed = grad(true)?;
    assert_ne!(composed, vec![1.0, 0.0, 0.0, 0.0], "composed path taken inside with_composed_ops");
    let direct = max_pool2d_composed(x.as_tensor(), 2, 2, 0)?.sum_all()?.backward()?;
    assert_eq!(composed, direct.get(x.as_tensor()).ok_or("no grad")?.flatten_all()?.to_vec1::<f32>()?);
    // The setting is restored after the closure.
    assert_eq!(grad(false)?, vec![1.0, 0.0, 0.0, 0.0]);
    Ok(())
}
