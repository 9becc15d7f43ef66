//! Decoded images, JPEG decoding and the single inverse-mapped bilinear warp that applies a
//! camera's whole image augmentation (geometry, colour, normalisation) in one pass.

use super::config::NormalizeConfig;
use super::photometric::ColorAffine;
use crate::error::DataError;
use glam::DMat3;
use std::path::Path;
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

/// An 8-bit RGB image, interleaved, row-major: `data` has shape `[height, width, 3]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage8 {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Pixels, `[height, width, 3]`.
    pub data: Vec<u8>,
}

impl RgbImage8 {
    /// A black image.
    pub fn new(width: u32, height: u32) -> Self {
        RgbImage8 { width, height, data: vec![0; width as usize * height as usize * 3] }
    }

    /// The pixel at `(x, y)`.
    pub fn get(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// Sets the pixel at `(x, y)`.
    pub fn put(&mut self, x: u32, y: u32, rgb: [u8; 3]) {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        self.data[i..i + 3].copy_from_slice(&rgb);
    }

    /// From an `image` crate RGB image.
    pub fn from_image(img: image::RgbImage) -> Self {
        RgbImage8 { width: img.width(), height: img.height(), data: img.into_raw() }
    }

    /// Into an `image` crate RGB image.
    pub fn into_image(self) -> Option<image::RgbImage> {
        image::RgbImage::from_raw(self.width, self.height, self.data)
    }
}

/// An RGB image prepared for warping: R, G, B of each pixel in three 21-bit lanes of a
/// `u64`, row-major `[height, width]`. Pack a decoded image once and warp it into any number
/// of views.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PackedImage {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Packed pixels, `[height, width]`.
    pub data: Vec<u64>,
}

impl PackedImage {
    /// Packs an 8-bit RGB image.
    pub fn new(src: &RgbImage8) -> Self {
        let data = src.data.chunks_exact(3).map(|p| p[0] as u64 | (p[1] as u64) << LANE | (p[2] as u64) << (2 * LANE)).collect();
        PackedImage { width: src.width, height: src.height, data }
    }
}

/// Decodes JPEG bytes to RGB (zune-jpeg). The error is the decoder's message.
pub fn decode_jpeg(bytes: &[u8]) -> Result<RgbImage8, String> {
    let opts = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB).set_strict_mode(true);
    let mut d = JpegDecoder::new_with_options(ZCursor::new(bytes), opts);
    let data = d.decode().map_err(|e| e.to_string())?;
    let info = d.info().ok_or_else(|| "no image header".to_string())?;
    let (w, h) = (info.width as u32, info.height as u32);
    if data.len() != w as usize * h as usize * 3 {
        return Err(format!("decoded {} bytes for a {w}x{h} RGB image", data.len()));
    }
    Ok(RgbImage8 { width: w, height: h, data })
}

/// Reads and decodes a camera image. Errors name the file and the sample_data `token`
/// ([`DataError::SensorFile`]); `expect` (width, height from the tables) is checked when given.
pub fn read_camera_image(path: &Path, token: &str, expect: Option<(u32, u32)>) -> Result<RgbImage8, DataError> {
    let err = |message: String| DataError::SensorFile { path: path.to_path_buf(), token: token.to_string(), message };
    let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read image: {e}")))?;
    let img = decode_jpeg(&bytes).map_err(|e| err(format!("corrupt JPEG: {e}")))?;
    if let Some((w, h)) = expect {
        if (img.width, img.height) != (w, h) {
            return Err(err(format!(
                "image is {}x{} but sample_data says {w}x{h}",
                img.width, img.height
            )));
        }
    }
    Ok(img)
}

/// Fractional bits of the bilinear weights: positions are resolved to 1/64 pixel (OpenCV's
/// `warpAffine` uses 1/32), so the four weights are integers summing to 64 * 64 and the three
/// channels of a tap blend at once in 21-bit lanes of one `u64`.
const FRAC_BITS: u32 = 6;
const ONE: i64 = 1 << FRAC_BITS;
const LANE: u32 = 21;
const LANE_MASK: u64 = (1 << LANE) - 1;

