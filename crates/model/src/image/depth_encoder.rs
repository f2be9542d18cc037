//! MSG-CHN's depth encoder (`DepthEncoder`): three scales of the stage's depth input, with the
//! previous stage's decoder features added (bilinear ×2) at each scale — the skips between
//! stages of the repository version.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::msgchn_layers::ConvPair;
use super::resample::upsample;
use crate::ops::Policy;

#[derive(Module, Debug)]
pub struct DepthEncoder {
    pub init: ConvPair,
    pub enc1: ConvPair,
    pub enc2: ConvPair,
}

impl DepthEncoder {
    pub fn new(c_in: usize, channels: usize, device: &Device) -> Self {
        Self {
            init: ConvPair::new(c_in, channels, channels, 1, false, device),
            enc1: ConvPair::new(channels, channels, channels, 2, true, device),
            enc2: ConvPair::new(channels, channels, channels, 2, true, device),
        }
    }

    /// `x: [B, c_in, h, w]`; `prev = (x2, x3, x4)` of the previous stage's decoder at
    /// (h/8, h/4, h/2) → `[d0 [B,C,h,w], d1 [B,C,h/2,w/2], d2 [B,C,h/4,w/4]]`.
    pub fn forward(&self, x: Tensor<4>, prev: Option<[Tensor<4>; 3]>, policy: Policy) -> [Tensor<4>; 3] {
        let (p2, p3, p4) = match prev {
            Some([a, b, c]) => (Some(a), Some(b), Some(c)),
            None => (None, None, None),
        };
        let add = |x: Tensor<4>, p: Option<Tensor<4>>| match p {
            Some(p) => x + upsample(p, 2, policy),
            None => x,
        };
        let d0 = add(self.init.forward(x, policy), p4);
        let d1 = add(self.enc1.forward(d0.clone(), policy), p3);
        let d2 = add(self.enc2.forward(d1.clone(), policy), p2);
        [d0, d1, d2]
    }
}
