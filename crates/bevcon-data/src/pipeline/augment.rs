//! Geometric augmentation: per-camera image transforms (resize, crop, flip, rotate) as exact
//! 3x3 homogeneous pixel matrices, BEV-frame transforms (rotation, scaling, flips) as 4x4
//! matrices with their action on boxes, and the seeded random draws of both.
//!
//! Pixel convention: continuous pixel coordinates, pixel `(i, j)` covers `[i, i+1) x [j, j+1)`
//! (its centre is `(i + 0.5, j + 0.5)`), the convention under which `u = K p / z` of nuScenes
//! intrinsics and image resizing agree. A matrix maps an *original* pixel to an *augmented*
//! pixel: `[u', v', 1] = A [u, v, 1]`.

use super::config::{BevAugConfig, ImageAugConfig};
use crate::boxes::BevBox;
use glam::{DMat2, DMat3, DMat4, DVec2, DVec3};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The drawn parameters of one camera's image augmentation, in the order applied.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImageAugParams {
    /// Source image `[width, height]`, pixels.
    pub src_size: [u32; 2],
    /// Scale factor of the resize (same on both axes).
    pub resize: f64,
    /// Top-left corner `[x, y]` of the crop in the resized image (integer pixels; may be
    /// negative, which pads with black).
    pub crop: [i64; 2],
    /// Output `[width, height]` (the crop size).
    pub final_size: [u32; 2],
    /// Horizontal flip of the cropped image.
    pub flip: bool,
    /// Rotation about the output image centre, degrees, counter-clockwise on screen.
    pub rotate_deg: f64,
}

impl ImageAugParams {
    /// No augmentation: an image of `size` maps to itself.
    pub fn identity(size: [u32; 2]) -> Self {
        ImageAugParams { src_size: size, resize: 1.0, crop: [0, 0], final_size: size, flip: false, rotate_deg: 0.0 }
    }

    /// The 3x3 matrix original pixel -> augmented pixel: `rotate * flip * crop * resize`.
    pub fn matrix(&self) -> DMat3 {
        let [w, h] = [self.final_size[0] as f64, self.final_size[1] as f64];
        let resize = scale_matrix(self.resize);
        let crop = translation_matrix(-self.crop[0] as f64, -self.crop[1] as f64);
        let flip = if self.flip { hflip_matrix(w) } else { DMat3::IDENTITY };
        let rot = rotation_matrix(self.rotate_deg, DVec2::new(w / 2.0, h / 2.0));
        rot * flip * crop * resize
    }
}

/// `u' = s u` (a resize by `s`, pixel-centre convention).
pub fn scale_matrix(s: f64) -> DMat3 {
    DMat3::from_diagonal(DVec3::new(s, s, 1.0))
}

/// `u' = u + (tx, ty)` (a crop at `(-tx, -ty)`).
pub fn translation_matrix(tx: f64, ty: f64) -> DMat3 {
    DMat3::from_cols(DVec3::X, DVec3::Y, DVec3::new(tx, ty, 1.0))
}

/// Horizontal flip of an image `width` wide: `u' = width - u` (pixel `i` -> `width - 1 - i`).
pub fn hflip_matrix(width: f64) -> DMat3 {
    DMat3::from_cols(DVec3::new(-1.0, 0.0, 0.0), DVec3::Y, DVec3::new(width, 0.0, 1.0))
}

/// Rotation by `deg` degrees counter-clockwise on screen (image y points down) about `centre`:
/// `u' = R (u - c) + c` with `R = [[cos, sin], [-sin, cos]]` (BEVDet's `post_rot`, PIL's
/// `rotate`).
pub fn rotation_matrix(deg: f64, centre: DVec2) -> DMat3 {
    let (s, c) = deg.to_radians().sin_cos();
    let r = DMat3::from_cols(DVec3::new(c, -s, 0.0), DVec3::new(s, c, 0.0), DVec3::Z);
    translation_matrix(centre.x, centre.y) * r * translation_matrix(-centre.x, -centre.y)
}

