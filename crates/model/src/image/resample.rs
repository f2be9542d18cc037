//! Resampling used between the cascade's stages (MSG-CHN `network.forward`): bilinear
//! up-sampling with `align_corners = true`, and the masked average pooling of sparse depth.

use burn::tensor::module::avg_pool2d;
use burn::tensor::ops::AvgPoolOptions;
use burn::tensor::{Int, Tensor, TensorData};
use kernels::resample::taps;

use crate::ops::{self, Policy};

/// Bilinear (`align_corners = true`, as MSG-CHN) up-sampling by an integer factor:
/// `[B, C, h, w] → [B, C, f·h, f·w]`.
///
/// Written as two separable linear interpolations from `select` and element-wise ops rather
/// than Burn's `interpolate`, because the ndarray backend has no backward pass for bilinear
/// interpolation; the result equals PyTorch's `F.interpolate(mode='bilinear', align_corners=True)`.
/// The width is interpolated first, on the smaller tensor: Burn's CPU backends gather along the
/// last axis one element at a time. Where [`ops::host_path`] allows, the host kernel
/// (`kernels::resample`, the same sums, plane by plane) runs instead, and in training on flex
/// the kernel and its adjoint as one autodiff step ([`super::upsample_step`]).
pub fn upsample(x: Tensor<4>, factor: usize, policy: Policy) -> Tensor<4> {
    if factor == 1 {
        return x;
    }
    // Training on flex: the host kernel and its adjoint as one autodiff step.
    if policy == Policy::Host
        && let Some(y) = super::upsample_step::upsample(&x, factor)
    {
        return y;
    }
    let [b, c, h, w] = x.dims();
    if ops::host_path(policy, &[&x], &[]) {
        let out = ops::with_values(&x, |v| kernels::resample::upsample(v, b * c, h, w, factor));
        return ops::tensor(out, [b, c, h * factor, w * factor], &x.device());
    }
    let x = lerp_axis(x, 3, w * factor);
    lerp_axis(x, 2, h * factor)
}

/// Linear interpolation of axis `dim` (2 or 3) from `n` to `n_out` samples
/// (`kernels::resample::taps`).
fn lerp_axis(x: Tensor<4>, dim: usize, n_out: usize) -> Tensor<4> {
    let device = x.device();
    let taps = taps(x.dims()[dim], n_out);
    let index = |v: Vec<i64>| Tensor::<1, Int>::from_data(TensorData::new(v, [n_out]), &device);
    let mut shape = [1, 1, 1, 1];
    shape[dim] = n_out;
    let t: Vec<f32> = taps.iter().map(|&(_, _, t)| t).collect();
    let t = Tensor::<1>::from_data(TensorData::new(t, [n_out]), &device).reshape(shape);
    let a = x.clone().select(dim, index(taps.iter().map(|&(lo, _, _)| lo as i64).collect()));
    let b = x.select(dim, index(taps.iter().map(|&(_, hi, _)| hi as i64).collect()));
    a.clone() + (b - a) * t
}

/// Masked average pooling of a depth map over `f×f` blocks: the mean of the valid (> 0) values
/// of each block, `avgpool(D) / (avgpool(D > 0) + 1e-4)` as MSG-CHN, ≈ 0 for an empty block.
/// `[B, 1, H, W] → [B, 1, H/f, W/f]`.
pub fn masked_avg_pool(depth: Tensor<4>, factor: usize) -> Tensor<4> {
    if factor == 1 {
        return depth;
    }
    let valid = depth.clone().greater_elem(0.0).float();
    let opts = AvgPoolOptions::new([factor, factor]).with_stride([factor, factor]);
    avg_pool2d(depth, opts.clone()) / (avg_pool2d(valid, opts) + 1e-4)
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;
    use burn::tensor::module::interpolate;
    use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

    use super::*;

    #[test]
    fn upsample_equals_bilinear_with_aligned_corners() {
        let device = Device::flex();
        device.seed(0x7ED5); // the same draws in every run
        let x = Tensor::<4>::from_data(
            TensorData::new((0..2 * 3 * 5).map(|v| (v * v % 7) as f32).collect::<Vec<_>>(), [1, 2, 3, 5]),
            &device,
        );
        for f in [2, 4] {
            let opts = InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_output_size([3 * f, 5 * f])
                .with_align_corners(true);
            let burn = interpolate(x.clone(), opts).into_data().try_to_vec::<f32>().unwrap();
            for policy in [Policy::Host, Policy::Reference] {
                let ours = upsample(x.clone(), f, policy).into_data().try_to_vec::<f32>().unwrap();
                for (a, b) in ours.iter().zip(&burn) {
                    assert!((a - b).abs() < 1e-5, "×{f}, {policy:?}: {a} vs {b}");
                }
            }
        }
        // The host path against the Burn-op passes, which autodiff tensors, ndarray and the
        // reference policy take.
        let x = Tensor::<4>::random([2, 3, 7, 5], burn::tensor::Distribution::Default, &device);
        for f in [2, 4] {
            let host = upsample(x.clone(), f, Policy::Host).into_data().try_to_vec::<f32>().unwrap();
            let ops = upsample(x.clone(), f, Policy::Reference).into_data().try_to_vec::<f32>().unwrap();
            assert_eq!(host.len(), 2 * 3 * 7 * f * 5 * f);
            for (a, b) in host.iter().zip(&ops) {
                assert!((a - b).abs() < 1e-6, "×{f}: {a} vs {b}");
            }
        }
        // A 1-D hand check: [0, 3] → [0, 1, 2, 3].
        let x = Tensor::<4>::from_data(TensorData::new(vec![0.0f32, 3.0], [1, 1, 1, 2]), &device);
        assert_eq!(lerp_axis(x, 3, 4).into_data().try_to_vec::<f32>().unwrap(), vec![0.0, 1.0, 2.0, 3.0]);
    }
}
