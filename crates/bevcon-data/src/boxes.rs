//! Detection classes, the devkit's category mapping, attributes, and boxes in the BEV frame
//! with their conversion to and from global nuScenes boxes.

use crate::geometry::{quat_from_yaw, quat_yaw, NuBox, Pose};
use glam::{DQuat, DVec2, DVec3};
use serde::{Deserialize, Serialize};

/// The 10 nuScenes detection classes, in the devkit's order (`class_names` of
/// `detection_cvpr_2019`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DetectionClass {
    Car,
    Truck,
    Bus,
    Trailer,
    ConstructionVehicle,
    Pedestrian,
    Motorcycle,
    Bicycle,
    TrafficCone,
    Barrier,
}

impl DetectionClass {
    /// All classes in the devkit's order.
    pub const ALL: [DetectionClass; 10] = [
        DetectionClass::Car,
        DetectionClass::Truck,
        DetectionClass::Bus,
        DetectionClass::Trailer,
        DetectionClass::ConstructionVehicle,
        DetectionClass::Pedestrian,
        DetectionClass::Motorcycle,
        DetectionClass::Bicycle,
        DetectionClass::TrafficCone,
        DetectionClass::Barrier,
    ];

    /// The devkit's name, e.g. `construction_vehicle`.
    pub fn name(self) -> &'static str {
        match self {
            DetectionClass::Car => "car",
            DetectionClass::Truck => "truck",
            DetectionClass::Bus => "bus",
            DetectionClass::Trailer => "trailer",
            DetectionClass::ConstructionVehicle => "construction_vehicle",
            DetectionClass::Pedestrian => "pedestrian",
            DetectionClass::Motorcycle => "motorcycle",
            DetectionClass::Bicycle => "bicycle",
            DetectionClass::TrafficCone => "traffic_cone",
            DetectionClass::Barrier => "barrier",
        }
    }

    /// Index in [`DetectionClass::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// Parses a devkit detection name.
    pub fn from_name(name: &str) -> Option<DetectionClass> {
        DetectionClass::ALL.into_iter().find(|c| c.name() == name)
    }

    /// The devkit's `category_to_detection_name`: the detection class of a nuScenes category,
    /// or `None` for categories the detection task ignores.
    pub fn from_category(category: &str) -> Option<DetectionClass> {
        Some(match category {
            "vehicle.car" => DetectionClass::Car,
            "vehicle.truck" => DetectionClass::Truck,
            "vehicle.bus.bendy" | "vehicle.bus.rigid" => DetectionClass::Bus,
            "vehicle.trailer" => DetectionClass::Trailer,
            "vehicle.construction" => DetectionClass::ConstructionVehicle,
            "human.pedestrian.adult"
            | "human.pedestrian.child"
            | "human.pedestrian.construction_worker"
            | "human.pedestrian.police_officer" => DetectionClass::Pedestrian,
            "vehicle.motorcycle" => DetectionClass::Motorcycle,
            "vehicle.bicycle" => DetectionClass::Bicycle,
            "movable_object.trafficcone" => DetectionClass::TrafficCone,
            "movable_object.barrier" => DetectionClass::Barrier,
            _ => return None,
        })
    }

    /// The attributes the devkit allows for this class (empty for cones and barriers).
    pub fn attributes(self) -> &'static [&'static str] {
        match self {
            DetectionClass::Pedestrian => {
                &["pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"]
            }
            DetectionClass::Motorcycle | DetectionClass::Bicycle => {
                &["cycle.with_rider", "cycle.without_rider"]
            }
            DetectionClass::TrafficCone | DetectionClass::Barrier => &[],
            _ => &["vehicle.moving", "vehicle.parked", "vehicle.stopped"],
        }
    }
}

/// The category name of bicycle racks (their boxes filter bicycles and motorcycles in
/// evaluation).
pub const BICYCLE_RACK: &str = "static_object.bicycle_rack";

/// The 8 nuScenes attribute names.
pub const ATTRIBUTE_NAMES: [&str; 8] = [
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
];

/// An upright box in the BEV frame (the ego frame at the sample's LIDAR_TOP key frame; see the
/// crate docs): gravity centre, size `[w, l, h]`, yaw about z (the heading of the box's length
/// axis, radians), and velocity in the xy plane (NaN when unknown).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BevBox {
    /// Gravity (geometric) centre, metres.
    pub center: DVec3,
    /// `[w, l, h]`, metres.
    pub wlh: DVec3,
    /// Yaw about +z, radians, in (-pi, pi].
    pub yaw: f64,
    /// (vx, vy), m/s; NaN when unknown.
    pub velocity: DVec2,
}

impl BevBox {
    /// The BEV-frame box of a global nuScenes box. `bev_to_global` is the ego pose of the
    /// sample's LIDAR_TOP key frame. Roll and pitch relative to the BEV frame are dropped (the
    /// box's yaw is the devkit's yaw of its rotated x axis).
    pub fn from_global(global: &NuBox, bev_to_global: &Pose) -> BevBox {
        let local = global.to_child_frame(bev_to_global);
        BevBox {
            center: local.center,
            wlh: local.wlh,
            yaw: quat_yaw(local.rotation),
            velocity: local.velocity.truncate(),
        }
    }

