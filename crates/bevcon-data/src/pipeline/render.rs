//! Rendering one sample (or one augmented view of it) into a single image: the six cameras
//! arranged like the rig (front-left, front, front-right / back-left, back, back-right) with
//! the projected 3D boxes as class-coloured, labelled wireframes, and a BEV panel with the
//! boxes and the lidar points. Text uses the bundled DejaVu Sans font (ab_glyph).
//!
//! An [`Overlay`] draws predictions beside the ground truth instead ([`render_overlay`]): each
//! box carries a [`Mark`] (true / false positive, detected / missed ground truth, left out by
//! the evaluation), drawn with the colours of [`mark_color`]; the data crate only draws what it
//! is told, the marks come from the evaluation.

use super::augment::{BevAug, ImageAugParams};
use super::error::{PipelineError, PipelineResult};
use super::image::{read_camera_image, warp_rgb8, RgbImage8};
use super::pair::{gt_boxes, GtBox, ViewPlan};
use super::rig::{CameraCalib, CameraRig};
use crate::boxes::{BevBox, DetectionClass};
use crate::error::DataError;
use crate::index::{NuScenes, SensorFrame};
use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use glam::{DMat4, DVec2, DVec3, DVec4};
use image::{Rgb, RgbImage};
use std::path::Path;

/// Layout of the camera grid: top row front-left, front, front-right; bottom row back-left,
/// back, back-right (indices into [`crate::CAMERAS`]).
pub const GRID: [[usize; 3]; 2] = [[2, 0, 1], [4, 3, 5]];

/// Rendering options.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Half-width of the BEV panel, metres (the panel shows `[-range, range]^2`). Default 50.
    pub bev_range: f64,
    /// Side of the BEV panel in pixels; default (0) = twice the camera tile height.
    pub bev_size: u32,
    /// Label size in pixels. Default 13.
    pub font_px: f32,
    /// Draw lidar points in the BEV panel. Default true.
    pub lidar: bool,
    /// Scale of the camera images (of the un-augmented renders, [`render_sample`] and
    /// [`render_overlay`]): 0.5 halves each tile (and the default BEV panel). Default 1.
    pub scale: f64,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { bev_range: 50.0, bev_size: 0, font_px: 13.0, lidar: true, scale: 1.0 }
    }
}

/// The colour of a detection class (nuScenes devkit-like palette).
pub fn class_color(class: DetectionClass) -> [u8; 3] {
    match class {
        DetectionClass::Car => [255, 158, 0],
        DetectionClass::Truck => [255, 99, 71],
        DetectionClass::Bus => [255, 69, 0],
        DetectionClass::Trailer => [255, 140, 0],
        DetectionClass::ConstructionVehicle => [233, 150, 70],
        DetectionClass::Pedestrian => [0, 0, 230],
        DetectionClass::Motorcycle => [255, 61, 99],
        DetectionClass::Bicycle => [220, 20, 60],
        DetectionClass::TrafficCone => [47, 79, 79],
        DetectionClass::Barrier => [112, 128, 144],
    }
}

/// Reads a `.pcd.bin` lidar file: float32 x 5 per point (x, y, z, intensity, ring) in the
/// sensor frame. Returns `[N][5]`. Errors name the file and the sample_data token.
pub fn read_lidar_points(path: &Path, token: &str) -> Result<Vec<[f32; 5]>, DataError> {
    let err = |message: String| DataError::SensorFile { path: path.to_path_buf(), token: token.to_string(), message };
    let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read point cloud: {e}")))?;
    if bytes.len() % 20 != 0 {
        return Err(err(format!("{} bytes is not a whole number of 5-float points", bytes.len())));
    }
    Ok(bytes
        .chunks_exact(20)
        .map(|p| std::array::from_fn(|k| f32::from_le_bytes([p[4 * k], p[4 * k + 1], p[4 * k + 2], p[4 * k + 3]])))
        .collect())
}

/// The lidar points of a key frame in the BEV frame (the lidar's own ego frame: its
/// `sensor_to_ego`), `[N]` xyz.
pub fn lidar_in_bev(nusc: &NuScenes, lidar: &SensorFrame) -> Result<Vec<DVec3>, DataError> {
    let pts = read_lidar_points(&nusc.path(&lidar.filename), &lidar.token.to_string())?;
    Ok(pts
        .iter()
        .map(|p| lidar.sensor_to_ego.transform_point(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64)))
        .collect())
}

