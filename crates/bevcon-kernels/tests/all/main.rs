//! Integration tests of bevcon-kernels (one binary: conv, norms, activations).

mod common;
mod conv;
mod norm;
mod act;
mod optim;
