//! A simulated 32-beam spinning lidar (HDL-32E-like: 32 beams from -30.67 to +10.67 deg,
//! 1,084 azimuth steps per turn, 70 m range, ~3% dropout, ±1 cm uniform range noise) ray-cast
//! against the ground plane and the lidar part boxes of every object and piece of scenery,
//! and the cheap analytic estimate that `--tables-only` uses instead.

use crate::mesh::Part;
use crate::rng::{hash, mix64, unit};
use glam::{DVec2, DVec3};

/// Number of beams.
pub const BEAMS: usize = 32;
/// Azimuth steps per revolution.
pub const AZIMUTH_STEPS: usize = 1084;
/// Maximum range, metres.
pub const MAX_RANGE: f64 = 70.0;
/// Lowest beam elevation, degrees.
pub const ELEV_MIN_DEG: f64 = -30.67;
/// Highest beam elevation, degrees.
pub const ELEV_MAX_DEG: f64 = 10.67;

/// Elevation of beam `b`, radians.
pub fn beam_elevation(b: usize) -> f64 {
    (ELEV_MIN_DEG + (ELEV_MAX_DEG - ELEV_MIN_DEG) * b as f64 / (BEAMS - 1) as f64).to_radians()
}

/// An obstacle for the lidar: parts (object frame) and its pose on the ground (scene frame).
#[derive(Debug, Clone)]
pub struct Obstacle<'a> {
    /// Ground position of the object frame origin.
    pub pos: DVec2,
    /// Yaw of the object frame.
    pub yaw: f64,
    /// Parts in the object frame.
    pub parts: &'a [Part],
    /// Bounding radius (xy) around `pos`.
    pub radius: f64,
}

/// The lidar pose in the scene frame: origin and rotation (lidar -> scene).
#[derive(Debug, Clone, Copy)]
pub struct LidarPose {
    /// Origin.
    pub origin: DVec3,
    /// Rotation matrix lidar -> scene.
    pub rot: glam::DMat3,
}

/// Casts a full revolution; returns points `[x, y, z, intensity, ring]` in the lidar frame.
pub fn scan(pose: &LidarPose, obstacles: &[Obstacle], seed: u64) -> Vec<[f32; 5]> {
    // Azimuth binning (1 deg bins in the scene frame around the lidar origin).
    const NB: usize = 360;
    let mut bins: Vec<Vec<u32>> = vec![Vec::new(); NB];
    let o2 = pose.origin.truncate();
    for (i, ob) in obstacles.iter().enumerate() {
        let d = ob.pos - o2;
        let dist = d.length();
        if dist - ob.radius > MAX_RANGE {
            continue;
        }
        if dist <= ob.radius + 0.5 {
            for b in bins.iter_mut() {
                b.push(i as u32);
            }
            continue;
        }
        let c = d.y.atan2(d.x).to_degrees();
        let half = (ob.radius / dist).clamp(-1.0, 1.0).asin().to_degrees() + 1.0;
        let lo = (c - half).floor() as i64;
        let hi = (c + half).ceil() as i64;
        for a in lo..=hi {
            bins[a.rem_euclid(NB as i64) as usize].push(i as u32);
        }
    }
    // Per obstacle: the lidar origin in its frame and its yaw's sine / cosine.
    let local: Vec<(DVec3, f64, f64)> = obstacles
        .iter()
        .map(|ob| {
            let (s, c) = ob.yaw.sin_cos();
            let rel = pose.origin - DVec3::new(ob.pos.x, ob.pos.y, 0.0);
            (DVec3::new(c * rel.x + s * rel.y, -s * rel.x + c * rel.y, rel.z), s, c)
        })
        .collect();
    let mut pts = Vec::with_capacity(BEAMS * AZIMUTH_STEPS / 2);
    let elev: Vec<(f64, f64)> = (0..BEAMS).map(|b| {
        let e = beam_elevation(b);
        (e.cos(), e.sin())
    }).collect();
    for a in 0..AZIMUTH_STEPS {
        let az = a as f64 / AZIMUTH_STEPS as f64 * std::f64::consts::TAU;
        let (saz, caz) = az.sin_cos();
        for (b, &(ce, se)) in elev.iter().enumerate() {
            let h = hash(seed, &[a as u64, b as u64]);
            if unit(h) < 0.03 {
                continue;
            }
            let dl = DVec3::new(ce * caz, ce * saz, se);
            let d = pose.rot * dl;
            let mut best = MAX_RANGE;
            let mut refl = -1.0f64;
            let mut normal_cos = 1.0;
            if d.z < -1e-6 {
                let t = -pose.origin.z / d.z;
                if t < best {
                    best = t;
                    refl = 0.25;
                    normal_cos = -d.z;
                }
            }
            let ang = d.y.atan2(d.x).to_degrees();
            let bin = (ang.floor() as i64).rem_euclid(NB as i64) as usize;
            for &oi in &bins[bin] {
                let ob = &obstacles[oi as usize];
                let (o, s, c) = local[oi as usize];
                let dd = DVec3::new(c * d.x + s * d.y, -s * d.x + c * d.y, d.z);
                for p in ob.parts {
                    if let Some((t, axis)) = slab(o, dd, p) {
                        if t < best {
                            best = t;
                            refl = p.reflect as f64;
                            normal_cos = dd[axis].abs();
                        }
                    }
                }
            }
            if refl < 0.0 {
                continue;
            }
            // Independent uniforms from the ray's hash (unit() reads the top bits).
            let noise = (unit(mix64(h ^ 0x9e37_79b9)) as f64 - 0.5) * 0.02;
            let r = best + noise;
            let p = dl * r;
            let inten = (refl * (0.35 + 0.65 * normal_cos) * 255.0 * (1.0 - 0.3 * (r / MAX_RANGE))
                + (unit(mix64(h ^ 0x7f4a_7c15)) as f64 - 0.5) * 6.0)
                .clamp(0.0, 255.0);
            pts.push([p.x as f32, p.y as f32, p.z as f32, inten.round() as f32, b as f32]);
        }
    }
    pts
}

