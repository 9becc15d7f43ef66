//! Devkit-like evaluation boxes: [`DetectionBox`] (a ground-truth or predicted box in the
//! global frame) and [`EvalBoxes`] (boxes grouped by sample, in sample order).

use bevcon_data::boxes::DetectionClass;
use indexmap::IndexMap;

/// The devkit's attribute names, in its order (`ATTRIBUTE_NAMES` of the detection eval).
pub const ATTRIBUTE_NAMES: [&str; 8] = [
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
];

/// The interned attribute name: `""` (no attribute) or one of [`ATTRIBUTE_NAMES`].
pub fn intern_attribute(name: &str) -> Option<&'static str> {
    if name.is_empty() {
        return Some("");
    }
    ATTRIBUTE_NAMES.iter().copied().find(|a| *a == name)
}

/// One box of the detection evaluation (the devkit's `DetectionBox`), global frame.
///
/// Shapes: `translation` = centre (x, y, z), metres; `size` = `[w, l, h]`, metres;
/// `rotation` = quaternion `[w, x, y, z]` (not necessarily normalised, as in the files);
/// `velocity` = (vx, vy) m/s, NaN when unknown; `ego_translation` = `translation` minus the
/// ego position of the sample's LIDAR_TOP key frame (set by [`crate::loaders::add_center_dist`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectionBox {
    /// Centre, global frame.
    pub translation: [f64; 3],
    /// `[w, l, h]`.
    pub size: [f64; 3],
    /// `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// Global (vx, vy); NaN allowed.
    pub velocity: [f64; 2],
    /// Centre relative to the ego vehicle (global axes).
    pub ego_translation: [f64; 3],
    /// Lidar + radar points in a ground-truth box; -1 for predictions (unless the file says).
    pub num_pts: i64,
    /// The detection class.
    pub detection_name: DetectionClass,
    /// Confidence (predictions); -1 for ground truth.
    pub detection_score: f64,
    /// `""` or one of [`ATTRIBUTE_NAMES`].
    pub attribute_name: &'static str,
}

impl DetectionBox {
    /// A box with the devkit's defaults (`num_pts` -1, score -1, no attribute, zero
    /// ego translation and velocity).
    pub fn new(
        detection_name: DetectionClass,
        translation: [f64; 3],
        size: [f64; 3],
        rotation: [f64; 4],
    ) -> DetectionBox {
        DetectionBox {
            translation,
            size,
            rotation,
            velocity: [0.0, 0.0],
            ego_translation: [0.0; 3],
            num_pts: -1,
            detection_name,
            detection_score: -1.0,
            attribute_name: "",
        }
    }

    /// The devkit's `ego_dist`: xy norm of `ego_translation`.
    pub fn ego_dist(&self) -> f64 {
        let [x, y, _] = self.ego_translation;
        (x * x + y * y).sqrt()
    }
}

/// Boxes grouped by sample token, in insertion order (the devkit's `EvalBoxes`; the order
/// decides score ties).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EvalBoxes {
    /// Sample token -> its boxes.
    pub samples: IndexMap<String, Vec<DetectionBox>>,
}

impl EvalBoxes {
    /// No samples.
    pub fn new() -> EvalBoxes {
        EvalBoxes::default()
    }

    /// Appends boxes to a sample (creating it at the end if new).
    pub fn add_boxes(&mut self, sample_token: &str, boxes: impl IntoIterator<Item = DetectionBox>) {
        match self.samples.get_mut(sample_token) {
            Some(v) => v.extend(boxes),
            None => {
                self.samples.insert(sample_token.to_string(), boxes.into_iter().collect());
            }
        }
    }

    /// The boxes of a sample (empty if unknown).
    pub fn get(&self, sample_token: &str) -> &[DetectionBox] {
        self.samples.get(sample_token).map_or(&[], |v| v.as_slice())
    }

    /// The sample tokens in order.
    pub fn sample_tokens(&self) -> impl Iterator<Item = &str> {
        self.samples.keys().map(|k| k.as_str())
    }

    /// All boxes, sample by sample (the devkit's `EvalBoxes.all`).
    pub fn all(&self) -> impl Iterator<Item = &DetectionBox> {
        self.samples.values().flatten()
    }

    /// Number of boxes.
    pub fn num_boxes(&self) -> usize {
        self.samples.values().map(|v| v.len()).sum()
    }
}
