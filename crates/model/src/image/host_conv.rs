//! 3×3 convolutions with stride 1 and one pixel of zero padding, without autodiff on the CPU
//! backends, as nine accumulated matrix products on the host (docs/performance.md, "3×3
//! convolutions on the host").
//!
//! Stored channel-last and zero-padded to `(h + 2) × (w + 2)` positions, the input gives the
//! output at padded-grid position `i = y·(w + 2) + x` as `Σ_{dy, dx} P[i + dy·(w + 2) + dx] ·
//! W_{dy, dx}`: for a block of output rows each tap's operand is one contiguous
//! `[rows·(w + 2), C_in]` matrix, so no im2col buffer is built (the two columns past each row's
//! end are computed and dropped). flex runs these layers, whose outputs have few channels (2 to
//! 64), far below its GEMM rate (docs/performance.md, "Convolutions: forward near the GEMM,
//! backward not"); this path is faster at the hourglass width. The image branch's stride-1 layers on flex (MSG-CHN's convolution pairs,
//! up-sampling pairs and heads, ResNet's basic blocks) take this path; so does GCMF's ConvGRU
//! on flex and ndarray (`fusion::host_gru`, with [`Padded3x3`]). The image layers on ndarray
//! keep Burn's convolution: reading a tensor out of ndarray costs about as much as ndarray's
//! own convolution of it (docs/performance.md, "3×3 convolutions on the host"). Autodiff inputs or weights (a layer being trained), other layouts and
//! other backends take Burn's convolution too. Tested against it on flex.

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use burn::backend::Flex;

use crate::fusion::host_math::{bias, matmul_t, values};
use crate::recompute::has_tracked_params;

/// Padded-grid positions per block of output rows (about; whole rows are taken).
pub(crate) const POSITIONS: usize = 640;

/// `x: [B, C_in, H, W]` → `conv(x): [B, C_out, H, W]`, or `None` where this path does not apply
/// (an autodiff input or layer, a backend other than flex, or a layer that is not [`same_3x3`]).
pub(crate) fn conv3x3(conv: &Conv2d, x: &Tensor<4>) -> Option<Tensor<4>> {
    if x.is_autodiff()
        || has_tracked_params(conv)
        || !same_3x3(conv)
        || x.clone().inner().try_into_primitive::<Flex>().is_err()
    {
        return None;
    }
    let [b, cin, rows, cols] = x.dims();
    let weights = values(conv.weight.val());
    let o = weights.len() / (cin * 9);
    let layer = Padded3x3 { kernels: tap_kernels(&weights, cin), cin, cols };
    let bias = bias(conv.bias.as_ref().map(|p| p.val()), o);
    let xs = values(x.clone());
    let (plane, pw) = (rows * cols, cols + 2);
    let block = POSITIONS.div_ceil(pw).max(1);
    let mut out = vec![0.0; b * o * plane];
    for (image, out) in xs.chunks_exact(cin * plane).zip(out.chunks_exact_mut(o * plane)) {
        let padded = pad_channel_last(image, cin, rows, cols);
        // Each block's products `[n_rows·(W + 2), C_out]`, transposed with the bias added to
        // `[C_out, n_rows·W]` while they are in cache; then copied plane by plane.
        let blocks: Vec<Vec<f32>> = (0..rows)
            .step_by(block)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|y0| {
                let n_rows = block.min(rows - y0);
                let mut acc = vec![0.0; n_rows * pw * o];
                layer.convolve(&padded, y0, n_rows, &mut acc);
                let mut planes = vec![0.0; o * n_rows * cols];
                for (oc, plane) in planes.chunks_exact_mut(n_rows * cols).enumerate() {
                    for (r, row) in plane.chunks_exact_mut(cols).enumerate() {
                        for (x, v) in row.iter_mut().enumerate() {
                            *v = acc[(r * pw + x) * o + oc] + bias[oc];
                        }
                    }
                }
                planes
            })
            .collect();
        out.par_chunks_mut(plane).enumerate().for_each(|(oc, channel)| {
            for (i, planes) in blocks.iter().enumerate() {
                let n = planes.len() / o;
                channel[i * block * cols..i * block * cols + n].copy_from_slice(&planes[oc * n..(oc + 1) * n]);
            }
        });
    }
    Some(Tensor::from_data(TensorData::new(out, [b, o, rows, cols]), &x.device()))
}

/// A 3×3 convolution, stride 1, no dilation or groups, one pixel of zero padding on each side.
pub(crate) fn same_3x3(conv: &Conv2d) -> bool {
    let pad = matches!(conv.padding, PaddingConfig2d::Explicit(1, 1, 1, 1) | PaddingConfig2d::Same);
    conv.kernel_size == [3, 3] && conv.stride == [1, 1] && conv.dilation == [1, 1] && conv.groups == 1 && pad
}

/// Burn's `[O, C_in, 3, 3]` weights → per tap `[C_in, O]`, taps in row-major order.
pub(crate) fn tap_kernels(weights: &[f32], cin: usize) -> Vec<f32> {
    let o = weights.len() / (cin * 9);
    let mut taps = vec![0.0; 9 * cin * o];
    for (oi, per_out) in weights.chunks_exact(cin * 9).enumerate() {
        for (ci, per_in) in per_out.chunks_exact(9).enumerate() {
            for (t, &v) in per_in.iter().enumerate() {
                taps[(t * cin + ci) * o + oi] = v;
            }
        }
    }
    taps
}