/// Ray / axis-aligned box intersection (entry distance > 0.3 m and the axis of the entry face).
fn slab(o: DVec3, d: DVec3, p: &Part) -> Option<(f64, usize)> {
    let mut t0 = 0.3f64;
    let mut t1 = MAX_RANGE;
    let mut axis = 2;
    let mn = [p.min.x as f64, p.min.y as f64, p.min.z as f64];
    let mx = [p.max.x as f64, p.max.y as f64, p.max.z as f64];
    for a in 0..3 {
        if d[a].abs() < 1e-12 {
            if o[a] < mn[a] || o[a] > mx[a] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[a];
        let mut ta = (mn[a] - o[a]) * inv;
        let mut tb = (mx[a] - o[a]) * inv;
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        if ta > t0 {
            t0 = ta;
            axis = a;
        }
        t1 = t1.min(tb);
        if t0 > t1 {
            return None;
        }
    }
    Some((t0, axis))
}

/// The cheap estimate used by `--tables-only`: an analytic point count and a visible fraction
/// for one box, from the lidar origin (scene frame).
///
/// * visible fraction: of 9 points of the box (centre, and the 8 points halfway between the
///   centre and each corner), the fraction whose line of sight from the lidar is not blocked by
///   another obstacle's bounding box (`blockers`: centre, half extents `[l/2, w/2, h]`, yaw);
/// * points: beams whose elevation crosses the box's height range at its near distance, times
///   azimuth steps across its apparent width, times a fill factor of 0.7, times the visible
///   fraction, rounded stochastically with `u` in [0, 1) (floor(x + u)), so that small far
///   boxes sometimes get no point; 0 beyond the 70 m range.
#[allow(clippy::too_many_arguments)]
pub fn estimate(origin: DVec3, center: DVec3, wlh: DVec3, yaw: f64, blockers: &[(DVec3, DVec3, f64)], self_index: usize, u: f64) -> (i64, f64) {
    let (s, c) = yaw.sin_cos();
    let hl = wlh.y / 2.0;
    let hw = wlh.x / 2.0;
    let hh = wlh.z / 2.0;
    let mut probes = vec![center];
    for sx in [-1.0, 1.0] {
        for sy in [-1.0, 1.0] {
            for sz in [-1.0, 1.0] {
                let lx = sx * hl * 0.5;
                let ly = sy * hw * 0.5;
                probes.push(center + DVec3::new(c * lx - s * ly, s * lx + c * ly, sz * hh * 0.5));
            }
        }
    }
    let mut clear = 0usize;
    for p in &probes {
        let d = *p - origin;
        let len = d.length();
        if len < 1e-6 {
            clear += 1;
            continue;
        }
        let dir = d / len;
        let blocked = blockers.iter().enumerate().any(|(i, (bc, half, byaw))| {
            if i == self_index {
                return false;
            }
            let (bs, bcn) = byaw.sin_cos();
            let rel = origin - DVec3::new(bc.x, bc.y, 0.0);
            let o = DVec3::new(bcn * rel.x + bs * rel.y, -bs * rel.x + bcn * rel.y, rel.z);
            let dd = DVec3::new(bcn * dir.x + bs * dir.y, -bs * dir.x + bcn * dir.y, dir.z);
            let part = Part {
                min: glam::Vec3::new(-half.x as f32, -half.y as f32, 0.0),
                max: glam::Vec3::new(half.x as f32, half.y as f32, half.z as f32),
                reflect: 0.0,
            };
            matches!(slab(o, dd, &part), Some((t, _)) if t < len - 0.2)
        });
        if !blocked {
            clear += 1;
        }
    }
    let vis = clear as f64 / probes.len() as f64;
    let dxy = (center - origin).truncate();
    let dist = dxy.length();
    if dist > MAX_RANGE {
        return (0, vis);
    }
    let near = (dist - hl.max(hw) * 0.5).max(0.5);
    let bottom = (center.z - hh - origin.z).atan2(near);
    let top = (center.z + hh - origin.z).atan2(near);
    let beams = (0..BEAMS).filter(|&b| {
        let e = beam_elevation(b);
        e >= bottom && e <= top
    }).count() as f64;
    // Apparent width: footprint extent perpendicular to the line of sight.
    let los = dxy / dist.max(1e-6);
    let perp = DVec2::new(-los.y, los.x);
    let ax = DVec2::new(c, s);
    let ay = DVec2::new(-s, c);
    let width = 2.0 * (hl * ax.dot(perp).abs() + hw * ay.dot(perp).abs());
    let steps = width / dist.max(0.5) / (std::f64::consts::TAU / AZIMUTH_STEPS as f64);
    let n = (beams * steps * 0.7 * 0.97 * vis + u).floor() as i64;
    (n, vis)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DMat3, Vec3};

    #[test]
    fn flat_ground_returns_lie_on_the_ground_at_beam_ranges() {
        let pose = LidarPose { origin: DVec3::new(0.0, 0.0, 1.84), rot: DMat3::IDENTITY };
        let pts = scan(&pose, &[], 1);
        // 23 downward beams hit the ground within range (3 % dropout).
        let down = (0..BEAMS).filter(|&b| beam_elevation(b) < 0.0 && 1.84 / (-beam_elevation(b)).tan() < MAX_RANGE).count();
        let expect = down * AZIMUTH_STEPS;
        assert!(pts.len() as f64 > 0.95 * expect as f64 && pts.len() <= expect, "{} points, {expect} rays", pts.len());
        for p in &pts {
            assert!((p[2] as f64 + 1.84).abs() < 0.03, "ground point at z {}", p[2]);
            assert!(p[4] < down as f32);
        }
    }

    #[test]
    fn a_box_in_front_shadows_the_ground_behind_it() {
        let parts = [Part { min: Vec3::new(-2.0, -1.0, 0.0), max: Vec3::new(2.0, 1.0, 1.5), reflect: 0.6 }];
        let ob = Obstacle { pos: DVec2::new(10.0, 0.0), yaw: 0.0, parts: &parts, radius: 2.3 };
        let pose = LidarPose { origin: DVec3::new(0.0, 0.0, 1.84), rot: DMat3::IDENTITY };
        let pts = scan(&pose, &[ob], 2);
        let on_box = pts.iter().filter(|p| (p[0] - 8.0).abs() < 0.05 && p[1].abs() <= 1.0).count();
        assert!(on_box > 20, "{on_box} points on the box's near face");
        let behind = pts.iter().filter(|p| p[0] > 12.5 && p[0] < 20.0 && p[1].abs() < 0.5).count();
        assert_eq!(behind, 0, "ground behind the box is in its shadow");
    }

    #[test]
    fn estimate_is_zero_out_of_range_and_falls_with_occlusion() {
        let o = DVec3::new(0.0, 0.0, 1.84);
        let car = DVec3::new(1.95, 4.6, 1.73);
        let (n_near, v_near) = estimate(o, DVec3::new(10.0, 0.0, 0.84), car, 0.0, &[], usize::MAX, 0.0);
        let (n_far, _) = estimate(o, DVec3::new(40.0, 0.0, 0.84), car, 0.0, &[], usize::MAX, 0.0);
        let (n_out, _) = estimate(o, DVec3::new(80.0, 0.0, 0.84), car, 0.0, &[], usize::MAX, 0.0);
        assert!(n_near > n_far && n_far > 0 && n_out == 0, "{n_near} {n_far} {n_out}");
        assert_eq!(v_near, 1.0);
        let wall = [(DVec3::new(5.0, 0.0, 0.0), DVec3::new(0.5, 5.0, 3.0), 0.0)];
        let (n_hidden, v_hidden) = estimate(o, DVec3::new(10.0, 0.0, 0.84), car, 0.0, &wall, usize::MAX, 0.0);
        assert_eq!((n_hidden, v_hidden), (0, 0.0));
    }
}
