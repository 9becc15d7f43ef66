//! Training-step benchmark (issue 6): the reference net and ResNet-50, built with this crate's
//! layers ("ours": `Conv2d`, `BatchNorm2d::forward_relu_t`, `ResNet`, which run `bevcon_kernels`'
//! fused CPU kernels by default, and `bevcon_kernels::AdamW`) and with candle's stock ops
//! ("stock": `Tensor::conv2d`, composed BatchNorm, candle `relu`, composed max pool,
//! `candle_nn::AdamW`), in one binary. The PyTorch side is `scripts/bench_kernels_torch.py`.
//!
//! `cargo bench -p bevcon-layers --bench train_step -- [--nets ref,resnet50] [--impls ours,stock]
//! [--steps N] [--warmup N]`
//!
//! Every (net, impl) runs in its own child process (so each peak RSS is its own); the parent
//! prints one table. Per step: forward (input to loss), backward (`loss.backward()`), optimizer
//! (`AdamW::step`), total; mean over the timed steps.

use std::collections::BTreeMap;
use std::process::Command;
use std::time::Instant;

use bevcon_kernels as k;
use bevcon_layers::conv::{Conv2d, Conv2dConfig};
use bevcon_layers::norm::{BatchNorm2d, BatchNormConfig};
use bevcon_layers::resnet::{ResNet, ResNetConfig};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};

type R<T> = std::result::Result<T, Box<dyn std::error::Error>>;
type StepFn = Box<dyn FnMut(&candle_core::backprop::GradStore) -> R<()>>;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Imp {
    Ours,
    Stock,
}

/// Parameters of the stock nets (plain `Var`s).
struct Ctx {
    vars: Vec<Var>,
}

impl Ctx {
    fn param(&mut self, shape: &[usize], std: f64) -> R<Var> {
        let v = Var::from_tensor(&Tensor::randn(0f32, std as f32, shape, &Device::Cpu)?)?;
        self.vars.push(v.clone());
        Ok(v)
    }
    fn conv(&mut self, cin: usize, cout: usize, ksz: usize, stride: usize) -> R<Conv> {
        let std = (2.0 / (cin * ksz * ksz) as f64).sqrt();
        Ok(Conv { w: self.param(&[cout, cin, ksz, ksz], std)?, stride, pad: ksz / 2 })
    }
    fn bn(&mut self, c: usize) -> R<Bn> {
        let w = Var::from_tensor(&Tensor::ones(c, DType::F32, &Device::Cpu)?)?;
        let b = Var::from_tensor(&Tensor::zeros(c, DType::F32, &Device::Cpu)?)?;
        self.vars.push(w.clone());
        self.vars.push(b.clone());
        let rm = Var::from_tensor(&Tensor::zeros(c, DType::F32, &Device::Cpu)?)?;
        let rv = Var::from_tensor(&Tensor::ones(c, DType::F32, &Device::Cpu)?)?;
        Ok(Bn { w, b, rm, rv })
    }
}

struct Conv {
    w: Var,
    stride: usize,
    pad: usize,
}

impl Conv {
    fn fwd(&self, x: &Tensor) -> R<Tensor> {
        Ok(x.conv2d(self.w.as_tensor(), self.pad, self.stride, 1, 1)?)
    }
}

struct Bn {
    w: Var,
    b: Var,
    rm: Var,
    rv: Var,
}

impl Bn {
    fn fwd(&self, x: &Tensor) -> R<Tensor> {
        let run = Some(k::RunningStats { mean: &self.rm, var: &self.rv });
        Ok(k::batch_norm_composed(x, Some(self.w.as_tensor()), Some(self.b.as_tensor()), run, true, 0.1, 1e-5)?)
    }
    /// `relu(bn(x) [+ residual])` as three stock ops.
    fn fwd_relu(&self, x: &Tensor, residual: Option<&Tensor>) -> R<Tensor> {
        let y = self.fwd(x)?;
        let y = match residual {
            Some(r) => (y + r)?,
            None => y,
        };
        Ok(y.relu()?)
    }
}

trait Net {
    fn forward(&self, x: &Tensor) -> R<Tensor>;
}

/// 4 stages of (conv3x3 s2 + BN + ReLU, residual block of two conv3x3 + BN), 32/64/128/256,
/// 1x1 head (with bias) to 16 channels.
struct RefNet {
    stages: Vec<(Conv, Bn, Conv, Bn, Conv, Bn)>,
    head: Var,
    head_b: Var,
}