/// The un-augmented camera rig of sample `index` (identity image and BEV augmentation).
pub fn identity_rig(nusc: &NuScenes, index: usize) -> PipelineResult<CameraRig> {
    scaled_rig(nusc, index, 1.0)
}

/// The camera rig of sample `index` with its images resized by `scale` (no other augmentation;
/// 1 = [`identity_rig`]). Errors for a scale that is not positive and finite.
pub fn scaled_rig(nusc: &NuScenes, index: usize, scale: f64) -> PipelineResult<CameraRig> {
    if !(scale.is_finite() && scale > 0.0) {
        return Err(PipelineError::Config(format!("render scale must be positive, got {scale}")));
    }
    let s = nusc.samples.get(index).ok_or(PipelineError::SampleIndex { index, len: nusc.samples.len() })?;
    let bev_to_global = s.bev_to_global();
    let params = |w: u32, h: u32| {
        if scale == 1.0 {
            return ImageAugParams::identity([w, h]);
        }
        let size = |v: u32| ((v as f64 * scale).round() as u32).max(1);
        ImageAugParams { resize: scale, final_size: [size(w), size(h)], ..ImageAugParams::identity([w, h]) }
    };
    let cameras: Vec<CameraCalib> =
        s.cameras.iter().map(|c| CameraCalib::new(c, &bev_to_global, &BevAug::IDENTITY, params(c.width, c.height))).collect();
    Ok(CameraRig { cameras, bev_aug: BevAug::IDENTITY, bev_aug_matrix: BevAug::IDENTITY.matrix() })
}

/// The un-augmented view of sample `index` (identity image and BEV augmentation), for
/// rendering the dataset as it is.
pub fn identity_view(nusc: &NuScenes, index: usize) -> PipelineResult<ViewPlan> {
    scaled_view(nusc, index, 1.0)
}

fn scaled_view(nusc: &NuScenes, index: usize, scale: f64) -> PipelineResult<ViewPlan> {
    let rig = scaled_rig(nusc, index, scale)?;
    let boxes = gt_boxes(nusc, index)?;
    let bev: Vec<_> = boxes.iter().map(|b| b.bev).collect();
    let boxes_2d = super::pair::boxes_2d(&rig, &bev, &Default::default());
    let colors = vec![super::photometric::ColorAffine::IDENTITY; rig.cameras.len()];
    Ok(ViewPlan { rig, colors, boxes, boxes_2d })
}

/// Where the panels of a render lie on its canvas: the camera tiles of [`GRID`] at the left,
/// the BEV panel (`bev_side` pixels square, `[-bev_range, bev_range]^2` metres) at the right.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layout {
    /// Width of a camera tile (the widest camera image), pixels.
    pub tile_w: u32,
    /// Height of a camera tile, pixels.
    pub tile_h: u32,
    /// Side of the BEV panel, pixels.
    pub bev_side: u32,
    /// Half-width of the BEV panel, metres.
    pub bev_range: f64,
}

impl Layout {
    /// The layout of a render of `rig` with `opts`.
    pub fn of(rig: &CameraRig, opts: &RenderOptions) -> Layout {
        let tile_w = rig.cameras.iter().map(|c| c.image_size[0]).max().unwrap_or(1);
        let tile_h = rig.cameras.iter().map(|c| c.image_size[1]).max().unwrap_or(1);
        let bev_side = if opts.bev_size > 0 { opts.bev_size } else { 2 * tile_h };
        Layout { tile_w, tile_h, bev_side, bev_range: opts.bev_range }
    }

    /// `(width, height)` of the canvas: `[3 * tile_w + bev, max(2 * tile_h, bev)]`.
    pub fn size(&self) -> (u32, u32) {
        (3 * self.tile_w + self.bev_side, (2 * self.tile_h).max(self.bev_side))
    }

    /// The top-left canvas pixel of camera `camera`'s tile (an index into [`crate::CAMERAS`];
    /// `None` for a camera outside [`GRID`]).
    pub fn camera_origin(&self, camera: usize) -> Option<(u32, u32)> {
        GRID.iter().enumerate().find_map(|(row, cams)| {
            cams.iter().position(|&c| c == camera).map(|col| (col as u32 * self.tile_w, row as u32 * self.tile_h))
        })
    }

