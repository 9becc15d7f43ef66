//! Rendering one sample (or one augmented view of it) into a single image: the six cameras
//! arranged like the rig (front-left, front, front-right / back-left, back, back-right) with
//! the projected 3D boxes as class-coloured, labelled wireframes, and a BEV panel with the
//! boxes and the lidar points. Text uses the bundled DejaVu Sans font (ab_glyph).

use super::augment::{BevAug, ImageAugParams};
use super::error::{PipelineError, PipelineResult};
use super::image::{read_camera_image, warp_rgb8, RgbImage8};
use super::pair::{gt_boxes, GtBox, ViewPlan};
use super::rig::{CameraCalib, CameraRig};
use crate::boxes::DetectionClass;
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
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions { bev_range: 50.0, bev_size: 0, font_px: 13.0, lidar: true }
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

/// The un-augmented view of sample `index` (identity image and BEV augmentation), for
/// rendering the dataset as it is.
pub fn identity_view(nusc: &NuScenes, index: usize) -> PipelineResult<ViewPlan> {
    let s = nusc.samples.get(index).ok_or(PipelineError::SampleIndex { index, len: nusc.samples.len() })?;
    let bev_to_global = s.bev_to_global();
    let cameras: Vec<CameraCalib> = s
        .cameras
        .iter()
        .map(|c| CameraCalib::new(c, &bev_to_global, &BevAug::IDENTITY, ImageAugParams::identity([c.width, c.height])))
        .collect();
    let boxes = gt_boxes(nusc, index)?;
    let bev: Vec<_> = boxes.iter().map(|b| b.bev).collect();
    let rig = CameraRig { cameras, bev_aug: BevAug::IDENTITY, bev_aug_matrix: BevAug::IDENTITY.matrix() };
    let boxes_2d = super::pair::boxes_2d(&rig, &bev, &Default::default());
    let colors = vec![super::photometric::ColorAffine::IDENTITY; rig.cameras.len()];
    Ok(ViewPlan { rig, colors, boxes, boxes_2d })
}

/// Renders a view of sample `index`: its images are read from disk and warped by each
/// camera's image augmentation (no colour distortion), boxes are the view's, lidar points are
/// moved by the view's BEV augmentation. Output: `[3 * tile_w + bev, max(2 * tile_h, bev)]`.
pub fn render_view_plan(nusc: &NuScenes, index: usize, view: &ViewPlan, opts: &RenderOptions) -> PipelineResult<RgbImage> {
    let s = nusc.samples.get(index).ok_or(PipelineError::SampleIndex { index, len: nusc.samples.len() })?;
    let font = FontRef::try_from_slice(dejavu::sans::bold())
        .map_err(|e| PipelineError::Config(format!("bundled font: {e}")))?;
    let mut images = Vec::with_capacity(view.rig.cameras.len());
    for cam in &view.rig.cameras {
        let frame = s.camera(cam.camera).ok_or(PipelineError::MissingCamera {
            sample: s.token.to_string(),
            camera: crate::CAMERAS[cam.camera],
        })?;
        let src = read_camera_image(&nusc.path(&frame.frame.filename), &frame.frame.token.to_string(), Some((frame.width, frame.height)))?;
        images.push(if cam.img_aug_params == ImageAugParams::identity(cam.src_size) { src } else { warp_rgb8(&src, &cam.img_aug, cam.image_size)? });
    }
    let tile_w = view.rig.cameras.iter().map(|c| c.image_size[0]).max().unwrap_or(1);
    let tile_h = view.rig.cameras.iter().map(|c| c.image_size[1]).max().unwrap_or(1);
    let bev_side = if opts.bev_size > 0 { opts.bev_size } else { 2 * tile_h };
    let (w, h) = (3 * tile_w + bev_side, (2 * tile_h).max(bev_side));
    let mut canvas = RgbImage::from_pixel(w, h, Rgb([20, 20, 20]));
    for (row, cams) in GRID.iter().enumerate() {
        for (col, &c) in cams.iter().enumerate() {
            let Some(k) = view.rig.cameras.iter().position(|cc| cc.camera == c) else { continue };
            let (ox, oy) = (col as u32 * tile_w, row as u32 * tile_h);
            let mut tile = images[k].clone();
            draw_camera_boxes(&mut tile, &view.rig.cameras[k], &view.boxes, &font, opts.font_px);
            blit(&mut canvas, &tile, ox, oy);
            draw_text(&mut canvas, &font, opts.font_px, ox as i64 + 4, oy as i64 + 3, crate::CAMERAS[c], [255, 255, 255]);
        }
    }
    let lidar = if opts.lidar {
        let m = view.rig.bev_aug_matrix;
        lidar_in_bev(nusc, &s.lidar)?.into_iter().map(|p| m.transform_point3(p)).collect()
    } else {
        Vec::new()
    };
    draw_bev_panel(&mut canvas, 3 * tile_w, 0, bev_side, opts, &view.boxes, &lidar, &view.rig, &font);
    Ok(canvas)
}

