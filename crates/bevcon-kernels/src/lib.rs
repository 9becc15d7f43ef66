//! Fast CPU kernels for bevcon.
