//! Rigid transforms, nuScenes boxes and camera projection (f64 throughout: global coordinates
//! are kilometres from the log origin).
//!
//! Conventions (nuScenes): quaternions are `[w, x, y, z]` on disk; a box's size is
//! `[w, l, h]` and its length lies along its own x axis; `calibrated_sensor` is sensor -> ego,
//! `ego_pose` is ego -> global; camera frames are z forward, x right, y down.

use glam::{DMat3, DMat4, DQuat, DVec2, DVec3};
use serde::{Deserialize, Serialize};

/// Builds a quaternion from nuScenes' `[w, x, y, z]` order, normalised (as pyquaternion does
/// before it rotates anything).
pub fn quat_from_wxyz(q: [f64; 4]) -> DQuat {
    DQuat::from_xyzw(q[1], q[2], q[3], q[0]).normalize()
}

/// nuScenes' `[w, x, y, z]` of a quaternion.
pub fn quat_to_wxyz(q: DQuat) -> [f64; 4] {
    [q.w, q.x, q.y, q.z]
}

/// The rotation about +z by `yaw` radians.
pub fn quat_from_yaw(yaw: f64) -> DQuat {
    DQuat::from_rotation_z(yaw)
}

/// Yaw of a rotation as the devkit computes it: the angle of the rotated x axis in the xy
/// plane, `atan2(v.y, v.x)` with `v = R * [1, 0, 0]`.
pub fn quat_yaw(q: DQuat) -> f64 {
    let v = DMat3::from_quat(q) * DVec3::X;
    v.y.atan2(v.x)
}

/// A rigid transform that maps points of a child frame into its parent frame:
/// `p_parent = rotation * p_child + translation`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Translation of the child origin in the parent frame, metres.
    pub translation: DVec3,
    /// Rotation child -> parent (unit quaternion).
    pub rotation: DQuat,
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Pose = Pose { translation: DVec3::ZERO, rotation: DQuat::IDENTITY };

    /// From a nuScenes record's `translation` and `rotation` ([w, x, y, z]).
    pub fn from_nuscenes(translation: [f64; 3], rotation_wxyz: [f64; 4]) -> Pose {
        Pose { translation: DVec3::from_array(translation), rotation: quat_from_wxyz(rotation_wxyz) }
    }

    /// The 4x4 homogeneous matrix.
    pub fn matrix(&self) -> DMat4 {
        DMat4::from_rotation_translation(self.rotation, self.translation)
    }

    /// The inverse transform (parent -> child).
    pub fn inverse(&self) -> Pose {
        let r = self.rotation.conjugate();
        Pose { translation: -(r * self.translation), rotation: r }
    }

    /// `self ∘ inner`: first `inner`, then `self`.
    pub fn compose(&self, inner: &Pose) -> Pose {
        Pose {
            translation: self.rotation * inner.translation + self.translation,
            rotation: (self.rotation * inner.rotation).normalize(),
        }
    }

    /// Maps a point child -> parent.
    pub fn transform_point(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }

    /// Rotates a direction (velocity) child -> parent.
    pub fn transform_vector(&self, v: DVec3) -> DVec3 {
        self.rotation * v
    }
}

/// A 3D box in some frame: centre, size `[w, l, h]`, orientation; velocity optional (NaN when
/// unknown). Its corners follow the devkit's order (see [`NuBox::corners`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NuBox {
    /// Box centre (nuScenes stores the geometric centre), metres.
    pub center: DVec3,
    /// `[w, l, h]`, metres.
    pub wlh: DVec3,
    /// Box -> frame rotation.
    pub rotation: DQuat,
    /// Velocity in the frame, m/s (NaN components when unknown).
    pub velocity: DVec3,
}

impl NuBox {
    /// The 8 corners, in the devkit's order: the first four face forward (+x of the box), the
    /// last four backward; within each, (+y,+z), (-y,+z), (-y,-z), (+y,-z).
    pub fn corners(&self) -> [DVec3; 8] {
        let (w, l, h) = (self.wlh.x, self.wlh.y, self.wlh.z);
        const XS: [f64; 8] = [1., 1., 1., 1., -1., -1., -1., -1.];
        const YS: [f64; 8] = [1., -1., -1., 1., 1., -1., -1., 1.];
        const ZS: [f64; 8] = [1., 1., -1., -1., 1., 1., -1., -1.];
        let r = DMat3::from_quat(self.rotation);
        std::array::from_fn(|i| {
            r * DVec3::new(l / 2.0 * XS[i], w / 2.0 * YS[i], h / 2.0 * ZS[i]) + self.center
        })
    }

