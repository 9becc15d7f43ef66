//! # bevcon-synth: a synthetic nuScenes world
//!
//! Writes a complete dataset in the real nuScenes v1.0 format — the 13 tables with their full
//! schema, `splits.json`, six JPEG cameras, a `LIDAR_TOP` point cloud per key frame and a map
//! placeholder — so that the whole toolkit (and the official devkit) can be run anywhere,
//! without nuScenes. Entry point: [`generate()`] with a [`SynthConfig`].
//!
//! ## The world model
//! * **Road** ([`world`]): a centreline of straights and arcs with 1 or 2 lanes per direction,
//!   optional bike lane and parking strip, sidewalks, intersections with crossing roads,
//!   crosswalks and traffic lights; left-hand traffic in the Singapore locations.
//! * **Ego**: drives a lane at 2-13 m/s, stops at red lights, waits, or crawls; key frames at
//!   ~2 Hz (±4 ms jitter), cameras fire 0.5-43 ms before the lidar as in the real rig, every
//!   sample_data has its own ego pose.
//! * **Traffic** is simulated lane by lane (car following, stop lines, queues), so vehicles are
//!   moving, stopped or parked for a reason; semi-tractors tow trailers, bendy buses have two
//!   sections; parked vehicles line the parking strips; pedestrians walk, stand, wait and cross
//!   (during the red phase), or sit; cyclists and motorcyclists ride with riders; bicycles and
//!   motorcycles stand parked without riders, bicycles in `static_object.bicycle_rack`s; works
//!   zones have cones, barriers, construction vehicles and workers; median barriers; stray
//!   cones; night and rain scenes; distractor categories (`animal`, `movable_object.debris`,
//!   `movable_object.pushable_pullable`, bicycle racks) are annotated as nuScenes does;
//!   buildings, trees, lamps and traffic lights are scenery (not annotated).
//! * **Sizes** follow nuScenes-like per-class distributions ([`catalog::Kind::size_distribution`]).
//!
//! ## Sensors
//! * **Cameras** ([`rig`]): the nuScenes rig (positions, yaws 0/±55/180/±110 deg, focal
//!   lengths 1266 / 809 px at 1600x900, scaled to the chosen size), with per-scene calibration
//!   noise. Images come from a z-buffered, perspective-correct rasteriser ([`render`]) of
//!   textured, shaded meshes ([`mesh`]: cars with cabins and wheels, buses with window bands,
//!   people with legs, arms and heads, striped cones, ...), with contact shadows, haze, per-scene
//!   lighting and weather, sensor noise and JPEG compression.
//! * **Lidar** ([`lidar`]): 32 beams (-30.67..+10.67 deg), 1,084 azimuth steps, 70 m, ±1 cm noise,
//!   ray-cast against the ground and the same objects' part boxes; points are written as
//!   float32 x 5 (x, y, z, intensity, ring) in the `LIDAR_TOP` frame.
//!
//! ## Guarantees
//! * **Determinism**: the same [`SynthConfig`] gives the same bytes (every random stream is
//!   derived from the seed and indices; parallel results are assembled in a fixed order).
//! * **Boxes**: translation = the box's geometric centre, size `[w, l, h]`, rotation
//!   `[w, x, y, z]` with the length along the box's x axis; each object's mesh lies inside its
//!   box with a 2.5 cm margin ([`mesh::FIT_MARGIN`]; the box starts 3 cm below the ground, [`world::BOX_SINK`]).
//! * `num_lidar_pts` = the number of written points (as float32, transformed with the written
//!   calibration and ego pose) inside the written box, bounds inclusive; `num_radar_pts` = 0
//!   (no radar is simulated). With `tables_only`, both the point count and the visibility come
//!   from [`lidar::estimate`] instead (no rendering, no ray casting per point).
//! * `visibility_token` = the bin of the visible fraction of the object's silhouette over the
//!   six cameras (z-buffer; `"1"` when it is in no image).
//! * Attributes follow from the motion and role ([`world::Object::attribute`]); cones,
//!   barriers and distractors have none.
//! * Tracks: instances link their annotations with prev/next in sample order;
//!   first/last/nbr_annotations agree; objects enter and leave the 62 m annotation range.
//! * Splits: `splits.json` holds `synth_train` and `synth_val` (held-out scenes).
//!
//! ## API
//! * [`generate()`] writes a dataset ([`SynthConfig`] in, [`Report`] with [`Stats`] out; a
//!   [`Progress`] callback after every key frame);
//! * [`render_sample_ids`] re-renders one key frame and returns each camera's object-id
//!   buffer ([`IdBuffer`]) — what the projection test checks boxes against;
//!   [`generate::write_mosaic`] writes the six cameras and their id buffers as one PNG;
//! * [`count_in_box`] is the `num_lidar_pts` rule (the devkit's inclusive `points_in_box`);
//! * the world, meshes, rasteriser and lidar are public modules for tests and tools
//!   ([`world::generate_scene`], [`mesh::object_mesh`], [`render::Frame`], [`lidar::scan`]).

#![warn(missing_docs)]

pub mod catalog;
pub mod config;
pub mod error;
pub mod generate;
pub mod lidar;
pub mod mesh;
pub mod render;
pub mod rig;
pub mod rng;
pub mod scenery;
pub mod stats;
pub mod world;

pub use config::SynthConfig;
pub use error::{Result, SynthError};
pub use generate::{count_in_box, generate, render_sample_ids, IdBuffer, Progress, Report};
pub use stats::Stats;
