//! The view-transform trait: multi-level multi-camera image features + the camera rig (+
//! optional history) -> the family's scene representation, plus per-layer features of given
//! boxes for BEVCon's instance contrast.
//!
//! Dense families (BEVDet, BEVFormer) return one BEV map per encoder layer and let the core
//! pool box features from them (RoI Align on the BEV, [`crate::instance`]); sparse families
//! (Sparse4D) return instance features per decoder layer and answer box probes themselves, by
//! adding one query anchored at each probe box (excluded from matching and from the detection
//! loss) and returning its feature after every layer.

use crate::error::{expect_dims, CoreError, Result};
use crate::rig::{BevGrid, RigTensors};
use crate::targets::BoxTargets;
use candle_core::Tensor;

/// Multi-level multi-camera image features (the neck's outputs).
#[derive(Debug, Clone)]
pub struct ImageFeatures {
    /// One tensor per level, each `[B, N, C, H_l, W_l]`, finest first.
    pub levels: Vec<Tensor>,
    /// Stride of each level relative to the network-input image, pixels.
    pub strides: Vec<usize>,
}

impl ImageFeatures {
    /// Checks levels and strides agree and every level is `[B, N, C, _, _]` with the same B, N.
    /// Returns `(B, N)`.
    pub fn check(&self) -> Result<(usize, usize)> {
        if self.levels.is_empty() || self.levels.len() != self.strides.len() {
            return Err(CoreError::Contract(format!(
                "ImageFeatures: {} levels but {} strides",
                self.levels.len(),
                self.strides.len()
            )));
        }
        let (b, n) = match self.levels[0].dims() {
            [b, n, _, _, _] => (*b, *n),
            d => {
                return Err(CoreError::Shape {
                    what: "ImageFeatures level 0".into(),
                    expected: "[B, N, C, H, W]".into(),
                    got: format!("{d:?}"),
                })
            }
        };
        for (i, l) in self.levels.iter().enumerate() {
            expect_dims(l, &format!("ImageFeatures level {i}"), &[b, n, usize::MAX, usize::MAX, usize::MAX])?;
        }
        Ok((b, n))
    }
}

/// The previous frames' scene for temporal models, computed without gradient.
#[derive(Debug, Clone)]
pub struct History {
    /// The previous frame's main representation (BEVFormer's final BEV and BEVDet4D's BEV map,
    /// `[B, C, H, W]`; a sparse family's instance features).
    pub prev: Tensor,
    /// `[B, 4, 4]` previous BEV frame -> current BEV frame (the ego motion, with both frames'
    /// BEV augmentation folded in).
    pub prev_to_cur: Tensor,
    /// Further named tensors a family carries from frame to frame (e.g. a Sparse4D instance
    /// bank's `anchors`, `scores`, `timestamps`); empty for a family with one.
    pub extra: Vec<(String, Tensor)>,
}

impl History {
    /// A history of one representation.
    pub fn new(prev: Tensor, prev_to_cur: Tensor) -> Self {
        Self { prev, prev_to_cur, extra: Vec::new() }
    }
    /// Adds (or replaces) a named tensor.
    pub fn with(mut self, name: impl Into<String>, t: Tensor) -> Self {
        let name = name.into();
        self.extra.retain(|(n, _)| *n != name);
        self.extra.push((name, t));
        self
    }
    /// The named tensor, if carried.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.extra.iter().find(|(n, _)| n == name).map(|(_, t)| t)
    }
}

/// Everything a view transform reads.
#[derive(Debug, Clone, Copy)]
pub struct ViewInput<'a> {
    /// The neck's features.
    pub features: &'a ImageFeatures,
    /// The camera rig of the same view.
    pub rig: &'a RigTensors,
    /// The previous frame's representation, for temporal models.
    pub history: Option<&'a History>,
    /// Boxes whose per-layer features are wanted (one entry per sample), for families that
    /// answer probes by injecting queries (sparse families). Dense families ignore it. A
    /// sparse family adds one query anchored at each probe box and runs it through its decoder
    /// with the learned queries, under three rules: the probe queries are **not** in
    /// [`SparseInstances`] (only the learned queries are), so they take no part in matching,
    /// in the detection loss or in decoding; the learned queries never attend to them (a
    /// probe may attend to the learned queries), so the learned queries' outputs are the same
    /// with and without probes; their per-layer features are [`ViewOutput::probe_features`].
    pub probes: Option<&'a [BoxTargets]>,
    /// Training mode (dropout, BatchNorm statistics).
    pub train: bool,
}

