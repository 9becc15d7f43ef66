//! Transformer building blocks shared by the families: a Linear with the reference's initialisations, the mmcv FFN, mmcv's
//! MultiheadAttention (torch `nn.MultiheadAttention` names), dropout and inverse sigmoid.

use crate::ops::relu;
use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use crate::error::{config_err, shape_err, Result};

/// Checks that `t` has exactly `dims` (`usize::MAX` = any).
fn check_dims(t: &Tensor, what: &'static str, dims: &[usize]) -> Result<()> {
    let d = t.dims();
    if d.len() != dims.len() || d.iter().zip(dims).any(|(a, b)| *b != usize::MAX && a != b) {
        let want: Vec<String> = dims.iter().map(|v| if *v == usize::MAX { "_".to_string() } else { v.to_string() }).collect();
        return Err(shape_err(what, "input", format!("[{}]", want.join(", ")), d));
    }
    Ok(())
}

/// How a [`Linear`] is initialised when it is created fresh (a weight file overrides it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LinearInit {
    /// PyTorch's default: weight and bias `U(-1/sqrt(in), 1/sqrt(in))`.
    Torch,
    /// Xavier-uniform weight, zero bias (the transformer's attention projections).
    Xavier,
    /// Xavier-uniform weight, PyTorch-default bias (the transformer's FFNs: the reference
    /// re-initialises every >1-D parameter of the transformer with Xavier).
    XavierTorchBias,
    /// Zero weight and bias (sampling offsets and attention weights; the offset bias is then
    /// grid-initialised by the model, e.g. BEVFormer's `init_weights`).
    Zeros,
    /// PyTorch-default weight, constant bias (the classifier's prior-0.01 bias).
    TorchConstBias(f64),
}

/// `y = x W^T + b` over the last dimension. Names `weight` (out, in), `bias` (out).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
    in_dim: usize,
    out_dim: usize,
}

impl Linear {
    /// Builds the layer from `vb`.
    pub fn new(in_dim: usize, out_dim: usize, init: LinearInit, vb: VarBuilder) -> Result<Self> {
        let tb = 1.0 / (in_dim as f64).sqrt();
        let xb = (6.0 / (in_dim + out_dim) as f64).sqrt();
        let torch = Init::Uniform { lo: -tb, up: tb };
        let xavier = Init::Uniform { lo: -xb, up: xb };
        let (wi, bi) = match init {
            LinearInit::Torch => (torch, torch),
            LinearInit::Xavier => (xavier, Init::Const(0.0)),
            LinearInit::XavierTorchBias => (xavier, torch),
            LinearInit::Zeros => (Init::Const(0.0), Init::Const(0.0)),
            LinearInit::TorchConstBias(b) => (torch, Init::Const(b)),
        };
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", wi)?;
        let bias = vb.get_with_hints(out_dim, "bias", bi)?;
        Ok(Self { weight, bias, in_dim, out_dim })
    }

    /// The weight `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// `x`: `[..., in]` -> `[..., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        if dims.last() != Some(&self.in_dim) {
            return Err(config_err("Linear input", format!("last dim of {dims:?} must be {}", self.in_dim)));
        }
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let y = x.reshape((rows, self.in_dim))?.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?;
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = self.out_dim;
        Ok(y.reshape(out)?)
    }
}

/// Dropout with probability `p` in training mode, identity otherwise. The mask comes from
/// [`crate::dropout`]: seeded by (seed, step, call) inside a
/// `crate::dropout::seeded_dropout` scope (the CLI's training step opens one), candle's
/// unseeded generator outside.
pub fn dropout(x: &Tensor, p: f64, train: bool) -> Result<Tensor> {
    if train && p > 0.0 {
        Ok(crate::dropout::dropout(x, p)?)
    } else {
        Ok(x.clone())
    }
}

/// The reference's `inverse_sigmoid(x, eps=1e-5)`: `log(max(x, eps) / max(1 - x, eps))` with x
/// clamped to [0, 1]. Any shape.
pub fn inverse_sigmoid(x: &Tensor) -> Result<Tensor> {
    let eps = 1e-5;
    let x = x.clamp(0.0, 1.0)?;
    let x1 = x.clamp(eps, 1.0)?;
    let x2 = x.affine(-1.0, 1.0)?.clamp(eps, 1.0)?;
    Ok(x1.div(&x2)?.log()?)
}

/// mmcv `FFN` (2 fcs, ReLU, dropout): `x + Dropout(Linear(Dropout(ReLU(Linear(x)))))`.
/// Names `layers.0.0` (C -> hidden) and `layers.1` (hidden -> C).
#[derive(Debug, Clone)]
pub struct Ffn {
    fc1: Linear,
    fc2: Linear,
    dropout: f64,
}

impl Ffn {
    /// Builds the FFN (`dims` -> `hidden` -> `dims`).
    pub fn new(dims: usize, hidden: usize, dropout: f64, vb: VarBuilder) -> Result<Self> {
        Self::with_init(dims, hidden, dropout, LinearInit::XavierTorchBias, vb)
    }

    /// [`Ffn::new`] with both linears initialised by `init` (e.g. [`LinearInit::Torch`] for an
    /// FFN outside a transformer's re-initialised layers).
    pub fn with_init(dims: usize, hidden: usize, dropout: f64, init: LinearInit, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc1: Linear::new(dims, hidden, init, vb.pp("layers.0.0"))?, fc2: Linear::new(hidden, dims, init, vb.pp("layers.1"))?, dropout })
    }

    /// `x`: `[B, L, C]` -> `[B, L, C]` (residual included).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        check_dims(x, "Ffn x", &[usize::MAX, usize::MAX, self.fc1.in_dim])?;
        let h = dropout(&relu(&self.fc1.forward(x)?)?, self.dropout, train)?;
        let y = dropout(&self.fc2.forward(&h)?, self.dropout, train)?;
        Ok((x + y)?)
    }
}

