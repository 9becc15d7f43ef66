//! Ground truth handed to the heads and to BEVCon, in the augmented BEV frame.

use crate::error::{expect_dims, Result};
use candle_core::Tensor;

/// The ground-truth boxes of one sample (one view), in the augmented BEV frame.
#[derive(Debug, Clone)]
pub struct BoxTargets {
    /// `[n, 9]` f32 rows `[cx, cy, cz, w, l, h, yaw, vx, vy]`: gravity centre (m), size (m),
    /// yaw about z (rad), velocity (m/s; 0 where unknown — see `velocity_valid`).
    pub boxes: Tensor,
    /// `n` class indices (into `bevcon_data::boxes::DetectionClass::ALL` order).
    pub labels: Vec<u32>,
    /// `n` flags: whether the velocity is known.
    pub velocity_valid: Vec<bool>,
    /// `n` ids that identify the same object across the two views of a contrastive pair.
    pub instance_ids: Vec<u64>,
}

impl BoxTargets {
    /// Number of boxes.
    pub fn len(&self) -> usize {
        self.labels.len()
    }
    /// Whether there are no boxes.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
    /// Checks that the fields agree.
    pub fn check(&self) -> Result<()> {
        let n = self.labels.len();
        expect_dims(&self.boxes, "BoxTargets::boxes", &[n, 9])?;
        if self.velocity_valid.len() != n || self.instance_ids.len() != n {
            return Err(crate::CoreError::Contract(format!(
                "BoxTargets: {n} labels but {} velocity flags and {} instance ids",
                self.velocity_valid.len(),
                self.instance_ids.len()
            )));
        }
        Ok(())
    }
}

/// One 2D box of an object in one camera of one view, in network-input pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box2d {
    /// Sample index in the batch.
    pub sample: usize,
    /// Camera index (CAMERAS order).
    pub camera: usize,
    /// The object's instance id (as in [`BoxTargets::instance_ids`]).
    pub instance_id: u64,
    /// `[x1, y1, x2, y2]`, pixels: the projected box clipped to the image.
    pub rect: [f32; 4],
    /// `[x1, y1, x2, y2]`, pixels: the projected box before clipping (the bounding rectangle of
    /// the corners in front of the camera; equal to `rect` when the object is wholly in view).
    pub full: [f32; 4],
}

impl Box2d {
    /// The fraction of the projected box inside the image ([`visible_fraction`]).
    pub fn visible_fraction(&self) -> f64 {
        visible_fraction(&self.rect, &self.full)
    }
}

/// The fraction of a projected box `full` inside the image: area of `rect` (the box clipped
/// to the image) / area of `full` (1 when `full` has no area).
pub fn visible_fraction(rect: &[f32; 4], full: &[f32; 4]) -> f64 {
    let area = |r: &[f32; 4]| ((r[2] - r[0]).max(0.0) as f64) * ((r[3] - r[1]).max(0.0) as f64);
    let f = area(full);
    if f > 0.0 {
        (area(rect) / f).clamp(0.0, 1.0)
    } else {
        1.0
    }
}