    /// The top-left canvas pixel of the BEV panel.
    pub fn bev_origin(&self) -> (u32, u32) {
        (3 * self.tile_w, 0)
    }

    /// A BEV-frame point (x forward = up, y left = left) in BEV-panel pixels.
    pub fn bev_to_panel(&self, p: DVec2) -> DVec2 {
        let scale = self.bev_side as f64 / (2.0 * self.bev_range);
        let c = self.bev_side as f64 / 2.0;
        DVec2::new(c - p.y * scale, c - p.x * scale)
    }

    /// A BEV-frame point in canvas pixels.
    pub fn bev_to_canvas(&self, p: DVec2) -> DVec2 {
        let (ox, oy) = self.bev_origin();
        self.bev_to_panel(p) + DVec2::new(ox as f64, oy as f64)
    }
}

/// How a box of an [`Overlay`] stands in the evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    /// A prediction matched to a ground-truth box.
    TruePositive,
    /// A prediction that matched nothing.
    FalsePositive,
    /// A ground-truth box a prediction matched.
    Detected,
    /// A ground-truth box no prediction matched.
    Missed,
    /// A box the evaluation leaves out (beyond the class range, no points, in a bicycle rack).
    Ignored,
}

/// The colour of true positives' markers (and their links to the ground truth in the BEV).
pub const TP_COLOR: [u8; 3] = [0, 255, 0];
/// The colour of false positives' markers.
pub const FP_COLOR: [u8; 3] = [255, 0, 0];
/// The colour of missed ground-truth boxes.
pub const MISS_COLOR: [u8; 3] = [255, 255, 0];
/// The colour of detected ground-truth boxes.
pub const GT_COLOR: [u8; 3] = [255, 255, 255];
/// The colour of boxes the evaluation leaves out.
pub const IGNORED_COLOR: [u8; 3] = [150, 150, 150];

/// The colour a mark is drawn with: predictions' markers ([`TP_COLOR`], [`FP_COLOR`]; the box
/// itself has its class colour), ground-truth wireframes ([`GT_COLOR`], [`MISS_COLOR`]), and
/// [`IGNORED_COLOR`].
pub fn mark_color(mark: Mark) -> [u8; 3] {
    match mark {
        Mark::TruePositive => TP_COLOR,
        Mark::FalsePositive => FP_COLOR,
        Mark::Detected => GT_COLOR,
        Mark::Missed => MISS_COLOR,
        Mark::Ignored => IGNORED_COLOR,
    }
}

/// One box of an [`Overlay`], in the sample's BEV frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkedBox {
    /// The box.
    pub bev: BevBox,
    /// Its class.
    pub class: DetectionClass,
    /// The prediction's score (`None` for ground truth).
    pub score: Option<f64>,
    /// How it stands in the evaluation.
    pub mark: Mark,
    /// A true positive's ground-truth box (an index into [`Overlay::gt`]); a link is drawn
    /// between their centres in the BEV panel.
    pub partner: Option<usize>,
}

/// Predictions beside the ground truth, for [`render_overlay`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Overlay {
    /// The ground-truth boxes ([`Mark::Detected`], [`Mark::Missed`] or [`Mark::Ignored`]).
    pub gt: Vec<MarkedBox>,
    /// The predictions ([`Mark::TruePositive`], [`Mark::FalsePositive`] or [`Mark::Ignored`]).
    pub predictions: Vec<MarkedBox>,
    /// A line written under the legend (e.g. the score threshold and the matching distance).
    pub caption: String,
}

/// One box as the renderer draws it.
struct Drawn {
    bev: BevBox,
    color: [u8; 3],
    /// 2-pixel lines (else 1).
    thick: bool,
    /// The front face's cross in the cameras and the heading line in the BEV.
    front: bool,
    label: Option<String>,
    label_color: [u8; 3],
    /// The label is also written in the BEV panel.
    label_in_bev: bool,
    /// A filled square before the label in the cameras and a dot at the centre in the BEV.
    marker: Option<[u8; 3]>,
    /// A BEV point joined to the centre by a line in the marker colour.
    link: Option<DVec2>,
}