    /// The box as a [`NuBox`] in the BEV frame (vertical velocity 0).
    pub fn to_nubox(&self) -> NuBox {
        NuBox {
            center: self.center,
            wlh: self.wlh,
            rotation: quat_from_yaw(self.yaw),
            velocity: self.velocity.extend(0.0),
        }
    }

    /// The global nuScenes box: translation = the gravity centre in the global frame, size
    /// `[w, l, h]`, rotation = ego rotation x yaw rotation, velocity rotated into the global
    /// frame (its xy is what a submission stores).
    pub fn to_global(&self, bev_to_global: &Pose) -> NuBox {
        self.to_nubox().to_parent_frame(bev_to_global)
    }

    /// A box given by its bottom centre (the mmdet3d convention of the references' outputs):
    /// the gravity centre is `h / 2` above it.
    pub fn from_bottom_center(bottom: DVec3, wlh: DVec3, yaw: f64, velocity: DVec2) -> BevBox {
        BevBox { center: bottom + DVec3::new(0.0, 0.0, wlh.z / 2.0), wlh, yaw, velocity }
    }

    /// The bottom centre (gravity centre minus `h / 2`).
    pub fn bottom_center(&self) -> DVec3 {
        self.center - DVec3::new(0.0, 0.0, self.wlh.z / 2.0)
    }

    /// The 4 footprint corners in the xy plane, counter-clockwise from front-left.
    pub fn footprint(&self) -> [DVec2; 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.wlh.y / 2.0, self.wlh.x / 2.0);
        let ctr = self.center.truncate();
        [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
            .map(|(x, y)| ctr + DVec2::new(c * x - s * y, s * x + c * y))
    }
}

/// A global-frame box in the nuScenes submission layout.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GlobalBox {
    /// Centre, global frame.
    pub translation: [f64; 3],
    /// `[w, l, h]`.
    pub size: [f64; 3],
    /// `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// Global (vx, vy); NaN allowed.
    pub velocity: [f64; 2],
}

impl GlobalBox {
    /// From a [`NuBox`] in the global frame.
    pub fn from_nubox(b: &NuBox) -> GlobalBox {
        let q: DQuat = b.rotation;
        GlobalBox {
            translation: b.center.to_array(),
            size: b.wlh.to_array(),
            rotation: [q.w, q.x, q.y, q.z],
            velocity: [b.velocity.x, b.velocity.y],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn category_mapping_matches_devkit() {
        assert_eq!(DetectionClass::from_category("vehicle.bus.bendy"), Some(DetectionClass::Bus));
        assert_eq!(
            DetectionClass::from_category("human.pedestrian.police_officer"),
            Some(DetectionClass::Pedestrian)
        );
        assert_eq!(DetectionClass::from_category("human.pedestrian.personal_mobility"), None);
        assert_eq!(DetectionClass::from_category("static_object.bicycle_rack"), None);
        assert_eq!(DetectionClass::from_category("animal"), None);
        for c in DetectionClass::ALL {
            assert_eq!(DetectionClass::from_name(c.name()), Some(c));
        }
    }

    #[test]
    fn bev_box_round_trips_through_global() {
        let pose = Pose {
            translation: DVec3::new(400.0, 1200.0, 1.0),
            rotation: quat_from_yaw(2.1),
        };
        let b = BevBox {
            center: DVec3::new(10.0, -3.0, 0.8),
            wlh: DVec3::new(1.9, 4.6, 1.7),
            yaw: -0.7,
            velocity: DVec2::new(3.0, 0.5),
        };
        let g = b.to_global(&pose);
        let back = BevBox::from_global(&g, &pose);
        assert!((back.center - b.center).length() < 1e-9);
        assert!((back.yaw - b.yaw).abs() < 1e-12);
        assert!((back.velocity - b.velocity).length() < 1e-12);
        assert_eq!(back.wlh, b.wlh);
        // Global yaw = ego yaw + box yaw; global speed preserved.
        assert!((quat_yaw(g.rotation) - (2.1 - 0.7)).abs() < 1e-12);
        assert!((g.velocity.truncate().length() - b.velocity.length()).abs() < 1e-12);
        let gb = GlobalBox::from_nubox(&g);
        assert_eq!(gb.size, [1.9, 4.6, 1.7]);
    }

    #[test]
    fn bottom_centre_is_half_height_below() {
        let b = BevBox::from_bottom_center(
            DVec3::new(1.0, 2.0, -1.0),
            DVec3::new(1.0, 2.0, 3.0),
            0.0,
            DVec2::ZERO,
        );
        assert_eq!(b.center.z, 0.5);
        assert_eq!(b.bottom_center().z, -1.0);
    }
}
