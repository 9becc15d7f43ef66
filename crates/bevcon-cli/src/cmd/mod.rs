//! One module per subcommand family; each owns its argument structs and their validation.

pub mod ablate;
pub mod data;
pub mod eval;
pub mod grads;
pub mod model_eval;
pub mod predict;
pub mod render;
pub mod synth;
pub mod train;
