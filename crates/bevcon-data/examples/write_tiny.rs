//! Writes a `TinyWorld` dataset (see `bevcon_data::testkit`):
//! `cargo run -p bevcon-data --example write_tiny -- DIR [VERSION] [--trainval-scale]`.
//! The default world has sensor files; `--trainval-scale` writes the tables of a world as large
//! as real v1.0-trainval (no sensor files), for the reader's scale benchmark.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let scale = args.iter().any(|a| a == "--trainval-scale");
    let pos: Vec<&String> = args.iter().filter(|a| !a.starts_with("--")).collect();
    let dir = pos.first().ok_or("usage: write_tiny DIR [VERSION] [--trainval-scale]")?;
    let version = pos.get(1).map(|s| s.as_str()).unwrap_or("v1.0-tiny");
    let world = if scale {
        bevcon_data::testkit::TinyWorld::trainval_scale()
    } else {
        bevcon_data::testkit::TinyWorld { sensor_files: true, ..Default::default() }
    };
    let t = std::time::Instant::now();
    let w = world.write(std::path::Path::new(dir.as_str()), version)?;
    println!(
        "wrote {} samples, {} annotations to {dir}/{version} in {:.1} s",
        w.samples.len(),
        w.annotations.len(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}
