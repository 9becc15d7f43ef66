//! Photometric distortion (mmdet `PhotoMetricDistortion`-like) as one affine colour map.
//!
//! Brightness, contrast, saturation (blend with luma) and hue (rotation about the grey axis)
//! are each affine in RGB, so the drawn distortion of a camera composes into one 3x3 matrix
//! plus offset, applied once per pixel after the warp and clamped to `0..=255` (values are on
//! the 0..255 scale, before normalisation).

use super::augment::uniform;
use super::config::PhotometricConfig;
use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// `rgb' = clamp(m rgb + b, 0, 255)`; `m` is row-major.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ColorAffine {
    /// Row-major 3x3 matrix.
    pub m: [[f32; 3]; 3],
    /// Offset.
    pub b: [f32; 3],
}

/// Rec. 601 luma weights (OpenCV's grey).
const LUMA: [f32; 3] = [0.299, 0.587, 0.114];

impl ColorAffine {
    /// The identity.
    pub const IDENTITY: ColorAffine =
        ColorAffine { m: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], b: [0.0; 3] };

    /// `self` after `inner`: `self(inner(x))`.
    pub fn then_after(&self, inner: &ColorAffine) -> ColorAffine {
        let mut m = [[0.0f32; 3]; 3];
        let mut b = self.b;
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| self.m[i][k] * inner.m[k][j]).sum();
                b[i] += self.m[i][j] * inner.b[j];
            }
        }
        ColorAffine { m, b }
    }

    /// Adds `delta` to every channel.
    pub fn brightness(delta: f32) -> ColorAffine {
        ColorAffine { b: [delta; 3], ..Self::IDENTITY }
    }

    /// Multiplies every channel by `alpha` (mmdet's contrast).
    pub fn contrast(alpha: f32) -> ColorAffine {
        ColorAffine { m: [[alpha, 0.0, 0.0], [0.0, alpha, 0.0], [0.0, 0.0, alpha]], b: [0.0; 3] }
    }

    /// Blends with the luma: `L + alpha (rgb - L)`.
    pub fn saturation(alpha: f32) -> ColorAffine {
        let mut m = [[0.0f32; 3]; 3];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (1.0 - alpha) * LUMA[j] + if i == j { alpha } else { 0.0 };
            }
        }
        ColorAffine { m, b: [0.0; 3] }
    }

    /// Rotates hue by `deg` degrees (rotation about the grey axis `(1,1,1)/sqrt 3`; positive
    /// turns red towards green).
    pub fn hue(deg: f32) -> ColorAffine {
        let (s, c) = deg.to_radians().sin_cos();
        let k = 1.0 / 3.0f32.sqrt();
        let t = 1.0 - c;
        // Rodrigues: R = c I + s [k]x + t k k^T with k = (1,1,1)/sqrt3.
        let a = c + t / 3.0;
        let p = t / 3.0 - s * k;
        let q = t / 3.0 + s * k;
        ColorAffine { m: [[a, p, q], [q, a, p], [p, q, a]], b: [0.0; 3] }
    }

    /// Permutes channels: output channel `i` = input channel `perm[i]`.
    pub fn permutation(perm: [usize; 3]) -> ColorAffine {
        let mut m = [[0.0f32; 3]; 3];
        for (i, &p) in perm.iter().enumerate() {
            m[i][p.min(2)] = 1.0;
        }
        ColorAffine { m, b: [0.0; 3] }
    }

    /// Applies the map to one pixel (0..255 scale), clamped to `0..=255`.
    #[inline]
    pub fn apply(&self, rgb: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| {
            (self.m[i][0] * rgb[0] + self.m[i][1] * rgb[1] + self.m[i][2] * rgb[2] + self.b[i]).clamp(0.0, 255.0)
        })
    }

    /// Whether this is exactly the identity.
    pub fn is_identity(&self) -> bool {
        *self == Self::IDENTITY
    }
}

/// Draws one camera's distortion in mmdet's order: brightness; contrast first or last (coin
/// flip); saturation; hue; channel permutation. Identity when disabled or not training.
pub fn draw_photometric(cfg: &PhotometricConfig, train: bool, rng: &mut impl Rng) -> ColorAffine {
    if !train || !cfg.enabled {
        return ColorAffine::IDENTITY;
    }
    let mut out = ColorAffine::IDENTITY;
    if rng.random_bool(cfg.prob) {
        let d = uniform(rng, [-cfg.brightness_delta, cfg.brightness_delta]);
        out = ColorAffine::brightness(d as f32).then_after(&out);
    }
    let contrast_first = rng.random_bool(0.5);
    if contrast_first {
        out = maybe_contrast(cfg, rng, out);
    }
    if rng.random_bool(cfg.prob) {
        let a = uniform(rng, cfg.saturation_range);
        out = ColorAffine::saturation(a as f32).then_after(&out);
    }
    if rng.random_bool(cfg.prob) {
        let d = uniform(rng, [-cfg.hue_delta, cfg.hue_delta]) * 2.0;
        out = ColorAffine::hue(d as f32).then_after(&out);
    }
    if !contrast_first {
        out = maybe_contrast(cfg, rng, out);
    }
    if rng.random_bool(cfg.channel_swap_prob) {
        let mut perm = [0usize, 1, 2];
        perm.shuffle(rng);
        out = ColorAffine::permutation(perm).then_after(&out);
    }
    out
}

fn maybe_contrast(cfg: &PhotometricConfig, rng: &mut impl Rng, out: ColorAffine) -> ColorAffine {
    if rng.random_bool(cfg.prob) {
        let a = uniform(rng, cfg.contrast_range);
        ColorAffine::contrast(a as f32).then_after(&out)
    } else {
        out
    }
}
