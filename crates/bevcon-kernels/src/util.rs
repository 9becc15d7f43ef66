//! Shared helpers: float trait, layout handling, a bounds-checked GEMM wrapper, argument checks.

use std::borrow::Cow;

use candle_core::{CpuStorage, DType, Layout, Tensor, WithDType};
use gemm::Parallelism;

use crate::error::{internal_err, KernelError, Result};

/// The float types the CPU kernels run on (`f32`, `f64`).
pub(crate) trait Real: WithDType {
    /// Square root.
    fn sqrt_(self) -> Self;
}

impl Real for f32 {
    #[inline]
    fn sqrt_(self) -> Self {
        self.sqrt()
    }
}

impl Real for f64 {
    #[inline]
    fn sqrt_(self) -> Self {
        self.sqrt()
    }
}

/// Whether the fused CPU kernels handle tensors of this dtype (others take the composed path).
pub(crate) fn kernel_dtype(dt: DType) -> bool {
    matches!(dt, DType::F32 | DType::F64)
}

thread_local! {
    /// Set by [`with_composed_ops`]: the dispatching functions take the composed path.
    static FORCE_COMPOSED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether a dispatching op called on this thread runs its fused CPU kernel for `t`: CPU,
/// f32/f64, and not inside [`with_composed_ops`].
pub(crate) fn fused_path(t: &Tensor) -> bool {
    t.device().is_cpu() && kernel_dtype(t.dtype()) && !FORCE_COMPOSED.with(|f| f.get())
}

/// Runs `f` with every dispatching op of this crate called on this thread taking its composed
/// candle-op path (the path other devices take), also on the CPU. For tests that check a whole
/// network agrees on both paths, and for benchmarks of the composed path. The decision is made
/// when an op is called (on the calling thread), so backward passes of ops built inside `f` use
/// the path they were built with. Nests; restores the previous setting when `f` returns or
/// panics.
pub fn with_composed_ops<R>(f: impl FnOnce() -> R) -> R {
    with_thread_flag(&FORCE_COMPOSED, f)
}

/// Runs `f` with the thread-local `flag` set, restoring its previous value when `f` returns or
/// panics (so scopes nest).
pub(crate) fn with_thread_flag<R>(flag: &'static std::thread::LocalKey<std::cell::Cell<bool>>, f: impl FnOnce() -> R) -> R {
    struct Restore(&'static std::thread::LocalKey<std::cell::Cell<bool>>, bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            self.0.with(|c| c.set(self.1));
        }
    }
    let _restore = Restore(flag, flag.with(|c| c.replace(true)));
    f()
}

/// Number of worker threads (rayon's global pool, sized by `RAYON_NUM_THREADS`).
pub(crate) fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// gemm's parallelism for one call that runs alone (not inside an outer parallel loop).
pub(crate) fn inner_par(outer_parallel: bool) -> Parallelism {
    let t = threads();
    if outer_parallel || t <= 1 {
        Parallelism::None
    } else {
        Parallelism::Rayon(t)
    }
}

/// The elements described by `layout` in row-major order: borrowed when contiguous, gathered
/// otherwise. Errors when the storage does not hold `T`.
pub(crate) fn contiguous<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<Cow<'a, [T]>> {
    let data = T::cpu_storage_as_slice(s)?;
    match l.contiguous_offsets() {
        Some((a, b)) => data.get(a..b).map(Cow::Borrowed).ok_or_else(|| internal_err("layout", "contiguous range outside storage")),
        None => gather(data, l.dims(), l.stride(), l.start_offset()).map(Cow::Owned),
    }
}