/// Applies a 3x3 homogeneous pixel transform to a pixel.
pub fn apply_pixel(m: &DMat3, p: DVec2) -> DVec2 {
    let q = *m * p.extend(1.0);
    DVec2::new(q.x / q.z, q.y / q.z)
}

/// Lifts an (affine) 3x3 pixel transform to the 4x4 that acts on `(u d, v d, d, 1)`.
pub fn lift_pixel_matrix(m: &DMat3) -> DMat4 {
    let mut out = DMat4::from_mat3(*m);
    // from_mat3 puts m's third column in the z column: exactly what (u d, v d, d) needs.
    out.w_axis = glam::DVec4::W;
    out
}

/// Deterministic draws of the image augmentation of one camera.
///
/// Train mode (BEVDet): `resize = final_w / src_w + U(resize_range)`; resized size
/// `floor(src * resize)`; `crop_y = floor((1 - U(crop_y_range)) * new_h) - final_h`;
/// `crop_x = floor(U(0, max(0, new_w - final_w)))`; flip with `flip_prob`; rotation
/// `U(rotate_deg)`. Test mode: `resize = final_w / src_w + resize_test`, the mean of
/// `crop_y_range`, a centred `crop_x`, no flip, no rotation.
pub fn draw_image_aug(cfg: &ImageAugConfig, src_size: [u32; 2], train: bool, rng: &mut impl Rng) -> ImageAugParams {
    let [fw, fh] = [cfg.final_size[0] as f64, cfg.final_size[1] as f64];
    let base = fw / src_size[0] as f64;
    if train {
        let resize = base + uniform(rng, cfg.resize_range);
        let new_w = (src_size[0] as f64 * resize).floor();
        let new_h = (src_size[1] as f64 * resize).floor();
        let crop_y = ((1.0 - uniform(rng, cfg.crop_y_range)) * new_h).floor() - fh;
        let crop_x = uniform(rng, [0.0, (new_w - fw).max(0.0)]).floor();
        let flip = rng.random_bool(cfg.flip_prob);
        let rotate_deg = uniform(rng, cfg.rotate_deg);
        ImageAugParams {
            src_size,
            resize,
            crop: [crop_x as i64, crop_y as i64],
            final_size: cfg.final_size,
            flip,
            rotate_deg,
        }
    } else {
        let resize = base + cfg.resize_test;
        let new_w = (src_size[0] as f64 * resize).floor();
        let new_h = (src_size[1] as f64 * resize).floor();
        let mean_y = 0.5 * (cfg.crop_y_range[0] + cfg.crop_y_range[1]);
        let crop_y = ((1.0 - mean_y) * new_h).floor() - fh;
        let crop_x = ((new_w - fw).max(0.0) / 2.0).floor();
        ImageAugParams {
            src_size,
            resize,
            crop: [crop_x as i64, crop_y as i64],
            final_size: cfg.final_size,
            flip: false,
            rotate_deg: 0.0,
        }
    }
}

/// One BEV-frame augmentation: `p' = F S R p` — rotation about z, uniform scaling, then the
/// flips.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BevAug {
    /// Rotation about +z, radians.
    pub rotation: f64,
    /// Uniform scale.
    pub scale: f64,
    /// Mirror across the x axis: y -> -y (yaw -> -yaw).
    pub flip_x: bool,
    /// Mirror across the y axis: x -> -x (yaw -> pi - yaw).
    pub flip_y: bool,
}

impl BevAug {
    /// No augmentation.
    pub const IDENTITY: BevAug = BevAug { rotation: 0.0, scale: 1.0, flip_x: false, flip_y: false };

    /// The 2x2 xy part `F S R`.
    pub fn matrix_2d(&self) -> DMat2 {
        let flip = DMat2::from_diagonal(DVec2::new(
            if self.flip_y { -1.0 } else { 1.0 },
            if self.flip_x { -1.0 } else { 1.0 },
        ));
        flip * DMat2::from_angle(self.rotation) * self.scale
    }