/// One channel-first image `[C, H, W]` → the padded channel-last grid `[(H + 2)·(W + 2) + 2, C]`
/// (image row y is padded row y + 1; the two extra positions keep the last block's last tap
/// inside the buffer).
fn pad_channel_last(image: &[f32], c: usize, rows: usize, cols: usize) -> Vec<f32> {
    let pw = cols + 2;
    let mut padded = vec![0.0; ((rows + 2) * pw + 2) * c];
    padded[pw * c..(rows + 1) * pw * c].par_chunks_mut(pw * c).enumerate().for_each(|(y, row)| {
        for ci in 0..c {
            let src = &image[(ci * rows + y) * cols..(ci * rows + y + 1) * cols];
            for (x, &v) in src.iter().enumerate() {
                row[(x + 1) * c + ci] = v;
            }
        }
    });
    padded
}

/// A layer's kernels per tap over a padded grid of `cols + 2` positions a row.
pub(crate) struct Padded3x3 {
    /// `[9, C_in, O]` ([`tap_kernels`]).
    pub kernels: Vec<f32>,
    pub cin: usize,
    pub cols: usize,
}

impl Padded3x3 {
    /// `Σ_taps P[i + offset(tap)] · W_tap` for the `[n_rows·(W + 2)]` grid positions of the
    /// output rows from `y0` → `acc: [n_rows·(W + 2), O]`; the last two positions of each row
    /// are not outputs. `padded` as [`pad_channel_last`] lays it out.
    pub fn convolve(&self, padded: &[f32], y0: usize, n_rows: usize, acc: &mut [f32]) {
        let (cin, pw) = (self.cin, self.cols + 2);
        let (m, o) = (n_rows * pw, self.kernels.len() / (9 * cin));
        for t in 0..9 {
            let start = (y0 + t / 3) * pw + t % 3;
            let a = &padded[start * cin..(start + m) * cin];
            let w = &self.kernels[t * cin * o..(t + 1) * cin * o];
            matmul_t(acc, a, false, w, false, m, cin, o, t > 0);
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::fusion::host_math::assert_close;

    #[test]
    fn equals_the_op_conv_on_flex() {
        let device = Device::flex();
        // Batch 2; a one-row and a one-column image; two output channels (the heads); the
        // hourglass width at a size whose rows do not fill whole blocks; with and without bias.
        let cases =
            [([2, 5, 7, 9], 3, true), ([1, 8, 1, 40], 4, true), ([1, 4, 33, 1], 5, false), ([1, 32, 45, 37], 2, true)];
        for (shape, o, with_bias) in cases {
            let mut conv = Conv2dConfig::new([shape[1], o], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(with_bias)
                .init(&device);
            if with_bias {
                let b = Tensor::random([o], Distribution::Uniform(-1.0, 1.0), &device);
                conv.bias = Some(burn::module::Param::from_tensor(b));
            }
            let x = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), &device);
            let got = conv3x3(&conv, &x).expect("a 3×3 stride-1 layer on a CPU backend takes the host path");
            assert_eq!(got.dims(), [shape[0], o, shape[2], shape[3]]);
            assert_close(&values(got), &values(conv.forward(x)), &format!("{shape:?} → {o}"));
        }
    }

    #[test]
    fn other_layers_autodiff_and_ndarray_take_burn_ops() {
        let device = Device::flex();
        let x = Tensor::<4>::random([1, 4, 6, 6], Distribution::Default, &device);
        let conv = |c: Conv2dConfig| c.init(&device);
        let same = Conv2dConfig::new([4, 4], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1));
        assert!(conv3x3(&conv(same.clone()), &x).is_some());
        for other in [
            same.clone().with_stride([2, 2]),
            Conv2dConfig::new([4, 4], [3, 3]),
            Conv2dConfig::new([4, 4], [1, 1]),
            same.clone().with_dilation([2, 2]),
            same.clone().with_groups(2),
        ] {
            assert!(conv3x3(&conv(other), &x).is_none());
        }
        for device in [device.clone().autodiff(), crate::test_ndarray::ndarray_device()] {
            let t = Tensor::<4>::random([1, 4, 6, 6], Distribution::Default, &device);
            assert!(conv3x3(&same.clone().init(&device), &t).is_none());
        }
    }

    /// An input that is not tracked (data moved onto the autodiff device keeps flex's
    /// primitive) with tracked weights: Burn's convolution, so the weights get their gradient.
    #[test]
    fn tracked_weights_take_burn_ops_and_get_gradients() {
        let ad = Device::flex().autodiff();
        let conv = Conv2dConfig::new([3, 4], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)).init(&ad);
        let x = Tensor::<4>::random([1, 3, 5, 6], Distribution::Default, &Device::flex()).to_device(&ad);
        assert!(conv3x3(&conv, &x).is_none());
        let grads = crate::image::msgchn_layers::conv_forward(&conv, x).sum().backward();
        assert!(conv.weight.grad(&grads).is_some(), "the weights of a trained layer get a gradient");
    }
}