    /// This box seen from a child frame: applies `pose.inverse()` to centre, orientation and
    /// velocity (`pose` maps the child frame into the box's current frame).
    pub fn to_child_frame(&self, pose: &Pose) -> NuBox {
        let inv = pose.inverse();
        NuBox {
            center: inv.transform_point(self.center),
            wlh: self.wlh,
            rotation: (inv.rotation * self.rotation).normalize(),
            velocity: inv.transform_vector(self.velocity),
        }
    }

    /// This box moved into the parent frame of `pose`.
    pub fn to_parent_frame(&self, pose: &Pose) -> NuBox {
        NuBox {
            center: pose.transform_point(self.center),
            wlh: self.wlh,
            rotation: (pose.rotation * self.rotation).normalize(),
            velocity: pose.transform_vector(self.velocity),
        }
    }

    /// Yaw of the box (devkit definition, see [`quat_yaw`]).
    pub fn yaw(&self) -> f64 {
        quat_yaw(self.rotation)
    }

    /// Whether `p` lies inside the box, bounds inclusive (the devkit's `points_in_box` test:
    /// projections onto the three edge vectors from corner 0).
    pub fn contains(&self, p: DVec3) -> bool {
        let c = self.corners();
        let (p1, px, py, pz) = (c[0], c[4], c[1], c[3]);
        let (i, j, k) = (px - p1, py - p1, pz - p1);
        let v = p - p1;
        let (iv, jv, kv) = (i.dot(v), j.dot(v), k.dot(v));
        (0.0..=i.dot(i)).contains(&iv) && (0.0..=j.dot(j)).contains(&jv) && (0.0..=k.dot(k)).contains(&kv)
    }
}

/// Projects camera-frame points through 3x3 intrinsics and divides by depth (the devkit's
/// `view_points(..., normalize=True)`). Returns pixel `(u, v)`.
pub fn project(k: &DMat3, p: DVec3) -> DVec2 {
    let q = *k * p;
    DVec2::new(q.x / q.z, q.y / q.z)
}

/// The devkit's "box in image" test with visibility `ANY`, for camera-frame corners: at least
/// one corner projects strictly inside the image with depth > 1 m, and every corner has depth
/// > 0.1 m.
pub fn box_in_image_any(corners_cam: &[DVec3; 8], k: &DMat3, width: f64, height: f64) -> bool {
    if !corners_cam.iter().all(|c| c.z > 0.1) {
        return false;
    }
    corners_cam.iter().any(|c| {
        let uv = project(k, *c);
        uv.x > 0.0 && uv.x < width && uv.y > 0.0 && uv.y < height && c.z > 1.0
    })
}

/// An axis-aligned 2D box `[xmin, ymin, xmax, ymax]` in pixels.
pub type Box2d = [f64; 4];

/// The devkit's 2D re-projection of a 3D box (as in its `export_2d_annotations_as_json`):
/// the corners with depth > `min_depth` (the devkit uses 0) are projected, their convex hull is
/// intersected with the image canvas `[0, width] x [0, height]`, and the bounds of the
/// intersection are returned; `None` when nothing is in front or the hull misses the canvas.
pub fn devkit_box_2d(
    corners_cam: &[DVec3; 8],
    k: &DMat3,
    width: f64,
    height: f64,
    min_depth: f64,
) -> Option<Box2d> {
    let pts: Vec<DVec2> =
        corners_cam.iter().filter(|c| c.z > min_depth).map(|c| project(k, *c)).collect();
    if pts.is_empty() {
        return None;
    }
    let hull = convex_hull(&pts);
    let clipped = clip_polygon_to_rect(&hull, width, height);
    if clipped.is_empty() {
        return None;
    }
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in &clipped {
        b[0] = b[0].min(p.x);
        b[1] = b[1].min(p.y);
        b[2] = b[2].max(p.x);
        b[3] = b[3].max(p.y);
    }
    Some(b)
}

/// Convex hull (Andrew's monotone chain), counter-clockwise, collinear points dropped.
/// Degenerate inputs return the distinct extreme points (a segment or a point).
pub fn convex_hull(points: &[DVec2]) -> Vec<DVec2> {
    let mut p: Vec<DVec2> = points.to_vec();
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: DVec2, a: DVec2, b: DVec2| (a - o).perp_dot(b - o);
    let mut lower: Vec<DVec2> = Vec::new();
    for &q in &p {
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], q) <= 0.0 {
            lower.pop();
        }
        lower.push(q);
    }
    let mut upper: Vec<DVec2> = Vec::new();
    for &q in p.iter().rev() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], q) <= 0.0 {
            upper.pop();
        }
        upper.push(q);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

