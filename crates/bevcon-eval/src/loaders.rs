//! From a dataset to the algorithm's inputs, as the devkit's `loaders.py` does: ground-truth
//! boxes of a split ([`gt_box`], [`load_gt`]), ego distances ([`add_center_dist`]) and the
//! class-range / zero-point / bike-rack filter ([`filter_eval_boxes`]).

use crate::boxes::{intern_attribute, DetectionBox, EvalBoxes};
use crate::config::DetectionConfig;
use crate::error::{EvalError, Result};
use bevcon_data::boxes::{DetectionClass, BICYCLE_RACK};
use bevcon_data::geometry::{quat_from_wxyz, NuBox};
use glam::DVec3;
use indexmap::IndexMap;

/// What the filters need to know about one sample: the ego position of its LIDAR_TOP key
/// frame (global, raw values) and its bicycle-rack boxes (global).
#[derive(Debug, Clone, PartialEq)]
pub struct SampleInfo {
    /// `ego_pose.translation` of the sample's LIDAR_TOP key frame.
    pub ego_translation: [f64; 3],
    /// Every `static_object.bicycle_rack` annotation of the sample, as a box.
    pub bike_racks: Vec<NuBox>,
}

/// The split's samples in split order (sample-table order), with their [`SampleInfo`].
pub type SplitSamples = IndexMap<String, SampleInfo>;

/// One annotation as the ground-truth loader reads it (names resolved).
#[derive(Debug, Clone, PartialEq)]
pub struct GtAnnotation<'a> {
    /// The sample_annotation token (for errors).
    pub token: String,
    /// The category name, e.g. `vehicle.car`.
    pub category: &'a str,
    /// The attribute names.
    pub attributes: Vec<&'a str>,
    /// Centre, global.
    pub translation: [f64; 3],
    /// `[w, l, h]`.
    pub size: [f64; 3],
    /// `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// The devkit's `box_velocity` (NaN when undefined); only x and y are used.
    pub velocity: [f64; 3],
    /// Lidar points in the box.
    pub num_lidar_pts: i64,
    /// Radar points in the box.
    pub num_radar_pts: i64,
}

/// The devkit's ground-truth box of an annotation: `None` for categories outside the
/// detection classes; `num_pts` = lidar + radar points; attribute `""` when there is none; an
/// error for more than one attribute (or an unknown one).
pub fn gt_box(a: &GtAnnotation<'_>) -> Result<Option<DetectionBox>> {
    let Some(class) = DetectionClass::from_category(a.category) else {
        return Ok(None);
    };
    let attribute_name = match a.attributes.as_slice() {
        [] => "",
        [one] => intern_attribute(one).ok_or_else(|| EvalError::GroundTruth {
            annotation: a.token.clone(),
            message: format!("unknown attribute {one}"),
        })?,
        _ => {
            return Err(EvalError::GroundTruth {
                annotation: a.token.clone(),
                message: format!("{} attributes; a GT annotation must have at most one", a.attributes.len()),
            })
        }
    };
    Ok(Some(DetectionBox {
        translation: a.translation,
        size: a.size,
        rotation: a.rotation,
        velocity: [a.velocity[0], a.velocity[1]],
        ego_translation: [0.0; 3],
        num_pts: a.num_lidar_pts + a.num_radar_pts,
        detection_name: class,
        detection_score: -1.0,
        attribute_name,
    }))
}

/// A bicycle-rack annotation as the box the bike-rack filter tests against.
pub fn rack_box(translation: [f64; 3], size: [f64; 3], rotation: [f64; 4]) -> NuBox {
    NuBox {
        center: DVec3::from_array(translation),
        wlh: DVec3::from_array(size),
        rotation: quat_from_wxyz(rotation),
        velocity: DVec3::ZERO,
    }
}

/// Whether a category is the bicycle rack category.
pub fn is_bike_rack(category: &str) -> bool {
    category == BICYCLE_RACK
}

/// The devkit's `add_center_dist`: `ego_translation = translation - ego position` of the
/// box's sample (samples unknown to `samples` are left unchanged).
pub fn add_center_dist(boxes: &mut EvalBoxes, samples: &SplitSamples) {
    for (token, list) in boxes.samples.iter_mut() {
        if let Some(info) = samples.get(token.as_str()) {
            set_ego_translation(list, info);
        }
    }
}

/// [`add_center_dist`] for one sample's boxes.
pub fn set_ego_translation(list: &mut [DetectionBox], info: &SampleInfo) {
    let e = info.ego_translation;
    for b in list.iter_mut() {
        b.ego_translation = [b.translation[0] - e[0], b.translation[1] - e[1], b.translation[2] - e[2]];
    }
}

/// Box counts after each filter stage (the devkit prints them when verbose).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FilterCounts {
    /// Before filtering.
    pub total: usize,
    /// After the class-range filter.
    pub after_distance: usize,
    /// After dropping boxes with zero points.
    pub after_points: usize,
    /// After the bike-rack filter.
    pub after_bike_racks: usize,
}

