//! PMP-Net's shared MLPs (`models/utils.py`): 1×1 convolutions, each followed by BatchNorm and
//! ReLU, over per-point (`Conv1d`) or per-neighbour (`Conv2d`) features. In training on flex the
//! convolutions take `crate::conv_backward`'s step (their weight gradient as a matrix product).

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use crate::conv_backward::{conv2d_or_burn, pointwise};

/// `Conv1d(k = 1) → BN → ReLU`, one per entry of `channels`.
#[derive(Module, Debug)]
pub struct PointMlp {
    pub convs: Vec<Conv1d>,
    pub norms: Vec<BatchNorm>,
}

impl PointMlp {
    pub fn new(c_in: usize, channels: &[usize], device: &Device) -> Self {
        let mut c = c_in;
        let (mut convs, mut norms) = (Vec::new(), Vec::new());
        for &o in channels {
            convs.push(Conv1dConfig::new(c, o, 1).init(device));
            norms.push(BatchNormConfig::new(o).init(device));
            c = o;
        }
        Self { convs, norms }
    }

    /// `[B, c_in, N] → [B, c_out, N]`.
    pub fn forward(&self, mut x: Tensor<3>) -> Tensor<3> {
        for (conv, bn) in self.convs.iter().zip(&self.norms) {
            x = relu(bn.forward(pointwise(conv, x)));
        }
        x
    }
}

/// `Conv2d(1×1) → BN → ReLU`, one per entry of `channels`, over `[B, C, npoint, K]`.
#[derive(Module, Debug)]
pub struct GroupMlp {
    pub convs: Vec<Conv2d>,
    pub norms: Vec<BatchNorm>,
}

impl GroupMlp {
    pub fn new(c_in: usize, channels: &[usize], device: &Device) -> Self {
        let mut c = c_in;
        let (mut convs, mut norms) = (Vec::new(), Vec::new());
        for &o in channels {
            convs.push(Conv2dConfig::new([c, o], [1, 1]).init(device));
            norms.push(BatchNormConfig::new(o).init(device));
            c = o;
        }
        Self { convs, norms }
    }

    /// `[B, c_in, S, K] → [B, c_out, S, K]`.
    pub fn forward(&self, mut x: Tensor<4>) -> Tensor<4> {
        for (conv, bn) in self.convs.iter().zip(&self.norms) {
            x = relu(bn.forward(conv2d_or_burn(conv, x)));
        }
        x
    }
}
