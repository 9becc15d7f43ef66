//! # bevcon-data
//!
//! Reads nuScenes exactly and feeds training: the table schema ([`tables`]), a streaming,
//! cached index of a version folder ([`index`]), the predefined and custom splits
//! ([`splits`]), geometry and boxes ([`geometry`], [`boxes`]), and dataset checks.
//!
//! ## The BEV frame
//! Every training target lives in one frame, the **BEV frame**: the ego frame at the sample's
//! `LIDAR_TOP` key frame (x forward, y left, z up, origin at the ego's reference point). Boxes
//! in it are upright (yaw about z only), with their *gravity centre* as the centre (as nuScenes
//! stores it), size `[w, l, h]` and velocity in the frame's xy plane. [`boxes`] converts
//! between it and global nuScenes boxes.
//!
//! This crate touches the file system (tables, sensor files, the index cache); it knows
//! nothing of models or tensors.

pub mod anchors;
pub mod boxes;
pub mod cache;
pub mod can_bus;
pub mod check;
pub mod error;
pub mod geometry;
pub mod index;
pub mod pipeline;
pub mod splits;
pub mod stats;
mod splits_table;
pub mod tables;
pub mod testkit;
pub mod token;

pub use error::{DataError, Problem, Result};
pub use index::{NuScenes, OpenOptions, CAMERAS, LIDAR};
pub use token::Token;
