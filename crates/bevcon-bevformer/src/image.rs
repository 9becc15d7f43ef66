//! The image encoder: ResNet (`img_backbone.*`, torchvision names) + FPN (`img_neck.*`).

use bevcon_core::detector::ImageEncoder;
use bevcon_core::view::ImageFeatures;
use bevcon_layers::fpn::Fpn;
use bevcon_layers::resnet::ResNet;
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::config::BevFormerConfig;
use crate::error::{check_dims, Result};
use crate::profile::timed;

/// Backbone + neck of BEVFormer as an [`ImageEncoder`].
#[derive(Debug, Clone)]
pub struct BevFormerImageEncoder {
    backbone: ResNet,
    neck: Fpn,
    strides: Vec<usize>,
    in_channels: usize,
}

/// Builds the image encoder from the model's root `vb` (`img_backbone.`, `img_neck.`), so BEVCon
/// can build an EMA twin from another variable set with identical names.
pub fn build_encoder(cfg: &BevFormerConfig, vb: VarBuilder) -> Result<BevFormerImageEncoder> {
    cfg.validate()?;
    Ok(BevFormerImageEncoder {
        backbone: ResNet::new(&cfg.img_backbone, vb.pp("img_backbone"))?,
        neck: Fpn::new(&cfg.img_neck, vb.pp("img_neck"))?,
        strides: cfg.feature_strides(),
        in_channels: cfg.img_backbone.in_channels,
    })
}

impl BevFormerImageEncoder {
    /// The backbone (its BatchNorms for EMA / checkpoints).
    pub fn backbone(&self) -> &ResNet {
        &self.backbone
    }

    /// `images`: `[B, N, 3, H, W]` -> levels `[B, N, C, H_l, W_l]` (H, W divisible by the
    /// largest stride keep the reference's sizes).
    pub fn run(&self, images: &Tensor, train: bool) -> Result<ImageFeatures> {
        let d = images.dims();
        check_dims(images, "BevFormerImageEncoder images", &[usize::MAX, usize::MAX, self.in_channels, usize::MAX, usize::MAX])?;
        let (b, n, c, h, w) = (d[0], d[1], d[2], d[3], d[4]);
        let x = images.reshape((b * n, c, h, w))?;
        let feats = timed("image.backbone", || self.backbone.forward_t(&x, train))?;
        let outs = timed("image.neck", || self.neck.forward(&feats))?;
        let levels = outs
            .iter()
            .map(|t| {
                let (_, ch, fh, fw) = t.dims4()?;
                Ok(t.reshape((b, n, ch, fh, fw))?)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(ImageFeatures { levels, strides: self.strides.clone() })
    }
}

impl ImageEncoder for BevFormerImageEncoder {
    fn forward(&self, images: &Tensor, train: bool) -> bevcon_core::Result<ImageFeatures> {
        Ok(self.run(images, train)?)
    }
}
