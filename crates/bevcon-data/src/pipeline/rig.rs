//! Camera rigs: per camera the intrinsics, the sensor -> (augmented) BEV-frame transform, the
//! image-augmentation matrix and the composed BEV-frame -> augmented-image matrix.

use super::augment::{lift_pixel_matrix, BevAug, ImageAugParams};
use crate::geometry::Pose;
use crate::index::{CameraFrame, CAMERAS};
use glam::{DMat2, DMat3, DMat4, DVec2, DVec3, DVec4};
use serde::{Deserialize, Serialize};

/// One camera of a rig, for one view of one sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraCalib {
    /// Index into [`CAMERAS`].
    pub camera: usize,
    /// The camera's sample_data token.
    pub sample_data: crate::token::Token,
    /// 3x3 intrinsics of the original image.
    pub intrinsic: DMat3,
    /// Original image `[width, height]`.
    pub src_size: [u32; 2],
    /// Augmented image `[width, height]`.
    pub image_size: [u32; 2],
    /// Rigid camera -> BEV frame, before BEV augmentation (`CameraFrame::camera_to_bev`).
    pub camera_to_bev_raw: Pose,
    /// Camera -> augmented BEV frame: `bev_aug * camera_to_bev_raw` (4x4; not rigid when the
    /// BEV augmentation scales or mirrors).
    pub camera_to_bev: DMat4,
    /// The drawn image augmentation.
    pub img_aug_params: ImageAugParams,
    /// 3x3 homogeneous pixel transform, original pixel -> augmented pixel.
    pub img_aug: DMat3,
    /// Augmented BEV frame -> augmented image: `lift(img_aug) * K4 * inverse(camera_to_bev)`;
    /// a point `(x, y, z, 1)` maps to `(u d, v d, d, 1)` with `d` the depth in metres.
    pub bev_to_image: DMat4,
}

impl CameraCalib {
    /// Builds the calibration of `frame` under `bev_aug` and the image augmentation `params`.
    pub fn new(frame: &CameraFrame, bev_to_global: &Pose, bev_aug: &BevAug, params: ImageAugParams) -> Self {
        let raw = frame.camera_to_bev(bev_to_global);
        let camera_to_bev = bev_aug.matrix() * raw.matrix();
        let img_aug = params.matrix();
        let k4 = DMat4::from_mat3(frame.intrinsic);
        let bev_to_image = lift_pixel_matrix(&img_aug) * k4 * camera_to_bev.inverse();
        CameraCalib {
            camera: frame.camera,
            sample_data: frame.frame.token,
            intrinsic: frame.intrinsic,
            src_size: [frame.width, frame.height],
            image_size: params.final_size,
            camera_to_bev_raw: raw,
            camera_to_bev,
            img_aug_params: params,
            img_aug,
            bev_to_image,
        }
    }

    /// BEVDet's `post_rot`: the 2x2 linear part of `img_aug`.
    pub fn post_rot(&self) -> DMat2 {
        DMat2::from_cols(self.img_aug.x_axis.truncate(), self.img_aug.y_axis.truncate())
    }

    /// BEVDet's `post_tran`: the translation of `img_aug` (augmented = post_rot * original +
    /// post_tran).
    pub fn post_tran(&self) -> DVec2 {
        self.img_aug.z_axis.truncate()
    }

    /// The channel name.
    pub fn channel(&self) -> &'static str {
        CAMERAS[self.camera]
    }

    /// Projects an augmented-BEV point: `(pixel, depth)` in the augmented image.
    pub fn project(&self, p: DVec3) -> (DVec2, f64) {
        let q = self.bev_to_image * DVec4::new(p.x, p.y, p.z, 1.0);
        (DVec2::new(q.x / q.z, q.y / q.z), q.z)
    }

    /// An augmented-BEV point in this camera's frame (metres; z = depth).
    pub fn to_camera(&self, p: DVec3) -> DVec3 {
        self.camera_to_bev.inverse().transform_point3(p)
    }
}

/// The rig of one view of one sample: all cameras plus the sample's BEV augmentation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraRig {
    /// The cameras, in [`CAMERAS`] order.
    pub cameras: Vec<CameraCalib>,
    /// The drawn BEV augmentation.
    pub bev_aug: BevAug,
    /// 4x4 BEV frame -> augmented BEV frame (`bev_aug.matrix()`).
    pub bev_aug_matrix: DMat4,
}