/// A dense BEV representation: one map per encoder layer.
#[derive(Debug, Clone)]
pub struct DenseBev {
    /// One map per layer, each `[B, C_l, H_l, W_l]` over the extent of [`DenseBev::grid`]; the
    /// last is the final BEV, on `grid` itself. Earlier layers may be coarser (a BEV encoder's
    /// stages: `H_l x W_l` cells over the same extent) and have other channels
    /// ([`ViewTransform::layer_channels`]); most families have `C_l = C` and the grid's size.
    pub layers: Vec<Tensor>,
    /// The grid of the final map (every layer covers its extent).
    pub grid: BevGrid,
}

impl DenseBev {
    /// The grid of layer `l`: `grid`'s extent with that map's rows and columns.
    pub fn layer_grid(&self, l: usize) -> Result<BevGrid> {
        let map = self.layers.get(l).ok_or_else(|| CoreError::Contract(format!("DenseBev has no layer {l}")))?;
        let d = map.dims();
        if d.len() != 4 {
            return Err(CoreError::Shape { what: format!("DenseBev layer {l}"), expected: "[B, C, H, W]".into(), got: format!("{d:?}") });
        }
        Ok(BevGrid { h: d[2], w: d[3], ..self.grid })
    }
}

/// A sparse representation: instance features and anchors per decoder layer.
#[derive(Debug, Clone)]
pub struct SparseInstances {
    /// `[B, Q, C]` per layer.
    pub features: Vec<Tensor>,
    /// `[B, Q, A]` anchors per layer (family-defined box code).
    pub anchors: Vec<Tensor>,
}

/// The family's scene representation.
#[derive(Debug, Clone)]
pub enum SceneRepr {
    /// BEVDet, BEVFormer.
    Dense(DenseBev),
    /// Sparse4D.
    Sparse(SparseInstances),
}

/// What a view transform returns.
#[derive(Debug, Clone)]
pub struct ViewOutput {
    /// The scene representation.
    pub repr: SceneRepr,
    /// Features of the probe boxes, for families that answer probes themselves: per layer, per
    /// sample, `[n_i, C]` (n_i = number of probe boxes of sample i). `None` for dense families.
    pub probe_features: Option<Vec<Vec<Tensor>>>,
    /// Intermediate tensors the view transform's own losses read ([`ViewTransform::losses`]),
    /// e.g. a depth distribution; empty for most families.
    pub aux: Vec<(String, Tensor)>,
}

impl ViewOutput {
    /// A dense output with no probe features and no intermediates.
    pub fn dense(layers: Vec<Tensor>, grid: BevGrid) -> Self {
        Self { repr: SceneRepr::Dense(DenseBev { layers, grid }), probe_features: None, aux: Vec::new() }
    }

    /// The named intermediate, if the view transform kept it.
    pub fn aux(&self, name: &str) -> Option<&Tensor> {
        self.aux.iter().find(|(n, _)| n == name).map(|(_, t)| t)
    }

    /// Number of layers of the representation.
    pub fn num_layers(&self) -> usize {
        match &self.repr {
            SceneRepr::Dense(d) => d.layers.len(),
            SceneRepr::Sparse(s) => s.features.len(),
        }
    }
}

/// A view transform: image features -> scene representation. Implemented by every family;
/// shared by BEVCon's two branches (the online and the EMA image features go through the same
/// instance, so gradients from both reach it).
pub trait ViewTransform {
    /// Lifts the features of one view. Shapes: see [`ImageFeatures`], [`RigTensors`],
    /// [`ViewOutput`].
    fn forward(&self, input: &ViewInput<'_>) -> Result<ViewOutput>;

    /// Channels of the representation (`C` of every layer; of the last where they differ).
    fn channels(&self) -> usize;

    /// Layers of the representation (BEV encoder layers or decoder layers).
    fn num_layers(&self) -> usize;

    /// Channels of each layer, in layer order. The default: [`ViewTransform::channels`] for
    /// every layer.
    fn layer_channels(&self) -> Vec<usize> {
        vec![self.channels(); self.num_layers()]
    }

    /// Whether the family answers probes itself ([`ViewOutput::probe_features`]) rather than
    /// letting the core pool them from dense maps.
    fn answers_probes(&self) -> bool {
        false
    }

    /// The view transform's own training losses on an output of the online view (e.g.
    /// Sparse4D's depth re-weighting loss, BEVDet's optional depth supervision), already
    /// weighted; part of the detection loss ([`crate::detector::Detector::detection_losses`]).
    /// The default has none.
    fn losses(&self, _output: &ViewOutput, _input: &crate::detector::DetectorInput, _targets: &[BoxTargets]) -> Result<crate::detector::LossTerms> {
        Ok(crate::detector::LossTerms::default())
    }
}