impl Drawn {
    /// The style of `bevcon data render`: class colour, thick, class name.
    fn ground_truth(b: &GtBox) -> Drawn {
        let color = class_color(b.class);
        Drawn { bev: b.bev, color, thick: true, front: true, label: Some(b.class.name().to_string()), label_color: color, label_in_bev: true, marker: None, link: None }
    }

    fn marked(b: &MarkedBox, gt: &[MarkedBox]) -> Drawn {
        let class = class_color(b.class);
        let score = b.score.map_or(String::new(), |s| format!(" {s:.2}"));
        let plain = Drawn { bev: b.bev, color: mark_color(b.mark), thick: false, front: false, label: None, label_color: class, label_in_bev: false, marker: None, link: None };
        match b.mark {
            Mark::TruePositive | Mark::FalsePositive => Drawn {
                color: class,
                thick: true,
                front: true,
                label: Some(format!("{}{score}", b.class.name())),
                label_in_bev: true,
                marker: Some(mark_color(b.mark)),
                link: b.partner.and_then(|g| gt.get(g)).map(|g| g.bev.center.truncate()),
                ..plain
            },
            Mark::Missed => Drawn { thick: true, front: true, label: Some(format!("miss {}", b.class.name())), label_color: MISS_COLOR, ..plain },
            Mark::Detected | Mark::Ignored => plain,
        }
    }
}

/// Renders a view of sample `index`/// Renders a view of sample `index`: its images are read from disk and warped by each
/// camera's image augmentation (no colour distortion), boxes are the view's, lidar points are
/// moved by the view's BEV augmentation. Output: `[3 * tile_w + bev, max(2 * tile_h, bev)]`.
pub fn render_view_plan(nusc: &NuScenes, index: usize, view: &ViewPlan, opts: &RenderOptions) -> PipelineResult<RgbImage> {
    let drawn: Vec<Drawn> = view.boxes.iter().map(Drawn::ground_truth).collect();
    render_drawn(nusc, index, &view.rig, &drawn, None, opts)
}

/// Renders sample `index` as it is in the dataset with an overlay of predictions and ground
/// truth instead of the dataset's boxes: ground truth first (detected: [`GT_COLOR`], 1 px;
/// missed: [`MISS_COLOR`], 2 px, labelled `miss CLASS`), then the predictions in their class
/// colour (2 px, labelled `CLASS SCORE`, a [`TP_COLOR`] or [`FP_COLOR`] square before the
/// label and a dot of that colour at the centre in the BEV, drawn over everything else, where a
/// true positive is also joined to its ground-truth box), boxes the evaluation leaves out in
/// [`IGNORED_COLOR`], 1 px. Misses are labelled in the cameras only.
/// The BEV panel gets a legend with the counts and `overlay.caption`. Same size as
/// [`render_sample`] ([`Layout::size`]).
pub fn render_overlay(nusc: &NuScenes, index: usize, overlay: &Overlay, opts: &RenderOptions) -> PipelineResult<RgbImage> {
    let rig = scaled_rig(nusc, index, opts.scale)?;
    let drawn: Vec<Drawn> = overlay.gt.iter().chain(&overlay.predictions).map(|b| Drawn::marked(b, &overlay.gt)).collect();
    render_drawn(nusc, index, &rig, &drawn, Some(overlay), opts)
}

fn render_drawn(nusc: &NuScenes, index: usize, rig: &CameraRig, drawn: &[Drawn], overlay: Option<&Overlay>, opts: &RenderOptions) -> PipelineResult<RgbImage> {
    let s = nusc.samples.get(index).ok_or(PipelineError::SampleIndex { index, len: nusc.samples.len() })?;
    let font = FontRef::try_from_slice(dejavu::sans::bold())
        .map_err(|e| PipelineError::Config(format!("bundled font: {e}")))?;
    let layout = Layout::of(rig, opts);
    let (w, h) = layout.size();
    let mut canvas = RgbImage::from_pixel(w, h, Rgb([20, 20, 20]));
    for cam in &rig.cameras {
        let Some((ox, oy)) = layout.camera_origin(cam.camera) else { continue };
        let frame = s.camera(cam.camera).ok_or(PipelineError::MissingCamera {
            sample: s.token.to_string(),
            camera: crate::CAMERAS[cam.camera],
        })?;
        let src = read_camera_image(&nusc.path(&frame.frame.filename), &frame.frame.token.to_string(), Some((frame.width, frame.height)))?;
        let mut tile = if cam.img_aug_params == ImageAugParams::identity(cam.src_size) { src } else { warp_rgb8(&src, &cam.img_aug, cam.image_size)? };
        draw_camera_boxes(&mut tile, cam, drawn, &font, opts.font_px);
        blit(&mut canvas, &tile, ox, oy);
        draw_text(&mut canvas, &font, opts.font_px, ox as i64 + 4, oy as i64 + 3, crate::CAMERAS[cam.camera], [255, 255, 255]);
    }
    let lidar = if opts.lidar {
        let m = rig.bev_aug_matrix;
        lidar_in_bev(nusc, &s.lidar)?.into_iter().map(|p| m.transform_point3(p)).collect()
    } else {
        Vec::new()
    };
    draw_bev_panel(&mut canvas, &layout, opts, drawn, overlay, &lidar, rig, &font);
    Ok(canvas)
}

