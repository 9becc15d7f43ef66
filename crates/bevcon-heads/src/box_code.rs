//! The box code of BEVFormer and Sparse4D's heads (`normalize_bbox` / `denormalize_bbox` of the
//! references):
//! `[cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy]` with metric centres (the head
//! scales its sigmoid centres to `pc_range`).
//!
//! z convention: targets and [`bevcon_core::detector::Detection`] hold the **gravity centre**;
//! the network is trained on gravity-centre targets (as the reference, which feeds
//! `gravity_center` to the loss), so decoding keeps the gravity centre. The reference's
//! `get_bboxes` then subtracts `h / 2` to report the bottom centre: this crate does not.

use bevcon_core::targets::BoxTargets;

use crate::error::Result;

/// Values of the box code.
pub const CODE_SIZE: usize = 10;

/// One target row `[cx, cy, cz, w, l, h, yaw, vx, vy]` (gravity centre) -> its code.
/// Sizes are clamped to at least 1e-3 m before the log.
pub fn encode_box(b: &[f32; 9]) -> [f32; CODE_SIZE] {
    let lg = |v: f32| v.max(1e-3).ln();
    [b[0], b[1], lg(b[3]), lg(b[4]), b[2], lg(b[5]), b[6].sin(), b[6].cos(), b[7], b[8]]
}

/// A code -> `[cx, cy, cz, w, l, h, yaw, vx, vy]` (gravity centre), `yaw = atan2(sin, cos)`.
pub fn decode_box(c: &[f32; CODE_SIZE]) -> [f32; 9] {
    [c[0], c[1], c[4], c[2].exp(), c[3].exp(), c[5].exp(), c[6].atan2(c[7]), c[8], c[9]]
}

/// The target rows `[cx, cy, cz, w, l, h, yaw, vx, vy]` of one sample on the host (f32).
pub fn target_rows(t: &BoxTargets) -> Result<Vec<[f32; 9]>> {
    let rows: Vec<Vec<f32>> = t.boxes.to_dtype(candle_core::DType::F32)?.to_vec2()?;
    Ok(rows.iter().map(|r| std::array::from_fn(|i| r[i])).collect())
}
