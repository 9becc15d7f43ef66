//! A small deterministic model for the engine tests: a two-layer MLP regression on seeded
//! synthetic data with a seeded per-epoch data order, input noise from a checkpointed RNG
//! (reseeded after every step, one stream per micro-batch), and an EMA twin saved as an extra
//! set.
#![allow(dead_code)]

use bevcon_train::{BoxError, DataSource, LossTerms, StepContext, TensorMap, TrainTask};
use candle_core::{DType, Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

pub const IN: usize = 4;
pub const HIDDEN: usize = 8;

/// Named MLP variables initialised from `seed`.
pub fn mlp_vars(seed: u64) -> Vec<(String, Var)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut mk = |name: &str, shape: &[usize], scale: f32| {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| (rng.random::<f32>() * 2.0 - 1.0) * scale).collect();
        (name.to_string(), Var::from_vec(v, shape, &Device::Cpu).unwrap())
    };
    vec![
        mk("img_backbone.fc1.weight", &[HIDDEN, IN], 0.5),
        mk("img_backbone.fc1.bias", &[HIDDEN], 0.1),
        mk("head.fc2.weight", &[1, HIDDEN], 0.5),
        mk("head.fc2.bias", &[1], 0.1),
    ]
}

pub fn get<'a>(vars: &'a [(String, Var)], name: &str) -> &'a Var {
    &vars.iter().find(|(n, _)| n == name).unwrap().1
}

/// Forward of the MLP on x (N, IN) -> (N, 1).
pub fn forward(vars: &[(String, Var)], x: &Tensor) -> candle_core::Result<Tensor> {
    let w1 = get(vars, "img_backbone.fc1.weight").as_tensor();
    let b1 = get(vars, "img_backbone.fc1.bias").as_tensor();
    let w2 = get(vars, "head.fc2.weight").as_tensor();
    let b2 = get(vars, "head.fc2.bias").as_tensor();
    let h = x.matmul(&w1.t()?)?.broadcast_add(b1)?.relu()?;
    h.matmul(&w2.t()?)?.broadcast_add(b2)
}

/// 64 seeded samples, batches of 8, order shuffled per epoch by ChaCha8(seed ^ epoch).
pub struct SynthData {
    xs: Vec<[f32; IN]>,
    ys: Vec<f32>,
    batch: usize,
    seed: u64,
    order: Vec<usize>,
    cursor: usize,
    pub seeks: Vec<(u64, u64)>,
}

impl SynthData {
    pub fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for _ in 0..64 {
            let x: [f32; IN] = std::array::from_fn(|_| rng.random::<f32>() * 2.0 - 1.0);
            ys.push(x[0] * 0.7 - x[1] * x[2] + 0.3 * x[3].sin());
            xs.push(x);
        }
        Self { xs, ys, batch: 8, seed, order: Vec::new(), cursor: 0, seeks: Vec::new() }
    }
}

pub struct Batch {
    pub x: Tensor,
    pub y: Tensor,
}

impl DataSource for SynthData {
    type Batch = Batch;
    fn batches_per_epoch(&self) -> u64 {
        (self.xs.len() / self.batch) as u64
    }
    fn seek(&mut self, epoch: u64, step: u64) -> Result<(), BoxError> {
        let mut order: Vec<usize> = (0..self.xs.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(self.seed ^ (epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15))));
        self.order = order;
        self.cursor = step as usize * self.batch;
        self.seeks.push((epoch, step));
        Ok(())
    }
    fn next_batch(&mut self) -> Result<Batch, BoxError> {
        let idx = &self.order[self.cursor..self.cursor + self.batch];
        self.cursor += self.batch;
        let x: Vec<f32> = idx.iter().flat_map(|&i| self.xs[i]).collect();
        let y: Vec<f32> = idx.iter().map(|&i| self.ys[i]).collect();
        Ok(Batch { x: Tensor::from_vec(x, (self.batch, IN), &Device::Cpu)?, y: Tensor::from_vec(y, (self.batch, 1), &Device::Cpu)? })
    }
    fn batch_samples(&self, b: &Batch) -> usize {
        b.x.dims()[0]
    }
}

/// The MLP task: MSE ("mse") plus a weighted L2 term ("l2"), input noise from a ChaCha RNG
/// (checkpointed), EMA twin (checkpointed as set "ema"), optional NaN injection.
pub struct MlpTask {
    pub vars: Vec<(String, Var)>,
    pub rng: ChaCha8Rng,
    pub ema: TensorMap,
    pub after_steps: u64,
    /// Make term `nan_term` NaN at this global step.
    pub nan_at: Option<u64>,
    pub nan_term: &'static str,
    pub validations: u64,
}

