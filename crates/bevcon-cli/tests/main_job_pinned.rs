//! The shipped main job pinned, with BEVCon on (`--set bevcon.enabled=true`: the main job trains
//! without it since issue 22's third seed pair, and the pin keeps covering the contrast): the
//! losses of its first 20 training steps and the predictions of the step-20 checkpoint on one
//! held-out scene, against a fixture written by this test
//! (`BEVCON_WRITE_PINNED=1 cargo test -p bevcon-cli --test main_job_pinned`; with
//! `BEVCON_PINNED_BIN=PATH` another build's binary writes it, e.g. the commit before a refactor).
//!
//! A refactor that moves code (issue 21) must leave both bit-identical. A fresh CPU run is a
//! function of its config, the seed and the threads per op (docs/ARCHITECTURE.md,
//! "Determinism"), but not of the code alone: the GEMM kernels are chosen per processor (AVX-512
//! or AVX2 microkernels sum in other orders, their blocking follows the cache sizes) and the
//! system's libm may round `ln` / `exp` its own way (on the sixteenth session's machine, with the
//! fixture's processor features, the perspective log-depth term and two instance-contrast terms,
//! the ones that take logarithms and exponentials, differed from the fixture in their last bits at
//! step 1 while the detection terms were bit-identical; the losses of later steps then drifted
//! by at most 0.4 %). So the fixture records the machine it was made on ([`machine`]: processor features,
//! model and cache sizes, a hash of libm's results on fixed inputs): on the same machine the
//! comparison is exact; on another the losses must agree to 2 % (a re-run on another machine
//! drifts; issue 22's "reproducible figures") and the predictions are not compared.

mod common;

use common::*;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const STEPS: u64 = 20;
/// The held-out scene whose samples the step-20 checkpoint predicts.
const PIN_SPLIT: &str = "pin_one_scene";

fn fixture_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/main_job_pinned.json")
}

/// What a run's last bits depend on besides the code: the processor features the GEMM and
/// kernel dispatch read, the processor model and its cache sizes (GEMM blocking), and a hash of
/// the system libm's `ln`, `exp` and `powf` on fixed inputs.
fn machine() -> String {
    let read = |p: &str| std::fs::read_to_string(p).map(|t| t.trim().to_string()).unwrap_or_default();
    let model = read("/proc/cpuinfo").lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|m| m.trim().to_string()).unwrap_or_default();
    let caches: Vec<String> = (0..4).map(|i| read(&format!("/sys/devices/system/cpu/cpu0/cache/index{i}/size"))).collect();
    let mut bits = Vec::new();
    for i in 1..2000u32 {
        let x = i as f64 * 0.0371 + 0.013;
        let xf = x as f32;
        bits.extend(x.ln().to_bits().to_le_bytes());
        bits.extend((-x / 7.0).exp().to_bits().to_le_bytes());
        bits.extend(xf.ln().to_bits().to_le_bytes());
        bits.extend((-xf / 7.0).exp().to_bits().to_le_bytes());
        bits.extend(xf.powf(0.6).to_bits().to_le_bytes());
    }
    format!("{}; {model}; caches {}; libm {:016x}", cpu_features(), caches.join("/"), fnv1a(&bits))
}

/// The processor features the GEMM and kernel dispatch depend on.
fn cpu_features() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let f = [
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
        ];
        f.iter().filter(|(_, on)| *on).map(|(n, _)| *n).collect::<Vec<_>>().join(",")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH.to_string()
    }
}

/// The main job's dataset (`data.synth` of configs/synth/bevformer_tiny.yaml: 80 scenes x 6,
/// 400x225, seed 0), kept across test runs, with one more custom split: the first held-out
/// scene.
fn main_dataroot() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        cached_synth(
            "bevcon-main-job-synth80-400x225-seed0",
            |cfg| {
                cfg.scenes = 80;
                cfg.samples_per_scene = 6;
                cfg.width = 400;
                cfg.height = 225;
                cfg.seed = 0;
                cfg.val_fraction = 0.2;
                cfg.jpeg_quality = 90;
            },
            |data| {
                let splits = data.join("v1.0-synth/splits.json");
                let mut s: Value = serde_json::from_str(&std::fs::read_to_string(&splits).unwrap()).unwrap();
                let first_val = s["synth_val"][0].clone();
                s[PIN_SPLIT] = json!([first_val]);
                std::fs::write(&splits, serde_json::to_string_pretty(&s).unwrap()).unwrap();
            },
        )
    })
}

