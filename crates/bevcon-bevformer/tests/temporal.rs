//! The temporal queue: `Detector::history` lifts the previous frames without gradient, in eval
//! mode, chained oldest first; `queue_length: 1` switches it off.

mod common;

use bevcon_core::rig::relative_transform;
use bevcon_bevformer::{BevFormer, BevFormerConfig};
use bevcon_core::detector::{Detector, FrameInput};
use candle_core::Device;
use candle_nn::VarMap;
use common::*;

fn with_previous(cfg: &BevFormerConfig, dev: &Device) -> bevcon_core::detector::DetectorInput {
    let mut inp = frame_input(cfg, 1, (64, 96), 1, dev);
    for (k, seed) in [(2.0, 2u64), (1.0, 3)] {
        inp.previous.push((FrameInput::new(rand_tensor(&[1, cfg.num_cams, 3, 64, 96], seed, dev), ring_rig(1, cfg.num_cams, (64, 96), dev)), se2(1, 0.05 * k, -2.0 * k, 0.3 * k, dev)));
    }
    inp
}

#[test]
fn history_is_the_detached_final_bev_of_the_previous_frames() {
    let dev = Device::Cpu;
    let cfg = small_cfg();
    let vm = VarMap::new();
    let m = BevFormer::fresh(&cfg, &vm, &dev).unwrap();
    let inp = with_previous(&cfg, &dev);
    let h = m.history(&inp).unwrap().expect("history with previous frames");
    assert_eq!(h.prev.dims(), &[1, cfg.embed_dims, cfg.bev_h, cfg.bev_w]);
    assert_eq!(h.prev_to_cur.to_vec3::<f32>().unwrap(), se2(1, 0.05, -2.0, 0.3, &dev).to_vec3::<f32>().unwrap());
    // eval mode: deterministic
    let h2 = m.history(&inp).unwrap().unwrap();
    let d = (&h.prev - &h2.prev).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(d, 0.0);
    // the history changes the current frame's losses, and the step still back-propagates
    let lh = m.losses(&inp, &[random_targets(2, 4, &dev)]).unwrap().total().unwrap();
    let mut single = inp.clone();
    single.previous.clear();
    let l1 = m.losses(&single, &[random_targets(2, 4, &dev)]).unwrap().total().unwrap();
    assert!(m.history(&single).unwrap().is_none());
    assert_ne!(lh.to_scalar::<f32>().unwrap(), l1.to_scalar::<f32>().unwrap());
    lh.backward().unwrap();
}

#[test]
fn queue_length_one_switches_temporal_training_off() {
    let dev = Device::Cpu;
    let cfg = BevFormerConfig { queue_length: 1, ..small_cfg() };
    let vm = VarMap::new();
    let m = BevFormer::fresh(&cfg, &vm, &dev).unwrap();
    assert!(m.history(&with_previous(&cfg, &dev)).unwrap().is_none());
}

#[test]
fn relative_transform_chains_frames_through_the_current_one() {
    let dev = Device::Cpu;
    let a = se2(2, 0.3, 1.0, -2.0, &dev); // frame a -> current
    let b = se2(2, -0.2, 4.0, 0.5, &dev); // frame b -> current
    let ab = relative_transform(&a, &b).unwrap(); // a -> b
    // b_to_cur * (a -> b) == a_to_cur
    let back = b.matmul(&ab).unwrap();
    let d = (back - &a).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(d < 1e-5, "{d}");
}

#[test]
fn sequential_prediction_carries_the_bev_like_the_queue() {
    let dev = Device::Cpu;
    let cfg = BevFormerConfig { queue_length: 2, ..small_cfg() };
    let vm = VarMap::new();
    let m = BevFormer::fresh(&cfg, &vm, &dev).unwrap();
    let prev_frame = FrameInput::new(rand_tensor(&[1, cfg.num_cams, 3, 64, 96], 8, &dev), ring_rig(1, cfg.num_cams, (64, 96), &dev));
    let cur = frame_input(&cfg, 1, (64, 96), 9, &dev);
    let p2c = se2(1, 0.1, -1.5, 0.2, &dev);
    // frame by frame: the previous frame without history, then the current one with its BEV
    let (_, bev0) = m.predict_sequential(&prev_frame, None).unwrap();
    assert_eq!(bev0.dims(), &[1, cfg.embed_dims, cfg.bev_h, cfg.bev_w]);
    let h = bevcon_core::view::History::new(bev0, p2c.clone());
    let (seq, _) = m.predict_sequential(&cur.current, Some(&h)).unwrap();
    // the same through the queue (Detector::predict with one previous frame)
    let mut q = cur.clone();
    q.previous.push((prev_frame, p2c));
    let batch = m.predict(&q).unwrap();
    assert_eq!(seq[0].len(), batch[0].len());
    for (a, b) in seq[0].iter().zip(&batch[0]) {
        assert_eq!(a.label, b.label);
        assert!((a.score - b.score).abs() < 1e-5);
        assert!(a.bev_box.iter().zip(&b.bev_box).all(|(x, y)| (x - y).abs() < 1e-3));
    }
}