/// Clips a convex polygon (or a segment / point) to `[0, w] x [0, h]` (Sutherland-Hodgman).
fn clip_polygon_to_rect(poly: &[DVec2], w: f64, h: f64) -> Vec<DVec2> {
    // Each edge: inside test and intersection along the segment.
    let edges: [(usize, f64, bool); 4] = [(0, 0.0, true), (0, w, false), (1, 0.0, true), (1, h, false)];
    let mut out: Vec<DVec2> = poly.to_vec();
    let closed = poly.len() >= 3;
    for &(axis, bound, lower) in &edges {
        if out.is_empty() {
            break;
        }
        let inside = |p: &DVec2| {
            let c = if axis == 0 { p.x } else { p.y };
            if lower { c >= bound } else { c <= bound }
        };
        let cut = |a: DVec2, b: DVec2| {
            let (ca, cb) = if axis == 0 { (a.x, b.x) } else { (a.y, b.y) };
            let t = (bound - ca) / (cb - ca);
            a + (b - a) * t
        };
        let input = std::mem::take(&mut out);
        let n = input.len();
        if n == 1 {
            if inside(&input[0]) {
                out.push(input[0]);
            }
            continue;
        }
        let segs = if closed { n } else { n - 1 };
        for i in 0..segs {
            let a = input[i];
            let b = input[(i + 1) % n];
            match (inside(&a), inside(&b)) {
                (true, true) => {
                    if !closed && i == 0 {
                        out.push(a);
                    }
                    out.push(b)
                }
                (true, false) => {
                    if !closed && i == 0 {
                        out.push(a);
                    }
                    out.push(cut(a, b))
                }
                (false, true) => {
                    out.push(cut(a, b));
                    out.push(b)
                }
                (false, false) => {}
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn approx(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn pose_inverse_and_compose_cancel() {
        let p = Pose::from_nuscenes([1.0, 2.0, 3.0], [0.9, 0.1, -0.2, 0.3]);
        let q = p.compose(&p.inverse());
        let x = DVec3::new(4.0, -5.0, 6.0);
        assert!((q.transform_point(x) - x).length() < 1e-12);
        assert!((p.inverse().transform_point(p.transform_point(x)) - x).length() < 1e-12);
    }

    #[test]
    fn quat_yaw_reads_back_yaw() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, 2.9] {
            assert!(approx(quat_yaw(quat_from_yaw(yaw)), yaw));
        }
    }

    #[test]
    fn corners_follow_devkit_order() {
        let b = NuBox {
            center: DVec3::ZERO,
            wlh: DVec3::new(2.0, 4.0, 1.0),
            rotation: DQuat::IDENTITY,
            velocity: DVec3::ZERO,
        };
        let c = b.corners();
        assert_eq!(c[0], DVec3::new(2.0, 1.0, 0.5));
        assert_eq!(c[1], DVec3::new(2.0, -1.0, 0.5));
        assert_eq!(c[2], DVec3::new(2.0, -1.0, -0.5));
        assert_eq!(c[3], DVec3::new(2.0, 1.0, -0.5));
        assert_eq!(c[4], DVec3::new(-2.0, 1.0, 0.5));
        assert_eq!(c[6], DVec3::new(-2.0, -1.0, -0.5));
        assert!(b.contains(DVec3::new(2.0, 1.0, 0.5)), "bounds are inclusive");
        assert!(!b.contains(DVec3::new(2.0001, 0.0, 0.0)));
    }

    #[test]
    fn box_2d_clips_hull_to_canvas() {
        let k = DMat3::from_cols(
            DVec3::new(100.0, 0.0, 0.0),
            DVec3::new(0.0, 100.0, 0.0),
            DVec3::new(50.0, 50.0, 1.0),
        );
        // A box straddling the left border of a 100x100 image, 10 m ahead.
        let b = NuBox {
            center: DVec3::new(-5.0, 0.0, 10.0),
            wlh: DVec3::new(2.0, 2.0, 2.0),
            rotation: DQuat::IDENTITY,
            velocity: DVec3::ZERO,
        };
        let c = b.corners();
        let bb = devkit_box_2d(&c, &k, 100.0, 100.0, 0.0).unwrap();
        assert!(approx(bb[0], 0.0));
        assert!(bb[2] > 0.0 && bb[2] < 50.0);
        assert!(bb[1] > 30.0 && bb[3] < 70.0);
        // Entirely behind the camera: nothing.
        let behind = NuBox { center: DVec3::new(0.0, 0.0, -10.0), ..b };
        assert_eq!(devkit_box_2d(&behind.corners(), &k, 100.0, 100.0, 0.0), None);
        assert!(!box_in_image_any(&behind.corners(), &k, 100.0, 100.0));
    }

    #[test]
    fn convex_hull_drops_interior_points() {
        let pts = [
            DVec2::new(0.0, 0.0),
            DVec2::new(1.0, 0.0),
            DVec2::new(1.0, 1.0),
            DVec2::new(0.0, 1.0),
            DVec2::new(0.5, 0.5),
        ];
        assert_eq!(convex_hull(&pts).len(), 4);
    }
}
