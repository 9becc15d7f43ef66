//! One module per subcommand family; each owns its argument structs and their validation.

pub mod data;
pub mod eval;
pub mod render;
pub mod synth;
