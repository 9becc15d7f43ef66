//! Shared test helpers: small configs, a synthetic camera ring, random inputs and targets.
#![allow(dead_code)]

use bevcon_bevformer::config::{BevFormerConfig, DecoderConfig, EncoderConfig};
use bevcon_core::detector::{DetectorInput, FrameInput};
use bevcon_core::rig::RigTensors;
use bevcon_core::targets::BoxTargets;
use bevcon_layers::fpn::FpnConfig;
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::ResNetConfig;
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The tiny structure at test size: R50 bottlenecks with 8 base channels (C5 = 256), FPN to
/// 32 channels, 2 cameras, 8x8 BEV over +-51.2 m, 2 + 2 layers, 24 queries.
pub fn small_cfg() -> BevFormerConfig {
    let tiny = BevFormerConfig::tiny();
    BevFormerConfig {
        img_backbone: ResNetConfig { base_channels: 8, norm: BatchNormConfig::frozen(), ..tiny.img_backbone.clone() },
        img_neck: FpnConfig { in_channels: vec![256], out_channels: 32, ..tiny.img_neck.clone() },
        embed_dims: 32,
        num_cams: 2,
        bev_h: 8,
        bev_w: 8,
        input_hw: None,
        encoder: EncoderConfig { num_layers: 2, num_heads: 4, ffn_dims: 64, ..EncoderConfig::default() },
        decoder: DecoderConfig { num_layers: 2, num_heads: 4, ffn_dims: 64, ..DecoderConfig::default() },
        num_query: 24,
        ..tiny
    }
}

/// `[4][4]` row-major matrix helpers.
pub type M4 = [[f64; 4]; 4];

/// BEV frame -> image of a pinhole camera at height 1.5 m at the ego origin, looking along
/// `yaw` (rad, 0 = +x), horizontal field of view `fov`, image `(h, w)`.
pub fn bev_to_img(yaw: f64, fov: f64, hw: (usize, usize)) -> M4 {
    let (h, w) = (hw.0 as f64, hw.1 as f64);
    let f = w / 2.0 / (fov / 2.0).tan();
    let fwd = [yaw.cos(), yaw.sin(), 0.0];
    let right = [yaw.sin(), -yaw.cos(), 0.0];
    let down = [0.0, 0.0, -1.0];
    let c = [0.0, 0.0, 1.5];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let row = |a: [f64; 3]| [a[0], a[1], a[2], -dot(a, c)];
    let (r, d, z) = (row(right), row(down), row(fwd));
    let mut m = [[0.0; 4]; 4];
    for k in 0..4 {
        m[0][k] = f * r[k] + w / 2.0 * z[k];
        m[1][k] = f * d[k] + h / 2.0 * z[k];
        m[2][k] = z[k];
    }
    m[3][3] = 1.0;
    m
}

/// A rig of `n` cameras evenly spaced in yaw (camera 0 looks along +x), fov 70 degrees.
pub fn ring_rig(b: usize, n: usize, hw: (usize, usize), dev: &Device) -> RigTensors {
    let mut m = Vec::new();
    for _ in 0..b {
        for i in 0..n {
            let yaw = i as f64 * 2.0 * std::f64::consts::PI / n as f64;
            let mm = bev_to_img(yaw, 70f64.to_radians(), hw);
            m.extend(mm.iter().flatten().map(|&x| x as f32));
        }
    }
    let eye3: Vec<f32> = (0..b * n).flat_map(|_| [1f32, 0., 0., 0., 1., 0., 0., 0., 1.]).collect();
    let eye4 = |k: usize| -> Vec<f32> { (0..k).flat_map(|_| [1f32, 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.]).collect() };
    RigTensors {
        intrinsics: Tensor::from_vec(eye3.clone(), (b, n, 3, 3), dev).unwrap(),
        cam_to_bev: Tensor::from_vec(eye4(b * n), (b, n, 4, 4), dev).unwrap(),
        img_aug: Tensor::from_vec(eye3, (b, n, 3, 3), dev).unwrap(),
        bev_aug: Tensor::from_vec(eye4(b), (b, 4, 4), dev).unwrap(),
        bev_to_img: Tensor::from_vec(m, (b, n, 4, 4), dev).unwrap(),
        image_hw: hw,
    }
}

/// Uniform random tensor in [-1, 1) from a seed.
pub fn rand_tensor(shape: &[usize], seed: u64, dev: &Device) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, dev).unwrap()
}

