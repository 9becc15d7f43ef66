//! BEVFormer's 18-value CAN-bus vector of a sample, as the reference builds it (facts from the
//! public BEVFormer: `tools/data_converter/nuscenes_converter.py` `_get_can_bus_info`,
//! `projects/mmdet3d_plugin/datasets/nuscenes_dataset.py` `get_data_info` / `union2one`, and
//! the detector's `forward_test`):
//!
//! | index | value | source |
//! |---|---|---|
//! | 0..3 | ego translation in the global frame (m); then its delta to the previous frame of the queue | ego pose of the LIDAR_TOP key frame |
//! | 3..7 | ego rotation quaternion `w, x, y, z` | ego pose of the LIDAR_TOP key frame |
//! | 7..10 | `accel` (m/s², ego frame) | CAN bus expansion `can_bus/<scene>_pose.json`; 0 without it |
//! | 10..13 | `rotation_rate` (rad/s, ego frame) | CAN bus expansion; 0 without it |
//! | 13..16 | `vel` (m/s, ego frame) | CAN bus expansion; 0 without it |
//! | 16 | ego yaw ("patch angle") in radians, in `[0, 2 pi)` | ego pose |
//! | 17 | the same in degrees, `[0, 360)`; then its delta to the previous frame (degrees, unwrapped) | ego pose |
//!
//! The reference's converter takes the CAN message fields from the pose messages of the
//! sample's scene: `pos` / `orientation` of the last message at or before the sample's
//! timestamp (the first message when none is), then `accel`, `rotation_rate`, `vel` of the
//! loop variable where its search stopped: the first message *after* the timestamp (the last
//! message when none is after it). This module reproduces that selection. `pos` and
//! `orientation` never reach the model (the dataset overwrites them with the ego pose). A scene
//! without a pose file gives zeros for 7..16, as the reference's converter does for scenes the
//! expansion lacks (the test split's). The delta rule ([`relative_to`]): the first frame of a
//! queue (or a frame without a previous BEV) gets 0 in 0..3 and 17; every later frame its own
//! values minus its predecessor's.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use serde::Deserialize;

use crate::error::{DataError, Result};
use crate::geometry::{quat_to_wxyz, quat_yaw, Pose};

/// Values of the vector.
pub const CAN_BUS_LEN: usize = 18;

/// One message of a scene's `can_bus/<scene>_pose.json` (nuScenes CAN bus expansion, 50 Hz).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct PoseMessage {
    /// Microseconds.
    pub utime: i64,
    /// Position (m), in the expansion's own frame (not used by the model).
    pub pos: [f64; 3],
    /// Orientation quaternion `w, x, y, z` (not used by the model).
    pub orientation: [f64; 4],
    /// Acceleration, ego frame, m/s².
    pub accel: [f64; 3],
    /// Rotation rate, ego frame, rad/s.
    pub rotation_rate: [f64; 3],
    /// Velocity, ego frame, m/s.
    pub vel: [f64; 3],
}

/// A pose message reduced to what reaches the model: its time and `[accel, rotation_rate,
/// vel]` (80 bytes a message, about 70 MB for every scene of v1.0-trainval).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CanMessage {
    /// Microseconds.
    pub utime: i64,
    /// `accel`, `rotation_rate`, `vel`.
    pub values: [f64; 9],
}

impl From<&PoseMessage> for CanMessage {
    fn from(m: &PoseMessage) -> Self {
        let mut values = [0.0; 9];
        values[0..3].copy_from_slice(&m.accel);
        values[3..6].copy_from_slice(&m.rotation_rate);
        values[6..9].copy_from_slice(&m.vel);
        CanMessage { utime: m.utime, values }
    }
}

/// The CAN bus expansion of a dataroot (`DATAROOT/can_bus/`), read scene by scene on demand
/// (each scene's file once; its messages kept as [`CanMessage`]s).
#[derive(Debug)]
pub struct CanBusExpansion {
    dir: PathBuf,
    scenes: Mutex<HashMap<String, Option<Arc<Vec<CanMessage>>>>>,
}

impl CanBusExpansion {
    /// The expansion under `dataroot/can_bus`, `None` when that folder does not exist.
    pub fn open(dataroot: &Path) -> Option<Self> {
        let dir = dataroot.join("can_bus");
        dir.is_dir().then(|| Self { dir, scenes: Mutex::new(HashMap::new()) })
    }