/// Renders sample `index` as it is in the dataset (see [`render_view_plan`]).
pub fn render_sample(nusc: &NuScenes, index: usize, opts: &RenderOptions) -> PipelineResult<RgbImage> {
    let view = scaled_view(nusc, index, opts.scale)?;
    render_view_plan(nusc, index, &view, opts)
}

/// Writes an image as PNG.
pub fn save_png(img: &RgbImage, path: &Path) -> PipelineResult<()> {
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| PipelineError::Output { path: path.to_path_buf(), message: e.to_string() })
}

fn blit(canvas: &mut RgbImage, tile: &RgbImage8, ox: u32, oy: u32) {
    for y in 0..tile.height.min(canvas.height().saturating_sub(oy)) {
        for x in 0..tile.width.min(canvas.width().saturating_sub(ox)) {
            canvas.put_pixel(ox + x, oy + y, Rgb(tile.get(x, y)));
        }
    }
}

/// Box edges as corner index pairs (devkit corner order: 0-3 front face, 4-7 back face).
const EDGES: [(usize, usize); 12] =
    [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)];

/// Draws each box's wireframe into a camera image: edges are clipped at depth 0.1 m in
/// homogeneous image space (exact, the map being affine), the front face is drawn with a
/// cross (`front`), and the label (with its marker) is written above the box, after every
/// wireframe.
fn draw_camera_boxes(img: &mut RgbImage8, cam: &CameraCalib, boxes: &[Drawn], font: &FontRef, px: f32) {
    const NEAR: f64 = 0.1;
    let m: DMat4 = cam.bev_to_image;
    let mut labels: Vec<(&Drawn, DVec2)> = Vec::new();
    for b in boxes {
        let corners = b.bev.to_nubox().corners();
        let q: Vec<DVec4> = corners.iter().map(|c| m * DVec4::new(c.x, c.y, c.z, 1.0)).collect();
        if !q.iter().any(|p| p.z > NEAR) {
            continue;
        }
        let mut drew = false;
        let mut top: Option<DVec2> = None;
        let mut segment = |a: DVec4, c: DVec4, img: &mut RgbImage8| {
            let (mut a, mut c) = (a, c);
            if a.z <= NEAR && c.z <= NEAR {
                return;
            }
            if a.z <= NEAR {
                a = a + (c - a) * ((NEAR - a.z) / (c.z - a.z));
            } else if c.z <= NEAR {
                c = c + (a - c) * ((NEAR - c.z) / (a.z - c.z));
            }
            let (pa, pc) = (DVec2::new(a.x / a.z, a.y / a.z), DVec2::new(c.x / c.z, c.y / c.z));
            if draw_line_px(img, pa, pc, b.color, b.thick) {
                drew = true;
                for p in [pa, pc] {
                    if p.x >= 0.0 && p.x < img.width as f64 && p.y >= 0.0 && p.y < img.height as f64 {
                        top = Some(match top { Some(t) if t.y <= p.y => t, _ => p });
                    }
                }
            }
        };
        for (i, j) in EDGES {
            segment(q[i], q[j], img);
        }
        if b.front {
            segment(q[0], q[2], img);
            segment(q[1], q[3], img);
        }
        if let (true, Some(t)) = (drew, top) {
            labels.push((b, t));
        }
    }
    for (b, t) in labels {
        let side = (px * 0.75).round().max(3.0) as i64;
        let marker_w = if b.marker.is_some() { side + 2 } else { 0 };
        let width = marker_w + b.label.as_deref().map_or(0, |l| text_width(font, px, l));
        // kept inside the image where it fits
        let x = (t.x as i64).min(img.width as i64 - width - 1).max(0);
        let y = t.y as i64 - px as i64 - 2;
        if let Some(c) = b.marker {
            fill_rect(img, x, y + (px as i64 - side) / 2 + 1, side, side, c);
        }
        let text_x = x + marker_w;
        if let Some(label) = &b.label {
            draw_text_rgb8(img, font, px, text_x, y, label, b.label_color);
        }
    }
}

