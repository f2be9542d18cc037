//! `L_P`, PMP-Net's training loss (docs/design.md, "Loss"):
//! `L_P = 1000·Σ_k CD²(P_k, P*) + 0.01·(Σ_k Σ_{b,n,c} Δ_k²)/3`.

use burn::tensor::Tensor;

use super::chamfer::{chamfer_sq_against, chamfer_sq_host};
use crate::point::PmpStepOutput;

/// The two terms and their weighted sum, each `[1]`.
#[derive(Clone, Debug)]
pub struct PointLoss {
    pub total: Tensor<1>,
    pub chamfer: Tensor<1>,
    pub displacement: Tensor<1>,
}

/// `steps`: PMP-Net's outputs; `gt_points: [B, N*, 3]`; `gt_valid[b]`: whether sample b has GT
/// points (a sample without any valid GT pixel is left out of the Chamfer term).
pub fn point_loss(
    steps: &[PmpStepOutput],
    gt_points: Tensor<3>,
    gt_valid: &[bool],
) -> Result<PointLoss, crate::ModelError> {
    let device = gt_points.device();
    let mut chamfer = Tensor::<1>::zeros([1], &device);
    let mut displacement = Tensor::<1>::zeros([1], &device);
    let gt_host = crate::host::read_f32(&gt_points); // one read for the three steps
    for s in steps {
        chamfer = chamfer + chamfer_sq_against(s.points.clone(), gt_points.clone(), &gt_host, gt_valid)?;
        displacement = displacement + s.delta.clone().powi_scalar(2).sum();
    }
    let displacement = displacement / 3.0;
    let total = chamfer.clone() * CHAMFER_WEIGHT + displacement.clone() * DISPLACEMENT_WEIGHT;
    Ok(PointLoss { total, chamfer, displacement })
}

/// The weights of `L_P`'s two terms (PMP-Net's).
const CHAMFER_WEIGHT: f32 = 1000.0;
const DISPLACEMENT_WEIGHT: f32 = 0.01;

/// `L_P` had PMP-Net not moved the cloud (`P_k = P_0`, `Δ_k = 0` for each of `steps` steps):
/// `1000·steps·CD²(P_0, P*)`, on the host from clouds already there (row-major `[B, N, 3]`
/// and `[B, N*, 3]`). A point branch that learns anything gets its `L_P` below it; with
/// `point.zero_init_displacement` it is where `L_P` starts.
pub fn zero_move_floor(
    input: &[f32],
    gt_points: &[f32],
    batch: usize,
    gt_valid: &[bool],
    steps: usize,
) -> Result<f64, crate::ModelError> {
    Ok(CHAMFER_WEIGHT as f64 * steps as f64 * chamfer_sq_host(input, gt_points, batch, gt_valid)?)
}
