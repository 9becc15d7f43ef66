//! Integration tests of bevcon-layers (one binary: fewer links on slow machines).

mod common;
mod ops;
mod sampling;
mod roi;
mod losses;
mod resnet;
