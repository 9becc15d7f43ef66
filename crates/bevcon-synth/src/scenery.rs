//! Per-scene static geometry: the ground layers (grass, roads with markings, junction boxes,
//! sidewalks, crosswalks) and the scenery meshes (buildings, trees, lamps, traffic lights),
//! chunked with bounding spheres for culling.

use crate::mesh::{Material, Mesh, Pattern, Tri};
use crate::world::{Prop, Scene};
use glam::{DVec2, Vec3};

/// A chunk of world-space triangles with a bounding sphere.
#[derive(Debug, Clone)]
pub struct Chunk {
    /// Triangles (scene frame), materials index into [`Scenery::mats`].
    pub tris: Vec<Tri>,
    /// Bounding sphere centre.
    pub center: Vec3,
    /// Bounding sphere radius.
    pub radius: f32,
}

/// A placed scenery mesh.
#[derive(Debug, Clone)]
pub struct PlacedProp {
    /// The mesh in the prop frame.
    pub mesh: Mesh,
    /// Ground position.
    pub pos: DVec2,
    /// Yaw.
    pub yaw: f64,
    /// Bounding radius (3D) around (pos, h/2).
    pub radius: f64,
    /// Height.
    pub height: f64,
}

/// The static geometry of a scene.
#[derive(Debug, Clone)]
pub struct Scenery {
    /// Ground materials.
    pub mats: Vec<Material>,
    /// Ground chunks in drawing order.
    pub ground: Vec<Chunk>,
    /// Scenery meshes.
    pub props: Vec<PlacedProp>,
}

struct GroundBuilder {
    mats: Vec<Material>,
    chunks: Vec<Chunk>,
}

impl GroundBuilder {
    fn mat(&mut self, m: Material) -> u16 {
        self.mats.push(m);
        (self.mats.len() - 1) as u16
    }
    /// A quad strip chunk from corner points (scene frame, z = 0) and their uvs.
    fn quad(&mut self, p: [DVec2; 4], uv: [[f32; 2]; 4], mat: u16) {
        let v = p.map(|q| Vec3::new(q.x as f32, q.y as f32, 0.0));
        let tris = vec![
            Tri { p: [v[0], v[1], v[2]], uv: [uv[0], uv[1], uv[2]], mat },
            Tri { p: [v[0], v[2], v[3]], uv: [uv[0], uv[2], uv[3]], mat },
        ];
        let c = (v[0] + v[1] + v[2] + v[3]) / 4.0;
        let r = v.iter().map(|q| (*q - c).length()).fold(0.0, f32::max);
        self.chunks.push(Chunk { tris, center: c, radius: r });
    }
}

