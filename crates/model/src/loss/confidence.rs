//! The confidence loss of docs/design.md, "Loss": `L_C = β · mean_region |C − exp(−|D − D*| / τ)|`.
//!
//! The radius test of ACA has no gradient, so the confidence is supervised directly: its
//! target is 1 where the depth is exact and decays with the error on a scale of τ metres. The
//! target is detached, so this term trains the confidence channel, not the depth.

use burn::tensor::Tensor;

/// `confidence, depth, gt, region: [B, 1, H, W]` → `[1]` (not yet multiplied by β). An empty
/// region gives 0.
pub fn confidence_loss(
    confidence: Tensor<4>,
    depth: Tensor<4>,
    gt: Tensor<4>,
    region: Tensor<4>,
    tau: f32,
) -> Tensor<1> {
    let target = (-(depth.detach() - gt).abs() / tau).exp(); // [B, 1, H, W] in (0, 1]
    let count = region.clone().sum().clamp_min(1.0);
    ((confidence - target).abs() * region).sum() / count
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, TensorData};

    use super::*;

    #[test]
    fn hand_computed_value() {
        let device = Device::flex();
        let t = |v: Vec<f32>| Tensor::<4>::from_data(TensorData::new(v, [1, 1, 1, 3]), &device);
        // Errors 0, 0.05, 0.1 m with τ = 0.05 → targets 1, e⁻¹, e⁻²; the third pixel is outside.
        let loss = confidence_loss(
            t(vec![1.0, 0.5, 0.0]),
            t(vec![1.0, 1.05, 1.1]),
            t(vec![1.0, 1.0, 1.0]),
            t(vec![1.0, 1.0, 0.0]),
            0.05,
        );
        let want = (0.0 + (0.5 - (-1f32).exp()).abs()) / 2.0;
        let got = loss.into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }
}
