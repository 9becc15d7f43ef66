//! The world of one scene: a road (straights, arcs, intersections with crossing roads), an ego
//! vehicle driving it with stops, traffic simulated lane by lane (queues at red lights),
//! parked vehicles, pedestrians, cyclists, works zones, distractors and unannotated scenery.
//!
//! Coordinates: the scene frame is the global frame shifted by [`Scene::origin`] (so the
//! geometry fits f32); the ground is the plane z = 0; time `tau` is seconds after the scene's
//! first key frame.

use crate::catalog::Kind;
use crate::rng;
use glam::{DVec2, DVec3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Track sampling step, seconds.
pub const TRACK_DT: f64 = 0.05;
/// Key-frame interval, microseconds (2 Hz).
pub const KEYFRAME_US: i64 = 500_000;
/// How far below the ground the annotation boxes start (so ground points do not sit on a
/// box face), metres.
pub const BOX_SINK: f64 = 0.03;

/// One piece of the road centreline.
#[derive(Debug, Clone, Copy)]
struct Seg {
    s0: f64,
    len: f64,
    p0: DVec2,
    h0: f64,
    /// Curvature (1/m, + = left); 0 for straights.
    k: f64,
}

/// The road centreline as a chain of straights and arcs, parametrised by arc length `s`
/// (extended straight beyond its ends).
#[derive(Debug, Clone)]
pub struct Route {
    segs: Vec<Seg>,
}

impl Route {
    /// Position and heading at arc length `s`.
    pub fn pose(&self, s: f64) -> (DVec2, f64) {
        let first = self.segs[0];
        if s < first.s0 {
            let dir = DVec2::new(first.h0.cos(), first.h0.sin());
            return (first.p0 + dir * (s - first.s0), first.h0);
        }
        for g in &self.segs {
            if s < g.s0 + g.len {
                return arc_point(g, s - g.s0);
            }
        }
        let last = self.segs[self.segs.len() - 1];
        let (p, h) = arc_point(&last, last.len);
        (p + DVec2::new(h.cos(), h.sin()) * (s - last.s0 - last.len), h)
    }

    /// The point at arc length `s` and lateral offset `d` (+ = left of the direction of `s`).
    pub fn point(&self, s: f64, d: f64) -> DVec2 {
        let (p, h) = self.pose(s);
        p + DVec2::new(-h.sin(), h.cos()) * d
    }

    /// Whether `s` lies on a straight segment at least `margin` from its ends.
    fn on_straight(&self, s: f64, margin: f64) -> bool {
        self.segs.iter().any(|g| g.k.abs() < 1e-9 && s >= g.s0 + margin && s <= g.s0 + g.len - margin)
    }

    /// Curvature at `s`.
    pub fn curvature(&self, s: f64) -> f64 {
        self.segs.iter().find(|g| s >= g.s0 && s < g.s0 + g.len).map(|g| g.k).unwrap_or(0.0)
    }
}

fn arc_point(seg: &Seg, u: f64) -> (DVec2, f64) {
    if seg.k.abs() < 1e-9 {
        return (seg.p0 + DVec2::new(seg.h0.cos(), seg.h0.sin()) * u, seg.h0);
    }
    let h = seg.h0 + seg.k * u;
    let p = seg.p0 + DVec2::new((h.sin() - seg.h0.sin()) / seg.k, -(h.cos() - seg.h0.cos()) / seg.k);
    (p, h)
}

/// Road cross-section of a scene.
#[derive(Debug, Clone, Copy)]
pub struct RoadSpec {
    /// Lanes per direction.
    pub lanes: u32,
    /// Lane width, metres.
    pub lane_w: f64,
    /// Width of the bike lane outside the traffic lanes (0 = none).
    pub bike_w: f64,
    /// Width of the parking strip outside the bike lane (0 = none).
    pub parking_w: f64,
    /// Sidewalk width.
    pub sidewalk_w: f64,
    /// Left-hand traffic (the Singapore locations).
    pub left_hand: bool,
}

impl RoadSpec {
    /// Half width of the carriageway (curb to centre).
    pub fn half_width(&self) -> f64 {
        self.lanes as f64 * self.lane_w + self.bike_w + self.parking_w
    }
    /// Lateral offset of the centre of lane `i` (0 = inner) for traffic along +s
    /// (`forward`) or against it.
    pub fn lane_d(&self, i: u32, forward: bool) -> f64 {
        let side = if forward != self.left_hand { -1.0 } else { 1.0 };
        side * (i as f64 + 0.5) * self.lane_w
    }
    /// The side (+1 left, -1 right) of the lanes that drive along +s.
    pub fn forward_side(&self) -> f64 {
        if self.left_hand { 1.0 } else { -1.0 }
    }
}

/// A crossing road.
#[derive(Debug, Clone, Copy)]
pub struct Intersection {
    /// Arc length of the crossing on the route.
    pub s: f64,
    /// Half width of the crossing carriageway.
    pub half_width: f64,
    /// Lanes per direction of the crossing road.
    pub lanes: u32,
    /// Scene-time window in which the main road has red (the crossing road green).
    pub red: Option<(f64, f64)>,
}

/// A time-sampled trajectory: (x, y, yaw, speed) every [`TRACK_DT`] from `t0`.
#[derive(Debug, Clone)]
pub struct Track {
    /// Time of the first state (scene time, s).
    pub t0: f64,
    /// States.
    pub states: Vec<[f64; 4]>,
}

impl Track {
    /// Interpolated (position, yaw, speed) at `tau` (clamped to the track's span).
    pub fn at(&self, tau: f64) -> (DVec2, f64, f64) {
        let n = self.states.len();
        if n == 0 {
            return (DVec2::ZERO, 0.0, 0.0);
        }
        let f = ((tau - self.t0) / TRACK_DT).clamp(0.0, (n - 1) as f64);
        let i = (f.floor() as usize).min(n.saturating_sub(2));
        let a = self.states[i];
        let b = self.states[(i + 1).min(n - 1)];
        let w = (f - i as f64).clamp(0.0, 1.0);
        let mut dy = b[2] - a[2];
        while dy > PI {
            dy -= 2.0 * PI;
        }
        while dy < -PI {
            dy += 2.0 * PI;
        }
        let p = DVec2::new(a[0] + (b[0] - a[0]) * w, a[1] + (b[1] - a[1]) * w);
        (p, a[2] + dy * w, a[3] + (b[3] - a[3]) * w)
    }
}

/// How an object moves.
#[derive(Debug, Clone)]
pub enum Motion {
    /// Never moves.
    Static {
        /// Ground position of the box centre.
        pos: DVec2,
        /// Heading of the box's length axis.
        yaw: f64,
    },
    /// Follows a sampled track.
    Track(Track),
}

impl Motion {
    /// (position, yaw, speed) at scene time `tau`.
    pub fn at(&self, tau: f64) -> (DVec2, f64, f64) {
        match self {
            Motion::Static { pos, yaw } => (*pos, *yaw, 0.0),
            Motion::Track(t) => t.at(tau),
        }
    }
}

/// Per-instance appearance: colours and a variant number the mesh builders interpret.
#[derive(Debug, Clone, Copy)]
pub struct Look {
    /// Main colour (paint, clothing top, ...), linear-ish RGB 0..1.
    pub c0: [f32; 3],
    /// Secondary colour (trousers, cargo box, stripes, ...).
    pub c1: [f32; 3],
    /// Skin / tertiary colour.
    pub c2: [f32; 3],
    /// Shape variant.
    pub variant: u32,
    /// Per-instance random number for textures and animation phase.
    pub salt: u32,
}

/// The state behind the attribute of an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// A vehicle that may move; `vehicle.stopped` when it is still.
    Traffic,
    /// A parked vehicle.
    Parked,
    /// A pedestrian (moving or standing, from its speed).
    Walker,
    /// A sitting pedestrian.
    Sitting,
    /// A two-wheeler with its rider.
    Ridden,
    /// A two-wheeler without rider.
    Unridden,
    /// No attribute (cones, barriers, distractors).
    Plain,
}

/// One annotated object of the world.
#[derive(Debug, Clone)]
pub struct Object {
    /// Mesh family and category.
    pub kind: Kind,
    /// `[w, l, h]`, metres (the annotation box).
    pub size: DVec3,
    /// Appearance.
    pub look: Look,
    /// Motion.
    pub motion: Motion,
    /// Attribute rule.
    pub role: Role,
}

