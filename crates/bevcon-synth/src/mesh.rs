//! Meshes: textured triangles built from boxes, frustums and prisms, one mesh family per
//! object kind (with per-instance proportions, colours and variants), plus the lidar's view of
//! the same object (axis-aligned part boxes in the object frame).
//!
//! Object frame: x forward along the length, y left, z up from the ground; the annotation box
//! spans `[-l/2, l/2] x [-w/2, w/2] x [-BOX_SINK, h - BOX_SINK]`. Every mesh is fitted inside
//! it (with a [`FIT_MARGIN`] margin), so lidar returns from an object always fall inside its box.

use crate::catalog::Kind;
use crate::world::{Look, PropKind, BOX_SINK};
use glam::{Mat3, Vec3};

/// Procedural surface patterns (evaluated per pixel from the interpolated `uv`, in metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    /// Plain colour with faint noise.
    Solid,
    /// Car paint: faint noise and a darker lower edge.
    Paint,
    /// Window glass (sky reflection gradient).
    Glass,
    /// Tyre rubber.
    Rubber,
    /// Emissive light (not shaded).
    Lamp,
    /// Asphalt road with markings; `uv` = (along, lateral).
    Road {
        /// Lanes per direction.
        lanes: u8,
        /// Lane width.
        lane_w: f32,
        /// Bike lane width.
        bike_w: f32,
        /// Parking strip width.
        parking_w: f32,
        /// Yellow centre line (right-hand traffic).
        yellow: bool,
    },
    /// Plain asphalt (junction box).
    Asphalt,
    /// Sidewalk slabs; `uv` = (along, lateral distance from the curb).
    Sidewalk,
    /// Grass / earth.
    Grass,
    /// Zebra crossing stripes across `u`.
    Crosswalk,
    /// Building facade with a window grid; `uv` = (horizontal, height).
    Facade {
        /// Storey height.
        storey: f32,
        /// Window bay width.
        bay: f32,
    },
    /// Vertical ribs (containers).
    Ribs,
    /// Horizontal bands of `c1` at relative heights (cones); `v` = height.
    ConeBands {
        /// Cone height.
        h: f32,
    },
    /// Alternating stripes of `c0`/`c1` along `u` with the given period.
    Stripes {
        /// Period, metres.
        period: f32,
    },
    /// Diagonal warning stripes.
    Diagonal,
    /// Bus side: a window band between two heights, pillars every bay.
    BusSide {
        /// Lower edge of the windows.
        lo: f32,
        /// Upper edge of the windows.
        hi: f32,
    },
    /// Foliage noise.
    Foliage,
    /// High-visibility vest: `c0` with reflective bands.
    Vest,
}

/// A surface: pattern, two colours, lidar reflectivity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Pattern.
    pub pattern: Pattern,
    /// Main colour.
    pub c0: [f32; 3],
    /// Secondary colour.
    pub c1: [f32; 3],
    /// Texture salt.
    pub salt: u32,
}

impl Material {
    /// A material.
    pub fn new(pattern: Pattern, c0: [f32; 3], c1: [f32; 3], salt: u32) -> Material {
        Material { pattern, c0, c1, salt }
    }
    /// Plain colour.
    pub fn solid(c: [f32; 3]) -> Material {
        Material::new(Pattern::Solid, c, c, 0)
    }
}

/// A textured triangle (positions in the mesh's frame).
#[derive(Debug, Clone, Copy)]
pub struct Tri {
    /// Vertices.
    pub p: [Vec3; 3],
    /// Texture coordinates (metres).
    pub uv: [[f32; 2]; 3],
    /// Index into the mesh's materials.
    pub mat: u16,
}

/// An axis-aligned part box in the object frame, as the lidar sees it.
#[derive(Debug, Clone, Copy)]
pub struct Part {
    /// Minimum corner.
    pub min: Vec3,
    /// Maximum corner.
    pub max: Vec3,
    /// Lidar reflectivity 0..1.
    pub reflect: f32,
}

/// A mesh with its materials and lidar parts.
#[derive(Debug, Clone, Default)]
pub struct Mesh {
    /// Triangles.
    pub tris: Vec<Tri>,
    /// Materials referenced by the triangles.
    pub mats: Vec<Material>,
    /// Lidar parts.
    pub parts: Vec<Part>,
}

/// Face order of the box primitives: +x, -x, +y, -y, +z, -z.
pub type Faces = [u16; 6];

impl Mesh {
    /// Adds a material, returns its index.
    pub fn mat(&mut self, m: Material) -> u16 {
        self.mats.push(m);
        (self.mats.len() - 1) as u16
    }

    fn quad(&mut self, v: [Vec3; 4], uv: [[f32; 2]; 4], mat: u16) {
        self.tris.push(Tri { p: [v[0], v[1], v[2]], uv: [uv[0], uv[1], uv[2]], mat });
        self.tris.push(Tri { p: [v[0], v[2], v[3]], uv: [uv[0], uv[2], uv[3]], mat });
    }

    /// A hexahedron from its 8 corners (bottom 4 then top 4, each counter-clockwise from
    /// (-x, -y)), textured per face with metric uvs, and its lidar part (its bounds).
    pub fn hexa(&mut self, c: [Vec3; 8], faces: Faces, reflect: f32) {
        // Faces by corner indices: +x, -x, +y, -y, +z, -z.
        const F: [[usize; 4]; 6] = [[1, 2, 6, 5], [3, 0, 4, 7], [2, 3, 7, 6], [0, 1, 5, 4], [4, 5, 6, 7], [3, 2, 1, 0]];
        for (fi, f) in F.iter().enumerate() {
            let v = [c[f[0]], c[f[1]], c[f[2]], c[f[3]]];
            let uv = v.map(|p| match fi {
                0 | 1 => [p.y, p.z],
                2 | 3 => [p.x, p.z],
                _ => [p.x, p.y],
            });
            self.quad(v, uv, faces[fi]);
        }
        let mut min = c[0];
        let mut max = c[0];
        for p in c {
            min = min.min(p);
            max = max.max(p);
        }
        self.parts.push(Part { min, max, reflect });
    }

