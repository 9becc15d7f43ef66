//! Denoising queries (**not Sparse4D v1**: Sparse4D v3's instance denoising after DN-DETR /
//! DINO, single frame here; the `denoising` config section, [`DenoisingConfig`], off by
//! default): the noisy copies of the ground-truth boxes as extra training queries, with their
//! targets known without matching.
//!
//! Layout of one sample's `Q = groups x kinds x m` queries (`kinds` = 2 with negatives, else 1;
//! `m` = the most boxes of a sample of the batch within `target_range`): query
//! `(g kinds + k) m + j` is copy `g` of box `j`, `k = 0` positive, `k = 1` negative. Rows of a
//! sample with fewer than `m` boxes are padding (neutral anchors, weight 0 in both losses).
//!
//! The noise (see [`DenoisingConfig`] for its scaling) is drawn in one
//! [`bevcon_layers::dropout::uniform`] call per batch, 7 numbers per query in the order above
//! (centre along the heading, across it, z; log w, log l, log h; yaw), so it is a function of
//! the training step's (seed, step) scope: a resumed run draws the same queries.
//!
//! The passes through the decoder are [`crate::view::Sparse4dView::denoise`] (the learned
//! queries never read a denoising query; nothing of it runs at inference) and the losses
//! [`crate::head::Sparse4dHead::denoising_losses`].

use bevcon_core::targets::BoxTargets;
use bevcon_heads::set::{SetLossConfig, SetTargets};
use bevcon_layers::dropout::uniform;
use candle_core::{DType, Tensor};

pub use crate::config::DenoisingConfig;
use crate::anchor::anchors_of_targets;
use crate::config::ANCHOR_SIZE;
use crate::error::{config_err, Result};
use bevcon_heads::box_code::CODE_SIZE;

/// Noise values drawn per query.
pub const NOISE_PER_QUERY: usize = 7;

/// The denoising queries of a batch and their targets (host-side rows in the query layout of
/// the module documentation, `B x Q` rows).
#[derive(Debug, Clone)]
pub struct DnQueries {
    /// `[B, Q, 11]` initial anchors (on the device and dtype of `like`: the anchors variable's).
    pub anchor: Tensor,
    /// Queries per sample, `Q`.
    pub per_sample: usize,
    /// Boxes per sample (`m`, the most of a sample).
    pub boxes_per_sample: usize,
    /// `B x Q` class labels: a positive its box's class, a negative or padding `num_classes`
    /// (background).
    pub labels: Vec<u32>,
    /// `B x Q` classification weights: 1, 0 for padding.
    pub cls_weights: Vec<f32>,
    /// `B x Q x 10` box-code targets (the heads' code of the box, `encode_box`) of the
    /// positives, 0 elsewhere.
    pub codes: Vec<f32>,
    /// `B x Q x 10` L1 weights: the set loss's per-target code weights
    /// (`SetLossConfig::target_weights`: `loss.reg_weights`, the class-wise replacements of
    /// `loss.class_reg_weights`, 0 for an unknown velocity) on positives, 0 elsewhere.
    pub code_weights: Vec<f32>,
    /// Positive queries (`groups x` the boxes of the batch), the losses' normaliser.
    pub num_pos: usize,
}

