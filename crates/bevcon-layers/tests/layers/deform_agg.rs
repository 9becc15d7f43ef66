//! Sparse4D deformable aggregation: parity with a PyTorch transcription of the reference, fused
//! CPU kernel vs composed path (values and the three gradients), finite differences, shapes.

use bevcon_layers::deform_agg::{deformable_aggregation, deformable_aggregation_composed, deformable_aggregation_composed_chunked, AggregationMaps};
use candle_core::{DType, Device, Tensor};

use crate::common::*;

#[derive(Clone, Copy)]
enum Path {
    Fused,
    Composed,
    /// The composed path with this many keypoints per chunk.
    Chunked(usize),
}

/// `inputs` = the levels, then points, then weights.
fn agg(path: Path, inputs: &[Tensor]) -> Tensor {
    let nl = inputs.len() - 2;
    let maps = AggregationMaps::new(&inputs[..nl]).unwrap();
    let (p, w) = (&inputs[nl], &inputs[nl + 1]);
    match path {
        Path::Fused => deformable_aggregation(&maps, p, w).unwrap(),
        Path::Composed => deformable_aggregation_composed(&maps, p, w).unwrap(),
        Path::Chunked(c) => deformable_aggregation_composed_chunked(&maps, p, w, c).unwrap(),
    }
}

fn f32t(t: Tensor) -> Tensor {
    t.to_dtype(DType::F32).unwrap()
}

#[test]
fn deform_agg_matches_torch_reference_values_and_gradients() {
    let fx = Fx::load("deform_agg.safetensors");
    let mut ins: Vec<Tensor> = (0..3).map(|i| fx.t(&format!("level{i}"))).collect();
    ins.push(fx.t("points"));
    ins.push(fx.t("weights"));
    let names = ["level0", "level1", "level2", "points", "weights"];
    for (name, path) in [("fused", Path::Fused), ("composed", Path::Composed), ("composed chunk 5", Path::Chunked(5))] {
        let (out, g) = grads_of(&ins, &fx.t("gout"), |v| agg(path, v));
        assert_close(&out, &fx.t("y"), 1e-4, 0.0, &format!("{name}: y"));
        for (i, n) in names.iter().enumerate() {
            assert_close(g[i].as_ref().unwrap(), &fx.t(&format!("g_{n}")), 1e-4, 0.0, &format!("{name}: d {n}"));
        }
    }
}

/// Normalised points whose pixel coordinates on a `w`-wide, `h`-high level sit exactly on the
/// corner-validity borders (x = -1, 0, w - 1, w), just inside / outside them, and far outside.
fn border_points(h: usize, w: usize) -> Vec<(f64, f64)> {
    let (hf, wf) = (h as f64, w as f64);
    let px = [(-1.0, 0.5), (-1.0001, 1.0), (0.0, 0.0), (wf - 1.0, hf - 1.0), (wf - 0.9999, -0.9999), (wf, 1.0), (1.5, hf), (-7.0, 9.0), (wf - 1.0001, hf - 1.0001), (0.5, -1.0)];
    px.iter().map(|&(x, y)| ((x + 0.5) / wf, (y + 0.5) / hf)).collect()
}

fn random_case(b: usize, k: usize, n: usize, c: usize, g: usize, shapes: &[(usize, usize)], seed: u64) -> Vec<Tensor> {
    let mut ins: Vec<Tensor> = shapes.iter().enumerate().map(|(i, &(h, w))| prand(&[b, n, c, h, w], seed + i as u64, -1.0, 1.0)).collect();
    let mut pts = prand(&[b, k, n, 2], seed + 10, -0.3, 1.3).flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let (h0, w0) = shapes[0];
    for (i, (x, y)) in border_points(h0, w0).into_iter().enumerate() {
        let at = (i % (b * k * n)) * 2;
        pts[at] = x;
        pts[at + 1] = y;
    }
    ins.push(Tensor::from_vec(pts, (b, k, n, 2), &Device::Cpu).unwrap());
    ins.push(prand(&[b, k, n, shapes.len(), g], seed + 11, 0.0, 1.0));
    ins
}