/// Where a box leaves the filters of [`filter_eval_boxes`] (in the order they apply), or
/// [`FilterStage::Kept`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum FilterStage {
    /// `ego_dist` is not below the class range (a NaN distance included).
    OutOfRange,
    /// `num_pts == 0`.
    NoPoints,
    /// A bicycle or motorcycle whose centre lies in one of the sample's bicycle racks.
    BikeRack,
    /// Evaluated.
    Kept,
}

/// The class ranges of a config, indexed by [`DetectionClass::index`].
pub fn class_ranges(cfg: &DetectionConfig) -> [f64; 10] {
    let mut ranges = [f64::NAN; 10];
    for (c, r) in &cfg.class_range {
        ranges[c.index()] = r.get();
    }
    ranges
}

/// The stage at which the filters drop box `b` of a sample (`info`: its sample, when known;
/// `ranges`: [`class_ranges`]). Needs `ego_translation` set ([`add_center_dist`]).
pub fn filter_stage(b: &DetectionBox, info: Option<&SampleInfo>, ranges: &[f64; 10]) -> FilterStage {
    if !(b.ego_dist() < ranges[b.detection_name.index()]) {
        return FilterStage::OutOfRange;
    }
    if b.num_pts == 0 {
        return FilterStage::NoPoints;
    }
    let racked = matches!(b.detection_name, DetectionClass::Bicycle | DetectionClass::Motorcycle)
        && info.is_some_and(|i| i.bike_racks.iter().any(|r| r.contains(DVec3::from_array(b.translation))));
    if racked {
        FilterStage::BikeRack
    } else {
        FilterStage::Kept
    }
}

/// The devkit's `filter_eval_boxes`, per sample in this order: keep `ego_dist < class range`
/// (strict; a NaN distance is dropped); drop `num_pts == 0`; drop bicycles and motorcycles
/// whose centre lies inside (bounds inclusive) one of the sample's bicycle racks
/// ([`filter_stage`]). Call [`add_center_dist`] first.
pub fn filter_eval_boxes(boxes: &mut EvalBoxes, samples: &SplitSamples, cfg: &DetectionConfig) -> FilterCounts {
    let ranges = class_ranges(cfg);
    let mut n = FilterCounts::default();
    for (token, list) in boxes.samples.iter_mut() {
        let info = samples.get(token.as_str());
        let stages: Vec<FilterStage> = list.iter().map(|b| filter_stage(b, info, &ranges)).collect();
        n.total += list.len();
        n.after_distance += stages.iter().filter(|&&s| s > FilterStage::OutOfRange).count();
        n.after_points += stages.iter().filter(|&&s| s > FilterStage::NoPoints).count();
        n.after_bike_racks += stages.iter().filter(|&&s| s == FilterStage::Kept).count();
        let mut keep = stages.iter().map(|&s| s == FilterStage::Kept);
        list.retain(|_| keep.next().unwrap_or(false));
    }
    n
}

/// The ground truth of a split: its boxes (unfiltered, `ego_translation` unset) and its
/// samples, both in split order.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// Ground-truth boxes per sample (every split sample present, possibly empty).
    pub boxes: EvalBoxes,
    /// The split's samples with their ego positions and bicycle racks.
    pub samples: SplitSamples,
    /// Whether the split name is a predefined one (decides how results are selected, see
    /// [`crate::results::select_split`]).
    pub predefined: bool,
}

impl GroundTruth {
    /// The split's sample tokens, in order.
    pub fn sample_tokens(&self) -> Vec<String> {
        self.samples.keys().cloned().collect()
    }
}

/// The devkit's `load_gt` / `load_gt_of_sample_tokens` on a bevcon dataset index: for each
/// sample of `split` (sample-table order) its annotations (table order) of the detection
/// classes become [`DetectionBox`]es ([`gt_box`]), and its bicycle racks and LIDAR_TOP ego
/// position go into [`SampleInfo`].
pub fn load_gt(nusc: &bevcon_data::NuScenes, split: &str) -> Result<GroundTruth> {
    let idx = nusc.split_samples(split)?;
    load_gt_of_samples(nusc, &idx, bevcon_data::splits::is_predefined(split))
}

