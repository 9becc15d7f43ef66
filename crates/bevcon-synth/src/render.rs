//! A z-buffered, perspective-correct, deferred triangle rasteriser with procedural textures,
//! flat Lambert shading, contact shadows, haze, sensor noise; it also keeps an object-id
//! buffer and per-object silhouette counts (for the visibility levels).

use crate::mesh::{Material, Pattern, Tri};
use crate::rng::{hash2, value_noise};
use crate::world::Lighting;
use glam::{Mat3, Vec3};

/// How a triangle is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Ground layers: drawn in order without a depth test (they are coplanar), depth written.
    Ground,
    /// Contact shadows: depth-tested against the ground, darken the light only.
    Shadow,
    /// Everything else.
    Solid,
}

/// A pinhole camera: world (scene frame) -> camera rotation and translation, intrinsics.
#[derive(Debug, Clone, Copy)]
pub struct View {
    /// Rotation world -> camera.
    pub rot: Mat3,
    /// Translation world -> camera (`p_cam = rot * p + trans`).
    pub trans: Vec3,
    /// fx, fy, cx, cy.
    pub k: [f32; 4],
    /// Image size.
    pub width: usize,
    /// Image size.
    pub height: usize,
}

/// The G-buffer of one camera.
pub struct Frame {
    /// Image size.
    pub width: usize,
    /// Image size.
    pub height: usize,
    /// Camera-frame depth (z), `f32::INFINITY` for sky.
    pub depth: Vec<f32>,
    /// Object id per pixel: 0 = scenery / sky, `i + 1` = annotated object `i`.
    pub ids: Vec<u32>,
    mat: Vec<u32>,
    uv: Vec<[f32; 2]>,
    light: Vec<f32>,
    stamp: Vec<u32>,
    /// Materials referenced by the buffer.
    pub mats: Vec<Material>,
    /// Per object id: pixels of its own silhouette (before occlusion).
    pub silhouette: Vec<u32>,
}

const NEAR: f32 = 0.05;

impl Frame {
    /// An empty frame for `n_objects` annotated objects.
    pub fn new(width: usize, height: usize, n_objects: usize) -> Frame {
        let n = width * height;
        Frame {
            width,
            height,
            depth: vec![f32::INFINITY; n],
            ids: vec![0; n],
            mat: vec![u32::MAX; n],
            uv: vec![[0.0; 2]; n],
            light: vec![1.0; n],
            stamp: vec![0; n],
            mats: Vec::new(),
            silhouette: vec![0; n_objects + 1],
        }
    }

    /// Registers materials, returns the base index to add to a mesh's material numbers.
    pub fn add_mats(&mut self, mats: &[Material]) -> u32 {
        let base = self.mats.len() as u32;
        self.mats.extend_from_slice(mats);
        base
    }

    /// Visible pixels per object id.
    pub fn visible_counts(&self) -> Vec<u32> {
        let mut v = vec![0u32; self.silhouette.len()];
        for &id in &self.ids {
            if id != 0 && (id as usize) < v.len() {
                v[id as usize] += 1;
            }
        }
        v
    }

