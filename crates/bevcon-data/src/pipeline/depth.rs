//! Lidar depth for depth supervision (BEVDet / BEVDepth): the key frame's LIDAR_TOP points,
//! projected into every augmented camera image of a view. The model turns them into per-cell
//! depth targets at its own feature stride; this crate knows no model.

use glam::DVec3;

use super::rig::CameraRig;

/// Per camera of `rig` (in its order), the points of `points_bev` (the key frame's lidar points
/// in the un-augmented BEV frame, e.g. from [`super::render::lidar_in_bev`]) that project into
/// that camera's augmented image: `[u, v, depth]` with `(u, v)` in network-input pixels, `0 <= u
/// < width`, `0 <= v < height` (the camera's augmented `image_size`) and `depth > 0` metres (the
/// camera-frame z), in point order. The BEV augmentation of the view is applied first, so the
/// projection is the view's own.
pub fn lidar_depth_points(points_bev: &[DVec3], rig: &CameraRig) -> Vec<Vec<[f32; 3]>> {
    let aug: Vec<DVec3> = points_bev.iter().map(|p| rig.bev_aug_matrix.transform_point3(*p)).collect();
    rig.cameras
        .iter()
        .map(|cam| {
            let (w, h) = (cam.image_size[0] as f64, cam.image_size[1] as f64);
            aug.iter()
                .filter_map(|p| {
                    let (pix, d) = cam.project(*p);
                    (d.is_finite() && d > 1e-3 && pix.x >= 0.0 && pix.y >= 0.0 && pix.x < w && pix.y < h).then(|| [pix.x as f32, pix.y as f32, d as f32])
                })
                .collect()
        })
        .collect()
}
