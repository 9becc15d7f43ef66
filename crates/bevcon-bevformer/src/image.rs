//! BEVFormer's image encoder: the shared ResNet + FPN encoder (`bevcon_heads::encoder`) built
//! from `img_backbone` / `img_neck`.

use bevcon_heads::encoder::ResNetFpnEncoder;
use candle_nn::VarBuilder;

use crate::config::BevFormerConfig;
use crate::error::Result;

/// Builds the image encoder from the model's root `vb` (`img_backbone.`, `img_neck.`), so BEVCon
/// can build an EMA twin from another variable set with identical names.
pub fn build_encoder(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<ResNetFpnEncoder> {
    cfg.validate()?;
    Ok(ResNetFpnEncoder::new(&cfg.img_backbone, &cfg.img_neck, cfg.feature_strides(), vb)?)
}
