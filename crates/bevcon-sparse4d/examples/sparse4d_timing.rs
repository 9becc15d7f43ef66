//! Forward + backward time per sample of a Sparse4D config on this machine, with per-module
//! forward timers, and the process's peak memory.
//!
//! ```text
//! cargo run --release -p bevcon-sparse4d --example sparse4d_timing -- configs/synth/sparse4d_tiny.yaml [steps] [HxW]
//! ```
//! Images are random, batch 1, the config's cameras at its `input_hw` (or `HxW`); 20 random
//! boxes; the fallback grid anchors (the config's anchor file is not read).

use std::time::Instant;

use bevcon_core::detector::{Detector, DetectorInput, FrameInput};
use bevcon_core::rig::RigTensors;
use bevcon_core::targets::BoxTargets;
use bevcon_kernels::profile;
use bevcon_sparse4d::{Sparse4d, Sparse4dConfig};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde::Deserialize;

#[derive(Deserialize)]
struct Model {
    sparse4d: Sparse4dConfig,
}
#[derive(Deserialize)]
struct File {
    model: Model,
}

/// `n` cameras at 1.5 m height evenly spaced in yaw, fov 70 degrees.
fn ring_rig(n: usize, hw: (usize, usize), dev: &Device) -> candle_core::Result<RigTensors> {
    let (h, w) = (hw.0 as f64, hw.1 as f64);
    let f = w / 2.0 / (35f64.to_radians()).tan();
    let mut m = Vec::new();
    for i in 0..n {
        let yaw = i as f64 * std::f64::consts::TAU / n as f64;
        let (fw, rt) = ([yaw.cos(), yaw.sin(), 0.0], [yaw.sin(), -yaw.cos(), 0.0]);
        let rows = [
            [f * rt[0] + w / 2.0 * fw[0], f * rt[1] + w / 2.0 * fw[1], 0.0, 0.0],
            [h / 2.0 * fw[0], h / 2.0 * fw[1], -f, 1.5 * f],
            [fw[0], fw[1], 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        m.extend(rows.iter().flatten().map(|&x| x as f32));
    }
    let eye = |k: usize, d: usize| -> candle_core::Result<Tensor> { Tensor::eye(d, candle_core::DType::F32, dev)?.unsqueeze(0)?.broadcast_as((k, d, d))?.contiguous() };
    Ok(RigTensors {
        intrinsics: eye(n, 3)?.reshape((1, n, 3, 3))?,
        cam_to_bev: eye(n, 4)?.reshape((1, n, 4, 4))?,
        img_aug: eye(n, 3)?.reshape((1, n, 3, 3))?,
        bev_aug: eye(1, 4)?,
        bev_to_img: Tensor::from_vec(m, (1, n, 4, 4), dev)?,
        image_hw: hw,
    })
}

/// Peak resident memory of this process (`VmHWM`), GiB.
fn peak_gib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb / (1024.0 * 1024.0))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).map(String::as_str).unwrap_or("configs/synth/sparse4d_tiny.yaml");
    let steps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3);
    let file: File = serde_norway::from_str(&std::fs::read_to_string(path)?)?;
    let mut cfg = file.model.sparse4d;
    if let Some((h, w)) = args.get(3).and_then(|s| s.split_once('x')) {
        cfg.input_hw = Some([h.parse()?, w.parse()?]);
    }
    let [h, w] = cfg.input_hw.unwrap_or([640, 1600]);
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let model = Sparse4d::fresh(&cfg, &vm, &dev, None)?;
    let n = cfg.num_cams;
    let input = DetectorInput { current: FrameInput::new(Tensor::randn(0f32, 1f32, (1, n, 3, h, w), &dev)?, ring_rig(n, (h, w), &dev)?), previous: Vec::new() };
    let boxes: Vec<f32> = (0..20).flat_map(|i| [i as f32 * 2.5 - 25.0, 8.0 - i as f32, -0.5, 1.9, 4.5, 1.6, 0.1 * i as f32, 1.0, 0.0]).collect();
    let targets = vec![BoxTargets { boxes: Tensor::from_vec(boxes, (20, 9), &dev)?, labels: (0..20).map(|i| i % 10).collect(), velocity_valid: vec![true; 20], instance_ids: (0..20).collect() }];
    let nparams: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
    println!("config {path}: input {w}x{h} x {n} cameras, {} anchors x {} keypoints, {} decoder layers, {nparams} parameters", cfg.num_anchor, cfg.num_pts(), cfg.num_decoder);
    let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
    for s in 0..steps + 1 {
        profile::reset();
        profile::enable(s > 0);
        let t0 = Instant::now();
        let loss = model.losses(&input, &targets)?.total()?;
        let _ = loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        profile::enable(false);
        drop(loss.backward()?);
        let t2 = Instant::now();
        if s > 0 {
            fwd.push((t1 - t0).as_secs_f64());
            bwd.push((t2 - t1).as_secs_f64());
        }
        println!("step {s}{}: forward {:.3} s, backward {:.3} s", if s == 0 { " (warm-up)" } else { "" }, (t1 - t0).as_secs_f64(), (t2 - t1).as_secs_f64());
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!("mean over {steps} steps: forward {:.3} s + backward {:.3} s = {:.3} s per sample; peak resident memory {:.2} GiB", mean(&fwd), mean(&bwd), mean(&fwd) + mean(&bwd), peak_gib());
    println!("forward timers of the last step (nested names are inside their parents):");
    for (name, secs, calls) in profile::report() {
        println!("  {name:<24} {:>9.1} ms  ({calls} calls)", secs * 1e3);
    }
    Ok(())
}