/// The core warp: for every output pixel `(x, y)` of a `out_w x out_h` image, maps its centre
/// `(x + 0.5, y + 0.5)` through `inv` (augmented -> original pixel) and samples `src`
/// bilinearly (pixel-centre convention; clamped at the border inside the image, black outside
/// the image's extent `[0, w) x [0, h)`; weights at 1/64 pixel). `put(index, rgb)` gets the
/// row-major pixel index and the 0..255 value.
#[inline]
fn warp_core(src: &PackedImage, inv: &DMat3, out_w: usize, out_h: usize, mut put: impl FnMut(usize, [f32; 3])) {
    let (sw, sh) = (src.width as usize, src.height as usize);
    if sw == 0 || sh == 0 {
        for i in 0..out_w * out_h {
            put(i, [0.0; 3]);
        }
        return;
    }
    let (swf, shf) = (sw as f32, sh as f32);
    let packed = &src.data[..];
    if packed.len() != sw * sh {
        for i in 0..out_w * out_h {
            put(i, [0.0; 3]);
        }
        return;
    }
    let scale = 1.0 / (ONE * ONE) as f32;
    let m = inv.to_cols_array(); // column-major
    let (dxx, dxy) = (m[0] as f32, m[1] as f32); // d(src)/d(x)
    let onef = ONE as f32;
    let (max_x, max_y) = (sw as i64 - 1, sh as i64 - 1);
    for y in 0..out_h {
        let yc = y as f64 + 0.5;
        // Source position of the row's pixel x = 0 centre (0.5, yc).
        let sx0 = (m[0] * 0.5 + m[3] * yc + m[6]) as f32;
        let sy0 = (m[1] * 0.5 + m[4] * yc + m[7]) as f32;
        let row = y * out_w;
        for x in 0..out_w {
            let xf = x as f32;
            let sx = sx0 + xf * dxx;
            let sy = sy0 + xf * dxy;
            if !(sx >= 0.0 && sx < swf && sy >= 0.0 && sy < shf) {
                put(row + x, [0.0; 3]);
                continue;
            }
            // Index-space position (sx - 0.5) in 1/64 pixels; (sx + 0.5) * 64 > 0, so the
            // truncation is a floor.
            let fx = ((sx + 0.5) * onef + 0.5) as i64 - ONE;
            let fy = ((sy + 0.5) * onef + 0.5) as i64 - ONE;
            let (x0, y0) = (fx >> FRAC_BITS, fy >> FRAC_BITS);
            let (wx, wy) = ((fx & (ONE - 1)) as u64, (fy & (ONE - 1)) as u64);
            let xa = x0.clamp(0, max_x) as usize;
            let xb = (x0 + 1).clamp(0, max_x) as usize;
            let ya = y0.clamp(0, max_y) as usize * sw;
            let yb = (y0 + 1).clamp(0, max_y) as usize * sw;
            let (iwx, iwy) = (ONE as u64 - wx, ONE as u64 - wy);
            let acc = packed[ya + xa] * (iwx * iwy)
                + packed[ya + xb] * (wx * iwy)
                + packed[yb + xa] * (iwx * wy)
                + packed[yb + xb] * (wx * wy);
            put(
                row + x,
                [
                    (acc & LANE_MASK) as f32 * scale,
                    ((acc >> LANE) & LANE_MASK) as f32 * scale,
                    (acc >> (2 * LANE)) as f32 * scale,
                ],
            );
        }
    }
}

/// Warps `src` by the image-augmentation matrix `aug` (original pixel -> augmented pixel) into
/// an `out_size = [W, H]` image, applies the colour map and the normalisation, and writes the
/// planar result into `out`, shape `[3, H, W]` (`out.len() == 3 * W * H`).
pub fn warp_normalized(
    src: &RgbImage8,
    aug: &DMat3,
    out_size: [u32; 2],
    color: &ColorAffine,
    norm: &NormalizeConfig,
    out: &mut [f32],
) -> Result<(), DataError> {
    warp_packed_normalized(&PackedImage::new(src), aug, out_size, color, norm, out)
}

/// [`warp_normalized`] of an already packed image. `out` has shape `[3, H, W]`.
pub fn warp_packed_normalized(
    src: &PackedImage,
    aug: &DMat3,
    out_size: [u32; 2],
    color: &ColorAffine,
    norm: &NormalizeConfig,
    out: &mut [f32],
) -> Result<(), DataError> {
    let (w, h) = (out_size[0] as usize, out_size[1] as usize);
    let plane = w * h;
    if out.len() != 3 * plane {
        return Err(DataError::Argument(format!("warp output has {} values, expected 3 x {h} x {w}", out.len())));
    }
    let inv = invert_pixel_matrix(aug)?;
    let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / norm.std[c]);
    let shift: [f32; 3] = std::array::from_fn(|c| -norm.mean[c] / norm.std[c]);
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    if color.is_identity() {
        warp_core(src, &inv, w, h, |i, v| {
            let v: [f32; 3] = std::array::from_fn(|c| v[c].clamp(0.0, 255.0));
            r[i] = v[0] * scale[0] + shift[0];
            g[i] = v[1] * scale[1] + shift[1];
            b[i] = v[2] * scale[2] + shift[2];
        });
    } else {
        let color = *color;
        warp_core(src, &inv, w, h, |i, v| {
            let v = color.apply(v);
            r[i] = v[0] * scale[0] + shift[0];
            g[i] = v[1] * scale[1] + shift[1];
            b[i] = v[2] * scale[2] + shift[2];
        });
    }
    Ok(())
}

/// Warps `src` by `aug` into an 8-bit `out_size = [W, H]` image (no colour map; values rounded).
/// For rendering and tests.
pub fn warp_rgb8(src: &RgbImage8, aug: &DMat3, out_size: [u32; 2]) -> Result<RgbImage8, DataError> {
    let inv = invert_pixel_matrix(aug)?;
    let mut out = RgbImage8::new(out_size[0], out_size[1]);
    let data = &mut out.data;
    let src = &PackedImage::new(src);
    warp_core(src, &inv, out_size[0] as usize, out_size[1] as usize, |i, v| {
        for c in 0..3 {
            data[i * 3 + c] = v[c].round().clamp(0.0, 255.0) as u8;
        }
    });
    Ok(out)
}

/// The inverse of an affine pixel transform; an error when it is singular or not affine.
pub fn invert_pixel_matrix(aug: &DMat3) -> Result<DMat3, DataError> {
    let affine = aug.x_axis.z == 0.0 && aug.y_axis.z == 0.0 && aug.z_axis.z == 1.0;
    let det = aug.determinant();
    if !affine || !det.is_finite() || det.abs() <= 1e-12 {
        return Err(DataError::Argument(format!("image-augmentation matrix is not an invertible affine map: {aug:?}")));
    }
    Ok(aug.inverse())
}