/// `n` random boxes inside +-30 m, labels in 0..10, first box with unknown velocity.
pub fn random_targets(n: usize, seed: u64, dev: &Device) -> BoxTargets {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rows = Vec::new();
    let mut labels = Vec::new();
    for _ in 0..n {
        rows.extend([
            rng.random_range(-30.0f32..30.0),
            rng.random_range(-30.0f32..30.0),
            rng.random_range(-1.5f32..1.0),
            rng.random_range(0.5f32..3.0),
            rng.random_range(0.5f32..6.0),
            rng.random_range(0.8f32..3.0),
            rng.random_range(-3.1f32..3.1),
            rng.random_range(-5.0f32..5.0),
            rng.random_range(-5.0f32..5.0),
        ]);
        labels.push(rng.random_range(0u32..10));
    }
    BoxTargets {
        boxes: Tensor::from_vec(rows, (n, 9), dev).unwrap(),
        labels,
        velocity_valid: (0..n).map(|i| i != 0).collect(),
        instance_ids: (0..n as u64).collect(),
    }
}

/// A single-frame detector input of random images.
pub fn frame_input(cfg: &BevFormerConfig, b: usize, hw: (usize, usize), seed: u64, dev: &Device) -> DetectorInput {
    let n = cfg.num_cams;
    DetectorInput {
        current: FrameInput::new(rand_tensor(&[b, n, 3, hw.0, hw.1], seed, dev), ring_rig(b, n, hw, dev)),
        previous: Vec::new(),
    }
}

/// `[b, 4, 4]` transform: rotation by `yaw` about z then translation `(tx, ty)`.
pub fn se2(b: usize, yaw: f64, tx: f64, ty: f64, dev: &Device) -> Tensor {
    let (c, s) = (yaw.cos() as f32, yaw.sin() as f32);
    let m = [c, -s, 0., tx as f32, s, c, 0., ty as f32, 0., 0., 1., 0., 0., 0., 0., 1.];
    let v: Vec<f32> = (0..b).flat_map(|_| m).collect();
    Tensor::from_vec(v, (b, 4, 4), dev).unwrap()
}

/// A `VarMap` backend whose fresh variables are drawn from a seeded RNG (candle's CPU RNG
/// cannot be seeded), in the order the model requests them: the same model gets the same
/// initial weights on every run.
pub struct SeededBackend {
    /// The variables, as a normal `VarMap` (for optimisers and `init_weights`).
    pub map: candle_nn::VarMap,
    rng: std::sync::Mutex<ChaCha8Rng>,
}

impl SeededBackend {
    /// A backend filling `map` from `seed`.
    pub fn new(map: candle_nn::VarMap, seed: u64) -> Self {
        Self { map, rng: std::sync::Mutex::new(ChaCha8Rng::seed_from_u64(seed)) }
    }
}

impl candle_nn::var_builder::SimpleBackend for SeededBackend {
    fn get(&self, s: candle_core::Shape, name: &str, h: candle_nn::Init, dtype: candle_core::DType, dev: &Device) -> candle_core::Result<Tensor> {
        let mut data = self.map.data().lock().unwrap();
        if let Some(v) = data.get(name) {
            return Ok(v.as_tensor().clone());
        }
        let n = s.elem_count();
        let mut rng = self.rng.lock().unwrap();
        let normal = |rng: &mut ChaCha8Rng| -> f64 {
            let u1: f64 = rng.random_range(1e-12..1.0);
            let u2: f64 = rng.random_range(0.0..1.0);
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        };
        let v: Vec<f32> = match h {
            candle_nn::Init::Const(c) => vec![c as f32; n],
            candle_nn::Init::Randn { mean, stdev } => (0..n).map(|_| (mean + stdev * normal(&mut rng)) as f32).collect(),
            candle_nn::Init::Uniform { lo, up } => (0..n).map(|_| rng.random_range(lo..up.max(lo + 1e-12)) as f32).collect(),
            candle_nn::Init::Kaiming { dist, fan, non_linearity } => {
                let std = non_linearity.gain() / (fan.for_shape(&s) as f64).sqrt();
                match dist {
                    candle_nn::init::NormalOrUniform::Normal => (0..n).map(|_| (std * normal(&mut rng)) as f32).collect(),
                    candle_nn::init::NormalOrUniform::Uniform => {
                        let b = 3f64.sqrt() * std;
                        (0..n).map(|_| rng.random_range(-b..b) as f32).collect()
                    }
                }
            }
        };
        let t = Tensor::from_vec(v, s, dev)?.to_dtype(dtype)?;
        let var = candle_core::Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: candle_core::DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("SeededBackend: no unchecked get of {name}")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map.data().lock().unwrap().contains_key(name)
    }
}

/// A fresh, initialised model whose initial weights depend only on `seed`.
pub fn seeded_model(cfg: &BevFormerConfig, seed: u64) -> (bevcon_bevformer::BevFormer, candle_nn::VarMap) {
    let map = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_backend(Box::new(SeededBackend::new(map.clone(), seed)), candle_core::DType::F32, Device::Cpu);
    let m = bevcon_bevformer::BevFormer::new(cfg, vb).unwrap();
    m.init_weights(&map).unwrap();
    (m, map)
}
