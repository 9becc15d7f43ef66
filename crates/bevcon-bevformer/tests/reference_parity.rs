//! Parity with the PyTorch reference (a transcription of BEVFormer's TSA / SCA /
//! point_sampling / decoder layer on mmcv's deformable attention and torch's
//! nn.MultiheadAttention): `scripts/reference_layers.py` writes the fixture (random weights,
//! batch 1, eval mode, 2 image levels, a previous BEV and shifted TSA references).

mod common;

use bevcon_bevformer::config::{DecoderConfig, EncoderConfig};
use bevcon_bevformer::decoder::DetrDecoderLayer;
use bevcon_bevformer::encoder::{BevFormerLayer, EncoderInputs};
use bevcon_bevformer::geometry::{pillar_points, ref_2d, CameraHits};
use bevcon_bevformer::BevFormerConfig;
use bevcon_layers::fpn::FpnConfig;
use bevcon_layers::resnet::ResNetConfig;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

fn cfg() -> BevFormerConfig {
    let t = BevFormerConfig::tiny();
    BevFormerConfig {
        img_backbone: ResNetConfig { base_channels: 8, out_indices: vec![2, 3], ..t.img_backbone.clone() },
        img_neck: FpnConfig { in_channels: vec![128, 256], out_channels: 32, num_outs: 2, ..t.img_neck.clone() },
        embed_dims: 32,
        num_cams: 2,
        bev_h: 6,
        bev_w: 7,
        input_hw: None,
        encoder: EncoderConfig { num_layers: 1, num_heads: 4, ffn_dims: 64, ..EncoderConfig::default() },
        decoder: DecoderConfig { num_layers: 1, num_heads: 4, ffn_dims: 64, ..DecoderConfig::default() },
        ..t
    }
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

fn fixture() -> std::collections::HashMap<String, Tensor> {
    let path = format!("{}/tests/fixtures/reference_layers.safetensors", env!("CARGO_MANIFEST_DIR"));
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

#[test]
fn encoder_layer_matches_the_reference_with_and_without_history() {
    let t = fixture();
    let cfg = cfg();
    let vb = VarBuilder::from_tensors(t.clone(), DType::F32, &Device::Cpu);
    let layer = BevFormerLayer::new(&cfg, vb.pp("enc")).unwrap();
    let m: Vec<f32> = t["in.lidar2img"].flatten_all().unwrap().to_vec1().unwrap();
    let hits = CameraHits::compute(&m, 1, 2, (32, 48), &pillar_points(&cfg.grid(), (-5.0, 3.0), 4));
    // point_sampling: the same queries are visible per camera
    let any: Vec<Vec<Vec<f32>>> = t["in.bev_mask_any"].to_vec3().unwrap();
    for (cam, mask) in any.iter().enumerate() {
        let want: Vec<u32> = (0..42u32).filter(|&q| mask[0][q as usize] > 0.5).collect();
        let ml = hits.max_len;
        let got: Vec<u32> = hits.scatter[cam * ml..cam * ml + hits.hits[0][cam]].to_vec();
        assert!(!want.is_empty() && want.len() < 42, "the fixture camera sees some of the queries");
        assert_eq!(got, want, "camera {cam}");
    }
    let shapes = [(4, 6), (2, 3)];
    let inp = EncoderInputs {
        bev_query: &t["in.bev_query"],
        bev_pos: &t["in.pos"],
        value: &t["in.value"],
        shapes: &shapes,
        hits: &hits,
        tsa_refs: &t["in.hybrid_ref"],
        prev: Some(&t["in.prev"]),
        bev_hw: (6, 7),
        train: false,
    };
    let out = layer.forward(&t["in.query"], &inp).unwrap();
    let d = max_diff(&out, &t["out.enc"]);
    assert!(d < 1e-4, "with history: max difference {d}");
    let r: Vec<f32> = ref_2d(6, 7).iter().flat_map(|r| [r[0], r[1]]).collect();
    let refs = Tensor::from_vec([r.clone(), r].concat(), (2, 42, 2), &Device::Cpu).unwrap();
    let inp = EncoderInputs { tsa_refs: &refs, prev: None, ..inp };
    let out = layer.forward(&t["in.query"], &inp).unwrap();
    let d = max_diff(&out, &t["out.enc_nohist"]);
    assert!(d < 1e-4, "without history: max difference {d}");
    assert!(max_diff(&t["out.enc"], &t["out.enc_nohist"]) > 1e-2, "the history must matter in the fixture");
}

#[test]
fn decoder_layer_matches_the_reference() {
    let t = fixture();
    let cfg = cfg();
    let vb = VarBuilder::from_tensors(t.clone(), DType::F32, &Device::Cpu);
    let layer = DetrDecoderLayer::new(&cfg, vb.pp("dec")).unwrap();
    let out = layer.forward(&t["in.dq"], &t["in.dpos"], &t["in.dbev"], &t["in.dref"], (6, 7), false).unwrap();
    let d = max_diff(&out, &t["out.dec"]);
    assert!(d < 1e-4, "max difference {d}");
}

#[test]
fn head_with_iterative_box_refinement_matches_the_reference() {
    let t = fixture();
    let cfg = BevFormerConfig { num_query: 10, decoder: DecoderConfig { num_layers: 2, ..cfg().decoder }, ..cfg() };
    let vb = VarBuilder::from_tensors(t.clone(), DType::F32, &Device::Cpu);
    let head = bevcon_bevformer::DetrHead::new(&cfg, vb.pp("pts_bbox_head")).unwrap();
    let out = head.forward(&t["in.hbev"], false).unwrap();
    for l in 0..2 {
        let dc = max_diff(&out.cls[l], &t[&format!("out.head_cls.{l}")]);
        let db = max_diff(&out.boxes[l], &t[&format!("out.head_box.{l}")]);
        assert!(dc < 1e-4 && db < 1e-3, "layer {l}: cls {dc}, boxes {db} (metres)");
    }
}

#[test]
fn matching_and_losses_match_the_reference() {
    let t = fixture();
    let cfg = BevFormerConfig { num_query: 10, decoder: DecoderConfig { num_layers: 2, ..cfg().decoder }, ..cfg() };
    let vb = VarBuilder::from_tensors(t.clone(), DType::F32, &Device::Cpu);
    let head = bevcon_bevformer::DetrHead::new(&cfg, vb.pp("pts_bbox_head")).unwrap();
    let out = bevcon_bevformer::detr_head::HeadOutputs {
        cls: (0..2).map(|l| t[&format!("out.head_cls.{l}")].clone()).collect(),
        boxes: (0..2).map(|l| t[&format!("out.head_box.{l}")].clone()).collect(),
    };
    let labels: Vec<u32> = t["in.gt_labels"].to_vec1::<f32>().unwrap().iter().map(|&x| x as u32).collect();
    let targets = bevcon_core::targets::BoxTargets { boxes: t["in.gt_boxes"].clone(), labels, velocity_valid: vec![true; 3], instance_ids: vec![0, 1, 2] };
    // the matching itself
    let a = bevcon_heads::assign::HungarianAssigner { cls_weight: cfg.loss.match_cls_weight, reg_weight: cfg.loss.match_reg_weight, alpha: cfg.loss.focal_alpha, gamma: cfg.loss.focal_gamma };
    for l in 0..2 {
        let cls: Vec<f32> = out.cls[l].flatten_all().unwrap().to_vec1().unwrap();
        let code: Vec<f32> = out.boxes[l].flatten_all().unwrap().to_vec1().unwrap();
        let gt: Vec<Vec<f32>> = targets.boxes.to_vec2().unwrap();
        let gtc: Vec<[f32; 10]> = gt.iter().map(|r| bevcon_heads::box_code::encode_box(&[r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]])).collect();
        let pairs = a.assign(&cls, 10, &code, &targets.labels, &gtc).unwrap();
        let want: Vec<f32> = t[&format!("out.match.d{l}")].to_vec1().unwrap();
        for (j, w) in want.iter().enumerate() {
            assert!(pairs.contains(&(*w as usize, j)), "layer {l}: gt {j} should match query {w}, got {pairs:?}");
        }
    }
    let terms = head.losses_of(&out, &[targets]).unwrap();
    for (name, v) in &terms.terms {
        let want = t[&format!("out.loss.{name}")].to_vec1::<f32>().unwrap()[0];
        let got = v.to_scalar::<f32>().unwrap();
        assert!((got - want).abs() < 1e-4 * (1.0 + want.abs()), "{name}: {got} vs reference {want}");
    }
    assert_eq!(terms.terms.len(), 4);
}
