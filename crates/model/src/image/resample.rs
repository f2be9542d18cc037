//! Resampling used between the cascade's stages (MSG-CHN `network.forward`): bilinear
//! up-sampling with `align_corners = true`, and the masked average pooling of sparse depth.

use burn::tensor::module::avg_pool2d;
use burn::tensor::ops::AvgPoolOptions;
use burn::tensor::{Int, Tensor, TensorData};
use rayon::prelude::*;

use crate::fusion::host_math::values;

/// Bilinear (`align_corners = true`, as MSG-CHN) up-sampling by an integer factor:
/// `[B, C, h, w] → [B, C, f·h, f·w]`.
///
/// Written as two separable linear interpolations from `select` and element-wise ops rather
/// than Burn's `interpolate`, because the ndarray backend has no backward pass for bilinear
/// interpolation; the result equals PyTorch's `F.interpolate(mode='bilinear', align_corners=True)`.
/// The width is interpolated first, on the smaller tensor: Burn's CPU backends gather along the
/// last axis one element at a time (about 40× the cost of the same gather along the rows).
/// Without autodiff on flex and ndarray both passes run on the host instead, plane by plane
/// (the same sums; docs/performance.md, "ConvGRU, tails and up-sampling on the host").
pub fn upsample(x: Tensor<4>, factor: usize) -> Tensor<4> {
    if factor == 1 {
        return x;
    }
    if let Some(up) = upsample_host(&x, factor) {
        return up;
    }
    let [_, _, h, w] = x.dims();
    let x = lerp_axis(x, 3, w * factor);
    lerp_axis(x, 2, h * factor)
}

/// For each of `n_out` samples of an axis of `n`, corners aligned: the two source samples and
/// the weight of the second. Output `i` reads source position `i·(n − 1)/(n_out − 1)`.
fn taps(n: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = if n_out > 1 { (n - 1) as f64 / (n_out - 1) as f64 } else { 0.0 };
    (0..n_out)
        .map(|i| {
            let src = i as f64 * scale;
            let i0 = (src.floor() as usize).min(n - 1);
            (i0, (i0 + 1).min(n - 1), (src - i0 as f64) as f32)
        })
        .collect()
}

/// Linear interpolation of axis `dim` (2 or 3) from `n` to `n_out` samples ([`taps`]).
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

/// [`upsample`] on the host, planes side by side, or `None` for autodiff tensors and other
/// backends: each plane's rows are interpolated along the width, then the rows are mixed.
fn upsample_host(x: &Tensor<4>, factor: usize) -> Option<Tensor<4>> {
    if x.is_autodiff() || !crate::recompute::is_cpu(x) {
        return None;
    }
    let [b, c, h, w] = x.dims();
    let (ho, wo) = (h * factor, w * factor);
    let (rows, cols) = (taps(h, ho), taps(w, wo));
    let src = values(x.clone());
    let mut out = vec![0.0f32; b * c * ho * wo];
    out.par_chunks_mut(ho * wo).zip(src.par_chunks(h * w)).for_each(|(o, plane)| {
        let mut wide = vec![0.0f32; h * wo]; // [h, wo]
        for (row, src_row) in wide.chunks_exact_mut(wo).zip(plane.chunks_exact(w)) {
            for (v, &(lo, hi, t)) in row.iter_mut().zip(&cols) {
                let a = src_row[lo];
                *v = a + (src_row[hi] - a) * t;
            }
        }
        for (row, &(lo, hi, t)) in o.chunks_exact_mut(wo).zip(&rows) {
            let (a, b) = (&wide[lo * wo..(lo + 1) * wo], &wide[hi * wo..(hi + 1) * wo]);
            for ((v, &a), &b) in row.iter_mut().zip(a).zip(b) {
                *v = a + (b - a) * t;
            }
        }
    });
    Some(Tensor::from_data(TensorData::new(out, [b, c, ho, wo]), &x.device()))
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
        let x = Tensor::<4>::from_data(
            TensorData::new((0..2 * 3 * 5).map(|v| (v * v % 7) as f32).collect::<Vec<_>>(), [1, 2, 3, 5]),
            &device,
        );
        for f in [2, 4] {
            let ours = upsample(x.clone(), f).into_data().try_to_vec::<f32>().unwrap();
            let opts = InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_output_size([3 * f, 5 * f])
                .with_align_corners(true);
            let burn = interpolate(x.clone(), opts).into_data().try_to_vec::<f32>().unwrap();
            for (a, b) in ours.iter().zip(&burn) {
                assert!((a - b).abs() < 1e-5, "×{f}: {a} vs {b}");
            }
        }
        // The host path (above, on flex without autodiff) against the Burn-op passes, which
        // autodiff tensors take, on flex and ndarray.
        for device in [device.clone(), crate::test_ndarray::ndarray_device()] {
            let x = Tensor::<4>::random([2, 3, 7, 5], burn::tensor::Distribution::Default, &device);
            for f in [2, 4] {
                let host =
                    upsample_host(&x, f).expect("the host path applies").into_data().try_to_vec::<f32>().unwrap();
                let ops = lerp_axis(lerp_axis(x.clone(), 3, 5 * f), 2, 7 * f).into_data().try_to_vec::<f32>().unwrap();
                assert_eq!(host.len(), 2 * 3 * 7 * f * 5 * f);
                for (a, b) in host.iter().zip(&ops) {
                    assert!((a - b).abs() < 1e-6, "×{f}: {a} vs {b}");
                }
            }
        }
        let tracked = Tensor::<4>::zeros([1, 1, 2, 2], &Device::flex().autodiff());
        assert!(upsample_host(&tracked, 2).is_none(), "autodiff tensors take Burn ops");
        // A 1-D hand check: [0, 3] → [0, 1, 2, 3].
        let x = Tensor::<4>::from_data(TensorData::new(vec![0.0f32, 3.0], [1, 1, 1, 2]), &device);
        assert_eq!(lerp_axis(x, 3, 4).into_data().try_to_vec::<f32>().unwrap(), vec![0.0, 1.0, 2.0, 3.0]);
    }
}
