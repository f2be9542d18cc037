//! MSG-CHN's depth decoder (`DepthDecoder`) without its prediction convs: guidance is added to
//! the depth features at three scales and decoded to the stage's feature map; the prediction
//! (`prdct`) is the stage head ([`super::head::DepthHead`]), so fusion can sit between them.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::msgchn_layers::UpPair;
use crate::ops::Policy;

#[derive(Module, Debug)]
pub struct DepthDecoder {
    pub dec2: UpPair,
    pub dec1: UpPair,
}

/// The decoder's outputs: `x2, x3, x4` feed the next stage's encoder; `feature = x4 + d0 + c0`
/// is what the head (and, with fusion, GCMF) sees.
pub struct Decoded {
    /// `[B, C, h/4, w/4]`
    pub x2: Tensor<4>,
    /// `[B, C, h/2, w/2]`
    pub x3: Tensor<4>,
    /// `[B, C, h, w]`
    pub x4: Tensor<4>,
    /// `[B, C, h, w]`
    pub feature: Tensor<4>,
}

impl DepthDecoder {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self { dec2: UpPair::new(channels, device), dec1: UpPair::new(channels, device) }
    }

    /// `d`: depth encoder maps at (h, h/2, h/4); `c`: guidance at the same three scales.
    pub fn forward(&self, d: [Tensor<4>; 3], c: [Tensor<4>; 3], policy: Policy) -> Decoded {
        let [d0, d1, d2] = d;
        let [c0, c1, c2] = c;
        let x2 = d2 + c2; // [B, C, h/4, w/4]
        let x3 = self.dec2.forward(x2.clone(), policy); // [B, C, h/2, w/2]
        let x4 = self.dec1.forward(d1 + c1 + x3.clone(), policy); // [B, C, h, w]
        let feature = x4.clone() + d0 + c0;
        Decoded { x2, x3, x4, feature }
    }
}