    /// An axis-aligned cuboid.
    pub fn cuboid(&mut self, min: Vec3, max: Vec3, faces: Faces, reflect: f32) {
        self.frustum(min, max, [0.0, 0.0, 0.0, 0.0], faces, reflect);
    }

    /// A cuboid whose top face is inset by `inset` = [front(+x), back(-x), left(+y), right(-y)].
    pub fn frustum(&mut self, min: Vec3, max: Vec3, inset: [f32; 4], faces: Faces, reflect: f32) {
        let (x0, x1, y0, y1, z0, z1) = (min.x, max.x, min.y, max.y, min.z, max.z);
        let c = [
            Vec3::new(x0, y0, z0),
            Vec3::new(x1, y0, z0),
            Vec3::new(x1, y1, z0),
            Vec3::new(x0, y1, z0),
            Vec3::new(x0 + inset[1], y0 + inset[3], z1),
            Vec3::new(x1 - inset[0], y0 + inset[3], z1),
            Vec3::new(x1 - inset[0], y1 - inset[2], z1),
            Vec3::new(x0 + inset[1], y1 - inset[2], z1),
        ];
        self.hexa(c, faces, reflect);
    }

    /// An oriented box: centre, half extents, rotation.
    pub fn oriented(&mut self, center: Vec3, half: Vec3, rot: Mat3, mat: u16, reflect: f32) {
        let c = [
            Vec3::new(-half.x, -half.y, -half.z),
            Vec3::new(half.x, -half.y, -half.z),
            Vec3::new(half.x, half.y, -half.z),
            Vec3::new(-half.x, half.y, -half.z),
            Vec3::new(-half.x, -half.y, half.z),
            Vec3::new(half.x, -half.y, half.z),
            Vec3::new(half.x, half.y, half.z),
            Vec3::new(-half.x, half.y, half.z),
        ]
        .map(|p| rot * p + center);
        self.hexa(c, [mat; 6], reflect);
    }

    /// A thin bar from `a` to `b` with square section `t`.
    pub fn bar(&mut self, a: Vec3, b: Vec3, t: f32, mat: u16, reflect: f32) {
        let d = b - a;
        let len = d.length().max(1e-4);
        let x = d / len;
        let up = if x.z.abs() < 0.9 { Vec3::Z } else { Vec3::X };
        let y = up.cross(x).normalize();
        let z = x.cross(y);
        self.oriented((a + b) * 0.5, Vec3::new(len / 2.0, t / 2.0, t / 2.0), Mat3::from_cols(x, y, z), mat, reflect);
    }

    /// An n-sided prism (or frustum) around `axis` (0 = x, 1 = y, 2 = z) centred at `c`, from
    /// radius `r0` at the low end to `r1` at the high end, `len` long.
    #[allow(clippy::too_many_arguments)]
    pub fn prism(&mut self, c: Vec3, axis: usize, r0: f32, r1: f32, len: f32, n: usize, side: u16, cap: u16, reflect: f32) {
        let map = |a: f32, b: f32, h: f32| -> Vec3 {
            match axis {
                0 => c + Vec3::new(h, a, b),
                1 => c + Vec3::new(a, h, b),
                _ => c + Vec3::new(a, b, h),
            }
        };
        let (h0, h1) = (-len / 2.0, len / 2.0);
        let mut ring0 = Vec::with_capacity(n);
        let mut ring1 = Vec::with_capacity(n);
        for i in 0..n {
            let t = (i as f32 + 0.5) / n as f32 * std::f32::consts::TAU;
            ring0.push(map(r0 * t.cos(), r0 * t.sin(), h0));
            ring1.push(map(r1 * t.cos(), r1 * t.sin(), h1));
        }
        let circ = std::f32::consts::TAU * r0.max(r1);
        for i in 0..n {
            let j = (i + 1) % n;
            let u0 = circ * i as f32 / n as f32;
            let u1 = circ * (i + 1) as f32 / n as f32;
            let hz0 = if axis == 2 { ring0[i].z } else { h0 };
            let hz1 = if axis == 2 { ring1[i].z } else { h1 };
            self.quad([ring0[i], ring0[j], ring1[j], ring1[i]], [[u0, hz0], [u1, hz0], [u1, hz1], [u0, hz1]], side);
        }
        let uvc = |p: Vec3| [p.x, p.y];
        for i in 1..n - 1 {
            self.tris.push(Tri { p: [ring0[0], ring0[i], ring0[i + 1]], uv: [uvc(ring0[0]), uvc(ring0[i]), uvc(ring0[i + 1])], mat: cap });
            self.tris.push(Tri { p: [ring1[0], ring1[i], ring1[i + 1]], uv: [uvc(ring1[0]), uvc(ring1[i]), uvc(ring1[i + 1])], mat: cap });
        }
        let r = r0.max(r1);
        let (lo, hi) = match axis {
            0 => (c + Vec3::new(h0, -r, -r), c + Vec3::new(h1, r, r)),
            1 => (c + Vec3::new(-r, h0, -r), c + Vec3::new(r, h1, r)),
            _ => (c + Vec3::new(-r, -r, h0), c + Vec3::new(r, r, h1)),
        };
        self.parts.push(Part { min: lo, max: hi, reflect });
    }

