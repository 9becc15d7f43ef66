//! Integration tests of bevcon-layers (one binary: fewer links on slow machines).
#![allow(clippy::cloned_ref_to_slice_refs, clippy::needless_range_loop)]

mod common;
mod configs;
mod ops;
mod sampling;
mod roi;
mod losses;
mod resnet;
mod paths;
mod voxel_pool;
mod deform_agg;