impl Object {
    /// The attribute name at a given speed (None for kinds without attributes).
    pub fn attribute(&self, speed: f64) -> Option<&'static str> {
        match self.role {
            Role::Traffic if self.kind.is_vehicle() => {
                Some(if speed > 0.5 { "vehicle.moving" } else { "vehicle.stopped" })
            }
            Role::Parked if self.kind.is_vehicle() => Some("vehicle.parked"),
            Role::Ridden | Role::Traffic if self.kind.is_cycle() => Some("cycle.with_rider"),
            Role::Unridden | Role::Parked if self.kind.is_cycle() => Some("cycle.without_rider"),
            Role::Walker if self.kind.is_pedestrian() => {
                Some(if speed > 0.3 { "pedestrian.moving" } else { "pedestrian.standing" })
            }
            Role::Sitting if self.kind.is_pedestrian() => Some("pedestrian.sitting_lying_down"),
            _ => None,
        }
    }

    /// The box centre (scene frame), yaw and speed at `tau`.
    pub fn box_at(&self, tau: f64) -> (DVec3, f64, f64) {
        let (p, yaw, v) = self.motion.at(tau);
        (DVec3::new(p.x, p.y, self.size.z / 2.0 - BOX_SINK), yaw, v)
    }
}

/// Unannotated scenery.
#[derive(Debug, Clone, Copy)]
pub enum PropKind {
    /// A building block; `variant` picks the facade.
    Building,
    /// A street lamp.
    Lamp,
    /// A traffic-light pole facing `yaw`.
    TrafficLight,
    /// A tree.
    Tree,
}

/// One piece of scenery (static): footprint centre, yaw, size `[w, l, h]` (w across, l along
/// the yaw direction).
#[derive(Debug, Clone, Copy)]
pub struct Prop {
    /// Kind.
    pub kind: PropKind,
    /// Ground position.
    pub pos: DVec2,
    /// Heading of the length axis.
    pub yaw: f64,
    /// `[w, l, h]`.
    pub size: DVec3,
    /// Appearance.
    pub look: Look,
}

/// Lighting of a scene.
#[derive(Debug, Clone, Copy)]
pub struct Lighting {
    /// Unit vector towards the sun (scene frame).
    pub sun_dir: DVec3,
    /// Sun colour x strength.
    pub sun: [f32; 3],
    /// Ambient (sky) light.
    pub ambient: [f32; 3],
    /// Sky colour at the horizon.
    pub sky_horizon: [f32; 3],
    /// Sky colour at the zenith.
    pub sky_zenith: [f32; 3],
    /// Haze colour and the distance scale of the haze (m).
    pub haze: [f32; 3],
    /// Haze distance scale.
    pub haze_dist: f32,
    /// Night: only lamps, lit windows and vehicle lights are bright.
    pub night: bool,
    /// Rain: wet (darker, sky-reflecting) ground, rain streaks, short haze.
    pub rain: bool,
}

/// A generated scene.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Index (0-based); the name is `scene-{index+1:04}`.
    pub index: usize,
    /// nuScenes-style location name.
    pub location: &'static str,
    /// Scene frame origin in the global frame.
    pub origin: DVec2,
    /// Road centreline.
    pub route: Route,
    /// Extent of the centreline that carries road geometry.
    pub s_range: (f64, f64),
    /// Road cross-section.
    pub road: RoadSpec,
    /// Crossing roads.
    pub intersections: Vec<Intersection>,
    /// Crosswalk bands along the route: (s_from, s_to).
    pub crosswalks: Vec<(f64, f64)>,
    /// The ego vehicle's trajectory (position of the ego frame origin, heading).
    pub ego: Track,
    /// Key-frame times (scene time, seconds).
    pub sample_tau: Vec<f64>,
    /// Absolute timestamp (µs) of scene time 0.
    pub t0_us: i64,
    /// Annotated objects.
    pub objects: Vec<Object>,
    /// Unannotated scenery.
    pub props: Vec<Prop>,
    /// Lighting.
    pub light: Lighting,
    /// A nuScenes-style description.
    pub description: String,
    /// Salt for the scene's textures.
    pub salt: u32,
}

