//! `bevcon data check | info | dump-annotations` and `bevcon bench index`.

use anyhow::{bail, Result};

/// Arguments of `bevcon data check`.
#[derive(clap::Args, Debug)]
pub struct CheckArgs {}
/// Arguments of `bevcon data info`.
#[derive(clap::Args, Debug)]
pub struct InfoArgs {}
/// Arguments of `bevcon data dump-annotations`.
#[derive(clap::Args, Debug)]
pub struct DumpArgs {}
/// Arguments of `bevcon bench index`.
#[derive(clap::Args, Debug)]
pub struct BenchIndexArgs {}

/// Runs `bevcon data check`.
pub fn check(_a: CheckArgs) -> Result<()> {
    bail!("not built yet")
}
/// Runs `bevcon data info`.
pub fn info(_a: InfoArgs) -> Result<()> {
    bail!("not built yet")
}
/// Runs `bevcon data dump-annotations`.
pub fn dump_annotations(_a: DumpArgs) -> Result<()> {
    bail!("not built yet")
}
/// Runs `bevcon bench index`.
pub fn bench_index(_a: BenchIndexArgs) -> Result<()> {
    bail!("not built yet")
}
