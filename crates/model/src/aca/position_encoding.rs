//! ACA's relative position encoding (paper §III-D, docs/design.md, "ACA"; the same ten values as
//! RandLA-Net's `relative_pos_encoding`, in the paper's order):
//! `PI = [X_p, X_pk, X_p − X_pk, ‖X_p − X_pk‖]`.

use burn::tensor::Tensor;

/// `pixel: [M, 3]` (the back-projected pixel `X_p`), `neighbours: [M, K, 3]` (`X_pk`) →
/// `[M, K, 10]`.
pub fn position_encoding(pixel: Tensor<2>, neighbours: Tensor<3>) -> Tensor<3> {
    let [m, k, _] = neighbours.dims();
    let xp = pixel.reshape([m, 1, 3]).expand([m, k, 3]); // [M, K, 3]
    let rel = xp.clone() - neighbours.clone(); // [M, K, 3]
    // ‖·‖ with a floor inside the root: the gradient of √ at 0 (a neighbour at the pixel) is
    // infinite; 1e-12 m² keeps it finite and changes the value by at most 1e-6 m.
    let dist = (rel.clone().powi_scalar(2).sum_dim(2) + 1e-12).sqrt(); // [M, K, 1]
    Tensor::cat(vec![xp, neighbours, rel, dist], 2)
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, TensorData};

    use super::*;

    #[test]
    fn a_known_pair() {
        let device = Device::flex();
        let p = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0], [1, 3]), &device);
        let q = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, -2.0, 6.0], [1, 1, 3]), &device);
        let pi = position_encoding(p, q).into_data().try_to_vec::<f32>().unwrap();
        // X_p, X_pk, X_p − X_pk = (0, 4, −3), ‖·‖ = 5.
        let want = [1.0, 2.0, 3.0, 1.0, -2.0, 6.0, 0.0, 4.0, -3.0, 5.0];
        for (a, b) in pi.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{pi:?}");
        }
    }
}
