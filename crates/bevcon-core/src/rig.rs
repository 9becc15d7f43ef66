//! The camera rig and the BEV grid in tensor form: what every view transform receives.

use crate::error::{expect_dims, Result};
use candle_core::Tensor;
use serde::{Deserialize, Serialize};

/// Per-camera geometry of a batch, as tensors (f32, on the model's device). All matrices map
/// column vectors. The BEV frame is the (augmented) ego frame at the sample's LIDAR_TOP key
/// frame: x forward, y left, z up.
#[derive(Debug, Clone)]
pub struct RigTensors {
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

impl RigTensors {
    /// Checks the shapes against each other. Returns `(B, N)`.
    pub fn check(&self) -> Result<(usize, usize)> {
        let d = self.bev_to_img.dims();
        let (b, n) = match d {
            [b, n, 4, 4] => (*b, *n),
            _ => (0, 0),
        };
        expect_dims(&self.bev_to_img, "RigTensors::bev_to_img", &[usize::MAX, usize::MAX, 4, 4])?;
        expect_dims(&self.intrinsics, "RigTensors::intrinsics", &[b, n, 3, 3])?;
        expect_dims(&self.cam_to_bev, "RigTensors::cam_to_bev", &[b, n, 4, 4])?;
        expect_dims(&self.img_aug, "RigTensors::img_aug", &[b, n, 3, 3])?;
        expect_dims(&self.bev_aug, "RigTensors::bev_aug", &[b, 4, 4])?;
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

/// Row-major 4x4 product `a * b`.
pub fn mat4_mul(a: &[f64], b: &[f64]) -> [f64; 16] {
    let mut r = [0f64; 16];
    for i in 0..4 {
        for j in 0..4 {
            r[i * 4 + j] = (0..4).map(|k| a[i * 4 + k] * b[k * 4 + j]).sum();
        }
    }
    r
}

/// Row-major 4x4 inverse (Gauss-Jordan with partial pivoting); `None` when singular.
pub fn mat4_inv(m: &[f64]) -> Option<[f64; 16]> {
    let mut a = [[0f64; 8]; 4];
    for i in 0..4 {
        for j in 0..4 {
            a[i][j] = m[i * 4 + j];
        }
        a[i][4 + i] = 1.0;
    }
    for col in 0..4 {
        let piv = (col..4).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[piv][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, piv);
        let p = a[col][col];
        for v in a[col].iter_mut() {
            *v /= p;
        }
        for r in 0..4 {
            if r != col {
                let f = a[r][col];
                if f != 0.0 {
                    let src = a[col];
                    for (v, s) in a[r].iter_mut().zip(src.iter()) {
                        *v -= f * s;
                    }
                }
            }
        }
    }
    let mut r = [0f64; 16];
    for i in 0..4 {
        for j in 0..4 {
            r[i * 4 + j] = a[i][4 + j];
        }
    }
    Some(r)
}

/// `[B, 4, 4]` transforms from frame a to frame b given both to the current frame:
/// `inv(b_to_cur) * a_to_cur`.
pub fn relative_transform(a_to_cur: &Tensor, b_to_cur: &Tensor) -> Result<Tensor> {
    let bsz = a_to_cur.dim(0)?;
    expect_dims(a_to_cur, "relative_transform a_to_cur", &[bsz, 4, 4])?;
    expect_dims(b_to_cur, "relative_transform b_to_cur", &[bsz, 4, 4])?;
    let a: Vec<f64> = a_to_cur.to_dtype(candle_core::DType::F64)?.flatten_all()?.to_vec1()?;
    let b: Vec<f64> = b_to_cur.to_dtype(candle_core::DType::F64)?.flatten_all()?.to_vec1()?;
    let mut out = Vec::with_capacity(bsz * 16);
    for s in 0..bsz {
        let inv = mat4_inv(&b[s * 16..(s + 1) * 16]).ok_or_else(|| crate::CoreError::Contract(format!("relative_transform: the transform of sample {s} is singular")))?;
        out.extend(mat4_mul(&inv, &a[s * 16..(s + 1) * 16]).iter().map(|&x| x as f32));
    }
    Ok(Tensor::from_vec(out, (bsz, 4, 4), a_to_cur.device())?)
}