    /// Moves every vertex and part into the box `[lo, hi]`: an axis whose extent is too big is
    /// scaled to fit, a smaller one is only shifted when it sticks out.
    pub fn fit(&mut self, lo: Vec3, hi: Vec3) {
        let mut min = Vec3::splat(f32::INFINITY);
        let mut max = Vec3::splat(f32::NEG_INFINITY);
        for t in &self.tris {
            for p in t.p {
                min = min.min(p);
                max = max.max(p);
            }
        }
        for p in &self.parts {
            min = min.min(p.min);
            max = max.max(p.max);
        }
        if !min.is_finite() {
            return;
        }
        let mut scale = [1.0f32; 3];
        let mut off = [0.0f32; 3];
        for a in 0..3 {
            let (mn, mx, l, h) = (min[a], max[a], lo[a], hi[a]);
            if mx - mn > h - l {
                scale[a] = (h - l) / (mx - mn).max(1e-6);
                off[a] = l - mn * scale[a];
            } else if mn < l {
                off[a] = l - mn;
            } else if mx > h {
                off[a] = h - mx;
            }
        }
        let f = |p: Vec3| Vec3::new(p.x * scale[0] + off[0], p.y * scale[1] + off[1], p.z * scale[2] + off[2]);
        for t in &mut self.tris {
            t.p = t.p.map(f);
        }
        for p in &mut self.parts {
            let (a, b) = (f(p.min), f(p.max));
            p.min = a.min(b);
            p.max = a.max(b);
        }
    }
}

/// How far inside its annotation box every object's mesh stays, metres.
pub const FIT_MARGIN: f32 = 0.025;

fn v3(x: f32, y: f32, z: f32) -> Vec3 {
    Vec3::new(x, y, z)
}

const BLACK: [f32; 3] = [0.05, 0.05, 0.06];
const GLASS: [f32; 3] = [0.12, 0.15, 0.2];
const METAL: [f32; 3] = [0.55, 0.57, 0.6];
const HEAD: [f32; 3] = [1.0, 0.97, 0.85];
const TAIL: [f32; 3] = [0.85, 0.05, 0.04];

fn wheel(m: &mut Mesh, x: f32, y: f32, r: f32, wd: f32) {
    let tyre = m.mat(Material::new(Pattern::Rubber, BLACK, [0.35, 0.35, 0.36], 0));
    let hub = m.mat(Material::new(Pattern::Rubber, BLACK, METAL, 1));
    m.prism(v3(x, y, r), 1, r, r, wd, 8, tyre, hub, 0.15);
}

/// Builds the mesh of an annotated object of size `wlh` in its object frame (fitted inside
/// its box). `phase` animates walking (radians).
pub fn object_mesh(kind: Kind, wlh: [f32; 3], look: &Look, ridden: bool, sitting: bool, moving: bool, phase: f32) -> Mesh {
    let [w, l, h] = wlh;
    let mut m = Mesh::default();
    let (hl, hw) = (l / 2.0, w / 2.0);
    match kind {
        Kind::Car => car(&mut m, w, l, h, look),
        Kind::Truck => truck(&mut m, w, l, h, look),
        Kind::BusRigid | Kind::BusBendy => bus(&mut m, w, l, h, look, kind == Kind::BusBendy),
        Kind::Trailer => {
            let body = m.mat(Material::new(Pattern::Ribs, look.c0, look.c1, look.salt));
            let roof = m.mat(Material::solid(look.c0));
            let dark = m.mat(Material::solid([0.12, 0.12, 0.12]));
            if look.variant == 0 {
                m.cuboid(v3(-hl, -hw, 1.15), v3(hl, hw, h), [body, body, body, body, roof, dark], 0.6);
            } else {
                m.cuboid(v3(-hl, -hw, 1.1), v3(hl, hw, 1.35), [dark; 6], 0.4);
                let cargo = m.mat(Material::new(Pattern::Stripes { period: 1.2 }, look.c0, [0.3, 0.3, 0.3], look.salt));
                m.cuboid(v3(-hl + 0.3, -hw + 0.1, 1.35), v3(hl * 0.4, hw - 0.1, h * 0.8), [cargo, cargo, cargo, cargo, roof, dark], 0.5);
            }
            m.cuboid(v3(-hl, -0.4, 0.7), v3(hl, 0.4, 1.15), [dark; 6], 0.3);
            for x in [-hl + 1.0, -hl + 2.3] {
                wheel(&mut m, x, hw - 0.25, 0.5, 0.45);
                wheel(&mut m, x, -hw + 0.25, 0.5, 0.45);
            }
            m.cuboid(v3(hl - 2.5, -hw + 0.3, 0.0), v3(hl - 2.3, -hw + 0.5, 1.15), [dark; 6], 0.3);
            m.cuboid(v3(hl - 2.5, hw - 0.5, 0.0), v3(hl - 2.3, hw - 0.3, 1.15), [dark; 6], 0.3);
        }
        Kind::Construction => construction(&mut m, w, l, h, look),
        Kind::Adult | Kind::Child | Kind::Worker | Kind::Police => {
            person(&mut m, 0.0, 0.0, h, look, kind, sitting, if moving { phase } else { f32::NAN })
        }
        Kind::Motorcycle | Kind::Bicycle => cycle(&mut m, w, l, h, look, kind == Kind::Motorcycle, ridden),
        Kind::Cone => {
            let base = m.mat(Material::solid(if look.variant == 0 { [0.08, 0.08, 0.08] } else { look.c0 }));
            let body = m.mat(Material::new(Pattern::ConeBands { h }, look.c0, look.c1, look.salt));
            m.cuboid(v3(-hl, -hw, 0.0), v3(hl, hw, 0.04), [base; 6], 0.3);
            let r0 = 0.42 * w.min(l);
            m.prism(v3(0.0, 0.0, 0.04 + (h - 0.04) / 2.0), 2, r0, 0.06 * w.min(l), h - 0.04, 8, body, body, 0.9);
        }
        Kind::Barrier => barrier(&mut m, w, l, h, look),
        Kind::Animal => {
            let fur = m.mat(Material::new(Pattern::Solid, look.c0, look.c0, look.salt));
            let dark = m.mat(Material::solid(look.c1));
            m.cuboid(v3(-hl * 0.7, -hw * 0.8, h * 0.45), v3(hl * 0.55, hw * 0.8, h * 0.8), [fur; 6], 0.3);
            for (x, y) in [(0.45, 0.5), (0.45, -0.5), (-0.55, 0.5), (-0.55, -0.5)] {
                let sw = if moving { 0.12 * (phase + x * 3.0).sin() } else { 0.0 };
                m.bar(v3(hl * x, hw * y, h * 0.5), v3(hl * x + sw, hw * y, 0.0), 0.07, fur, 0.3);
            }
            m.cuboid(v3(hl * 0.55, -hw * 0.55, h * 0.65), v3(hl, hw * 0.55, h), [fur, fur, fur, fur, fur, dark], 0.3);
            m.bar(v3(-hl * 0.7, 0.0, h * 0.75), v3(-hl, 0.0, h * 0.95), 0.05, dark, 0.3);
        }
        Kind::Debris => {
            let a = m.mat(Material::new(Pattern::Solid, look.c0, look.c0, look.salt));
            let b = m.mat(Material::solid(look.c1));
            if look.variant == 0 {
                m.frustum(v3(-hl, -hw, 0.0), v3(hl * 0.3, hw * 0.6, h), [0.1, 0.1, 0.1, 0.1], [a; 6], 0.3);
                m.frustum(v3(0.0, -hw * 0.2, 0.0), v3(hl, hw, h * 0.7), [0.1, 0.15, 0.1, 0.1], [b; 6], 0.3);
            } else {
                m.bar(v3(-hl, -hw * 0.8, 0.1), v3(hl, hw * 0.6, 0.25), 0.12, a, 0.3);
                m.bar(v3(-hl * 0.2, -hw, 0.08), v3(hl * 0.6, hw, h * 0.8), 0.08, b, 0.3);
            }
        }
        Kind::Pushable => {
            let body = m.mat(Material::new(Pattern::Solid, look.c0, look.c0, look.salt));
            let lid = m.mat(Material::solid([look.c0[0] * 0.7, look.c0[1] * 0.7, look.c0[2] * 0.7]));
            m.frustum(v3(-hl * 0.85, -hw * 0.85, 0.05), v3(hl * 0.95, hw * 0.95, h * 0.92), [-0.04, -0.04, -0.04, -0.04], [body, body, body, body, lid, lid], 0.4);
            m.cuboid(v3(-hl, -hw, h * 0.92), v3(hl, hw, h), [lid; 6], 0.4);
            wheel(&mut m, -hl * 0.7, hw * 0.6, 0.08, 0.06);
            wheel(&mut m, -hl * 0.7, -hw * 0.6, 0.08, 0.06);
        }
        Kind::BicycleRack => {
            let met = m.mat(Material::new(Pattern::Solid, look.c0, look.c0, 0));
            m.cuboid(v3(-0.35, -hw, 0.0), v3(-0.3, hw, 0.05), [met; 6], 0.8);
            m.cuboid(v3(0.3, -hw, 0.0), v3(0.35, hw, 0.05), [met; 6], 0.8);
            let n = ((w / 0.75).floor() as i32).max(2);
            for i in 0..=n {
                let y = -hw + 0.1 + (w - 0.2) * i as f32 / n as f32;
                m.bar(v3(-0.33, y, 0.0), v3(-0.33, y, 0.8), 0.05, met, 0.8);
                m.bar(v3(0.33, y, 0.0), v3(0.33, y, 0.8), 0.05, met, 0.8);
                m.bar(v3(-0.33, y, 0.8), v3(0.33, y, 0.8), 0.05, met, 0.8);
            }
        }
    }
    // 2.5 cm inside the box on every side (the lidar's range noise is ±1 cm).
    m.fit(v3(-hl + FIT_MARGIN, -hw + FIT_MARGIN, 0.0), v3(hl - FIT_MARGIN, hw - FIT_MARGIN, h - BOX_SINK as f32 - FIT_MARGIN));
    m
}