    /// The 4x4 BEV frame -> augmented BEV frame matrix (z is scaled, not flipped or rotated).
    pub fn matrix(&self) -> DMat4 {
        let m = self.matrix_2d();
        DMat4::from_cols(
            m.x_axis.extend(0.0).extend(0.0),
            m.y_axis.extend(0.0).extend(0.0),
            glam::DVec4::new(0.0, 0.0, self.scale, 0.0),
            glam::DVec4::W,
        )
    }

    /// Maps a point of the BEV frame into the augmented frame.
    pub fn apply_point(&self, p: DVec3) -> DVec3 {
        self.matrix().transform_point3(p)
    }

    /// The box in the augmented frame: centre mapped, size scaled, yaw = heading of the mapped
    /// length axis (in (-pi, pi]), velocity mapped by the 2x2 part (NaN stays NaN).
    pub fn apply_box(&self, b: &BevBox) -> BevBox {
        let m = self.matrix_2d();
        let heading = m * DVec2::new(b.yaw.cos(), b.yaw.sin());
        let mut yaw = heading.y.atan2(heading.x);
        if yaw <= -std::f64::consts::PI {
            yaw += 2.0 * std::f64::consts::PI;
        }
        BevBox {
            center: self.apply_point(b.center),
            wlh: b.wlh * self.scale,
            yaw,
            velocity: m * b.velocity,
        }
    }
}

/// Draws a BEV augmentation (identity when `train` is false or the config disables it).
pub fn draw_bev_aug(cfg: &BevAugConfig, train: bool, rng: &mut impl Rng) -> BevAug {
    if !train || !cfg.enabled {
        return BevAug::IDENTITY;
    }
    let rotation = uniform(rng, cfg.rotate_deg).to_radians();
    let scale = uniform(rng, cfg.scale);
    let flip_x = rng.random_bool(cfg.flip_x_prob);
    let flip_y = rng.random_bool(cfg.flip_y_prob);
    BevAug { rotation, scale, flip_x, flip_y }
}

/// `U(lo, hi)`; `lo` when the range is empty.
pub(crate) fn uniform(rng: &mut impl Rng, r: [f64; 2]) -> f64 {
    r[0] + (r[1] - r[0]) * rng.random::<f64>()
}

/// The identity of one random stream: `(seed, epoch, sample index)` plus a purpose. Streams
/// never depend on thread scheduling, batch composition or the order of draws elsewhere.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct AugKey {
    /// Loader seed.
    pub seed: u64,
    /// Epoch.
    pub epoch: u64,
    /// Sample index into `NuScenes::samples`.
    pub sample: u64,
}

/// What a stream is used for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// The BEV augmentation of view `v` (view 0 when shared).
    Bev(usize),
    /// The image augmentation (geometry and colour) of view `v`, camera `c`.
    Image(usize, usize),
    /// The epoch's shuffle.
    Shuffle,
}

impl AugKey {
    /// The ChaCha8 generator of a stream: key = (seed, epoch, sample), stream id = purpose.
    pub fn rng(&self, stream: Stream) -> ChaCha8Rng {
        let mut key = [0u8; 32];
        key[0..8].copy_from_slice(&self.seed.to_le_bytes());
        key[8..16].copy_from_slice(&self.epoch.to_le_bytes());
        key[16..24].copy_from_slice(&self.sample.to_le_bytes());
        key[24..32].copy_from_slice(b"bevconpl");
        let mut rng = ChaCha8Rng::from_seed(key);
        let id = match stream {
            Stream::Bev(v) => 1 + v as u64,
            Stream::Image(v, c) => 1000 + 100 * v as u64 + c as u64,
            Stream::Shuffle => u64::MAX,
        };
        rng.set_stream(id);
        rng
    }
}