impl RefNet {
    fn new(ctx: &mut Ctx) -> R<Self> {
        let mut stages = Vec::new();
        let mut cin = 3;
        for c in [32, 64, 128, 256] {
            stages.push((ctx.conv(cin, c, 3, 2)?, ctx.bn(c)?, ctx.conv(c, c, 3, 1)?, ctx.bn(c)?, ctx.conv(c, c, 3, 1)?, ctx.bn(c)?));
            cin = c;
        }
        let head = ctx.param(&[16, 256, 1, 1], (1.0f64 / 256.0).sqrt())?;
        let head_b = ctx.param(&[16], 0.01)?;
        Ok(Self { stages, head, head_b })
    }
}

impl Net for RefNet {
    fn forward(&self, x: &Tensor) -> R<Tensor> {
        let mut h = x.clone();
        for (c0, b0, c1, b1, c2, b2) in &self.stages {
            h = b0.fwd_relu(&c0.fwd(&h)?, None)?;
            let r = b1.fwd_relu(&c1.fwd(&h)?, None)?;
            h = b2.fwd_relu(&c2.fwd(&r)?, Some(&h))?;
        }
        Ok(h.conv2d(self.head.as_tensor(), 0, 1, 1, 1)?.broadcast_add(&self.head_b.as_tensor().reshape((1, 16, 1, 1))?)?)
    }
}

/// The reference net with this crate's layers (the same structure and initialisation scheme).
struct RefNetOurs {
    stages: Vec<[(Conv2d, BatchNorm2d); 3]>,
    head: Conv2d,
}

impl RefNetOurs {
    fn new(vb: VarBuilder) -> R<Self> {
        let mut stages = Vec::new();
        let mut cin = 3;
        for (i, c) in [32, 64, 128, 256].into_iter().enumerate() {
            let vs = vb.pp(format!("stage{i}"));
            let cb = |j: usize, cin: usize, stride: usize| -> R<(Conv2d, BatchNorm2d)> {
                Ok((Conv2d::new(Conv2dConfig::new(cin, c, 3, stride, 1).no_bias(), vs.pp(format!("conv{j}")))?, BatchNorm2d::new(c, BatchNormConfig::default(), vs.pp(format!("bn{j}")))?))
            };
            stages.push([cb(0, cin, 2)?, cb(1, c, 1)?, cb(2, c, 1)?]);
            cin = c;
        }
        let head = Conv2d::new(Conv2dConfig::new(256, 16, 1, 1, 0), vb.pp("head"))?;
        Ok(Self { stages, head })
    }
}

impl Net for RefNetOurs {
    fn forward(&self, x: &Tensor) -> R<Tensor> {
        let mut h = x.clone();
        for [(c0, b0), (c1, b1), (c2, b2)] in &self.stages {
            h = b0.forward_relu_t(&c0.forward(&h)?, None, true)?;
            let r = b1.forward_relu_t(&c1.forward(&h)?, None, true)?;
            h = b2.forward_relu_t(&c2.forward(&r)?, Some(&h), true)?;
        }
        Ok(self.head.forward(&h)?)
    }
}

/// torchvision's ResNet-50 trunk with this crate's `ResNet` (output layer4).
struct ResNet50Ours(ResNet);

impl Net for ResNet50Ours {
    fn forward(&self, x: &Tensor) -> R<Tensor> {
        let mut outs = self.0.forward_t(x, true)?;
        outs.pop().ok_or_else(|| "ResNet returned no stage".into())
    }
}

struct Bottleneck {
    c1: Conv,
    b1: Bn,
    c2: Conv,
    b2: Bn,
    c3: Conv,
    b3: Bn,
    down: Option<(Conv, Bn)>,
}

/// torchvision's ResNet-50 (v1.5: stride on the 3x3), without the classifier: output layer4.
struct ResNet50 {
    stem: Conv,
    bn: Bn,
    blocks: Vec<Bottleneck>,
}

