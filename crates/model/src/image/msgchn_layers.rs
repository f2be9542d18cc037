//! The convolution layers of MSG-CHN (Li et al., WACV 2020; `network_exp_msg_chn.py`): 3×3,
//! padding 1, with bias, weights Xavier-normal, bias 0.01; and the two-convolution blocks every
//! MSG-CHN module is made of (pre-activation: ReLU before each conv, none after the last).

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{Initializer, PaddingConfig2d};
use burn::tensor::{Device, Tensor};

use crate::ops::{self, Policy};

const XAVIER: Initializer = Initializer::XavierNormal { gain: 1.0 };
const BIAS: f32 = 0.01;

fn bias(c_out: usize, device: &Device) -> Option<Param<Tensor<1>>> {
    Some(Param::from_tensor(Tensor::full([c_out], BIAS, device)))
}

/// A `k×k` conv (padding `k/2`) with MSG-CHN's initialisation.
pub fn conv(c_in: usize, c_out: usize, kernel: usize, stride: usize, device: &Device) -> Conv2d {
    let p = kernel / 2;
    let mut c = Conv2dConfig::new([c_in, c_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_initializer(XAVIER)
        .with_bias(false)
        .init(device);
    c.bias = bias(c_out, device);
    c
}

/// A 3×3 stride-2 transposed conv with `output_padding = 1`: exactly doubles the size.
/// Xavier-normal as PyTorch computes it for a `[c_in, c_out, 3, 3]` weight (fan-in = c_out·9,
/// fan-out = c_in·9; Burn's transposed conv gives its initializer no fan-out, so the normal
/// distribution is set directly).
pub fn conv_up(c: usize, device: &Device) -> ConvTranspose2d {
    let std = (2.0 / (2 * c * 9) as f64).sqrt();
    let mut t = ConvTranspose2dConfig::new([c, c], [3, 3])
        .with_stride([2, 2])
        .with_padding([1, 1])
        .with_padding_out([1, 1])
        .with_initializer(Initializer::Normal { mean: 0.0, std })
        .with_bias(false)
        .init(device);
    t.bias = bias(c, device);
    t
}

/// `[ReLU →] conv(stride) → ReLU → conv`: MSG-CHN's `init` block (no leading ReLU, stride 1),
/// its `enc*` blocks (leading ReLU, stride 2) and its `prdct` head (leading ReLU).
#[derive(Module, Debug)]
pub struct ConvPair {
    pub first: Conv2d,
    pub second: Conv2d,
    pub pre_relu: bool,
}

impl ConvPair {
    pub fn new(c_in: usize, c_mid: usize, c_out: usize, stride: usize, pre_relu: bool, device: &Device) -> Self {
        Self { first: conv(c_in, c_mid, 3, stride, device), second: conv(c_mid, c_out, 3, 1, device), pre_relu }
    }

    /// `[B, c_in, H, W] → [B, c_out, H/stride, W/stride]`.
    pub fn forward(&self, x: Tensor<4>, policy: Policy) -> Tensor<4> {
        let first = if self.pre_relu { ops::conv2d_of_relu } else { ops::conv2d };
        ops::conv2d_of_relu(&self.second, first(&self.first, x, policy), policy)
    }
}

/// `ReLU → ConvT(s2) → ReLU → conv`: MSG-CHN's `dec*` blocks.
#[derive(Module, Debug)]
pub struct UpPair {
    pub up: ConvTranspose2d,
    pub conv: Conv2d,
}

impl UpPair {
    pub fn new(c: usize, device: &Device) -> Self {
        Self { up: conv_up(c, device), conv: conv(c, c, 3, 1, device) }
    }

    /// `[B, c, h, w] → [B, c, 2h, 2w]`.
    pub fn forward(&self, x: Tensor<4>, policy: Policy) -> Tensor<4> {
        ops::conv2d_of_relu(&self.conv, ops::conv_transpose2d_of_relu(&self.up, x, policy), policy)
    }
}