fn car(m: &mut Mesh, w: f32, l: f32, h: f32, look: &Look) {
    let (hl, hw) = (l / 2.0, w / 2.0);
    let paint = m.mat(Material::new(Pattern::Paint, look.c0, look.c0, look.salt));
    let glass = m.mat(Material::new(Pattern::Glass, GLASS, [0.5, 0.55, 0.6], look.salt));
    let dark = m.mat(Material::solid([0.07, 0.07, 0.08]));
    let head = m.mat(Material::new(Pattern::Lamp, HEAD, HEAD, 0));
    let tail = m.mat(Material::new(Pattern::Lamp, TAIL, TAIL, 0));
    let plate = m.mat(Material::solid([0.9, 0.9, 0.85]));
    let r = (0.19 * h).clamp(0.29, 0.4);
    let (belt, cab) = match look.variant {
        0 => (0.56, [-0.3, 0.22, -0.2, 0.04]),  // sedan
        1 => (0.58, [-0.46, 0.2, -0.43, 0.04]), // SUV / wagon
        2 => (0.55, [-0.46, 0.16, -0.38, 0.0]), // hatchback
        _ => (0.48, [-0.48, 0.3, -0.47, 0.16]), // van
    };
    let zb = belt * h;
    m.frustum(v3(-hl, -hw + 0.02, r * 0.55), v3(hl, hw - 0.02, zb), [0.12, 0.06, 0.03, 0.03], [paint; 6], 0.6);
    m.frustum(
        v3(cab[0] * l, -hw + 0.1, zb),
        v3(cab[1] * l, hw - 0.1, h),
        [(cab[1] - cab[3]) * l, (cab[2] - cab[0]) * l, 0.14, 0.14],
        [glass, glass, glass, glass, paint, paint],
        0.3,
    );
    let wx = hl - r - 0.35;
    for x in [wx, -wx] {
        wheel(m, x, hw - 0.12, r, 0.22);
        wheel(m, x, -hw + 0.12, r, 0.22);
    }
    m.cuboid(v3(-hl + 0.3, -hw + 0.3, 0.12), v3(hl - 0.3, hw - 0.3, r * 0.6), [dark; 6], 0.2);
    let lz = zb - 0.16;
    for y in [hw - 0.32, -hw + 0.32] {
        m.cuboid(v3(hl - 0.03, y - 0.16, lz), v3(hl + 0.0, y + 0.16, lz + 0.1), [head; 6], 0.9);
        m.cuboid(v3(-hl, y - 0.15, lz), v3(-hl + 0.03, y + 0.15, lz + 0.12), [tail; 6], 0.9);
    }
    m.cuboid(v3(hl - 0.02, -0.26, r * 0.9), v3(hl, 0.26, r * 0.9 + 0.12), [plate; 6], 0.9);
    m.cuboid(v3(-hl, -0.26, r * 1.2), v3(-hl + 0.02, 0.26, r * 1.2 + 0.12), [plate; 6], 0.9);
}

