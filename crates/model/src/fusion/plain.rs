//! Plain fusion, the "+3D" row of the paper's Table 5 (`docs/design.md`, "Plain fusion"): at a
//! stage without GCMF, each pixel takes the projected feature of its nearest point of `P_k`
//! (its `X_p` back-projected from the stage's pre-fusion depth, as ACA places it), passes it
//! through a 1×1 conv and adds it to the decoder feature before the post-fusion head.
//!
//! Without it a point branch beside the image branch could only be reached by `L_P`, and the
//! depth output could not depend on the point cloud at all.

use burn::module::{Module, Param};
use burn::nn::conv::Conv2d;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::start::FusionStart;
use crate::aca::{AcaConfig, Aggregation, search};
use crate::image::msgchn_layers::conv;
use crate::ops::Policy;

#[derive(Module, Debug)]
pub struct PlainFusion {
    /// `F_k` (C channels) → `w`, once per point.
    pub proj: Linear,
    /// The 1×1 conv on the gathered map.
    pub conv: Conv2d,
}

impl PlainFusion {
    pub fn new(point_channels: usize, width: usize, device: &Device) -> Self {
        Self { proj: LinearConfig::new(point_channels, width).init(device), conv: conv(width, width, 1, 1, device) }
    }

    /// Started as `start` says ([`FusionStart`]): under either identity start the 1×1 conv's
    /// weight and bias are zero, so the output is the decoder feature until the conv learns.
    pub fn with_start(mut self, start: FusionStart, device: &Device) -> Self {
        if start != FusionStart::Random {
            // `lazy_shape`: the random values are never drawn.
            self.conv.weight = Param::from_tensor(Tensor::zeros(self.conv.weight.lazy_shape(), device));
            self.conv.bias = self.conv.bias.as_ref().map(|b| Param::from_tensor(Tensor::zeros(b.lazy_shape(), device)));
        }
        self
    }

    /// `feature: [B, C, h, w]`, `pixels: [B, h·w, 3]` (the back-projected pre-fusion depth),
    /// `points: [B, N, 3]` and `features: [B, C, N]` (PMP-Net's `P_k`, `F_k`) →
    /// `feature + conv1×1(F_{nearest(p)})`, `[B, C, h, w]`. The 1×1 conv is `crate::ops::conv2d`'s
    /// under `policy` (in training on flex its weight gradient as a matrix product, where Burn's
    /// takes flex's small-channel direct convolution at batches of up to four).
    pub fn forward(
        &self,
        feature: Tensor<4>,
        pixels: &Tensor<3>,
        points: &Tensor<3>,
        features: Tensor<3>,
        policy: Policy,
    ) -> Tensor<4> {
        let [b, c, h, w] = feature.dims();
        let [_, cp, n] = features.dims();
        let nearest = AcaConfig { aggregation: Aggregation::None, ..Default::default() };
        let found = search(&nearest, pixels, None, points, w);
        let idx = Tensor::<1, Int>::from_data(TensorData::new(found.indices, [b * h * w]), &feature.device());
        let projected = self.proj.forward(features.swap_dims(1, 2).reshape([b * n, cp])); // [B·N, C]
        let gathered = projected.select(0, idx).reshape([b, h * w, c]).swap_dims(1, 2).reshape([b, c, h, w]);
        feature + crate::ops::conv2d(&self.conv, gathered, policy)
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;

    /// Two pixels, two points: each pixel gets its nearest point's feature.
    #[test]
    fn each_pixel_takes_its_nearest_point() {
        let device = Device::flex();
        device.seed(0xD47C); // the same draws in every run
        let mut plain = PlainFusion::new(2, 2, &device);
        // Identity projection and conv, zero bias: the output is feature + F_nearest.
        plain.proj.weight = burn::module::Param::from_tensor(Tensor::eye(2, &device));
        plain.proj.bias = None;
        plain.conv.weight = burn::module::Param::from_tensor(Tensor::<2>::eye(2, &device).reshape([2, 2, 1, 1]));
        plain.conv.bias = None;
        let pixels = Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 0.0, 1.0, 1.0, 0.0, 1.0], [1, 2, 3]), &device);
        let points = Tensor::<3>::from_data(TensorData::new(vec![1.1f32, 0.0, 1.0, 0.1, 0.0, 1.0], [1, 2, 3]), &device);
        // F: point 0 → (10, 20), point 1 → (30, 40); channels first.
        let feats = Tensor::<3>::from_data(TensorData::new(vec![10.0f32, 30.0, 20.0, 40.0], [1, 2, 2]), &device);
        let feature = Tensor::<4>::zeros([1, 2, 1, 2], &device);
        let out =
            plain.forward(feature, &pixels, &points, feats, Policy::Host).into_data().try_to_vec::<f32>().unwrap();
        // Pixel 0 is nearest to point 1, pixel 1 to point 0: [c][x] = [[30, 10], [40, 20]].
        assert_eq!(out, vec![30.0, 10.0, 40.0, 20.0]);
    }

    #[test]
    fn shapes_hold_over_a_batch() {
        let device = Device::flex();
        device.seed(0x64DA); // the same draws in every run
        let plain = PlainFusion::new(8, 4, &device);
        let pixels = Tensor::<3>::random([2, 12, 3], Distribution::Uniform(0.0, 1.0), &device);
        let points = Tensor::<3>::random([2, 9, 3], Distribution::Uniform(0.0, 1.0), &device);
        let feats = Tensor::<3>::random([2, 8, 9], Distribution::Default, &device);
        let out = plain.forward(Tensor::zeros([2, 4, 3, 4], &device), &pixels, &points, feats, Policy::Host);
        assert_eq!(out.dims(), [2, 4, 3, 4]);
    }

    /// In training at the benchmark's batch (four, where Burn's weight gradient takes flex's
    /// small-channel kernel): the output and the gradients of the features, the projection and
    /// the 1×1 conv equal Burn's ops and tape.
    #[test]
    fn training_equals_burns_tape() {
        use crate::ops::values;
        use kernels::testing::{assert_close, assert_close_scaled};
        let device = Device::flex().autodiff();
        device.seed(0x84C1); // the same draws in every run
        let plain = PlainFusion::new(8, 16, &device);
        let pixels = Tensor::<3>::random([4, 48, 3], Distribution::Uniform(0.0, 1.0), &device);
        let points = Tensor::<3>::random([4, 30, 3], Distribution::Uniform(0.0, 1.0), &device);
        let feats = Tensor::<3>::random([4, 8, 30], Distribution::Default, &device).require_grad();
        let feature = Tensor::<4>::random([4, 16, 6, 8], Distribution::Default, &device).require_grad();
        let run = |policy| plain.forward(feature.clone(), &pixels, &points, feats.clone(), policy);
        let (host, reference) = (run(Policy::Host), run(Policy::Reference));
        assert_close(&values(host.clone()), &values(reference.clone()), "output");
        let r = Tensor::<4>::random(host.dims(), Distribution::Default, &device);
        let (gh, gr) = ((host * r.clone()).sum().backward(), (reference * r).sum().backward());
        assert_close(&values(feats.grad(&gh).unwrap()), &values(feats.grad(&gr).unwrap()), "d features");
        assert_close(&values(feature.grad(&gh).unwrap()), &values(feature.grad(&gr).unwrap()), "d feature");
        let conv = |g| values(plain.conv.weight.grad(g).unwrap());
        assert_close_scaled(&conv(&gh), &conv(&gr), "conv dW");
        let proj = |g| values(plain.proj.weight.grad(g).unwrap());
        assert_close_scaled(&proj(&gh), &proj(&gr), "projection dW");
    }
}
