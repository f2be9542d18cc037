//! PMP-Net's shared MLPs (`models/utils.py`): 1×1 convolutions, each followed by BatchNorm and
//! ReLU, over per-point (`Conv1d`) or per-neighbour (`Conv2d`) features. Both run over rows (a
//! point or a (centre, neighbour) pair per row), each layer `crate::linear_bn`'s: in training on
//! flex one host step for the product, the norm and the ReLU, forward and backward.

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::{Device, Tensor};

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

    /// `[B, c_in, N] → [B, c_out, N]`, the points as rows in between (each layer
    /// `crate::linear_bn::layer_1d`, the host step in training on flex).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, c, n] = x.dims();
        let rows = self.forward_rows(x.swap_dims(1, 2).reshape([b * n, c])); // [B·N, c_out]
        let c_out = rows.dims()[1];
        rows.reshape([b, n, c_out]).swap_dims(1, 2)
    }

    /// The points as rows: `[M, c_in] → [M, c_out]`.
    pub fn forward_rows(&self, mut rows: Tensor<2>) -> Tensor<2> {
        for (conv, bn) in self.convs.iter().zip(&self.norms) {
            rows = crate::linear_bn::layer_1d(conv, bn, rows);
        }
        rows
    }
}

/// `Conv2d(1×1) → BN → ReLU`, one per entry of `channels`, over the rows of `[B·npoint·K, C]`.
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

    /// Rows `[M, c_in] → [M, c_out]`: the (centre, neighbour) pairs of a set abstraction as rows,
    /// each layer `crate::linear_bn::layer` (the host step in training on flex). The same values
    /// as the `[B, c_in, S, K]` layout of PointNet++, without its change of layout.
    pub fn forward_rows(&self, mut x: Tensor<2>) -> Tensor<2> {
        for (conv, bn) in self.convs.iter().zip(&self.norms) {
            x = crate::linear_bn::layer(conv, bn, x);
        }
        x
    }
}