impl ResNet50 {
    fn new(ctx: &mut Ctx) -> R<Self> {
        let stem = ctx.conv(3, 64, 7, 2)?;
        let bn = ctx.bn(64)?;
        let mut blocks = Vec::new();
        let mut cin = 64;
        for (i, (n, width)) in [(3usize, 64usize), (4, 128), (6, 256), (3, 512)].into_iter().enumerate() {
            for j in 0..n {
                let stride = if i > 0 && j == 0 { 2 } else { 1 };
                let cout = width * 4;
                let down = if j == 0 { Some((ctx.conv(cin, cout, 1, stride)?, ctx.bn(cout)?)) } else { None };
                blocks.push(Bottleneck { c1: ctx.conv(cin, width, 1, 1)?, b1: ctx.bn(width)?, c2: ctx.conv(width, width, 3, stride)?, b2: ctx.bn(width)?, c3: ctx.conv(width, cout, 1, 1)?, b3: ctx.bn(cout)?, down });
                cin = cout;
            }
        }
        Ok(Self { stem, bn, blocks })
    }
}

impl Net for ResNet50 {
    fn forward(&self, x: &Tensor) -> R<Tensor> {
        let h = self.bn.fwd_relu(&self.stem.fwd(x)?, None)?;
        let mut h = k::max_pool2d_composed(&h, 3, 2, 1)?;
        for b in &self.blocks {
            let r = b.b1.fwd_relu(&b.c1.fwd(&h)?, None)?;
            let r = b.b2.fwd_relu(&b.c2.fwd(&r)?, None)?;
            let skip = match &b.down {
                Some((c, bn)) => bn.fwd(&c.fwd(&h)?)?,
                None => h.clone(),
            };
            h = b.b3.fwd_relu(&b.c3.fwd(&r)?, Some(&skip))?;
        }
        Ok(h)
    }
}

/// glibc malloc settings for the children (also used for the PyTorch side): keep freed blocks
/// up to 32 MB in the heap instead of unmapping them, so each step's activations reuse pages
/// rather than page-faulting fresh zeroed ones (measured: 129k -> 55k faults per 4 steps).
const MALLOC_ENV: [(&str, &str); 3] = [("MALLOC_MMAP_THRESHOLD_", "33554432"), ("MALLOC_TRIM_THRESHOLD_", "4294967296"), ("MALLOC_TOP_PAD_", "67108864")];

fn peak_rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()).map(|kb| kb / 1024.0).unwrap_or(f64::NAN)
}

#[repr(C)]
struct Timespec {
    tv_sec: i64,
    tv_nsec: i64,
}

extern "C" {
    fn clock_gettime(clock: i32, tp: *mut Timespec) -> i32;
}