/// The four nuScenes locations (left-hand traffic in Singapore).
pub const LOCATIONS: [(&str, bool); 4] = [
    ("boston-seaport", false),
    ("singapore-onenorth", true),
    ("singapore-queenstown", true),
    ("singapore-hollandvillage", true),
];

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller.
    let u1: f64 = rng.random_range(1e-12..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

fn pick<T: Copy>(rng: &mut ChaCha8Rng, items: &[(T, f64)]) -> T {
    let total: f64 = items.iter().map(|i| i.1).sum();
    let mut x = rng.random_range(0.0..total);
    for &(it, w) in items {
        if x < w {
            return it;
        }
        x -= w;
    }
    items[items.len() - 1].0
}

fn jitter_color(rng: &mut ChaCha8Rng, c: [f32; 3], a: f32) -> [f32; 3] {
    let s: f32 = 1.0 + rng.random_range(-a..a);
    [(c[0] * s).clamp(0.0, 1.0), (c[1] * s).clamp(0.0, 1.0), (c[2] * s).clamp(0.0, 1.0)]
}

fn sample_size(rng: &mut ChaCha8Rng, kind: Kind) -> DVec3 {
    let (m, s) = kind.size_distribution();
    let z = normal(rng).clamp(-2.0, 2.0);
    // Sizes are correlated (big vehicles are big in every direction), plus some independent noise.
    let f = |i: usize, rng: &mut ChaCha8Rng| {
        let e = 0.7 * z + 0.3 * normal(rng).clamp(-2.0, 2.0);
        (m[i] + s[i] * e).max(m[i] * 0.55)
    };
    DVec3::new(f(0, rng), f(1, rng), f(2, rng))
}

const CAR_COLORS: [([f32; 3], f64); 10] = [
    ([0.92, 0.92, 0.93], 0.24),
    ([0.08, 0.08, 0.09], 0.18),
    ([0.62, 0.63, 0.65], 0.16),
    ([0.38, 0.39, 0.41], 0.12),
    ([0.62, 0.08, 0.07], 0.07),
    ([0.10, 0.20, 0.48], 0.08),
    ([0.12, 0.30, 0.18], 0.03),
    ([0.75, 0.68, 0.52], 0.04),
    ([0.85, 0.55, 0.10], 0.03),
    ([0.35, 0.55, 0.75], 0.05),
];

const CLOTHES: [[f32; 3]; 10] = [
    [0.1, 0.1, 0.12],
    [0.85, 0.85, 0.85],
    [0.15, 0.22, 0.45],
    [0.55, 0.1, 0.1],
    [0.3, 0.3, 0.32],
    [0.45, 0.35, 0.25],
    [0.2, 0.4, 0.25],
    [0.75, 0.6, 0.2],
    [0.5, 0.5, 0.65],
    [0.65, 0.3, 0.45],
];

const SKIN: [[f32; 3]; 4] = [[0.93, 0.76, 0.62], [0.78, 0.57, 0.42], [0.55, 0.38, 0.26], [0.36, 0.24, 0.17]];

fn look(rng: &mut ChaCha8Rng, kind: Kind) -> Look {
    let salt: u32 = rng.random();
    let cloth = |rng: &mut ChaCha8Rng| { let __c = CLOTHES[rng.random_range(0..CLOTHES.len())]; jitter_color(rng, __c, 0.15) };
    let (c0, c1, c2, variant) = match kind {
        Kind::Car => {
            let c = { let __c = pick(rng, &CAR_COLORS); jitter_color(rng, __c, 0.08) };
            let v = pick(rng, &[(0u32, 0.45), (1, 0.3), (2, 0.15), (3, 0.1)]);
            (c, [0.1, 0.1, 0.1], [0.0; 3], v)
        }
        Kind::Truck => {
            let cab = { let __c = pick(rng, &CAR_COLORS); jitter_color(rng, __c, 0.1) };
            let boxc = { let __c = pick(rng, &[([0.9, 0.9, 0.88], 0.5), ([0.7, 0.15, 0.1], 0.15), ([0.2, 0.35, 0.6], 0.15), ([0.55, 0.55, 0.5], 0.2)]); jitter_color(rng, __c, 0.08) };
            let v = pick(rng, &[(0u32, 0.6), (1, 0.25), (2, 0.15)]);
            (cab, boxc, [0.0; 3], v)
        }
        Kind::BusRigid | Kind::BusBendy => {
            let c = pick(rng, &[([0.85, 0.2, 0.15], 0.3), ([0.2, 0.55, 0.3], 0.25), ([0.92, 0.92, 0.9], 0.25), ([0.2, 0.35, 0.7], 0.2)]);
            (jitter_color(rng, c, 0.06), [0.85, 0.85, 0.85], [0.0; 3], 0)
        }
        Kind::Trailer => {
            let c = pick(rng, &[([0.85, 0.85, 0.82], 0.4), ([0.6, 0.2, 0.12], 0.2), ([0.15, 0.3, 0.55], 0.2), ([0.4, 0.45, 0.4], 0.2)]);
            (jitter_color(rng, c, 0.08), [0.2, 0.2, 0.2], [0.0; 3], rng.random_range(0..2))
        }
        Kind::Construction => {
            let c = pick(rng, &[([0.95, 0.72, 0.08], 0.6), ([0.95, 0.45, 0.05], 0.3), ([0.85, 0.85, 0.2], 0.1)]);
            (jitter_color(rng, c, 0.06), [0.15, 0.15, 0.15], [0.0; 3], rng.random_range(0..2))
        }
        Kind::Adult | Kind::Child | Kind::Police | Kind::Worker => {
            let skin = { let __c = SKIN[rng.random_range(0..SKIN.len())]; jitter_color(rng, __c, 0.05) };
            let (top, bottom) = match kind {
                Kind::Worker => ([1.0, 0.55, 0.05], cloth(rng)),
                Kind::Police => ([0.1, 0.15, 0.35], [0.08, 0.1, 0.2]),
                _ => (cloth(rng), cloth(rng)),
            };
            (top, bottom, skin, rng.random_range(0..3))
        }
        Kind::Motorcycle => {
            let c = { let __c = pick(rng, &CAR_COLORS); jitter_color(rng, __c, 0.1) };
            (c, cloth(rng), { let __c = SKIN[rng.random_range(0..SKIN.len())]; jitter_color(rng, __c, 0.05) }, rng.random_range(0..2))
        }
        Kind::Bicycle => {
            let c = { let __c = pick(rng, &[([0.1, 0.1, 0.1], 0.3), ([0.7, 0.1, 0.1], 0.2), ([0.1, 0.3, 0.7], 0.2), ([0.85, 0.85, 0.85], 0.15), ([0.2, 0.6, 0.3], 0.15)]); jitter_color(rng, __c, 0.1) };
            (c, cloth(rng), { let __c = SKIN[rng.random_range(0..SKIN.len())]; jitter_color(rng, __c, 0.05) }, rng.random_range(0..2))
        }
        Kind::Cone => ([1.0, 0.4, 0.05], [0.95, 0.95, 0.95], [0.1, 0.1, 0.1], rng.random_range(0..2)),
        Kind::Barrier => {
            let v = pick(rng, &[(0u32, 0.45), (1, 0.35), (2, 0.2)]);
            let c = match v {
                0 => jitter_color(rng, [0.72, 0.71, 0.68], 0.06),
                1 => pick(rng, &[([0.9, 0.15, 0.1], 0.5), ([1.0, 0.5, 0.05], 0.3), ([0.95, 0.95, 0.95], 0.2)]),
                _ => [0.9, 0.1, 0.1],
            };
            (c, [0.95, 0.95, 0.95], [0.2, 0.2, 0.2], v)
        }
        Kind::Animal => ({ let __c = pick(rng, &[([0.45, 0.3, 0.15], 0.5), ([0.1, 0.08, 0.06], 0.25), ([0.85, 0.75, 0.55], 0.25)]); jitter_color(rng, __c, 0.1) }, [0.2, 0.15, 0.1], [0.0; 3], 0),
        Kind::Debris => (jitter_color(rng, [0.42, 0.33, 0.22], 0.2), [0.25, 0.3, 0.15], [0.1, 0.1, 0.1], rng.random_range(0..2)),
        Kind::Pushable => ({ let __c = pick(rng, &[([0.1, 0.35, 0.15], 0.4), ([0.15, 0.15, 0.17], 0.3), ([0.15, 0.3, 0.6], 0.3)]); jitter_color(rng, __c, 0.08) }, [0.1, 0.1, 0.1], [0.0; 3], 0),
        Kind::BicycleRack => ([0.6, 0.62, 0.65], [0.3, 0.3, 0.3], [0.0; 3], 0),
    };
    Look { c0, c1, c2, variant, salt }
}

/// A vehicle or two-wheeler in a simulated lane.
struct LaneVeh {
    obj: Option<usize>,
    sigma: f64,
    v: f64,
    v_des: f64,
    len: f64,
    /// A towed trailer (object index, its length).
    tow: Option<(usize, f64)>,
}

/// A straight or route-following lane with its stop lines.
struct Lane {
    /// Maps lane coordinate -> (position, heading).
    geom: LaneGeom,
    /// Stop lines: (sigma of the stop line, red windows).
    stops: Vec<(f64, Vec<(f64, f64)>)>,
    vehs: Vec<LaneVeh>,
}

enum LaneGeom {
    /// Along the route at lateral offset `d`; `forward` = along +s.
    Route { d: f64, forward: bool },
    /// A straight line from `p0` along `dir` (unit).
    Line { p0: DVec2, dir: DVec2 },
}

impl LaneGeom {
    fn pose(&self, route: &Route, sigma: f64) -> (DVec2, f64) {
        match *self {
            LaneGeom::Route { d, forward } => {
                let s = if forward { sigma } else { -sigma };
                let (p, h) = route.pose(s);
                let p = p + DVec2::new(-h.sin(), h.cos()) * d;
                (p, if forward { h } else { h + PI })
            }
            LaneGeom::Line { p0, dir } => (p0 + dir * sigma, dir.y.atan2(dir.x)),
        }
    }
}

/// Simulates a lane from `t_start` to `t_end`: returns, per vehicle, (sigma, v) at every
/// [`TRACK_DT`] step from `t_rec` on.
fn simulate_lane(lane: &mut Lane, t_start: f64, t_rec: f64, t_end: f64) -> Vec<Vec<(f64, f64)>> {
    lane.vehs.sort_by(|a, b| b.sigma.total_cmp(&a.sigma));
    let n = lane.vehs.len();
    let mut out = vec![Vec::new(); n];
    let steps = ((t_end - t_start) / TRACK_DT).ceil() as usize + 1;
    let rec_from = ((t_rec - t_start) / TRACK_DT).round() as usize;
    let (acc, dec, min_gap) = (2.0, 3.5, 2.5);
    for step in 0..steps {
        let t = t_start + step as f64 * TRACK_DT;
        if step >= rec_from {
            for (i, v) in lane.vehs.iter().enumerate() {
                out[i].push((v.sigma, v.v));
            }
        }
        for i in 0..n {
            let (lead_rear, lead_v) = if i > 0 {
                let l = &lane.vehs[i - 1];
                let tow = l.tow.map(|t| t.1 + 0.5).unwrap_or(0.0);
                (Some(l.sigma - l.len / 2.0 - tow), l.v)
            } else {
                (None, 0.0)
            };
            let me = &lane.vehs[i];
            let front = me.sigma + me.len / 2.0;
            let mut target = me.v_des;
            if let Some(rear) = lead_rear {
                let gap = rear - front - min_gap;
                let vs = if gap > 0.0 { (lead_v * lead_v + 2.0 * dec * gap).sqrt() } else { 0.0 };
                target = target.min(vs);
            }
            for (stop, reds) in &lane.stops {
                let red = reds.iter().any(|&(a, b)| t >= a && t < b);
                let dist = stop - front;
                if red && dist > -0.5 && dist < 60.0 {
                    // Stop if it can; otherwise it runs the amber.
                    if me.v * me.v / (2.0 * 6.0) <= dist.max(0.0) + 0.5 {
                        target = target.min((2.0 * dec * dist.max(0.0)).sqrt() * 0.9);
                    }
                }
            }
            let v = me.v;
            let nv = if target > v { (v + acc * TRACK_DT).min(target) } else { (v - 8.0 * TRACK_DT).max(target) };
            let nv = nv.max(0.0);
            let m = &mut lane.vehs[i];
            m.sigma += 0.5 * (v + nv) * TRACK_DT;
            m.v = nv;
        }
    }
    out
}

struct Builder<'a> {
    rng: &'a mut ChaCha8Rng,
    objects: Vec<Object>,
    props: Vec<Prop>,
}