/// mmcv `MultiheadAttention` around torch `nn.MultiheadAttention` (batch first here):
/// `q = k = query + query_pos`, `v = query`; attention dropout and output dropout `dropout`;
/// residual. Names `attn.in_proj_weight` (3C, C), `attn.in_proj_bias`, `attn.out_proj`.
#[derive(Debug, Clone)]
pub struct MultiheadAttention {
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: Linear,
    num_heads: usize,
    dims: usize,
    dropout: f64,
}

impl MultiheadAttention {
    /// Builds the attention over `dims` channels with `num_heads` heads.
    pub fn new(dims: usize, num_heads: usize, dropout: f64, vb: VarBuilder) -> Result<Self> {
        let a = vb.pp("attn");
        let xb = (6.0 / (4 * dims) as f64).sqrt();
        let in_proj_weight = a.get_with_hints((3 * dims, dims), "in_proj_weight", Init::Uniform { lo: -xb, up: xb })?;
        let in_proj_bias = a.get_with_hints(3 * dims, "in_proj_bias", Init::Const(0.0))?;
        let out_proj = Linear::new(dims, dims, LinearInit::Xavier, a.pp("out_proj"))?;
        Ok(Self { in_proj_weight, in_proj_bias, out_proj, num_heads, dims, dropout })
    }

    fn proj(&self, x: &Tensor, i: usize) -> Result<Tensor> {
        let c = self.dims;
        let w = self.in_proj_weight.narrow(0, i * c, c)?;
        let b = self.in_proj_bias.narrow(0, i * c, c)?;
        let (bs, l, _) = x.dims3()?;
        Ok(x.reshape((bs * l, c))?.matmul(&w.t()?)?.broadcast_add(&b)?.reshape((bs, l, c))?)
    }

    /// Attention of `query` to other keys (mmcv's call with `key` and `key_pos`; the value is
    /// the key without its position): `q = query + query_pos`, `k = key + key_pos`, `v = key`.
    /// `query`, `query_pos`: `[B, Lq, C]`; `key`, `key_pos`: `[B, Lk, C]` -> `[B, Lq, C]`
    /// (residual on `query` included).
    pub fn forward_kv(&self, query: &Tensor, query_pos: &Tensor, key: &Tensor, key_pos: &Tensor, train: bool) -> Result<Tensor> {
        let (bs, lq, c) = query.dims3()?;
        check_dims(query, "MultiheadAttention query", &[bs, lq, self.dims])?;
        check_dims(query_pos, "MultiheadAttention query_pos", &[bs, lq, self.dims])?;
        let lk = key.dim(1)?;
        check_dims(key, "MultiheadAttention key", &[bs, lk, self.dims])?;
        check_dims(key_pos, "MultiheadAttention key_pos", &[bs, lk, self.dims])?;
        let nh = self.num_heads;
        let hd = c / nh;
        let split = |t: Tensor, l: usize| -> Result<Tensor> { Ok(t.reshape((bs, l, nh, hd))?.transpose(1, 2)?.contiguous()?) };
        let q = split((self.proj(&(query + query_pos)?, 0)? * (1.0 / (hd as f64).sqrt()))?, lq)?;
        let k = split(self.proj(&(key + key_pos)?, 1)?, lk)?;
        let v = split(self.proj(key, 2)?, lk)?;
        let scores = q.matmul(&k.transpose(2, 3)?.contiguous()?)?; // [B, nh, Lq, Lk]
        let attn = crate::ops::softmax(&scores, 3)?;
        let attn = dropout(&attn, self.dropout, train)?;
        let out = attn.matmul(&v)?.transpose(1, 2)?.contiguous()?.reshape((bs, lq, c))?;
        let out = self.out_proj.forward(&out)?;
        Ok((query + dropout(&out, self.dropout, train)?)?)
    }

    /// `query`, `query_pos`: `[B, L, C]` -> `[B, L, C]` (residual included).
    pub fn forward(&self, query: &Tensor, query_pos: &Tensor, train: bool) -> Result<Tensor> {
        let (bs, l, c) = query.dims3()?;
        check_dims(query, "MultiheadAttention query", &[bs, l, self.dims])?;
        check_dims(query_pos, "MultiheadAttention query_pos", &[bs, l, self.dims])?;
        let nh = self.num_heads;
        let hd = c / nh;
        let qk_in = (query + query_pos)?;
        let split = |t: Tensor| -> Result<Tensor> { Ok(t.reshape((bs, l, nh, hd))?.transpose(1, 2)?.contiguous()?) };
        let q = split((self.proj(&qk_in, 0)? * (1.0 / (hd as f64).sqrt()))?)?;
        let k = split(self.proj(&qk_in, 1)?)?;
        let v = split(self.proj(query, 2)?)?;
        let scores = q.matmul(&k.transpose(2, 3)?.contiguous()?)?; // [B, nh, L, L]
        let attn = crate::ops::softmax(&scores, 3)?;
        let attn = dropout(&attn, self.dropout, train)?;
        let out = attn.matmul(&v)?.transpose(1, 2)?.contiguous()?.reshape((bs, l, c))?;
        let out = self.out_proj.forward(&out)?;
        Ok((query + dropout(&out, self.dropout, train)?)?)
    }
}

/// Softmax over the last dimension with a real backward.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    let d = x.rank() - 1;
    Ok(crate::ops::softmax(x, d)?)
}
