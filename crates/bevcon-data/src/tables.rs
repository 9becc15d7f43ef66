//! The nuScenes table schema (v1.0), record by record, as written to `DATAROOT/VERSION/*.json`.
//!
//! These types hold the *full* schema — every field the official tables have, not only the
//! ones the devkit's evaluation reads — so a dataset written with them (the synthetic world,
//! test fixtures) cannot be told from a real one by its format. The devkit adds derived fields
//! itself (`sample.data`, `sample.anns`, `sample_data.channel`, ...); they are not part of the
//! schema and are not written. The reader ([`crate::index`]) parses the same files with
//! streaming visitors of its own and keeps only what it indexes.
//!
//! Empty token fields (`prev`/`next` at the ends of a chain) are `None` here and `""` on disk.

use crate::token::Token;
use serde::{Deserialize, Serialize};

/// Serialises `Option<Token>` as `""` (None) or 32 hex digits, as nuScenes does.
pub mod opt_token {
    use super::Token;
    use serde::{Deserialize, Deserializer, Serializer};

    /// Writes `None` as `""`.
    pub fn serialize<S: Serializer>(t: &Option<Token>, s: S) -> Result<S::Ok, S::Error> {
        match t {
            Some(t) => s.collect_str(t),
            None => s.serialize_str(""),
        }
    }

    /// Reads `""` as `None`.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Token>, D::Error> {
        crate::token::OptToken::deserialize(d).map(|t| t.0)
    }
}

/// The names of the 13 tables of a nuScenes version folder, in the order the reader reads them.
pub const TABLES: [&str; 13] = [
    "category",
    "attribute",
    "visibility",
    "sensor",
    "calibrated_sensor",
    "log",
    "scene",
    "sample",
    "sample_data",
    "ego_pose",
    "instance",
    "sample_annotation",
    "map",
];

/// `category.json`: a taxonomy entry, e.g. `vehicle.car`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CategoryRecord {
    pub token: Token,
    pub name: String,
    pub description: String,
    /// Present in datasets with lidarseg (`index` into the lidarseg classes); absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub index: Option<u32>,
}

/// `attribute.json`: e.g. `vehicle.moving`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AttributeRecord {
    pub token: Token,
    pub name: String,
    pub description: String,
}

/// `visibility.json`: the four visibility bins. Its tokens are `"1"`..`"4"`, not hex.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisibilityRecord {
    pub token: String,
    /// `v0-40`, `v40-60`, `v60-80`, `v80-100`.
    pub level: String,
    pub description: String,
}

/// `sensor.json`: one per channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorRecord {
    pub token: Token,
    /// `CAM_FRONT`, `LIDAR_TOP`, `RADAR_FRONT`, ...
    pub channel: String,
    /// `camera`, `lidar` or `radar`.
    pub modality: String,
}

/// `calibrated_sensor.json`: the sensor -> ego transform (and camera intrinsics).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibratedSensorRecord {
    pub token: Token,
    pub sensor_token: Token,
    /// Metres, in the ego frame.
    pub translation: [f64; 3],
    /// Quaternion [w, x, y, z], sensor -> ego.
    pub rotation: [f64; 4],
    /// 3x3 row-major intrinsics for cameras; `[]` for other sensors.
    pub camera_intrinsic: Vec<Vec<f64>>,
}

/// `ego_pose.json`: ego -> global at a timestamp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EgoPoseRecord {
    pub token: Token,
    /// Microseconds.
    pub timestamp: i64,
    /// Quaternion [w, x, y, z], ego -> global.
    pub rotation: [f64; 4],
    /// Metres, in the global (log) frame.
    pub translation: [f64; 3],
}

/// `log.json`: one drive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogRecord {
    pub token: Token,
    pub logfile: String,
    pub vehicle: String,
    pub date_captured: String,
    /// `singapore-onenorth`, `boston-seaport`, ...
    pub location: String,
}

/// `scene.json`: a 20 s snippet of a log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneRecord {
    pub token: Token,
    pub log_token: Token,
    pub nbr_samples: u32,
    pub first_sample_token: Token,
    pub last_sample_token: Token,
    /// `scene-0001`, ...
    pub name: String,
    pub description: String,
}

/// `sample.json`: a 2 Hz key frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleRecord {
    pub token: Token,
    /// Microseconds.
    pub timestamp: i64,
    #[serde(with = "opt_token")]
    pub prev: Option<Token>,
    #[serde(with = "opt_token")]
    pub next: Option<Token>,
    pub scene_token: Token,
}

/// `sample_data.json`: one sensor reading (key frame or sweep).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleDataRecord {
    pub token: Token,
    pub sample_token: Token,
    pub ego_pose_token: Token,
    pub calibrated_sensor_token: Token,
    /// Microseconds.
    pub timestamp: i64,
    /// `jpg`, `pcd`.
    pub fileformat: String,
    pub is_key_frame: bool,
    /// Image height in pixels (0 for non-cameras).
    pub height: u32,
    /// Image width in pixels (0 for non-cameras).
    pub width: u32,
    /// Relative to DATAROOT, e.g. `samples/CAM_FRONT/xxx.jpg`.
    pub filename: String,
    #[serde(with = "opt_token")]
    pub prev: Option<Token>,
    #[serde(with = "opt_token")]
    pub next: Option<Token>,
}

/// `instance.json`: one tracked object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InstanceRecord {
    pub token: Token,
    pub category_token: Token,
    pub nbr_annotations: u32,
    pub first_annotation_token: Token,
    pub last_annotation_token: Token,
}

/// `sample_annotation.json`: one 3D box of an instance in a sample (global frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleAnnotationRecord {
    pub token: Token,
    pub sample_token: Token,
    pub instance_token: Token,
    /// `"1"`..`"4"`, or `""` when unknown.
    pub visibility_token: String,
    pub attribute_tokens: Vec<Token>,
    /// Box centre, metres, global frame.
    pub translation: [f64; 3],
    /// [width, length, height], metres.
    pub size: [f64; 3],
    /// Quaternion [w, x, y, z], box -> global.
    pub rotation: [f64; 4],
    #[serde(with = "opt_token")]
    pub prev: Option<Token>,
    #[serde(with = "opt_token")]
    pub next: Option<Token>,
    pub num_lidar_pts: i64,
    pub num_radar_pts: i64,
}

/// `map.json`: a map raster covering some logs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapRecord {
    pub token: Token,
    pub log_tokens: Vec<Token>,
    pub category: String,
    /// Relative to DATAROOT, e.g. `maps/xxx.png`.
    pub filename: String,
}

/// The official visibility table (tokens "1".."4").
pub fn visibility_table() -> Vec<VisibilityRecord> {
    let rows = [
        ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
        ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
        ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
        ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
    ];
    rows.iter()
        .map(|(t, l, d)| VisibilityRecord {
            token: t.to_string(),
            level: l.to_string(),
            description: d.to_string(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_prev_next_are_written_as_empty_strings() {
        let r = SampleRecord {
            token: Token(1),
            timestamp: 5,
            prev: None,
            next: Some(Token(2)),
            scene_token: Token(3),
        };
        let s = serde_json::to_string(&r).unwrap();
        assert!(s.contains(r#""prev":"""#), "{s}");
        assert!(s.contains(r#""next":"00000000000000000000000000000002""#), "{s}");
        let back: SampleRecord = serde_json::from_str(&s).unwrap();
        assert_eq!(back, r);
    }
}