fn truck(m: &mut Mesh, w: f32, l: f32, h: f32, look: &Look) {
    let (hl, hw) = (l / 2.0, w / 2.0);
    let paint = m.mat(Material::new(Pattern::Paint, look.c0, look.c0, look.salt));
    let cargo = m.mat(Material::new(Pattern::Ribs, look.c1, [look.c1[0] * 0.8, look.c1[1] * 0.8, look.c1[2] * 0.8], look.salt));
    let glass = m.mat(Material::new(Pattern::Glass, GLASS, [0.5, 0.55, 0.6], look.salt));
    let dark = m.mat(Material::solid([0.1, 0.1, 0.1]));
    let head = m.mat(Material::new(Pattern::Lamp, HEAD, HEAD, 0));
    let r = if look.variant == 1 { 0.38 } else { 0.5 };
    match look.variant {
        1 => {
            // Pick-up: cab in the middle, open bed behind.
            let zb = 0.55 * h;
            m.cuboid(v3(-hl, -hw, r * 0.6), v3(hl, hw, zb), [paint; 6], 0.6);
            m.frustum(v3(-0.15 * l, -hw + 0.08, zb), v3(0.2 * l, hw - 0.08, h), [0.3, 0.05, 0.12, 0.12], [glass, glass, glass, glass, paint, paint], 0.3);
            m.cuboid(v3(-hl, -hw, zb), v3(-0.17 * l, -hw + 0.08, zb + 0.25), [paint; 6], 0.6);
            m.cuboid(v3(-hl, hw - 0.08, zb), v3(-0.17 * l, hw, zb + 0.25), [paint; 6], 0.6);
            m.cuboid(v3(-hl, -hw, zb), v3(-hl + 0.08, hw, zb + 0.25), [paint; 6], 0.6);
        }
        _ => {
            let cab_len = 2.2f32.min(l * 0.45);
            let cab_top = if look.variant == 2 { 0.97 * h } else { 0.85 * h };
            m.cuboid(v3(hl - cab_len, -hw, 0.55), v3(hl, hw, cab_top * 0.62), [paint; 6], 0.6);
            m.frustum(v3(hl - cab_len, -hw, cab_top * 0.62), v3(hl, hw, cab_top), [0.25, 0.0, 0.05, 0.05], [glass, paint, glass, glass, paint, paint], 0.4);
            if look.variant == 0 {
                m.cuboid(v3(-hl, -hw, 0.95), v3(hl - cab_len - 0.1, hw, h), [cargo; 6], 0.6);
            } else {
                m.cuboid(v3(-hl, -hw * 0.6, 0.9), v3(-hl + 1.2, hw * 0.6, 1.2), [dark; 6], 0.4);
            }
            m.cuboid(v3(-hl, -0.5, 0.55), v3(hl - cab_len, 0.5, 0.95), [dark; 6], 0.3);
            for y in [hw - 0.3, -hw + 0.3] {
                m.cuboid(v3(hl - 0.03, y - 0.15, 0.8), v3(hl, y + 0.15, 0.95), [head; 6], 0.9);
            }
        }
    }
    let xs: &[f32] = if l > 7.5 { &[0.72, -0.55, -0.78] } else { &[0.68, -0.65] };
    for &f in xs {
        wheel(m, f * (hl - r), hw - 0.2, r, 0.34);
        wheel(m, f * (hl - r), -hw + 0.2, r, 0.34);
    }
}

fn bus(m: &mut Mesh, w: f32, l: f32, h: f32, look: &Look, bendy: bool) {
    let (hl, hw) = (l / 2.0, w / 2.0);
    let side = m.mat(Material::new(Pattern::BusSide { lo: 0.42 * h, hi: 0.86 * h }, look.c0, GLASS, look.salt));
    let front = m.mat(Material::new(Pattern::BusSide { lo: 0.35 * h, hi: 0.9 * h }, look.c0, GLASS, look.salt ^ 7));
    let roof = m.mat(Material::solid(look.c1));
    let dark = m.mat(Material::solid([0.1, 0.1, 0.1]));
    let head = m.mat(Material::new(Pattern::Lamp, HEAD, HEAD, 0));
    // The rear section of a bendy bus has no front face glass.
    let rear_section = bendy && look.variant == 1;
    let f = if rear_section { side } else { front };
    m.cuboid(v3(-hl, -hw, 0.3), v3(hl, hw, h), [f, side, side, side, roof, dark], 0.6);
    if !rear_section {
        for y in [hw - 0.35, -hw + 0.35] {
            m.cuboid(v3(hl - 0.02, y - 0.18, 0.55), v3(hl, y + 0.18, 0.7), [head; 6], 0.9);
        }
    }
    let r = 0.5;
    let axles: &[f32] = if rear_section { &[-hl + 2.0] } else if bendy { &[hl - 2.3, -hl + 1.8] } else { &[hl - 2.5, -hl + 3.0] };
    for &x in axles {
        wheel(m, x, hw - 0.22, r, 0.35);
        wheel(m, x, -hw + 0.22, r, 0.35);
    }
}