/// Builds the static geometry of a scene.
pub fn build(scene: &Scene) -> Scenery {
    let mut g = GroundBuilder { mats: Vec::new(), chunks: Vec::new() };
    let road = scene.road;
    let hw = road.half_width();
    let salt = scene.salt;
    let route = &scene.route;
    let (s_lo, s_hi) = scene.s_range;
    // Grass / earth under everything.
    let grass = g.mat(Material::new(Pattern::Grass, [0.36, 0.42, 0.22], [0.45, 0.4, 0.3], salt));
    let (c0, _) = route.pose((s_lo + s_hi) / 2.0);
    let ext = ((s_hi - s_lo) / 2.0 + 250.0).max(400.0);
    let tile = 100.0;
    let n = (2.0 * ext / tile).ceil() as i32;
    for i in 0..n {
        for j in 0..n {
            let x0 = c0.x - ext + i as f64 * tile;
            let y0 = c0.y - ext + j as f64 * tile;
            let p = [DVec2::new(x0, y0), DVec2::new(x0 + tile, y0), DVec2::new(x0 + tile, y0 + tile), DVec2::new(x0, y0 + tile)];
            g.quad(p, p.map(|q| [q.x as f32, q.y as f32]), grass);
        }
    }
    let side_mat = g.mat(Material::new(Pattern::Sidewalk, [0.62, 0.6, 0.57], [0.5, 0.5, 0.5], salt ^ 2));
    let road_mat = g.mat(Material::new(
        Pattern::Road { lanes: road.lanes as u8, lane_w: road.lane_w as f32, bike_w: road.bike_w as f32, parking_w: road.parking_w as f32, yellow: !road.left_hand },
        [0.3, 0.3, 0.3],
        [0.3, 0.3, 0.3],
        salt ^ 1,
    ));
    // Crossing roads (drawn first; the main road and the junction box go over them).
    for x in &scene.intersections {
        let (c, h) = route.pose(x.s);
        let dir = DVec2::new(-h.sin(), h.cos());
        let along = DVec2::new(h.cos(), h.sin());
        let xmat = g.mat(Material::new(
            Pattern::Road { lanes: x.lanes as u8, lane_w: 3.4, bike_w: 0.0, parking_w: (x.half_width - x.lanes as f64 * 3.4) as f32, yellow: !road.left_hand },
            [0.3, 0.3, 0.3],
            [0.3, 0.3, 0.3],
            salt ^ 11,
        ));
        let step = 20.0;
        let mut u = -160.0;
        while u < 160.0 {
            let a = c + dir * u;
            let b = c + dir * (u + step);
            let q = |p: DVec2, lat: f64| p + along * lat;
            g.quad([q(a, -x.half_width), q(b, -x.half_width), q(b, x.half_width), q(a, x.half_width)], [[u as f32, -x.half_width as f32], [(u + step) as f32, -x.half_width as f32], [(u + step) as f32, x.half_width as f32], [u as f32, x.half_width as f32]], xmat);
            for sgn in [1.0, -1.0] {
                let (l0, l1) = (sgn * x.half_width, sgn * (x.half_width + road.sidewalk_w));
                g.quad([q(a, l0), q(b, l0), q(b, l1), q(a, l1)], [[u as f32, 0.0], [(u + step) as f32, 0.0], [(u + step) as f32, road.sidewalk_w as f32], [u as f32, road.sidewalk_w as f32]], side_mat);
            }
            u += step;
        }
    }
    // Main road and its sidewalks.
    let mut s = s_lo;
    while s < s_hi {
        let k = route.curvature(s).abs();
        let step = if k > 0.0 { 3.0 } else { 12.0 };
        let s1 = (s + step).min(s_hi);
        let p = |ss: f64, d: f64| route.point(ss, d);
        g.quad([p(s, -hw), p(s1, -hw), p(s1, hw), p(s, hw)], [[s as f32, -hw as f32], [s1 as f32, -hw as f32], [s1 as f32, hw as f32], [s as f32, hw as f32]], road_mat);
        for sgn in [1.0, -1.0] {
            let in_x = scene.intersections.iter().any(|x| s1 > x.s - x.half_width && s < x.s + x.half_width);
            if in_x {
                continue;
            }
            let (d0, d1) = (sgn * hw, sgn * (hw + road.sidewalk_w));
            g.quad([p(s, d0), p(s1, d0), p(s1, d1), p(s, d1)], [[s as f32, 0.0], [s1 as f32, 0.0], [s1 as f32, road.sidewalk_w as f32], [s as f32, road.sidewalk_w as f32]], side_mat);
        }
        s = s1;
    }
    // Junction boxes and crosswalks.
    let asphalt = g.mat(Material::new(Pattern::Asphalt, [0.3, 0.3, 0.3], [0.3, 0.3, 0.3], salt ^ 1));
    let zebra = g.mat(Material::new(Pattern::Crosswalk, [0.9, 0.9, 0.9], [0.3, 0.3, 0.3], salt ^ 1));
    for x in &scene.intersections {
        let p = |ss: f64, d: f64| route.point(ss, d);
        let (a, b) = (x.s - x.half_width, x.s + x.half_width);
        g.quad([p(a, -hw), p(b, -hw), p(b, hw), p(a, hw)], [[a as f32, -hw as f32], [b as f32, -hw as f32], [b as f32, hw as f32], [a as f32, hw as f32]], asphalt);
    }
    for &(a, b) in &scene.crosswalks {
        let p = |ss: f64, d: f64| route.point(ss, d);
        // Stripes run along the road: u = lateral offset.
        g.quad([p(a, -hw), p(b, -hw), p(b, hw), p(a, hw)], [[-hw as f32, a as f32], [-hw as f32, b as f32], [hw as f32, b as f32], [hw as f32, a as f32]], zebra);
    }
    let props = scene.props.iter().map(place_prop).collect();
    Scenery { mats: g.mats, ground: g.chunks, props }
}

fn place_prop(p: &Prop) -> PlacedProp {
    let size = [p.size.x as f32, p.size.y as f32, p.size.z as f32];
    let mesh = crate::mesh::prop_mesh(p.kind, size, &p.look);
    let radius = (p.size.x * p.size.x + p.size.y * p.size.y + p.size.z * p.size.z).sqrt() / 2.0 + 2.0;
    PlacedProp { mesh, pos: p.pos, yaw: p.yaw, radius, height: p.size.z }
}