/// Copies a strided view into a row-major vector.
fn gather<T: Copy>(data: &[T], dims: &[usize], stride: &[usize], offset: usize) -> Result<Vec<T>> {
    let n: usize = dims.iter().product();
    let mut out = Vec::with_capacity(n);
    if n == 0 {
        return Ok(out);
    }
    let rank = dims.len();
    let get = |i: usize| data.get(i).copied().ok_or_else(|| internal_err("layout", "strided index outside storage"));
    if rank == 0 {
        out.push(get(offset)?);
        return Ok(out);
    }
    let last = rank - 1;
    let mut idx = vec![0usize; rank];
    let mut pos = offset;
    loop {
        let (d, s) = (dims[last], stride[last]);
        for i in 0..d {
            out.push(get(pos + i * s)?);
        }
        let mut k = last;
        loop {
            if k == 0 {
                return Ok(out);
            }
            k -= 1;
            idx[k] += 1;
            pos += stride[k];
            if idx[k] < dims[k] {
                break;
            }
            pos -= stride[k] * dims[k];
            idx[k] = 0;
        }
    }
}

/// Largest index a (rows x cols) matrix with strides (rs, cs) touches, plus one.
fn extent(rows: usize, cols: usize, rs: usize, cs: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * rs + (cols - 1) * cs + 1
    }
}

/// A row-major-described matrix view: `(data, row stride, column stride)`.
pub(crate) type MatRef<'a, T> = (&'a [T], usize, usize);

/// `dst (m x n) = [dst +] lhs (m x k) * rhs (k x n)` with arbitrary (non-negative) strides,
/// through the `gemm` crate. `accumulate` adds into `dst` instead of overwriting it. Every
/// view is bounds-checked before the call.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [T],
    dst_rs: usize,
    dst_cs: usize,
    accumulate: bool,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    par: Parallelism,
) -> Result<()> {
    if m == 0 || n == 0 {
        return Ok(());
    }
    if extent(m, n, dst_rs, dst_cs) > dst.len() || extent(m, k, lhs.1, lhs.2) > lhs.0.len() || extent(k, n, rhs.1, rhs.2) > rhs.0.len() {
        return Err(internal_err("matmul", format!("view out of bounds (m {m}, n {n}, k {k})")));
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst[i * dst_rs + j * dst_cs] = T::zero();
                }
            }
        }
        return Ok(());
    }
    // SAFETY: every index the kernel touches lies inside the slices (checked just above);
    // `dst` is exclusively borrowed and does not alias `lhs`/`rhs` (distinct borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_cs as isize,
            dst_rs as isize,
            accumulate,
            lhs.0.as_ptr(),
            lhs.2 as isize,
            lhs.1 as isize,
            rhs.0.as_ptr(),
            rhs.2 as isize,
            rhs.1 as isize,
            T::one(),
            T::one(),
            false,
            false,
            false,
            par,
        );
    }
    Ok(())
}

/// Checks that `t` has `x`'s dtype and device.
pub(crate) fn check_like(op: &'static str, arg: &'static str, t: &Tensor, x: &Tensor) -> Result<()> {
    if t.dtype() != x.dtype() {
        return Err(KernelError::DType { op, arg, expected: x.dtype(), got: t.dtype() });
    }
    if !t.device().same_device(x.device()) {
        return Err(KernelError::Device { op, arg });
    }
    Ok(())
}

/// Runs `f` with the storage slice type of `s` (f32 or f64), erroring on other dtypes.
macro_rules! dispatch_real {
    ($op:expr, $s:expr, $f:ident ( $($args:expr),* )) => {
        match $s {
            candle_core::CpuStorage::F32(_) => $f::<f32>($($args),*),
            candle_core::CpuStorage::F64(_) => $f::<f64>($($args),*),
            other => Err($crate::error::KernelError::Param {
                op: $op,
                reason: format!("CPU kernel supports f32 and f64, got {:?}", candle_core::backend::BackendStorage::dtype(other)),
            }),
        }
    };
}
pub(crate) use dispatch_real;

/// Splits `0..n` into at most `parts` contiguous, near-equal ranges.
pub(crate) fn split_ranges(n: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    let parts = parts.clamp(1, n.max(1));
    let base = n / parts;
    let rem = n % parts;
    let mut out = Vec::with_capacity(parts);
    let mut start = 0;
    for p in 0..parts {
        let len = base + usize::from(p < rem);
        out.push(start..start + len);
        start += len;
    }
    out
}
