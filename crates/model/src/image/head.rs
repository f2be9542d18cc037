//! A stage head (MSG-CHN's `prdct` with a second output channel; docs/design.md, "The network"):
//! ReLU → conv3×3 → ReLU → conv3×3(C → 2); channel 0 is depth (a residual on the up-sampled
//! previous depth in stages 2 and 3), channel 1 the confidence logit (`C = sigmoid`).

use burn::module::Module;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};

use super::msgchn_layers::ConvPair;
use crate::ops::Policy;

#[derive(Module, Debug)]
pub struct DepthHead {
    pub convs: ConvPair,
}

impl DepthHead {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self { convs: ConvPair::new(channels, channels, 2, 1, true, device) }
    }

    /// `feature: [B, C, h, w]`, `base`: the up-sampled previous depth `[B, 1, h, w]` (stages 2
    /// and 3) → `(depth [B, 1, h, w], confidence [B, 1, h, w] in (0, 1))`.
    pub fn forward(&self, feature: Tensor<4>, base: Option<Tensor<4>>, policy: Policy) -> (Tensor<4>, Tensor<4>) {
        let out = self.convs.forward(feature, policy); // [B, 2, h, w]
        let [b, _, h, w] = out.dims();
        let depth = out.clone().slice([0..b, 0..1, 0..h, 0..w]);
        let logit = out.slice([0..b, 1..2, 0..h, 0..w]);
        let depth = match base {
            Some(p) => depth + p,
            None => depth,
        };
        (depth, sigmoid(logit))
    }
}
