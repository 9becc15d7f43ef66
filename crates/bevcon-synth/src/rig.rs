//! The sensor rig: nuScenes' six cameras and the top lidar, with their approximate mounting
//! positions, orientations, intrinsics (1600x900-equivalent, scaled to the chosen size) and
//! trigger offsets relative to the lidar key frame.

use bevcon_data::geometry::Pose;
use glam::{DMat3, DQuat, DVec3};
use rand::Rng;

/// The six camera channels in nuScenes' order.
pub const CAMERAS: [&str; 6] =
    ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"];

/// The lidar channel.
pub const LIDAR: &str = "LIDAR_TOP";

/// Nominal mounting of one camera (the nuScenes rig, rounded).
#[derive(Debug, Clone, Copy)]
pub struct CameraMount {
    /// Channel name.
    pub channel: &'static str,
    /// Heading of the optical axis in the ego frame, degrees (+ = left).
    pub yaw_deg: f64,
    /// Position in the ego frame, metres.
    pub translation: [f64; 3],
    /// Focal length at 1600x900, pixels.
    pub f: f64,
    /// Principal point at 1600x900, pixels.
    pub c: [f64; 2],
    /// Trigger time relative to the lidar key frame, microseconds.
    pub offset_us: i64,
}

/// The nominal rig (index order = [`CAMERAS`]).
pub const MOUNTS: [CameraMount; 6] = [
    CameraMount { channel: "CAM_FRONT", yaw_deg: 0.0, translation: [1.70, 0.016, 1.51], f: 1266.4, c: [816.3, 491.5], offset_us: -35_000 },
    CameraMount { channel: "CAM_FRONT_RIGHT", yaw_deg: -55.0, translation: [1.55, -0.49, 1.50], f: 1260.8, c: [808.0, 495.3], offset_us: -27_500 },
    CameraMount { channel: "CAM_FRONT_LEFT", yaw_deg: 55.0, translation: [1.52, 0.49, 1.51], f: 1272.6, c: [826.6, 479.8], offset_us: -43_000 },
    CameraMount { channel: "CAM_BACK", yaw_deg: 180.0, translation: [0.03, 0.0035, 1.58], f: 809.2, c: [829.2, 481.8], offset_us: -10_000 },
    CameraMount { channel: "CAM_BACK_LEFT", yaw_deg: 110.0, translation: [1.04, 0.48, 1.59], f: 1256.7, c: [792.1, 492.8], offset_us: -500 },
    CameraMount { channel: "CAM_BACK_RIGHT", yaw_deg: -110.0, translation: [1.01, -0.48, 1.56], f: 1259.5, c: [807.3, 501.2], offset_us: -20_000 },
];

/// Lidar mounting in the ego frame (nuScenes: ~0.94 m forward, 1.84 m up, x axis to the right
/// of the car, i.e. yaw -90 deg).
pub const LIDAR_TRANSLATION: [f64; 3] = [0.943, 0.0, 1.84];

/// One calibrated camera of a scene.
#[derive(Debug, Clone)]
pub struct CalibratedCamera {
    /// Channel name.
    pub channel: &'static str,
    /// camera -> ego.
    pub pose: Pose,
    /// 3x3 intrinsics at the chosen image size.
    pub k: DMat3,
    /// Image size.
    pub width: u32,
    /// Image size.
    pub height: u32,
    /// Trigger offset relative to the lidar key frame, microseconds.
    pub offset_us: i64,
}

/// The rig of one scene: six cameras and the lidar, with small per-scene calibration noise.
#[derive(Debug, Clone)]
pub struct Rig {
    /// The cameras in [`CAMERAS`] order.
    pub cameras: Vec<CalibratedCamera>,
    /// lidar -> ego.
    pub lidar: Pose,
}

/// The rotation camera -> ego of a level camera looking along `yaw` (camera z forward, x
/// right, y down).
pub fn camera_rotation(yaw: f64) -> DQuat {
    let z = DVec3::new(yaw.cos(), yaw.sin(), 0.0);
    let x = DVec3::new(yaw.sin(), -yaw.cos(), 0.0);
    let y = DVec3::new(0.0, 0.0, -1.0);
    DQuat::from_mat3(&DMat3::from_cols(x, y, z)).normalize()
}

impl Rig {
    /// The rig at image size `width x height`, perturbed by `rng` (up to ~0.3 deg and ~1 cm,
    /// like per-log recalibration); `rng = None` gives the nominal rig.
    pub fn new<R: Rng>(width: u32, height: u32, mut rng: Option<&mut R>) -> Rig {
        let sx = width as f64 / 1600.0;
        let sy = height as f64 / 900.0;
        let mut jitter = |a: f64| -> f64 {
            match rng.as_deref_mut() {
                Some(r) => r.random_range(-a..a),
                None => 0.0,
            }
        };
        let cameras = MOUNTS
            .iter()
            .map(|m| {
                let d = std::f64::consts::PI / 180.0;
                let (dy, dp, dr) = (jitter(0.3) * d, jitter(0.3) * d, jitter(0.2) * d);
                let q = DQuat::from_rotation_z(m.yaw_deg * d + dy)
                    * DQuat::from_rotation_y(dp)
                    * DQuat::from_rotation_x(dr)
                    * DQuat::from_rotation_z(-m.yaw_deg * d)
                    * camera_rotation(m.yaw_deg * d);
                let t = DVec3::new(
                    m.translation[0] + jitter(0.01),
                    m.translation[1] + jitter(0.01),
                    m.translation[2] + jitter(0.01),
                );
                let k = DMat3::from_cols(
                    DVec3::new(m.f * sx, 0.0, 0.0),
                    DVec3::new(0.0, m.f * sy, 0.0),
                    DVec3::new(m.c[0] * sx, m.c[1] * sy, 1.0),
                );
                let offset_us = m.offset_us + (jitter(1.0) * 1000.0) as i64;
                CalibratedCamera {
                    channel: m.channel,
                    pose: Pose { translation: t, rotation: q.normalize() },
                    k,
                    width,
                    height,
                    offset_us,
                }
            })
            .collect();
        let d = std::f64::consts::PI / 180.0;
        let lq = DQuat::from_rotation_z(-90.0 * d + jitter(0.2) * d)
            * DQuat::from_rotation_x(jitter(0.2) * d)
            * DQuat::from_rotation_y(jitter(0.2) * d);
        let lidar = Pose {
            translation: DVec3::new(
                LIDAR_TRANSLATION[0] + jitter(0.01),
                LIDAR_TRANSLATION[1] + jitter(0.01),
                LIDAR_TRANSLATION[2] + jitter(0.01),
            ),
            rotation: lq.normalize(),
        };
        Rig { cameras, lidar }
    }
}
