//! The image encoder of the branch, chosen by config: GAA-TSO's ResNet (18 or 34) on RGB-D, or
//! MSG-CHN's own RGB encoder (then the whole branch is MSG-CHN as published).

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::msgchn_encoder::MsgChnEncoder;
use super::resnet_encoder::{RESNET18_BLOCKS, RESNET34_BLOCKS, ResNetEncoder};
use crate::ops::Policy;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    /// ResNet-18 BasicBlocks on `cat(normalised RGB, raw depth)`.
    #[default]
    Resnet18,
    /// ResNet-34 BasicBlocks on `cat(normalised RGB, raw depth)`.
    Resnet34,
    /// MSG-CHN's RGB encoder on RGB in 0..1 (raw depth enters only through the hourglasses).
    Msgchn,
}

// One encoder per model: the size difference between the variants does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Encoder {
    ResNet(ResNetEncoder),
    MsgChn(MsgChnEncoder),
}

/// ImageNet statistics used to normalise RGB for the ResNet encoder.
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

impl Encoder {
    pub fn new(kind: EncoderKind, channels: usize, device: &Device) -> Self {
        match kind {
            EncoderKind::Resnet18 => Self::ResNet(ResNetEncoder::new(4, channels, RESNET18_BLOCKS, device)),
            EncoderKind::Resnet34 => Self::ResNet(ResNetEncoder::new(4, channels, RESNET34_BLOCKS, device)),
            EncoderKind::Msgchn => Self::MsgChn(MsgChnEncoder::new(3, channels, device)),
        }
    }

    /// `rgb: [B, 3, H, W]` (0..1), `raw_depth: [B, 1, H, W]` (metres) → guidance at 1, 1/2,
    /// 1/4, 1/8, 1/16, each `[B, C, ·, ·]`.
    pub fn forward(&self, rgb: Tensor<4>, raw_depth: Tensor<4>, policy: Policy) -> [Tensor<4>; 5] {
        match self {
            Self::MsgChn(e) => e.forward(rgb, policy),
            Self::ResNet(e) => {
                let device = rgb.device();
                let mean = Tensor::<1>::from_floats(MEAN, &device).reshape([1, 3, 1, 1]);
                let std = Tensor::<1>::from_floats(STD, &device).reshape([1, 3, 1, 1]);
                let x = Tensor::cat(vec![(rgb - mean) / std, raw_depth], 1); // [B, 4, H, W]
                e.forward(x, policy)
            }
        }
    }
}
