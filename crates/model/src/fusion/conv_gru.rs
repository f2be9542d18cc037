//! The convolutional GRU of RAFT (`core/update.py`, `ConvGRU`), GCMF's gate: the 2D feature is
//! the hidden state, the attended 3D feature the input, so `z` decides per pixel and channel
//! how much geometry to let in.
//!
//! `z = σ(conv_z([h, x]))`, `r = σ(conv_r([h, x]))`, `q = tanh(conv_q([r ⊙ h, x]))`,
//! `h' = (1 − z) ⊙ h + z ⊙ q`.

use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::activation::{sigmoid, tanh};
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
    pub fn forward(&self, h: Tensor<4>, x: Tensor<4>) -> Tensor<4> {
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

    #[test]
    fn z_zero_keeps_the_hidden_state() {
        let device = Device::flex();
        let mut gru = ConvGru::new(1, 1, &device);
        set(&mut gru.conv_z, centre(0.0, 0.0), -1e4, &device); // z = σ(−10⁴) = 0
        let h = Tensor::<4>::from_data(TensorData::new(vec![0.7f32], [1, 1, 1, 1]), &device);
        let x = Tensor::<4>::from_data(TensorData::new(vec![-3.0f32], [1, 1, 1, 1]), &device);
        assert_eq!(gru.forward(h, x).into_data().try_to_vec::<f32>().unwrap(), vec![0.7]);
    }

    #[test]
    fn a_hand_computed_pixel() {
        let device = Device::flex();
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
        let got = gru.forward(t(h), t(x)).into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }
}
