//! Integration tests of bevcon-kernels (one binary: conv, norms, activations).

mod act;
mod common;
mod conv;
mod norm;
mod optim;
