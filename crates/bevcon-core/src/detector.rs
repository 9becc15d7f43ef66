//! A detector = image encoder (backbone + neck) + view transform + detection head, behind one
//! [`Detector`] trait: losses for training, boxes for inference.

use crate::error::{CoreError, Result};
use crate::rig::RigTensors;
use crate::targets::BoxTargets;
use crate::view::{History, ImageFeatures, ViewInput, ViewOutput, ViewTransform};
use candle_core::Tensor;

/// Backbone + neck: images -> multi-level features. BEVCon builds it twice (online and EMA
/// twin) from two variable sets with identical names.
pub trait ImageEncoder: Send + Sync {
    /// `images`: `[B, N, 3, H, W]` normalised network input. Returns features with levels
    /// `[B, N, C, H_l, W_l]`.
    fn forward(&self, images: &Tensor, train: bool) -> Result<ImageFeatures>;
}

/// Named scalar loss terms (e.g. `cls.0`, `bbox.0`, ..., `ins`, `pers`); the total is their
/// sum. Every term is logged separately by the trainer.
#[derive(Debug, Clone, Default)]
pub struct LossTerms {
    /// `(name, scalar tensor)` in a stable order.
    pub terms: Vec<(String, Tensor)>,
}

impl LossTerms {
    /// Adds a term.
    pub fn push(&mut self, name: impl Into<String>, value: Tensor) {
        self.terms.push((name.into(), value));
    }

    /// Appends all terms of `other`, prefixing their names.
    pub fn extend_prefixed(&mut self, prefix: &str, other: LossTerms) {
        for (n, t) in other.terms {
            self.terms.push((format!("{prefix}{n}"), t));
        }
    }

    /// The sum of all terms (a scalar). Errors when there is no term.
    pub fn total(&self) -> Result<Tensor> {
        let mut it = self.terms.iter();
        let (_, first) = it.next().ok_or_else(|| CoreError::Contract("LossTerms::total of no terms".into()))?;
        let mut acc = first.clone();
        for (_, t) in it {
            acc = (acc + t)?;
        }
        Ok(acc)
    }
}

/// One detected box in the (augmented) BEV frame of its sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// `[cx, cy, cz, w, l, h, yaw, vx, vy]`: gravity centre, size, yaw, velocity.
    pub bev_box: [f32; 9],
    /// Class index (DetectionClass::ALL order).
    pub label: u32,
    /// Confidence in (0, 1].
    pub score: f32,
}

/// A detection head: losses on a view output, and decoding.
pub trait DetectionHead {
    /// The head's named loss terms against the targets (one per sample).
    fn losses(&self, view: &ViewOutput, targets: &[BoxTargets], train: bool) -> Result<LossTerms>;

    /// Decoded boxes, per sample.
    fn decode(&self, view: &ViewOutput) -> Result<Vec<Vec<Detection>>>;
}

/// One frame of input: images and their rig.
#[derive(Debug, Clone)]
pub struct FrameInput {
    /// `[B, N, 3, H, W]`.
    pub images: Tensor,
    /// The rig of these images.
    pub rig: RigTensors,
    /// Optional lidar depth for depth supervision: `[B, N, P, 3]` rows `[u, v, depth]` (network-
    /// input pixels, metres) of the key frame's lidar points seen by each camera, padded with
    /// rows of depth 0 (not points); `None` when the data carries none.
    pub depth_points: Option<Tensor>,
    /// Optional ego-motion signals per sample, `[B, 18]` f32: BEVFormer's CAN-bus vector
    /// (`[0..3]` translation delta to the previous frame of the queue, `[3..7]` ego rotation
    /// quaternion `w, x, y, z`, `[7..16]` CAN-bus acceleration, rotation rate and velocity,
    /// `[16]` ego yaw in radians, `[17]` its delta to the previous frame in degrees; the data
    /// side fills it, docs/bevformer.md). `None` when the data carries none; families that do
    /// not read it ignore it.
    pub can_bus: Option<Tensor>,
    /// Optional `[B]` f64 timestamps of the samples' key frames, seconds (the data's
    /// microseconds / 1e6), for families that compensate motion over time (Sparse4D's
    /// multi-frame keypoints); `None` when the data carries none.
    pub timestamp: Option<Tensor>,
}

impl FrameInput {
    /// A frame of images and their rig, without lidar depth, CAN bus or timestamps.
    pub fn new(images: Tensor, rig: RigTensors) -> Self {
        Self { images, rig, depth_points: None, can_bus: None, timestamp: None }
    }
}