fn construction(m: &mut Mesh, w: f32, l: f32, h: f32, look: &Look) {
    let (hl, hw) = (l / 2.0, w / 2.0);
    let paint = m.mat(Material::new(Pattern::Paint, look.c0, look.c0, look.salt));
    let glass = m.mat(Material::new(Pattern::Glass, GLASS, [0.5, 0.55, 0.6], look.salt));
    let dark = m.mat(Material::new(Pattern::Stripes { period: 0.25 }, [0.12, 0.12, 0.12], [0.2, 0.2, 0.2], 0));
    if look.variant == 0 {
        // Excavator: tracks, turret, cab, boom and bucket.
        m.cuboid(v3(-hl * 0.75, hw - 0.6, 0.0), v3(hl * 0.45, hw, 0.85), [dark; 6], 0.3);
        m.cuboid(v3(-hl * 0.75, -hw, 0.0), v3(hl * 0.45, -hw + 0.6, 0.85), [dark; 6], 0.3);
        m.cuboid(v3(-hl * 0.75, -hw * 0.85, 0.9), v3(hl * 0.2, hw * 0.85, 0.42 * h + 0.9 * 0.5), [paint; 6], 0.6);
        m.cuboid(v3(-hl * 0.05, 0.05, 0.42 * h + 0.45), v3(hl * 0.25, hw * 0.85, 0.92 * h), [glass, glass, glass, glass, paint, paint], 0.4);
        let a = v3(hl * 0.2, -hw * 0.3, 0.5 * h);
        let b = v3(hl * 0.62, -hw * 0.3, h * 0.98);
        let c = v3(hl * 0.98, -hw * 0.3, 0.45);
        m.bar(a, b, 0.38, paint, 0.6);
        m.bar(b, c, 0.3, paint, 0.6);
        m.cuboid(v3(hl * 0.8, -hw * 0.3 - 0.45, 0.0), v3(hl, -hw * 0.3 + 0.45, 0.6), [dark; 6], 0.5);
    } else {
        // Wheel loader: big wheels, body, cab, front bucket.
        let r = (0.22 * h).clamp(0.5, 0.85);
        m.cuboid(v3(-hl, -hw * 0.8, r * 0.6), v3(hl * 0.5, hw * 0.8, r * 2.0), [paint; 6], 0.6);
        m.cuboid(v3(-hl * 0.4, -hw * 0.65, r * 2.0), v3(hl * 0.15, hw * 0.65, h), [glass, glass, glass, glass, paint, paint], 0.4);
        for x in [-hl * 0.55, hl * 0.3] {
            wheel(m, x, hw - 0.3, r, 0.55);
            wheel(m, x, -hw + 0.3, r, 0.55);
        }
        m.bar(v3(hl * 0.45, 0.0, r * 1.6), v3(hl * 0.85, 0.0, r * 0.9), 0.3, paint, 0.6);
        m.frustum(v3(hl * 0.8, -hw, 0.05), v3(hl, hw, r * 1.5), [0.0, 0.0, 0.0, 0.0], [dark; 6], 0.5);
    }
}

/// A person at (x, y) of height `h` (walking phase NaN = still).
#[allow(clippy::too_many_arguments)]
fn person(m: &mut Mesh, x: f32, y: f32, h: f32, look: &Look, kind: Kind, sitting: bool, phase: f32) {
    let top = if matches!(kind, Kind::Worker) {
        m.mat(Material::new(Pattern::Vest, look.c0, [0.9, 0.9, 0.8], look.salt))
    } else {
        m.mat(Material::new(Pattern::Solid, look.c0, look.c0, look.salt))
    };
    let legs = m.mat(Material::new(Pattern::Solid, look.c1, look.c1, look.salt ^ 3));
    let skin = m.mat(Material::solid(look.c2));
    let hair_c = match look.variant {
        0 => [0.08, 0.06, 0.05],
        1 => [0.35, 0.22, 0.12],
        _ => [0.6, 0.5, 0.35],
    };
    let hair = match kind {
        Kind::Worker => m.mat(Material::solid([1.0, 0.85, 0.1])),
        Kind::Police => m.mat(Material::solid([0.06, 0.08, 0.2])),
        _ => m.mat(Material::solid(hair_c)),
    };
    let shoes = m.mat(Material::solid([0.08, 0.07, 0.07]));
    let s = h / 1.75;
    let (hip, shoulder) = if sitting { (0.45 * h, 0.86 * h) } else { (0.5 * h, 0.8 * h) };
    let torso_w = 0.19 * s;
    let torso_d = 0.11 * s;
    let walking = phase.is_finite();
    let swing = if walking { phase.sin() } else { 0.0 };
    if sitting {
        // Seat, thighs forward, shins down.
        let seat = m.mat(Material::solid([0.45, 0.4, 0.35]));
        m.cuboid(v3(x - 0.3 * s, y - 0.25 * s, 0.0), v3(x + 0.05 * s, y + 0.25 * s, hip - 0.05), [seat; 6], 0.4);
        for sy in [-1.0f32, 1.0] {
            let yy = y + sy * 0.09 * s;
            m.bar(v3(x - 0.05 * s, yy, hip), v3(x + 0.4 * s, yy, hip), 0.14 * s, legs, 0.4);
            m.bar(v3(x + 0.4 * s, yy, hip), v3(x + 0.42 * s, yy, 0.06), 0.12 * s, legs, 0.4);
        }
    } else {
        for (sy, sg) in [(-1.0f32, 1.0f32), (1.0, -1.0)] {
            let yy = y + sy * 0.09 * s;
            let foot_x = x + sg * swing * 0.3 * s;
            m.bar(v3(x, yy, hip), v3(foot_x, yy, 0.07), 0.13 * s, legs, 0.4);
            m.cuboid(v3(foot_x - 0.06 * s, yy - 0.05 * s, 0.0), v3(foot_x + 0.14 * s, yy + 0.05 * s, 0.07), [shoes; 6], 0.3);
        }
    }
    m.frustum(v3(x - torso_d, y - torso_w * 0.85, hip), v3(x + torso_d, y + torso_w * 0.85, shoulder), [0.0, 0.0, -0.03 * s, -0.03 * s], [top; 6], 0.45);
    for (sy, sg) in [(-1.0f32, -1.0f32), (1.0, 1.0)] {
        let yy = y + sy * (torso_w + 0.05 * s);
        let hand_x = x + sg * swing * 0.2 * s + if sitting { 0.15 * s } else { 0.0 };
        m.bar(v3(x, yy, shoulder - 0.03), v3(hand_x, yy, shoulder - 0.33 * s), 0.09 * s, top, 0.45);
        m.bar(v3(hand_x, yy, shoulder - 0.33 * s), v3(hand_x + 0.02, yy, shoulder - 0.4 * s), 0.08 * s, skin, 0.45);
    }
    let head_r = 0.1 * s;
    let head_z = shoulder + 0.05 * s;
    m.prism(v3(x, y, shoulder + 0.025 * s), 2, 0.05 * s, 0.05 * s, 0.05 * s, 6, skin, skin, 0.4);
    m.prism(v3(x, y, head_z + 0.11 * s), 2, head_r, head_r * 0.9, 0.2 * s, 8, skin, hair, 0.4);
    m.prism(v3(x - 0.015 * s, y, head_z + 0.215 * s), 2, head_r * 1.05, head_r * 0.7, 0.07 * s, 8, hair, hair, 0.4);
}

