//! Dropout with reproducible masks.
//!
//! candle's `candle_nn::ops::dropout` draws its mask from the thread's unseedable generator.
//! Here a training step opens a [`DropoutScope`] with [`seeded_dropout`]`(seed, step)` on the
//! thread that runs the forward; every [`dropout`] call on that thread inside the scope then
//! draws its mask from the ChaCha8 stream keyed by ([`DROPOUT_STREAM`], seed, step, call
//! index), the call index counting the scope's dropout calls from 0. The masks therefore depend
//! only on the seed, the step and the (deterministic) order of the forward's dropout calls: a
//! resumed run draws the same masks as an uninterrupted one without any saved generator state.
//!
//! Outside any scope `dropout` is candle's (unseeded) dropout. The scope is a guard: dropping it
//! restores the previous state of the thread (scopes nest).
//!
//! The same scope also seeds [`uniform`], the numbers a training step draws for anything else
//! (Sparse4D's denoising queries): each call inside the scope reads the ChaCha8 stream keyed by
//! ([`NOISE_STREAM`], seed, step, draw index), the draw index counting the scope's `uniform`
//! calls from 0 on a counter of its own, so drawing noise never moves the dropout masks (and
//! dropout never moves the noise). Outside a scope `uniform` draws from the thread's generator.
//!
//! ```
//! use bevcon_layers::dropout::{dropout, seeded_dropout};
//! use candle_core::{Device, Tensor};
//! # fn main() -> bevcon_layers::Result<()> {
//! let x = Tensor::ones((4, 16), candle_core::DType::F32, &Device::Cpu)?;
//! let a = { let _s = seeded_dropout(7, 0); dropout(&x, 0.5)? };
//! let b = { let _s = seeded_dropout(7, 0); dropout(&x, 0.5)? };
//! assert_eq!(a.to_vec2::<f32>()?, b.to_vec2::<f32>()?);
//! # Ok(())
//! # }
//! ```

use std::cell::RefCell;
use std::marker::PhantomData;

use candle_core::Tensor;
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{LayerError, Result};

/// The stream tag of dropout masks (first 8 bytes of the ChaCha key).
pub const DROPOUT_STREAM: u64 = 0x6265_7663_6472_6f70; // "bevcdrop"

/// The stream tag of [`uniform`]'s numbers (first 8 bytes of the ChaCha key).
pub const NOISE_STREAM: u64 = 0x6265_7663_6e6f_6973; // "bevcnois"

#[derive(Debug, Clone, Copy)]
struct Stream {
    seed: u64,
    step: u64,
    /// Dropout calls so far.
    calls: u64,
    /// `uniform` calls so far.
    draws: u64,
}

thread_local! {
    static STREAM: RefCell<Option<Stream>> = const { RefCell::new(None) };
}

/// While alive, [`dropout`] on this thread draws seeded masks (see the module documentation).
/// Not `Send`: it belongs to the thread that opened it.
#[must_use = "the scope ends when the guard is dropped"]
#[derive(Debug)]
pub struct DropoutScope {
    prev: Option<Stream>,
    _thread: PhantomData<*const ()>,
}

/// Opens a seeded dropout scope for `(seed, step)` on the calling thread; its call counter
/// starts at 0.
pub fn seeded_dropout(seed: u64, step: u64) -> DropoutScope {
    let prev = STREAM.with(|s| s.borrow_mut().replace(Stream { seed, step, calls: 0, draws: 0 }));
    DropoutScope { prev, _thread: PhantomData }
}

impl Drop for DropoutScope {
    fn drop(&mut self) {
        let prev = self.prev.take();
        STREAM.with(|s| *s.borrow_mut() = prev);
    }
}

/// `(seed, step, calls so far)` of the calling thread's scope, if one is open.
pub fn current_scope() -> Option<(u64, u64, u64)> {
    STREAM.with(|s| s.borrow().map(|s| (s.seed, s.step, s.calls)))
}

/// The ChaCha8 stream of one dropout call.
pub fn mask_stream(seed: u64, step: u64, call: u64) -> ChaCha8Rng {
    keyed_stream(DROPOUT_STREAM, seed, step, call)
}

/// The ChaCha8 stream of one [`uniform`] call (`draw` = its index among the scope's `uniform`
/// calls).
pub fn noise_stream(seed: u64, step: u64, draw: u64) -> ChaCha8Rng {
    keyed_stream(NOISE_STREAM, seed, step, draw)
}

