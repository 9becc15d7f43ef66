//! The bevcon training engine.