    /// The folder read.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The pose messages of a scene (`<scene>_pose.json`), in file order; `None` when the scene
    /// has no pose file. A file that is not a list of pose messages is an error naming it.
    pub fn poses(&self, scene_name: &str) -> Result<Option<Arc<Vec<CanMessage>>>> {
        let path = self.dir.join(format!("{scene_name}_pose.json"));
        if let Some(found) = self.scenes.lock().map_err(|_| poisoned(&path))?.get(scene_name) {
            return Ok(found.clone());
        }
        let read = if path.is_file() {
            let text = std::fs::read_to_string(&path).map_err(|source| DataError::Io { path: path.clone(), source })?;
            let msgs: Vec<PoseMessage> = serde_json::from_str(&text).map_err(|e| DataError::Json { path: path.clone(), message: e.to_string() })?;
            if msgs.is_empty() {
                return Err(DataError::Json { path, message: "no pose message".into() });
            }
            Some(Arc::new(msgs.iter().map(CanMessage::from).collect()))
        } else {
            None
        };
        self.scenes.lock().map_err(|_| poisoned(&path))?.insert(scene_name.to_string(), read.clone());
        Ok(read)
    }
}

fn poisoned(path: &Path) -> DataError {
    DataError::Json { path: path.to_path_buf(), message: "CAN bus cache lock poisoned".into() }
}

/// The CAN message fields `[accel, rotation_rate, vel]` (9 values) the reference's converter
/// takes for a sample at `timestamp` (see the module docs for its selection rule).
pub fn message_values(poses: &[CanMessage], timestamp: i64) -> Option<[f64; 9]> {
    let stop = poses.iter().position(|p| p.utime > timestamp).unwrap_or(poses.len().checked_sub(1)?);
    Some(poses[stop].values)
}

/// The sample's absolute vector (before the delta rule): the ego pose (`bev_to_global`, the
/// LIDAR_TOP key frame's ego pose) in 0..7 and 16..18, the CAN message fields of the sample's
/// `timestamp` in 7..16 when `poses` is given, else zeros.
pub fn can_bus_values(ego: &Pose, timestamp: i64, poses: Option<&[CanMessage]>) -> [f64; CAN_BUS_LEN] {
    let mut v = [0.0; CAN_BUS_LEN];
    v[0..3].copy_from_slice(&ego.translation.to_array());
    v[3..7].copy_from_slice(&quat_to_wxyz(ego.rotation));
    if let Some(m) = poses.and_then(|p| message_values(p, timestamp)) {
        v[7..16].copy_from_slice(&m);
    }
    let mut deg = quat_yaw(ego.rotation).to_degrees();
    if deg < 0.0 {
        deg += 360.0;
    }
    v[16] = deg / 180.0 * std::f64::consts::PI;
    v[17] = deg;
    v
}

