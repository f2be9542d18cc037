//! GAA-TSO's image feature extractor (paper §III-B): a torchvision-layout ResNet
//! (18 or 34, BasicBlocks) on the 4-channel `cat(normalised RGB, raw depth)`, stem 7×7 s2 + BN +
//! ReLU + max-pool, taps at 1/2 (stem), 1/4 (layer1), 1/8 (layer2) and 1/16 (layer3), a
//! full-resolution MSG-CHN-style block for the 1/1 guidance, and 1×1 projections of every tap
//! to the hourglass channel width `C` (MSG-CHN fuses guidance by addition). layer4 is not used.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use super::basic_block::{BasicBlock, conv_no_bias};
use super::msgchn_layers::{ConvPair, conv};
use crate::ops::{self, Policy};

/// Blocks per layer (layer1..layer3) of torchvision's ResNet-18 and ResNet-34.
pub const RESNET18_BLOCKS: [usize; 3] = [2, 2, 2];
pub const RESNET34_BLOCKS: [usize; 3] = [3, 4, 6];
/// Channels of the stem and of layer1..layer3.
pub const RESNET_CHANNELS: [usize; 4] = [64, 64, 128, 256];

#[derive(Module, Debug)]
pub struct ResNetEncoder {
    pub stem_conv: Conv2d,
    pub stem_bn: BatchNorm,
    pub pool: MaxPool2d,
    pub layers: Vec<Vec<BasicBlock>>,
    /// Full-resolution guidance: conv3×3(c_in → C) → ReLU → conv3×3(C → C).
    pub full_res: ConvPair,
    /// 1×1 projections of the stem, layer1, layer2, layer3 to `C` channels.
    pub proj: Vec<Conv2d>,
}

impl ResNetEncoder {
    pub fn new(c_in: usize, channels: usize, blocks: [usize; 3], device: &Device) -> Self {
        let [c0, ..] = RESNET_CHANNELS;
        let mut layers = Vec::new();
        let mut c = c0;
        for (i, &n) in blocks.iter().enumerate() {
            let c_out = RESNET_CHANNELS[i + 1];
            let stride = if i == 0 { 1 } else { 2 };
            layers.push(
                (0..n)
                    .map(|b| {
                        BasicBlock::new(if b == 0 { c } else { c_out }, c_out, if b == 0 { stride } else { 1 }, device)
                    })
                    .collect(),
            );
            c = c_out;
        }
        Self {
            stem_conv: conv_no_bias(c_in, c0, 7, 2, device),
            stem_bn: BatchNormConfig::new(c0).init(device),
            pool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            layers,
            full_res: ConvPair::new(c_in, channels, channels, 1, false, device),
            proj: RESNET_CHANNELS.iter().map(|&ch| conv(ch, channels, 1, 1, device)).collect(),
        }
    }

    /// `[B, c_in, H, W]` → five maps `[B, C, H/2^i, W/2^i]`, i = 0..4 (H, W multiples of 16).
    pub fn forward(&self, x: Tensor<4>, policy: Policy) -> [Tensor<4>; 5] {
        let x0 = self.full_res.forward(x.clone(), policy); // [B, C, H, W]
        let stem = relu(self.stem_bn.forward(ops::conv2d(&self.stem_conv, x, policy))); // [B, 64, H/2, W/2]
        let mut taps = vec![stem.clone()];
        let mut y = self.pool.forward(stem); // [B, 64, H/4, W/4]
        for layer in &self.layers {
            for block in layer {
                y = block.forward(y, policy);
            }
            taps.push(y.clone()); // [B, 64|128|256, H/4|8|16, W/4|8|16]
        }
        let mut p = taps.into_iter().zip(&self.proj).map(|(t, proj)| ops::conv2d(proj, t, policy));
        let (x1, x2, x3, x4) = (p.next().unwrap(), p.next().unwrap(), p.next().unwrap(), p.next().unwrap());
        [x0, x1, x2, x3, x4]
    }

    /// Trainable parameters of the torchvision part (stem and layer1..layer3), for comparing
    /// with torchvision's `parameters()` count: Burn's `num_params` also counts BatchNorm's
    /// running mean and variance, which torchvision keeps as buffers.
    pub fn torchvision_part_params(&self) -> usize {
        let running = |bn: &BatchNorm| 2 * bn.gamma.val().dims()[0];
        let mut bns = vec![&self.stem_bn];
        for b in self.layers.iter().flatten() {
            bns.extend([&b.bn1, &b.bn2]);
            bns.extend(b.downsample.as_ref().map(|d| &d.bn));
        }
        let all = self.stem_conv.num_params()
            + self.stem_bn.num_params()
            + self.layers.iter().flatten().map(|b| b.num_params()).sum::<usize>();
        all - bns.into_iter().map(running).sum::<usize>()
    }
}
