//! MSG-CHN's RGB encoder (`RGBEncoder` in `network_exp_msg_chn.py`): five 3×3 two-conv blocks
//! giving guidance at 1, 1/2, 1/4, 1/8 and 1/16 of the input, `C` = `channels` channels each.

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::msgchn_layers::ConvPair;
use crate::ops::Policy;

#[derive(Module, Debug)]
pub struct MsgChnEncoder {
    pub init: ConvPair,
    pub enc: Vec<ConvPair>,
}

impl MsgChnEncoder {
    pub fn new(c_in: usize, channels: usize, device: &Device) -> Self {
        Self {
            init: ConvPair::new(c_in, channels, channels, 1, false, device),
            enc: (0..4).map(|_| ConvPair::new(channels, channels, channels, 2, true, device)).collect(),
        }
    }

    /// `[B, c_in, H, W]` → five maps `[B, C, H/2^i, W/2^i]`, i = 0..4.
    pub fn forward(&self, x: Tensor<4>, policy: Policy) -> [Tensor<4>; 5] {
        let x0 = self.init.forward(x, policy);
        let x1 = self.enc[0].forward(x0.clone(), policy);
        let x2 = self.enc[1].forward(x1.clone(), policy);
        let x3 = self.enc[2].forward(x2.clone(), policy);
        let x4 = self.enc[3].forward(x3.clone(), policy);
        [x0, x1, x2, x3, x4]
    }
}
