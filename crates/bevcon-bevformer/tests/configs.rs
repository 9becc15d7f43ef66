//! The project's YAML files parse into `BevFormerConfig` and equal the reference values.

use bevcon_bevformer::BevFormerConfig;
use serde::Deserialize;

#[derive(Deserialize)]
struct ModelSection {
    family: String,
    bevformer: BevFormerConfig,
}

#[derive(Deserialize)]
struct File {
    model: ModelSection,
}

fn load(rel: &str) -> BevFormerConfig {
    let path = format!("{}/../../configs/{rel}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let f: File = serde_norway::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(f.model.family, "bevformer");
    f.model.bevformer.validate().unwrap();
    f.model.bevformer
}

#[test]
fn tiny_yaml_equals_the_reference_tiny_config() {
    let c = load("bevformer_tiny.yaml");
    assert_eq!(c, BevFormerConfig::tiny().with_can_bus());
    assert_eq!((c.bev_h, c.bev_w, c.encoder.num_layers, c.embed_dims, c.num_query), (50, 50, 3, 256, 900));
    assert_eq!(c.input_hw, Some([480, 800]));
    assert_eq!(c.img_backbone.depth, 50);
}

#[test]
fn base_yaml_equals_the_reference_base_config() {
    let c = load("bevformer_base.yaml");
    assert_eq!(c, BevFormerConfig::base().with_can_bus());
    assert_eq!((c.bev_h, c.bev_w, c.encoder.num_layers, c.num_levels()), (200, 200, 6, 3));
    assert_eq!(c.img_backbone.stage_with_dcn, [false, false, true, true]);
    assert_eq!(c.feature_strides(), vec![8, 16, 32]);
}

#[test]
fn synth_yaml_keeps_the_tiny_view_transform_with_smaller_sizes_and_the_dense_head() {
    use bevcon_bevformer::config::HeadType;
    let c = load("synth/bevformer_tiny.yaml");
    let t = BevFormerConfig::tiny();
    // the view transform of tiny: its encoder depth, BEV grid and range, one feature level, R50
    assert_eq!((c.encoder.num_layers, c.num_levels(), c.img_backbone.depth), (t.encoder.num_layers, t.num_levels(), 50));
    let xy = |r: [f64; 6]| [r[0], r[1], r[3], r[4]];
    assert_eq!((c.bev_h, c.bev_w, xy(c.pc_range)), (t.bev_h, t.bev_w, xy(t.pc_range)));
    assert!(c.embed_dims < t.embed_dims && c.img_backbone.base_channels < t.img_backbone.base_channels);
    // the stated changes: the pillar heights (z range) in the ego frame, the dense head, C2
    // features, no temporal queue
    assert_eq!((t.pc_range[2], t.pc_range[5]), (-5.0, 3.0));
    assert_eq!((c.pc_range[2], c.pc_range[5]), (-1.0, 3.0));
    assert_eq!((c.head, t.head), (HeadType::Center, HeadType::Detr));
    assert_eq!(c.feature_strides(), vec![4]);
    assert_eq!(c.queue_length, 1);
    // and the perspective head on the image features (off in the reference configs)
    assert!(c.aux_perspective.enabled && !t.aux_perspective.enabled);
    assert!(!load("bevformer_tiny.yaml").aux_perspective.enabled);
    // the decoding of the eighth session: no max-pool NMS for cones and barriers (classes 8, 9),
    // 500 boxes, at most 50 of a class
    assert_eq!(c.center_head.nms_kernel_per_class, Some(vec![3, 3, 3, 3, 3, 3, 3, 3, 1, 1]));
    assert_eq!((c.decode.max_num, c.decode.max_per_class), (500, Some(50)));
    assert!(c.validate().is_ok());
}

#[test]
fn unknown_keys_are_rejected() {
    let y = "embed_dims: 256\nbev_hh: 50\n";
    assert!(serde_norway::from_str::<BevFormerConfig>(y).is_err());
    let y = "encoder: {num_layer: 3}\n";
    assert!(serde_norway::from_str::<BevFormerConfig>(y).is_err());
    // an empty section is the tiny default
    let c: BevFormerConfig = serde_norway::from_str("{}").unwrap();
    assert_eq!(c, BevFormerConfig::tiny());
}
