//! Generates a dataset without the CLI (handy for quick runs and timing):
//! `cargo run --release -p bevcon-synth --example synth -- OUT SCENES SAMPLES WxH SEED [tables-only] [mosaic.png] [scene=N] [dump.json]`

use bevcon_synth::{generate, SynthConfig};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 6 {
        return Err("usage: synth OUT SCENES SAMPLES WxH SEED [tables-only] [mosaic.png] [dump.json]".into());
    }
    let mut cfg = SynthConfig::new(&a[1]);
    cfg.scenes = a[2].parse()?;
    cfg.samples_per_scene = a[3].parse()?;
    let (w, h) = SynthConfig::parse_size(&a[4])?;
    cfg.width = w;
    cfg.height = h;
    cfg.seed = a[5].parse()?;
    cfg.tables_only = a.iter().any(|s| s == "tables-only");
    cfg.dump_annotations = a.iter().find(|s| s.ends_with(".json")).map(Into::into);
    let t0 = Instant::now();
    let r = generate(&cfg, &|_| {})?;
    let s = t0.elapsed().as_secs_f64();
    println!("{} samples, {} images, {} annotations in {s:.2} s ({:.1} samples/s, {:.1} images/s)", r.samples, r.images, r.annotations, r.samples as f64 / s, r.images as f64 / s);
    println!("{}", r.stats);
    if let Some(p) = a.iter().find(|s| s.ends_with(".png")) {
        let scene = a.iter().find_map(|s| s.strip_prefix("scene=")).map(|s| s.parse()).transpose()?.unwrap_or(0);
        bevcon_synth::generate::write_mosaic(&cfg, scene, 0, std::path::Path::new(p))?;
    }
    Ok(())
}
