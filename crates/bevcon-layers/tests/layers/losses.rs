//! Losses: parity with the mmdet formulas, finite differences, and the contrastive loss.

use bevcon_layers::contrastive::{contrastive_loss, contrastive_loss_masked, ContrastForm, ContrastiveConfig, Negatives, NotNegatives};
use bevcon_layers::losses::*;
use candle_core::{DType, Device, Tensor, Var};

use crate::common::*;

fn grad1(x: &Tensor, f: impl Fn(&Tensor) -> Tensor) -> (Tensor, Tensor) {
    let v = Var::from_tensor(x).unwrap();
    let l = f(v.as_tensor());
    let g = l.backward().unwrap();
    (l, g.get(v.as_tensor()).unwrap().clone())
}

#[test]
fn sigmoid_focal_loss_matches_mmdet_mean_sum_and_avg_factor() {
    let fx = Fx::load("losses.safetensors");
    let (pred, tgt, w) = (fx.t("fo_pred"), fx.t("fo_tgt"), fx.t("fo_w"));
    let cfg = FocalConfig::sigmoid_default();
    let (l, g) = grad1(&pred, |p| sigmoid_focal_loss(p, &tgt, None, &cfg, None).unwrap());
    assert_close(&l, &fx.t("fo_mean"), 1e-6, 1e-5, "focal mean");
    assert_close(&g, &fx.t("fo_gmean"), 1e-7, 1e-4, "focal mean grad");
    let (l, g) = grad1(&pred, |p| sigmoid_focal_loss(p, &tgt, Some(&w), &cfg, Some(3.0)).unwrap());
    assert_close(&l, &fx.t("fo_avg"), 1e-6, 1e-5, "focal avg_factor");
    assert_close(&g, &fx.t("fo_gavg"), 1e-7, 1e-4, "focal avg grad");
    let s = sigmoid_focal_loss(&pred, &tgt, None, &FocalConfig { reduction: Reduction::Sum, ..cfg }, None).unwrap();
    assert_close(&s, &fx.t("fo_sum"), 1e-5, 1e-5, "focal sum");
    assert!(sigmoid_focal_loss(&pred, &tgt, None, &FocalConfig { reduction: Reduction::Sum, ..cfg }, Some(2.0)).is_err());
}

