//! Options of a synthetic dataset (kept apart from the generator itself).

use crate::error::{Result, SynthError};
use std::path::PathBuf;

/// What to write and how big. Build one with [`SynthConfig::new`] and adjust the fields;
/// [`SynthConfig::validate`] is called by [`crate::generate()`].
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// The dataset root (`DATAROOT`); created if missing.
    pub out: PathBuf,
    /// The version folder name (default `v1.0-synth`).
    pub version: String,
    /// Number of scenes (one log each).
    pub scenes: usize,
    /// Key frames (samples) per scene, at 2 Hz.
    pub samples_per_scene: usize,
    /// Camera image width in pixels (intrinsics are the 1600x900 rig scaled to it).
    pub width: u32,
    /// Camera image height in pixels.
    pub height: u32,
    /// The seed: the same seed and options give the same bytes.
    pub seed: u64,
    /// Write the tables only (no images, no point clouds). `num_lidar_pts` and the visibility
    /// then come from the cheap analytic estimate of [`crate::lidar::estimate`].
    pub tables_only: bool,
    /// Fraction of scenes held out in the `synth_val` split (at least one scene when > 0 and
    /// there are two scenes or more).
    pub val_fraction: f64,
    /// JPEG quality, 1..=100.
    pub jpeg_quality: u8,
    /// When set, also write the generator's own per-annotation velocity and per-camera
    /// projection to this JSON file (the format of `bevcon data dump-annotations`).
    pub dump_annotations: Option<PathBuf>,
}

impl SynthConfig {
    /// Defaults: `v1.0-synth`, 10 scenes x 40 samples, 400x225 images, seed 0, val fraction
    /// 0.2, JPEG quality 90.
    pub fn new(out: impl Into<PathBuf>) -> SynthConfig {
        SynthConfig {
            out: out.into(),
            version: "v1.0-synth".to_string(),
            scenes: 10,
            samples_per_scene: 40,
            width: 400,
            height: 225,
            seed: 0,
            tables_only: false,
            val_fraction: 0.2,
            jpeg_quality: 90,
            dump_annotations: None,
        }
    }

    /// Checks the options; returns [`SynthError::Config`] naming the bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(SynthError::Config(m));
        if self.scenes == 0 || self.scenes > 9999 {
            return bad(format!("scenes must be in 1..=9999, got {}", self.scenes));
        }
        if self.samples_per_scene == 0 || self.samples_per_scene > 400 {
            return bad(format!(
                "samples per scene must be in 1..=400, got {}",
                self.samples_per_scene
            ));
        }
        if self.width < 16 || self.height < 16 || self.width > 4096 || self.height > 4096 {
            return bad(format!(
                "image size must be between 16x16 and 4096x4096, got {}x{}",
                self.width, self.height
            ));
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return bad(format!("val fraction must be in [0, 1), got {}", self.val_fraction));
        }
        if self.jpeg_quality == 0 || self.jpeg_quality > 100 {
            return bad(format!("JPEG quality must be in 1..=100, got {}", self.jpeg_quality));
        }
        let v = &self.version;
        if v.is_empty() || v.contains('/') || v.contains('\\') || v == "." || v == ".." {
            return bad(format!("version must be a plain folder name, got '{v}'"));
        }
        Ok(())
    }

    /// Parses `WxH` (e.g. `400x225`).
    pub fn parse_size(s: &str) -> Result<(u32, u32)> {
        let err = || SynthError::Config(format!("image size must look like 400x225, got '{s}'"));
        let (w, h) = s.split_once(['x', 'X']).ok_or_else(err)?;
        let w = w.trim().parse::<u32>().map_err(|_| err())?;
        let h = h.trim().parse::<u32>().map_err(|_| err())?;
        Ok((w, h))
    }

    /// Indices of the scenes in the `synth_val` split (spread evenly over the scenes).
    pub fn val_scene_indices(&self) -> Vec<usize> {
        let n = self.scenes;
        if n < 2 || self.val_fraction <= 0.0 {
            return Vec::new();
        }
        let nv = ((n as f64 * self.val_fraction).round() as usize).clamp(1, n - 1);
        let mut v: Vec<usize> =
            (0..nv).map(|j| (((j as f64 + 0.5) * n as f64 / nv as f64) as usize).min(n - 1)).collect();
        v.dedup();
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_options_are_rejected_naming_the_option() {
        let ok = SynthConfig::new("/tmp/x");
        assert!(ok.validate().is_ok());
        let cases: [(&str, SynthConfig); 5] = [
            ("scenes", SynthConfig { scenes: 0, ..ok.clone() }),
            ("samples per scene", SynthConfig { samples_per_scene: 0, ..ok.clone() }),
            ("image size", SynthConfig { width: 8, ..ok.clone() }),
            ("val fraction", SynthConfig { val_fraction: 1.0, ..ok.clone() }),
            ("version", SynthConfig { version: "a/b".into(), ..ok.clone() }),
        ];
        for (what, c) in cases {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(what), "{e} does not name {what}");
        }
    }

    #[test]
    fn image_size_parses_w_by_h() {
        assert_eq!(SynthConfig::parse_size("400x225").unwrap(), (400, 225));
        assert_eq!(SynthConfig::parse_size("1600X900").unwrap(), (1600, 900));
        assert!(SynthConfig::parse_size("400").is_err());
        assert!(SynthConfig::parse_size("ax2").is_err());
    }

    #[test]
    fn val_split_is_held_out_nonempty_and_spread() {
        let mut c = SynthConfig::new("/tmp/x");
        c.scenes = 2;
        c.val_fraction = 0.2;
        assert_eq!(c.val_scene_indices(), vec![1]);
        c.scenes = 850;
        c.val_fraction = 150.0 / 850.0;
        let v = c.val_scene_indices();
        assert_eq!(v.len(), 150);
        assert!(v.windows(2).all(|w| w[1] > w[0]));
        c.scenes = 1;
        assert!(c.val_scene_indices().is_empty(), "a single scene stays in train");
    }
}
