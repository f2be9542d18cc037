//! The convolutional GRU of RAFT (`core/update.py`, `ConvGRU`), GCMF's gate: the 2D feature is
//! the hidden state, the attended 3D feature the input, so `z` decides per pixel and channel
//! how much geometry to let in.
//!
//! `z = σ(conv_z([h, x]))`, `r = σ(conv_r([h, x]))`, `q = tanh(conv_q([r ⊙ h, x]))`,
//! `h' = (1 − z) ⊙ h + z ⊙ q`.

use crate::activation;
use crate::ops::{self, LayerValues, Policy, values};
use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct ConvGru {
    pub conv_z: Conv2d,
    pub conv_r: Conv2d,
    pub conv_q: Conv2d,
}

impl ConvGru {
    pub fn new(hidden: usize, input: usize, device: &Device) -> Self {
        let conv = || {
            Conv2dConfig::new([hidden + input, hidden], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        Self { conv_z: conv(), conv_r: conv(), conv_q: conv() }
    }

    /// `h: [B, hidden, H, W]`, `x: [B, input, H, W]` → the new hidden state `[B, hidden, H, W]`.
    ///
    /// `z` and `r` read the same `[h, x]`, so they are one convolution with the two kernels
    /// stacked (`[2·hidden, hidden + input, 3, 3]`): the input is unfolded once, and the product
    /// has twice the rows. `(1 − z) ⊙ h + z ⊙ q` is taken as `h + z ⊙ (q − h)`. Both are the same
    /// function as the three separate convolutions (`forward_reference`, kept for the tests),
    /// to rounding. On the host kernel (`kernels::gru`, the same function in two passes over
    /// blocks of rows) where [`ops::host_path`] allows.
    pub fn forward(&self, h: Tensor<4>, x: Tensor<4>, policy: Policy) -> Tensor<4> {
        self.forward_gated(h, x, policy).0
    }

    /// [`ConvGru::forward`], and the mean of its update gate `z` over every element (detached,
    /// `[1]`) where Burn's ops ran (always under autodiff, so in every training step); `None`
    /// where the host kernel ran, which does not keep `z`. The training's diagnostics.
    pub fn forward_gated(&self, h: Tensor<4>, x: Tensor<4>, policy: Policy) -> (Tensor<4>, Option<Tensor<1>>) {
        if self.host_kernel_applies() && ops::host_path(policy, &[&h, &x], &[self]) {
            return (self.forward_host(&h, &x), None);
        }
        let hidden = h.dims()[1];
        let hx = Tensor::cat(vec![h.clone(), x.clone()], 1); // [B, hidden + input, H, W]
        let weight = Tensor::cat(vec![self.conv_z.weight.val(), self.conv_r.weight.val()], 0);
        let bias = match (&self.conv_z.bias, &self.conv_r.bias) {
            (Some(bz), Some(br)) => Some(Tensor::cat(vec![bz.val(), br.val()], 0)),
            _ => None,
        };
        // Training on flex: the weight gradients as matrix products (`crate::conv_backward`).
        let stacked = match policy {
            Policy::Host => {
                crate::conv_backward::conv2d_with(&hx, weight.clone(), bias.clone(), [1, 1], [1, 1], [1, 1])
            }
            Policy::Reference => None,
        };
        let zr = stacked.unwrap_or_else(|| conv2d(hx, weight, bias, ConvOptions::new([1, 1], [1, 1], [1, 1], 1)));
        // Training on flex: both functions as host steps (`crate::activation`).
        let zr = activation::sigmoid(zr, policy); // [B, 2·hidden, H, W]
        let z = zr.clone().narrow(1, 0, hidden);
        let r = zr.narrow(1, hidden, hidden);
        let q = activation::tanh(ops::conv2d(&self.conv_q, Tensor::cat(vec![r * h.clone(), x], 1), policy), policy); // [B, hidden, H, W]
        let gate = z.clone().detach().mean();
        (h.clone() + z * (q - h), Some(gate))
    }

    /// Whether the host kernel computes these convolutions (3×3, stride 1, padding 1, no
    /// dilation or groups); [`ops::host_path`] decides the rest.
    pub fn host_kernel_applies(&self) -> bool {
        [&self.conv_z, &self.conv_r, &self.conv_q].iter().all(|c| ops::same_3x3(c))
    }

    /// The host kernel on values, channel-last: `h: [B, H, W, hidden]`, `x: [B, H, W, input]`
    /// → `[B, H, W, hidden]`. The caller checks [`ConvGru::host_kernel_applies`] and
    /// [`ops::host_path`] (GCMF's stage, which has both channel-last already, `super::gcmf`).
    pub fn forward_channel_last(&self, h: &[f32], x: &[f32], b: usize, rows: usize, cols: usize) -> Vec<f32> {
        let [hidden, both, _, _] = self.conv_z.weight.dims(); // [hidden, hidden + input, 3, 3]
        let input = both - hidden;
        let [z, r, q] = [&self.conv_z, &self.conv_r, &self.conv_q].map(LayerValues::conv);
        let host = kernels::gru::ConvGru::new(z.gate(), r.gate(), q.gate(), hidden, input, cols);
        host.forward(h, x, b, rows)
    }

    /// The host kernel on channel-last copies of `h` and `x`.
    fn forward_host(&self, h: &Tensor<4>, x: &Tensor<4>) -> Tensor<4> {
        let [b, hidden, rows, cols] = h.dims();
        let last = |t: &Tensor<4>| values(t.clone().permute([0, 2, 3, 1])); // [B, H, W, C]
        let out = self.forward_channel_last(&last(h), &last(x), b, rows, cols);
        ops::tensor(out, [b, rows, cols, hidden], &h.device()).permute([0, 3, 1, 2])
    }

    /// RAFT's formulation as written, three convolutions: the reference of the tests.
    #[cfg(test)]
    pub fn forward_reference(&self, h: Tensor<4>, x: Tensor<4>) -> Tensor<4> {
        use burn::tensor::activation::{sigmoid, tanh};
        let hx = Tensor::cat(vec![h.clone(), x.clone()], 1);
        let z = sigmoid(self.conv_z.forward(hx.clone()));
        let r = sigmoid(self.conv_r.forward(hx));
        let q = tanh(self.conv_q.forward(Tensor::cat(vec![r * h.clone(), x], 1)));
        (z.clone().neg() + 1.0) * h + z * q
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::tensor::TensorData;

    use super::*;

    fn set(conv: &mut Conv2d, weights: Vec<f32>, bias: f32, device: &Device) {
        let shape = conv.weight.val().dims();
        conv.weight = Param::from_tensor(Tensor::from_data(TensorData::new(weights, shape), device));
        conv.bias = Some(Param::from_tensor(Tensor::from_data(TensorData::new(vec![bias], [1]), device)));
    }

    /// A 1×1 image, hidden = input = 1 channel: only the centre tap of each 3×3 kernel matters.
    fn centre(wh: f32, wx: f32) -> Vec<f32> {
        let mut w = vec![0.0; 18];
        w[4] = wh;
        w[9 + 4] = wx;
        w
    }

    /// Parity with RAFT's ConvGRU built in PyTorch (`scripts/make_parity_fixtures.py`), its
    /// weights loaded under RAFT's names (`convz`, `convr`, `convq`).
    #[test]
    fn equals_rafts_conv_gru_in_pytorch() {
        use crate::parity_fixtures::{assert_matches, load_pytorch, tensor, tensors};
        let device = Device::flex();
        device.seed(0x5EC6); // the same draws in every run
        let mut gru = ConvGru::new(16, 24, &device);
        load_pytorch(&mut gru, "conv_gru.safetensors", &[(r"^conv([zrq])\.", "conv_$1.")]);
        let io = tensors("conv_gru_io.safetensors");
        let out = gru.forward(tensor(&io, "h", &device), tensor(&io, "x", &device), Policy::Host);
        assert_matches(out, &io["out"], "the new hidden state");
    }

    /// The stacked `z`/`r` convolution equals RAFT's three convolutions, values and the gradients
    /// of the inputs and of every weight.
    #[test]
    fn the_stacked_convolution_equals_the_three_convolutions() {
        use burn::tensor::Distribution;
        let device = Device::flex().autodiff();
        device.seed(0x2246); // the same draws in every run
        let gru = ConvGru::new(6, 5, &device);
        let h = Tensor::<4>::random([2, 6, 7, 9], Distribution::Default, &device).require_grad();
        let x = Tensor::<4>::random([2, 5, 7, 9], Distribution::Default, &device).require_grad();
        let weights = Tensor::<4>::random([2, 6, 7, 9], Distribution::Default, &device);
        let fast = gru.forward(h.clone(), x.clone(), Policy::Host);
        let slow = gru.forward_reference(h.clone(), x.clone());
        let close = |a: Vec<f32>, b: Vec<f32>, what: &str| {
            assert_eq!(a.len(), b.len());
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() <= 1e-5 * (1.0 + q.abs()), "{what}: {p} vs {q}");
            }
        };
        let v = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        close(v(fast.clone()), v(slow.clone()), "values");
        let gf = (fast * weights.clone()).sum().backward();
        let gs = (slow * weights).sum().backward();
        close(v(h.grad(&gf).unwrap()), v(h.grad(&gs).unwrap()), "dh");
        close(v(x.grad(&gf).unwrap()), v(x.grad(&gs).unwrap()), "dx");
        for conv in [&gru.conv_z, &gru.conv_r, &gru.conv_q] {
            close(v(conv.weight.grad(&gf).unwrap()), v(conv.weight.grad(&gs).unwrap()), "dW");
            let b = conv.bias.as_ref().unwrap();
            let g = |grads| b.grad(grads).unwrap().into_data().try_to_vec::<f32>().unwrap();
            close(g(&gf), g(&gs), "db");
        }
    }

    #[test]
    fn z_zero_keeps_the_hidden_state() {
        let device = Device::flex();
        device.seed(0x3919); // the same draws in every run
        let mut gru = ConvGru::new(1, 1, &device);
        set(&mut gru.conv_z, centre(0.0, 0.0), -1e4, &device); // z = σ(−10⁴) = 0
        let h = Tensor::<4>::from_data(TensorData::new(vec![0.7f32], [1, 1, 1, 1]), &device);
        let x = Tensor::<4>::from_data(TensorData::new(vec![-3.0f32], [1, 1, 1, 1]), &device);
        assert_eq!(gru.forward(h, x, Policy::Host).into_data().try_to_vec::<f32>().unwrap(), vec![0.7]);
    }

    #[test]
    fn a_hand_computed_pixel() {
        let device = Device::flex();
        device.seed(0x0CAC); // the same draws in every run
        let mut gru = ConvGru::new(1, 1, &device);
        set(&mut gru.conv_z, centre(1.0, 1.0), 0.0, &device);
        set(&mut gru.conv_r, centre(0.0, 2.0), 0.0, &device);
        set(&mut gru.conv_q, centre(1.0, -1.0), 0.5, &device);
        let (h, x) = (0.5f32, 0.25f32);
        let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
        let z = sig(h + x);
        let r = sig(2.0 * x);
        let q = (r * h - x + 0.5).tanh();
        let want = (1.0 - z) * h + z * q;
        let t = |v: f32| Tensor::<4>::from_data(TensorData::new(vec![v], [1, 1, 1, 1]), &device);
        let got = gru.forward(t(h), t(x), Policy::Host).into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }

    /// The logged gate is `z`'s mean where the Burn-op path runs (autodiff), and absent where
    /// the host path runs; the state is the same either way.
    #[test]
    fn the_gate_mean_is_z_averaged_under_autodiff() {
        let device = Device::flex();
        device.seed(0xC34F); // the same draws in every run
        let mut gru = ConvGru::new(1, 1, &device);
        set(&mut gru.conv_z, centre(1.0, 0.0), 0.0, &device); // z = σ(h)
        let hs = [0.5f32, -1.0, 2.0, 0.0];
        let want = hs.iter().map(|v| 1.0 / (1.0 + (-v).exp())).sum::<f32>() / 4.0;
        let t = |v: &[f32], d: &Device| Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 1, 2, 2]), d);
        let (out, gate) = gru.forward_gated(t(&hs, &device), t(&[0.0; 4], &device), Policy::Host);
        assert!(gate.is_none(), "the host path keeps no z");
        let ad = device.autodiff();
        let gru = gru.to_device(&ad);
        let (out_ad, gate) = gru.forward_gated(t(&hs, &ad), t(&[0.0; 4], &ad), Policy::Host);
        let got = gate.expect("the Burn-op path gives z").into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        let v = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        for (a, b) in v(out).iter().zip(v(out_ad)) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    /// The host kernel equals Burn's ops on flex: a batch of two, sizes that fill no block
    /// evenly, a single row and a single column, on every vector path this CPU has.
    #[test]
    fn the_host_path_equals_burn_ops_on_flex() {
        use burn::tensor::Distribution;
        let device = Device::flex();
        device.seed(0x9C18); // the same draws in every run
        for (b, hidden, input, rows, cols) in [(2, 6, 5, 7, 9), (1, 8, 8, 1, 13), (1, 3, 4, 40, 1), (1, 16, 16, 45, 37)]
        {
            let gru = ConvGru::new(hidden, input, &device);
            let h = Tensor::<4>::random([b, hidden, rows, cols], Distribution::Default, &device);
            let x = Tensor::<4>::random([b, input, rows, cols], Distribution::Uniform(-3.0, 3.0), &device);
            let want = values(gru.forward(h.clone(), x.clone(), Policy::Reference));
            kernels::testing::at_every_simd_level(|level| {
                let got = gru.forward(h.clone(), x.clone(), Policy::Host);
                assert_eq!(got.dims(), [b, hidden, rows, cols]);
                kernels::testing::assert_close(&values(got), &want, &format!("{rows}×{cols}, {level:?}"));
            });
        }
    }
}