/// A detector's input: the current frame and, for temporal models, previous frames.
#[derive(Debug, Clone)]
pub struct DetectorInput {
    /// The current frame.
    pub current: FrameInput,
    /// Previous frames, oldest first, each with its `[B, 4, 4]` transform from its BEV frame to
    /// the current BEV frame. Empty for single-frame training (T = 1).
    pub previous: Vec<(FrameInput, Tensor)>,
}

/// The detector interface the trainer and BEVCon use.
pub trait Detector {
    /// The online backbone + neck.
    fn encoder(&self) -> &dyn ImageEncoder;
    /// The view transform.
    fn view_transform(&self) -> &dyn ViewTransform;
    /// The head.
    fn head(&self) -> &dyn DetectionHead;

    /// The history for the current frame, computed from `input.previous` without gradient
    /// (temporal families override this; the default has none).
    fn history(&self, _input: &DetectorInput) -> Result<Option<History>> {
        Ok(None)
    }

    /// Runs encoder and view transform on the current frame. Returns the features too (BEVCon's
    /// perspective contrast pools them).
    fn lift(&self, input: &DetectorInput, probes: Option<&[BoxTargets]>, train: bool) -> Result<(ImageFeatures, ViewOutput)> {
        let features = self.encoder().forward(&input.current.images, train)?;
        let history = self.history(input)?;
        let view = self.lift_features(&features, &input.current, history.as_ref(), probes, train)?;
        Ok((features, view))
    }

    /// The view transform on given image features of `frame` (the online features in
    /// [`Detector::lift`], the EMA twin's in BEVCon's second branch). The default builds the
    /// [`ViewInput`] from the frame's rig; a family that reads further per-frame inputs (e.g.
    /// BEVFormer's [`FrameInput::can_bus`]) overrides it, so both branches see them.
    fn lift_features(&self, features: &ImageFeatures, frame: &FrameInput, history: Option<&History>, probes: Option<&[BoxTargets]>, train: bool) -> Result<ViewOutput> {
        self.view_transform().forward(&ViewInput { features, rig: &frame.rig, history, probes, train })
    }

    /// Auxiliary losses on the online view's image features (e.g. a perspective head), added
    /// to the detection losses wherever they are computed ([`Detector::losses`], BEVCon's online
    /// branch). The default has none.
    fn image_losses(&self, _features: &ImageFeatures, _input: &DetectorInput, _targets: &[BoxTargets]) -> Result<LossTerms> {
        Ok(LossTerms::default())
    }

    /// The detection loss `L_det` of a lifted online view, assembled in this one place (used by
    /// [`Detector::losses`] and by BEVCon's online branch): the head's terms on the view
    /// output, then the view transform's own ([`ViewTransform::losses`]), then
    /// [`Detector::image_losses`] on the features.
    fn detection_losses(&self, features: &ImageFeatures, view: &ViewOutput, input: &DetectorInput, targets: &[BoxTargets]) -> Result<LossTerms> {
        standard_detection_losses(self, features, view, input, targets)
    }

    /// Detection losses of a batch: [`Detector::lift`] in training mode, then
    /// [`Detector::detection_losses`].
    fn losses(&self, input: &DetectorInput, targets: &[BoxTargets]) -> Result<LossTerms> {
        let (features, view) = self.lift(input, None, true)?;
        self.detection_losses(&features, &view, input, targets)
    }

    /// Inference: boxes per sample in the BEV frame.
    fn predict(&self, input: &DetectorInput) -> Result<Vec<Vec<Detection>>> {
        let (_, view) = self.lift(input, None, false)?;
        self.head().decode(&view)
    }
}

/// The default [`Detector::detection_losses`]: the head's terms on the view output, then the
/// view transform's own ([`ViewTransform::losses`]), then [`Detector::image_losses`]. A family
/// that adds terms of its own (Sparse4D's denoising queries) calls this first.
pub fn standard_detection_losses<D: Detector + ?Sized>(det: &D, features: &ImageFeatures, view: &ViewOutput, input: &DetectorInput, targets: &[BoxTargets]) -> Result<LossTerms> {
    let mut terms = det.head().losses(view, targets, true)?;
    terms.terms.extend(det.view_transform().losses(view, input, targets)?.terms);
    terms.terms.extend(det.image_losses(features, input, targets)?.terms);
    Ok(terms)
}