/// Renders sample `index` as it is in the dataset (see [`render_view_plan`]).
pub fn render_sample(nusc: &NuScenes, index: usize, opts: &RenderOptions) -> PipelineResult<RgbImage> {
    let view = identity_view(nusc, index)?;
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
/// cross, and the class name is written above the box.
fn draw_camera_boxes(img: &mut RgbImage8, cam: &CameraCalib, boxes: &[GtBox], font: &FontRef, px: f32) {
    const NEAR: f64 = 0.1;
    let m: DMat4 = cam.bev_to_image;
    for b in boxes {
        let corners = b.bev.to_nubox().corners();
        let q: Vec<DVec4> = corners.iter().map(|c| m * DVec4::new(c.x, c.y, c.z, 1.0)).collect();
        if !q.iter().any(|p| p.z > NEAR) {
            continue;
        }
        let color = class_color(b.class);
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
            if draw_line(img, pa, pc, color) {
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
        segment(q[0], q[2], img);
        segment(q[1], q[3], img);
        if let (true, Some(t)) = (drew, top) {
            draw_text_rgb8(img, font, px, t.x as i64, t.y as i64 - px as i64 - 2, b.class.name(), color);
        }
    }
}

/// Draws a 2-pixel line, clipped to the image; returns whether any pixel was drawn.
fn draw_line(img: &mut RgbImage8, a: DVec2, b: DVec2, color: [u8; 3]) -> bool {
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
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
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
    ox: u32,
    oy: u32,
    side: u32,
    opts: &RenderOptions,
    boxes: &[GtBox],
    lidar: &[DVec3],
    rig: &CameraRig,
    font: &FontRef,
) {
    let mut panel = RgbImage8::new(side, side);
    let scale = side as f64 / (2.0 * opts.bev_range);
    let c = side as f64 / 2.0;
    // x forward = up, y left = left.
    let to_px = |p: DVec2| DVec2::new(c - p.y * scale, c - p.x * scale);
    // Range rings every 10 m.
    let mut r = 10.0;
    while r <= opts.bev_range * 1.42 {
        let n = 180;
        for k in 0..n {
            let (a0, a1) = (k as f64 / n as f64 * std::f64::consts::TAU, (k + 1) as f64 / n as f64 * std::f64::consts::TAU);
            let p0 = to_px(DVec2::new(r * a0.cos(), r * a0.sin()));
            let p1 = to_px(DVec2::new(r * a1.cos(), r * a1.sin()));
            draw_thin_line(&mut panel, p0, p1, [60, 60, 60]);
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
        let color = class_color(b.class);
        let fp = b.bev.footprint();
        for k in 0..4 {
            draw_line(&mut panel, to_px(fp[k]), to_px(fp[(k + 1) % 4]), color);
        }
        // Heading: centre to the front edge's midpoint.
        let front = (fp[0] + fp[3]) / 2.0;
        draw_line(&mut panel, to_px(b.bev.center.truncate()), to_px(front), color);
    }
    for b in boxes {
        let p = to_px(b.bev.center.truncate());
        draw_text_rgb8(&mut panel, font, opts.font_px * 0.85, p.x as i64 + 5, p.y as i64 - 6, b.class.name(), class_color(b.class));
    }
    blit(canvas, &panel, ox, oy);
    draw_text(canvas, font, opts.font_px, ox as i64 + 4, oy as i64 + 3, "BEV (x up, y left)", [255, 255, 255]);
}

fn draw_thin_line(img: &mut RgbImage8, a: DVec2, b: DVec2, color: [u8; 3]) {
    let n = ((b - a).abs().max_element().ceil() as usize).max(1);
    for k in 0..=n {
        let p = a + (b - a) * (k as f64 / n as f64);
        if p.x >= 0.0 && p.y >= 0.0 && p.x < img.width as f64 && p.y < img.height as f64 {
            img.put(p.x as u32, p.y as u32, color);
        }
    }
}