#[test]
fn deform_agg_fused_and_composed_agree_values_and_gradients_incl_border_and_outside() {
    // G = 1, 4 and G = C (one channel per group); C = 12 is not a power of two; 1 to 5 levels
    // (the fused table op takes 1, 2, 3 levels as arguments and concatenates the rest)
    let three: &[(usize, usize)] = &[(5, 7), (3, 4), (1, 2)];
    let five: &[(usize, usize)] = &[(4, 6), (3, 3), (2, 3), (1, 2), (1, 1)];
    for (b, k, n, c, g, shapes) in [(2usize, 9usize, 3usize, 12usize, 4usize, three), (1, 17, 2, 8, 1, three), (2, 5, 6, 6, 6, three), (2, 7, 2, 4, 2, five), (1, 6, 3, 4, 4, &five[..4]), (1, 6, 2, 4, 2, &five[1..2]), (1, 6, 2, 4, 2, &five[..2])] {
        let ins: Vec<Tensor> = random_case(b, k, n, c, g, shapes, 50 + c as u64).into_iter().map(f32t).collect();
        let go = f32t(prand(&[b, k, c], 60, -1.0, 1.0));
        let (a, ga) = grads_of(&ins, &go, |v| agg(Path::Fused, v));
        for path in [Path::Composed, Path::Chunked(4)] {
            let (o, go2) = grads_of(&ins, &go, |v| agg(path, v));
            let l = shapes.len();
            assert_close(&a, &o, 1e-5, 1e-6, &format!("b{b} k{k} n{n} c{c} g{g} l{l}: y"));
            for i in 0..ins.len() {
                assert_close(ga[i].as_ref().unwrap(), go2[i].as_ref().unwrap(), 1e-5, 1e-5, &format!("b{b} k{k} n{n} c{c} g{g} l{l}: grad of input {i}"));
            }
        }
    }
}

#[test]
fn deform_agg_points_outside_every_image_read_zeros_with_zero_gradients() {
    let shapes = [(3usize, 4usize), (2, 2)];
    let (b, k, n, c, g) = (1usize, 4usize, 2usize, 4usize, 2usize);
    let mut ins: Vec<Tensor> = shapes.iter().enumerate().map(|(i, &(h, w))| f32t(prand(&[b, n, c, h, w], 70 + i as u64, -1.0, 1.0))).collect();
    // pixel x <= -1 or x >= W on every level
    let far = vec![-0.5f32, 0.5, 1.5, 0.5, 0.5, -0.8, 0.5, 2.0, -3.0, -3.0, 4.0, 4.0, 1.0, 1.3, -0.3, 0.2];
    ins.push(Tensor::from_vec(far, (b, k, n, 2), &Device::Cpu).unwrap());
    ins.push(f32t(prand(&[b, k, n, 2, g], 72, 0.0, 1.0)));
    let go = f32t(prand(&[b, k, c], 73, -1.0, 1.0));
    for path in [Path::Fused, Path::Composed] {
        let (y, gr) = grads_of(&ins, &go, |v| agg(path, v));
        assert_eq!(scalar(&y.abs().unwrap()), 0.0);
        for (i, t) in gr.iter().enumerate() {
            assert_eq!(scalar(&t.as_ref().unwrap().abs().unwrap()), 0.0, "grad {i}");
        }
    }
}

#[test]
fn deform_agg_gradients_equal_finite_differences_fused_and_composed() {
    // f64; random points (inside, outside and straddling the image edges, never within the
    // finite-difference step of a cell border)
    let shapes = [(3usize, 4usize), (2, 3)];
    let (b, k, n, c, g) = (2usize, 3usize, 2usize, 4usize, 2usize);
    let mut ins: Vec<Tensor> = shapes.iter().enumerate().map(|(i, &(h, w))| prand(&[b, n, c, h, w], 80 + i as u64, -1.0, 1.0)).collect();
    ins.push(prand(&[b, k, n, 2], 83, -0.2, 1.2));
    ins.push(prand(&[b, k, n, shapes.len(), g], 84, 0.0, 1.0));
    let go = prand(&[b, k, c], 85, -1.0, 1.0);
    let all = [true; 4];
    for path in [Path::Fused, Path::Composed] {
        fd_check(&ins, &all, |t| agg(path, t).mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 200);
    }
    // four levels (the fused table op's concatenated third argument), one camera
    let shapes = [(3usize, 4usize), (2, 3), (2, 2), (1, 2)];
    let (b, k, n) = (1usize, 4usize, 1usize);
    let mut ins: Vec<Tensor> = shapes.iter().enumerate().map(|(i, &(h, w))| prand(&[b, n, c, h, w], 86 + i as u64, -1.0, 1.0)).collect();
    ins.push(prand(&[b, k, n, 2], 90, -0.2, 1.2));
    ins.push(prand(&[b, k, n, shapes.len(), g], 91, 0.0, 1.0));
    let go = prand(&[b, k, c], 92, -1.0, 1.0);
    for path in [Path::Fused, Path::Composed] {
        fd_check(&ins, &[true; 6], |t| agg(path, t).mul(&go).unwrap().sum_all().unwrap(), 1e-7, 1e-6, 200);
    }
}

