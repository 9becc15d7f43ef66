//! Peak memory and time of one training step of a BEVDet config at full size on the CPU:
//! forward + backward of `BevDetConfig::r50()` (or `--4d`: BEVDet4D with one adjacent frame) on
//! a batch of one sample of six 256x704 images, random weights and inputs.
//!
//! Run: `cargo run --release -p bevcon-bevdet --example bevdet_memory [-- --4d]`. Prints the
//! parameter count, the step time and the process's peak resident memory (`VmHWM`).

use std::time::Instant;

use bevcon_bevdet::{BevDet, BevDetConfig};
use bevcon_core::detector::{Detector, DetectorInput, FrameInput};
use bevcon_core::rig::RigTensors;
use bevcon_core::targets::BoxTargets;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

fn vm_hwm_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|k| k.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn eye(b: usize, n: usize, k: usize) -> Vec<f32> {
    (0..b * n).flat_map(|_| (0..k * k).map(move |i| if i % (k + 1) == 0 { 1.0 } else { 0.0 })).collect()
}

/// Six cameras around the ego at 1.5 m, 70 degree field of view, on the 256x704 input.
fn rig(b: usize, n: usize, hw: (usize, usize)) -> candle_core::Result<RigTensors> {
    let dev = Device::Cpu;
    let f = hw.1 as f64 / 2.0 / 35f64.to_radians().tan();
    let mut k = Vec::new();
    let mut c2b = Vec::new();
    let mut b2i = Vec::new();
    for _ in 0..b {
        for i in 0..n {
            let yaw = i as f64 * std::f64::consts::TAU / n as f64;
            let (c, s) = (yaw.cos(), yaw.sin());
            k.extend([f, 0.0, hw.1 as f64 / 2.0, 0.0, f, hw.0 as f64 / 2.0, 0.0, 0.0, 1.0].map(|x| x as f32));
            // camera (x right, y down, z forward) -> ego
            let m = [s, 0.0, c, 0.0, -c, 0.0, s, 0.0, 0.0, -1.0, 0.0, 1.5, 0.0, 0.0, 0.0, 1.0];
            c2b.extend(m.map(|x| x as f32));
            let inv = bevcon_core::rig::mat4_inv(&m).unwrap_or([0.0; 16]);
            let k4 = [f, 0.0, hw.1 as f64 / 2.0, 0.0, 0.0, f, hw.0 as f64 / 2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
            b2i.extend(bevcon_core::rig::mat4_mul(&k4, &inv).map(|x| x as f32));
        }
    }
    Ok(RigTensors {
        intrinsics: Tensor::from_vec(k, (b, n, 3, 3), &dev)?,
        cam_to_bev: Tensor::from_vec(c2b, (b, n, 4, 4), &dev)?,
        img_aug: Tensor::from_vec(eye(b, n, 3), (b, n, 3, 3), &dev)?,
        bev_aug: Tensor::from_vec(eye(b, 1, 4), (b, 4, 4), &dev)?,
        bev_to_img: Tensor::from_vec(b2i, (b, n, 4, 4), &dev)?,
        image_hw: hw,
    })
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let four_d = std::env::args().any(|a| a == "--4d");
    let cfg = if four_d { BevDetConfig::bevdet4d_r50() } else { BevDetConfig::r50() };
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let model = BevDet::fresh(&cfg, &vm, &dev)?;
    let params: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
    let hw = (256, 704);
    let frame = FrameInput::new(Tensor::randn(0f32, 1.0, (1, 6, 3, hw.0, hw.1), &dev)?, rig(1, 6, hw)?);
    let eye4 = Tensor::from_vec(eye(1, 1, 4), (1, 4, 4), &dev)?;
    let previous = if four_d { vec![(frame.clone(), eye4)] } else { Vec::new() };
    let input = DetectorInput { current: frame, previous };
    let rows: Vec<f32> = (0..20).flat_map(|i| [i as f32 * 2.0 - 20.0, 5.0, 0.5, 1.9, 4.5, 1.6, 0.3, 1.0, 0.0]).collect();
    let targets = vec![BoxTargets { boxes: Tensor::from_vec(rows, (20, 9), &dev)?, labels: (0..20).map(|i| i % 10).collect(), velocity_valid: vec![true; 20], instance_ids: (0..20).collect() }];
    let before = vm_hwm_mib();
    let t = Instant::now();
    let loss = model.losses(&input, &targets)?.total()?;
    let fwd = t.elapsed().as_secs_f64();
    let grads = loss.backward()?;
    let total = t.elapsed().as_secs_f64();
    let n_grads = vm.all_vars().iter().filter(|v| grads.get(v.as_tensor()).is_some()).count();
    println!(
        "{}: {:.1} M parameters; one step (batch 1, 6 x 256x704, {} BEV): forward {fwd:.2} s, forward + backward {total:.2} s; {n_grads} gradients; peak RSS {:.0} MiB (after building the model {before:.0} MiB); loss {:.3}",
        if four_d { "BEVDet4D-R50" } else { "BEVDet-R50" },
        params as f64 / 1e6,
        format_args!("{}x{}", cfg.bev_grid().h, cfg.bev_grid().w),
        vm_hwm_mib(),
        loss.to_dtype(DType::F32)?.to_scalar::<f32>()?
    );
    Ok(())
}