impl MlpTask {
    pub fn new(vars: Vec<(String, Var)>, rng_seed: u64) -> Self {
        let ema = vars.iter().map(|(n, v)| (n.clone(), v.as_detached_tensor().copy().unwrap())).collect();
        Self { vars, rng: ChaCha8Rng::seed_from_u64(rng_seed), ema, after_steps: 0, nan_at: None, nan_term: "mse", validations: 0 }
    }
}

impl TrainTask for MlpTask {
    type Batch = Batch;
    fn losses(&self, b: &Batch, ctx: &StepContext) -> Result<LossTerms, BoxError> {
        // Input noise from the step's RNG state (advanced in `after_step`), one stream per
        // micro-batch.
        let mut rng = self.rng.clone();
        rng.set_stream(ctx.micro_batch as u64);
        let n = b.x.elem_count();
        let noise: Vec<f32> = (0..n).map(|_| (rng.random::<f32>() - 0.5) * 0.1).collect();
        let x = (&b.x + Tensor::from_vec(noise, b.x.dims(), &Device::Cpu)?)?;
        let pred = forward(&self.vars, &x)?;
        let mut mse = (pred - &b.y)?.sqr()?.mean_all()?;
        let mut l2 = get(&self.vars, "head.fc2.weight").as_tensor().sqr()?.sum_all()?;
        if self.nan_at == Some(ctx.step) {
            let nan = Tensor::new(f32::NAN, &Device::Cpu)?;
            if self.nan_term == "mse" {
                mse = (mse + nan)?;
            } else {
                l2 = (l2 + nan)?;
            }
        }
        let l2_value = l2.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        Ok(LossTerms::new().with("mse", mse).with_weighted("l2", 0.01, l2).with_logs([("l2.weighted".to_string(), 0.01 * l2_value)]))
    }
    fn after_step(&mut self, _ctx: &StepContext) -> Result<(), BoxError> {
        self.after_steps += 1;
        self.rng = ChaCha8Rng::seed_from_u64(self.rng.random());
        for (n, v) in &self.vars {
            let e = self.ema.get(n).ok_or("missing ema")?;
            let next = ((e * 0.9)? + (v.as_tensor() * 0.1)?)?;
            self.ema.insert(n.clone(), next);
        }
        Ok(())
    }
    fn validate(&mut self, ctx: &StepContext) -> Result<Option<Vec<(String, f64)>>, BoxError> {
        self.validations += 1;
        let w = get(&self.vars, "head.fc2.weight").as_tensor().sqr()?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        Ok(Some(vec![("w2_norm_sq".into(), w), ("step".into(), ctx.step as f64)]))
    }
    fn extra_state(&self) -> Result<BTreeMap<String, TensorMap>, BoxError> {
        Ok(BTreeMap::from([("ema".to_string(), self.ema.clone())]))
    }
    fn load_extra_state(&mut self, sets: &BTreeMap<String, TensorMap>) -> Result<(), BoxError> {
        self.ema = sets.get("ema").ok_or("no ema set")?.clone();
        Ok(())
    }
    fn rng_state(&self) -> Result<BTreeMap<String, Vec<u8>>, BoxError> {
        let mut b = self.rng.get_seed().to_vec();
        b.extend(self.rng.get_stream().to_le_bytes());
        b.extend(self.rng.get_word_pos().to_le_bytes());
        Ok(BTreeMap::from([("noise".to_string(), b)]))
    }
    fn load_rng_state(&mut self, s: &BTreeMap<String, Vec<u8>>) -> Result<(), BoxError> {
        let b = s.get("noise").ok_or("no rng")?;
        if b.len() != 32 + 8 + 16 {
            return Err("bad rng state".into());
        }
        let seed: [u8; 32] = b[..32].try_into()?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(u64::from_le_bytes(b[32..40].try_into()?));
        rng.set_word_pos(u128::from_le_bytes(b[40..56].try_into()?));
        self.rng = rng;
        Ok(())
    }
}

/// Bit patterns of every variable.
pub fn var_bits(vars: &[(String, Var)]) -> Vec<(String, Vec<u32>)> {
    vars.iter().map(|(n, v)| (n.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|f| f.to_bits()).collect())).collect()
}

pub fn tensor_bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|f| f.to_bits()).collect()
}