/// FNV-1a over the bytes.
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// Runs `bevcon` (this build's, or `BEVCON_PINNED_BIN` when writing the fixture with another
/// build, e.g. the release binary of the commit before a refactor) and checks it succeeded.
fn run_ok(args: &[&str]) {
    let bin = std::env::var("BEVCON_PINNED_BIN").unwrap_or_else(|_| BIN.to_string());
    let out = std::process::Command::new(&bin).args(args).output().unwrap();
    assert!(out.status.success(), "{bin} {} failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
}

/// What the test pins: per step the loss terms; the predictions' box count, hash and first boxes.
fn measure() -> Value {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let cfg = s(&repo_root().join("configs/synth/bevformer_tiny.yaml"));
    let data = format!("data.dataroot={}", s(main_dataroot()));
    let steps = format!("train.max_steps={STEPS}");
    // with BEVCon on (the main job's `--set bevcon.enabled=true`), so the pin covers the contrast
    run_ok(&["train", "--quiet", "--config", &cfg, "--out", &s(&run), "--set", &data, "--set", &steps, "--set", "train.final_eval=false", "--set", "bevcon.enabled=true"]);
    let losses: Vec<Value> = records(&run.join("train.jsonl"), "train").into_iter().map(|r| json!({"step": r["step"], "loss": r["loss"]})).collect();
    let results = tmp.path().join("results.json");
    let run_cfg = s(&run.join("config.yaml"));
    run_ok(&["predict", "--quiet", "--config", &run_cfg, "--checkpoint", &s(&run), "--split", PIN_SPLIT, "--out", &s(&results)]);
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&results).unwrap()).unwrap();
    let boxes = r["results"].as_object().unwrap();
    let mut tokens: Vec<&String> = boxes.keys().collect();
    tokens.sort();
    let canonical: Vec<Value> = tokens.iter().map(|t| json!([t, boxes[*t]])).collect();
    let count: usize = boxes.values().map(|v| v.as_array().unwrap().len()).sum();
    let first = &boxes[tokens[0].as_str()];
    json!({
        "machine": machine(),
        "config": "configs/synth/bevformer_tiny.yaml",
        "steps": losses,
        "predictions": {
            "split": PIN_SPLIT,
            "samples": tokens.len(),
            "boxes": count,
            "fnv1a": format!("{:016x}", fnv1a(serde_json::to_string(&canonical).unwrap().as_bytes())),
            "first_sample_first_boxes": first.as_array().unwrap().iter().take(3).cloned().collect::<Vec<_>>(),
        },
    })
}

#[test]
fn the_main_job_losses_and_predictions_are_pinned_issue_21() {
    let got = measure();
    let path = fixture_path();
    if std::env::var("BEVCON_WRITE_PINNED").as_deref() == Ok("1") {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, serde_json::to_string_pretty(&got).unwrap() + "\n").unwrap();
        eprintln!("wrote {}", path.display());
        return;
    }
    let want: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let (gs, ws) = (got["steps"].as_array().unwrap(), want["steps"].as_array().unwrap());
    assert_eq!(gs.len(), STEPS as usize);
    assert_eq!(ws.len(), STEPS as usize);
    let same_cpu = got["machine"] == want["machine"];
    for (g, w) in gs.iter().zip(ws) {
        assert_eq!(g["step"], w["step"]);
        let (gl, wl) = (g["loss"].as_object().unwrap(), w["loss"].as_object().unwrap());
        assert_eq!(gl.keys().collect::<Vec<_>>(), wl.keys().collect::<Vec<_>>(), "step {}: other loss terms", g["step"]);
        for (k, wv) in wl {
            let (a, b) = (gl[k].as_f64().unwrap(), wv.as_f64().unwrap());
            if same_cpu {
                assert_eq!(a.to_bits(), b.to_bits(), "step {} `{k}`: {a} vs the pinned {b}", g["step"]);
            } else {
                assert!((a - b).abs() <= 0.02 * b.abs().max(1e-3), "step {} `{k}`: {a} vs the pinned {b} (other processor)", g["step"]);
            }
        }
    }
    if same_cpu {
        assert_eq!(got["predictions"], want["predictions"], "the step-{STEPS} checkpoint's predictions moved");
    } else {
        eprintln!("this machine ({}) is not the fixture's ({}): losses compared to 2 %, predictions not compared", got["machine"], want["machine"]);
    }
}