fn cycle(m: &mut Mesh, w: f32, l: f32, h: f32, look: &Look, motor: bool, ridden: bool) {
    let (hl, _hw) = (l / 2.0, w / 2.0);
    let frame = m.mat(Material::new(Pattern::Paint, look.c0, look.c0, look.salt));
    let dark = m.mat(Material::solid([0.08, 0.08, 0.08]));
    let metal = m.mat(Material::solid(METAL));
    let r = if motor { 0.31 } else { 0.34 };
    let wd = if motor { 0.14 } else { 0.05 };
    let (xf, xr) = (hl - r, -hl + r);
    let tyre = m.mat(Material::new(Pattern::Rubber, BLACK, [0.3, 0.3, 0.3], 2));
    let hub = m.mat(Material::new(Pattern::Rubber, [0.3, 0.3, 0.3], METAL, 3));
    m.prism(v3(xf, 0.0, r), 1, r, r, wd, 10, tyre, hub, 0.3);
    m.prism(v3(xr, 0.0, r), 1, r, r, wd, 10, tyre, hub, 0.3);
    let seat_z = if motor { 0.8 } else { 0.9 };
    let bar_z = 1.0;
    if motor {
        m.frustum(v3(xr + 0.2, -0.16, 0.32), v3(xf - 0.2, 0.16, 0.72), [0.1, 0.2, 0.03, 0.03], [frame; 6], 0.6);
        m.cuboid(v3(xr + 0.1, -0.14, 0.72), v3(0.05, 0.14, seat_z), [dark; 6], 0.3);
        m.cuboid(v3(0.05, -0.13, 0.7), v3(xf - 0.25, 0.13, 0.88), [frame; 6], 0.6);
        m.bar(v3(xf, 0.0, r), v3(xf - 0.2, 0.0, bar_z), 0.07, metal, 0.5);
        let head = m.mat(Material::new(Pattern::Lamp, HEAD, HEAD, 0));
        m.cuboid(v3(xf - 0.14, -0.08, bar_z - 0.16), v3(xf - 0.08, 0.08, bar_z - 0.04), [head; 6], 0.9);
    } else {
        let crank = v3(0.0, 0.0, r);
        let seat = v3(xr + 0.35, 0.0, seat_z);
        let head = v3(xf - 0.2, 0.0, bar_z - 0.1);
        m.bar(v3(xr, 0.0, r), crank, 0.04, frame, 0.5);
        m.bar(crank, seat, 0.045, frame, 0.5);
        m.bar(seat, head, 0.045, frame, 0.5);
        m.bar(crank, head, 0.05, frame, 0.5);
        m.bar(v3(xr, 0.0, r), seat, 0.035, frame, 0.5);
        m.bar(v3(xf, 0.0, r), head, 0.04, metal, 0.5);
        m.cuboid(v3(seat.x - 0.12, -0.07, seat_z), v3(seat.x + 0.1, 0.07, seat_z + 0.05), [dark; 6], 0.3);
    }
    m.bar(v3(xf - 0.2, -0.3, bar_z), v3(xf - 0.2, 0.3, bar_z), 0.04, dark, 0.4);
    if ridden {
        let s = (h - seat_z).max(0.4) / 0.72;
        let top = m.mat(Material::new(Pattern::Solid, look.c1, look.c1, look.salt));
        let legs = m.mat(Material::solid([look.c1[0] * 0.5, look.c1[1] * 0.5, look.c1[2] * 0.5]));
        let skin = m.mat(Material::solid(look.c2));
        let helmet = m.mat(Material::solid(if motor { [0.9, 0.9, 0.92] } else { look.c0 }));
        let hip = v3(if motor { -0.1 } else { xr + 0.35 }, 0.0, seat_z + 0.05);
        let lean = if motor { 0.25 } else { 0.18 };
        let shoulder = v3(hip.x + lean * s, 0.0, hip.z + 0.5 * s);
        for sy in [-1.0f32, 1.0] {
            let knee = v3(hip.x + 0.35, sy * 0.14, hip.z - 0.05);
            let foot = v3(if motor { 0.1 } else { 0.05 }, sy * 0.16, if motor { 0.35 } else { r * 0.6 });
            m.bar(v3(hip.x, sy * 0.1, hip.z), knee, 0.13, legs, 0.4);
            m.bar(knee, foot, 0.11, legs, 0.4);
            m.bar(v3(shoulder.x, sy * 0.18, shoulder.z - 0.05), v3(xf - 0.22, sy * 0.26, bar_z + 0.02), 0.08, top, 0.4);
        }
        m.bar(hip, shoulder, 0.3, top, 0.45);
        m.prism(v3(shoulder.x + 0.03, 0.0, shoulder.z + 0.12 * s), 2, 0.1 * s, 0.09 * s, 0.2 * s, 8, skin, helmet, 0.4);
        m.prism(v3(shoulder.x + 0.02, 0.0, shoulder.z + 0.2 * s), 2, 0.12 * s, 0.08 * s, 0.1 * s, 8, helmet, helmet, 0.5);
    }
}

