//! Forward + backward time per sample of a BEVFormer config on this machine, with per-module
//! forward timers.
//!
//! ```text
//! cargo run --release -p bevcon-bevformer --example bevformer_timing -- configs/synth/bevformer_tiny.yaml [steps] [queue]
//! ```
//! Images are random, batch 1, 6 cameras at the config's `input_hw`; 10 random boxes. `queue`
//! adds `queue_length - 1` previous frames (the temporal queue, lifted without gradient).

use std::time::Instant;

use bevcon_bevformer::{BevFormer, BevFormerConfig};
use bevcon_kernels::profile;
use bevcon_core::detector::{Detector, DetectorInput, FrameInput};
use bevcon_core::rig::RigTensors;
use bevcon_core::targets::BoxTargets;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde::Deserialize;

#[derive(Deserialize)]
struct Model {
    bevformer: BevFormerConfig,
}
#[derive(Deserialize)]
struct File {
    model: Model,
}

fn ring_rig(n: usize, hw: (usize, usize), dev: &Device) -> candle_core::Result<RigTensors> {
    let (h, w) = (hw.0 as f64, hw.1 as f64);
    let f = w / 2.0 / (35f64.to_radians()).tan();
    let mut m = Vec::new();
    for i in 0..n {
        let yaw = i as f64 * 2.0 * std::f64::consts::PI / n as f64;
        let (fw, rt) = ([yaw.cos(), yaw.sin(), 0.0], [yaw.sin(), -yaw.cos(), 0.0]);
        // camera at 1.5 m height looking along yaw: rows (u d, v d, d, 1)
        let rows = [
            [f * rt[0] + w / 2.0 * fw[0], f * rt[1] + w / 2.0 * fw[1], 0.0, 0.0],
            [h / 2.0 * fw[0], h / 2.0 * fw[1], -f, 1.5 * f],
            [fw[0], fw[1], 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        m.extend(rows.iter().flatten().map(|&x| x as f32));
    }
    let eye3: Vec<f32> = (0..n).flat_map(|_| [1f32, 0., 0., 0., 1., 0., 0., 0., 1.]).collect();
    let eye4: Vec<f32> = (0..n).flat_map(|_| [1f32, 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.]).collect();
    Ok(RigTensors {
        intrinsics: Tensor::from_vec(eye3.clone(), (1, n, 3, 3), dev)?,
        cam_to_bev: Tensor::from_vec(eye4.clone(), (1, n, 4, 4), dev)?,
        img_aug: Tensor::from_vec(eye3, (1, n, 3, 3), dev)?,
        bev_aug: Tensor::from_vec(eye4[..16].to_vec(), (1, 4, 4), dev)?,
        bev_to_img: Tensor::from_vec(m, (1, n, 4, 4), dev)?,
        image_hw: hw,
    })
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).map(String::as_str).unwrap_or("configs/synth/bevformer_tiny.yaml");
    let steps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3);
    let queue = args.get(3).is_some_and(|s| s == "queue");
    let file: File = serde_norway::from_str(&std::fs::read_to_string(path)?)?;
    let cfg = file.model.bevformer;
    let [h, w] = cfg.input_hw.unwrap_or([480, 800]);
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let model = BevFormer::fresh(&cfg, &vm, &dev)?;
    let n = cfg.num_cams;
    let rig = ring_rig(n, (h, w), &dev)?;
    let frame = |seed: f64| -> Result<FrameInput, candle_core::Error> {
        Ok(FrameInput::new((Tensor::randn(0f32, 1f32, (1, n, 3, h, w), &dev)? + seed)?, rig.clone()))
    };
    let mut previous = Vec::new();
    if queue {
        for k in 0..cfg.queue_length.saturating_sub(1) {
            let t = Tensor::from_vec(vec![1f32, 0., 0., -(k as f32 + 1.0), 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.], (1, 4, 4), &dev)?;
            previous.push((frame(0.0)?, t));
        }
    }
    let input = DetectorInput { current: frame(0.0)?, previous };
    let boxes: Vec<f32> = (0..10).flat_map(|i| [i as f32 * 3.0 - 15.0, 5.0 - i as f32, -0.5, 1.9, 4.5, 1.6, 0.1 * i as f32, 1.0, 0.0]).collect();
    let targets = vec![BoxTargets { boxes: Tensor::from_vec(boxes, (10, 9), &dev)?, labels: (0..10).collect(), velocity_valid: vec![true; 10], instance_ids: (0..10).collect() }];
    let nparams: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
    println!("config {path}: input {w}x{h} x {n} cameras, BEV {}x{}, {} + {} layers, {} queries, {nparams} parameters, queue {}", cfg.bev_w, cfg.bev_h, cfg.encoder.num_layers, cfg.decoder.num_layers, cfg.num_query, if queue { cfg.queue_length } else { 1 });
    let mut fwd = Vec::new();
    let mut bwd = Vec::new();
    let mut bwd_rest = Vec::new();
    for s in 0..steps + 1 {
        profile::reset();
        profile::enable(s > 0);
        let t0 = Instant::now();
        let loss = model.losses(&input, &targets)?.total()?;
        let _ = loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        profile::enable(false);
        let g = loss.backward()?;
        drop(g);
        let t2 = Instant::now();
        // the same step with the image features detached: the backward of view + head alone
        let feats = model.image_encoder().run(&input.current.images, true)?;
        let feats = bevcon_core::view::ImageFeatures { levels: feats.levels.iter().map(|l| l.detach()).collect(), strides: feats.strides };
        let hist = model.history(&input)?;
        let view = model.view_transform().forward(&bevcon_core::view::ViewInput { features: &feats, rig: &input.current.rig, history: hist.as_ref(), probes: None, train: true })?;
        let loss2 = model.head().losses(&view, &targets, true)?.total()?;
        let t3 = Instant::now();
        drop(loss2.backward()?);
        let t4 = Instant::now();
        if s > 0 {
            fwd.push((t1 - t0).as_secs_f64());
            bwd.push((t2 - t1).as_secs_f64());
            bwd_rest.push((t4 - t3).as_secs_f64());
        }
        println!(
            "step {s}{}: forward {:.3} s, backward {:.3} s (of which view + head {:.3} s)",
            if s == 0 { " (warm-up)" } else { "" },
            (t1 - t0).as_secs_f64(),
            (t2 - t1).as_secs_f64(),
            (t4 - t3).as_secs_f64()
        );
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "mean over {steps} steps: forward {:.3} s + backward {:.3} s = {:.3} s per sample; backward of view + head alone {:.3} s (the rest is the backbone + neck)",
        mean(&fwd),
        mean(&bwd),
        mean(&fwd) + mean(&bwd),
        mean(&bwd_rest)
    );
    println!("forward timers of the last step (nested names are inside their parents):");
    for (name, secs, calls) in profile::report() {
        println!("  {name:<20} {:>9.1} ms  ({calls} calls)", secs * 1e3);
    }
    Ok(())
}