fn keyed_stream(tag: u64, seed: u64, step: u64, index: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[0..8].copy_from_slice(&tag.to_le_bytes());
    key[8..16].copy_from_slice(&seed.to_le_bytes());
    key[16..24].copy_from_slice(&step.to_le_bytes());
    key[24..32].copy_from_slice(&index.to_le_bytes());
    ChaCha8Rng::from_seed(key)
}

/// `n` numbers uniform in `[low, high)` (`low < high`, both finite): inside a [`DropoutScope`]
/// from [`noise_stream`]`(seed, step, draw)` (see the module documentation; a function of the
/// seed, the step and the order of the scope's `uniform` calls, independent of its dropout
/// calls), outside one from the thread's generator. `n = 0` draws nothing and counts no call.
pub fn uniform(n: usize, low: f32, high: f32) -> Result<Vec<f32>> {
    if !(low.is_finite() && high.is_finite() && low < high) {
        return Err(LayerError::Config { what: "uniform", reason: format!("want finite low < high, got [{low}, {high})") });
    }
    if n == 0 {
        return Ok(Vec::new());
    }
    let dist = rand::distr::Uniform::new(low, high).map_err(|e| LayerError::Config { what: "uniform", reason: e.to_string() })?;
    let draw = STREAM.with(|s| {
        s.borrow_mut().as_mut().map(|st| {
            let c = (st.seed, st.step, st.draws);
            st.draws += 1;
            c
        })
    });
    Ok(match draw {
        Some((seed, step, d)) => {
            let mut rng = noise_stream(seed, step, d);
            (0..n).map(|_| rng.sample(dist)).collect()
        }
        None => {
            let mut rng = rand::rng();
            (0..n).map(|_| rng.sample(dist)).collect()
        }
    })
}

