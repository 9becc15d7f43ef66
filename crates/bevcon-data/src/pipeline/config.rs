//! Configuration of the input pipeline (serde; unknown keys are errors). Every default is
//! BEVDet's (`shared/spec/families.md`) or mmdet's `PhotoMetricDistortion`, written out in
//! the field docs.

use super::error::{PipelineError, PipelineResult};
use serde::{Deserialize, Serialize};

/// The whole pipeline: image and BEV augmentation, contrastive pair, normalisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Random augmentation (`true`, default) or test mode (`false`): only the deterministic
    /// resize + crop, no flip, rotation, photometric distortion or BEV augmentation.
    pub train: bool,
    /// Produce two independently image-augmented views per sample (BEVCon's pair). Default
    /// `false` (one view).
    pub pair: bool,
    /// Per-camera image augmentation.
    pub image: ImageAugConfig,
    /// BEV (ego frame) augmentation.
    pub bev: BevAugConfig,
    /// Per-channel normalisation of the RGB 0..255 values.
    pub normalize: NormalizeConfig,
    /// 2D box targets of the perspective contrast.
    pub boxes_2d: Box2dConfig,
    /// Which ground-truth boxes a sample carries.
    pub gt: GtConfig,
    /// Carry, per view and camera, the key frame's LIDAR_TOP points projected into the
    /// augmented image (`BatchView::lidar_depth`), for depth supervision. One lidar file read
    /// per sample. Default `false`.
    pub lidar_depth: bool,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            train: true,
            pair: false,
            image: ImageAugConfig::default(),
            bev: BevAugConfig::default(),
            normalize: NormalizeConfig::default(),
            boxes_2d: Box2dConfig::default(),
            gt: GtConfig::default(),
            lidar_depth: false,
        }
    }
}

/// Image augmentation, BEVDet's: `resize = final_w / src_w + U(resize_range)`, a crop of
/// `final_size` from the resized image (bottom-aligned, moved up by `U(crop_y_range) x
/// resized height`, horizontally uniform), horizontal flip with `flip_prob`, rotation by
/// `U(rotate_deg)` degrees (counter-clockwise on screen) about the image centre, then the
/// photometric distortion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageAugConfig {
    /// Output `[width, height]` in pixels. Default `[704, 256]`.
    pub final_size: [u32; 2],
    /// Offset range added to the base scale `final_w / src_w`. Default `[-0.06, 0.11]`.
    pub resize_range: [f64; 2],
    /// Offset added to the base scale in test mode. Default `0.0`.
    pub resize_test: f64,
    /// Fraction of the resized height by which the crop moves up from the bottom. Default
    /// `[0.0, 0.0]` (bottom crop); test mode uses the range's mean.
    pub crop_y_range: [f64; 2],
    /// Probability of a horizontal flip. Default `0.5`.
    pub flip_prob: f64,
    /// Rotation range in degrees, counter-clockwise on screen. Default `[-5.4, 5.4]`.
    pub rotate_deg: [f64; 2],
    /// Photometric distortion.
    pub photometric: PhotometricConfig,
}

impl Default for ImageAugConfig {
    fn default() -> Self {
        ImageAugConfig {
            final_size: [704, 256],
            resize_range: [-0.06, 0.11],
            resize_test: 0.0,
            crop_y_range: [0.0, 0.0],
            flip_prob: 0.5,
            rotate_deg: [-5.4, 5.4],
            photometric: PhotometricConfig::default(),
        }
    }
}