/// [`load_gt`] of given samples (valid indices into `nusc.samples`, e.g. from
/// `NuScenes::sample_index`, in the given order); `predefined` is recorded in
/// [`GroundTruth::predefined`].
pub fn load_gt_of_samples(nusc: &bevcon_data::NuScenes, idx: &[usize], predefined: bool) -> Result<GroundTruth> {
    let mut boxes = EvalBoxes::new();
    let mut samples = SplitSamples::with_capacity(idx.len());
    for &i in idx {
        let s = &nusc.samples[i];
        let token = s.token.to_string();
        let mut list = Vec::with_capacity(s.annotations.len());
        let mut bike_racks = Vec::new();
        for &j in &s.annotations {
            let a = &nusc.annotations[j];
            let category = nusc.categories.get(a.category).map_or("", |c| c.name.as_str());
            if is_bike_rack(category) {
                bike_racks.push(rack_box(a.translation, a.size, a.rotation));
                continue;
            }
            let attributes: Vec<&str> = a
                .attributes
                .iter()
                .map(|&k| nusc.attributes.get(k).map_or("", |x| x.name.as_str()))
                .collect();
            let ann = GtAnnotation {
                token: a.token.to_string(),
                category,
                attributes,
                translation: a.translation,
                size: a.size,
                rotation: a.rotation,
                velocity: a.velocity,
                num_lidar_pts: a.num_lidar_pts,
                num_radar_pts: a.num_radar_pts,
            };
            if let Some(b) = gt_box(&ann)? {
                list.push(b);
            }
        }
        boxes.samples.insert(token.clone(), list);
        samples.insert(token, SampleInfo { ego_translation: s.lidar.ego_pose.translation.to_array(), bike_racks });
    }
    Ok(GroundTruth { boxes, samples, predefined })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ann<'a>(category: &'a str, attributes: Vec<&'a str>) -> GtAnnotation<'a> {
        GtAnnotation {
            token: "a".repeat(32),
            category,
            attributes,
            translation: [10.0, 0.0, 1.0],
            size: [1.0, 2.0, 1.5],
            rotation: [1.0, 0.0, 0.0, 0.0],
            velocity: [1.0, f64::NAN, 0.0],
            num_lidar_pts: 2,
            num_radar_pts: 3,
        }
    }

    #[test]
    fn gt_box_maps_category_attribute_and_points() {
        let b = gt_box(&ann("vehicle.bus.rigid", vec!["vehicle.moving"])).unwrap().unwrap();
        assert_eq!(b.detection_name, DetectionClass::Bus);
        assert_eq!(b.attribute_name, "vehicle.moving");
        assert_eq!(b.num_pts, 5);
        assert!(b.velocity[1].is_nan());
        assert_eq!(gt_box(&ann("static_object.bicycle_rack", vec![])).unwrap(), None);
        assert_eq!(gt_box(&ann("movable_object.barrier", vec![])).unwrap().unwrap().attribute_name, "");
        let err = gt_box(&ann("vehicle.car", vec!["vehicle.moving", "vehicle.parked"])).unwrap_err();
        assert!(err.to_string().contains(&"a".repeat(32)));
    }

    fn sample(bike_racks: Vec<NuBox>) -> SplitSamples {
        let mut s = SplitSamples::new();
        s.insert("s".into(), SampleInfo { ego_translation: [100.0, 200.0, 0.5], bike_racks });
        s
    }

    #[test]
    fn filter_drops_out_of_range_zero_points_and_racked_bikes() {
        let cfg = DetectionConfig::cvpr_2019();
        let at = |c: DetectionClass, x: f64, y: f64, pts: i64| DetectionBox {
            num_pts: pts,
            ..DetectionBox::new(c, [100.0 + x, 200.0 + y, 0.0], [1.0; 3], [1.0, 0.0, 0.0, 0.0])
        };
        let mut boxes = EvalBoxes::new();
        boxes.add_boxes(
            "s",
            [
                at(DetectionClass::Car, 49.999, 0.0, -1),      // kept
                at(DetectionClass::Car, 50.0, 0.0, -1),        // exactly at range: dropped
                at(DetectionClass::Barrier, 0.0, 30.0, 5),     // dropped (30 m)
                at(DetectionClass::Pedestrian, 30.0, 0.0, 0),  // zero points: dropped
                at(DetectionClass::Bicycle, 5.0, 5.0, -1),     // in the rack: dropped
                at(DetectionClass::Car, 5.0, 5.0, -1),         // in the rack but a car: kept
                at(DetectionClass::Motorcycle, 9.0, 5.0, -1),  // outside the rack: kept
            ],
        );
        let samples = sample(vec![rack_box([105.0, 205.0, 0.0], [2.0, 2.0, 2.0], [1.0, 0.0, 0.0, 0.0])]);
        add_center_dist(&mut boxes, &samples);
        assert_eq!(boxes.get("s")[0].ego_translation, [49.999 + 100.0 - 100.0, 0.0, -0.5]);
        let n = filter_eval_boxes(&mut boxes, &samples, &cfg);
        assert_eq!(n, FilterCounts { total: 7, after_distance: 5, after_points: 4, after_bike_racks: 3 });
        let kept: Vec<DetectionClass> = boxes.get("s").iter().map(|b| b.detection_name).collect();
        assert_eq!(kept, vec![DetectionClass::Car, DetectionClass::Car, DetectionClass::Motorcycle]);
    }
}
