//! The family registry: `model.family` -> a built detector (on a fresh `VarMap`, initialised
//! from the seeded streams of `bevcon_train::SeededVarMap`), its EMA twin when BEVCon is
//! active, and the facts the glue needs (cameras, neck channels, input size).
//!
//! The registry is data: [`FAMILIES`] has one [`FamilyInfo`] per family (its `model.family`
//! name, the Cargo feature of this crate that builds it, and, when built, its [`FamilyHooks`]:
//! check = parse + validate + fill the defaults of its `model.<name>` section, build = the
//! detector from the checked section). Adding a family is its crate, one feature line in
//! `crates/bevcon-cli/Cargo.toml`, one entry here with its hooks module, and its configs.
//! A config naming a family that is known but not built says which feature to enable; an
//! unknown name lists the known ones.

use anyhow::{bail, Result};
#[cfg(any(feature = "bevformer", feature = "bevdet", feature = "sparse4d"))]
use anyhow::{anyhow, Context};
use bevcon_core::bevcon::BevconConfig;
use bevcon_core::detector::{Detection, Detector, FrameInput};
use bevcon_core::ema::EmaTwin;
use bevcon_core::view::History;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde_norway::Value;

use crate::config::ModelConfig;

/// What the CLI calls of a built family.
#[derive(Debug, Clone, Copy)]
pub struct FamilyHooks {
    /// Parses the family's `model.<name>` section, validates it, and returns it with every
    /// default filled in (what `RUN/config.yaml` records).
    pub check: fn(&Value) -> Result<Value>,
    /// Builds the detector from the checked section: (section, BEVCon config, with the EMA
    /// twin, seed, the dtype of its variables and activations, device).
    pub build: fn(&Value, &BevconConfig, bool, u64, DType, &Device) -> Result<FamilyModel>,
    /// What the (checked) section needs from the data pipeline for training.
    pub needs: fn(&Value) -> FamilyNeeds,
}

/// What a family's config needs from the training data beyond images, rigs and boxes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FamilyNeeds {
    /// Lidar points per camera (`data.pipeline.lidar_depth`), for depth supervision.
    pub lidar_depth: bool,
}

/// A family that needs nothing beyond images, rigs and boxes.
#[allow(dead_code)] // unused in a binary built without such a family
fn needs_nothing(_: &Value) -> FamilyNeeds {
    FamilyNeeds::default()
}

/// A known family: its `model.family` name, the Cargo feature that builds it, and its hooks
/// when this binary has it.
#[derive(Debug, Clone, Copy)]
pub struct FamilyInfo {
    /// The `model.family` value (and the name of its section).
    pub name: &'static str,
    /// The Cargo feature of `bevcon-cli` that builds it.
    pub feature: &'static str,
    /// Its hooks, `None` when it is not built into this binary.
    pub hooks: Option<FamilyHooks>,
}

impl FamilyInfo {
    /// Whether it is built into this binary.
    pub fn built(&self) -> bool {
        self.hooks.is_some()
    }
}

/// Every family the CLI knows.
pub const FAMILIES: &[FamilyInfo] = &[
    FamilyInfo { name: "bevformer", feature: "bevformer", hooks: BEVFORMER },
    FamilyInfo { name: "bevdet", feature: "bevdet", hooks: BEVDET },
    FamilyInfo { name: "sparse4d", feature: "sparse4d", hooks: SPARSE4D },
];

#[cfg(feature = "bevformer")]
const BEVFORMER: Option<FamilyHooks> = Some(FamilyHooks { check: bevformer_family::check, build: bevformer_family::build, needs: needs_nothing });
#[cfg(not(feature = "bevformer"))]
const BEVFORMER: Option<FamilyHooks> = None;
#[cfg(feature = "bevdet")]
const BEVDET: Option<FamilyHooks> = Some(FamilyHooks { check: bevdet_family::check, build: bevdet_family::build, needs: bevdet_family::needs });
#[cfg(not(feature = "bevdet"))]
const BEVDET: Option<FamilyHooks> = None;
#[cfg(feature = "sparse4d")]
const SPARSE4D: Option<FamilyHooks> = Some(FamilyHooks { check: sparse4d_family::check, build: sparse4d_family::build, needs: needs_nothing });
#[cfg(not(feature = "sparse4d"))]
const SPARSE4D: Option<FamilyHooks> = None;

