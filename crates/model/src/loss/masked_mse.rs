//! The masked depth MSE of the image loss `L_I` (docs/design.md, "Loss"), MSG-CHN's per-stage term.

use burn::tensor::Tensor;

/// `MSE_valid(D, D*)`: the mean of `(D − D*)²` over the pixels with valid ground truth
/// (`D* > 0`), one number for the whole batch.
///
/// `pred: [B, 1, H, W]`, `gt: [B, 1, H, W]` (metres, 0 = invalid) → `[1]`. A batch with no
/// valid pixel gives 0 with zero gradients (the denominator is clamped at 1), never NaN.
pub fn masked_mse(pred: Tensor<4>, gt: Tensor<4>) -> Tensor<1> {
    let valid = gt.clone().greater_elem(0.0).float(); // [B, 1, H, W], 1 where GT is valid
    masked_mse_in(pred, gt, valid)
}

/// The same mean over a given region, `region: [B, 1, H, W]` in {0, 1} (e.g. valid GT ∧ object
/// mask, TransCG's loss region). An empty region gives 0.
pub fn masked_mse_in(pred: Tensor<4>, gt: Tensor<4>, region: Tensor<4>) -> Tensor<1> {
    let count = region.clone().sum().clamp_min(1.0); // [1]
    let err = (pred - gt) * region; // [B, 1, H, W], 0 off the region
    (err.clone() * err).sum() / count
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn t(values: Vec<f32>, device: &Device) -> Tensor<4> {
        let n = values.len();
        Tensor::from_data(TensorData::new(values, [1, 1, 1, n]), device)
    }

    fn run(device: Device) {
        let device = device.autodiff();
        let pred = t(vec![1.0, 2.0, 5.0, -3.0], &device).require_grad();
        let gt = t(vec![0.5, 0.0, 4.0, 0.0], &device);
        let loss = masked_mse(pred.clone(), gt);
        // Valid pixels 0 and 2: ((0.5)² + 1²) / 2 = 0.625.
        assert_eq!(loss.clone().into_data().try_to_vec::<f32>().unwrap(), vec![0.625]);
        let grads = loss.backward();
        // d/dpred = 2(pred − gt)/2 on valid pixels, 0 elsewhere.
        let g = pred.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(g, vec![0.5, 0.0, 1.0, 0.0]);

        let pred = t(vec![1.0, 2.0], &device).require_grad();
        let loss = masked_mse(pred.clone(), t(vec![0.0, 0.0], &device));
        assert_eq!(loss.clone().into_data().try_to_vec::<f32>().unwrap(), vec![0.0]);
        let g = pred.grad(&loss.backward()).unwrap().into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(g, vec![0.0, 0.0], "no valid pixel: zero loss, zero gradient, no NaN");
    }

    #[test]
    fn ignores_invalid_ground_truth_on_flex() {
        run(Device::flex());
    }

    #[test]
    fn ignores_invalid_ground_truth_on_ndarray() {
        run(crate::test_ndarray::ndarray_device());
    }
}
