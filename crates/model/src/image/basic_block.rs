//! The ResNet BasicBlock of torchvision (`torchvision/models/resnet.py`, `BasicBlock`):
//! conv3×3(stride) → BN → ReLU → conv3×3 → BN, plus the identity or a 1×1 conv + BN
//! down-sampling shortcut, then ReLU. Convolutions have no bias.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use crate::ops::{self, Policy};

/// torchvision's init: Kaiming-normal, fan-out, ReLU gain.
pub(crate) const KAIMING: Initializer =
    Initializer::KaimingNormal { gain: std::f64::consts::SQRT_2, fan_out_only: true };

pub(crate) fn conv_no_bias(c_in: usize, c_out: usize, kernel: usize, stride: usize, device: &Device) -> Conv2d {
    let p = kernel / 2;
    Conv2dConfig::new([c_in, c_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(false)
        .with_initializer(KAIMING)
        .init(device)
}

#[derive(Module, Debug)]
pub struct Downsample {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub downsample: Option<Downsample>,
}

impl BasicBlock {
    pub fn new(c_in: usize, c_out: usize, stride: usize, device: &Device) -> Self {
        let downsample = (stride != 1 || c_in != c_out).then(|| Downsample {
            conv: conv_no_bias(c_in, c_out, 1, stride, device),
            bn: BatchNormConfig::new(c_out).init(device),
        });
        Self {
            conv1: conv_no_bias(c_in, c_out, 3, stride, device),
            bn1: BatchNormConfig::new(c_out).init(device),
            conv2: conv_no_bias(c_out, c_out, 3, 1, device),
            bn2: BatchNormConfig::new(c_out).init(device),
            downsample,
        }
    }

    /// `[B, c_in, H, W] → [B, c_out, H/stride, W/stride]`.
    pub fn forward(&self, x: Tensor<4>, policy: Policy) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => d.bn.forward(ops::conv2d(&d.conv, x.clone(), policy)),
            None => x.clone(),
        };
        let y = relu(self.bn1.forward(ops::conv2d(&self.conv1, x, policy)));
        let y = self.bn2.forward(ops::conv2d(&self.conv2, y, policy));
        relu(y + identity)
    }
}
