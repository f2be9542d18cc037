//! ACA's relative position encoding (paper §III-D, docs/design.md, "ACA"; the same ten values as
//! RandLA-Net's `relative_pos_encoding`, in the paper's order):
//! `PI = [X_p, X_pk, X_p − X_pk, ‖X_p − X_pk‖]`.

use burn::nn::Linear;
use burn::tensor::module::linear;
use burn::tensor::{Int, Tensor};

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

/// `pe1(PI)`, the first layer of the position-encoding MLP, without materialising `PI`:
/// `pixel: [M, 3]` (`X_p`), `points: [B·N, 3]` and `idx: [M·K]` (`X_pk = points[idx]`) →
/// `[M, K, w]`.
///
/// The layer is linear in the ten values, so with its weight split by rows into the blocks
/// `A_1, A_2, A_3` (3 rows each) and `a_4` (the last row) it is
/// `X_p·(A_1 + A_3) + b` (per pixel) `+ (X·(A_2 − A_3))[idx]` (per point, gathered)
/// `+ ‖X_p − X_pk‖·a_4`. Each term is computed where it varies, and nothing per
/// (pixel, neighbour) comes from a matrix product, which gradient checkpointing would keep
/// for the backward pass (docs/design.md, "Fusion cost").
pub fn first_layer(pe1: &Linear, pixel: Tensor<2>, points: &Tensor<2>, idx: Tensor<1, Int>) -> Tensor<3> {
    let m = pixel.dims()[0];
    let k = idx.dims()[0] / m;
    let terms = FirstLayerTerms::new(pe1, pixel.clone(), points);
    let w = terms.dist.dims()[0];
    let neighbours = points.clone().select(0, idx.clone()).reshape([m, k, 3]); // X_pk
    let rel = pixel.reshape([m, 1, 3]) - neighbours; // [M, K, 3]
    let dist = (rel.powi_scalar(2).sum_dim(2) + 1e-12).sqrt(); // [M, K, 1], as in position_encoding
    terms.per_point.select(0, idx).reshape([m, k, w])
        + terms.per_pixel.reshape([m, 1, w])
        + dist * terms.dist.reshape([1, 1, w])
}

/// The three terms of [`first_layer`]: `pe1(PI_k) = per_pixel[p] + per_point[idx] + ‖X_p − X_pk‖·dist`.
pub struct FirstLayerTerms {
    /// `X_p·(A_1 + A_3) + b`: `[M, w]`.
    pub per_pixel: Tensor<2>,
    /// `X·(A_2 − A_3)`: `[B·N, w]`.
    pub per_point: Tensor<2>,
    /// `a_4`, the weight of the distance: `[w]`.
    pub dist: Tensor<1>,
}

impl FirstLayerTerms {
    /// `pixel: [M, 3]`, `points: [B·N, 3]` (see [`first_layer`]).
    pub fn new(pe1: &Linear, pixel: Tensor<2>, points: &Tensor<2>) -> Self {
        let weight = pe1.weight.val(); // [10, w]
        let w = weight.dims()[1];
        let block = |r: std::ops::Range<usize>| weight.clone().slice([r, 0..w]);
        let (a1, a2, a3, a4) = (block(0..3), block(3..6), block(6..9), block(9..10));
        Self {
            per_pixel: linear(pixel, a1 + a3.clone(), pe1.bias.as_ref().map(|b| b.val())),
            per_point: linear(points.clone(), a2 - a3, None),
            dist: a4.reshape([w]),
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, TensorData};

    use super::*;

    /// The split layer equals `pe1` applied to the materialised encoding, values and gradients.
    #[test]
    fn the_split_first_layer_equals_the_layer_on_the_encoding() {
        use burn::nn::LinearConfig;
        use burn::tensor::Distribution;
        let device = Device::flex().autodiff();
        device.seed(0x8E37); // the same draws in every run
        let pe1 = LinearConfig::new(10, 6).init(&device);
        let (m, k, n) = (7, 4, 9);
        let pixel = Tensor::<2>::random([m, 3], Distribution::Default, &device).require_grad();
        let points = Tensor::<2>::random([n, 3], Distribution::Default, &device).require_grad();
        let idx: Vec<i64> = (0..m * k).map(|i| ((i * 5 + 2) % n) as i64).collect();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [m * k]), &device);
        let got = first_layer(&pe1, pixel.clone(), &points, idx.clone());
        let neighbours = points.clone().select(0, idx).reshape([m, k, 3]);
        let want = pe1.forward(position_encoding(pixel.clone(), neighbours));
        assert_eq!(got.dims(), [m, k, 6]);
        let close = |a: Vec<f32>, b: Vec<f32>, what: &str| {
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{what}: {x} vs {y}");
            }
        };
        let v = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
        close(v(got.clone()), v(want.clone()), "values");
        let weights = Tensor::<3>::random([m, k, 6], Distribution::Default, &device);
        let (gg, gw) = ((got * weights.clone()).sum().backward(), (want * weights).sum().backward());
        let g2 = |t: Option<Tensor<2>>| t.unwrap().into_data().try_to_vec::<f32>().unwrap();
        close(g2(pixel.grad(&gg)), g2(pixel.grad(&gw)), "pixel");
        close(g2(points.grad(&gg)), g2(points.grad(&gw)), "points");
        close(g2(pe1.weight.grad(&gg)), g2(pe1.weight.grad(&gw)), "weight");
        let gb = |g| pe1.bias.as_ref().unwrap().grad(g).unwrap().into_data().try_to_vec::<f32>().unwrap();
        close(gb(&gg), gb(&gw), "bias");
    }

    #[test]
    fn a_known_pair() {
        let device = Device::flex();
        device.seed(0xC1AC); // the same draws in every run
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