/// Training-mode dropout with probability `p` in `[0, 1)`: candle's definition (an element is
/// kept when its `U[0, 1)` draw is `>= p`, kept elements are scaled by `1 / (1 - p)`), with the
/// mask from the thread's [`DropoutScope`] when one is open. `p = 0` returns `x`.
pub fn dropout(x: &Tensor, p: f64) -> Result<Tensor> {
    if !(0.0..1.0).contains(&p) {
        return Err(LayerError::Config { what: "dropout", reason: format!("probability must be in [0, 1), got {p}") });
    }
    if p == 0.0 {
        return Ok(x.clone());
    }
    let call = STREAM.with(|s| {
        s.borrow_mut().as_mut().map(|st| {
            let c = (st.seed, st.step, st.calls);
            st.calls += 1;
            c
        })
    });
    let Some((seed, step, call)) = call else {
        return Ok(candle_nn::ops::dropout(x, p as f32)?);
    };
    let mut rng = mask_stream(seed, step, call);
    let uniform = rand::distr::Uniform::new(0f32, 1f32).map_err(|e| LayerError::Config { what: "dropout", reason: e.to_string() })?;
    let pf = p as f32;
    let keep: Vec<u8> = (0..x.elem_count()).map(|_| u8::from(rng.sample(uniform) >= pf)).collect();
    let mask = Tensor::from_vec(keep, x.shape(), x.device())?.to_dtype(x.dtype())?;
    let mask = (mask * (1.0 / (1.0 - p)))?;
    Ok(x.mul(&mask)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn ones(n: usize) -> Tensor {
        Tensor::ones((n,), DType::F32, &Device::Cpu).unwrap()
    }

    fn run(seed: u64, step: u64, calls: usize, n: usize) -> Vec<Vec<f32>> {
        let _s = seeded_dropout(seed, step);
        (0..calls).map(|_| dropout(&ones(n), 0.3).unwrap().to_vec1::<f32>().unwrap()).collect()
    }

    #[test]
    fn masks_are_a_function_of_seed_step_and_call() {
        let a = run(1, 5, 3, 64);
        assert_eq!(a, run(1, 5, 3, 64));
        assert_ne!(a[0], a[1], "each call draws its own mask");
        assert_ne!(a, run(2, 5, 3, 64), "the seed changes the masks");
        assert_ne!(a, run(1, 6, 3, 64), "the step changes the masks");
        assert_eq!(current_scope(), None, "the scope closed");
    }

    #[test]
    fn mask_follows_candles_definition() {
        let n = 100_000;
        let y = run(3, 0, 1, n).remove(0);
        let scale = (1.0 / (1.0 - 0.3f64)) as f32;
        assert!(y.iter().all(|&v| v == 0.0 || v == scale), "kept values are scaled by 1 / (1 - p)");
        let dropped = y.iter().filter(|&&v| v == 0.0).count() as f64 / n as f64;
        assert!((dropped - 0.3).abs() < 0.01, "dropped fraction {dropped}");
        let mut r = mask_stream(3, 0, 0);
        let u = rand::distr::Uniform::new(0f32, 1f32).unwrap();
        for (i, &v) in y.iter().take(1000).enumerate() {
            assert_eq!(v != 0.0, r.sample(u) >= 0.3f32, "element {i}");
        }
    }

    #[test]
    fn scopes_nest_and_count_calls() {
        let outer = seeded_dropout(1, 1);
        dropout(&ones(4), 0.5).unwrap();
        assert_eq!(current_scope(), Some((1, 1, 1)));
        {
            let _inner = seeded_dropout(9, 0);
            assert_eq!(current_scope(), Some((9, 0, 0)));
            dropout(&ones(4), 0.5).unwrap();
        }
        assert_eq!(current_scope(), Some((1, 1, 1)));
        // p = 0 draws nothing
        dropout(&ones(4), 0.0).unwrap();
        assert_eq!(current_scope(), Some((1, 1, 1)));
        drop(outer);
        assert_eq!(current_scope(), None);
        // outside a scope: candle's dropout, same distribution
        let y = dropout(&ones(1000), 0.5).unwrap().to_vec1::<f32>().unwrap();
        assert!(y.iter().all(|&v| v == 0.0 || v == 2.0));
    }

    #[test]
    fn uniform_is_seeded_by_the_scope_and_leaves_the_dropout_masks_alone() {
        let draw = |seed: u64, step: u64| -> (Vec<f32>, Vec<f32>, Vec<f32>) {
            let _s = seeded_dropout(seed, step);
            let a = uniform(64, -1.0, 1.0).unwrap();
            let b = uniform(64, -1.0, 1.0).unwrap();
            (a, b, dropout(&ones(64), 0.3).unwrap().to_vec1::<f32>().unwrap())
        };
        let (a, b, mask) = draw(4, 2);
        assert_eq!((a.clone(), b.clone()), (draw(4, 2).0, draw(4, 2).1), "same (seed, step), same numbers");
        assert_ne!(a, b, "each call draws its own numbers");
        assert_ne!(a, draw(4, 3).0, "the step changes the numbers");
        assert_ne!(a, draw(5, 2).0, "the seed changes the numbers");
        assert!(a.iter().chain(&b).all(|v| (-1.0..1.0).contains(v)));
        assert_eq!(mask, run(4, 2, 1, 64)[0], "drawing noise does not move the dropout masks");
        let mut r = noise_stream(4, 2, 0);
        let u = rand::distr::Uniform::new(-1f32, 1f32).unwrap();
        assert!(a.iter().all(|&v| v == r.sample(u)), "the first call reads noise_stream(seed, step, 0)");
        // outside a scope: the thread's generator, same range; bad ranges are errors
        assert_eq!(current_scope(), None);
        assert!(uniform(100, 2.0, 3.0).unwrap().iter().all(|v| (2.0..3.0).contains(v)));
        assert!(uniform(4, 1.0, 1.0).is_err());
        assert!(uniform(4, 0.0, f32::NAN).is_err());
        assert!(uniform(0, 0.0, 1.0).unwrap().is_empty());
    }

    #[test]
    fn bad_probabilities_are_errors_and_gradients_flow_through_kept_elements() {
        assert!(dropout(&ones(4), 1.0).is_err());
        assert!(dropout(&ones(4), -0.1).is_err());
        let v = candle_core::Var::ones((32,), DType::F32, &Device::Cpu).unwrap();
        let _s = seeded_dropout(0, 0);
        let y = dropout(v.as_tensor(), 0.5).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let g = g.get(v.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(g, y.to_vec1::<f32>().unwrap(), "d(sum(x * mask))/dx = mask");
    }
}