fn barrier(m: &mut Mesh, w: f32, l: f32, h: f32, look: &Look) {
    let (hl, hw) = (l / 2.0, w / 2.0);
    match look.variant {
        0 => {
            let conc = m.mat(Material::new(Pattern::Solid, look.c0, look.c0, look.salt));
            let stripe = m.mat(Material::new(Pattern::Stripes { period: 0.8 }, look.c0, [0.9, 0.75, 0.1], look.salt));
            m.frustum(v3(-hl, -hw, 0.0), v3(hl, hw, h), [hl * 0.65, hl * 0.65, 0.0, 0.0], [stripe, stripe, conc, conc, conc, conc], 0.4);
        }
        1 => {
            let plast = m.mat(Material::new(Pattern::Stripes { period: 2.0 * hw.max(0.5) }, look.c0, look.c1, look.salt));
            m.frustum(v3(-hl, -hw, 0.0), v3(hl, hw, h), [hl * 0.3, hl * 0.3, 0.05, 0.05], [plast; 6], 0.7);
        }
        _ => {
            let board = m.mat(Material::new(Pattern::Diagonal, look.c0, look.c1, look.salt));
            let foot = m.mat(Material::solid([0.15, 0.15, 0.15]));
            let metal = m.mat(Material::solid(METAL));
            for y in [-hw * 0.8, hw * 0.8] {
                m.cuboid(v3(-hl, y - 0.08, 0.0), v3(hl, y + 0.08, 0.1), [foot; 6], 0.3);
                m.cuboid(v3(-0.03, y - 0.03, 0.1), v3(0.03, y + 0.03, h), [metal; 6], 0.5);
            }
            m.cuboid(v3(-0.04, -hw, h * 0.62), v3(0.04, hw, h), [board; 6], 0.95);
        }
    }
}

/// The mesh of a piece of scenery in its frame (x along its length axis, z up).
pub fn prop_mesh(kind: PropKind, wlh: [f32; 3], look: &Look) -> Mesh {
    let [w, l, h] = wlh;
    let (hl, hw) = (l / 2.0, w / 2.0);
    let mut m = Mesh::default();
    match kind {
        PropKind::Building => {
            let (storey, bay) = match look.variant {
                0 => (3.2, 2.6),
                1 => (3.6, 4.0),
                _ => (3.0, 1.8),
            };
            let facade = m.mat(Material::new(Pattern::Facade { storey, bay }, look.c0, look.c1, look.salt));
            let roof = m.mat(Material::solid([look.c0[0] * 0.55, look.c0[1] * 0.55, look.c0[2] * 0.55]));
            m.cuboid(v3(-hl, -hw, 0.0), v3(hl, hw, h), [facade, facade, facade, facade, roof, roof], 0.5);
        }
        PropKind::Lamp => {
            let pole = m.mat(Material::solid(look.c0));
            let lamp = m.mat(Material::new(Pattern::Lamp, look.c1, look.c1, 0));
            m.cuboid(v3(-0.08, -0.08, 0.0), v3(0.08, 0.08, h), [pole; 6], 0.5);
            m.cuboid(v3(0.0, -0.05, h - 0.15), v3(1.8, 0.05, h - 0.05), [pole; 6], 0.5);
            m.cuboid(v3(1.5, -0.15, h - 0.3), v3(2.0, 0.15, h - 0.15), [pole, pole, pole, pole, pole, lamp], 0.6);
        }
        PropKind::TrafficLight => {
            let pole = m.mat(Material::solid(look.c0));
            let red = m.mat(Material::new(Pattern::Lamp, [0.9, 0.1, 0.08], [0.9, 0.1, 0.08], 0));
            let green = m.mat(Material::new(Pattern::Lamp, [0.1, 0.85, 0.3], [0.1, 0.85, 0.3], 0));
            let amber = m.mat(Material::solid([0.25, 0.2, 0.05]));
            m.cuboid(v3(-0.08, -0.08, 0.0), v3(0.08, 0.08, h), [pole; 6], 0.5);
            m.cuboid(v3(-0.15, -0.2, h - 1.1), v3(0.15, 0.2, h), [pole; 6], 0.5);
            for (i, mat) in [red, amber, green].into_iter().enumerate() {
                let z = h - 0.25 - 0.3 * i as f32;
                m.cuboid(v3(0.15, -0.1, z - 0.1), v3(0.17, 0.1, z + 0.1), [mat; 6], 0.9);
            }
        }
        PropKind::Tree => {
            let bark = m.mat(Material::solid(look.c1));
            let leaves = m.mat(Material::new(Pattern::Foliage, look.c0, [look.c0[0] * 0.6, look.c0[1] * 0.7, look.c0[2] * 0.5], look.salt));
            let r = hw;
            m.cuboid(v3(-0.13, -0.13, 0.0), v3(0.13, 0.13, h * 0.5), [bark; 6], 0.4);
            m.prism(v3(0.0, 0.0, h * 0.62), 2, r * 0.7, r, h * 0.25, 8, leaves, leaves, 0.3);
            m.prism(v3(0.0, 0.0, h * 0.87), 2, r, r * 0.45, h * 0.26, 8, leaves, leaves, 0.3);
        }
    }
    m
}