#[test]
fn deform_agg_accepts_strided_levels_and_f64_inputs_with_f32_maps() {
    let shapes = [(4usize, 6usize)];
    let (b, k, n, c, g) = (1usize, 7usize, 2usize, 8usize, 2usize);
    // a level that is a transposed (strided) view
    let base = f32t(prand(&[b, n, c, 6, 4], 90, -1.0, 1.0));
    let strided = base.transpose(3, 4).unwrap();
    assert!(!strided.is_contiguous());
    let pts = prand(&[b, k, n, 2], 91, -0.1, 1.1);
    let w = prand(&[b, k, n, 1, g], 92, 0.0, 1.0);
    let m1 = AggregationMaps::new(&[strided.clone()]).unwrap();
    let m2 = AggregationMaps::new(&[strided.contiguous().unwrap()]).unwrap();
    assert_eq!((m1.batch(), m1.cams(), m1.levels(), m1.channels()), (b, n, 1, c));
    assert_eq!(m1.spatial_shapes(), &shapes);
    let y1 = deformable_aggregation(&m1, &pts, &w).unwrap();
    assert_eq!(y1.dtype(), DType::F32);
    let y2 = deformable_aggregation(&m2, &f32t(pts.clone()), &f32t(w.clone())).unwrap();
    assert_close(&y1, &y2, 0.0, 0.0, "strided level, f64 points");
    let y3 = deformable_aggregation_composed(&m1, &pts, &w).unwrap();
    assert_close(&y1, &y3, 1e-6, 0.0, "composed on strided level");
}

#[test]
fn deform_agg_rejects_wrong_shapes_naming_the_argument() {
    let z = |s: &[usize]| Tensor::zeros(s, DType::F32, &Device::Cpu).unwrap();
    let e = AggregationMaps::new(&[]).unwrap_err().to_string();
    assert!(e.contains("levels"), "{e}");
    let e = AggregationMaps::new(&[z(&[1, 2, 4, 3, 3]), z(&[1, 2, 8, 2, 2])]).unwrap_err().to_string();
    assert!(e.contains("levels") && e.contains("level 1"), "{e}");
    let e = AggregationMaps::new(&[z(&[2, 4, 3, 3])]).unwrap_err().to_string();
    assert!(e.contains("levels"), "{e}");
    let maps = AggregationMaps::new(&[z(&[1, 2, 4, 3, 3]), z(&[1, 2, 4, 2, 2])]).unwrap();
    let ok_w = z(&[1, 5, 2, 2, 2]);
    for bad in [z(&[1, 5, 3, 2]), z(&[2, 5, 2, 2]), z(&[1, 5, 2, 3]), z(&[1, 5, 2])] {
        for composed in [false, true] {
            let r = if composed { deformable_aggregation_composed(&maps, &bad, &ok_w) } else { deformable_aggregation(&maps, &bad, &ok_w) };
            let e = r.unwrap_err().to_string();
            assert!(e.contains("points"), "{e}");
        }
    }
    let ok_p = z(&[1, 5, 2, 2]);
    // wrong K, wrong L, G not dividing C = 4, G = 0, wrong rank
    for bad in [z(&[1, 4, 2, 2, 2]), z(&[1, 5, 2, 3, 2]), z(&[1, 5, 2, 2, 3]), z(&[1, 5, 2, 2, 0]), z(&[1, 5, 2, 2])] {
        let e = deformable_aggregation(&maps, &ok_p, &bad).unwrap_err().to_string();
        assert!(e.contains("weights"), "{e}");
    }
    assert_eq!(deformable_aggregation(&maps, &ok_p, &ok_w).unwrap().dims(), &[1, 5, 4]);
}
