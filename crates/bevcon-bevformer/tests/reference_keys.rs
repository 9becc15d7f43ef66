//! Issue 25: the full-width reference models have the public BEVFormer's state-dict names and
//! shapes (the list `tests/fixtures/bevformer_{tiny,base}_reference_keys.txt`, enumerated from
//! the reference's module structure by `scripts/bevformer_reference_keys.py`), and the CAN-bus
//! input (`use_can_bus`) adds the reference's `can_bus_mlp` and changes the BEV queries.

mod common;

use bevcon_bevformer::{BevFormer, BevFormerConfig};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::Deserialize;
use std::collections::BTreeMap;

#[derive(Deserialize)]
struct ModelSection {
    bevformer: BevFormerConfig,
}

#[derive(Deserialize)]
struct File {
    model: ModelSection,
}

fn config(rel: &str) -> BevFormerConfig {
    let path = format!("{}/../../configs/{rel}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap();
    let f: File = serde_norway::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"));
    f.model.bevformer
}

/// The reference list: name -> dims (`-` = scalar).
fn reference(name: &str) -> BTreeMap<String, Vec<usize>> {
    let path = format!("{}/tests/fixtures/{name}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap();
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| {
            let (k, d) = l.split_once(' ').unwrap();
            let dims = if d == "-" { Vec::new() } else { d.split(',').map(|x| x.parse().unwrap()).collect() };
            (k.to_string(), dims)
        })
        .collect()
}

/// Builds the model's variables (no forward) and compares with the reference list: every
/// learned reference key (all but BatchNorm's `num_batches_tracked` and the head's
/// `code_weights` buffer) is a variable with the same shape, and there is no other variable.
fn check(cfg_file: &str, list: &str, total: Option<usize>) {
    let cfg = config(cfg_file);
    assert!(cfg.use_can_bus && cfg.can_bus_norm, "{cfg_file} builds the reference's CAN-bus MLP");
    let want = reference(list);
    if let Some(n) = total {
        assert_eq!(want.len(), n, "the official checkpoint's state dict has {n} entries");
    }
    let vm = VarMap::new();
    let _m = BevFormer::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let data = vm.data().lock().unwrap();
    let ours: BTreeMap<String, Vec<usize>> = data.iter().map(|(k, v)| (k.clone(), v.dims().to_vec())).collect();
    let learned: BTreeMap<&String, &Vec<usize>> = want.iter().filter(|(k, _)| !k.ends_with("num_batches_tracked") && !k.ends_with("code_weights")).collect();
    let missing: Vec<&&String> = learned.keys().filter(|k| !ours.contains_key(**k)).collect();
    let extra: Vec<&String> = ours.keys().filter(|k| !want.contains_key(*k)).collect();
    let wrong: Vec<String> = learned.iter().filter_map(|(k, d)| ours.get(*k).filter(|o| o != d).map(|o| format!("{k}: ours {o:?}, reference {d:?}"))).collect();
    assert!(missing.is_empty() && extra.is_empty() && wrong.is_empty(), "{cfg_file}: missing {missing:?}\nextra {extra:?}\nwrong shape {wrong:?}");
    assert_eq!(ours.len(), learned.len());
}

#[test]
fn full_width_tiny_has_the_reference_state_dict_names_and_shapes() {
    check("bevformer_tiny.yaml", "bevformer_tiny_reference_keys.txt", Some(643));
}

#[test]
fn full_width_base_has_the_reference_state_dict_names_and_shapes() {
    check("bevformer_base.yaml", "bevformer_base_reference_keys.txt", None);
}

#[test]
fn use_can_bus_adds_the_reference_mlp_and_changes_the_bev_queries() {
    let cfg = common::small_cfg();
    let c = cfg.embed_dims;
    let names = |cfg: &BevFormerConfig| {
        let vm = VarMap::new();
        let m = BevFormer::fresh(cfg, &vm, &Device::Cpu).unwrap();
        let d: BTreeMap<String, Vec<usize>> = vm.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.dims().to_vec())).collect();
        (m, d)
    };
    let (plain, off) = names(&cfg);
    assert!(!off.keys().any(|k| k.contains("can_bus")), "no MLP without use_can_bus");
    let (model, on) = names(&cfg.clone().with_can_bus());
    let p = "pts_bbox_head.transformer.can_bus_mlp";
    let mlp: BTreeMap<&String, &Vec<usize>> = on.iter().filter(|(k, _)| k.starts_with(p)).collect();
    let want: BTreeMap<String, Vec<usize>> = [
        (format!("{p}.0.weight"), vec![c / 2, 18]),
        (format!("{p}.0.bias"), vec![c / 2]),
        (format!("{p}.2.weight"), vec![c, c / 2]),
        (format!("{p}.2.bias"), vec![c]),
        (format!("{p}.norm.weight"), vec![c]),
        (format!("{p}.norm.bias"), vec![c]),
    ]
    .into_iter()
    .collect();
    assert_eq!(mlp, want.iter().collect::<BTreeMap<_, _>>());
    assert_eq!(on.len(), off.len() + 6, "the MLP is the only addition");
    // can_bus_norm: false drops the LayerNorm
    let (_, no_norm) = names(&BevFormerConfig { can_bus_norm: false, ..cfg.clone().with_can_bus() });
    assert_eq!(no_norm.len(), off.len() + 4);
    assert!(!no_norm.contains_key(&format!("{p}.norm.weight")));

    // the BEV queries: bev_embedding plus the MLP's output of each sample's row
    let view = model.bev_view();
    let hw = cfg.bev_h * cfg.bev_w;
    let cb: Vec<f32> = (0..36).map(|i| if i < 18 { (i as f32) * 0.1 } else { ((i % 18) as f32).sin() * 3.0 }).collect();
    let cb = Tensor::from_vec(cb, (2, 18), &Device::Cpu).unwrap();
    let q = view.bev_queries(2, Some(&cb)).unwrap();
    assert_eq!(q.dims(), &[2, hw, c]);
    let base = plain.bev_view().bev_queries(2, None).unwrap();
    assert_eq!(base.dims(), &[2, hw, c]);
    let emb = model.bev_view().bev_queries(2, Some(&Tensor::zeros((2, 18), DType::F32, &Device::Cpu).unwrap())).unwrap();
    let added = (&q - &emb).unwrap();
    let a: Vec<Vec<Vec<f32>>> = added.to_vec3().unwrap();
    // the same vector added to every query of a sample, different between the two samples
    for s in 0..2 {
        for r in 1..hw {
            for k in 0..c {
                assert!((a[s][r][k] - a[s][0][k]).abs() < 1e-5);
            }
        }
    }
    let diff: f32 = (0..c).map(|k| (a[0][0][k] - a[1][0][k]).abs()).sum();
    assert!(diff > 1e-3, "two CAN-bus rows gave the same offset");
    // the added vector is the MLP's output minus its output of zeros
    let mlp = view.can_bus_mlp().unwrap();
    let direct = (mlp.forward(&cb).unwrap() - mlp.forward(&Tensor::zeros((2, 18), DType::F32, &Device::Cpu).unwrap()).unwrap()).unwrap();
    let direct: Vec<Vec<f32>> = direct.to_vec2().unwrap();
    for s in 0..2 {
        for k in 0..c {
            assert!((direct[s][k] - a[s][0][k]).abs() < 1e-4);
        }
    }
    // the model with the MLP refuses a frame without CAN-bus values, naming the key
    let e = view.bev_queries(2, None).unwrap_err().to_string();
    assert!(e.contains("use_can_bus"), "{e}");
    // and a whole forward through the detector reads FrameInput::can_bus
    let mut inp = common::frame_input(&cfg, 1, (64, 96), 3, &Device::Cpu);
    assert!(bevcon_core::detector::Detector::predict(&model, &inp).is_err());
    inp.current.can_bus = Some(cb.narrow(0, 0, 1).unwrap());
    let with = bevcon_core::detector::Detector::predict(&model, &inp).unwrap();
    inp.current.can_bus = Some(cb.narrow(0, 1, 1).unwrap());
    let other = bevcon_core::detector::Detector::predict(&model, &inp).unwrap();
    assert_ne!(with[0].first().map(|d| d.bev_box), other[0].first().map(|d| d.bev_box), "the CAN bus changes the detections");
}
