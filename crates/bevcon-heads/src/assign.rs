//! Hungarian matching of set predictions to ground truth (the references' `HungarianAssigner3D`,
//! BEVFormer's and Sparse4D's):
//! cost = `cls_weight * focal cost + reg_weight * L1` over the first 8 code dims, solved with
//! `lsap` on f64 costs, on the host, from detached values.

use crate::box_code::CODE_SIZE;
use crate::error::{HeadsError, Result};

/// The matching costs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HungarianAssigner {
    /// Weight of the focal cost. Reference 2.0.
    pub cls_weight: f64,
    /// Weight of the L1 cost. Reference 0.25.
    pub reg_weight: f64,
    /// Focal alpha. Reference 0.25.
    pub alpha: f64,
    /// Focal gamma. Reference 2.
    pub gamma: f64,
}

/// Box-code dims entering the L1 cost (no velocity).
pub const MATCH_DIMS: usize = 8;

impl HungarianAssigner {
    /// The `[Q, n]` cost matrix (row-major) of `Q` predictions against `n` targets.
    /// `cls_logits`: `Q * num_classes`; `codes`: `Q * 10` predicted codes; `gt_codes`: encoded
    /// targets; `gt_labels`: their classes. Non-finite costs become large finite values.
    pub fn cost(&self, cls_logits: &[f32], num_classes: usize, codes: &[f32], gt_labels: &[u32], gt_codes: &[[f32; CODE_SIZE]]) -> Vec<f64> {
        let first8: [f32; CODE_SIZE] = std::array::from_fn(|k| if k < MATCH_DIMS { 1.0 } else { 0.0 });
        self.cost_weighted(cls_logits, num_classes, codes, gt_labels, gt_codes, &vec![first8; gt_labels.len()])
    }

    /// The `[Q, n]` cost matrix with a weighted L1 over all 10 code values (Sparse4D's
    /// `SparseBox3DTarget`): `reg_weight * sum_k |code_k - gt_k| * gt_weights[j][k]`, the focal
    /// cost as [`Self::cost`]. `gt_weights`: one row of per-value weights per target (the loss's
    /// code weights with unknown velocities and class-wise overrides folded in).
    pub fn cost_weighted(&self, cls_logits: &[f32], num_classes: usize, codes: &[f32], gt_labels: &[u32], gt_codes: &[[f32; CODE_SIZE]], gt_weights: &[[f32; CODE_SIZE]]) -> Vec<f64> {
        let q = codes.len() / CODE_SIZE;
        let n = gt_labels.len();
        let eps = 1e-12;
        let mut cost = vec![0f64; q * n];
        for i in 0..q {
            for j in 0..n {
                let l = gt_labels[j] as usize;
                let x = cls_logits[i * num_classes + l.min(num_classes - 1)] as f64;
                let p = 1.0 / (1.0 + (-x).exp());
                let neg = -(1.0 - p + eps).ln() * (1.0 - self.alpha) * p.powf(self.gamma);
                let pos = -(p + eps).ln() * self.alpha * (1.0 - p).powf(self.gamma);
                let mut l1 = 0.0;
                for k in 0..CODE_SIZE {
                    l1 += (codes[i * CODE_SIZE + k] as f64 - gt_codes[j][k] as f64).abs() * gt_weights[j][k] as f64;
                }
                let c = self.cls_weight * (pos - neg) + self.reg_weight * l1;
                cost[i * n + j] = if c.is_finite() { c } else { 1e8 };
            }
        }
        cost
    }

    /// [`Self::assign`] with the weighted cost of [`Self::cost_weighted`].
    pub fn assign_weighted(&self, cls_logits: &[f32], num_classes: usize, codes: &[f32], gt_labels: &[u32], gt_codes: &[[f32; CODE_SIZE]], gt_weights: &[[f32; CODE_SIZE]]) -> Result<Vec<(usize, usize)>> {
        if gt_weights.len() != gt_labels.len() {
            return Err(HeadsError::Assign(format!("{} weight rows for {} targets", gt_weights.len(), gt_labels.len())));
        }
        let q = codes.len() / CODE_SIZE;
        let cost = self.cost_weighted(cls_logits, num_classes, codes, gt_labels, gt_codes, gt_weights);
        solve_min(&cost, q, gt_labels.len())
    }

    /// Matched `(prediction, target)` pairs (one per target when `n <= Q`).
    pub fn assign(&self, cls_logits: &[f32], num_classes: usize, codes: &[f32], gt_labels: &[u32], gt_codes: &[[f32; CODE_SIZE]]) -> Result<Vec<(usize, usize)>> {
        let q = codes.len() / CODE_SIZE;
        let cost = self.cost(cls_logits, num_classes, codes, gt_labels, gt_codes);
        solve_min(&cost, q, gt_labels.len())
    }
}

/// Minimum-cost assignment of a `[nr, nc]` row-major cost matrix: `min(nr, nc)` pairs
/// `(row, col)`, sorted by row.
pub fn solve_min(cost: &[f64], nr: usize, nc: usize) -> Result<Vec<(usize, usize)>> {
    if cost.len() != nr * nc {
        return Err(HeadsError::Assign(format!("cost has {} entries, want {nr} x {nc}", cost.len())));
    }
    if nr == 0 || nc == 0 {
        return Ok(Vec::new());
    }
    let (rows, cols) = lsap::solve(nr, nc, &cost.to_vec(), false).map_err(|e| HeadsError::Assign(format!("{e:?} on a {nr} x {nc} matrix")))?;
    let mut v: Vec<(usize, usize)> = rows.into_iter().zip(cols).collect();
    v.sort_unstable();
    Ok(v)
}