/// The reference's temporal rule: with no previous frame (the first of a queue, or no carried
/// BEV), translation (0..3) and the angle in degrees (17) become 0; otherwise they become the
/// difference to the previous frame's absolute values. Every other value is kept.
pub fn relative_to(values: &[f64; CAN_BUS_LEN], prev: Option<&[f64; CAN_BUS_LEN]>) -> [f64; CAN_BUS_LEN] {
    let mut v = *values;
    match prev {
        None => {
            v[0..3].fill(0.0);
            v[17] = 0.0;
        }
        Some(p) => {
            for i in 0..3 {
                v[i] -= p[i];
            }
            v[17] -= p[17];
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(utime: i64, k: f64) -> CanMessage {
        CanMessage::from(&PoseMessage { utime, pos: [k; 3], orientation: [1.0, 0.0, 0.0, 0.0], accel: [k, 0.0, 9.8], rotation_rate: [0.0, 0.0, k / 10.0], vel: [k * 2.0, 0.0, 0.0] })
    }

    #[test]
    fn message_selection_follows_the_reference_loop() {
        let p = vec![msg(100, 1.0), msg(200, 2.0), msg(300, 3.0)];
        // the loop stops at the first message after the timestamp
        assert_eq!(message_values(&p, 150).unwrap()[0], 2.0);
        assert_eq!(message_values(&p, 200).unwrap()[0], 3.0);
        // before the first message: the first; after the last: the last
        assert_eq!(message_values(&p, 50).unwrap()[0], 1.0);
        assert_eq!(message_values(&p, 999).unwrap()[0], 3.0);
        let v = message_values(&p, 150).unwrap();
        assert_eq!(v, [2.0, 0.0, 9.8, 0.0, 0.0, 0.2, 4.0, 0.0, 0.0]);
        assert!(message_values(&[], 0).is_none());
    }

    #[test]
    fn pose_files_are_read_by_scene_and_a_missing_one_is_none() {
        let dir = tempfile::tempdir().unwrap();
        assert!(CanBusExpansion::open(dir.path()).is_none());
        std::fs::create_dir(dir.path().join("can_bus")).unwrap();
        let text = r#"[{"accel": [0.1, 0.2, 9.8], "orientation": [1, 0, 0, 0], "pos": [1, 2, 0], "rotation_rate": [0, 0, 0.05], "utime": 10, "vel": [3, 0, 0]}]"#;
        std::fs::write(dir.path().join("can_bus/scene-0001_pose.json"), text).unwrap();
        std::fs::write(dir.path().join("can_bus/scene-0002_pose.json"), "{}").unwrap();
        let e = CanBusExpansion::open(dir.path()).unwrap();
        let p = e.poses("scene-0001").unwrap().unwrap();
        assert_eq!(p[0].values, [0.1, 0.2, 9.8, 0.0, 0.0, 0.05, 3.0, 0.0, 0.0]);
        assert!(e.poses("scene-0009").unwrap().is_none());
        let err = e.poses("scene-0002").unwrap_err().to_string();
        assert!(err.contains("scene-0002_pose.json"), "{err}");
    }

    /// Issue 25: the 18 values of two consecutive samples of a synthetic scene without the CAN
    /// bus expansion, computed by hand. Sample 1: ego at (600, 1600, 0.5) with yaw 30 degrees;
    /// sample 2 (0.5 s later): at (602.5, 1601, 0.5) with yaw -10 degrees (= 350).
    #[test]
    fn two_consecutive_samples_give_the_reference_values_by_hand() {
        use crate::geometry::quat_from_yaw;
        let p1 = Pose { translation: glam::DVec3::new(600.0, 1600.0, 0.5), rotation: quat_from_yaw(30f64.to_radians()) };
        let p2 = Pose { translation: glam::DVec3::new(602.5, 1601.0, 0.5), rotation: quat_from_yaw((-10f64).to_radians()) };
        let a1 = can_bus_values(&p1, 1_000_000, None);
        let a2 = can_bus_values(&p2, 1_500_000, None);
        // the first frame of the queue: no translation, no angle delta
        let v1 = relative_to(&a1, None);
        let (c15, s15) = (15f64.to_radians().cos(), 15f64.to_radians().sin());
        let want1 = [0.0, 0.0, 0.0, c15, 0.0, 0.0, s15, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 30f64.to_radians(), 0.0];
        // the second: translation delta (global frame), its own rotation, zeros for the CAN
        // message, yaw 350 degrees in radians, and 350 - 30 = 320 degrees (not wrapped)
        let v2 = relative_to(&a2, Some(&a1));
        let (c5, s5) = (5f64.to_radians().cos(), -(5f64.to_radians().sin()));
        let want2 = [2.5, 1.0, 0.0, c5, 0.0, 0.0, s5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 350f64.to_radians(), 320.0];
        for (got, want) in [(v1, want1), (v2, want2)] {
            for i in 0..CAN_BUS_LEN {
                assert!((got[i] - want[i]).abs() < 1e-9, "value {i}: {} vs {} ({got:?})", got[i], want[i]);
            }
        }
        // the absolute angles before the rule
        assert!((a1[17] - 30.0).abs() < 1e-9 && (a2[17] - 350.0).abs() < 1e-9);
        // with the expansion, 7..16 come from the message after the timestamp
        let msgs = vec![msg(1_400_000, 1.0), msg(1_520_000, 2.0)];
        let a2c = can_bus_values(&p2, 1_500_000, Some(&msgs));
        assert_eq!(&a2c[7..16], &[2.0, 0.0, 9.8, 0.0, 0.0, 0.2, 4.0, 0.0, 0.0]);
        assert_eq!(&a2c[..7], &a2[..7]);
    }
}
