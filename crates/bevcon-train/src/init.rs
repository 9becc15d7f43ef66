//! Seeded variable initialisation: a [`VarMap`] whose new variables draw their initial values
//! from a ChaCha8 stream keyed by (seed, variable name).
//!
//! candle's CPU generator cannot be seeded (`Device::Cpu.set_seed` fails and `Tensor::rand` /
//! `randn` use the thread's generator), so a model built through `VarBuilder::from_varmap`
//! differs from run to run. [`SeededVarMap`] is a [`SimpleBackend`] over a `VarMap` that
//! creates each variable exactly as `VarMap::get` does, except that random hints draw from
//! [`name_stream`]`(seed, name)`: the values depend only on the seed, the name, the shape, the
//! hint and the dtype, never on construction order, threads or what else the model holds.
//!
//! Every [`Init`] keeps candle's definition (`candle_nn::init`, PyTorch's `torch.nn.init`):
//!
//! - `Const(c)`: candle's own `Init::var` (zeros, ones, `ones * c`); no randomness.
//! - `Randn { mean, stdev }`: `rand_distr::Normal(mean, stdev)` (candle's CPU sampler).
//! - `Uniform { lo, up }`: `rand::distr::Uniform(lo, up)`, i.e. `[lo, up)`.
//! - `Kaiming { dist, fan, non_linearity }`: `std = gain / sqrt(fan)` with candle's public
//!   [`FanInOut::for_shape`](candle_nn::init::FanInOut::for_shape) and
//!   [`NonLinearity::gain`](candle_nn::init::NonLinearity::gain); `Normal(0, std)` or
//!   `Uniform(-sqrt(3) std, sqrt(3) std)`.
//!
//! F32 samples in f32 and F64 in f64, as candle's CPU backend; F16 and BF16 sample in f32 and
//! convert, so a half-precision model starts from the f32 model's weights of the same seed,
//! rounded (mixed-precision runs are then comparable to the f32 run, step 1 included). A variable already in the map is returned as it is (its shape must match), like
//! `VarMap::get`, so weights loaded before or after the build are kept. The `VarMap` stays the
//! single owner of the variables: checkpoints, the optimizer and an EMA twin read it as before.
//!
//! ```
//! use bevcon_train::init::SeededVarMap;
//! use candle_core::{DType, Device};
//! use candle_nn::VarMap;
//! # fn main() -> candle_core::Result<()> {
//! let (a, b) = (VarMap::new(), VarMap::new());
//! let la = candle_nn::linear(4, 3, SeededVarMap::new(&a, 7).var_builder(DType::F32, &Device::Cpu).pp("fc"))?;
//! let lb = candle_nn::linear(4, 3, SeededVarMap::new(&b, 7).var_builder(DType::F32, &Device::Cpu).pp("fc"))?;
//! let (wa, wb) = (la.weight().to_vec2::<f32>()?, lb.weight().to_vec2::<f32>()?);
//! assert_eq!(wa, wb); // same seed, same name: the same values
//! # Ok(())
//! # }
//! ```

use std::collections::HashMap;
use std::sync::{Mutex, MutexGuard};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The stream tag of variable initialisation (first 8 bytes of the ChaCha key), so that no
/// other seeded stream of the project (loader, augmentation, dropout) shares its keys.
pub const INIT_STREAM: u64 = 0x6265_7663_696e_6974; // "bevcinit"

/// A [`VarMap`] whose new variables are drawn from ChaCha8 streams keyed by (seed, name).
/// Cloning is cheap and shares the map.
#[derive(Clone)]
pub struct SeededVarMap {
    varmap: VarMap,
    seed: u64,
}

impl std::fmt::Debug for SeededVarMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SeededVarMap").field("seed", &self.seed).finish_non_exhaustive()
    }
}

impl SeededVarMap {
    /// Wraps `varmap` (shared, not copied: variables created through this store land in it).
    pub fn new(varmap: &VarMap, seed: u64) -> Self {
        Self { varmap: varmap.clone(), seed }
    }

    /// A `VarBuilder` at the root over this store (`VarBuilder::from_backend`).
    pub fn var_builder(&self, dtype: DType, dev: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), dtype, dev.clone())
    }

    /// The map the variables live in.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }
}

/// `SeededVarMap::new(varmap, seed).var_builder(dtype, dev)`.
pub fn seeded_var_builder(varmap: &VarMap, seed: u64, dtype: DType, dev: &Device) -> VarBuilder<'static> {
    SeededVarMap::new(varmap, seed).var_builder(dtype, dev)
}