/// CPU time of the whole process (all threads), ms: on a shared machine a load-robust measure of
/// the work done (for one thread, what the wall time would be on an idle core).
fn cpu_ms() -> f64 {
    let mut t = Timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `t` is a valid, writable timespec; CLOCK_PROCESS_CPUTIME_ID (2) exists on Linux.
    let rc = unsafe { clock_gettime(2, &mut t) };
    if rc != 0 {
        return f64::NAN;
    }
    t.tv_sec as f64 * 1e3 + t.tv_nsec as f64 / 1e6
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn child(net: &str, imp: Imp, steps: usize, warmup: usize) -> R<()> {
    let mut ctx = Ctx { vars: Vec::new() };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model: Box<dyn Net> = match (net, imp) {
        ("ref", Imp::Ours) => Box::new(RefNetOurs::new(vb)?),
        ("ref", Imp::Stock) => Box::new(RefNet::new(&mut ctx)?),
        ("resnet50", Imp::Ours) => Box::new(ResNet50Ours(ResNet::new(&ResNetConfig { out_indices: vec![3], ..ResNetConfig::with_depth(50) }, vb)?)),
        ("resnet50", Imp::Stock) => Box::new(ResNet50::new(&mut ctx)?),
        (other, _) => return Err(format!("unknown net {other}").into()),
    };
    let (x, target) = match net {
        "ref" => (Tensor::randn(0f32, 1.0, (6, 3, 128, 352), &Device::Cpu)?, Some(Tensor::randn(0f32, 1.0, (6, 16, 8, 22), &Device::Cpu)?)),
        _ => (Tensor::randn(0f32, 1.0, (6, 3, 256, 704), &Device::Cpu)?, None),
    };
    // Ours: bevcon_kernels' fused AdamW over the VarMap (BN running statistics never get a
    // gradient, so they are left alone); stock: candle_nn::AdamW (same update).
    let mut opt: StepFn = match imp {
        Imp::Ours => {
            let mut o = k::AdamW::new(vm.all_vars(), k::AdamWParams { lr: 1e-3, weight_decay: 0.01, ..Default::default() })?;
            Box::new(move |g| Ok(o.step(g)?))
        }
        Imp::Stock => {
            let mut o = AdamW::new(ctx.vars.clone(), ParamsAdamW { lr: 1e-3, weight_decay: 0.01, ..Default::default() })?;
            Box::new(move |g| Ok(o.step(g)?))
        }
    };
    let mut acc = [0f64; 4];
    let mut cpu = 0f64;
    for step in 0..warmup + steps {
        let c0 = cpu_ms();
        if step == warmup {
            let _ = k::profile_take();
        }
        let t0 = Instant::now();
        let y = model.forward(&x)?;
        let loss = match &target {
            Some(t) => (y - t)?.sqr()?.mean_all()?,
            None => y.sqr()?.mean_all()?,
        };
        let _ = loss.to_scalar::<f32>()?;
        let f = ms(t0);
        let t1 = Instant::now();
        let grads = loss.backward()?;
        let b = ms(t1);
        drop(loss);
        let t2 = Instant::now();
        opt(&grads)?;
        drop(grads);
        let o = ms(t2);
        let tot = ms(t0);
        eprintln!("  {net} {imp:?} step {step}: fwd {f:.1} bwd {b:.1} opt {o:.1} total {tot:.1} ms");
        if step >= warmup {
            cpu += (cpu_ms() - c0) / steps as f64;
            for (a, v) in acc.iter_mut().zip([f, b, o, tot]) {
                *a += v / steps as f64;
            }
        }
    }
    if k::profile_enabled() {
        let prof = k::profile_take();
        let ours: f64 = prof.iter().map(|p| p.1).sum::<f64>() / steps as f64;
        eprintln!("  per-op time per step (this crate's CPU kernels):");
        for (name, t, n) in &prof {
            eprintln!("    {name:<32} {:>8.1} ms  ({} calls/step)", t / steps as f64, n / steps as u64);
        }
        eprintln!("    {:<32} {:>8.1} ms", "sum of kernels", ours);
        eprintln!("    {:<32} {:>8.1} ms", "rest (candle ops, backprop, optimizer)", acc[3] - ours);
    }
    println!("RESULT {net} {imp:?} {:.1} {:.1} {:.1} {:.1} {:.0} cpu_ms {cpu:.1}", acc[0], acc[1], acc[2], acc[3], peak_rss_mb());
    Ok(())
}

fn main() -> R<()> {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let get = |flag: &str| args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).cloned();
    let steps: usize = get("--steps").map(|s| s.parse()).transpose()?.unwrap_or(3);
    let warmup: usize = get("--warmup").map(|s| s.parse()).transpose()?.unwrap_or(1);
    if let Some(spec) = get("--child") {
        let (net, imp) = spec.split_once(':').ok_or("--child net:impl")?;
        let imp = if imp == "ours" { Imp::Ours } else { Imp::Stock };
        return child(net, imp, steps, warmup);
    }
    let nets = get("--nets").unwrap_or_else(|| "ref,resnet50".into());
    let imps = get("--impls").unwrap_or_else(|| "ours,stock".into());
    let exe = std::env::current_exe()?;
    println!("threads (RAYON_NUM_THREADS): {}", rayon::current_num_threads());
    let mut rows: BTreeMap<(String, String), String> = BTreeMap::new();
    for net in nets.split(',') {
        for imp in imps.split(',') {
            let out = Command::new(&exe).envs(MALLOC_ENV.iter().copied()).args(["--child", &format!("{net}:{imp}"), "--steps", &steps.to_string(), "--warmup", &warmup.to_string()]).stderr(std::process::Stdio::inherit()).output()?;
            let text = String::from_utf8_lossy(&out.stdout);
            let line = text.lines().find(|l| l.starts_with("RESULT")).map(str::to_string).unwrap_or_else(|| format!("RESULT {net} {imp} failed (status {})", out.status));
            println!("{line}");
            rows.insert((net.to_string(), imp.to_string()), line);
        }
    }
    println!("\n| net | impl | fwd ms | bwd ms | opt ms | total ms/step | peak RSS MB | CPU ms/step |\n|---|---|---|---|---|---|---|---|");
    for ((net, imp), line) in &rows {
        let f: Vec<&str> = line.split_whitespace().skip(3).filter(|w| *w != "cpu_ms").collect();
        println!("| {net} | {imp} | {} |", f.join(" | "));
    }
    Ok(())
}