#[test]
fn one_hot_maps_background_label_to_zero_row() {
    let t = one_hot(&[0, 2, 3], 3, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(t.to_vec2::<f32>().unwrap(), vec![vec![1.0, 0.0, 0.0], vec![0.0, 0.0, 1.0], vec![0.0, 0.0, 0.0]]);
    assert!(one_hot(&[5], 3, DType::F32, &Device::Cpu).is_err());
}

#[test]
fn gaussian_focal_loss_matches_mmdet_with_clip_sigmoid_and_peak_count() {
    let fx = Fx::load("losses.safetensors");
    let tgt = fx.t("gf_tgt");
    let cfg = FocalConfig::gaussian_default();
    let (l, g) = grad1(&fx.t("gf_logits"), |x| gaussian_focal_loss(&clip_sigmoid(x, 1e-4).unwrap(), &tgt, None, &cfg, Some(3.0)).unwrap());
    assert_close(&l, &fx.t("gf_loss"), 1e-5, 1e-5, "gaussian focal");
    assert_close(&g, &fx.t("gf_glogits"), 1e-6, 1e-4, "gaussian focal grad");
}

#[test]
fn l1_and_smooth_l1_match_mmdet_with_code_weights() {
    let fx = Fx::load("losses.safetensors");
    let (b, w) = (fx.t("l1_b"), fx.t("l1_w"));
    let (l, g) = grad1(&fx.t("l1_a"), |a| l1_loss(a, &b, Some(&w), Reduction::Mean, Some(4.0)).unwrap());
    assert_close(&l, &fx.t("l1_loss"), 1e-5, 1e-5, "l1");
    assert_close(&g, &fx.t("l1_ga"), 1e-6, 1e-5, "l1 grad");
    let (l, g) = grad1(&fx.t("l1_a"), |a| smooth_l1_loss(a, &b, 0.5, Some(&w), Reduction::Mean, None).unwrap());
    assert_close(&l, &fx.t("sl1_loss"), 1e-6, 1e-5, "smooth l1");
    assert_close(&g, &fx.t("sl1_ga"), 1e-6, 1e-5, "smooth l1 grad");
}

#[test]
fn loss_gradients_equal_finite_differences() {
    let x = prand(&[4, 3], 51, -2.0, 2.0);
    let t = Tensor::from_vec(vec![1.0, 0., 0., 0., 0., 0., 0., 1., 0., 0.3, 0.0, 0.7], (4, 3), &Device::Cpu).unwrap();
    let cfg = FocalConfig::sigmoid_default();
    fd_check(&[x.clone()], &[true], |v| sigmoid_focal_loss(&v[0], &t, None, &cfg, None).unwrap(), 1e-6, 1e-6, 100);
    let hm = Tensor::from_vec(vec![1.0, 0.2, 0.0, 0.5, 0.9, 1.0, 0.1, 0.0, 0.3, 0.6, 0.0, 1.0], (4, 3), &Device::Cpu).unwrap();
    let gcfg = FocalConfig::gaussian_default();
    fd_check(&[x.clone()], &[true], |v| gaussian_focal_loss(&clip_sigmoid(&v[0], 1e-4).unwrap(), &hm, None, &gcfg, Some(3.0)).unwrap(), 1e-6, 1e-6, 100);
    let y = prand(&[4, 3], 52, -2.0, 2.0);
    fd_check(&[x.clone()], &[true], |v| smooth_l1_loss(&v[0], &y, 1.0, None, Reduction::Sum, None).unwrap(), 1e-6, 1e-6, 100);
    fd_check(&[x], &[true], |v| l1_loss(&v[0], &y, None, Reduction::Mean, None).unwrap(), 1e-6, 1e-6, 100);
}

fn frames(fx: &Fx) -> Vec<u32> {
    fx.t("co_frames").to_vec1::<i64>().unwrap().into_iter().map(|v| v as u32).collect()
}

#[test]
fn contrastive_paper_form_excludes_positive_from_denominator_and_matches_torch() {
    let fx = Fx::load("losses.safetensors");
    let (f, ft) = (fx.t("co_f"), fx.t("co_ft"));
    let fr = frames(&fx);
    let cfg = ContrastiveConfig { tau: 0.2, form: ContrastForm::Paper, negatives: Negatives::Frame };
    let (vf, vt) = (Var::from_tensor(&f).unwrap(), Var::from_tensor(&ft).unwrap());
    let l = contrastive_loss(vf.as_tensor(), vt.as_tensor(), &fr, &cfg).unwrap();
    assert_close(&l, &fx.t("co_paper"), 1e-5, 1e-5, "paper loss");
    let g = l.backward().unwrap();
    assert_close(g.get(vf.as_tensor()).unwrap(), &fx.t("co_paper_gf"), 1e-5, 1e-4, "paper d f");
    assert_close(g.get(vt.as_tensor()).unwrap(), &fx.t("co_paper_gft"), 1e-5, 1e-4, "paper d f'");
    let lb = contrastive_loss(&f, &ft, &fr, &ContrastiveConfig { negatives: Negatives::Batch, ..cfg }).unwrap();
    assert_close(&lb, &fx.t("co_batch"), 1e-5, 1e-5, "batch negatives");
}

#[test]
fn contrastive_infonce_form_is_symmetric_and_matches_torch() {
    let fx = Fx::load("losses.safetensors");
    let fr = frames(&fx);
    let cfg = ContrastiveConfig { tau: 0.2, form: ContrastForm::Infonce, negatives: Negatives::Frame };
    let (vf, vt) = (Var::from_tensor(&fx.t("co_f")).unwrap(), Var::from_tensor(&fx.t("co_ft")).unwrap());
    let l = contrastive_loss(vf.as_tensor(), vt.as_tensor(), &fr, &cfg).unwrap();
    assert_close(&l, &fx.t("co_infonce"), 1e-5, 1e-5, "infonce");
    let g = l.backward().unwrap();
    assert_close(g.get(vf.as_tensor()).unwrap(), &fx.t("co_infonce_gf"), 1e-5, 1e-4, "infonce d f");
    assert_close(g.get(vt.as_tensor()).unwrap(), &fx.t("co_infonce_gft"), 1e-5, 1e-4, "infonce d f'");
    let swapped = contrastive_loss(vt.as_tensor(), vf.as_tensor(), &fr, &cfg).unwrap();
    assert_close(&swapped, &l, 1e-6, 0.0, "symmetry");
}

#[test]
fn contrastive_with_fewer_than_two_instances_is_zero_with_a_graph() {
    let f = Var::from_tensor(&prand(&[1, 4], 61, -1.0, 1.0)).unwrap();
    let cfg = ContrastiveConfig::default();
    let l = contrastive_loss(f.as_tensor(), f.as_tensor(), &[0], &cfg).unwrap();
    assert_eq!(scalar(&l), 0.0);
    let g = l.backward().unwrap();
    assert!(g.get(f.as_tensor()).is_some(), "zero loss must still have a graph");
    // two instances in different frames with frame negatives: nothing to contrast
    let f2 = Var::from_tensor(&prand(&[2, 4], 62, -1.0, 1.0)).unwrap();
    let l = contrastive_loss(f2.as_tensor(), f2.as_tensor(), &[0, 1], &cfg).unwrap();
    assert_eq!(scalar(&l), 0.0);
    assert!(!scalar(&l).is_nan());
    let empty = Tensor::zeros((0, 4), DType::F64, &Device::Cpu).unwrap();
    assert_eq!(scalar(&contrastive_loss(&empty, &empty, &[], &cfg).unwrap()), 0.0);
}

#[test]
fn contrastive_is_stable_at_small_temperature_and_equals_finite_differences() {
    let f = bevcon_layers::contrastive::l2_normalize(&prand(&[5, 3], 63, -1.0, 1.0), 1e-12).unwrap();
    let ft = bevcon_layers::contrastive::l2_normalize(&prand(&[5, 3], 64, -1.0, 1.0), 1e-12).unwrap();
    let fr = [0u32, 0, 1, 1, 1];
    let tiny = ContrastiveConfig { tau: 1e-3, ..Default::default() };
    let l = scalar(&contrastive_loss(&f.to_dtype(DType::F32).unwrap(), &ft.to_dtype(DType::F32).unwrap(), &fr, &tiny).unwrap());
    assert!(l.is_finite(), "{l}");
    for form in [ContrastForm::Paper, ContrastForm::Infonce] {
        for negatives in [Negatives::Frame, Negatives::Batch] {
            let cfg = ContrastiveConfig { tau: 0.3, form, negatives };
            fd_check(&[f.clone(), ft.clone()], &[true, true], |v| contrastive_loss(&v[0], &v[1], &fr, &cfg).unwrap(), 1e-6, 1e-6, 100);
            // through the normalisation too (unnormalised inputs)
            let (a, b) = (prand(&[5, 3], 65, -1.0, 1.0), prand(&[5, 3], 66, -1.0, 1.0));
            let norm = |t: &Tensor| bevcon_layers::contrastive::l2_normalize(t, 1e-12).unwrap();
            fd_check(&[a, b], &[true, true], |v| contrastive_loss(&norm(&v[0]), &norm(&v[1]), &fr, &cfg).unwrap(), 1e-6, 1e-6, 100);
        }
    }
}

/// Eq. 1 by hand in f64: row i's loss over the negatives j (same frame, j != i, not excluded).
fn paper_by_hand(f: &[Vec<f64>], ft: &[Vec<f64>], fr: &[u32], tau: f64, excluded: &dyn Fn(usize, usize) -> bool) -> f64 {
    let n = f.len();
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>() / tau;
    let mut sum = 0.0;
    let mut rows = 0;
    for i in 0..n {
        let negs: Vec<usize> = (0..n).filter(|&j| j != i && fr[i] == fr[j] && !excluded(i, j)).collect();
        if negs.is_empty() {
            continue;
        }
        let denom: f64 = negs.iter().map(|&j| dot(&f[i], &ft[j]).exp()).sum();
        sum += -(dot(&f[i], &ft[i]).exp() / denom).ln();
        rows += 1;
    }
    sum / rows as f64
}

#[test]
fn masked_contrastive_drops_false_negatives_from_the_denominator() {
    let norm = |t: &Tensor| bevcon_layers::contrastive::l2_normalize(t, 1e-12).unwrap();
    let f = norm(&prand(&[5, 3], 71, -1.0, 1.0));
    let ft = norm(&prand(&[5, 3], 72, -1.0, 1.0));
    let fr = [0u32, 0, 0, 1, 1];
    // rows 0 and 2 are the same object (two cameras): not each other's negative
    let groups = [10u64, 11, 10, 12, 13];
    let mask = NotNegatives::same_group(&groups);
    assert_eq!(mask.count(), 2);
    assert!(mask.excluded(0, 2) && mask.excluded(2, 0) && !mask.excluded(0, 1));
    let cfg = ContrastiveConfig { tau: 0.3, form: ContrastForm::Paper, negatives: Negatives::Frame };
    let (fv, ftv) = (f.to_vec2::<f64>().unwrap(), ft.to_vec2::<f64>().unwrap());
    let got = scalar(&contrastive_loss_masked(&f, &ft, &fr, Some(&mask), &cfg).unwrap());
    let want = paper_by_hand(&fv, &ftv, &fr, 0.3, &|i, j| groups[i] == groups[j]);
    assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    // without the mask the loss differs (the defect: a copy of the object is a negative)
    let plain = scalar(&contrastive_loss(&f, &ft, &fr, &cfg).unwrap());
    assert!((plain - paper_by_hand(&fv, &ftv, &fr, 0.3, &|_, _| false)).abs() < 1e-12);
    assert!((plain - got).abs() > 1e-6, "the mask must change the loss");
    // None and an empty mask are the unmasked loss exactly
    assert_eq!(scalar(&contrastive_loss_masked(&f, &ft, &fr, None, &cfg).unwrap()), plain);
    assert_eq!(scalar(&contrastive_loss_masked(&f, &ft, &fr, Some(&NotNegatives::none(5)), &cfg).unwrap()), plain);
    // a frame whose only negative is masked contributes nothing: frame 1 with its pair masked
    let mut m2 = NotNegatives::none(5);
    m2.exclude(3, 4);
    let got2 = scalar(&contrastive_loss_masked(&f, &ft, &fr, Some(&m2), &cfg).unwrap());
    let want2 = paper_by_hand(&fv, &ftv, &fr, 0.3, &|i, j| (i.min(j), i.max(j)) == (3, 4));
    assert!((got2 - want2).abs() < 1e-12, "{got2} vs {want2}");
    // a wrong-size mask is an error
    assert!(contrastive_loss_masked(&f, &ft, &fr, Some(&NotNegatives::none(4)), &cfg).is_err());
    // finite differences through the mask, both forms
    for form in [ContrastForm::Paper, ContrastForm::Infonce] {
        let cfg = ContrastiveConfig { tau: 0.3, form, negatives: Negatives::Frame };
        fd_check(&[f.clone(), ft.clone()], &[true, true], |v| contrastive_loss_masked(&v[0], &v[1], &fr, Some(&mask), &cfg).unwrap(), 1e-6, 1e-6, 100);
    }
}
