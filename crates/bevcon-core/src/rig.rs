//! The camera rig and the BEV grid in tensor form: what every view transform receives.

use crate::error::{expect_dims, Result};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

/// Per-camera geometry of a batch, as tensors (f32, on the model's device). All matrices map
/// column vectors. The BEV frame is the (augmented) ego frame at the sample's LIDAR_TOP key
/// frame: x forward, y left, z up.
#[derive(Debug, Clone)]
pub struct CameraRig {
    /// `[B, N, 3, 3]` intrinsics of the original images.
    pub intrinsics: Tensor,
    /// `[B, N, 4, 4]` camera -> augmented BEV frame (sensor -> ego at the key frame, with the
    /// BEV augmentation folded in).
    pub cam_to_bev: Tensor,
    /// `[B, N, 3, 3]` image augmentation: original pixel -> network-input pixel.
    pub img_aug: Tensor,
    /// `[B, 4, 4]` BEV augmentation: BEV frame -> augmented BEV frame.
    pub bev_aug: Tensor,
    /// `[B, N, 4, 4]` augmented BEV frame -> network-input image: `(x, y, z, 1)` maps to
    /// `(u d, v d, d, 1)`, `d` the depth in metres.
    pub bev_to_img: Tensor,
    /// The network input's `(height, width)` in pixels (after augmentation and padding).
    pub image_hw: (usize, usize),
}

impl CameraRig {
    /// Checks the shapes against each other. Returns `(B, N)`.
    pub fn check(&self) -> Result<(usize, usize)> {
        let d = self.bev_to_img.dims();
        let (b, n) = match d {
            [b, n, 4, 4] => (*b, *n),
            _ => (0, 0),
        };
        expect_dims(&self.bev_to_img, "CameraRig::bev_to_img", &[usize::MAX, usize::MAX, 4, 4])?;
        expect_dims(&self.intrinsics, "CameraRig::intrinsics", &[b, n, 3, 3])?;
        expect_dims(&self.cam_to_bev, "CameraRig::cam_to_bev", &[b, n, 4, 4])?;
        expect_dims(&self.img_aug, "CameraRig::img_aug", &[b, n, 3, 3])?;
        expect_dims(&self.bev_aug, "CameraRig::bev_aug", &[b, 4, 4])?;
        Ok((b, n))
    }
}

/// A dense BEV grid over the BEV frame: `h x w` cells covering `[x_min, x_max) x [y_min,
/// y_max)` metres. Row index follows y, column index follows x (`bev[:, :, row, col]`, cell
/// centre `x = x_min + (col + 0.5) * dx`, `y = y_min + (row + 0.5) * dy`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BevGrid {
    /// Lower x bound, metres.
    pub x_min: f64,
    /// Upper x bound, metres.
    pub x_max: f64,
    /// Lower y bound, metres.
    pub y_min: f64,
    /// Upper y bound, metres.
    pub y_max: f64,
    /// Rows (along y).
    pub h: usize,
    /// Columns (along x).
    pub w: usize,
}

impl BevGrid {
    /// Cell size along x, metres.
    pub fn dx(&self) -> f64 {
        (self.x_max - self.x_min) / self.w as f64
    }
    /// Cell size along y, metres.
    pub fn dy(&self) -> f64 {
        (self.y_max - self.y_min) / self.h as f64
    }
    /// Continuous grid coordinates `(col, row)` of a BEV point (cell centres at `k + 0.5`).
    pub fn to_cell(&self, x: f64, y: f64) -> (f64, f64) {
        ((x - self.x_min) / self.dx(), (y - self.y_min) / self.dy())
    }
}
