//! The seeded variable store: same seed -> bit-identical variables whatever the construction
//! order; another seed -> other values; every `Init` follows candle's definition.

use bevcon_train::init::{init_var, kaiming_std, name_stream, SeededVarMap};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::init::{FanInOut, NonLinearity, NormalOrUniform};
use candle_nn::{Init, VarBuilder, VarMap};
use std::collections::BTreeMap;

const KAIMING_U: Init = Init::Kaiming { dist: NormalOrUniform::Uniform, fan: FanInOut::FanIn, non_linearity: NonLinearity::ReLU };

/// A few variables of every kind, created in the given order.
fn build(seed: u64, order: &[usize]) -> BTreeMap<String, Vec<f32>> {
    let vm = VarMap::new();
    let vb = SeededVarMap::new(&vm, seed).var_builder(DType::F32, &Device::Cpu);
    let specs: Vec<(&str, Vec<usize>, Init)> = vec![
        ("backbone.conv1.weight", vec![8, 3, 3, 3], KAIMING_U),
        ("backbone.bn1.weight", vec![8], Init::Const(1.0)),
        ("head.fc.weight", vec![5, 8], Init::Randn { mean: 0.0, stdev: 0.02 }),
        ("head.fc.bias", vec![5], Init::Uniform { lo: -0.1, up: 0.1 }),
        ("head.fc2.weight", vec![5, 8], Init::Randn { mean: 0.0, stdev: 0.02 }),
    ];
    for &i in order {
        let (name, shape, init) = &specs[i];
        vb.get_with_hints(shape.as_slice(), name, *init).unwrap();
    }
    let data = vm.data().lock().unwrap();
    data.iter().map(|(k, v)| (k.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect()
}

fn bits(m: &BTreeMap<String, Vec<f32>>) -> BTreeMap<String, Vec<u32>> {
    m.iter().map(|(k, v)| (k.clone(), v.iter().map(|x| x.to_bits()).collect())).collect()
}

#[test]
fn same_seed_gives_bit_identical_variables_in_any_construction_order() {
    let a = build(42, &[0, 1, 2, 3, 4]);
    let b = build(42, &[4, 3, 2, 1, 0]);
    let c = build(42, &[2, 0, 4, 1, 3]);
    assert_eq!(a.len(), 5);
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(bits(&a), bits(&c));
}

#[test]
fn another_seed_or_another_name_gives_other_values() {
    let a = build(42, &[0, 1, 2, 3, 4]);
    let b = build(43, &[0, 1, 2, 3, 4]);
    for name in ["backbone.conv1.weight", "head.fc.weight", "head.fc.bias", "head.fc2.weight"] {
        assert_ne!(a[name], b[name], "{name}");
    }
    assert_eq!(a["backbone.bn1.weight"], vec![1.0; 8], "Const is not random");
    assert_eq!(a["backbone.bn1.weight"], b["backbone.bn1.weight"]);
    // same hint and shape, different name: independent streams
    assert_ne!(a["head.fc.weight"], a["head.fc2.weight"]);
}

#[test]
fn values_are_the_named_stream_of_the_seed() {
    let s = Shape::from((4, 6));
    let mut r = name_stream(9, "x.w");
    let direct = init_var(Init::Randn { mean: 0.0, stdev: 1.0 }, &s, DType::F32, &Device::Cpu, &mut r).unwrap();
    let vm = VarMap::new();
    let via = SeededVarMap::new(&vm, 9).var_builder(DType::F32, &Device::Cpu).pp("x").get_with_hints((4, 6), "w", Init::Randn { mean: 0.0, stdev: 1.0 }).unwrap();
    assert_eq!(direct.as_tensor().to_vec2::<f32>().unwrap(), via.to_vec2::<f32>().unwrap());
}

#[test]
fn existing_variables_are_returned_untouched_and_shapes_are_checked() {
    let vm = VarMap::new();
    let plain = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let w = plain.get_with_hints((2, 3), "w", Init::Const(3.0)).unwrap();
    let seeded = SeededVarMap::new(&vm, 1).var_builder(DType::F32, &Device::Cpu);
    assert!(seeded.contains_tensor("w"));
    let again = seeded.get_with_hints((2, 3), "w", Init::Randn { mean: 0.0, stdev: 1.0 }).unwrap();
    assert_eq!(again.to_vec2::<f32>().unwrap(), w.to_vec2::<f32>().unwrap());
    // the very same storage: setting the map's variable shows through the returned tensor
    vm.data().lock().unwrap()["w"].set(&Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap()).unwrap();
    assert_eq!(again.to_vec2::<f32>().unwrap(), vec![vec![0.0; 3]; 2]);
    let e = seeded.get_with_hints((3, 2), "w", Init::Const(0.0)).unwrap_err().to_string();
    assert!(e.contains("shape mismatch on w"), "{e}");
    // new variables land in the one map
    seeded.get_with_hints(4, "b", Init::Uniform { lo: 0.0, up: 1.0 }).unwrap();
    assert_eq!(vm.all_vars().len(), 2);
}

fn stats(t: &Tensor) -> (f64, f64, f64, f64) {
    let v: Vec<f64> = t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    let (lo, hi) = v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    (mean, var.sqrt(), lo, hi)
}

/// Ours (seeded) and candle's own (`Init::var`, unseeded) sample of the same hint.
fn both(init: Init, shape: &[usize], dtype: DType) -> (Tensor, Tensor) {
    let s = Shape::from(shape);
    let ours = init_var(init, &s, dtype, &Device::Cpu, &mut name_stream(5, "t")).unwrap();
    let candle = init.var(s, dtype, &Device::Cpu).unwrap();
    assert_eq!(ours.dtype(), dtype);
    assert_eq!(ours.dims(), shape);
    (ours.as_tensor().clone(), candle.as_tensor().clone())
}

/// Mean and std within `tol` (relative to the expected std) of the definition and of candle's
/// own sample; returns (min, max).
fn check(init: Init, shape: &[usize], dtype: DType, mean: f64, std: f64, tol: f64) -> (f64, f64) {
    let (ours, candle) = both(init, shape, dtype);
    let (m, s, lo, hi) = stats(&ours);
    let (cm, cs, _, _) = stats(&candle);
    assert!((m - mean).abs() < tol * std, "{init:?} {dtype:?}: mean {m} vs {mean}");
    assert!((s - std).abs() < tol * std, "{init:?} {dtype:?}: std {s} vs {std}");
    assert!((m - cm).abs() < 2.0 * tol * std && (s - cs).abs() < 2.0 * tol * std, "{init:?}: ours ({m}, {s}) vs candle's ({cm}, {cs})");
    (lo, hi)
}

#[test]
fn randn_and_uniform_follow_candles_definitions() {
    let n = [200_000];
    for dtype in [DType::F32, DType::F64] {
        check(Init::Randn { mean: 0.5, stdev: 2.0 }, &n, dtype, 0.5, 2.0, 0.01);
        let (lo, hi) = check(Init::Uniform { lo: -1.0, up: 3.0 }, &n, dtype, 1.0, 4.0 / 12f64.sqrt(), 0.01);
        assert!(lo >= -1.0 && hi < 3.0 && lo < -0.99 && hi > 2.99, "{dtype:?}: [{lo}, {hi}]");
    }
    // half precision: sampled in f32 and converted
    check(Init::Randn { mean: 0.0, stdev: 1.0 }, &[50_000], DType::BF16, 0.0, 1.0, 0.03);
}

/// A half-precision model of a seed starts from the f32 model's weights of that seed, rounded
/// (what makes a bf16 / f16 run comparable to the f32 run from its first step).
#[test]
fn half_precision_draws_are_the_f32_draws_rounded() {
    let inits = [Init::Randn { mean: 0.1, stdev: 0.7 }, Init::Uniform { lo: -0.3, up: 0.9 }, Init::Kaiming { dist: NormalOrUniform::Uniform, fan: FanInOut::FanIn, non_linearity: NonLinearity::ReLU }];
    for init in inits {
        let draw = |dt: DType| {
            let vm = VarMap::new();
            let t = SeededVarMap::new(&vm, 5).var_builder(dt, &Device::Cpu).get_with_hints((16, 8), "layer.weight", init).unwrap();
            assert_eq!(t.dtype(), dt);
            t.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let f32s = draw(DType::F32);
        assert!(f32s.iter().any(|v| *v != 0.0));
        for dt in [DType::BF16, DType::F16] {
            let rounded: Vec<f32> = Tensor::new(f32s.as_slice(), &Device::Cpu).unwrap().to_dtype(dt).unwrap().to_dtype(DType::F32).unwrap().to_vec1().unwrap();
            assert_eq!(draw(dt), rounded, "{init:?} {dt:?}");
        }
    }
}

#[test]
fn kaiming_uses_candles_fan_and_gain() {
    // conv weight [out, in, kh, kw]: fan_in = in * kh * kw, fan_out = out * kh * kw
    let shape = [256, 96, 3, 3];
    let s = Shape::from(&shape[..]);
    assert_eq!(FanInOut::FanIn.for_shape(&s), 96 * 9);
    assert_eq!(FanInOut::FanOut.for_shape(&s), 256 * 9);
    for (fan, nl) in [(FanInOut::FanIn, NonLinearity::ReLU), (FanInOut::FanOut, NonLinearity::Linear), (FanInOut::FanIn, NonLinearity::ExplicitGain(0.3))] {
        let std = nl.gain() / (fan.for_shape(&s) as f64).sqrt();
        assert_eq!(kaiming_std(fan, nl, &s), std);
        check(Init::Kaiming { dist: NormalOrUniform::Normal, fan, non_linearity: nl }, &shape, DType::F32, 0.0, std, 0.01);
        let (lo, hi) = check(Init::Kaiming { dist: NormalOrUniform::Uniform, fan, non_linearity: nl }, &shape, DType::F32, 0.0, std, 0.01);
        let bound = 3f64.sqrt() * std;
        assert!(lo >= -bound * (1.0 + 1e-6) && hi <= bound * (1.0 + 1e-6) && hi > 0.99 * bound, "[{lo}, {hi}] vs bound {bound}");
    }
    // 1-d (bias-like) shapes: fan_in 1, as candle
    let b = Shape::from(10);
    assert_eq!(kaiming_std(FanInOut::FanIn, NonLinearity::ReLU, &b), 2f64.sqrt());
}

#[test]
fn const_is_exactly_candles() {
    for c in [0.0, 1.0, -0.25, 3.5] {
        for dtype in [DType::F32, DType::F64] {
            let (ours, candle) = both(Init::Const(c), &[3, 4], dtype);
            let (a, b): (Vec<f64>, Vec<f64>) = (
                ours.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap(),
                candle.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap(),
            );
            assert_eq!(a, b, "Const({c}) {dtype:?}");
        }
    }
}

#[test]
fn bad_hints_fail_like_candles() {
    let s = Shape::from(4);
    let mut r = name_stream(0, "x");
    assert!(init_var(Init::Uniform { lo: 1.0, up: 1.0 }, &s, DType::F32, &Device::Cpu, &mut r).is_err());
    assert!(init_var(Init::Randn { mean: 0.0, stdev: f64::NAN }, &s, DType::F32, &Device::Cpu, &mut r).is_err());
    assert!(init_var(Init::Randn { mean: 0.0, stdev: 1.0 }, &s, DType::U32, &Device::Cpu, &mut r).is_err());
}
