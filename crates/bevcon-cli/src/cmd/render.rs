//! `bevcon data render` and `bevcon bench loader` (owned by the loader/render work).

use anyhow::{bail, Result};

/// Arguments of `bevcon data render`.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {}

/// Arguments of `bevcon bench loader`.
#[derive(clap::Args, Debug)]
pub struct BenchLoaderArgs {}

/// Runs `bevcon data render`.
pub fn render(_a: RenderArgs) -> Result<()> {
    bail!("bevcon data render is not built yet")
}

/// Runs `bevcon bench loader`.
pub fn bench_loader(_a: BenchLoaderArgs) -> Result<()> {
    bail!("bevcon bench loader is not built yet")
}