/// Fills the rectangle with top-left `(x, y)` (clipped to the image).
fn fill_rect(img: &mut RgbImage8, x: i64, y: i64, w: i64, h: i64, color: [u8; 3]) {
    for yy in y.max(0)..(y + h).min(img.height as i64) {
        for xx in x.max(0)..(x + w).min(img.width as i64) {
            img.put(xx as u32, yy as u32, color);
        }
    }
}

/// Fills the disk of radius `r` about `c` (clipped to the image).
fn fill_disk(img: &mut RgbImage8, c: DVec2, r: f64, color: [u8; 3]) {
    let (cx, cy) = (c.x.floor() as i64, c.y.floor() as i64);
    let ri = r.ceil() as i64;
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            let (x, y) = (cx + dx, cy + dy);
            if ((dx * dx + dy * dy) as f64) <= r * r && x >= 0 && y >= 0 && (x as u32) < img.width && (y as u32) < img.height {
                img.put(x as u32, y as u32, color);
            }
        }
    }
}

/// Draws a line, 2 pixels wide (`thick`) or 1, clipped to the image; see [`draw_line`].
fn draw_line_px(img: &mut RgbImage8, a: DVec2, b: DVec2, color: [u8; 3], thick: bool) -> bool {
    let offsets: &[(i64, i64)] = if thick { &[(0, 0), (1, 0), (0, 1)] } else { &[(0, 0)] };
    draw_line_with(img, a, b, color, offsets)
}

/// Draws a 2-pixel line, clipped to the image; returns whether any pixel was drawn.
fn draw_line(img: &mut RgbImage8, a: DVec2, b: DVec2, color: [u8; 3]) -> bool {
    draw_line_with(img, a, b, color, &[(0, 0), (1, 0), (0, 1)])
}

