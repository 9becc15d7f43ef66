//! `bevcon data synth` (owned by the synthetic-world work).

use anyhow::{bail, Result};

/// Arguments of `bevcon data synth`.
#[derive(clap::Args, Debug)]
pub struct SynthArgs {}

/// Runs `bevcon data synth`.
pub fn run(_a: SynthArgs) -> Result<()> {
    bail!("bevcon data synth is not built yet")
}
