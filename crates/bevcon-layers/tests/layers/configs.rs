//! Config types: documented defaults and unknown-field rejection.

use bevcon_layers::contrastive::{ContrastForm, ContrastiveConfig, Negatives};
use bevcon_layers::fpn::{ExtraConvs, FpnConfig};
use bevcon_layers::losses::{FocalConfig, Reduction};
use bevcon_layers::norm::BatchNormConfig;
use bevcon_layers::resnet::{ResNetConfig, ResNetStyle};
use bevcon_layers::roi_align::RoiAlignConfig;

#[test]
fn configs_fill_documented_defaults_from_minimal_json() {
    let r: ResNetConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(r, ResNetConfig::default());
    assert_eq!((r.depth, r.frozen_stages, r.out_indices.clone(), r.style), (50, -1, vec![0, 1, 2, 3], ResNetStyle::Pytorch));
    let b: BatchNormConfig = serde_json::from_str("{}").unwrap();
    assert_eq!((b.eps, b.momentum, b.norm_eval, b.requires_grad), (1e-5, 0.1, false, true));
    let f: FpnConfig = serde_json::from_str(r#"{"in_channels": [2048], "num_outs": 1, "add_extra_convs": "on_output"}"#).unwrap();
    assert_eq!((f.out_channels, f.start_level, f.end_level, f.add_extra_convs), (256, 0, -1, ExtraConvs::OnOutput));
    let c: ContrastiveConfig = serde_json::from_str("{}").unwrap();
    assert_eq!((c.tau, c.form, c.negatives), (0.2, ContrastForm::Paper, Negatives::Frame));
    let a: RoiAlignConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(a, RoiAlignConfig::default());
    let fo: FocalConfig = serde_json::from_str(r#"{"alpha": 0.25, "gamma": 2.0}"#).unwrap();
    assert_eq!((fo.reduction, fo.loss_weight), (Reduction::Mean, 1.0));
    let bevformer: ResNetConfig = serde_json::from_str(r#"{"out_indices": [3], "frozen_stages": 1, "norm": {"norm_eval": true, "requires_grad": false}}"#).unwrap();
    assert_eq!(bevformer.norm, BatchNormConfig::frozen());
}

#[test]
fn configs_reject_unknown_fields() {
    assert!(serde_json::from_str::<ResNetConfig>(r#"{"depht": 50}"#).is_err());
    assert!(serde_json::from_str::<BatchNormConfig>(r#"{"momentun": 0.1}"#).is_err());
    assert!(serde_json::from_str::<ContrastiveConfig>(r#"{"temperature": 0.1}"#).is_err());
    assert!(serde_json::from_str::<RoiAlignConfig>(r#"{"size": [2, 2]}"#).is_err());
}