/// Builds the denoising queries of `targets` (one per sample, **already filtered** to
/// `target_range`) with `cfg`'s noise and `loss`'s code weights, on the device and dtype of
/// `like`. `None` when the batch has no box (nothing to denoise). Draws
/// `B x Q x` [`NOISE_PER_QUERY`] numbers from the current seeded scope (one `uniform` call).
pub fn build_queries(cfg: &DenoisingConfig, num_classes: usize, loss: &SetLossConfig, targets: &[BoxTargets], like: &Tensor) -> Result<Option<DnQueries>> {
    cfg.validate()?;
    let b = targets.len();
    let m = targets.iter().map(|t| t.len()).max().unwrap_or(0);
    if m == 0 {
        return Ok(None);
    }
    let gts = SetTargets::of_batch(targets, num_classes)?;
    let kinds = if cfg.negatives { 2 } else { 1 };
    let q = cfg.groups * kinds * m;
    let noise = uniform(b * q * NOISE_PER_QUERY, -1.0, 1.0)?;
    let (cn, sn, yn) = (cfg.center_noise as f32, cfg.size_noise as f32, cfg.yaw_noise_deg.to_radians() as f32);
    let mut anchors = Vec::with_capacity(b * q * ANCHOR_SIZE);
    let mut labels = Vec::with_capacity(b * q);
    let mut cls_weights = Vec::with_capacity(b * q);
    let mut codes = vec![0f32; b * q * CODE_SIZE];
    let mut code_weights = vec![0f32; b * q * CODE_SIZE];
    let mut pad = [0f32; ANCHOR_SIZE];
    pad[7] = 1.0;
    let mut num_pos = 0;
    for (s, (t, g)) in targets.iter().zip(&gts).enumerate() {
        let n = t.len();
        let rows: Vec<f32> = if n == 0 { Vec::new() } else { anchors_of_targets(t, like)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1()? };
        for gi in 0..cfg.groups {
            for k in 0..kinds {
                for j in 0..m {
                    let row = s * q + (gi * kinds + k) * m + j;
                    if j >= n {
                        anchors.extend_from_slice(&pad);
                        labels.push(num_classes as u32);
                        cls_weights.push(0.0);
                        continue;
                    }
                    let u = &noise[row * NOISE_PER_QUERY..(row + 1) * NOISE_PER_QUERY];
                    let mut a = [0f32; ANCHOR_SIZE];
                    a.copy_from_slice(&rows[j * ANCHOR_SIZE..(j + 1) * ANCHOR_SIZE]);
                    // centre: fractions of (l along the heading, w across it, h), in the box frame
                    let frac = |v: f32| if k == 0 { v * cn } else { v.signum() * (1.0 + v.abs()) * cn };
                    let (w, l, h) = (a[3].exp(), a[4].exp(), a[5].exp());
                    let (sin, cos) = (a[6], a[7]);
                    let (dl, dw, dh) = (frac(u[0]) * l, frac(u[1]) * w, frac(u[2]) * h);
                    a[0] += dl * cos - dw * sin;
                    a[1] += dl * sin + dw * cos;
                    a[2] += dh;
                    for v in 0..3 {
                        a[3 + v] += u[3 + v] * sn;
                    }
                    let d = u[6] * yn;
                    let (sd, cd) = d.sin_cos();
                    a[6] = sin * cd + cos * sd;
                    a[7] = cos * cd - sin * sd;
                    a[8..11].fill(0.0);
                    anchors.extend_from_slice(&a);
                    cls_weights.push(1.0);
                    if k == 0 {
                        labels.push(g.labels[j]);
                        let wts = loss.target_weights(g.labels[j], g.velocity_valid[j]);
                        codes[row * CODE_SIZE..(row + 1) * CODE_SIZE].copy_from_slice(&g.codes[j]);
                        code_weights[row * CODE_SIZE..(row + 1) * CODE_SIZE].copy_from_slice(&wts);
                        num_pos += 1;
                    } else {
                        labels.push(num_classes as u32);
                    }
                }
            }
        }
    }
    if anchors.len() != b * q * ANCHOR_SIZE {
        return Err(config_err("denoising", format!("built {} anchor values, want {}", anchors.len(), b * q * ANCHOR_SIZE)));
    }
    let anchor = Tensor::from_vec(anchors, (b, q, ANCHOR_SIZE), like.device())?.to_dtype(like.dtype())?;
    Ok(Some(DnQueries { anchor, per_sample: q, boxes_per_sample: m, labels, cls_weights, codes, code_weights, num_pos }))
}
