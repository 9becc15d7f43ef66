//! Per-op throughput of the conv / norm kernels on the reference net's shapes.
//!
//! `BEVCON_KERNELS_PROFILE=1 RAYON_NUM_THREADS=2 cargo run --release -p bevcon-kernels --example conv_shapes`
//! Prints ms and GFLOP/s per kernel (forward, grad input, grad weight) for each conv shape.

use candle_core::{DType, Device, Tensor, Var};

type R<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn main() -> R<()> {
    // (N, Cin, H, W, Cout, k, stride)
    let shapes = [(6, 32, 64, 176, 32, 3, 1), (6, 32, 64, 176, 64, 3, 2), (6, 64, 32, 88, 64, 3, 1), (6, 128, 16, 44, 128, 3, 1), (6, 256, 8, 22, 256, 3, 1), (6, 256, 64, 176, 64, 1, 1)];
    let reps = 3;
    for (n, c, h, w, o, kk, s) in shapes {
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (n, c, h, w), &Device::Cpu)?)?;
        let wt = Var::from_tensor(&Tensor::randn(0f32, 0.1, (o, c, kk, kk), &Device::Cpu)?)?;
        let _ = bevcon_kernels::profile_take();
        for _ in 0..reps {
            let y = bevcon_kernels::conv2d(x.as_tensor(), wt.as_tensor(), None, s, kk / 2, 1, 1)?;
            let g = y.sum_all()?.backward()?;
            drop(g);
        }
        let (oh, ow) = ((h + 2 * (kk / 2) - kk) / s + 1, (w + 2 * (kk / 2) - kk) / s + 1);
        let gflop = 2.0 * (n * o * oh * ow * c * kk * kk) as f64 / 1e9;
        print!("{n}x{c}x{h}x{w} -> {o} k{kk} s{s} ({gflop:.2} GFLOP each):");
        for (name, ms, _) in bevcon_kernels::profile_take() {
            if name.starts_with("bevcon-conv2d") {
                let ms = ms / reps as f64;
                print!("  {}: {ms:.1} ms {:.0} GF/s", name.trim_start_matches("bevcon-conv2d"), gflop / ms * 1e3);
            }
        }
        println!();
    }
    let _ = DType::F32;
    Ok(())
}