/// mmdet's `PhotoMetricDistortion` (each step applied with probability `prob`): brightness
/// `+U(-brightness_delta, brightness_delta)`; contrast `xU(contrast_range)` before or after
/// (coin flip) saturation `xU(saturation_range)` and hue `+U(-hue_delta, hue_delta)` (OpenCV
/// hue units, 2 degrees each); then a random channel permutation with `channel_swap_prob`.
/// Saturation and hue use their linear RGB forms (blend with luma; rotation about the grey
/// axis), so the whole distortion is one affine colour map, clamped to 0..255 at the end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhotometricConfig {
    /// Whether to distort at all (train mode only). Default `true`.
    pub enabled: bool,
    /// Probability of each of brightness, contrast, saturation, hue. Default `0.5`.
    pub prob: f64,
    /// Brightness delta on the 0..255 scale. Default `32`.
    pub brightness_delta: f64,
    /// Contrast factor range. Default `[0.5, 1.5]`.
    pub contrast_range: [f64; 2],
    /// Saturation factor range. Default `[0.5, 1.5]`.
    pub saturation_range: [f64; 2],
    /// Hue delta in OpenCV units (1 unit = 2 degrees). Default `18`.
    pub hue_delta: f64,
    /// Probability of a random channel permutation. Default `0.5`.
    pub channel_swap_prob: f64,
}

impl Default for PhotometricConfig {
    fn default() -> Self {
        PhotometricConfig {
            enabled: true,
            prob: 0.5,
            brightness_delta: 32.0,
            contrast_range: [0.5, 1.5],
            saturation_range: [0.5, 1.5],
            hue_delta: 18.0,
            channel_swap_prob: 0.5,
        }
    }
}

/// BEV augmentation, BEVDet's: rotation about z by `U(rotate_deg)`, scaling by `U(scale)`,
/// then the flips. `flip_x` mirrors across the x axis (y -> -y, yaw -> -yaw), `flip_y` across
/// the y axis (x -> -x, yaw -> pi - yaw).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BevAugConfig {
    /// Whether to augment at all (train mode only). Default `true`.
    pub enabled: bool,
    /// Rotation range, degrees. Default `[-22.5, 22.5]`.
    pub rotate_deg: [f64; 2],
    /// Scale range. Default `[0.95, 1.05]`.
    pub scale: [f64; 2],
    /// Probability of mirroring across the x axis. Default `0.5`.
    pub flip_x_prob: f64,
    /// Probability of mirroring across the y axis. Default `0.5`.
    pub flip_y_prob: f64,
    /// One BEV augmentation for both views of a pair (`true`, default, the paper's reading)
    /// or one per view.
    pub shared: bool,
}

impl Default for BevAugConfig {
    fn default() -> Self {
        BevAugConfig {
            enabled: true,
            rotate_deg: [-22.5, 22.5],
            scale: [0.95, 1.05],
            flip_x_prob: 0.5,
            flip_y_prob: 0.5,
            shared: true,
        }
    }
}

/// Normalisation `(v - mean) / std` per RGB channel of 0..255 values. Default: ImageNet's
/// `mean [123.675, 116.28, 103.53]`, `std [58.395, 57.12, 57.375]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NormalizeConfig {
    /// Per-channel mean (R, G, B).
    pub mean: [f32; 3],
    /// Per-channel standard deviation (R, G, B).
    pub std: [f32; 3],
}

impl Default for NormalizeConfig {
    fn default() -> Self {
        NormalizeConfig { mean: [123.675, 116.28, 103.53], std: [58.395, 57.12, 57.375] }
    }
}

impl NormalizeConfig {
    /// The identity (mean 0, std 1): batch values stay on the 0..255 scale.
    pub fn identity() -> Self {
        NormalizeConfig { mean: [0.0; 3], std: [1.0; 3] }
    }
}

/// 2D boxes of the perspective contrast (method.md): corners with depth > `min_depth` are
/// projected, their bounding rectangle is clipped to the image, and dropped when its area is
/// under `min_area`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Box2dConfig {
    /// Metres. Default `0.1`.
    pub min_depth: f64,
    /// Square pixels. Default `4`.
    pub min_area: f64,
}

impl Default for Box2dConfig {
    fn default() -> Self {
        Box2dConfig { min_depth: 0.1, min_area: 4.0 }
    }
}

/// Ground-truth selection. Only detection-class annotations are ever kept (table order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GtConfig {
    /// Drop boxes with no lidar and no radar point (mmdet3d's `valid_flag`, which the
    /// references train with). Default `true`.
    pub drop_empty: bool,
}

impl Default for GtConfig {
    fn default() -> Self {
        GtConfig { drop_empty: true }
    }
}