/// Video-mode inference (the reference BEVFormer's `video_test_mode`): one frame given the
/// previous frame's representation, returning this frame's to carry on.
pub trait VideoPredict {
    /// Detections of `frame` (`[1, N, 3, H, W]` + rig) and its final representation.
    fn predict_frame(&self, frame: &FrameInput, prev: Option<&History>) -> Result<(Vec<Vec<Detection>>, Tensor)>;
}

/// A family's detector as the CLI drives it.
pub trait FamilyDetector: Send + Sync {
    /// The core detector interface (training, BEVCon, batch inference).
    fn detector(&self) -> &dyn Detector;
    /// Video-mode inference, for temporal families that have it.
    fn video(&self) -> Option<&dyn VideoPredict> {
        None
    }
}

/// A built model.
pub struct FamilyModel {
    /// The detector (online branch).
    pub detector: Box<dyn FamilyDetector>,
    /// Its variables (BatchNorm running statistics included).
    pub varmap: VarMap,
    /// The EMA twin of the image encoder (when built with `with_ema`).
    pub ema: Option<EmaTwin>,
    /// Channels of every neck level, finest first (for the perspective contrast).
    pub image_channels: Vec<usize>,
    /// Cameras the model expects.
    pub num_cams: usize,
    /// Frames of the temporal training queue (1 = single frame).
    pub queue_length: usize,
}

/// Looks the family up; errors say which feature to enable or which names exist.
pub fn family_info(name: &str) -> Result<FamilyInfo> {
    lookup(FAMILIES, name)
}

/// [`family_info`] over a given table.
fn lookup(table: &[FamilyInfo], name: &str) -> Result<FamilyInfo> {
    match table.iter().find(|f| f.name == name) {
        Some(f) if f.built() => Ok(*f),
        Some(f) => bail!(
            "model.family `{}`: this bevcon binary was built without that family; rebuild with `--features {}` (e.g. `cargo build -p bevcon-cli --features {}`)",
            f.name,
            f.feature,
            f.feature
        ),
        None => {
            let known: Vec<String> = table.iter().map(|f| format!("{} (feature `{}`)", f.name, f.feature)).collect();
            bail!("model.family `{name}` is not a known family; known: {}", known.join(", "))
        }
    }
}

/// Builds the detector fresh on `dev` in `dtype` (every variable drawn from the ChaCha8 stream
/// of (`seed`, its name), then the family's own initialisation; BatchNorm statistics f32 in a
/// half-precision model), and its EMA twin when `with_ema` and BEVCon is active (a copy of the online
/// weights, in the same dtype).
pub fn build(model: &ModelConfig, bevcon: &BevconConfig, with_ema: bool, seed: u64, dtype: DType, dev: &Device) -> Result<FamilyModel> {
    let info = family_info(&model.family)?;
    let Some(hooks) = info.hooks else { bail!("model.family `{}`: not built into this binary", info.name) };
    let Some(section) = model.section() else { bail!("model.family is `{}` but the config has no `model.{}` section", info.name, info.name) };
    let built = (hooks.build)(section, bevcon, with_ema, seed, dtype, dev)?;
    let cams = bevcon_data::CAMERAS.len();
    if built.num_cams != cams {
        bail!("model.{}.num_cams is {}, but the data pipeline yields the {cams} nuScenes cameras", info.name, built.num_cams);
    }
    Ok(built)
}

#[cfg(feature = "bevformer")]
impl VideoPredict for bevcon_bevformer::BevFormer {
    fn predict_frame(&self, frame: &FrameInput, prev: Option<&History>) -> Result<(Vec<Vec<Detection>>, Tensor)> {
        self.predict_sequential(frame, prev).context("BEVFormer video-mode inference")
    }
}

#[cfg(feature = "bevformer")]
impl FamilyDetector for bevcon_bevformer::BevFormer {
    fn detector(&self) -> &dyn Detector {
        self
    }
    fn video(&self) -> Option<&dyn VideoPredict> {
        (self.config().queue_length > 1).then_some(self as &dyn VideoPredict)
    }
}