impl Builder<'_> {
    fn add(&mut self, kind: Kind, size: DVec3, motion: Motion, role: Role) -> usize {
        let look = look(self.rng, kind);
        self.objects.push(Object { kind, size, look, motion, role });
        self.objects.len() - 1
    }
    fn add_static(&mut self, kind: Kind, size: DVec3, pos: DVec2, yaw: f64, role: Role) -> usize {
        self.add(kind, size, Motion::Static { pos, yaw }, role)
    }
}

/// Scene-level options the world needs.
#[derive(Debug, Clone, Copy)]
pub struct SceneParams {
    /// The dataset seed.
    pub seed: u64,
    /// Scene index.
    pub index: usize,
    /// Number of key frames.
    pub samples: usize,
}

/// Generates the world of one scene (deterministic in `params`).
pub fn generate_scene(params: SceneParams) -> Scene {
    let mut rng = rng::stream(params.seed, &[1, params.index as u64]);
    let rng = &mut rng;
    let (location, left_hand) = LOCATIONS[rng.random_range(0..LOCATIONS.len())];
    let duration = (params.samples.max(1) - 1) as f64 * 0.5;
    // Key frames at ~2 Hz with a little jitter.
    let mut sample_tau = Vec::with_capacity(params.samples);
    let mut t = 0.0f64;
    for k in 0..params.samples {
        if k > 0 {
            t += KEYFRAME_US as f64 / 1e6 + rng.random_range(-0.004..0.004);
        }
        sample_tau.push((t * 1e6).round() / 1e6);
    }
    let t_end = sample_tau.last().copied().unwrap_or(0.0) + 0.5;

    // --- Ego behaviour.
    let mode = pick(rng, &[(0u32, 0.45), (1, 0.3), (2, 0.12), (3, 0.13)]); // cruise, stop at light, stationary, slow
    let v_ego = match mode {
        0 => rng.random_range(6.0..13.0),
        1 => rng.random_range(6.0..11.0),
        2 => 0.0,
        _ => rng.random_range(2.0..5.0),
    };
    let travel = v_ego * duration + 30.0;

    // --- Road.
    let lanes = if rng.random_bool(0.55) { 2 } else { 1 };
    let road = RoadSpec {
        lanes,
        lane_w: rng.random_range(3.2..3.7),
        bike_w: if rng.random_bool(0.35) { 1.6 } else { 0.0 },
        parking_w: if rng.random_bool(0.7) { 2.4 } else { 0.0 },
        sidewalk_w: rng.random_range(2.8..4.5),
        left_hand,
    };
    let hw = road.half_width();
    let s_lo = -160.0;
    let s_hi = travel + 160.0;
    let mut segs = Vec::new();
    let h0: f64 = rng.random_range(-PI..PI);
    let mut seg = Seg { s0: s_lo, len: -s_lo + rng.random_range(25.0..70.0), p0: DVec2::ZERO, h0, k: 0.0 };
    // Place the ego start (s = 0) at the scene origin.
    let start_shift = arc_point(&seg, -s_lo).0;
    seg.p0 -= start_shift;
    segs.push(seg);
    let curvy = rng.random_bool(0.5);
    while segs.last().map(|g| g.s0 + g.len).unwrap_or(0.0) < s_hi {
        let last = segs[segs.len() - 1];
        let (p, h) = arc_point(&last, last.len);
        let s0 = last.s0 + last.len;
        let arc = last.k == 0.0 && rng.random_bool(if curvy { 0.6 } else { 0.25 });
        let next = if arc {
            let r: f64 = rng.random_range(45.0..180.0);
            let ang: f64 = rng.random_range(0.25..1.2);
            let k = if rng.random_bool(0.5) { 1.0 / r } else { -1.0 / r };
            Seg { s0, len: ang * r, p0: p, h0: h, k }
        } else {
            Seg { s0, len: rng.random_range(50.0..160.0), p0: p, h0: h, k: 0.0 }
        };
        segs.push(next);
    }
    let route = Route { segs };

    // --- Intersections on straights.
    let mut intersections = Vec::new();
    let mut s = rng.random_range(-40.0..60.0);
    if mode == 1 || mode == 2 {
        // The ego approaches (or waits at) a red light.
        s = if mode == 2 { rng.random_range(8.0..25.0) } else { v_ego * rng.random_range(2.0..5.0) + 20.0 };
    }
    while s < s_hi - 60.0 {
        let lanes_x = if rng.random_bool(0.6) { 1 } else { 2 };
        let xhw = lanes_x as f64 * 3.4 + rng.random_range(0.0..1.5);
        if route.on_straight(s, xhw + 20.0) {
            let red = if (mode == 1 || mode == 2) && intersections.is_empty() {
                Some((-30.0, rng.random_range(0.6..1.0) * duration + 6.0))
            } else if rng.random_bool(0.4) {
                let a = rng.random_range(-10.0..duration.max(1.0));
                Some((a, a + rng.random_range(6.0..20.0)))
            } else {
                None
            };
            intersections.push(Intersection { s, half_width: xhw, lanes: lanes_x, red });
            s += rng.random_range(90.0..200.0);
        } else {
            s += 15.0;
        }
    }
    let mut crosswalks = Vec::new();
    for x in &intersections {
        crosswalks.push((x.s - x.half_width - 4.0, x.s - x.half_width - 1.0));
        crosswalks.push((x.s + x.half_width + 1.0, x.s + x.half_width + 4.0));
    }
    let in_junction = |s: f64, margin: f64| {
        intersections.iter().any(|x| (s - x.s).abs() < x.half_width + 4.5 + margin)
    };
    // Works zones (side, start, length), chosen before the parked cars so these leave room.
    let n_works = pick(rng, &[(0usize, 0.25), (1, 0.5), (2, 0.25)]);
    let mut works: Vec<(f64, f64, f64)> = Vec::new();
    for _ in 0..n_works {
        let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let s0: f64 = rng.random_range(-50.0..travel + 50.0);
        let len: f64 = rng.random_range(15.0..40.0);
        if (0..=4).any(|i| in_junction(s0 + len * i as f64 / 4.0, 3.0)) {
            continue;
        }
        works.push((side, s0, len));
    }
    let in_works = |side: f64, s: f64| works.iter().any(|w| w.0 == side && s > w.1 - 4.0 && s < w.1 + w.2 + 4.0);

    let mut b = Builder { rng, objects: Vec::new(), props: Vec::new() };
    let t_sim0 = -12.0;
    let t_rec = -1.0;

    // --- Traffic lanes along the route (ego in the outer or inner forward lane).
    let ego_lane = b.rng.random_range(0..lanes);
    let mut ego_track: Option<Track> = None;
    let mut lane_list: Vec<Lane> = Vec::new();
    for forward in [true, false] {
        for li in 0..lanes {
            let d = road.lane_d(li, forward);
            let mut stops = Vec::new();
            for x in &intersections {
                if let Some(r) = x.red {
                    let sig = if forward { x.s - x.half_width - 4.5 } else { -(x.s + x.half_width + 4.5) };
                    stops.push((sig, vec![r]));
                }
            }
            let mut lane = Lane { geom: LaneGeom::Route { d, forward }, stops, vehs: Vec::new() };
            let is_ego_lane = forward && li == ego_lane;
            let lane_speed = if is_ego_lane { v_ego } else { b.rng.random_range(5.0..13.0) * if mode == 3 { 0.5 } else { 1.0 } };
            if is_ego_lane {
                lane.vehs.push(LaneVeh { obj: None, sigma: 0.0 - lane_speed * (t_rec - t_sim0) * 0.0, v: lane_speed, v_des: lane_speed, len: 4.9, tow: None });
            }
            // Vehicles spread over the lane from far behind to far ahead (in lane coordinates).
            let span = (s_lo + 20.0, s_hi - 20.0);
            let density = b.rng.random_range(0.6..1.4);
            let mut sig = if forward { span.0 } else { -span.1 };
            let sig_end = if forward { span.1 } else { -span.0 };
            while sig < sig_end {
                sig += b.rng.random_range(10.0..45.0) / density;
                if is_ego_lane && (sig - 0.0).abs() < 14.0 {
                    continue;
                }
                let kind = pick(b.rng, &[
                    (Kind::Car, 0.755), (Kind::Truck, 0.14), (Kind::BusRigid, 0.022), (Kind::BusBendy, 0.008),
                    (Kind::Motorcycle, 0.03), (Kind::Construction, 0.01), (Kind::Trailer, 0.035),
                ]);
                let v_des = (lane_speed * b.rng.random_range(0.85..1.1)).max(0.0);
                let v_des = if is_ego_lane { lane_speed } else { v_des };
                let (kind, tow) = if kind == Kind::Trailer { (Kind::Truck, true) } else { (kind, false) };
                // Leave room behind for the towed section.
                if tow {
                    sig += 14.0;
                } else if kind == Kind::BusBendy {
                    sig += 8.5;
                }
                let mut size = sample_size(b.rng, kind);
                if kind == Kind::Motorcycle {
                    size.z = b.rng.random_range(1.45..1.7);
                }
                if kind == Kind::BusBendy {
                    size.y = 10.5;
                }
                let role = if kind == Kind::Motorcycle { Role::Ridden } else { Role::Traffic };
                let oi = b.add_static(kind, size, DVec2::ZERO, 0.0, role);
                if kind == Kind::Truck && tow {
                    b.objects[oi].look.variant = 2; // semi-tractor
                    b.objects[oi].size.y = b.rng.random_range(5.5..6.5);
                }
                let len = b.objects[oi].size.y;
                let tow_obj = if tow || kind == Kind::BusBendy {
                    let tk = if kind == Kind::BusBendy { Kind::BusBendy } else { Kind::Trailer };
                    let tsize = if tk == Kind::BusBendy { DVec3::new(size.x, 7.5, size.z) } else { sample_size(b.rng, Kind::Trailer) };
                    let ti = b.add_static(tk, tsize, DVec2::ZERO, 0.0, Role::Traffic);
                    if tk == Kind::BusBendy {
                        b.objects[ti].look = b.objects[oi].look;
                        b.objects[ti].look.variant = 1; // rear section
                    }
                    Some((ti, tsize.y))
                } else {
                    None
                };
                lane.vehs.push(LaneVeh { obj: Some(oi), sigma: sig, v: v_des, v_des, len, tow: tow_obj });
                sig += len;
            }
            // Shift the initial positions back so the simulation warm-up ends where they were placed.
            for v in &mut lane.vehs {
                v.sigma -= v.v * (t_rec - t_sim0);
            }
            lane_list.push(lane);
        }
    }
    // Crossing-road lanes.
    for x in &intersections {
        let (c, h) = route.pose(x.s);
        let dir = DVec2::new(-h.sin(), h.cos());
        let cross_red: Vec<(f64, f64)> = match x.red {
            Some((a, bb)) => vec![(-100.0, a + 2.0), (bb - 2.0, 100.0)],
            None => vec![(-100.0, 100.0)],
        };
        for sgn in [1.0, -1.0] {
            for li in 0..x.lanes {
                let off = (li as f64 + 0.5) * 3.4;
                let dd = dir * sgn;
                let side = if left_hand { 1.0 } else { -1.0 };
                let lat = DVec2::new(-dd.y, dd.x) * side * off;
                let p0 = c - dd * 150.0 + lat;
                let stop = 150.0 - hw - 4.5;
                let mut lane = Lane { geom: LaneGeom::Line { p0, dir: dd }, stops: vec![(stop, cross_red.clone())], vehs: Vec::new() };
                let speed = b.rng.random_range(6.0..12.0);
                let mut sig = b.rng.random_range(0.0..30.0);
                while sig < 290.0 {
                    let kind = pick(b.rng, &[(Kind::Car, 0.85), (Kind::Truck, 0.08), (Kind::BusRigid, 0.04), (Kind::Motorcycle, 0.03)]);
                    let mut size = sample_size(b.rng, kind);
                    if kind == Kind::Motorcycle {
                        size.z = b.rng.random_range(1.45..1.7);
                    }
                    let role = if kind == Kind::Motorcycle { Role::Ridden } else { Role::Traffic };
                    let oi = b.add_static(kind, size, DVec2::ZERO, 0.0, role);
                    lane.vehs.push(LaneVeh { obj: Some(oi), sigma: sig, v: speed, v_des: speed, len: size.y, tow: None });
                    sig += size.y + b.rng.random_range(8.0..40.0);
                }
                for v in &mut lane.vehs {
                    v.sigma -= v.v * (t_rec - t_sim0);
                }
                lane_list.push(lane);
            }
        }
    }
    // Simulate every lane and write the tracks.
    for lane in &mut lane_list {
        let states = simulate_lane(lane, t_sim0, t_rec, t_end + 0.5);
        for (vi, st) in states.iter().enumerate() {
            let veh = &lane.vehs[vi];
            let mk = |off: f64| -> Track {
                let states = st
                    .iter()
                    .map(|&(sig, v)| {
                        let (p, h) = lane.geom.pose(&route, sig - off);
                        [p.x, p.y, h, v]
                    })
                    .collect();
                Track { t0: t_rec, states }
            };
            match veh.obj {
                None => ego_track = Some(mk(0.0)),
                Some(oi) => {
                    b.objects[oi].motion = Motion::Track(mk(0.0));
                    if let Some((ti, tl)) = veh.tow {
                        b.objects[ti].motion = Motion::Track(mk(veh.len / 2.0 + 0.5 + tl / 2.0));
                    }
                }
            }
        }
    }

    // --- Parked vehicles along the parking strips.
    if road.parking_w > 0.0 {
        for side in [1.0, -1.0] {
            let d = side * (hw - road.parking_w / 2.0);
            let mut s = s_lo + 10.0;
            let occupancy = b.rng.random_range(0.25..0.6);
            while s < s_hi - 10.0 {
                let kind = pick(b.rng, &[(Kind::Car, 0.8), (Kind::Truck, 0.13), (Kind::Trailer, 0.02), (Kind::Motorcycle, 0.03), (Kind::Construction, 0.01), (Kind::BusRigid, 0.01)]);
                let size = sample_size(b.rng, kind);
                let size = if kind == Kind::Motorcycle { DVec3::new(size.x, size.y, b.rng.random_range(1.1..1.3)) } else { size };
                let len = size.y;
                s += len / 2.0;
                if !in_junction(s, len / 2.0 + 2.0) && !in_works(side, s) && b.rng.random_bool(occupancy) {
                    let pos = route.point(s, d + b.rng.random_range(-0.15..0.15));
                    let (_, h) = route.pose(s);
                    let facing = if (side > 0.0) == left_hand { h } else { h + PI };
                    let yaw = facing + b.rng.random_range(-0.04..0.04);
                    let size = if kind.is_vehicle() && size.x > road.parking_w + 0.6 { DVec3::new(road.parking_w + 0.4, size.y, size.z) } else { size };
                    b.add_static(kind, size, pos, yaw, Role::Parked);
                }
                s += len / 2.0 + b.rng.random_range(0.8..2.5);
            }
        }
    }

    // --- Sidewalk life.
    let walk_d = |side: f64, f: f64| side * (hw + 0.5 + f * (road.sidewalk_w - 1.0));
    let n_walkers = (travel / 100.0 * b.rng.random_range(6.0..17.0) + 6.0) as usize;
    for _ in 0..n_walkers {
        let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let kind = pick(b.rng, &[(Kind::Adult, 0.9), (Kind::Child, 0.05), (Kind::Police, 0.01), (Kind::Worker, 0.04)]);
        let size = sample_size(b.rng, kind);
        let d = walk_d(side, b.rng.random_range(0.0..1.0));
        let s0: f64 = b.rng.random_range(s_lo + 60.0..s_hi - 60.0);
        let v: f64 = b.rng.random_range(0.9..1.7) * if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let moving = b.rng.random_bool(0.72);
        let states = (0..((t_end + 0.5 - t_rec) / TRACK_DT) as usize + 2)
            .map(|i| {
                let t = t_rec + i as f64 * TRACK_DT;
                let s = if moving { s0 + v * t } else { s0 };
                let (p, h) = route.pose(s);
                let p = p + DVec2::new(-h.sin(), h.cos()) * d;
                let yaw = if moving { if v > 0.0 { h } else { h + PI } } else { h + side * PI / 2.0 + 0.4 };
                [p.x, p.y, yaw, if moving { v.abs() } else { 0.0 }]
            })
            .collect();
        b.add(kind, size, Motion::Track(Track { t0: t_rec, states }), Role::Walker);
    }
    // Groups standing at crosswalks, and crossers during the main road's red.
    for x in intersections.clone() {
        for cw in [-1.0, 1.0] {
            let s_cw = x.s + cw * (x.half_width + 2.5);
            let n = b.rng.random_range(0..4);
            for j in 0..n {
                let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let kind = if b.rng.random_bool(0.93) { Kind::Adult } else { Kind::Child };
                let size = sample_size(b.rng, kind);
                let s_p = s_cw + b.rng.random_range(-1.2..1.2);
                let v: f64 = b.rng.random_range(1.1..1.6);
                let d_start = side * (hw + 0.8 + 0.3 * j as f64);
                // They start across when the main road turns red (never without a red phase).
                let go = match x.red {
                    Some((a, _)) => a.max(-2.0) + 2.5 + b.rng.random_range(0.0..3.0),
                    None => 1e9,
                };
                let states = (0..((t_end + 0.5 - t_rec) / TRACK_DT) as usize + 2)
                    .map(|i| {
                        let t = t_rec + i as f64 * TRACK_DT;
                        let walked = if t > go { (t - go) * v } else { 0.0 };
                        let total = 2.0 * d_start.abs();
                        let w = walked.min(total);
                        let d = d_start - side * w;
                        let moving = t > go && walked < total;
                        let (p, h) = route.pose(s_p);
                        let p = p + DVec2::new(-h.sin(), h.cos()) * d;
                        let yaw = h - side * PI / 2.0;
                        [p.x, p.y, yaw, if moving { v } else { 0.0 }]
                    })
                    .collect();
                b.add(kind, size, Motion::Track(Track { t0: t_rec, states }), Role::Walker);
            }
        }
    }
    // Sitting people near the building line.
    for _ in 0..b.rng.random_range(0..3) {
        let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let s: f64 = b.rng.random_range(s_lo + 80.0..s_hi - 80.0);
        let size = DVec3::new(b.rng.random_range(0.55..0.75), b.rng.random_range(0.8..1.05), b.rng.random_range(1.1..1.35));
        let (_, h) = route.pose(s);
        let pos = route.point(s, side * (hw + road.sidewalk_w - 0.6));
        b.add_static(Kind::Adult, size, pos, h - side * PI / 2.0, Role::Sitting);
    }
    // Cyclists on the bike lane or the road edge, with riders.
    for _ in 0..b.rng.random_range(0..4) {
        let forward = b.rng.random_bool(0.5);
        let d = road.lane_d(0, forward).signum() * (road.lanes as f64 * road.lane_w + if road.bike_w > 0.0 { road.bike_w / 2.0 } else { -0.7 });
        let kind = if b.rng.random_bool(0.75) { Kind::Bicycle } else { Kind::Motorcycle };
        let mut size = sample_size(b.rng, kind);
        size.z = if kind == Kind::Bicycle { b.rng.random_range(1.6..1.85) } else { b.rng.random_range(1.45..1.7) };
        let v: f64 = if kind == Kind::Bicycle { b.rng.random_range(2.5..6.0) } else { b.rng.random_range(6.0..11.0) };
        let s0: f64 = b.rng.random_range(s_lo + 40.0..s_hi - 80.0);
        let states = (0..((t_end + 0.5 - t_rec) / TRACK_DT) as usize + 2)
            .map(|i| {
                let t = t_rec + i as f64 * TRACK_DT;
                let s = if forward { s0 + v * t } else { s0 - v * t };
                let (p, h) = route.pose(s);
                let p = p + DVec2::new(-h.sin(), h.cos()) * d;
                [p.x, p.y, if forward { h } else { h + PI }, v]
            })
            .collect();
        b.add(kind, size, Motion::Track(Track { t0: t_rec, states }), Role::Ridden);
    }
    // Bicycle racks with parked bicycles; parked motorcycles and bicycles on the sidewalk.
    let n_racks = pick(b.rng, &[(0usize, 0.6), (1, 0.32), (2, 0.08)]);
    for _ in 0..n_racks {
        let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let s: f64 = b.rng.random_range(-30.0..travel + 40.0);
        if in_junction(s, 6.0) {
            continue;
        }
        let nb = b.rng.random_range(2..7);
        let spacing = 0.75;
        let rack_w = nb as f64 * spacing + 0.4;
        let (_, h) = route.pose(s);
        let d = side * (hw + 0.3 + 1.0);
        let yaw_bike = h + side * PI / 2.0;
        let pos = route.point(s, d);
        // Rack box: length across the sidewalk (along the bikes), width along the road.
        b.add_static(Kind::BicycleRack, DVec3::new(rack_w, 2.0, 1.25), pos, yaw_bike, Role::Plain);
        for j in 0..nb {
            if b.rng.random_bool(0.2) {
                continue;
            }
            let off = (j as f64 - (nb - 1) as f64 / 2.0) * spacing;
            let p = route.point(s + off, d);
            let mut size = sample_size(b.rng, Kind::Bicycle);
            size.z = b.rng.random_range(1.0..1.15);
            size.y = size.y.min(1.85);
            let jit: f64 = b.rng.random_range(-0.1..0.1);
            b.add_static(Kind::Bicycle, size, p, yaw_bike + jit, Role::Unridden);
        }
    }
    for _ in 0..b.rng.random_range(0..4) {
        let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let s: f64 = b.rng.random_range(-40.0..travel + 40.0);
        if in_junction(s, 3.0) {
            continue;
        }
        let kind = if b.rng.random_bool(0.5) { Kind::Motorcycle } else { Kind::Bicycle };
        let mut size = sample_size(b.rng, kind);
        size.z = if kind == Kind::Bicycle { b.rng.random_range(1.0..1.15) } else { b.rng.random_range(1.1..1.3) };
        let (_, h) = route.pose(s);
        let pos = route.point(s, side * (hw + 0.9));
        b.add_static(kind, size, pos, h + side * 1.2, Role::Unridden);
    }

    // --- Works zones: a lane-edge closure with cones, barriers, a construction vehicle, workers.
    let mut has_works = false;
    for &(side, s0, len) in &works {
        has_works = true;
        // The closure takes the parking strip when there is one, else the sidewalk edge.
        let on_road = road.parking_w > 0.0;
        let d_edge = if on_road { side * (hw - road.parking_w - 0.1) } else { side * (hw + 0.25) };
        let mut s = s0;
        while s < s0 + len {
            let pos = route.point(s, d_edge);
            let size = sample_size(b.rng, Kind::Cone);
            let jit: f64 = b.rng.random_range(-PI..PI);
            b.add_static(Kind::Cone, size, pos, jit, Role::Plain);
            s += b.rng.random_range(2.5..4.5);
        }
        let mut s = s0 + 1.0;
        let variant_size = sample_size(b.rng, Kind::Barrier);
        while s < s0 + len - 1.0 {
            let (_, h) = route.pose(s);
            let mut size = variant_size;
            size.x = size.x.max(1.2);
            let pos = route.point(s, side * (hw + if on_road { 0.35 } else { 1.0 }));
            let jit: f64 = b.rng.random_range(-0.05..0.05);
            b.add_static(Kind::Barrier, size, pos, h + PI / 2.0 + jit, Role::Plain);
            s += size.x + b.rng.random_range(0.05..0.6);
        }
        if b.rng.random_bool(0.8) {
            let sc = s0 + len / 2.0;
            let (_, h) = route.pose(sc);
            let size = sample_size(b.rng, Kind::Construction);
            let d = if on_road { side * (hw - road.parking_w / 2.0) } else { side * (hw + 1.4 + size.x / 2.0) };
            let pos = route.point(sc, d);
            let jit: f64 = b.rng.random_range(-0.3..0.3);
            b.add_static(Kind::Construction, size, pos, h + jit, Role::Parked);
        }
        for _ in 0..b.rng.random_range(1..4) {
            let sc: f64 = s0 + b.rng.random_range(0.0..len);
            let size = sample_size(b.rng, Kind::Worker);
            let (_, h) = route.pose(sc);
            let pos = route.point(sc, side * (hw + 1.2));
            let jit: f64 = b.rng.random_range(-PI..PI);
            b.add_static(Kind::Worker, size, pos, h + jit, Role::Walker);
        }
    }
    // Median barriers on two-lane roads, and stray cones.
    if lanes == 2 && b.rng.random_bool(0.55) {
        let s0: f64 = b.rng.random_range(-60.0..travel);
        let len: f64 = b.rng.random_range(25.0..80.0);
        let mut size = sample_size(b.rng, Kind::Barrier);
        size.x = size.x.max(1.5);
        let mut s = s0;
        while s < s0 + len {
            if !in_junction(s, 2.0) {
                let (_, h) = route.pose(s);
                b.add_static(Kind::Barrier, size, route.point(s, 0.0), h + PI / 2.0, Role::Plain);
            }
            s += size.x + 0.1;
        }
    }
    // Barrier rows along a curb (pedestrian protection, closed sidewalks).
    if b.rng.random_bool(0.35) {
        let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let s0: f64 = b.rng.random_range(-60.0..travel);
        let len: f64 = b.rng.random_range(15.0..60.0);
        let mut size = sample_size(b.rng, Kind::Barrier);
        size.x = size.x.max(1.2);
        let mut s = s0;
        while s < s0 + len {
            if !in_junction(s, 2.0) {
                let (_, h) = route.pose(s);
                b.add_static(Kind::Barrier, size, route.point(s, side * (hw + 0.4)), h + PI / 2.0, Role::Plain);
            }
            s += size.x + 0.15;
        }
    }
    for _ in 0..b.rng.random_range(0..5) {
        let s: f64 = b.rng.random_range(-40.0..travel + 40.0);
        let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let size = sample_size(b.rng, Kind::Cone);
        let pos = route.point(s, side * (hw + b.rng.random_range(0.1..0.6)));
        let jit: f64 = b.rng.random_range(-PI..PI);
        b.add_static(Kind::Cone, size, pos, jit, Role::Plain);
    }
    // --- Distractors: bins, debris, a dog.
    for _ in 0..b.rng.random_range(0..5) {
        let s: f64 = b.rng.random_range(-40.0..travel + 40.0);
        let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let size = sample_size(b.rng, Kind::Pushable);
        let (_, h) = route.pose(s);
        let pos = route.point(s, side * (hw + road.sidewalk_w - 0.5));
        let jit: f64 = b.rng.random_range(-0.3..0.3);
        b.add_static(Kind::Pushable, size, pos, h + jit, Role::Plain);
    }
    for _ in 0..b.rng.random_range(0..3) {
        let s: f64 = b.rng.random_range(-40.0..travel + 40.0);
        let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let size = sample_size(b.rng, Kind::Debris);
        let pos = route.point(s, side * (hw - b.rng.random_range(0.3..1.2)));
        let jit: f64 = b.rng.random_range(-PI..PI);
        b.add_static(Kind::Debris, size, pos, jit, Role::Plain);
    }
    if b.rng.random_bool(0.15) {
        let side = if b.rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let s0: f64 = b.rng.random_range(-20.0..travel + 20.0);
        let size = sample_size(b.rng, Kind::Animal);
        let d = side * (hw + 1.0);
        let v = 1.3;
        let states = (0..((t_end + 0.5 - t_rec) / TRACK_DT) as usize + 2)
            .map(|i| {
                let t = t_rec + i as f64 * TRACK_DT;
                let (p, h) = route.pose(s0 + v * t);
                let p = p + DVec2::new(-h.sin(), h.cos()) * d;
                [p.x, p.y, h, v]
            })
            .collect();
        b.add(Kind::Animal, size, Motion::Track(Track { t0: t_rec, states }), Role::Plain);
    }

    // --- Scenery: buildings, trees, lamps, traffic lights.
    let tall = location != "boston-seaport";
    for side in [1.0, -1.0] {
        let mut s = s_lo;
        let setback = b.rng.random_range(0.5..5.0);
        while s < s_hi {
            let l: f64 = b.rng.random_range(10.0..35.0);
            let depth: f64 = b.rng.random_range(10.0..22.0);
            let sc = s + l / 2.0;
            let blocked = intersections.iter().any(|x| (sc - x.s).abs() < x.half_width + 5.0 + l / 2.0);
            if !blocked && b.rng.random_bool(0.85) {
                let (_, h) = route.pose(sc);
                let d = side * (hw + road.sidewalk_w + setback + depth / 2.0);
                let height = if tall { b.rng.random_range(8.0..45.0) } else { b.rng.random_range(5.0..22.0) };
                let lk = look_building(b.rng);
                b.props.push(Prop { kind: PropKind::Building, pos: route.point(sc, d), yaw: h, size: DVec3::new(depth, l, height), look: lk });
            }
            s += l + b.rng.random_range(0.0..6.0);
        }
        let mut s = s_lo + b.rng.random_range(0.0..10.0);
        let tree_gap = b.rng.random_range(7.0..16.0);
        while s < s_hi {
            if !in_junction(s, 2.0) && b.rng.random_bool(0.7) {
                let h = b.rng.random_range(4.0..9.0);
                let lk = Look { c0: jitter_color(b.rng, [0.2, 0.38, 0.14], 0.2), c1: [0.3, 0.22, 0.14], c2: [0.0; 3], variant: 0, salt: b.rng.random() };
                let r = b.rng.random_range(1.2..2.6);
                b.props.push(Prop { kind: PropKind::Tree, pos: route.point(s, side * (hw + 0.8)), yaw: 0.0, size: DVec3::new(2.0 * r, 2.0 * r, h), look: lk });
            }
            s += tree_gap;
        }
        let mut s = s_lo + b.rng.random_range(0.0..20.0);
        while s < s_hi {
            if !in_junction(s, 1.0) {
                let (_, h) = route.pose(s);
                let lk = Look { c0: [0.35, 0.36, 0.38], c1: [1.0, 0.95, 0.8], c2: [0.0; 3], variant: 0, salt: 0 };
                b.props.push(Prop { kind: PropKind::Lamp, pos: route.point(s, side * (hw + 0.35)), yaw: h + side * PI / 2.0 + PI, size: DVec3::new(0.22, 0.22, 8.0), look: lk });
            }
            s += 30.0;
        }
    }
    for x in &intersections {
        for (cs, side) in [(-1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (1.0, -1.0)] {
            let s = x.s + cs * (x.half_width + 4.8);
            let (_, h) = route.pose(s);
            let lk = Look { c0: [0.2, 0.2, 0.2], c1: [0.1, 0.8, 0.2], c2: [0.9, 0.1, 0.1], variant: 0, salt: 0 };
            let facing = if cs < 0.0 { h + PI } else { h };
            b.props.push(Prop { kind: PropKind::TrafficLight, pos: route.point(s, side * (hw + 0.4)), yaw: facing, size: DVec3::new(0.3, 0.3, 5.5), look: lk });
        }
        // Buildings along the crossing road, beyond the main road's building line.
        let (c, h) = route.pose(x.s);
        let dir = DVec2::new(-h.sin(), h.cos());
        let along = DVec2::new(h.cos(), h.sin());
        for sgn in [1.0, -1.0] {
            for side in [1.0, -1.0] {
                let mut u = hw + road.sidewalk_w + 3.0;
                while u < 140.0 {
                    let l: f64 = b.rng.random_range(12.0..30.0);
                    let depth: f64 = b.rng.random_range(10.0..20.0);
                    let height = if tall { b.rng.random_range(8.0..40.0) } else { b.rng.random_range(5.0..20.0) };
                    let pos = c + dir * sgn * (u + l / 2.0) + along * side * (x.half_width + 3.5 + depth / 2.0);
                    let lk = look_building(b.rng);
                    b.props.push(Prop { kind: PropKind::Building, pos, yaw: h + PI / 2.0, size: DVec3::new(depth, l, height), look: lk });
                    u += l + b.rng.random_range(0.0..5.0);
                }
            }
        }
    }

    let Builder { objects, props, rng: brng } = b;
    let light = lighting(brng);
    let ego = ego_track.unwrap_or_else(|| Track { t0: t_rec, states: vec![[0.0, 0.0, h0, 0.0]] });
    let origin = DVec2::new(brng.random_range(300.0..2400.0), brng.random_range(300.0..2400.0));
    let t0_us = 1_531_000_000_000_000 + params.index as i64 * 1_800_000_000 + brng.random_range(0..600_000_000);
    let mut desc = Vec::new();
    if light.night {
        desc.push("Night");
    }
    if light.rain {
        desc.push("Rain");
    }
    match mode {
        0 => desc.push("Driving"),
        1 => desc.push("Stop at red light"),
        2 => desc.push("Wait at intersection"),
        _ => desc.push("Slow traffic"),
    }
    if route.segs.iter().any(|g| g.k != 0.0 && g.s0 < travel && g.s0 + g.len > 0.0) {
        desc.push("turn");
    }
    if !intersections.is_empty() {
        desc.push("intersection");
    }
    desc.push("peds");
    if road.parking_w > 0.0 {
        desc.push("parked cars");
    }
    if has_works {
        desc.push("construction zone, cones, barriers");
    }
    if n_racks > 0 {
        desc.push("bicycle rack");
    }
    let description = format!("Synthetic: {}", desc.join(", "));
    let salt = brng.random();
    Scene {
        index: params.index,
        location,
        origin,
        route,
        s_range: (s_lo, s_hi),
        road,
        intersections,
        crosswalks,
        ego,
        sample_tau,
        t0_us,
        objects,
        props,
        light,
        description,
        salt,
    }
}

fn look_building(rng: &mut ChaCha8Rng) -> Look {
    let wall = pick(rng, &[
        ([0.78, 0.74, 0.68], 0.3), ([0.62, 0.45, 0.36], 0.2), ([0.85, 0.85, 0.82], 0.2), ([0.5, 0.52, 0.55], 0.15), ([0.7, 0.62, 0.45], 0.15),
    ]);
    let glass = pick(rng, &[([0.2, 0.27, 0.35], 0.6), ([0.35, 0.42, 0.5], 0.25), ([0.15, 0.15, 0.18], 0.15)]);
    Look { c0: jitter_color(rng, wall, 0.1), c1: glass, c2: [0.0; 3], variant: rng.random_range(0..3), salt: rng.random() }
}

fn lighting(rng: &mut ChaCha8Rng) -> Lighting {
    let weather = pick(rng, &[(0u32, 0.45), (1, 0.25), (2, 0.1), (3, 0.1), (4, 0.1)]); // sunny, overcast, dusk, night, rain
    let az: f64 = rng.random_range(-PI..PI);
    let el: f64 = match weather {
        2 => rng.random_range(0.08..0.25),
        _ => rng.random_range(0.35..1.25),
    };
    let sun_dir = DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
    let e: f32 = rng.random_range(0.85..1.15);
    let (sun, ambient, hz, zn, haze, hd) = match weather {
        0 => ([0.75 * e, 0.72 * e, 0.66 * e], [0.42, 0.45, 0.5], [0.72, 0.8, 0.9], [0.3, 0.5, 0.85], [0.75, 0.8, 0.88], 260.0),
        1 => ([0.25 * e, 0.25 * e, 0.26 * e], [0.72, 0.73, 0.75], [0.78, 0.79, 0.8], [0.6, 0.62, 0.66], [0.75, 0.76, 0.78], 170.0),
        3 => ([0.05 * e, 0.05 * e, 0.06 * e], [0.11 * e, 0.11 * e, 0.14 * e], [0.07, 0.07, 0.11], [0.01, 0.01, 0.03], [0.05, 0.05, 0.07], 140.0),
        4 => ([0.08 * e, 0.08 * e, 0.09 * e], [0.5 * e, 0.51 * e, 0.55 * e], [0.56, 0.58, 0.61], [0.42, 0.44, 0.48], [0.58, 0.6, 0.63], 95.0),
        _ => ([0.7 * e, 0.45 * e, 0.25 * e], [0.3, 0.3, 0.38], [0.95, 0.62, 0.38], [0.25, 0.3, 0.55], [0.7, 0.55, 0.45], 200.0),
    };
    Lighting { sun_dir, sun, ambient, sky_horizon: hz, sky_zenith: zn, haze, haze_dist: hd, night: weather == 3, rain: weather == 4 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn route_is_continuous_across_segments() {
        for seed in 0..4 {
            let sc = generate_scene(SceneParams { seed, index: 0, samples: 10 });
            let (lo, hi) = sc.s_range;
            let mut s = lo - 5.0;
            let mut prev = sc.route.pose(s);
            while s < hi + 5.0 {
                s += 0.5;
                let cur = sc.route.pose(s);
                let step = (cur.0 - prev.0).length();
                assert!((step - 0.5).abs() < 1e-4, "seed {seed}: jump of {step} m at s = {s}");
                prev = cur;
            }
            assert!(sc.route.pose(0.0).0.length() < 1e-9, "the ego starts at the scene origin");
        }
    }

    #[test]
    fn vehicles_in_a_lane_keep_their_distance() {
        for seed in 0..6 {
            let sc = generate_scene(SceneParams { seed, index: 1, samples: 20 });
            let traffic: Vec<&Object> = sc.objects.iter().filter(|o| o.role == Role::Traffic && o.kind.is_vehicle()).collect();
            for &tau in &sc.sample_tau {
                let st: Vec<(DVec2, f64, f64)> = traffic.iter().map(|o| { let (p, y, _) = o.motion.at(tau); (p, y, o.size.y) }).collect();
                for i in 0..st.len() {
                    for j in i + 1..st.len() {
                        let (pi, yi, li) = st[i];
                        let (pj, yj, lj) = st[j];
                        let mut dy = (yi - yj).rem_euclid(2.0 * PI);
                        if dy > PI {
                            dy -= 2.0 * PI;
                        }
                        if dy.abs() > 0.05 {
                            continue;
                        }
                        let dir = DVec2::new(yi.cos(), yi.sin());
                        let d = pj - pi;
                        let lat = (d - dir * d.dot(dir)).length();
                        if lat > 1.0 {
                            continue;
                        }
                        let lon = d.dot(dir).abs();
                        assert!(lon >= (li + lj) / 2.0 - 0.05, "seed {seed} t {tau}: vehicles {lon:.2} m apart, lengths {li:.1} and {lj:.1}");
                    }
                }
            }
        }
    }

    #[test]
    fn attributes_follow_speed_and_role() {
        let o = |kind, role| Object { kind, size: DVec3::ONE, look: Look { c0: [0.0; 3], c1: [0.0; 3], c2: [0.0; 3], variant: 0, salt: 0 }, motion: Motion::Static { pos: DVec2::ZERO, yaw: 0.0 }, role };
        assert_eq!(o(Kind::Car, Role::Traffic).attribute(5.0), Some("vehicle.moving"));
        assert_eq!(o(Kind::Car, Role::Traffic).attribute(0.0), Some("vehicle.stopped"));
        assert_eq!(o(Kind::Truck, Role::Parked).attribute(0.0), Some("vehicle.parked"));
        assert_eq!(o(Kind::Bicycle, Role::Ridden).attribute(4.0), Some("cycle.with_rider"));
        assert_eq!(o(Kind::Motorcycle, Role::Unridden).attribute(0.0), Some("cycle.without_rider"));
        assert_eq!(o(Kind::Adult, Role::Walker).attribute(1.2), Some("pedestrian.moving"));
        assert_eq!(o(Kind::Child, Role::Walker).attribute(0.0), Some("pedestrian.standing"));
        assert_eq!(o(Kind::Adult, Role::Sitting).attribute(0.0), Some("pedestrian.sitting_lying_down"));
        assert_eq!(o(Kind::Cone, Role::Plain).attribute(0.0), None);
        assert_eq!(o(Kind::Barrier, Role::Plain).attribute(0.0), None);
        assert_eq!(o(Kind::Animal, Role::Plain).attribute(1.0), None);
    }
}
