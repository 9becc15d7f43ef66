//! `bevcon eval` (owned by the evaluation work).

use anyhow::{bail, Result};

/// Arguments of `bevcon eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {}

/// Runs `bevcon eval`.
pub fn run(_a: EvalArgs) -> Result<()> {
    bail!("bevcon eval is not built yet")
}