/// The loader: batch size, shuffling, seed, threads and prefetch depth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoaderConfig {
    /// Samples per batch. Default `1`.
    pub batch_size: usize,
    /// Shuffle each epoch (seeded by `(seed, epoch)`). Default `true`.
    pub shuffle: bool,
    /// Drop the last incomplete batch. Default `false`.
    pub drop_last: bool,
    /// Seed of shuffling and augmentation. Default `0`.
    pub seed: u64,
    /// Worker threads (a rayon pool of this size). Default `2`.
    pub threads: usize,
    /// Batches prepared ahead of the consumer. Default `2`.
    pub prefetch: usize,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig { batch_size: 1, shuffle: true, drop_last: false, seed: 0, threads: 2, prefetch: 2 }
    }
}

fn check_range(what: &str, r: [f64; 2]) -> PipelineResult<()> {
    if !(r[0].is_finite() && r[1].is_finite() && r[0] <= r[1]) {
        return Err(PipelineError::Config(format!("{what} must be a finite [low, high] with low <= high, got {r:?}")));
    }
    Ok(())
}

fn check_prob(what: &str, p: f64) -> PipelineResult<()> {
    if !(0.0..=1.0).contains(&p) {
        return Err(PipelineError::Config(format!("{what} must be a probability in [0, 1], got {p}")));
    }
    Ok(())
}

impl PipelineConfig {
    /// Parses a JSON config (unknown keys are errors) and validates it.
    pub fn from_json(text: &str) -> PipelineResult<PipelineConfig> {
        let c: PipelineConfig = serde_json::from_str(text).map_err(|e| PipelineError::Config(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// The test-mode config (deterministic resize + crop only) with these sizes.
    pub fn test_mode(&self) -> PipelineConfig {
        PipelineConfig { train: false, pair: false, ..self.clone() }
    }

    /// Checks ranges, probabilities and sizes.
    pub fn validate(&self) -> PipelineResult<()> {
        let i = &self.image;
        if i.final_size[0] == 0 || i.final_size[1] == 0 {
            return Err(PipelineError::Config(format!("image.final_size must be positive, got {:?}", i.final_size)));
        }
        check_range("image.resize_range", i.resize_range)?;
        check_range("image.crop_y_range", i.crop_y_range)?;
        check_range("image.rotate_deg", i.rotate_deg)?;
        check_prob("image.flip_prob", i.flip_prob)?;
        let p = &i.photometric;
        check_prob("image.photometric.prob", p.prob)?;
        check_prob("image.photometric.channel_swap_prob", p.channel_swap_prob)?;
        check_range("image.photometric.contrast_range", p.contrast_range)?;
        check_range("image.photometric.saturation_range", p.saturation_range)?;
        if !(p.brightness_delta >= 0.0 && p.hue_delta >= 0.0) {
            return Err(PipelineError::Config("photometric brightness_delta and hue_delta must be >= 0".into()));
        }
        let b = &self.bev;
        check_range("bev.rotate_deg", b.rotate_deg)?;
        check_range("bev.scale", b.scale)?;
        if b.scale[0] <= 0.0 {
            return Err(PipelineError::Config(format!("bev.scale must be positive, got {:?}", b.scale)));
        }
        check_prob("bev.flip_x_prob", b.flip_x_prob)?;
        check_prob("bev.flip_y_prob", b.flip_y_prob)?;
        if self.normalize.std.iter().any(|s| s.is_nan() || *s <= 0.0) {
            return Err(PipelineError::Config(format!("normalize.std must be positive, got {:?}", self.normalize.std)));
        }
        Ok(())
    }
}

impl LoaderConfig {
    /// Parses a JSON loader config (unknown keys are errors) and validates it.
    pub fn from_json(text: &str) -> PipelineResult<LoaderConfig> {
        let c: LoaderConfig = serde_json::from_str(text).map_err(|e| PipelineError::Config(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Checks sizes.
    pub fn validate(&self) -> PipelineResult<()> {
        if self.batch_size == 0 || self.threads == 0 {
            return Err(PipelineError::Config(format!(
                "loader batch_size and threads must be positive, got {} and {}",
                self.batch_size, self.threads
            )));
        }
        Ok(())
    }
}
