//! Linear layers applied to the rows of a tensor of any rank.
//!
//! Burn 0.22's `linear` keeps a `[N, S, C]` input batched (`N` products of `[S, C] × [C, C']`
//! with the weight broadcast) unless folding the batches into the rows brings the product
//! closer to square; with GCMF's shapes (`S = K = 16` or `S = 1`, `C = 32`) it never folds. On
//! flex the backward pass of that batched form is several times slower than the same layer on
//! the folded rows (docs/performance.md, "Batched linear layers and their backward pass on
//! flex"). Folding is exact — every row meets the same weight — so the fusion
//! path applies its layers here, to the rows.

use burn::nn::Linear;
use burn::tensor::Tensor;
use burn::tensor::module::linear;

/// `x · weight + bias` over the last axis of `x: [..., C]`, as one `[rows, C] × [C, C']`
/// product → `[..., C']`.
pub fn linear_rows<const D: usize>(x: Tensor<D>, weight: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<D> {
    let mut dims = x.dims();
    let [d_in, d_out] = weight.dims();
    assert_eq!(dims[D - 1], d_in, "the last axis must be the layer's input width");
    let rows = dims[..D - 1].iter().product();
    dims[D - 1] = d_out;
    linear(x.reshape([rows, d_in]), weight, bias).reshape(dims)
}

/// [`Linear::forward`] on the rows of `x: [..., C]` → `[..., C']` (see [`linear_rows`]).
pub fn forward_rows<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    linear_rows(x, layer.weight.val(), layer.bias.as_ref().map(|b| b.val()))
}

#[cfg(test)]
mod tests {
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, Distribution};

    use super::*;

    /// Values and gradients (input, weight, bias) equal Burn's own `Linear::forward`.
    #[test]
    fn equals_the_layer_values_and_gradients() {
        let device = Device::flex().autodiff();
        let layer = LinearConfig::new(6, 5).init(&device);
        let x = Tensor::<3>::random([7, 4, 6], Distribution::Default, &device).require_grad();
        let got = forward_rows(&layer, x.clone());
        let want = layer.forward(x.clone());
        assert_eq!(got.dims(), [7, 4, 5]);
        let close = |a: Vec<f32>, b: Vec<f32>| {
            assert_eq!(a.len(), b.len());
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() <= 1e-5 * (1.0 + q.abs()), "{p} vs {q}");
            }
        };
        let v = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
        close(v(got.clone()), v(want.clone()));
        let weights = Tensor::<3>::random([7, 4, 5], Distribution::Default, &device);
        let (gg, gw) = ((got * weights.clone()).sum().backward(), (want * weights).sum().backward());
        close(v(x.grad(&gg).unwrap()), v(x.grad(&gw).unwrap()));
        let w = |g| layer.weight.grad(g).unwrap().into_data().try_to_vec::<f32>().unwrap();
        close(w(&gg), w(&gw));
        let b = |g| layer.bias.as_ref().unwrap().grad(g).unwrap().into_data().try_to_vec::<f32>().unwrap();
        close(b(&gg), b(&gw));
    }
}