/// A line clipped to the image, each point drawn at the pixel offsets given.
fn draw_line_with(img: &mut RgbImage8, a: DVec2, b: DVec2, color: [u8; 3], offsets: &[(i64, i64)]) -> bool {
    let (w, h) = (img.width as f64, img.height as f64);
    // Liang-Barsky clip to [0, w) x [0, h).
    let d = b - a;
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [(-d.x, a.x), (d.x, w - 1.0 - a.x), (-d.y, a.y), (d.y, h - 1.0 - a.y)] {
        if p == 0.0 {
            if q < 0.0 {
                return false;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    if t0 > t1 || !t0.is_finite() || !t1.is_finite() {
        return false;
    }
    let (a, b) = (a + d * t0, a + d * t1);
    let n = ((b - a).abs().max_element().ceil() as usize).max(1);
    for k in 0..=n {
        let p = a + (b - a) * (k as f64 / n as f64);
        for &(dx, dy) in offsets {
            let (x, y) = (p.x as i64 + dx, p.y as i64 + dy);
            if x >= 0 && y >= 0 && (x as u32) < img.width && (y as u32) < img.height {
                img.put(x as u32, y as u32, color);
            }
        }
    }
    true
}

fn draw_text_rgb8(img: &mut RgbImage8, font: &FontRef, px: f32, x: i64, y: i64, text: &str, color: [u8; 3]) {
    let (w, h) = (img.width, img.height);
    text_pixels(font, px, x, y, text, |xx, yy, a| {
        if xx >= 0 && yy >= 0 && (xx as u32) < w && (yy as u32) < h {
            let old = img.get(xx as u32, yy as u32);
            img.put(xx as u32, yy as u32, blend(old, color, a));
        }
    });
}

fn draw_text(img: &mut RgbImage, font: &FontRef, px: f32, x: i64, y: i64, text: &str, color: [u8; 3]) {
    let (w, h) = (img.width(), img.height());
    text_pixels(font, px, x, y, text, |xx, yy, a| {
        if xx >= 0 && yy >= 0 && (xx as u32) < w && (yy as u32) < h {
            let old = img.get_pixel(xx as u32, yy as u32).0;
            img.put_pixel(xx as u32, yy as u32, Rgb(blend(old, color, a)));
        }
    });
}

/// Blends `new` over `old` with coverage `a`; a negative `a` blends towards black (outline).
fn blend(old: [u8; 3], new: [u8; 3], a: f32) -> [u8; 3] {
    let (new, a) = if a < 0.0 { ([0, 0, 0], (-a * 0.8).min(1.0)) } else { (new, a.min(1.0)) };
    std::array::from_fn(|c| (old[c] as f32 * (1.0 - a) + new[c] as f32 * a).round() as u8)
}

/// The advance width of `text` in pixels (kerning left out).
fn text_width(font: &FontRef, px: f32, text: &str) -> i64 {
    let scaled = font.as_scaled(PxScale::from(px));
    text.chars().map(|ch| scaled.h_advance(scaled.glyph_id(ch))).sum::<f32>().ceil() as i64
}

/// Rasterises `text` with its top-left at `(x, y)`, with a one-pixel dark outline for
/// legibility; `put(x, y, coverage)` is called for the outline (negative coverage = dark)
/// and the glyphs.
fn text_pixels(font: &FontRef, px: f32, x: i64, y: i64, text: &str, mut put: impl FnMut(i64, i64, f32)) {
    let scaled = font.as_scaled(PxScale::from(px));
    let mut pen = x as f32;
    let baseline = y as f32 + scaled.ascent();
    let mut cover: Vec<(i64, i64, f32)> = Vec::new();
    let mut prev = None;
    for ch in text.chars() {
        let mut g = scaled.scaled_glyph(ch);
        if let Some(p) = prev {
            pen += scaled.kern(p, g.id);
        }
        g.position = ab_glyph::point(pen, baseline);
        pen += scaled.h_advance(g.id);
        prev = Some(g.id);
        if let Some(o) = font.outline_glyph(g) {
            let bb = o.px_bounds();
            o.draw(|gx, gy, c| {
                if c > 0.0 {
                    cover.push((bb.min.x as i64 + gx as i64, bb.min.y as i64 + gy as i64, c));
                }
            });
        }
    }
    // Outline: the glyph coverage shifted by one pixel, drawn dark first.
    for &(cx, cy, c) in &cover {
        for (dx, dy) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
            put(cx + dx, cy + dy, -c);
        }
    }
    for &(cx, cy, c) in &cover {
        put(cx, cy, c);
    }
}

#[allow(clippy::too_many_arguments)]
fn draw_bev_panel(
    canvas: &mut RgbImage,
    layout: &Layout,
    opts: &RenderOptions,
    boxes: &[Drawn],
    overlay: Option<&Overlay>,
    lidar: &[DVec3],
    rig: &CameraRig,
    font: &FontRef,
) {
    let side = layout.bev_side;
    let mut panel = RgbImage8::new(side, side);
    let to_px = |p: DVec2| layout.bev_to_panel(p);
    // Range rings every 10 m.
    let mut r = 10.0;
    while r <= opts.bev_range * 1.42 {
        let n = 180;
        for k in 0..n {
            let (a0, a1) = (k as f64 / n as f64 * std::f64::consts::TAU, (k + 1) as f64 / n as f64 * std::f64::consts::TAU);
            let p0 = to_px(DVec2::new(r * a0.cos(), r * a0.sin()));
            let p1 = to_px(DVec2::new(r * a1.cos(), r * a1.sin()));
            draw_line_px(&mut panel, p0, p1, [60, 60, 60], false);
        }
        r += 10.0;
    }
    for p in lidar {
        let q = to_px(p.truncate());
        if q.x >= 0.0 && q.y >= 0.0 && q.x < side as f64 && q.y < side as f64 {
            let t = ((p.z + 2.0) / 5.0).clamp(0.0, 1.0);
            let col = [(120.0 + 135.0 * t) as u8, (200.0 - 60.0 * t) as u8, (255.0 - 155.0 * t) as u8];
            panel.put(q.x as u32, q.y as u32, col);
        }
    }
    // The ego (origin of the BEV frame) and the cameras' viewing directions.
    let origin = to_px(DVec2::ZERO);
    for cam in &rig.cameras {
        let o = cam.camera_to_bev.transform_point3(DVec3::ZERO).truncate();
        let f = cam.camera_to_bev.transform_point3(DVec3::new(0.0, 0.0, 3.0)).truncate();
        draw_line(&mut panel, to_px(o), to_px(f), [200, 200, 200]);
    }
    draw_line(&mut panel, origin - DVec2::new(4.0, 0.0), origin + DVec2::new(4.0, 0.0), [255, 255, 255]);
    draw_line(&mut panel, origin - DVec2::new(0.0, 4.0), origin + DVec2::new(0.0, 4.0), [255, 255, 255]);
    for b in boxes {
        let fp = b.bev.footprint();
        for k in 0..4 {
            draw_line_px(&mut panel, to_px(fp[k]), to_px(fp[(k + 1) % 4]), b.color, b.thick);
        }
        if b.front {
            // Heading: centre to the front edge's midpoint.
            let front = (fp[0] + fp[3]) / 2.0;
            draw_line_px(&mut panel, to_px(b.bev.center.truncate()), to_px(front), b.color, b.thick);
        }
    }
    for b in boxes {
        if let (Some(c), Some(g)) = (b.marker, b.link) {
            draw_line(&mut panel, to_px(b.bev.center.truncate()), to_px(g), c);
        }
    }
    for b in boxes.iter().filter(|b| b.label_in_bev) {
        if let Some(label) = &b.label {
            let p = to_px(b.bev.center.truncate());
            draw_text_rgb8(&mut panel, font, opts.font_px * 0.85, p.x as i64 + 5, p.y as i64 - 6, label, b.label_color);
        }
    }
    if let Some(o) = overlay {
        draw_legend(&mut panel, o, font, opts.font_px);
    }
    // Markers last: no label or legend hides them.
    for b in boxes {
        if let Some(c) = b.marker {
            fill_disk(&mut panel, to_px(b.bev.center.truncate()), 3.0, c);
        }
    }
    let (ox, oy) = layout.bev_origin();
    blit(canvas, &panel, ox, oy);
    draw_text(canvas, font, opts.font_px, ox as i64 + 4, oy as i64 + 3, "BEV (x up, y left)", [255, 255, 255]);
}

/// The overlay's legend at the bottom of the BEV panel: a square of each mark's colour with
/// its count (wrapped onto more lines where the panel is narrow), then the caption.
fn draw_legend(panel: &mut RgbImage8, o: &Overlay, font: &FontRef, px: f32) {
    let count = |v: &[MarkedBox], m: Mark| v.iter().filter(|b| b.mark == m).count();
    let entries = [
        (TP_COLOR, format!("TP {}", count(&o.predictions, Mark::TruePositive))),
        (FP_COLOR, format!("FP {}", count(&o.predictions, Mark::FalsePositive))),
        (MISS_COLOR, format!("miss {}", count(&o.gt, Mark::Missed))),
        (GT_COLOR, format!("GT {}", count(&o.gt, Mark::Detected))),
        (IGNORED_COLOR, "not evaluated".to_string()),
    ];
    let line = px as i64 + 4;
    let side = (px * 0.75).round().max(3.0) as i64;
    // (x, row) of each entry
    let (mut x, mut row) = (6i64, 0i64);
    let mut placed = Vec::with_capacity(entries.len());
    for (c, text) in &entries {
        let w = side + 3 + text_width(font, px, text);
        if x > 6 && x + w > panel.width as i64 - 4 {
            (x, row) = (6, row + 1);
        }
        placed.push((x, row, *c, text));
        x += w + 10;
    }
    let rows = row + 1 + i64::from(!o.caption.is_empty());
    let top = panel.height as i64 - rows * line - 2;
    for (x, row, c, text) in placed {
        let y = top + row * line;
        fill_rect(panel, x, y + (px as i64 - side) / 2 + 1, side, side, c);
        draw_text_rgb8(panel, font, px, x + side + 3, y, text, [255, 255, 255]);
    }
    if !o.caption.is_empty() {
        draw_text_rgb8(panel, font, px, 6, top + (rows - 1) * line, &o.caption, [255, 255, 255]);
    }
}
