//! LoFTR's encoder layer (`transformer.py`, `LoFTREncoderLayer`) with linear attention:
//! `x + LN(MLP([x, LN(merge(attn(Wq x, Wk s, Wv s)))]))`. Self-attention is `layer(x, x)`,
//! cross-attention `layer(x, source)`.

use burn::module::Module;
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use super::linear_attention::linear_attention;
use crate::row_linear::forward_rows;

#[derive(Module, Debug)]
pub struct AttentionLayer {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub merge: Linear,
    pub mlp1: Linear,
    pub mlp2: Linear,
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub heads: usize,
}

/// ε of the layer's two LayerNorms (PyTorch's and Burn's default; the host tail,
/// `super::host_tail`, uses it too).
pub const LAYER_NORM_EPSILON: f64 = 1e-5;

fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    // LoFTR: Xavier-uniform on every weight, no biases.
    LinearConfig::new(d_in, d_out)
        .with_bias(false)
        .with_initializer(Initializer::XavierUniform { gain: 1.0 })
        .init(device)
}

impl AttentionLayer {
    /// `channels` must be divisible by `heads`.
    pub fn new(channels: usize, heads: usize, device: &Device) -> Self {
        assert!(heads > 0 && channels.is_multiple_of(heads), "{channels} channels cannot be split into {heads} heads");
        Self {
            q: linear(channels, channels, device),
            k: linear(channels, channels, device),
            v: linear(channels, channels, device),
            merge: linear(channels, channels, device),
            mlp1: linear(2 * channels, 2 * channels, device),
            mlp2: linear(2 * channels, channels, device),
            norm1: LayerNormConfig::new(channels).with_epsilon(LAYER_NORM_EPSILON).init(device),
            norm2: LayerNormConfig::new(channels).with_epsilon(LAYER_NORM_EPSILON).init(device),
            heads,
        }
    }

    /// `x: [N, L, C]` queries, `source: [N, S, C]` keys and values → `[N, L, C]`.
    pub fn forward(&self, x: Tensor<3>, source: Tensor<3>) -> Tensor<3> {
        let message = self.attend(x.clone(), source);
        self.finish(x, message)
    }

    /// The attention itself, `attn(Wq x, Wk s, Wv s)` with the heads joined again:
    /// `x: [N, L, C]`, `source: [N, S, C]` → the message `[N, L, C]`.
    /// Without autodiff on the CPU backends, `L > 1` is computed on the host
    /// (`super::host_attention`; the same sum).
    pub fn attend(&self, x: Tensor<3>, source: Tensor<3>) -> Tensor<3> {
        if let Some(message) = super::host_attention::attend(self, &x, &source) {
            return message;
        }
        self.attend_ops(x, source)
    }

    /// [`AttentionLayer::attend`] in Burn ops on every backend: the reference.
    pub fn attend_ops(&self, x: Tensor<3>, source: Tensor<3>) -> Tensor<3> {
        let [n, l, c] = x.dims();
        let s = source.dims()[1];
        let (h, d) = (self.heads, c / self.heads);
        let q = forward_rows(&self.q, x).reshape([n, l, h, d]);
        let k = forward_rows(&self.k, source.clone()).reshape([n, s, h, d]);
        let v = forward_rows(&self.v, source).reshape([n, s, h, d]);
        linear_attention(q, k, v).reshape([n, l, c]) // [N, L, C]
    }

    /// The rest of the layer, `x + LN(MLP([x, LN(merge(message))]))`: `x, message: [N, L, C]` →
    /// `[N, L, C]`. Without autodiff on the CPU backends it is computed on the host
    /// (`super::host_tail`; the same function).
    pub fn finish(&self, x: Tensor<3>, message: Tensor<3>) -> Tensor<3> {
        if let Some(out) = super::host_tail::finish(self, &x, &message) {
            return out;
        }
        self.finish_ops(x, message)
    }

    /// [`AttentionLayer::finish`] in Burn ops on every backend: the reference.
    pub fn finish_ops(&self, x: Tensor<3>, message: Tensor<3>) -> Tensor<3> {
        let m = self.norm1.forward(forward_rows(&self.merge, message));
        let m = forward_rows(&self.mlp2, relu(forward_rows(&self.mlp1, Tensor::cat(vec![x.clone(), m], 2)))); // [N, L, C]
        x + self.norm2.forward(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parity_fixtures::{assert_matches, load_pytorch, tensor, tensors};

    /// Parity with LoFTR's encoder layer built in PyTorch (`scripts/make_parity_fixtures.py`),
    /// its weights loaded under LoFTR's names: self-attention, cross-attention with L ≠ S, and
    /// one query against 16 keys (GCMF's cross-attention, which takes the single-query order).
    #[test]
    fn equals_loftrs_encoder_layer_in_pytorch() {
        let device = Device::flex();
        let mut layer = AttentionLayer::new(32, 4, &device);
        let renames = [
            (r"^q_proj\.", "q."),
            (r"^k_proj\.", "k."),
            (r"^v_proj\.", "v."),
            (r"^mlp\.0\.", "mlp1."),
            (r"^mlp\.2\.", "mlp2."),
        ];
        load_pytorch(&mut layer, "loftr_layer.safetensors", &renames);
        let io = tensors("loftr_layer_io.safetensors");
        let t = |key: &str| tensor::<3>(&io, key, &device);
        assert_matches(layer.forward(t("x"), t("x")), &io["self_out"], "self-attention");
        assert_matches(layer.forward(t("x"), t("source")), &io["cross_out"], "cross-attention");
        assert_matches(layer.forward(t("x1"), t("source1")), &io["single_out"], "one query against K = 16");
    }
}