fn lock(m: &Mutex<HashMap<String, Var>>) -> MutexGuard<'_, HashMap<String, Var>> {
    // A poisoned lock only means another thread panicked while holding it; the map itself is
    // a plain HashMap and stays consistent.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut data = lock(self.varmap.data());
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", var.shape())
            }
            return Ok(var.as_tensor().clone());
        }
        let mut rng = name_stream(self.seed, name);
        let var = init_var(h, &s, dtype, dev, &mut rng).map_err(|e| e.context(format!("initialising `{name}`")))?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("`get_unchecked` does not make sense for a seeded VarMap (`{name}`), use `get`.")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        lock(self.varmap.data()).contains_key(name)
    }
}

/// 64-bit FNV-1a of `bytes` from the offset basis `basis`.
fn fnv1a(bytes: &[u8], basis: u64) -> u64 {
    bytes.iter().fold(basis, |h, &b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

/// The ChaCha8 stream of variable `name` under `seed`: key = [`INIT_STREAM`], seed and two
/// independent 64-bit FNV-1a hashes of the name (little endian). Stable across platforms,
/// Rust versions and runs.
pub fn name_stream(seed: u64, name: &str) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[0..8].copy_from_slice(&INIT_STREAM.to_le_bytes());
    key[8..16].copy_from_slice(&seed.to_le_bytes());
    key[16..24].copy_from_slice(&fnv1a(name.as_bytes(), 0xcbf2_9ce4_8422_2325).to_le_bytes());
    key[24..32].copy_from_slice(&fnv1a(name.as_bytes(), 0x6c62_272e_07bb_0142).to_le_bytes());
    ChaCha8Rng::from_seed(key)
}

/// The standard deviation candle's `Init::Kaiming` uses for `shape`: `gain / sqrt(fan)`.
pub fn kaiming_std(fan: candle_nn::init::FanInOut, non_linearity: candle_nn::init::NonLinearity, shape: &Shape) -> f64 {
    non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt()
}

/// A new variable of `shape` following `init` (candle's definitions, see the module
/// documentation), random values drawn from `rng` in row-major order.
pub fn init_var<R: Rng>(init: Init, shape: &Shape, dtype: DType, dev: &Device, rng: &mut R) -> candle_core::Result<Var> {
    match init {
        Init::Const(_) => init.var(shape.clone(), dtype, dev),
        Init::Randn { mean, stdev } => Var::from_tensor(&sample(Dist::Normal { mean, std: stdev }, shape, dtype, dev, rng)?),
        Init::Uniform { lo, up } => Var::from_tensor(&sample(Dist::Uniform { lo, up }, shape, dtype, dev, rng)?),
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = kaiming_std(fan, non_linearity, shape);
            let d = match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    Dist::Uniform { lo: -bound, up: bound }
                }
                NormalOrUniform::Normal => Dist::Normal { mean: 0.0, std },
            };
            Var::from_tensor(&sample(d, shape, dtype, dev, rng)?)
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Dist {
    Normal { mean: f64, std: f64 },
    Uniform { lo: f64, up: f64 },
}

fn draw<T, R>(d: Dist, n: usize, rng: &mut R) -> candle_core::Result<Vec<T>>
where
    T: rand::distr::uniform::SampleUniform + rand_distr::num_traits::Float,
    rand_distr::StandardNormal: rand::distr::Distribution<T>,
    R: Rng,
{
    let cast = |v: f64| <T as rand_distr::num_traits::NumCast>::from(v).ok_or_else(|| candle_core::Error::Msg(format!("{v} does not fit the dtype")));
    match d {
        Dist::Normal { mean, std } => {
            let normal = rand_distr::Normal::new(cast(mean)?, cast(std)?).map_err(candle_core::Error::wrap)?;
            Ok((0..n).map(|_| rng.sample(normal)).collect())
        }
        Dist::Uniform { lo, up } => {
            let uniform = rand::distr::Uniform::new(cast(lo)?, cast(up)?).map_err(candle_core::Error::wrap)?;
            Ok((0..n).map(|_| rng.sample(&uniform)).collect())
        }
    }
}

fn sample<R: Rng>(d: Dist, shape: &Shape, dtype: DType, dev: &Device, rng: &mut R) -> candle_core::Result<Tensor> {
    let n = shape.elem_count();
    match dtype {
        DType::F32 => Tensor::from_vec(draw::<f32, R>(d, n, rng)?, shape, dev),
        DType::F64 => Tensor::from_vec(draw::<f64, R>(d, n, rng)?, shape, dev),
        DType::F16 | DType::BF16 => Tensor::from_vec(draw::<f32, R>(d, n, rng)?, shape, dev)?.to_dtype(dtype),
        other => Err(candle_core::Error::UnsupportedDTypeForOp(other, "seeded random init")),
    }
}