/// The BEVFormer family's hooks.
#[cfg(feature = "bevformer")]
mod bevformer_family {
    use super::*;
    use bevcon_bevformer::{build_encoder, BevFormer, BevFormerConfig};

    fn parse(section: &Value) -> Result<BevFormerConfig> {
        serde_norway::from_value(section.clone()).map_err(|e| anyhow!("{e}"))
    }

    pub fn check(section: &Value) -> Result<Value> {
        let cfg = parse(section)?;
        cfg.validate()?;
        serde_norway::to_value(&cfg).context("serialising the checked section")
    }

    pub fn build(section: &Value, bevcon: &BevconConfig, with_ema: bool, seed: u64, dtype: DType, dev: &Device) -> Result<FamilyModel> {
        let cfg = parse(section)?;
        let varmap = VarMap::new();
        let vb = bevcon_train::seeded_var_builder(&varmap, seed, dtype, dev);
        let detector = BevFormer::new(&cfg, vb).context("building the BEVFormer detector (model.bevformer)")?;
        detector.init_weights(&varmap).context("initialising the BEVFormer detector (sampling offsets)")?;
        let ema = if with_ema && bevcon.active() {
            let c = cfg.clone();
            Some(
                EmaTwin::new(&varmap, dtype, dev, bevcon.ema_momentum, bevcon.ema_train_mode, move |vb| {
                    build_encoder(&c, vb).map_err(bevcon_core::CoreError::from)
                })
                .context("building the EMA twin of the BEVFormer image encoder")?,
            )
        } else {
            None
        };
        let image_channels = vec![cfg.img_neck.out_channels; cfg.num_levels()];
        Ok(FamilyModel { detector: Box::new(detector), varmap, ema, image_channels, num_cams: cfg.num_cams, queue_length: cfg.queue_length })
    }
}

#[cfg(feature = "bevdet")]
impl FamilyDetector for bevcon_bevdet::BevDet {
    fn detector(&self) -> &dyn Detector {
        self
    }
}

/// The BEVDet family's hooks (BEVDet and BEVDet4D: `num_adj`).
#[cfg(feature = "bevdet")]
mod bevdet_family {
    use super::*;
    use bevcon_bevdet::{build_encoder, BevDet, BevDetConfig};

    fn parse(section: &Value) -> Result<BevDetConfig> {
        serde_norway::from_value(section.clone()).map_err(|e| anyhow!("{e}"))
    }

    pub fn check(section: &Value) -> Result<Value> {
        let cfg = parse(section)?;
        cfg.validate()?;
        serde_norway::to_value(&cfg).context("serialising the checked section")
    }

    /// Depth supervision and the depth oracle read the batch's lidar depth.
    pub fn needs(section: &Value) -> FamilyNeeds {
        FamilyNeeds { lidar_depth: parse(section).is_ok_and(|c| c.depth_supervision.enabled || c.img_view_transformer.depth_oracle) }
    }

    pub fn build(section: &Value, bevcon: &BevconConfig, with_ema: bool, seed: u64, dtype: DType, dev: &Device) -> Result<FamilyModel> {
        let cfg = parse(section)?;
        let varmap = VarMap::new();
        let vb = bevcon_train::seeded_var_builder(&varmap, seed, dtype, dev);
        let detector = BevDet::new(&cfg, vb).context("building the BEVDet detector (model.bevdet)")?;
        let ema = if with_ema && bevcon.active() {
            let c = cfg.clone();
            Some(
                EmaTwin::new(&varmap, dtype, dev, bevcon.ema_momentum, bevcon.ema_train_mode, move |vb| {
                    build_encoder(&c, vb).map_err(bevcon_core::CoreError::from)
                })
                .context("building the EMA twin of the BEVDet image encoder")?,
            )
        } else {
            None
        };
        let image_channels = vec![cfg.img_neck.out_channels; cfg.feature_strides().len()];
        Ok(FamilyModel { detector: Box::new(detector), varmap, ema, image_channels, num_cams: cfg.num_cams, queue_length: cfg.queue_length() })
    }
}

