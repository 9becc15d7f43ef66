//! The image encoder every family with a ResNet + FPN uses: a torchvision-named ResNet
//! (`img_backbone.*`) and an FPN (`img_neck.*`), as one [`ImageEncoder`].

use bevcon_core::detector::ImageEncoder;
use bevcon_core::view::ImageFeatures;
use bevcon_kernels::profile::timed;
use bevcon_layers::fpn::{Fpn, FpnConfig};
use bevcon_layers::resnet::{ResNet, ResNetConfig};
use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::error::{check_dims, config_err, Result};

/// Backbone + neck as an [`ImageEncoder`].
#[derive(Debug, Clone)]
pub struct ResNetFpnEncoder {
    backbone: ResNet,
    neck: Fpn,
    strides: Vec<usize>,
    in_channels: usize,
}

impl ResNetFpnEncoder {
    /// Builds the encoder from the model's root `vb` (`img_backbone.`, `img_neck.`), so BEVCon
    /// can build an EMA twin from another variable set with identical names. `strides`: the
    /// stride of each neck output in input pixels.
    pub fn new(backbone: &ResNetConfig, neck: &FpnConfig, strides: Vec<usize>, vb: VarBuilder) -> Result<Self> {
        let enc = Self { backbone: ResNet::new(backbone, vb.pp("img_backbone"))?, neck: Fpn::new(neck, vb.pp("img_neck"))?, strides, in_channels: backbone.in_channels };
        Ok(enc)
    }

    /// The backbone (its BatchNorms for EMA / checkpoints).
    pub fn backbone(&self) -> &ResNet {
        &self.backbone
    }

    /// `images`: `[B, N, 3, H, W]` -> levels `[B, N, C, H_l, W_l]` (H, W divisible by the
    /// largest stride keep the reference's sizes).
    pub fn run(&self, images: &Tensor, train: bool) -> Result<ImageFeatures> {
        let d = images.dims();
        check_dims(images, "ResNetFpnEncoder images", &[usize::MAX, usize::MAX, self.in_channels, usize::MAX, usize::MAX])?;
        let (b, n, c, h, w) = (d[0], d[1], d[2], d[3], d[4]);
        let x = images.reshape((b * n, c, h, w))?;
        let feats = timed("image.backbone", || self.backbone.forward_t(&x, train))?;
        let outs = timed("image.neck", || self.neck.forward(&feats))?;
        if outs.len() != self.strides.len() {
            return Err(config_err("img_neck", format!("{} outputs but {} strides", outs.len(), self.strides.len())));
        }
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

impl ImageEncoder for ResNetFpnEncoder {
    fn forward(&self, images: &Tensor, train: bool) -> bevcon_core::Result<ImageFeatures> {
        Ok(self.run(images, train)?)
    }
}