    /// Draws triangles given in a mesh frame mapped to the world by (`m_rot`, `m_trans`).
    #[allow(clippy::too_many_arguments)]
    pub fn draw(&mut self, view: &View, light: &Lighting, tris: &[Tri], m_rot: Mat3, m_trans: Vec3, mat_base: u32, id: u32, mode: Mode) {
        let rot = view.rot * m_rot;
        let trans = view.rot * m_trans + view.trans;
        let sun = view.rot * Vec3::new(light.sun_dir.x as f32, light.sun_dir.y as f32, light.sun_dir.z as f32);
        for t in tris {
            let p = t.p.map(|v| rot * v + trans);
            if p[0].z < NEAR && p[1].z < NEAR && p[2].z < NEAR {
                continue;
            }
            // Flat shading with the normal facing the camera.
            let mut n = (p[1] - p[0]).cross(p[2] - p[0]);
            let nl = n.length();
            if nl < 1e-12 {
                continue;
            }
            n /= nl;
            if n.dot(p[0]) > 0.0 {
                n = -n;
            }
            let lam = n.dot(sun).max(0.0);
            let mat = mat_base + t.mat as u32;
            self.clip_and_raster(view, p, t.uv, mat, lam, id, mode);
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn clip_and_raster(&mut self, view: &View, p: [Vec3; 3], uv: [[f32; 2]; 3], mat: u32, lam: f32, id: u32, mode: Mode) {
        if p.iter().all(|v| v.z >= NEAR) {
            self.raster(view, p, uv, mat, lam, id, mode);
            return;
        }
        // Clip the polygon against z = NEAR.
        let mut poly: Vec<(Vec3, [f32; 2])> = Vec::with_capacity(4);
        for i in 0..3 {
            let (a, ua) = (p[i], uv[i]);
            let (b, ub) = (p[(i + 1) % 3], uv[(i + 1) % 3]);
            let ina = a.z >= NEAR;
            let inb = b.z >= NEAR;
            if ina {
                poly.push((a, ua));
            }
            if ina != inb {
                let t = (NEAR - a.z) / (b.z - a.z);
                poly.push((a + (b - a) * t, [ua[0] + (ub[0] - ua[0]) * t, ua[1] + (ub[1] - ua[1]) * t]));
            }
        }
        for i in 1..poly.len().saturating_sub(1) {
            self.raster(view, [poly[0].0, poly[i].0, poly[i + 1].0], [poly[0].1, poly[i].1, poly[i + 1].1], mat, lam, id, mode);
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn raster(&mut self, view: &View, p: [Vec3; 3], uv: [[f32; 2]; 3], mat: u32, lam: f32, id: u32, mode: Mode) {
        // Screen-space setup in f64: near-plane vertices project far outside the image, and
        // the edge functions' constant terms would lose precision in f32.
        let [fx, fy, cx, cy] = view.k.map(|v| v as f64);
        let s: [[f64; 2]; 3] = p.map(|v| [fx * v.x as f64 / v.z as f64 + cx, fy * v.y as f64 / v.z as f64 + cy]);
        let area = (s[1][0] - s[0][0]) * (s[2][1] - s[0][1]) - (s[1][1] - s[0][1]) * (s[2][0] - s[0][0]);
        if area.abs() < 1e-9 {
            return;
        }
        let (w, h) = (self.width as f64, self.height as f64);
        let minx = s[0][0].min(s[1][0]).min(s[2][0]).floor().max(0.0);
        let maxx = s[0][0].max(s[1][0]).max(s[2][0]).ceil().min(w);
        let miny = s[0][1].min(s[1][1]).min(s[2][1]).floor().max(0.0);
        let maxy = s[0][1].max(s[1][1]).max(s[2][1]).ceil().min(h);
        if minx >= maxx || miny >= maxy {
            return;
        }
        let inv_area = 1.0 / area;
        let iz = [1.0 / p[0].z, 1.0 / p[1].z, 1.0 / p[2].z];
        let uz = [uv[0][0] * iz[0], uv[1][0] * iz[1], uv[2][0] * iz[2]];
        let vz = [uv[0][1] * iz[0], uv[1][1] * iz[1], uv[2][1] * iz[2]];
        // Edge functions e_i(x, y) = A_i x + B_i y + C_i, for the edge opposite vertex i.
        let edge = |a: [f64; 2], b: [f64; 2]| -> (f64, f64, f64) {
            let aa = (a[1] - b[1]) * inv_area;
            let bb = (b[0] - a[0]) * inv_area;
            let cc = (a[0] * b[1] - a[1] * b[0]) * inv_area;
            (aa, bb, cc)
        };
        let e0 = edge(s[1], s[2]);
        let e1 = edge(s[2], s[0]);
        let e2 = edge(s[0], s[1]);
        let (x0, x1, y0, y1) = (minx as usize, maxx as usize, miny as usize, maxy as usize);
        let width = self.width;
        let obj = id != 0 && mode == Mode::Solid;
        for y in y0..y1 {
            let py = y as f64 + 0.5;
            let px0 = x0 as f64 + 0.5;
            let mut b0 = (e0.0 * px0 + e0.1 * py + e0.2) as f32;
            let mut b1 = (e1.0 * px0 + e1.1 * py + e1.2) as f32;
            let mut b2 = (e2.0 * px0 + e2.1 * py + e2.2) as f32;
            let (d0, d1, d2) = (e0.0 as f32, e1.0 as f32, e2.0 as f32);
            let row = y * width;
            for x in x0..x1 {
                if b0 >= 0.0 && b1 >= 0.0 && b2 >= 0.0 {
                    let i = row + x;
                    let izp = b0 * iz[0] + b1 * iz[1] + b2 * iz[2];
                    let z = 1.0 / izp;
                    if obj && self.stamp[i] != id {
                        self.stamp[i] = id;
                        if let Some(c) = self.silhouette.get_mut(id as usize) {
                            *c += 1;
                        }
                    }
                    match mode {
                        Mode::Ground => {
                            self.depth[i] = z;
                            self.ids[i] = 0;
                            self.mat[i] = mat;
                            self.uv[i] = [(b0 * uz[0] + b1 * uz[1] + b2 * uz[2]) * z, (b0 * vz[0] + b1 * vz[1] + b2 * vz[2]) * z];
                            self.light[i] = lam;
                        }
                        Mode::Shadow => {
                            if z < self.depth[i] + 0.05 * z.max(1.0) && self.ids[i] == 0 {
                                self.light[i] = -(self.light[i].abs() * 0.45) - 1e-3;
                            }
                        }
                        Mode::Solid => {
                            if z < self.depth[i] {
                                self.depth[i] = z;
                                self.ids[i] = id;
                                self.mat[i] = mat;
                                self.uv[i] = [(b0 * uz[0] + b1 * uz[1] + b2 * uz[2]) * z, (b0 * vz[0] + b1 * vz[1] + b2 * vz[2]) * z];
                                self.light[i] = lam;
                            }
                        }
                    }
                }
                b0 += d0;
                b1 += d1;
                b2 += d2;
            }
        }
    }

    /// Shades the G-buffer into 8-bit RGB with sky, haze and sensor noise.
    pub fn shade(&self, view: &View, light: &Lighting, noise_salt: u32) -> Vec<u8> {
        let mut out = vec![0u8; self.width * self.height * 3];
        // Display gamma through a lookup table (linear 0..1 in 4096 steps).
        let lut: Vec<u8> = (0..4096).map(|i| ((i as f32 / 4095.0).powf(1.0 / 1.25) * 255.0 + 0.5) as u8).collect();
        let [_, fy, _, cy] = view.k;
        // Camera up in the camera frame (for the sky gradient): the world z axis.
        let up = view.rot * Vec3::Z;
        for y in 0..self.height {
            for x in 0..self.width {
                let i = y * self.width + x;
                let m = self.mat[i];
                let mut c = if m == u32::MAX || !self.depth[i].is_finite() {
                    let dir = Vec3::new((x as f32 + 0.5 - view.k[2]) / view.k[0], (y as f32 + 0.5 - cy) / fy, 1.0).normalize();
                    let el = dir.dot(up).clamp(-1.0, 1.0).max(0.0);
                    let t = el.sqrt();
                    let cloud = value_noise(x as f32 * 0.02, y as f32 * 0.05, noise_salt ^ 0x55) * if light.night { 0.01 } else { 0.08 };
                    std::array::from_fn(|k| light.sky_horizon[k] + (light.sky_zenith[k] - light.sky_horizon[k]) * t + cloud)
                } else {
                    let mat = &self.mats[m as usize];
                    let uv = self.uv[i];
                    let (alb, emissive) = albedo(mat, uv[0], uv[1]);
                    let alb = if light.rain && is_ground(mat) {
                        // Wet ground: darker, with a faint sky reflection.
                        std::array::from_fn(|k| alb[k] * 0.62 + light.sky_horizon[k] * 0.12)
                    } else {
                        alb
                    };
                    let l = self.light[i];
                    let shadowed = l < 0.0;
                    let lam = l.abs();
                    let mut c = [0.0f32; 3];
                    for k in 0..3 {
                        let lit = if emissive {
                            1.0
                        } else if shadowed {
                            light.ambient[k] * 0.55
                        } else {
                            light.ambient[k] + light.sun[k] * lam * 1.1
                        };
                        c[k] = alb[k] * lit;
                    }
                    let f = 1.0 - (-self.depth[i] / light.haze_dist).exp();
                    for (ck, hk) in c.iter_mut().zip(light.haze) {
                        *ck += (hk - *ck) * f;
                    }
                    c
                };
                let mut nz = (hash2(x as i32, y as i32, noise_salt) - 0.5) * 0.03;
                if light.rain && hash2(x as i32, (y / 7) as i32, noise_salt ^ 0x7a1) > 0.996 {
                    nz += 0.1; // a rain streak
                }
                for k in 0..3 {
                    c[k] = (c[k] + nz).clamp(0.0, 1.0);
                    out[i * 3 + k] = lut[(c[k] * 4095.0) as usize];
                }
            }
        }
        out
    }
}

/// Whether a material is part of the ground (road, sidewalk, crossing, grass).
fn is_ground(m: &Material) -> bool {
    matches!(m.pattern, Pattern::Road { .. } | Pattern::Asphalt | Pattern::Sidewalk | Pattern::Crosswalk | Pattern::Grass)
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

fn scale(a: [f32; 3], s: f32) -> [f32; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

fn fract(x: f32) -> f32 {
    x - x.floor()
}

/// The albedo of a material at `(u, v)` and whether it is emissive.
pub fn albedo(m: &Material, u: f32, v: f32) -> ([f32; 3], bool) {
    let salt = m.salt;
    match m.pattern {
        Pattern::Solid => (scale(m.c0, 0.94 + 0.12 * value_noise(u * 3.0, v * 3.0, salt)), false),
        Pattern::Paint => {
            let low = if v < 0.45 { 0.8 } else { 1.0 };
            (scale(m.c0, low * (0.96 + 0.06 * value_noise(u * 2.0, v * 2.0, salt))), false)
        }
        Pattern::Glass => {
            let t = fract(v * 0.9).clamp(0.0, 1.0);
            (mix(m.c0, m.c1, 0.15 + 0.3 * t * value_noise(u * 0.7, v, salt)), false)
        }
        Pattern::Rubber => (m.c0, false),
        Pattern::Lamp => (m.c0, true),
        Pattern::Asphalt => (asphalt(u, v, salt), false),
        Pattern::Road { lanes, lane_w, bike_w, parking_w, yellow } => {
            let base = asphalt(u, v, salt);
            let d = v.abs();
            let lanes_w = lanes as f32 * lane_w;
            let white = [0.85, 0.85, 0.82];
            let line = 0.075;
            // Centre line.
            if lanes >= 1 && d < line * if yellow { 2.5 } else { 1.0 } {
                if yellow {
                    if d > line * 0.5 {
                        return ([0.85, 0.7, 0.15], false);
                    }
                } else if fract(u / 9.0) < 0.4 {
                    return (white, false);
                }
            }
            for k in 1..lanes {
                if (d - k as f32 * lane_w).abs() < line && fract(u / 9.0) < 0.33 {
                    return (white, false);
                }
            }
            if (d - lanes_w).abs() < line * 1.3 && (bike_w > 0.0 || parking_w > 0.0) {
                return (white, false);
            }
            if bike_w > 0.0 && d > lanes_w && d < lanes_w + bike_w {
                return (mix(base, [0.25, 0.45, 0.28], 0.35), false);
            }
            if parking_w > 0.0 && d > lanes_w + bike_w && d < lanes_w + bike_w + parking_w {
                if fract(u / 6.5) < 0.02 {
                    return (white, false);
                }
                return (scale(base, 1.05), false);
            }
            (base, false)
        }
        Pattern::Sidewalk => {
            let tile = value_noise(u.floor() * 7.0, v.floor() * 3.0, salt) * 0.06;
            let grout = fract(u) < 0.03 || fract(v) < 0.03;
            let curb = v < 0.22;
            let c = if curb { [0.72, 0.71, 0.68] } else { scale(m.c0, 0.95 + tile) };
            (if grout && !curb { scale(c, 0.8) } else { c }, false)
        }
        Pattern::Grass => {
            let n = value_noise(u * 0.4, v * 0.4, salt) * 0.6 + value_noise(u * 3.0, v * 3.0, salt ^ 9) * 0.4;
            (mix(m.c0, m.c1, n), false)
        }
        Pattern::Crosswalk => {
            if fract(u / 1.0) < 0.5 {
                ([0.86, 0.86, 0.84], false)
            } else {
                (asphalt(u, v, salt), false)
            }
        }
        Pattern::Facade { storey, bay } => {
            let fu = fract(u / bay);
            let fv = fract(v / storey);
            let ground_floor = v < storey;
            let win = if ground_floor { fu > 0.08 && fu < 0.92 && fv > 0.05 && fv < 0.75 } else { fu > 0.22 && fu < 0.78 && fv > 0.3 && fv < 0.8 };
            if win {
                // One random shade per window (some curtains / lit rooms).
                let cell = hash2((u / bay).floor() as i32, (v / storey).floor() as i32, salt);
                if cell > 0.85 {
                    // A lit room: emissive, so it glows at night.
                    return (mix(m.c1, [0.8, 0.72, 0.5], 0.6), true);
                }
                (scale(m.c1, 0.8 + 0.35 * cell + 0.08 * fv), false)
            } else {
                (scale(m.c0, 0.92 + 0.1 * value_noise(u * 0.8, v * 0.8, salt)), false)
            }
        }
        Pattern::Ribs => {
            let r = fract(u / 0.6) < 0.15;
            (if r { m.c1 } else { scale(m.c0, 0.95 + 0.08 * value_noise(u, v, salt)) }, false)
        }
        Pattern::ConeBands { h } => {
            let t = v / h.max(0.1);
            let band = (0.42..0.56).contains(&t) || (0.7..0.8).contains(&t);
            (if band { m.c1 } else { m.c0 }, false)
        }
        Pattern::Stripes { period } => {
            let s = fract(u / period) < 0.5;
            (if s { m.c0 } else { m.c1 }, false)
        }
        Pattern::Diagonal => {
            let s = fract((u + v) / 0.35) < 0.5;
            (if s { m.c0 } else { m.c1 }, false)
        }
        Pattern::BusSide { lo, hi } => {
            if v > lo && v < hi {
                if fract(u / 1.4) < 0.08 {
                    (scale(m.c0, 0.8), false)
                } else {
                    (mix(m.c1, [0.5, 0.55, 0.6], 0.2 * value_noise(u * 0.5, v, salt)), false)
                }
            } else if v > hi + 0.05 || v < lo - 0.25 {
                (m.c0, false)
            } else {
                ([0.9, 0.9, 0.9], false)
            }
        }
        Pattern::Foliage => {
            let n = value_noise(u * 2.5, v * 2.5, salt) * 0.7 + value_noise(u * 7.0, v * 7.0, salt ^ 3) * 0.3;
            (mix(m.c1, m.c0, n), false)
        }
        Pattern::Vest => {
            let band = fract(v / 0.25) < 0.18;
            (if band { m.c1 } else { m.c0 }, false)
        }
    }
}

fn asphalt(u: f32, v: f32, salt: u32) -> [f32; 3] {
    let n = value_noise(u * 0.15, v * 0.15, salt) * 0.5 + value_noise(u * 4.0, v * 4.0, salt ^ 1) * 0.5;
    let g = 0.27 + 0.07 * n;
    [g, g, g * 1.03]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Mesh;
    use glam::DVec3;

    fn light() -> Lighting {
        Lighting { sun_dir: DVec3::Z, sun: [0.5; 3], ambient: [0.5; 3], sky_horizon: [0.8; 3], sky_zenith: [0.4; 3], haze: [0.7; 3], haze_dist: 300.0, night: false, rain: false }
    }

    fn view() -> View {
        View { rot: Mat3::IDENTITY, trans: Vec3::ZERO, k: [50.0, 50.0, 50.0, 50.0], width: 100, height: 100 }
    }

    #[test]
    fn a_square_covers_its_projection_and_the_nearer_one_wins() {
        let mut m = Mesh::default();
        let red = m.mat(Material::solid([1.0, 0.0, 0.0]));
        // A 2 x 2 m square 10 m ahead covers 10 x 10 px at f = 50, centred.
        m.cuboid(Vec3::new(-1.0, -1.0, 10.0), Vec3::new(1.0, 1.0, 10.2), [red; 6], 0.5);
        let mut near = Mesh::default();
        let blue = near.mat(Material::solid([0.0, 0.0, 1.0]));
        near.cuboid(Vec3::new(0.01, -0.24, 5.0), Vec3::new(0.51, 0.26, 5.1), [blue; 6], 0.5);
        let mut f = Frame::new(100, 100, 2);
        let b = f.add_mats(&m.mats);
        f.draw(&view(), &light(), &m.tris, Mat3::IDENTITY, Vec3::ZERO, b, 1, Mode::Solid);
        let b2 = f.add_mats(&near.mats);
        f.draw(&view(), &light(), &near.tris, Mat3::IDENTITY, Vec3::ZERO, b2, 2, Mode::Solid);
        let vis = f.visible_counts();
        assert_eq!(f.silhouette[1], 100, "10 x 10 px silhouette");
        assert_eq!(f.silhouette[2], 25, "5 x 5 px silhouette");
        assert_eq!(vis[2], 25);
        assert_eq!(vis[1], 75, "the nearer square hides 25 px of the far one");
        assert_eq!(f.ids[50 * 100 + 52], 2);
        assert_eq!(f.ids[50 * 100 + 47], 1);
        assert_eq!(f.ids[10 * 100 + 10], 0);
        let rgb = f.shade(&view(), &light(), 0);
        let p = 3 * (50 * 100 + 47);
        assert!(rgb[p] > 100 && rgb[p] > 5 * rgb[p + 2] && rgb[p] > 5 * rgb[p + 1], "far square is red: {:?}", &rgb[p..p + 3]);
    }

    #[test]
    fn triangles_crossing_the_near_plane_are_clipped_not_dropped() {
        let mut m = Mesh::default();
        let g = m.mat(Material::solid([0.2, 0.6, 0.2]));
        // A ground plane 1.5 m below the camera (camera y is down), reaching behind it.
        m.cuboid(Vec3::new(-50.0, 1.5, -20.0), Vec3::new(50.0, 1.5, 100.0), [g; 6], 0.3);
        let mut f = Frame::new(100, 100, 0);
        let b = f.add_mats(&m.mats);
        f.draw(&view(), &light(), &m.tris, Mat3::IDENTITY, Vec3::ZERO, b, 0, Mode::Ground);
        // Everything below the horizon row (cy = 50) is ground, nothing above.
        assert!(f.depth[99 * 100 + 50].is_finite() && f.depth[99 * 100 + 50] < 3.0);
        assert!(f.depth[60 * 100 + 3].is_finite());
        assert!(!f.depth[40 * 100 + 50].is_finite());
    }
}