#[cfg(feature = "sparse4d")]
impl FamilyDetector for bevcon_sparse4d::Sparse4d {
    fn detector(&self) -> &dyn Detector {
        self
    }
}

/// The Sparse4D family's hooks (v1, single frame). The initial anchors come from the `.npy`
/// file `model.sparse4d.anchors` names (`bevcon data anchors`), read here; without it they
/// start on the fallback grid.
#[cfg(feature = "sparse4d")]
mod sparse4d_family {
    use super::*;
    use bevcon_sparse4d::{build_encoder, Sparse4d, Sparse4dConfig};

    fn parse(section: &Value) -> Result<Sparse4dConfig> {
        serde_norway::from_value(section.clone()).map_err(|e| anyhow!("{e}"))
    }

    pub fn check(section: &Value) -> Result<Value> {
        let cfg = parse(section)?;
        cfg.validate()?;
        if let Some(p) = &cfg.anchors {
            let path = std::path::Path::new(p);
            if !path.is_file() {
                bail!("model.sparse4d.anchors: `{p}` is not a file (write it with `bevcon data anchors --dataroot DIR --version V --split TRAIN --out {p}`)");
            }
        }
        serde_norway::to_value(&cfg).context("serialising the checked section")
    }

    pub fn build(section: &Value, bevcon: &BevconConfig, with_ema: bool, seed: u64, dtype: DType, dev: &Device) -> Result<FamilyModel> {
        let cfg = parse(section)?;
        let anchors = match &cfg.anchors {
            Some(p) => Some(bevcon_data::anchors::read_anchors(std::path::Path::new(p)).with_context(|| format!("reading the initial anchors (model.sparse4d.anchors = {p})"))?),
            None => None,
        };
        let varmap = VarMap::new();
        let vb = bevcon_train::seeded_var_builder(&varmap, seed, dtype, dev);
        let detector = Sparse4d::new(&cfg, vb).context("building the Sparse4D detector (model.sparse4d)")?;
        detector.init_anchors(&varmap, anchors.as_deref()).context("initialising the Sparse4D anchors (model.sparse4d.anchors)")?;
        let ema = if with_ema && bevcon.active() {
            let c = cfg.clone();
            Some(
                EmaTwin::new(&varmap, dtype, dev, bevcon.ema_momentum, bevcon.ema_train_mode, move |vb| {
                    build_encoder(&c, vb).map_err(bevcon_core::CoreError::from)
                })
                .context("building the EMA twin of the Sparse4D image encoder")?,
            )
        } else {
            None
        };
        let image_channels = vec![cfg.img_neck.out_channels; cfg.num_levels()];
        Ok(FamilyModel { detector: Box::new(detector), varmap, ema, image_channels, num_cams: cfg.num_cams, queue_length: cfg.num_frames })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_family_lists_the_known_ones() {
        let e = family_info("fakefam").unwrap_err().to_string();
        assert!(e.contains("fakefam") && e.contains("bevformer (feature `bevformer`)"), "{e}");
    }

    #[test]
    fn family_built_without_its_feature_names_the_feature_to_enable() {
        fn check(_: &Value) -> Result<Value> {
            Ok(Value::Null)
        }
        fn build(_: &Value, _: &BevconConfig, _: bool, _: u64, _: DType, _: &Device) -> Result<FamilyModel> {
            bail!("not in this test")
        }
        let hooks = FamilyHooks { check, build, needs: needs_nothing };
        let table = [FamilyInfo { name: "fakefam", feature: "fake-feature", hooks: None }, FamilyInfo { name: "other", feature: "other", hooks: Some(hooks) }];
        let e = lookup(&table, "fakefam").unwrap_err().to_string();
        assert!(e.contains("model.family `fakefam`") && e.contains("--features fake-feature"), "{e}");
        assert_eq!(lookup(&table, "other").unwrap().feature, "other");
        #[cfg(feature = "bevformer")]
        assert!(family_info("bevformer").is_ok());
        #[cfg(not(feature = "bevformer"))]
        assert!(family_info("bevformer").unwrap_err().to_string().contains("--features bevformer"));
    }
}
