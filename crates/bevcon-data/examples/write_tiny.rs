//! Writes a `TinyWorld` dataset (see `bevcon_data::testkit`):
//! `cargo run -p bevcon-data --example write_tiny -- DIR [VERSION] [--trainval-scale]`.
//! The default world has sensor files; `--trainval-scale` writes the tables of a world as large
//! as real v1.0-trainval (no sensor files), for the reader's scale benchmark.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let scale = args.iter().any(|a| a == "--trainval-scale");
    let scenes = args.iter().position(|a| a == "--scenes").and_then(|i| args.get(i + 1)).map(|s| s.parse::<usize>()).transpose()?;
    let pos: Vec<&String> = args
        .iter()
        .enumerate()
        .filter(|(i, a)| !a.starts_with("--") && (*i == 0 || args[i - 1] != "--scenes"))
        .map(|(_, a)| a)
        .collect();
    let dir = pos.first().ok_or("usage: write_tiny DIR [VERSION] [--trainval-scale]")?;
    let version = pos.get(1).map(|s| s.as_str()).unwrap_or("v1.0-tiny");
    let mut world = if scale {
        bevcon_data::testkit::TinyWorld::trainval_scale()
    } else {
        bevcon_data::testkit::TinyWorld { sensor_files: true, ..Default::default() }
    };
    if let Some(n) = scenes {
        world.scenes = n;
    }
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
